//! Runs without an end: stopped by a signal, the record is complete and the summary exact; a reference that ends
//! holds its last point; the streamed files rotate; a recorder that cannot keep up costs counted cycles, never
//! the gate's; the verdict covers control as well as latency; and a run whose rate is not held is ended.

use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, run_args, run_children, run_supervisor, spawn_supervisor, stack_lock, timeout_for, GroupGuard,
    RunOutput, TempDir,
};

/// A joint-space waypoint reference on the paper's arm that ends at 1.5 s, run until stopped.
const ENDS_TOML: &str = "preset = \"tuned\"\n[run]\nduration = inf\n[trajectory]\nkind = \"waypoints\"\n\
                         space = \"joint\"\ntimes = [0.0, 1.5]\npoints = [[0.2, 0.9, -1.7], [0.4, 1.0, -1.6]]\n";

/// What `tools/mcap_check.py` (the PyPI `mcap` reader) finds in an MCAP file.
fn mcap_check(path: &std::path::Path) -> serde_json::Value {
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/mcap_check.py");
    let output = std::process::Command::new("python3")
        .arg(&script)
        .arg(path)
        .output()
        .unwrap_or_else(|e| panic!("python3 {}: {e}", script.display()));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !stderr.contains("No module named 'mcap'"),
        "the Python `mcap` reader is not installed; .ci/run installs it (pip install mcap)"
    );
    assert!(output.status.success(), "the Python reader refused {}: {stderr}", path.display());
    serde_json::from_slice(&output.stdout).unwrap_or_else(|e| panic!("mcap_check printed no JSON: {e}"))
}

fn number(value: &serde_json::Value) -> f64 {
    value.as_f64().unwrap_or_else(|| panic!("{value} is not a number"))
}

#[test]
fn a_run_until_stopped_ends_on_sigint_with_every_cycle_recorded_and_its_summary_exact() {
    let _stack = stack_lock();
    let tmp = TempDir::new("until-stopped");
    let scenario = tmp.join("ends.toml");
    std::fs::write(&scenario, ENDS_TOML).expect("scenario");
    let out = tmp.join("run");
    let args = ["run", "--scenario", &scenario.display().to_string(), "--out", &out.display().to_string()];
    let running = spawn_supervisor(&tmp, "run", args, Duration::from_secs(60));
    let pid = running.pid();
    let _group = GroupGuard(pid);
    // Past the reference's end: the last second holds its last point.
    let telemetry = out.join("telemetry.csv");
    let until = Instant::now() + Duration::from_secs(30);
    while std::fs::read_to_string(&telemetry).map_or(0, |t| t.lines().count()) < 3200 {
        assert!(Instant::now() < until, "the run recorded too little within 30 s");
        std::thread::sleep(Duration::from_millis(100));
    }
    running.signal(libc::SIGINT);
    let stopped_at = Instant::now();
    let finished = running.finish();
    let shutdown = stopped_at.elapsed();
    finished.assert_success();
    // Generous for this VM; the figure itself is measured by the benchmark.
    assert!(shutdown < Duration::from_secs(5), "SIGINT to exit took {shutdown:?}");
    assert!(finished.stdout.contains("(stopped)"), "{}", finished.stdout);

    let run = RunOutput::read(&out);
    let rows = run.telemetry.len();
    let records = run.count("records");
    assert!(records >= 3199, "{records} records");
    assert_eq!(rows as u64, records, "one telemetry row per recorded cycle");
    assert_eq!(run.count("cycles_expected"), records, "every cycle ticked before the stop is recorded");
    assert_eq!(run.count("lost_cycles"), 0);
    assert_eq!(run.value("stopped"), &serde_json::Value::Bool(true));
    assert!(run.value("duration_s").is_null(), "a run until stopped has no duration");
    run.telemetry.assert_seq_continuous("until stopped");
    run.telemetry.assert_applied_torque_finite("until stopped");

    // The MCAP file has the same cycles: one /joint_states message each, in order, with the telemetry's values.
    let bytes = std::fs::read(out.join("telemetry.mcap")).expect("telemetry.mcap");
    let mut joint_states = Vec::new();
    let mut log_times = Vec::new();
    for message in mcap::MessageStream::new(&bytes).expect("a valid MCAP file") {
        let message = message.expect("a readable message");
        if message.channel.topic == "/joint_states" {
            let value: serde_json::Value = serde_json::from_slice(&message.data).expect("JSON");
            joint_states.push(value);
            log_times.push(message.log_time);
        }
    }
    assert_eq!(joint_states.len(), rows, "one /joint_states message per cycle");
    for (row, message) in joint_states.iter().enumerate() {
        assert_eq!(message["seq"].as_u64(), Some(run.telemetry.seq(row)), "message {row} in order");
    }
    assert!(log_times.windows(2).all(|w| w[0] < w[1]), "log times follow the ticks");
    let last = &joint_states[rows - 1];
    // Both files hold every value exactly (serde_json reads numbers back bit for bit with `float_roundtrip`).
    assert_eq!(number(&last["position"][1]), run.telemetry.number(rows - 1, "p2"), "the last position of joint 2");

    // The reference Python reader (what Foxglove's tools use) reads it to its end, CRCs checked, with the same
    // messages: one per cycle on each per-cycle topic, JSON on JSON-schema channels, log times rising.
    let checked = mcap_check(&out.join("telemetry.mcap"));
    for topic in ["/joint_states", "/reference", "/estimate", "/command", "/timing"] {
        let t = &checked["topics"][topic];
        assert_eq!(t["count"].as_u64(), Some(rows as u64), "{topic}: {t}");
        assert_eq!((t["schema_encoding"].as_str(), t["message_encoding"].as_str()), (Some("jsonschema"), Some("json")));
        assert_eq!(t["log_time_rises"], true, "{topic}");
        assert_eq!(t["last"]["seq"].as_u64(), Some(run.telemetry.seq(rows - 1)), "{topic}: the last cycle");
    }
    assert_eq!(checked["topics"]["/joint_states"]["last"]["name"], serde_json::json!(["joint1", "joint2", "joint3"]));

    // The summary's figures are those of the rows (the CSV holds every value exactly).
    let rmse_from: f64 = run.scenario_value("metrics", "rmse_from").parse().expect("metrics.rmse_from");
    let mut sum = [0.0f64; 3];
    let mut max = [0.0f64; 3];
    let mut samples = 0u64;
    let mut holds = 0u64;
    for row in 0..rows {
        holds += u64::from(run.telemetry.is_hold(row));
        if run.telemetry.number(row, "t") < rmse_from - 1e-12 {
            continue;
        }
        samples += 1;
        for j in 0..3 {
            let e = run.telemetry.number(row, &format!("e{}", j + 1));
            sum[j] += e * e;
            max[j] = max[j].max(e.abs());
        }
    }
    assert_eq!(run.count("cycles"), records);
    assert_eq!(run.count("hold_cycles"), holds);
    for j in 0..3 {
        let rmse = (sum[j] / samples as f64).sqrt();
        assert_eq!(number(&run.summary["rmse"]["joint"][j]), rmse, "E_{} is the rows' RMSE", j + 1);
        assert_eq!(number(&run.summary["max_error_after"][j]), max[j], "largest error of joint {}", j + 1);
    }

    // After its end the reference holds its last point, and the arm is regulated onto it.
    for row in (0..rows).filter(|&r| run.telemetry.number(r, "t") >= 1.5) {
        for (j, last) in [0.4, 1.0, -1.6].iter().enumerate() {
            assert_eq!(run.telemetry.number(row, &format!("pd{}", j + 1)), *last, "row {row}");
        }
    }
    let last = rows - 1;
    for j in 1..=3 {
        let e = run.telemetry.number(last, &format!("e{j}")).abs();
        assert!(e < 1e-3, "joint {j} is {e} rad off the held point at the end");
    }
    assert_no_residue("until stopped", finished.pid);
    assert!(run_children(finished.pid).is_empty(), "children outlived the supervisor");

    // A run stopped by SIGINT replays too: its last cycle has no report from the drive, as the record says.
    let replay = run_supervisor(&tmp, "replay", ["replay", &out.display().to_string()], Duration::from_secs(60));
    replay.assert_success();
    let sha = run.text("trajectory_sha256");
    assert!(replay.stdout.contains(&format!("identical  trajectory_sha256 {sha}")), "{}", replay.stdout);
}

#[test]
fn rotated_telemetry_starts_a_part_each_second_and_loses_no_row() {
    let _stack = stack_lock();
    let tmp = TempDir::new("rotate");
    let out = tmp.join("run");
    let args =
        ["run", "--mode", "lockstep", "--duration", "3.5", "--rotate", "1s", "--out", &out.display().to_string()];
    run_supervisor(&tmp, "run", args, Duration::from_secs(60)).assert_success();
    assert!(!out.join("telemetry.csv").exists(), "a rotated run writes numbered parts only");
    let mut seqs = Vec::new();
    for part in 0..4 {
        let text = std::fs::read_to_string(out.join(format!("telemetry-{part:04}.csv"))).expect("part");
        let mut lines = text.lines();
        assert!(lines.next().is_some_and(|h| h.starts_with("seq,t,p1")), "part {part} starts with the header");
        let first = seqs.len();
        seqs.extend(lines.map(|l| l.split(',').next().and_then(|s| s.parse::<u64>().ok()).expect("seq")));
        assert_eq!(seqs.get(first), Some(&(part * 1000)), "part {part} starts at its second");
    }
    assert!(!out.join("telemetry-0004.csv").exists());
    for part in 0..4 {
        assert!(out.join(format!("telemetry-{part:04}.mcap")).is_file(), "MCAP part {part} beside the CSV's");
    }
    assert_eq!(seqs, (0..3500).collect::<Vec<u64>>(), "every cycle in exactly one part, in order");
    // The replay reads the parts in order.
    let replay = run_supervisor(&tmp, "replay", ["replay", &out.display().to_string()], Duration::from_secs(60));
    replay.assert_success();
    assert!(replay.stdout.contains("3500 cycles") && replay.stdout.contains("identical"), "{}", replay.stdout);

    let bad = run_supervisor(&tmp, "bad", ["run", "--rotate", "10 parsecs"], Duration::from_secs(30));
    assert_eq!(bad.status.code(), Some(2));
    assert!(bad.stderr.contains("--rotate \"10 parsecs\""), "{}", bad.stderr);
}

/// A budget of the control figures only: the verdict then depends on control, not on this machine's latency.
const CONTROL_BUDGET: &str = "[[control]]\nmetric = \"latched_hold_fraction\"\nmax = 0.01\n\n[[control]]\n\
                              metric = \"band_violation_fraction\"\nmax = 0.01\n\n[[control]]\n\
                              metric = \"max_tracking_error_rad\"\nmax = 0.05\n";

#[test]
fn the_verdict_fails_a_run_that_lost_control() {
    let _stack = stack_lock();
    let tmp = TempDir::new("verdict");
    let budget = tmp.join("control.toml");
    std::fs::write(&budget, CONTROL_BUDGET).expect("budget");
    // The safety envelope so tight that the gate latches the hold at once and keeps it for the whole run.
    let held = tmp.join("held.toml");
    std::fs::write(&held, "[run]\nduration = 3.0\n[policy]\nsafety_envelope = 2e-6\n").expect("scenario");
    let cases = [("healthy", None, true), ("held", Some(&held), false)];
    for (label, scenario, pass) in cases {
        let out = tmp.join(label);
        let mut args = vec!["run".to_string(), "--mode".into(), "lockstep".into(), "--duration".into(), "3".into()];
        args.extend(["--out".into(), out.display().to_string(), "--fail-on-budget".into()]);
        args.extend(["--budget".into(), budget.display().to_string()]);
        if let Some(scenario) = scenario {
            args.extend(["--scenario".into(), scenario.display().to_string()]);
        }
        let finished = run_supervisor(&tmp, label, &args, Duration::from_secs(60));
        assert_eq!(finished.status.code(), Some(if pass { 0 } else { 1 }), "{label}: {}", finished.stdout);
        let run = RunOutput::read(&out);
        assert_eq!(run.value("budget.pass"), &serde_json::Value::Bool(pass), "{label}");
        if !pass {
            assert!(run.count("hold_latched") > 2900, "{label}: held {} cycles", run.count("hold_latched"));
            assert!(finished.stdout.contains("FAIL latched_hold_fraction"), "{}", finished.stdout);
            assert!(finished.stdout.contains("FAIL band_violation_fraction"), "{}", finished.stdout);
        }
    }
}

#[test]
fn a_recorder_that_cannot_keep_up_costs_counted_cycles_never_the_gate() {
    let _stack = stack_lock();
    let tmp = TempDir::new("recorder-stall");
    let out = tmp.join("run");
    // The recorder stops for 10 s at 2 s: the ring (8 192 cycles) fills, and the cycles after it are dropped.
    let duration_s = 14.0;
    let args = run_args(&out, "realtime", duration_s, &["--inject".into(), "stall:recorder@2s+10s".into()]);
    let finished = run_supervisor(&tmp, "run", args, timeout_for(duration_s));
    finished.assert_success();
    let run = RunOutput::read(&out);
    let overflow = run.count("telemetry_overflow");
    let (records, expected) = (run.count("records"), run.count("cycles_expected"));
    assert!(overflow > 0, "a recorder stalled for longer than its ring holds dropped no cycle");
    assert_eq!(expected, 14_000, "the run ran its length: the gate went on while the recorder slept");
    assert_eq!(records + overflow, expected, "every cycle is recorded or counted as overflow");
    assert_eq!(run.count("lost_cycles"), overflow, "the cycles lost are the overflow");
    // The rows are the recorded cycles; the dropped ones are missing from them, all in the stall's later part.
    assert_eq!(run.telemetry.len() as u64, records);
    let missing: Vec<u64> =
        (1..run.telemetry.len()).flat_map(|row| run.telemetry.seq(row - 1) + 1..run.telemetry.seq(row)).collect();
    assert_eq!(missing.len() as u64, overflow, "missing rows against the overflow count");
    let (first, last) = (missing[0], missing[missing.len() - 1]);
    assert!(first >= 2000 + 8000 && last <= 12_500, "cycles {first}..={last} dropped: not while the ring was full");
    assert!(finished.stdout.contains(&format!("(telemetry overflow {overflow})")), "{}", finished.stdout);
    assert!(finished.stdout.contains("budget: FAIL"), "lost cycles must fail the budget:\n{}", finished.stdout);
    assert_no_residue("recorder stall", finished.pid);
    // What was not recorded cannot be checked: the replay stops at the first missing cycle, naming it.
    let replay = run_supervisor(&tmp, "replay", ["replay", &out.display().to_string()], Duration::from_secs(60));
    assert_eq!(replay.status.code(), Some(2), "{}", replay.stdout);
    assert!(replay.stderr.contains(&format!("cycle {first} is missing")), "{}", replay.stderr);
}

/// A plant that keeps waking late (stalled 100 ms in each of four seconds in a row: 10 % of its ticks skipped each
/// time, twice the 5 % the rule allows) runs at less than its rate: the run is ended with a verdict that says so, and exits 1.
#[test]
fn a_run_whose_rate_is_not_held_ends_with_a_verdict() {
    let _stack = stack_lock();
    let tmp = TempDir::new("rate");
    let out = tmp.join("run");
    let stalls: Vec<String> =
        (1..=4).flat_map(|s| ["--inject".to_string(), format!("stall:plant@{s}.2s+100ms")]).collect();
    let finished = run_supervisor(&tmp, "run", run_args(&out, "realtime", 8.0, &stalls), timeout_for(8.0));
    assert_eq!(finished.status.code(), Some(1), "{}\n{}", finished.stdout, finished.stderr);
    assert!(finished.stdout.contains("rate: FAIL this machine cannot hold 1000 Hz here"), "{}", finished.stdout);
    let run = RunOutput::read(&out);
    let at_s = number(&run.summary["rate_not_held"]["at_s"]);
    // The third second over the share ends at plant time 4 s (5 s if one stall did not make the plant late).
    assert!((3.999..5.5).contains(&at_s), "ended at {at_s} s");
    assert!(run.count("records") < 6000, "the run went on after the verdict: {} records", run.count("records"));
    assert_eq!(run.value("stopped"), &serde_json::Value::Bool(true));
    assert_eq!(run.count("lost_cycles"), 0, "ending early loses no cycle");
    assert!(finished.stdout.contains("FAIL plant ticks skipped (3 s in a row)"), "{}", finished.stdout);
}
