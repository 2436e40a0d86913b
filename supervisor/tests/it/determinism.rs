//! The stack computes what the single-process run computes: lockstep bit for bit, realtime bit for bit up to
//! its first cycle that was not nominal and, with the run's own decisions imposed, every cycle of it (the
//! replay); two stacks side by side do not hear each other.

use crate::support::{
    offline, run_args, run_stack, spawn_supervisor, stack_lock, timeout_for, RunOutput, StackRun, TempDir, CONTROLLER,
};

fn args(extra: &[&str]) -> Vec<String> {
    extra.iter().map(|s| s.to_string()).collect()
}

/// Lockstep gives the offline run's trajectory, with every cycle under the controller.
fn check_lockstep(label: &str, extra: &[&str], duration_s: f64) {
    let _stack = stack_lock();
    let tmp = TempDir::new(label);
    let reference = offline(&tmp, "offline", duration_s, &args(extra));
    let run = run_stack(&tmp, "lockstep", "lockstep", duration_s, &args(extra));
    assert_eq!(run.text("mode"), "lockstep", "{label}");
    assert_eq!(
        run.text("trajectory_sha256"),
        reference.text("trajectory_sha256"),
        "{label}: lockstep and offline trajectories differ"
    );
    assert_eq!(run.count("hold_cycles"), 0, "{label}: hold_cycles");
    assert_eq!(run.count("degraded_cycles"), 0, "{label}: degraded_cycles");
    assert_eq!(run.value("kept_cores"), &serde_json::json!([]), "{label}: lockstep keeps no core awake");
}

#[test]
fn lockstep_gives_the_offline_trajectory_bit_for_bit() {
    // (case, extra arguments, duration): the paper scenario in full, then the other laws on a shorter run.
    let cases: [(&str, &[&str], f64); 9] = [
        ("paper-apptmc-usosmo", &[], 20.0),
        ("smc", &["--controller", "smc"], 5.0),
        ("tsmc", &["--controller", "tsmc"], 5.0),
        ("ftsmc", &["--controller", "ftsmc"], 5.0),
        ("tosmo", &["--observer", "tosmo"], 5.0),
        ("tuned", &["--preset", "tuned"], 5.0),
        // Every shipped arm: 6 and 7 joints on the wire, and the paper's arm on its second trajectory.
        ("ur5", &["--scenario", "ur5"], 5.0),
        ("panda", &["--scenario", "panda"], 5.0),
        ("fig12", &["--scenario", "fig12"], 5.0),
    ];
    for (label, extra, duration_s) in cases {
        check_lockstep(label, extra, duration_s);
    }
}

/// Faults that make a stage fail: a NaN torque (the gate rejects it: an invalid hold, the law re-arms after it),
/// a NaN estimate (the controller runs degraded on the last one), and a NaN in the published state (the
/// observer cannot advance from it, the law's step fails on it, the error is not finite: the hold latches until
/// the controller has been healthy long enough). The offline run injects the same faults in the same stages; the
/// two must agree bit for bit, sources included.
#[test]
fn a_failing_law_observer_and_state_give_the_same_run_offline_and_in_lockstep() {
    let _stack = stack_lock();
    let tmp = TempDir::new("faulted-lockstep");
    let duration_s = 4.0;
    let faults = args(&["--inject", "nan:controller@1s", "--inject", "nan:observer@1.5s", "--inject", "nan:plant@2s"]);
    let reference = offline(&tmp, "offline", duration_s, &faults);
    let run = run_stack(&tmp, "lockstep", "lockstep", duration_s, &faults);
    assert_eq!(run.text("trajectory_sha256"), reference.text("trajectory_sha256"), "trajectories differ");
    assert_eq!(run.telemetry.len(), reference.telemetry.len());
    let mut fallbacks = 0;
    for row in 0..reference.telemetry.len() {
        let (got, want) = (run.telemetry.source(row), reference.telemetry.source(row));
        assert_eq!(got, want, "seq {row}: the lockstep run applied {got}, the offline run {want}");
        fallbacks += usize::from(want != CONTROLLER);
        for column in ["tau1", "tau2", "tau3"] {
            assert_eq!(run.telemetry.get(row, column), reference.telemetry.get(row, column), "seq {row}: {column}");
        }
    }
    // The faults did bite: an invalid hold at 1 s, and a latched hold of several cycles after 2 s.
    assert_eq!(reference.telemetry.source(1000), "hold_invalid", "the NaN torque at 1 s is held as invalid");
    assert_eq!(reference.telemetry.source(2000), "hold_latched", "the NaN state at 2 s latches the hold");
    assert!(fallbacks > 2, "only {fallbacks} fallback cycles");
}

/// The index of the first row that was not an offline cycle, if any.
fn first_deviation(run: &RunOutput) -> Option<usize> {
    (0..run.telemetry.len()).find(|&row| !run.telemetry.is_nominal(row))
}

/// Rows 0..=last have the same p and p' as the reference, bit for bit, on every joint.
fn assert_same_trajectory(run: &RunOutput, reference: &RunOutput, last: usize, label: &str) {
    let columns = [run.telemetry.joint_columns("p"), run.telemetry.joint_columns("dp")].concat();
    assert_eq!(columns, [reference.telemetry.joint_columns("p"), reference.telemetry.joint_columns("dp")].concat());
    for row in 0..=last {
        for column in &columns {
            let (got, want) = (run.telemetry.get(row, column), reference.telemetry.get(row, column));
            assert_eq!(
                got, want,
                "{label}: seq {row}: {column} differs from the offline run, which it must follow up to seq {last}"
            );
        }
    }
}

#[test]
fn realtime_records_every_cycle_and_follows_the_offline_trajectory_until_a_deviation() {
    check_realtime("realtime", &[]);
}

#[test]
fn a_seven_joint_arm_in_realtime_records_every_cycle_and_follows_the_offline_trajectory() {
    check_realtime("realtime-panda", &["--scenario", "panda"]);
}

fn check_realtime(label: &str, extra: &[&str]) {
    let _stack = stack_lock();
    let tmp = TempDir::new(label);
    let duration_s = 4.0;
    let reference = offline(&tmp, "offline", duration_s, &args(extra));
    let run = run_stack(&tmp, "realtime", "realtime", duration_s, &args(extra));
    assert_eq!(run.text("mode"), "realtime");
    match first_deviation(&run) {
        // x_k comes from commands up to k-1: the first non-nominal cycle's own state is still the offline one.
        Some(row) => {
            eprintln!(
                "{label}: first non-nominal cycle {row} (source {}, gate {}, flags {}); compared up to it",
                run.telemetry.source(row),
                run.telemetry.gate_source(row),
                run.telemetry.flags(row)
            );
            assert_same_trajectory(&run, &reference, row, label);
        }
        None => {
            assert_same_trajectory(&run, &reference, run.telemetry.len() - 1, label);
            assert_eq!(run.text("trajectory_sha256"), reference.text("trajectory_sha256"));
        }
    }
    // Sharper, and independent of how the cycles were labelled: x_(k+1) depends only on x_k and the torque
    // applied over k, so the trajectories agree up to and including the first cycle whose applied torque
    // differs from the offline run's.
    let torques = run.telemetry.joint_columns("tau");
    let same_torque = |row: usize| torques.iter().all(|c| run.telemetry.get(row, c) == reference.telemetry.get(row, c));
    let last = run.telemetry.len() - 1;
    let first_other_torque = (0..=last).find(|&row| !same_torque(row));
    eprintln!("{label}: first torque other than offline's at {first_other_torque:?}");
    assert_same_trajectory(&run, &reference, first_other_torque.unwrap_or(last), label);
    // However early the first cycle that was not nominal came (on this VM it can be the first), every cycle is
    // compared: re-executed with the run's recorded decisions, the laws give the same record bit for bit.
    crate::replay::assert_replays_identically(&tmp, label, &run);
    assert_every_miss_is_put_down_to_one_cause(&run);
    // The stack's cores were kept awake (stack.keep_core_awake, pinning and SCHED_IDLE need no privilege).
    let mut cores: Vec<u64> = ["cpu_plant", "cpu_observer", "cpu_controller", "cpu_supervisor"]
        .iter()
        .map(|key| run.scenario_value("stack", key).parse().expect("a core number"))
        .collect();
    cores.sort_unstable();
    cores.dedup();
    let kept: Vec<u64> =
        run.value("kept_cores").as_array().expect("kept_cores").iter().filter_map(|c| c.as_u64()).collect();
    assert_eq!(kept, cores, "kept_cores against the scenario's stack cores");
}

/// Each missed cycle has one cause in telemetry.csv and a line in misses.csv, and the summary's counts by cause
/// are those of the rows.
fn assert_every_miss_is_put_down_to_one_cause(run: &RunOutput) {
    let t = &run.telemetry;
    let causes: Vec<&str> = (0..t.len()).map(|row| t.get(row, "miss_cause")).filter(|c| !c.is_empty()).collect();
    assert_eq!(causes.len() as u64, run.count("deadline_misses"), "rows with a miss_cause");
    // Independently of the classifier: the gate held or repeated at its deadline, the gate published after its
    // deadline, or the plant applied something other than the gate's command (its watchdog held or repeated on
    // its own). telemetry.csv has the gate's publish to 0.1 us: a row printed at the deadline itself may be
    // either.
    let budget_us = stack_rt::settings::StackSettings::default().gate_budget_us as f64;
    let sent_us = |row: usize| t.get(row, "actuator_sent_us").parse::<f64>().unwrap_or(0.0);
    let missed = (0..t.len())
        .filter(|&row| {
            let (gate, applied) = (t.gate_source(row), t.source(row));
            matches!(gate, "hold_deadline" | "repeat_last")
                || sent_us(row) > budget_us
                || applied == "plant_watchdog"
                || (applied == "repeat_last" && gate != "repeat_last")
        })
        .count() as u64;
    let at_deadline = (0..t.len()).filter(|&row| sent_us(row) == budget_us).count() as u64;
    let counted = run.count("deadline_misses");
    assert!(
        (missed..=missed + at_deadline).contains(&counted),
        "missed cycles in telemetry ({missed}, {at_deadline} more published at the deadline) against deadline_misses \
         ({counted})"
    );
    for (cause, key) in [
        ("plant_wakeup", "deadline_misses_plant_wakeup"),
        ("vcpu_away", "deadline_misses_vcpu_away"),
        ("injected", "deadline_misses_injected"),
        ("stack", "deadline_misses_stack"),
    ] {
        let rows = causes.iter().filter(|c| **c == cause).count() as u64;
        assert_eq!(rows, run.count(key), "rows with miss_cause {cause} against summary.json's {key}");
    }
    assert_eq!(run.count("deadline_misses_injected"), 0, "nothing was injected");
    let listed = run.misses();
    assert_eq!(listed.len(), causes.len(), "misses.csv lines");
    for (seq, cause, site) in listed {
        let row = t.row_of(seq);
        assert_eq!(t.get(row, "miss_cause"), cause, "misses.csv against telemetry.csv at seq {seq}");
        assert_eq!(t.get(row, "miss_site"), site, "misses.csv against telemetry.csv at seq {seq}");
        assert_eq!(site.is_empty(), cause != "vcpu_away", "seq {seq}: a site names where the vCPU was away");
    }
}

#[test]
fn two_stacks_at_once_do_not_cross_talk() {
    let _stack = stack_lock();
    let tmp = TempDir::new("two-stacks");
    let duration_s = 20.0;
    let reference = offline(&tmp, "offline", duration_s, &[]);
    // Both started before either is waited for: they run side by side.
    let running: Vec<_> = ["stack-a", "stack-b"]
        .into_iter()
        .map(|label| {
            let out = tmp.join(label);
            let args = run_args(&out, "lockstep", duration_s, &[]);
            (label, out, spawn_supervisor(&tmp, label, args, timeout_for(2.0 * duration_s)))
        })
        .collect();
    let runs: Vec<StackRun> = running
        .into_iter()
        .map(|(_, out, running)| {
            let finished = running.finish();
            finished.assert_success();
            let run = StackRun { out: RunOutput::read(&out), finished };
            run.assert_complete(duration_s);
            run
        })
        .collect();
    for run in &runs {
        let label = &run.finished.label;
        assert_eq!(run.text("trajectory_sha256"), reference.text("trajectory_sha256"), "{label}: trajectory");
        assert_eq!(run.count("dropped_other_run"), 0, "{label}: dropped_other_run");
        assert_eq!(run.count("hold_cycles"), 0, "{label}: hold_cycles");
    }
}
