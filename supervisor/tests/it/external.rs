//! `supervisor run --external controller`: the supervisor does not launch the controller, prints how to connect,
//! and gates the process started by hand like its own. The process here is controller-proc itself, started by
//! the test with the printed arguments, so that what is compared is the gating and not the law.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, run_args, run_supervisor, spawn_supervisor, stack_lock, supervisor_bin, timeout_for, RunOutput,
    Running, StackRun, TempDir,
};

/// Waits for the supervisor's line saying how to connect the external controller, and returns its arguments.
fn connect_args(running: &mut Running) -> Vec<String> {
    let started = Instant::now();
    loop {
        let so_far = running.stdout_so_far();
        if let Some(line) = so_far.lines().find(|l| l.starts_with("external controller: connect with ")) {
            return line
                .trim_start_matches("external controller: connect with ")
                .split(' ')
                .map(str::to_owned)
                .collect();
        }
        assert!(running.is_running(), "the supervisor ended before it said how to connect:\n{so_far}");
        assert!(started.elapsed() < Duration::from_secs(30), "no connect line:\n{so_far}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Starts controller-proc, from beside the supervisor, as a process the supervisor did not launch.
fn start_controller(args: &[String], log: &std::path::Path) -> Child {
    let binary = supervisor_bin().with_file_name("controller-proc");
    let log = std::fs::File::create(log).expect("controller log");
    Command::new(binary)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("starting controller-proc")
}

/// Runs `supervisor run ... --external controller` with controller-proc started by hand; `restart`
/// starts a second instance once the first is gone.
fn run_external(tmp: &TempDir, label: &str, mode: &str, duration_s: f64, extra: &[&str], restart: bool) -> StackRun {
    let out = tmp.join(label);
    let mut args: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    args.extend(["--external".to_string(), "controller".to_string()]);
    let mut running = spawn_supervisor(tmp, label, run_args(&out, mode, duration_s, &args), timeout_for(duration_s));
    let connect = connect_args(&mut running);
    assert!(connect.contains(&"--supervisor-pid".to_string()), "{connect:?}");
    let mut first = start_controller(&connect, &tmp.join(&format!("{label}-controller-1.log")));
    let mut second = None;
    if restart {
        let status = first.wait().expect("the first controller");
        assert!(!status.success(), "the first controller was to be killed, but exited with {status}");
        second = Some(start_controller(&connect, &tmp.join(&format!("{label}-controller-2.log"))));
    }
    let finished = running.finish();
    finished.assert_success();
    let status = match second.as_mut() {
        Some(second) => second.wait(),
        None => first.wait(),
    }
    .expect("the controller");
    assert!(status.success(), "{label}: the external controller exited with {status} at the run's end");
    assert!(
        finished.stdout.contains("external controller: pid ") && finished.stdout.contains("announced itself"),
        "{}",
        finished.stdout
    );
    let run = StackRun { out: RunOutput::read(&out), finished };
    run.assert_complete(duration_s);
    run
}

/// Killed in the run, the external controller is held within its cycle like the supervisor's own; it is not
/// restarted, and control resumes once a new instance announces itself.
#[test]
fn an_external_controller_is_gated_held_when_it_dies_and_adopted_again() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external");
    let run = run_external(&tmp, "kill", "realtime", 5.0, &["--inject", "kill:controller@2s"], true);
    let external = run.value("external").as_array().expect("external in summary.json").clone();
    assert_eq!(external.len(), 1, "{external:?}");
    assert_eq!(external[0]["process"], "controller");
    assert_eq!(external[0]["deaths"].as_u64(), Some(1), "{external:?}");
    assert_eq!(external[0]["comebacks"].as_u64(), Some(1), "{external:?}");
    assert_eq!(run.count("restarts.controller"), 0, "an external process is never restarted by the supervisor");
    let fault = &run.faults()[0];
    assert!(fault["resume_ms"].as_f64().is_some(), "control resumed with the new instance: {fault}");
    assert!(fault["hold_cycles"].as_u64().is_some_and(|n| n > 0), "{fault}");
    assert!(fault["restart_ms"].is_null(), "{fault}");
    // Every cycle without the command was held or repeated in that cycle: never the controller's torque.
    let t = &run.telemetry;
    let decisions = std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv");
    let mut missing = 0;
    for line in decisions.lines().filter(|l| l.contains("no_command") || l.contains("command_late")) {
        let row = t.row_of(line.split(',').next().unwrap().parse().unwrap());
        missing += 1;
        assert!(t.gate_source(row) != "controller" && t.source(row) != "controller", "{line}");
    }
    assert!(missing > 0, "the kill cost no cycle its command");
}

/// In lockstep the external controller gives the same cycles, bit for bit, as the supervisor's own controller.
#[test]
fn an_external_controller_in_lockstep_is_bit_identical_to_the_own() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-lockstep");
    let external = run_external(&tmp, "ext", "lockstep", 2.0, &[], false);
    let own_out = tmp.join("own");
    let own = run_supervisor(&tmp, "own", run_args(&own_out, "lockstep", 2.0, &[]), timeout_for(2.0));
    own.assert_success();
    let own = RunOutput::read(&own_out);
    assert_eq!(external.text("trajectory_sha256"), own.text("trajectory_sha256"));
    assert_no_residue("external-lockstep", external.finished.pid);
}

/// Nothing announces itself: the run ends with an error that says what to do, and leaves nothing behind.
#[test]
fn an_external_controller_that_never_comes_is_named_after_the_timeout() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-timeout");
    let out = tmp.join("run");
    let extra = ["--external", "controller", "--external-timeout", "0.5"].map(String::from);
    let finished = run_supervisor(&tmp, "timeout", run_args(&out, "realtime", 2.0, &extra), timeout_for(2.0));
    assert!(!finished.status.success());
    assert!(
        finished.stderr.contains("external controller: no process announced itself within 0.5 s"),
        "{}",
        finished.stderr
    );
    assert_no_residue("external-timeout", finished.pid);
    for (flag, value, expected) in [
        ("--external", "plant", "--external plant: only the controller can be external"),
        ("--external-timeout", "0", "is not a number of seconds above 0"),
    ] {
        let finished = run_supervisor(&tmp, "bad", ["run", flag, value], Duration::from_secs(20));
        assert!(!finished.status.success());
        assert!(finished.stderr.contains(expected), "{flag} {value}: {}", finished.stderr);
    }
}
