//! MuJoCo as the stack's plant (`examples/mujoco`): an independent physics engine in the plant's place, through
//! `supervisor run --external plant`. `run.sh` makes its venv with `mujoco` and `iceoryx2` (PyPI) once, as the
//! Python example's does. MuJoCo's rigid-body model of each shipped arm is the stack's to rounding; lockstep with
//! it is deterministic and records every cycle; realtime records every cycle; a MuJoCo plant killed in the run is
//! held and comes back with `--resume` exactly where the dead one stopped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, run_args, spawn_supervisor, stack_lock, supervisor_bin, timeout_for, RunOutput, Running,
    StackRun, TempDir, CONTROLLER,
};

/// The largest relative error of MuJoCo's H, g, C q', tip pose and Jacobian against `supervisor model` that the
/// cross-check accepts (it measures ~1e-14: the same model, summed in another order).
const CROSSCHECK_TOLERANCE: f64 = 1e-10;
/// Realtime runs last less than `stack.rate_slip_seconds` (below).
const REALTIME_S: f64 = 2.5;

fn example_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/mujoco")
}

fn panda_scenario() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../control-scenario/scenarios/panda.toml").display().to_string()
}

/// The venv's interpreter, with `mujoco` and `iceoryx2` installed by `run.sh` (once per test binary).
fn venv_python() -> PathBuf {
    static VENV: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    VENV.get_or_init(|| {
        let output = Command::new(example_dir().join("run.sh"))
            .env("VENV_ONLY", "1")
            .stdin(Stdio::null())
            .output()
            .map_err(|e| format!("running examples/mujoco/run.sh: {e}"))?;
        if !output.status.success() {
            return Err(format!("run.sh could not make the venv: {}", String::from_utf8_lossy(&output.stderr)));
        }
        Ok(example_dir().join(".venv/bin/python"))
    })
    .clone()
    .unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn mujoco_has_the_stacks_rigid_body_model_of_each_shipped_arm() {
    let _stack = stack_lock(); // not a stack, but 60 `supervisor model` runs beside a realtime one would compete
    let python = venv_python();
    let crosscheck = |extra: &[&str]| {
        Command::new(&python)
            .arg(example_dir().join("crosscheck.py"))
            .args(["--json", "--states", "20"])
            .args(extra)
            .env("SUPERVISOR", supervisor_bin())
            .stdin(Stdio::null())
            .output()
            .expect("running crosscheck.py")
    };
    let output = crosscheck(&[]);
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "crosscheck.py: {}\n{stdout}\n{stderr}", output.status);
    let report: serde_json::Value = serde_json::from_str(&stdout).expect("crosscheck.py --json prints JSON");
    let results = report["results"].as_array().expect("results");
    let arms: Vec<(&str, u64)> =
        results.iter().map(|r| (r["scenario"].as_str().unwrap_or(""), r["joints"].as_u64().unwrap_or(0))).collect();
    assert_eq!(arms, [("paper", 3), ("ur5", 6), ("panda", 7)], "every shipped arm is checked");
    for result in results {
        for quantity in ["H", "g", "Cqd", "tip_position", "tip_rotation", "jacobian"] {
            let error = result["max_relative_error"][quantity].as_f64().expect("an error per quantity");
            assert!(
                error <= CROSSCHECK_TOLERANCE,
                "{}: MuJoCo's {quantity} is {error:e} off the stack's: {result}",
                result["scenario"]
            );
        }
    }
    // It fails when the models differ by more than the tolerance: no tolerance at all is exceeded by rounding.
    let strict = crosscheck(&["--tolerance", "0"]);
    assert_eq!(strict.status.code(), Some(1), "{}", String::from_utf8_lossy(&strict.stdout));

    let unit = Command::new(&python)
        .args(["-m", "unittest"])
        .current_dir(example_dir())
        .stdin(Stdio::null())
        .output()
        .expect("python -m unittest");
    let stderr = String::from_utf8_lossy(&unit.stderr);
    assert!(unit.status.success() && stderr.contains("OK"), "examples/mujoco's unit tests: {stderr}");
}

/// Runs `run.sh --scenario panda --mode MODE --duration S --out DIR`; returns what the run wrote.
fn run_sh(tmp: &TempDir, mode: &str, duration_s: f64, label: &str) -> RunOutput {
    venv_python();
    let out = tmp.join(label);
    let output = Command::new(example_dir().join("run.sh"))
        .args(["--scenario", "panda", "--mode", mode, "--duration", &duration_s.to_string()])
        .args(["--out", &out.display().to_string()])
        .env("SUPERVISOR", supervisor_bin())
        .current_dir(tmp.join(""))
        .stdin(Stdio::null())
        .output()
        .expect("running examples/mujoco/run.sh");
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "run.sh {mode}: {}\n--- stdout\n{stdout}\n--- stderr\n{stderr}", output.status);
    let last = stdout.lines().last().unwrap_or_default();
    assert_eq!(std::fs::canonicalize(last).ok(), std::fs::canonicalize(&out).ok(), "the last line: {stdout}");
    let plant_log = std::fs::read_to_string(out.join("logs/mujoco-plant.log")).unwrap_or_default();
    let cycles = (duration_s * 1000.0).round() as u64;
    assert!(plant_log.contains("MuJoCo 4.2.0"), "{plant_log}");
    assert!(plant_log.contains(&format!("final at seq {cycles};")), "the plant did not end on FINAL:\n{plant_log}");
    let run = RunOutput::read(&out);
    assert_no_residue(label, supervisor_pid(&run));
    run
}

/// The pid of the supervisor that made the run (its last live status says).
fn supervisor_pid(run: &RunOutput) -> u32 {
    let text = std::fs::read_to_string(run.dir.join("status.json")).expect("status.json");
    let status: serde_json::Value = serde_json::from_str(&text).expect("status.json is JSON");
    status["pid"].as_u64().expect("status.json has the supervisor's pid") as u32
}

/// Every cycle of a run of `cycles` is in the record, from the MuJoCo plant, well formed and finite.
fn assert_every_cycle(run: &RunOutput, cycles: u64, label: &str) {
    assert_eq!(run.count("records"), cycles, "{label}: records");
    assert_eq!(run.count("lost_cycles"), 0, "{label}: lost cycles");
    assert_eq!(run.count("dropped_malformed"), 0, "{label}: every state of the MuJoCo plant is well formed");
    assert_eq!(run.count("non_finite_applied"), 0, "{label}");
    assert_eq!(run.count("n_joints"), 7, "{label}: the Panda's 7 joints");
    assert_eq!(run.value("external")[0]["process"], "plant", "{label}");
    assert_eq!(run.telemetry.len() as u64, cycles, "{label}: telemetry rows");
    run.telemetry.assert_seq_continuous(label);
    run.telemetry.assert_applied_torque_finite(label);
}

#[test]
fn the_mujoco_plant_runs_the_panda_deterministically_in_lockstep_and_every_cycle_in_realtime() {
    let _stack = stack_lock();
    let tmp = TempDir::new("mujoco");
    let first = run_sh(&tmp, "lockstep", 2.0, "lockstep-1");
    let second = run_sh(&tmp, "lockstep", 2.0, "lockstep-2");
    for (run, label) in [(&first, "lockstep-1"), (&second, "lockstep-2")] {
        assert_every_cycle(run, 2000, label);
        assert_eq!(run.count("hold_cycles"), 0, "{label}");
        let t = &run.telemetry;
        assert!((0..t.len()).all(|row| t.source(row) == CONTROLLER), "{label}: a cycle not the controller's");
    }
    assert_eq!(first.text("trajectory_sha256"), second.text("trajectory_sha256"), "lockstep is deterministic");
    // Every state is one step of MuJoCo's Euler integrator from the one before (q_(k+1) = q_k + dt q'_(k+1)).
    assert_semi_implicit(&first.telemetry, 1..2000, "lockstep-1");

    // Realtime runs here are shorter than `stack.rate_slip_seconds` (3 s): the late wake-ups of a Python process
    // on a loaded machine, which the contract covers (the grid slips, the gate repeats or holds), are counted,
    // but do not end the run as "this machine cannot hold 1000 Hz".
    let realtime = run_sh(&tmp, "realtime", REALTIME_S, "realtime");
    let cycles = (REALTIME_S * 1000.0) as u64;
    assert_every_cycle(&realtime, cycles, "realtime");
    let t = &realtime.telemetry;
    let controlled = (0..t.len()).filter(|&row| t.source(row) == CONTROLLER).count() as u64;
    assert!(controlled > cycles * 2 / 3, "only {controlled} of {cycles} cycles applied the controller's torque");
}

/// Each row in `rows` is one MuJoCo Euler step from the row before: p_k - p_(k-1) = dt dp_k on every joint.
fn assert_semi_implicit(t: &crate::support::Telemetry, rows: std::ops::Range<usize>, label: &str) {
    let dt = 0.001;
    for row in rows {
        for joint in 1..=7 {
            let (p, dp) = (format!("p{joint}"), format!("dp{joint}"));
            let step = t.number(row, &p) - t.number(row - 1, &p);
            let off = (step - dt * t.number(row, &dp)).abs();
            assert!(off < 1e-12, "{label}: seq {row}: joint {joint} moved {step} rad, not dt q' ({off:e} off)");
        }
    }
}

/// A MuJoCo plant started by the test, killed if the test fails before it ends.
struct Plant {
    child: Option<Child>,
    log: PathBuf,
}

impl Plant {
    fn start(connect: &[String], extra: &[&str], log: PathBuf) -> Self {
        let file = std::fs::File::create(&log).expect("the plant's log");
        let child = Command::new(venv_python())
            .arg(example_dir().join("mujoco_plant.py"))
            .args(connect)
            .args(extra)
            .arg("--supervisor-bin")
            .arg(supervisor_bin())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .expect("starting mujoco_plant.py");
        Self { child: Some(child), log }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits for the exit (at most `within`).
    fn wait(&mut self, within: Duration) -> ExitStatus {
        let child = self.child.as_mut().expect("not waited for twice");
        let started = Instant::now();
        loop {
            if let Some(status) = child.try_wait().expect("waiting for mujoco_plant.py") {
                self.child = None;
                return status;
            }
            assert!(started.elapsed() < within, "mujoco_plant.py still runs after {within:?}:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Plant {
    /// SIGINT (the plant drops its ports and exits), then SIGKILL after 2 s.
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            // SAFETY: kill with the pid of a child this test owns and has not reaped.
            unsafe {
                libc::kill(child.id() as libc::pid_t, libc::SIGINT);
            }
            let until = Instant::now() + Duration::from_secs(2);
            while matches!(child.try_wait(), Ok(None)) && Instant::now() < until {
                std::thread::sleep(Duration::from_millis(10));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Waits for the supervisor's line saying how to connect the external plant, and returns its arguments.
fn connect_args(running: &mut Running) -> Vec<String> {
    let prefix = "external plant: connect with ";
    let started = Instant::now();
    loop {
        let so_far = running.stdout_so_far();
        if let Some(line) = so_far.lines().find(|l| l.starts_with(prefix)) {
            return line.trim_start_matches(prefix).split(' ').map(str::to_owned).collect();
        }
        assert!(running.is_running(), "the supervisor ended before it said how to connect the plant:\n{so_far}");
        assert!(started.elapsed() < Duration::from_secs(60), "no connect line for the plant:\n{so_far}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Killed in the run (SIGKILL from the supervisor's `--inject kill:plant@1s`), the MuJoCo plant leaves the arm
/// as it was; the supervisor does not restart an external process, so the test starts a second one with
/// `--resume`, as `supervisor run` tells: it takes the dead one's checkpoint (MuJoCo's qpos, qvel, act and time)
/// and its first step is the one the dead plant would have taken, then control resumes.
#[test]
fn a_killed_mujoco_plant_comes_back_with_resume_where_it_stopped() {
    let _stack = stack_lock();
    venv_python();
    let tmp = TempDir::new("mujoco-kill");
    let out = tmp.join("kill");
    let duration_s = 2.8; // under `stack.rate_slip_seconds`, as REALTIME_S
    let extra = ["--scenario", &panda_scenario(), "--external", "plant", "--inject", "kill:plant@1s"].map(String::from);
    let mut running =
        spawn_supervisor(&tmp, "kill", run_args(&out, "realtime", duration_s, &extra), timeout_for(duration_s));
    let connect = connect_args(&mut running);
    let mut first = Plant::start(&connect, &[], tmp.join("plant-1.log"));
    let status = first.wait(Duration::from_secs(60));
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&status),
        Some(libc::SIGKILL),
        "the first plant was to be killed, but exited with {status}:\n{}",
        first.log()
    );
    let mut second = Plant::start(&connect, &["--resume"], tmp.join("plant-2.log"));
    let finished = running.finish();
    let status = second.wait(Duration::from_secs(30));
    finished.assert_success();
    assert!(status.success(), "the second plant exited with {status}:\n{}", second.log());
    let log = second.log();
    assert!(log.contains("(resumed)") && log.contains("final at seq 2800;"), "{log}");
    let run = StackRun { out: RunOutput::read(&out), finished };
    run.assert_complete(duration_s);

    let external = run.value("external")[0].clone();
    assert_eq!(external["process"], "plant");
    assert_eq!((external["deaths"].as_u64(), external["comebacks"].as_u64()), (Some(1), Some(1)), "{external}");
    assert_eq!(run.count("restarts.plant"), 0, "an external process is never restarted by the supervisor");
    let decisions = std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv");
    let restored: usize = decisions
        .lines()
        .find(|l| l.contains("restore:plant@"))
        .and_then(|l| l.split(',').next()?.parse().ok())
        .expect("decisions.csv names the plant's resume");
    assert!((900..1500).contains(&restored), "the plant resumed at seq {restored}; it was killed at 1 s");
    // The arm went on from where it was, exactly: the first states after the resume are each one MuJoCo step from
    // the state before, as every other state is.
    let t = &run.telemetry;
    assert_semi_implicit(t, restored - 1..restored + 2, "kill");
    for row in restored - 1..restored + 2 {
        for joint in 1..=7 {
            let column = format!("dp{joint}");
            let jump = (t.number(row, &column) - t.number(row - 1, &column)).abs();
            assert!(jump < 0.05, "joint {joint}'s velocity jumped {jump} rad/s at seq {row}, across the resume");
        }
    }
    // Control is back: the last 800 cycles are the controller's.
    let last = t.len() - 800..t.len();
    let controlled = last.filter(|&row| t.source(row) == CONTROLLER).count();
    assert!(controlled >= 700, "only {controlled} of the last 800 cycles under the controller");
    assert_no_residue("mujoco-kill", run.finished.pid);
}
