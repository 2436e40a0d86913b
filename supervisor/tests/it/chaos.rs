//! `supervisor chaos`: random faults of every kind on every child in one realtime run, each episode checked
//! against the safety invariants. The run must pass on this noisy machine (the invariants are behaviour, not
//! latency), and the checker must fail a run that breaks a bound.

use crate::support::{assert_no_residue, run_supervisor, spawn_supervisor, stack_lock, test_seed, TempDir};

fn read_json(path: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn a_chaos_run_keeps_every_invariant_and_replays() {
    let _stack = stack_lock();
    let tmp = TempDir::new("chaos");
    let out = tmp.join("chaos");
    let seed = test_seed("chaos").to_string();
    let out_text = out.display().to_string();
    let args = ["chaos", "--duration", "20", "--rate", "60", "--seed", &seed, "--hostile", "1", "--out", &out_text];
    let mut running = spawn_supervisor(&tmp, "chaos", args, std::time::Duration::from_secs(180));
    // Each episode is checked while the run goes on: the first one's verdict is out long before the run ends
    // (it was injected in the first slot, 2-2.5 s in; the run lasts 20 s).
    let first_told = std::time::Instant::now();
    let told = loop {
        let so_far = running.stdout_so_far();
        if so_far.contains("chaos: episode 0 (") {
            break so_far;
        }
        assert!(running.is_running(), "the run ended before its first episode was told:\n{so_far}");
        assert!(first_told.elapsed().as_secs() < 120, "no episode told:\n{so_far}");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    assert!(!told.contains("stack run:"), "told only after the run:\n{told}");
    assert!(running.is_running(), "told only as the run ended:\n{told}");
    let finished = running.finish();
    assert_eq!(finished.status.code(), Some(0), "{}\n{}", finished.stdout, finished.stderr);
    assert!(finished.stdout.contains("chaos: PASS (0 violations"), "{}", finished.stdout);
    let told_lines = finished.stdout.lines().filter(|l| l.starts_with("chaos: episode ")).count();
    assert_eq!(told_lines, 16, "one verdict per episode:\n{}", finished.stdout);
    assert_no_residue("chaos", finished.pid);

    let chaos = read_json(&out.join("chaos.json"));
    let report = &chaos["report"];
    assert_eq!(chaos["passed"], serde_json::Value::Bool(true));
    // One fault per 1 s slot between the 2 s warm-up and the 2 s cool-down.
    assert_eq!(report["faults"].as_u64(), Some(16), "{report}");
    assert_eq!(report["lost_records"].as_u64(), Some(0));
    assert_eq!(report["cycles"].as_u64(), Some(20_000));
    let episodes = report["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 16);
    let table_count: u64 =
        report["table"].as_array().expect("table").iter().map(|r| r["count"].as_u64().unwrap()).sum();
    assert_eq!(table_count, 16, "the table by kind and target counts every episode once");
    for episode in episodes {
        assert!(episode["violations"].as_array().is_some_and(Vec::is_empty), "{episode}");
        let outcome = episode["outcome"].as_str().expect("outcome");
        assert!(["resumed", "no effect"].contains(&outcome) || outcome.starts_with("left dead"), "{episode}");
        // A kill always disturbs control, and the process is restarted.
        if episode["kind"] == "kill" {
            assert_eq!(outcome, "resumed", "{episode}");
            assert!(episode["restart_ms"].as_f64().is_some_and(|ms| ms > 0.0), "{episode}");
        }
        assert!(episode["max_error_rad"].as_f64().is_some_and(|e| e <= 0.05), "{episode}");
    }
    // The hostile window is checked as an episode of its own: its cycles, and its injector's report.
    let hostile = report["hostile"].as_array().expect("hostile windows");
    assert_eq!(hostile.len(), 1, "{report}");
    assert!(hostile[0]["sent"].as_u64().is_some_and(|n| n > 1000), "{}", hostile[0]);
    assert!(hostile[0]["cycles"].as_u64().is_some_and(|n| n >= 2900), "{}", hostile[0]);
    assert_eq!(hostile[0]["cycle_violations"].as_u64(), Some(0), "{}", hostile[0]);
    assert!(hostile[0]["violations"].as_array().is_some_and(Vec::is_empty), "{}", hostile[0]);
    assert!(finished.stdout.contains("chaos: hostile window 1 ("), "{}", finished.stdout);
    let csv = std::fs::read_to_string(out.join("chaos-episodes.csv")).expect("chaos-episodes.csv");
    assert_eq!(csv.lines().count(), 17, "a header and one line per episode");

    // The chaos run is a realtime run like any other: it replays bit for bit, its faults included.
    let replay = run_supervisor(
        &tmp,
        "replay",
        ["replay", &out.join("run").display().to_string()],
        std::time::Duration::from_secs(60),
    );
    assert_eq!(replay.status.code(), Some(0), "{}\n{}", replay.stdout, replay.stderr);
    let summary = read_json(&out.join("run").join("summary.json"));
    let sha = summary["trajectory_sha256"].as_str().expect("sha");
    assert!(replay.stdout.contains(&format!("identical  trajectory_sha256 {sha}")), "{}", replay.stdout);
}

/// A kill takes tens of milliseconds to resume from: a 1 ms bound on resume must fail every kill's episode,
/// name the invariant, and exit 1.
#[test]
fn a_chaos_run_that_breaks_a_bound_fails_and_names_it() {
    let _stack = stack_lock();
    let tmp = TempDir::new("chaos-bound");
    let out = tmp.join("chaos");
    let args = [
        "chaos",
        "--duration",
        "8",
        "--rate",
        "60",
        "--seed",
        "3",
        "--kinds",
        "kill",
        "--targets",
        "controller",
        "--resume-bound",
        "1",
        "--out",
        &out.display().to_string(),
    ];
    let finished = run_supervisor(&tmp, "chaos", args, std::time::Duration::from_secs(120));
    assert_eq!(finished.status.code(), Some(1), "{}\n{}", finished.stdout, finished.stderr);
    assert!(finished.stdout.contains("chaos: FAIL (4 violations"), "{}", finished.stdout);
    assert!(finished.stdout.contains("resume: control resumed"), "{}", finished.stdout);
    let chaos = read_json(&out.join("chaos.json"));
    assert_eq!(chaos["passed"], serde_json::Value::Bool(false));
    let episodes = chaos["report"]["episodes"].as_array().expect("episodes");
    assert_eq!(episodes.len(), 4);
    for episode in episodes {
        let invariants: Vec<&str> =
            episode["violations"].as_array().unwrap().iter().map(|v| v["invariant"].as_str().unwrap()).collect();
        assert_eq!(invariants, ["resume"], "{episode}");
    }
    assert_no_residue("chaos-bound", finished.pid);
}
