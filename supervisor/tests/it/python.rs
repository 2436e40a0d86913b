//! The Python processes of `examples/python`, written from docs/protocol.md alone, in the stack through
//! `supervisor run --external ROLE`: `run.sh` makes its venv with the iceoryx2 package (PyPI), starts the
//! supervisor and the controller, and prints the run folder last. Lockstep is deterministic with the controller
//! and with the plant stub; realtime runs every cycle; the example's own unit tests pass.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, run_args, spawn_supervisor, stack_lock, supervisor_bin, timeout_for, RunOutput, TempDir,
};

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
    // Its commands that came in time were applied; every cycle it missed was covered by the gate or the drive
    // (how many it misses depends on how fast this machine runs Python: the measure is in docs/results.md).
    let t = &realtime.telemetry;
    let own = (0..t.len()).filter(|&row| t.gate_source(row) == "controller").count();
    assert!(own > 0, "no command of the Python controller was applied");
    for row in 0..t.len() {
        if t.gate_source(row) == "controller" {
            assert!(!t.get(row, "command_sent_us").is_empty(), "seq {row}: the gate passed a command that never came");
        }
    }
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

/// Runs the stack with `plant.py` as its external plant (the venv is run.sh's); returns the run folder.
fn run_with_python_plant(tmp: &TempDir, mode: &str, duration_s: f64, label: &str) -> RunOutput {
    let out = tmp.join(label);
    let extra = ["--preset", "paper", "--external", "plant"].map(String::from);
    let mut running = spawn_supervisor(tmp, label, run_args(&out, mode, duration_s, &extra), timeout_for(duration_s));
    let prefix = "external plant: connect with ";
    let started = Instant::now();
    let connect: Vec<String> = loop {
        let so_far = running.stdout_so_far();
        if let Some(line) = so_far.lines().find(|l| l.starts_with(prefix)) {
            break line.trim_start_matches(prefix).split(' ').map(str::to_owned).collect();
        }
        assert!(running.is_running() && started.elapsed() < Duration::from_secs(60), "no connect line:\n{so_far}");
        std::thread::sleep(Duration::from_millis(10));
    };
    let log = std::fs::File::create(tmp.join(&format!("{label}-plant.log"))).expect("plant log");
    let mut plant = Command::new(example_dir().join(".venv/bin/python"))
        .arg(example_dir().join("plant.py"))
        .args(&connect)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("starting plant.py");
    let finished = running.finish();
    let status = plant.wait().expect("plant.py");
    let plant_log = std::fs::read_to_string(tmp.join(&format!("{label}-plant.log"))).unwrap_or_default();
    finished.assert_success();
    assert!(status.success(), "plant.py exited with {status}:\n{plant_log}");
    assert!(plant_log.contains("plant.py: final at seq"), "plant.py did not end with the FINAL state:\n{plant_log}");
    assert_no_residue(label, finished.pid);
    RunOutput::read(&out)
}

/// The plant stub in Python keeps the clock of the chain: every cycle is recorded, the supervisor's controller
/// is in charge, no torque it applies is bad, and lockstep with it is deterministic.
#[test]
fn the_python_plant_runs_the_stack_and_is_deterministic_in_lockstep() {
    let _stack = stack_lock();
    let tmp = TempDir::new("python-plant");
    run_sh(&tmp, "lockstep", 0.5, "venv");
    let first = run_with_python_plant(&tmp, "lockstep", 2.0, "plant-lockstep-1");
    let second = run_with_python_plant(&tmp, "lockstep", 2.0, "plant-lockstep-2");
    let realtime = run_with_python_plant(&tmp, "realtime", 2.0, "plant-realtime");
    for run in [&first, &second, &realtime] {
        assert_eq!(run.count("records"), 2000);
        assert_eq!(run.count("lost_cycles"), 0);
        assert_eq!(run.count("dropped_malformed"), 0, "every state of the Python plant is well formed");
        assert_eq!(run.count("non_finite_applied"), 0);
        assert_eq!(run.value("external")[0]["process"], "plant");
    }
    for run in [&first, &second] {
        assert_eq!(run.count("hold_cycles"), 0);
        let t = &run.telemetry;
        assert!((0..t.len()).all(|row| t.source(row) == "controller"), "lockstep: a cycle not the controller's");
    }
    assert_eq!(first.text("trajectory_sha256"), second.text("trajectory_sha256"), "lockstep is deterministic");
    // Realtime: the plant's clock drove every cycle (above); the controller's torque reached the arm.
    let t = &realtime.telemetry;
    assert!((0..t.len()).any(|row| t.source(row) == "controller"), "the controller's torque never reached the arm");
}
