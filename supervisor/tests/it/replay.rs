//! `supervisor replay` re-executes realtime runs bit for bit (faults of every kind on each child, restores from
//! checkpoints included), catches a tampered record at the cycle it was changed, refuses a run of an older
//! format, and stops at `--until` with every stage's state.

use std::path::Path;
use std::time::Duration;

use crate::support::{run_stack, run_supervisor, stack_lock, Finished, RunOutput, Telemetry, TempDir};

fn args(extra: &[&str]) -> Vec<String> {
    extra.iter().map(|s| s.to_string()).collect()
}

fn replay(tmp: &TempDir, label: &str, run_dir: &Path, extra: &[&str]) -> Finished {
    let mut args = vec!["replay".to_string(), run_dir.display().to_string()];
    args.extend(extra.iter().map(|s| s.to_string()));
    run_supervisor(tmp, label, args, Duration::from_secs(120))
}

/// The replay says `identical` with the run's own trajectory hash, and its record applies the same torques with
/// the same sources, cycle by cycle (read here from the replay's telemetry, not from its verdict).
pub fn assert_replays_identically(tmp: &TempDir, label: &str, run: &RunOutput) {
    let replayed = replay(tmp, &format!("{label}-replay"), &run.dir, &[]);
    replayed.assert_success();
    let sha = run.text("trajectory_sha256");
    assert!(
        replayed.stdout.contains(&format!("identical  trajectory_sha256 {sha}")),
        "{label}: the replay is not identical to the run's {sha}:\n{}\n{}",
        replayed.stdout,
        replayed.stderr
    );
    let ours = Telemetry::read(&run.dir.join("replay/telemetry.csv"));
    assert_eq!(ours.len(), run.telemetry.len(), "{label}: replayed cycles");
    let mut columns = run.telemetry.joint_columns("tau");
    columns.extend(["source".to_string(), "gate_source".to_string()]);
    for row in 0..ours.len() {
        for column in &columns {
            assert_eq!(
                ours.get(row, column),
                run.telemetry.get(row, column),
                "{label}: cycle {row}: {column} replayed differs from the run's"
            );
        }
    }
}

fn decisions(run: &RunOutput) -> String {
    std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv")
}

/// The decision lines of a run: (seq, tokens).
fn decision_lines(run: &RunOutput) -> Vec<(usize, Vec<String>)> {
    decisions(run)
        .lines()
        .filter(|l| !l.starts_with('#') && *l != "seq,decisions")
        .map(|l| {
            let (seq, tokens) = l.split_once(',').expect("SEQ,DECISIONS");
            (seq.parse().expect("seq"), tokens.split_whitespace().map(str::to_owned).collect())
        })
        .collect()
}

/// What the record must show in every cycle the run's timing decided: a command that did not reach the gate in
/// time is covered in that same cycle (repeated or held, never applied), a drive without its command falls back
/// itself, an injected NaN torque is never applied, and a restarted observer's first estimates are fresh again.
/// The plant's position follows its Euler step p_k = p_(k-1) + dt p'_(k-1) in every cycle, across a plant
/// restart too: a restarted plant resumed exactly where the old one stopped.
fn assert_decided_cycles_are_covered(label: &str, run: &RunOutput) {
    let t = &run.telemetry;
    let fallback = |source: &str| source == "repeat_last" || source.starts_with("hold") || source == "plant_watchdog";
    for (seq, tokens) in decision_lines(run) {
        let has = |name: &str| tokens.iter().any(|t| t == name);
        if has("no_command") || has("command_late") {
            assert!(
                fallback(t.gate_source(seq)),
                "{label}: cycle {seq} ({tokens:?}): the gate's {}",
                t.gate_source(seq)
            );
            assert_ne!(t.source(seq), "controller", "{label}: cycle {seq} ({tokens:?}) applied a command it lacked");
        }
        if has("plant_fallback") {
            assert!(
                ["repeat_last", "plant_watchdog"].contains(&t.source(seq)),
                "{label}: cycle {seq}: the drive had no command but applied {}",
                t.source(seq)
            );
        }
        if has("nan:controller") && !has("command_late") && !has("no_command") {
            assert_eq!(t.gate_source(seq), "hold_invalid", "{label}: cycle {seq}: a NaN torque must be held on");
        }
        if let Some(restore) = tokens.iter().find(|t| t.starts_with("restore:observer@")) {
            let fresh = (seq..t.len().min(seq + 100))
                .find(|&row| t.gate_source(row) == "controller" && t.flags(row) & crate::support::FLAG_DEGRADED == 0);
            assert!(fresh.is_some(), "{label}: no fresh estimate within 100 cycles of {restore} at cycle {seq}");
        }
    }
    let dt: f64 = run.scenario_value("run", "dt").parse().expect("run.dt");
    let (p, dp) = (t.joint_columns("p"), t.joint_columns("dp"));
    for row in 1..t.len() {
        for (p_name, dp_name) in p.iter().zip(&dp) {
            let (before, rate, now) = (t.number(row - 1, p_name), t.number(row - 1, dp_name), t.number(row, p_name));
            if before.is_finite() && now.is_finite() {
                assert_eq!(
                    now,
                    before + rate * dt,
                    "{label}: cycle {row}: {p_name} is not the Euler step from {}",
                    row - 1
                );
            }
        }
    }
}

#[test]
fn realtime_runs_with_faults_of_every_kind_replay_bit_for_bit() {
    let _stack = stack_lock();
    let tmp = TempDir::new("replay-faults");
    // Every kind on each child (the plant is the clock: it takes no `late`), each run long enough for a restart.
    let cases: [(&str, &[&str]); 3] = [
        ("plant", &["--inject", "kill:plant@1s", "--inject", "stall:plant@2.5s+30ms", "--inject", "nan:plant@4s"]),
        (
            "observer",
            &[
                "--inject",
                "kill:observer@1s",
                "--inject",
                "stall:observer@2.5s+40ms",
                "--inject",
                "nan:observer@4s",
                "--inject",
                "late:observer@4.5s+700us",
            ],
        ),
        (
            "controller",
            &[
                "--inject",
                "kill:controller@1s",
                "--inject",
                "stall:controller@2.5s+40ms",
                "--inject",
                "nan:controller@4s",
                "--inject",
                "late:controller@4.5s+700us",
            ],
        ),
    ];
    for (target, extra) in cases {
        let run = run_stack(&tmp, target, "realtime", 5.5, &args(extra));
        let text = decisions(&run);
        assert!(
            text.contains(&format!("restore:{target}@")),
            "{target}: the kill should have restarted the {target} from its checkpoint:\n{text}"
        );
        assert_decided_cycles_are_covered(target, &run);
        assert_replays_identically(&tmp, target, &run);
    }
    // Lockstep decides nothing but the faults' values: its replay is the offline computation.
    let run = run_stack(
        &tmp,
        "lockstep",
        "lockstep",
        3.0,
        &args(&["--inject", "nan:controller@1s", "--inject", "nan:plant@2s"]),
    );
    assert_replays_identically(&tmp, "lockstep", &run);
}

/// Copies the files a replay reads into `to`.
fn copy_run(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("copy folder");
    for name in ["scenario.toml", "summary.json", "telemetry.csv", "decisions.csv"] {
        std::fs::copy(from.join(name), to.join(name)).unwrap_or_else(|e| panic!("copying {name}: {e}"));
    }
}

/// Rewrites `file` of `dir` through `edit`.
fn edit(dir: &Path, file: &str, edit: impl FnOnce(String) -> String) {
    let path = dir.join(file);
    let text = std::fs::read_to_string(&path).expect("read");
    std::fs::write(&path, edit(text)).expect("write");
}

#[test]
fn a_tampered_record_is_caught_at_its_cycle_and_an_older_format_is_refused() {
    let _stack = stack_lock();
    let tmp = TempDir::new("replay-tamper");
    let run = run_stack(&tmp, "run", "realtime", 3.0, &args(&["--inject", "kill:controller@1s"]));

    // One applied torque changed in its last bit.
    let tampered = tmp.join("torque");
    copy_run(&run.dir, &tampered);
    let seq = 2000;
    let recorded = run.telemetry.number(seq, "tau2");
    let changed = f64::from_bits(recorded.to_bits() + 1);
    edit(&tampered, "telemetry.csv", |text| {
        let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
        let column = lines[0].split(',').position(|c| c == "tau2").expect("tau2");
        let mut fields: Vec<String> = lines[seq + 1].split(',').map(str::to_owned).collect();
        fields[column] = changed.to_string();
        lines[seq + 1] = fields.join(",");
        lines.join("\n") + "\n"
    });
    let out = replay(&tmp, "torque-replay", &tampered, &[]);
    assert_eq!(out.status.code(), Some(1), "a diverging replay exits 1:\n{}", out.stdout);
    assert!(
        out.stdout.contains(&format!("diverged at cycle {seq}, tau2: recorded {changed}, replayed {recorded}")),
        "{}",
        out.stdout
    );

    // A decision removed: the cycle it described is replayed as nominal and differs right there.
    let tampered = tmp.join("decision");
    copy_run(&run.dir, &tampered);
    let text = decisions(&run);
    let line = text.lines().find(|l| l.contains("no_command")).expect("the kill left cycles without a command");
    let removed: u64 = line.split(',').next().and_then(|s| s.parse().ok()).expect("seq");
    edit(&tampered, "decisions.csv", |text| text.replacen(&format!("{line}\n"), "", 1));
    let out = replay(&tmp, "decision-replay", &tampered, &[]);
    assert_eq!(out.status.code(), Some(1), "{}", out.stdout);
    assert!(out.stdout.contains(&format!("diverged at cycle {removed}, ")), "{}", out.stdout);

    // A run of another format, and one recorded before decisions existed.
    let older = tmp.join("older");
    copy_run(&run.dir, &older);
    edit(&older, "decisions.csv", |text| text.replacen("format 1", "format 0", 1));
    let out = replay(&tmp, "older-replay", &older, &[]);
    assert_eq!(out.status.code(), Some(2), "{}", out.stderr);
    assert!(out.stderr.contains("decisions format 0; this build replays format 1"), "{}", out.stderr);
    std::fs::remove_file(older.join("decisions.csv")).expect("remove");
    let out = replay(&tmp, "oldest-replay", &older, &[]);
    assert_eq!(out.status.code(), Some(2), "{}", out.stderr);
    assert!(out.stderr.contains("recorded without decisions"), "{}", out.stderr);
}

#[test]
fn replay_until_a_cycle_writes_every_stage_state() {
    let _stack = stack_lock();
    let tmp = TempDir::new("replay-until");
    let run = run_stack(&tmp, "run", "realtime", 2.0, &args(&["--inject", "kill:observer@0.5s"]));
    let out_dir = tmp.join("post-mortem");
    let seq = 1234u64;
    let out = replay(&tmp, "until", &run.dir, &["--until", &seq.to_string(), "--out", &out_dir.display().to_string()]);
    out.assert_success();
    assert!(out.stdout.contains(&format!("stopped after cycle {seq}")), "{}", out.stdout);
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join(format!("state-{seq}.json"))).expect("state file"))
            .expect("json");
    assert_eq!(state["after_cycle"], seq);
    // The plant's state after cycle k is x_(k+1), which the run recorded in the next row.
    let next = seq as usize + 1;
    for (j, column) in run.telemetry.joint_columns("p").iter().enumerate() {
        assert_eq!(state["plant"]["position"][j].as_f64(), Some(run.telemetry.number(next, column)), "{column}");
    }
    assert!(state["controller"]["estimate_seq"].as_u64().is_some_and(|s| s <= seq), "{state}");
    let out = replay(&tmp, "beyond", &run.dir, &["--until", "999999", "--out", &out_dir.display().to_string()]);
    assert_eq!(out.status.code(), Some(2), "{}", out.stderr);
    assert!(out.stderr.contains("--until 999999: the run has only cycles 0 to 1999"), "{}", out.stderr);
}
