//! `supervisor run --external ROLE`: the supervisor does not launch that role's process, prints how to connect,
//! and gates the process started by hand like its own. The processes here are the stack's own binaries, started
//! by the test with the printed arguments, so that what is compared is the gating and the trust, not the laws.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, run_args, run_children, run_supervisor, spawn_supervisor, stack_lock, supervisor_bin,
    timeout_for, RunOutput, Running, StackRun, TempDir, CONTROLLER, FLAG_DEGRADED,
};

/// Waits for the supervisor's line saying how to connect the external `role`, and returns its arguments.
fn connect_args(running: &mut Running, role: &str) -> Vec<String> {
    let prefix = format!("external {role}: connect with ");
    let started = Instant::now();
    loop {
        let so_far = running.stdout_so_far();
        if let Some(line) = so_far.lines().find(|l| l.starts_with(&prefix)) {
            return line.trim_start_matches(&prefix).split(' ').map(str::to_owned).collect();
        }
        assert!(running.is_running(), "the supervisor ended before it said how to connect the {role}:\n{so_far}");
        assert!(started.elapsed() < Duration::from_secs(30), "no connect line for the {role}:\n{so_far}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Starts `{role}-proc`, from beside the supervisor, as a process the supervisor did not launch.
fn start_external(role: &str, args: &[String], log: &std::path::Path) -> Child {
    let binary = supervisor_bin().with_file_name(format!("{role}-proc"));
    let log = std::fs::File::create(log).expect("external process log");
    Command::new(binary)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap_or_else(|e| panic!("starting {role}-proc: {e}"))
}

/// Runs `supervisor run ... --external ROLE` for each of `roles`, each started by hand with the arguments the
/// supervisor prints, in the order it asks for them (observer, controller, plant). `comeback` names a role whose
/// first process is to be killed in the run: a second instance is started once it is gone (a plant with
/// `--resume`, to take its state back).
fn run_external(
    tmp: &TempDir,
    label: &str,
    mode: &str,
    duration_s: f64,
    extra: &[&str],
    roles: &[&str],
    comeback: Option<&str>,
) -> StackRun {
    let out = tmp.join(label);
    let mut args: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    for role in roles {
        args.extend(["--external".to_string(), role.to_string()]);
    }
    let mut running = spawn_supervisor(tmp, label, run_args(&out, mode, duration_s, &args), timeout_for(duration_s));
    let mut started: Vec<(String, Vec<String>, Child)> = Vec::new();
    for role in ["observer", "controller", "plant"].into_iter().filter(|r| roles.contains(r)) {
        let connect = connect_args(&mut running, role);
        assert!(connect.contains(&"--supervisor-pid".to_string()), "{connect:?}");
        let child = start_external(role, &connect, &tmp.join(&format!("{label}-{role}-1.log")));
        started.push((role.to_owned(), connect, child));
    }
    if let Some(role) = comeback {
        let (_, connect, first) = started.iter_mut().find(|(r, ..)| r == role).expect("the role comes back");
        let status = first.wait().expect("the first instance");
        assert!(!status.success(), "the first {role} was to be killed, but exited with {status}");
        let mut connect = connect.clone();
        if role == "plant" {
            connect.push("--resume".into());
        }
        let second = start_external(role, &connect, &tmp.join(&format!("{label}-{role}-2.log")));
        started.push((role.to_owned(), connect, second));
    }
    let finished = running.finish();
    finished.assert_success();
    for (role, _, child) in &mut started {
        let status = child.wait().expect("the external process");
        if comeback == Some(role.as_str()) && !status.success() {
            continue; // the killed instance
        }
        assert!(status.success(), "{label}: the external {role} exited with {status} at the run's end");
    }
    for role in roles {
        let adopted = format!("external {role}: pid ");
        assert!(
            finished.stdout.contains(&adopted) && finished.stdout.contains("announced itself"),
            "{}",
            finished.stdout
        );
    }
    // A death is told once, and the processes' exit on the run's final state is none.
    for role in roles {
        let gone = format!("external {role}: pid ");
        let told = finished.stderr.lines().filter(|l| l.starts_with(&gone) && l.contains(" is gone;")).count();
        let died = usize::from(comeback == Some(*role));
        assert_eq!(told, died, "{label}: the external {role}'s death told {told} times:\n{}", finished.stderr);
    }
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
    let run = run_external(
        &tmp,
        "kill",
        "realtime",
        5.0,
        &["--inject", "kill:controller@2s"],
        &["controller"],
        Some("controller"),
    );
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

/// In lockstep a stack whose three children are all started by hand gives the same cycles, bit for bit, as the
/// supervisor's own: each process trusts the others only once the supervisor has named them on its trust topic.
#[test]
fn every_role_external_in_lockstep_is_bit_identical_to_the_own() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-lockstep");
    let external = run_external(&tmp, "ext", "lockstep", 2.0, &[], &["plant", "observer", "controller"], None);
    let own_out = tmp.join("own");
    let own = run_supervisor(&tmp, "own", run_args(&own_out, "lockstep", 2.0, &[]), timeout_for(2.0));
    own.assert_success();
    let own = RunOutput::read(&own_out);
    assert_eq!(external.text("trajectory_sha256"), own.text("trajectory_sha256"));
    assert_eq!(external.value("external").as_array().map(Vec::len), Some(3), "{:?}", external.value("external"));
    assert_no_residue("external-lockstep", external.finished.pid);
}

/// Killed in the run, an external observer leaves the controller on its last estimate (degraded), and fresh
/// estimates come back once a new instance announces itself: the supervisor's controller trusts it.
#[test]
fn an_external_observer_that_dies_is_degraded_and_its_comeback_trusted() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-observer");
    let run =
        run_external(&tmp, "obs", "realtime", 5.0, &["--inject", "kill:observer@2s"], &["observer"], Some("observer"));
    let external = run.value("external").as_array().expect("external in summary.json").clone();
    assert_eq!(external[0]["process"], "observer");
    assert_eq!((external[0]["deaths"].as_u64(), external[0]["comebacks"].as_u64()), (Some(1), Some(1)), "{external:?}");
    let t = &run.telemetry;
    let killed = 2000;
    assert!((killed..killed + 200).any(|row| t.flags(row) & FLAG_DEGRADED != 0), "never degraded after the kill");
    // The new instance's estimates are taken: in the last second the controller runs on fresh estimates (an
    // untrusted observer would leave every cycle degraded; a late estimate on this VM leaves a few).
    let last_second = t.len() - 1000..t.len();
    let fresh = last_second.filter(|&row| t.flags(row) & FLAG_DEGRADED == 0).count();
    assert!(fresh >= 800, "only {fresh} of the last 1000 cycles on fresh estimates: the new observer is not trusted");
}

/// Killed in the run, an external plant stops the cycles (nothing to hold: the arm is the plant's); a new
/// instance started with --resume takes its state back from the supervisor and the arm goes on from where it
/// was: positions continuous, seq continuous, control resumed.
#[test]
fn an_external_plant_that_dies_resumes_from_its_checkpoint() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-plant");
    let run = run_external(&tmp, "plant", "realtime", 4.0, &["--inject", "kill:plant@1.5s"], &["plant"], Some("plant"));
    let external = run.value("external").as_array().expect("external in summary.json").clone();
    assert_eq!(external[0]["process"], "plant");
    assert_eq!((external[0]["deaths"].as_u64(), external[0]["comebacks"].as_u64()), (Some(1), Some(1)), "{external:?}");
    assert!(run.finished.stderr.contains("external plant: pid "), "{}", run.finished.stderr);
    let t = &run.telemetry;
    let decisions = std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv");
    let restored: usize = decisions
        .lines()
        .find(|l| l.contains("restore:plant@"))
        .and_then(|l| l.split(',').next()?.parse().ok())
        .expect("decisions.csv names the plant's resume");
    assert!(restored > 1000, "the plant resumed at seq {restored}, before it was killed");
    for joint in 1..=3 {
        let column = format!("p{joint}");
        let jump = (t.number(restored, &column) - t.number(restored - 1, &column)).abs();
        assert!(jump < 0.01, "joint {joint} jumped {jump} rad across the plant's restart (seq {restored})");
    }
    let last_second = t.len() - 1000..t.len();
    let controlled = last_second.filter(|&row| t.source(row) == CONTROLLER).count();
    assert!(controlled >= 900, "only {controlled} of the last 1000 cycles under the controller");
}

/// An external plant that does not come back ends the run after --external-timeout, and the report says why.
#[test]
fn an_external_plant_that_stays_away_ends_the_run_named() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-plant-gone");
    let out = tmp.join("gone");
    let extra = ["--inject", "kill:plant@1s", "--external", "plant", "--external-timeout", "1"].map(String::from);
    let mut running = spawn_supervisor(&tmp, "gone", run_args(&out, "realtime", 4.0, &extra), timeout_for(4.0));
    let connect = connect_args(&mut running, "plant");
    let mut plant = start_external("plant", &connect, &tmp.join("gone-plant.log"));
    let finished = running.finish();
    let _ = plant.wait();
    assert!(finished.stderr.contains("external plant: no new instance within 1.0 s"), "{}", finished.stderr);
    let summary = RunOutput::read(&out);
    let left = summary.value("left_dead");
    assert!(left.to_string().contains("did not come back within --external-timeout"), "{left}");
    assert_no_residue("external-plant-gone", finished.pid);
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
        ("--external", "supervisor", "invalid value 'supervisor' for '--external <ROLE>'"),
        ("--external-timeout", "0", "is not a number of seconds above 0"),
    ] {
        let finished = run_supervisor(&tmp, "bad", ["run", flag, value], Duration::from_secs(20));
        assert!(!finished.status.success());
        assert!(finished.stderr.contains(expected), "{flag} {value}: {}", finished.stderr);
    }
}

/// The supervisor killed: an external process gets no death signal, so it watches the supervisor's pid, stops
/// within a fraction of a second as a child does on SIGTERM, and the last process out leaves nothing behind.
#[test]
fn an_external_process_stops_when_the_supervisor_is_killed() {
    let _stack = stack_lock();
    let tmp = TempDir::new("external-orphan");
    let out = tmp.join("orphan");
    let extra = ["--external", "controller"].map(String::from);
    let mut running = spawn_supervisor(&tmp, "orphan", run_args(&out, "realtime", 30.0, &extra), timeout_for(30.0));
    let connect = connect_args(&mut running, "controller");
    let mut controller = start_external("controller", &connect, &tmp.join("orphan-controller.log"));
    let started = Instant::now();
    while !running.stdout_so_far().contains("announced itself") {
        assert!(started.elapsed() < Duration::from_secs(30), "not adopted:\n{}", running.stdout_so_far());
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_secs(1));
    running.signal(libc::SIGKILL);
    let supervisor_pid = running.pid();
    let _ = running.finish();
    let killed = Instant::now();
    let status = loop {
        if let Some(status) = controller.try_wait().expect("the external controller") {
            break status;
        }
        if killed.elapsed() > Duration::from_secs(5) {
            let _ = controller.kill();
            panic!("the external controller still runs 5 s after the supervisor was killed");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(status.success(), "the external controller exited with {status}");
    let log = std::fs::read_to_string(tmp.join("orphan-controller.log")).unwrap_or_default();
    assert!(log.contains("the supervisor is gone"), "{log}");
    // The supervisor's own children go on their death signal (the plant after holding 200 ms).
    while !run_children(supervisor_pid).is_empty() && killed.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_no_residue("external-orphan", supervisor_pid);
}
