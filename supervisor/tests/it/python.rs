//! The Python controller of `examples/python`, written from docs/protocol.md alone, in the stack through
//! `supervisor run --external controller`: `run.sh` makes its venv with the iceoryx2 package (PyPI), starts the
//! supervisor and the controller, and prints the run folder last. Lockstep is deterministic with it; realtime
//! runs every cycle; the example's own unit tests pass.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::support::{assert_no_residue, stack_lock, supervisor_bin, RunOutput, TempDir};

fn example_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/python")
}

/// Runs `run.sh --mode MODE --duration S --out DIR`; returns the run folder it printed last.
fn run_sh(tmp: &TempDir, mode: &str, duration_s: f64, label: &str) -> PathBuf {
    let out = tmp.join(label);
    let output = Command::new(example_dir().join("run.sh"))
        .args(["--mode", mode, "--duration", &duration_s.to_string(), "--out", &out.display().to_string()])
        .env("SUPERVISOR", supervisor_bin())
        .current_dir(tmp.join(""))
        .output()
        .expect("running examples/python/run.sh");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "run.sh {mode}: {}\n--- stdout\n{stdout}\n--- stderr\n{stderr}", output.status);
    let last = stdout.lines().last().unwrap_or_default();
    assert_eq!(std::fs::canonicalize(last).ok(), std::fs::canonicalize(&out).ok(), "the last line: {stdout}");
    assert!(stderr.contains("controller.py: ready: run "), "{stderr}");
    out
}

#[test]
fn the_python_controller_runs_in_the_stack_and_is_deterministic_in_lockstep() {
    let _stack = stack_lock();
    let tmp = TempDir::new("python");
    let first = RunOutput::read(&run_sh(&tmp, "lockstep", 2.0, "lockstep-1"));
    let second = RunOutput::read(&run_sh(&tmp, "lockstep", 2.0, "lockstep-2"));
    for run in [&first, &second] {
        assert_eq!(run.count("records"), 2000);
        assert_eq!(run.count("lost_cycles"), 0);
        assert_eq!(run.count("invalid_commands"), 0, "every command of the Python controller passes the gate");
        assert_eq!(run.count("dropped_malformed"), 0);
        assert_eq!(run.count("hold_cycles"), 0);
        assert_eq!(run.value("external")[0]["process"], "controller");
    }
    assert_eq!(first.text("trajectory_sha256"), second.text("trajectory_sha256"), "lockstep is deterministic");

    let realtime = RunOutput::read(&run_sh(&tmp, "realtime", 2.0, "realtime"));
    assert_eq!(realtime.count("records"), 2000);
    assert_eq!(realtime.count("lost_cycles"), 0);
    assert_eq!(realtime.count("invalid_commands"), 0);
    assert_eq!(realtime.count("dropped_malformed"), 0);
    assert_eq!(realtime.count("non_finite_applied"), 0);
    // The controller was in charge: a cycle it missed on this VM is covered, but most are its own.
    let t = &realtime.telemetry;
    let own = (0..t.len()).filter(|&row| t.source(row) == "controller").count();
    assert!(own > 1900, "{own} of 2000 cycles applied the Python controller's torque");
    for run in [&first, &second, &realtime] {
        assert_no_residue("python", supervisor_pid(run));
    }
}

/// The pid of the supervisor that made the run (its last live status says).
fn supervisor_pid(run: &RunOutput) -> u32 {
    let text = std::fs::read_to_string(run.dir.join("status.json")).expect("status.json");
    let status: serde_json::Value = serde_json::from_str(&text).expect("status.json is JSON");
    status["pid"].as_u64().expect("status.json has the supervisor's pid") as u32
}

#[test]
fn the_python_examples_unit_tests_pass() {
    let _stack = stack_lock();
    let tmp = TempDir::new("python-unit");
    // run.sh makes the venv; its lockstep run is short.
    run_sh(&tmp, "lockstep", 0.5, "venv");
    let output = Command::new(example_dir().join(".venv/bin/python"))
        .args(["-m", "unittest"])
        .current_dir(example_dir())
        .output()
        .expect("python -m unittest");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{stderr}");
    assert!(stderr.contains("OK"), "{stderr}");
}
