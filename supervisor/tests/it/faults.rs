//! Faults injected into a realtime run: bad values rejected and counted, killed children restarted with the
//! arm held meanwhile, a long stall latching the hold until the controller has been healthy long enough.
//!
//! The machine is a noisy 2-core VM: any cycle may be held because a wake-up came late. The checks below ask
//! for what the fault must cause, and accept holds anywhere else.

use crate::support::{run_stack, stack_lock, test_seed, StackRun, TempDir, XorShift, CONTROLLER, FLAG_DEGRADED};

/// What one run says about an in-band fault's cycle.
enum Verdict {
    Pass,
    /// The cycle was disturbed by something else (a late wake-up of the VM): run again.
    Inconclusive(String),
}

/// The first row after `row` where the controller is in charge again, within `within` cycles.
fn resumed_after(run: &StackRun, row: usize, within: usize) -> Option<usize> {
    let t = &run.telemetry;
    (row + 1..t.len().min(row + 1 + within)).find(|&r| t.source(r) == CONTROLLER && t.gate_source(r) == CONTROLLER)
}

fn assert_resumes(run: &StackRun, row: usize, what: &str) {
    assert!(
        resumed_after(run, row, 500).is_some(),
        "{what}: control did not resume within 500 cycles after seq {row} (sources after it: {:?})",
        (row + 1..run.telemetry.len().min(row + 11)).map(|r| run.telemetry.source(r)).collect::<Vec<_>>()
    );
}

fn command_arrived(run: &StackRun, row: usize) -> bool {
    !run.telemetry.get(row, "command_sent_us").is_empty()
}

/// nan:controller: the gate rejects the non-finite command in its own cycle, counts it, holds, then resumes.
fn nan_controller(run: &StackRun, row: usize) -> Verdict {
    let t = &run.telemetry;
    assert!(run.count("invalid_commands") >= 1, "nan:controller: invalid_commands = 0");
    assert!(run.count("hold_invalid") >= 1, "nan:controller: hold_invalid = 0");
    match t.gate_source(row) {
        "hold_invalid" => {}
        "controller" => panic!("nan:controller: the gate passed the command of seq {row} (the non-finite one)"),
        other if !command_arrived(run, row) => {
            return Verdict::Inconclusive(format!("seq {row}: the command missed the gate ({other})"));
        }
        other => return Verdict::Inconclusive(format!("seq {row}: gate {other}")),
    }
    // The plant applies the gate's hold, or on its own (the hold arrived past its watchdog) a hold or the
    // previous command: never this cycle's command.
    assert_ne!(t.source(row), CONTROLLER, "nan:controller: seq {row}: the plant applied the rejected command");
    assert_resumes(run, row, "nan:controller");
    Verdict::Pass
}

/// nan:observer: the controller does not use the non-finite estimate: it runs degraded on the last one.
fn nan_observer(run: &StackRun, row: usize) -> Verdict {
    let t = &run.telemetry;
    if t.gate_source(row) != CONTROLLER && t.gate_source(row) != "hold_invalid" {
        return Verdict::Inconclusive(format!("seq {row}: gate {}", t.gate_source(row)));
    }
    assert_eq!(
        t.gate_source(row),
        CONTROLLER,
        "nan:observer: seq {row}: the command computed with the non-finite estimate was rejected instead of \
         the estimate"
    );
    assert!(t.flags(row) & FLAG_DEGRADED != 0, "nan:observer: seq {row} did not run degraded (flags {})", t.flags(row));
    assert_resumes(run, row, "nan:observer");
    Verdict::Pass
}

/// nan:plant: a non-finite state must not become a torque: that cycle is held, then control resumes.
fn nan_plant(run: &StackRun, row: usize) -> Verdict {
    let t = &run.telemetry;
    assert!(HOLD_GATES.contains(&t.gate_source(row)), "nan:plant: seq {row}: gate {}", t.gate_source(row));
    assert_ne!(t.source(row), CONTROLLER, "nan:plant: seq {row}: a command computed on a non-finite state applied");
    assert_resumes(run, row, "nan:plant");
    Verdict::Pass
}

const HOLD_GATES: [&str; 3] = ["hold_deadline", "hold_invalid", "hold_latched"];

/// late:controller: an answer past the gate's deadline is not applied. That cycle gets the miss response of
/// the policy: the hold torque, or, with `policy.repeat_last_on_miss`, the previous command again. The late
/// command is counted when it arrives, then control resumes.
fn late_controller(run: &StackRun, row: usize) -> Verdict {
    let t = &run.telemetry;
    let repeat_last = scenario_value(run, "policy", "repeat_last_on_miss") == "true";
    match t.source(row) {
        "hold_deadline" | "plant_watchdog" => {}
        "repeat_last" if repeat_last => {
            for tau in ["tau1", "tau2", "tau3"] {
                assert_eq!(
                    t.get(row, tau),
                    t.get(row - 1, tau),
                    "late:controller: seq {row} repeats the last command, but {tau} differs from seq {}",
                    row - 1
                );
            }
        }
        "hold_latched" => return Verdict::Inconclusive(format!("seq {row}: latched by earlier misses")),
        other => panic!(
            "late:controller: seq {row}: {other} applied although the command was 800 us late \
             (policy.repeat_last_on_miss = {repeat_last})"
        ),
    }
    assert_ne!(t.gate_source(row), CONTROLLER, "late:controller: the gate took the late command of seq {row}");
    assert!(run.count("late_commands") >= 1, "late:controller: late_commands = 0");
    assert!(run.count("deadline_misses") >= 1, "late:controller: deadline_misses = 0");
    // The miss is the injection's (unless the plant itself woke late in that cycle, which takes precedence).
    let cause = t.get(row, "miss_cause");
    assert!(
        matches!(cause, "injected" | "plant_wakeup"),
        "late:controller: seq {row}: the late command's miss is put down to {cause:?}, not to the injection"
    );
    assert_resumes(run, row, "late:controller");
    Verdict::Pass
}

/// What an in-band fault must cause in its cycle (the run, the cycle's row).
type Check = fn(&StackRun, usize) -> Verdict;

#[test]
fn bad_values_are_rejected_and_counted() {
    // (spec, its cycle, what it must cause). Each fault is at 1 s: seq 1000, t = 1.000.
    let cases: [(&str, u64, Check); 4] = [
        ("nan:controller@1s", 1000, nan_controller),
        ("nan:observer@1s", 1000, nan_observer),
        ("nan:plant@1s", 1000, nan_plant),
        ("late:controller@1s+800us", 1000, late_controller),
    ];
    let _stack = stack_lock();
    for (spec, seq, check) in cases {
        let tmp = TempDir::new("bad-values");
        let mut notes = Vec::new();
        let passed = (0..3).any(|attempt| {
            let run =
                run_stack(&tmp, &format!("attempt-{attempt}"), "realtime", 2.5, &["--inject".into(), spec.into()]);
            let row = run.telemetry.row_of(seq);
            assert_eq!(run.telemetry.number(row, "t"), seq as f64 * 1e-3, "{spec}: t of seq {seq}");
            assert_eq!(run.faults().len(), 1, "{spec}: fault entries");
            assert_eq!(run.faults()[0]["kind"], spec.split(':').next().unwrap(), "{spec}: fault kind");
            match check(&run, row) {
                Verdict::Pass => true,
                Verdict::Inconclusive(why) => {
                    eprintln!("{spec}: attempt {attempt} inconclusive: {why}");
                    notes.push(why);
                    false
                }
            }
        });
        assert!(passed, "{spec}: three runs in a row had the fault's cycle disturbed: {notes:?}");
    }
}

/// In-band faults given on the command line in any order each act in their own cycle: the later one listed
/// first is not lost because the earlier one is sent before it.
#[test]
fn in_band_faults_listed_out_of_order_all_act() {
    let _stack = stack_lock();
    let tmp = TempDir::new("faults-order");
    let extra: Vec<String> =
        ["--inject", "nan:controller@1.5s", "--inject", "nan:observer@1.2s", "--inject", "nan:controller@1s"]
            .map(String::from)
            .to_vec();
    let run = run_stack(&tmp, "order", "lockstep", 2.0, &extra);
    let decisions = std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv");
    for (seq, token) in [(1000, "nan:controller"), (1200, "nan:observer"), (1500, "nan:controller")] {
        let line = decisions.lines().find(|l| l.split(',').next() == Some(&seq.to_string()));
        assert!(
            line.is_some_and(|l| l.contains(token)),
            "cycle {seq}: no {token} in decisions.csv ({line:?}):\n{decisions}"
        );
    }
    assert_eq!(run.faults().len(), 3);
}

/// Every cycle whose command was missing or late (decisions.csv) was covered in that same cycle: the gate did
/// not pass the controller's torque, and the arm did not get it. Every cycle in which the drive had no command
/// fell back on its own (the last torque repeated, or its hold). Returns the cycles without their command.
fn assert_each_miss_covered_in_its_cycle(run: &StackRun, spec: &str) -> usize {
    let t = &run.telemetry;
    let decisions = std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv");
    let mut missing = 0;
    for line in decisions.lines().filter(|l| !l.starts_with('#') && !l.starts_with("seq,")) {
        let Some((seq, facts)) = line.split_once(',') else { continue };
        let row = t.row_of(seq.parse().expect("a seq"));
        let facts: Vec<&str> = facts.split(' ').collect();
        if facts.iter().any(|f| *f == "no_command" || *f == "command_late") {
            missing += 1;
            assert!(
                t.gate_source(row) != CONTROLLER && t.source(row) != CONTROLLER,
                "{spec}: cycle {seq} had no command in time ({line}) but applied gate {} / drive {}",
                t.gate_source(row),
                t.source(row)
            );
        }
        if facts.contains(&"plant_fallback") {
            assert!(
                ["repeat_last", "plant_watchdog"].contains(&t.source(row)),
                "{spec}: cycle {seq}: the drive had no command ({line}) but applied {}",
                t.source(row)
            );
        }
    }
    missing
}

/// Kill `child` at `at_seq` of a 5 s realtime run: it is restarted, the arm is held while it matters, control
/// resumes, and nothing is lost.
fn check_kill(child: &str, at_seq: u64) {
    let label = format!("kill-{child}");
    let tmp = TempDir::new(&label);
    let spec = format!("kill:{child}@{at_seq}ms");
    let run = run_stack(&tmp, &label, "realtime", 5.0, &["--inject".into(), spec.clone()]);
    let t = &run.telemetry;
    assert!(run.count(&format!("restarts.{child}")) >= 1, "{spec}: not restarted");
    let faults = run.faults();
    assert_eq!(faults.len(), 1, "{spec}: fault entries");
    let fault = &faults[0];
    assert_eq!((fault["kind"].as_str(), fault["target"].as_str()), (Some("kill"), Some(child)), "{spec}");
    // Bounds ten times what this VM takes (restart about 40 ms, resume about 110 ms): generous for its stalls,
    // and a restart path that hangs still fails them.
    for (key, bound_ms) in [("restart_ms", 1000.0), ("resume_ms", 2000.0)] {
        assert!(
            fault[key].as_f64().is_some_and(|v| v > 0.0 && v < bound_ms),
            "{spec}: fault {key} = {} (bound {bound_ms} ms)",
            fault[key]
        );
    }
    let at = t.row_of(at_seq);
    let covered = assert_each_miss_covered_in_its_cycle(&run, &spec);
    if child == "controller" {
        assert!(covered > 0, "{spec}: no cycle lost its command after the controller was killed");
    }
    match child {
        "controller" => {
            // The kill lands in cycle at_seq (or just after its command went out): that cycle gets the miss
            // response at once (the hold, or the last command repeated if the policy says so), and the hold
            // follows as soon as the supervisor knows the controller is dead.
            let window = |n: usize| (at..=at + n).map(|r| (t.source(r), t.gate_source(r))).collect::<Vec<_>>();
            let missed = (at..=at + 2).find(|&row| t.source(row) != CONTROLLER);
            assert!(
                missed.is_some(),
                "{spec}: the controller's torque applied in the 2 cycles after the kill: {:?}",
                window(2)
            );
            let latch_after = policy_count(&run, "latch_after_misses");
            let held = (at..=at + latch_after + 2).find(|&row| t.is_hold(row));
            let held = held.unwrap_or_else(|| {
                panic!("{spec}: no hold within {} cycles of the kill: {:?}", latch_after + 2, window(latch_after + 2))
            });
            assert_resumes(&run, held, &spec);
        }
        "observer" => {
            // Control goes on, on the last estimate, flagged; the observer's death alone latches nothing.
            let end = t.len().min(at + 1000);
            assert!(
                (at..end).any(|row| t.flags(row) & FLAG_DEGRADED != 0 && t.source(row) == CONTROLLER),
                "{spec}: the controller never ran degraded after the kill"
            );
            // A latch needs `latch_after_misses` misses in a row. One whose misses came after late wake-ups of the
            // plant (this VM stalls for up to ~150 ms at times, and such a stall in the second after the kill
            // latches whatever was killed) is the VM's, not the observer's: only the others fail the test.
            let latch_after = policy_count(&run, "latch_after_misses") as usize;
            let budget_us = stack_count(&run, "gate_budget_us") as f64;
            let latch_starts: Vec<_> = (at..end)
                .filter(|&row| t.gate_source(row) == "hold_latched" && t.gate_source(row - 1) != "hold_latched")
                .collect();
            let unexplained: Vec<_> = latch_starts
                .iter()
                .copied()
                .filter(|&row| {
                    let misses = row.saturating_sub(latch_after + 1)..row;
                    !misses.clone().any(|r| t.number(r, "tick_lateness_us") >= budget_us / 2.0)
                })
                .collect();
            assert!(
                unexplained.is_empty(),
                "{spec}: latched hold after the observer's death, not after a late wake-up of the plant, at rows \
                 {unexplained:?} (all latches begin at {latch_starts:?})"
            );
        }
        "plant" => {
            // The seq stayed continuous (checked for every run): the new plant resumed from its checkpoint.
            // The arm is back under control afterwards.
            assert_resumes(&run, at, &spec);
        }
        other => panic!("no check for {other}"),
    }
    // Control is back for good: the last second is the controller's.
    let last_second = t.len() - 1000..t.len();
    let controlled = last_second.clone().filter(|&row| t.source(row) == CONTROLLER).count();
    assert!(controlled >= 900, "{spec}: only {controlled} of the last 1000 cycles under the controller");
}

#[test]
fn a_killed_child_is_restarted_and_control_resumes() {
    let mut rng = XorShift::new(test_seed("kill"));
    let _stack = stack_lock();
    for child in ["plant", "observer", "controller"] {
        let at_seq = rng.between(1000, 2500);
        eprintln!("kill:{child} at seq {at_seq}");
        check_kill(child, at_seq);
    }
}

fn scenario_value(run: &StackRun, section: &str, key: &str) -> String {
    run.scenario_value(section, key)
}

fn count_in(run: &StackRun, section: &str, key: &str) -> usize {
    let value = scenario_value(run, section, key);
    value.parse().unwrap_or_else(|e| panic!("{section}.{key} = {value}: {e}"))
}

fn policy_count(run: &StackRun, key: &str) -> usize {
    count_in(run, "policy", key)
}

fn stack_count(run: &StackRun, key: &str) -> usize {
    count_in(run, "stack", key)
}

#[test]
fn a_stall_past_the_latch_threshold_latches_the_hold_then_releases_it() {
    let _stack = stack_lock();
    let tmp = TempDir::new("stall");
    let spec = "stall:controller@1s+30ms";
    let run = run_stack(&tmp, "stall", "realtime", 3.0, &["--inject".into(), spec.into()]);
    let t = &run.telemetry;
    let release_after = policy_count(&run, "release_after_healthy");
    assert!(run.count("hold_latched") > 0, "{spec}: hold_latched = 0");
    let at = t.row_of(1000);
    let latched = (at..t.len()).find(|&row| t.gate_source(row) == "hold_latched").expect("a latched cycle");
    assert!(latched < at + 30, "{spec}: the hold latched only at seq {latched}");
    let released = (latched..t.len())
        .find(|&row| t.gate_source(row) == CONTROLLER)
        .unwrap_or_else(|| panic!("{spec}: the latched hold from seq {latched} never released"));
    // Latched all along: no fresh controller torque reached the arm in between (the plant may repeat the last
    // command for a few cycles on its own if the gate's hold reaches it late, never more).
    let latch_after = policy_count(&run, "latch_after_misses");
    for row in latched..released {
        assert_eq!(t.gate_source(row), "hold_latched", "{spec}: seq {row} inside the latched hold");
        let source = t.source(row);
        assert!(
            t.is_hold(row) || (source == "repeat_last" && row - latched < latch_after),
            "{spec}: seq {row}: {source} applied inside the latched hold"
        );
    }
    // Released by release_after_healthy healthy cycles in a row: the release cycle and the ones just before it.
    let healthy_before = (latched..released).rev().take_while(|&row| command_arrived(&run, row)).count();
    assert!(
        healthy_before + 1 >= release_after,
        "{spec}: released at seq {released} after {} healthy cycles; the policy asks for {release_after}",
        healthy_before + 1
    );
    assert!(
        released - latched >= 30,
        "{spec}: the latched hold ({latched}..{released}) was shorter than the 30 ms stall"
    );
    assert!(resumed_after(&run, released, 10).is_some(), "{spec}: control did not resume after the release");
    let fault = &run.faults()[0];
    assert!(fault["resume_ms"].as_f64().is_some_and(|v| v > 30.0), "{spec}: fault resume_ms = {}", fault["resume_ms"]);
}

/// An observer killed more often than the restart cap allows (10 restarts within 10 s) is left dead: the run goes
/// on with the controller degraded, and the report, the summary and the last episodes say that the cap did it.
#[test]
fn the_restart_cap_leaves_a_crash_looping_child_dead_and_says_so() {
    let _stack = stack_lock();
    let tmp = TempDir::new("restart-cap");
    let kills: Vec<String> = (0..12)
        .flat_map(|i| ["--inject".to_string(), format!("kill:observer@{:.1}s", 0.5 + 0.3 * f64::from(i))])
        .collect();
    // A kill waits until the observer is back, and a restart waits out the crash-loop backoff, which doubles for
    // an instance killed within 250 ms of its start (on a loaded machine the restarts take longer and more of
    // them do): the ten restarts take up to about 7.5 s. 10 s leaves room for that, and they still fall within
    // the cap's 10 s window.
    let run = run_stack(&tmp, "run", "realtime", 10.0, &kills);
    assert_eq!(run.value("restarts")["observer"], 10, "restarted up to the cap, not beyond");
    let left = run.value("left_dead").as_array().expect("left_dead");
    assert_eq!(left.len(), 1, "{left:?}");
    assert_eq!(left[0]["process"], "observer");
    assert!(left[0]["reason"].as_str().is_some_and(|r| r.contains("restart cap")), "{left:?}");
    // The 11th kill is the one the cap refused; the 12th found the observer already dead.
    let faults = run.faults();
    assert_eq!(faults[10]["not_resumed"], "left dead: restart cap", "{:?}", faults[10]);
    // The first ten kills were each restarted. Whether control resumed in between depends on how soon the next
    // kill follows the restart: on a loaded machine the backoff grows, and a kill that waited for the observer
    // to be back takes it again before its first estimate.
    for (i, fault) in faults[..10].iter().enumerate() {
        assert!(fault["restart_ms"].is_number(), "kill {} was not restarted: {fault:?}", i + 1);
    }
    assert!(run.finished.stdout.contains("left dead: the observer from t = "), "{}", run.finished.stdout);
    assert!(run.finished.stdout.contains("resume never (left dead: restart cap)"), "{}", run.finished.stdout);
    // Without the observer the controller runs degraded to the end, on the last estimate it had.
    let last = run.telemetry.len() - 1;
    assert_ne!(run.telemetry.flags(last) & FLAG_DEGRADED, 0, "the last cycle is degraded");
}

/// A child that dies again soon after its restart is restarted later each time: the crash-loop backoff doubles
/// its wait (20, 40, 80, 160 ms) for each instance that died within 250 ms of its start.
#[test]
fn a_crash_looping_child_is_restarted_with_a_growing_backoff() {
    let _stack = stack_lock();
    let tmp = TempDir::new("backoff");
    // 200 ms apart: each restarted instance is killed within 250 ms of its start.
    let kills: Vec<String> = (0..4)
        .flat_map(|i| ["--inject".to_string(), format!("kill:controller@{:.1}s", 1.0 + 0.2 * f64::from(i))])
        .collect();
    let run = run_stack(&tmp, "run", "realtime", 3.5, &kills);
    let restart: Vec<f64> =
        run.faults().iter().map(|f| f["restart_ms"].as_f64().unwrap_or_else(|| panic!("no restart: {f:?}"))).collect();
    assert_eq!(restart.len(), 4, "{restart:?}");
    assert_eq!(run.value("restarts")["controller"], 4);
    // The first death waits the base backoff; the fourth, after three quick deaths, 8 times it.
    assert!(restart[3] >= 160.0, "the fourth restart came {} ms after its kill: {restart:?}", restart[3]);
    assert!(restart[3] >= restart[0] + 100.0, "the backoff did not grow: {restart:?}");
    assert!(restart[0] < 160.0, "the first restart waited {} ms: {restart:?}", restart[0]);
}
