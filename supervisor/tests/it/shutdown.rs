//! Ending a run leaves nothing behind: not at its end, not on SIGINT or SIGTERM, and not when the supervisor
//! itself is SIGKILLed (then the children stop on their own and the last one out cleans up). A run killed as a
//! whole leaves its shared memory and root folder to `supervisor clean`.

use std::time::{Duration, Instant};

use crate::support::{
    is_alive, residue_after, run_args, run_children, run_residue, run_stack, spawn_supervisor, stack_lock,
    supervisor_bin, timeout_for, GroupGuard, RunOutput, Running, TempDir,
};

/// Waits until `pid` has exited (reaped or a zombie) or `within` has passed.
fn exited_within(pid: u32, within: Duration) -> bool {
    let until = Instant::now() + within;
    while is_alive(pid) {
        if Instant::now() >= until {
            return false;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    true
}

/// Waits until the run's children are all up (or fails after `within`).
fn wait_for_children(supervisor_pid: u32, within: Duration) -> Vec<(u32, String)> {
    let until = Instant::now() + within;
    loop {
        let children = run_children(supervisor_pid);
        if children.len() == 3 {
            return children;
        }
        assert!(Instant::now() < until, "the run's three children did not start within {within:?}: {children:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A 10 s realtime run in `tmp`'s folder `run`, 1.5 s in (the children start within a few hundred ms of the
/// supervisor): the supervisor, the guard of its process group, and its three children.
fn a_run_under_way(tmp: &TempDir) -> (Running, GroupGuard, Vec<(u32, String)>) {
    let running = spawn_supervisor(tmp, "run", run_args(&tmp.join("run"), "realtime", 10.0, &[]), timeout_for(10.0));
    let group = GroupGuard(running.pid());
    let children = wait_for_children(running.pid(), Duration::from_secs(10));
    std::thread::sleep(Duration::from_millis(1500));
    (running, group, children)
}

#[test]
fn a_clean_shutdown_leaves_nothing_behind() {
    // (case, mode, duration, a signal sent to the supervisor mid-run).
    let cases: [(&str, &str, f64, Option<i32>); 4] = [
        ("end-of-lockstep", "lockstep", 2.0, None),
        ("end-of-realtime", "realtime", 1.5, None),
        ("sigint", "realtime", 10.0, Some(libc::SIGINT)),
        ("sigterm", "realtime", 10.0, Some(libc::SIGTERM)),
    ];
    let _stack = stack_lock();
    for (label, mode, duration_s, signal) in cases {
        let tmp = TempDir::new(label);
        match signal {
            // run_stack checks the record, the residue and that no child outlived the supervisor.
            None => drop(run_stack(&tmp, label, mode, duration_s, &[])),
            Some(signal) => {
                let out = tmp.join(label);
                let running = spawn_supervisor(&tmp, label, run_args(&out, mode, duration_s, &[]), timeout_for(2.0));
                let pid = running.pid();
                let _group = GroupGuard(pid);
                let children = wait_for_children(pid, Duration::from_secs(10));
                std::thread::sleep(Duration::from_millis(1000));
                running.signal(signal);
                let finished = running.finish();
                finished.assert_success();
                let run = RunOutput::read(&out);
                let records = run.count("records");
                assert!(records > 0 && records < 10_000, "{label}: {records} cycles recorded before the stop");
                run.telemetry.assert_seq_continuous(label);
                assert_eq!(run.count("non_finite_applied"), 0, "{label}");
                for (child, name) in &children {
                    assert!(!is_alive(*child), "{label}: {name} ({child}) outlived the supervisor");
                }
                let left = run_residue(pid);
                assert!(left.is_empty(), "{label}: left behind: {left:?}");
            }
        }
    }
}

#[test]
fn killing_the_supervisor_stops_every_child_and_leaves_nothing_behind() {
    let _stack = stack_lock();
    let tmp = TempDir::new("kill-supervisor");
    let (running, _group, children) = a_run_under_way(&tmp);
    let pid = running.pid();
    let out = tmp.join("run");
    assert!(!run_residue(pid).is_empty(), "the running stack has no shared memory under /dev/shm: wrong prefix?");
    running.signal(libc::SIGKILL);
    let finished = running.finish();
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&finished.status),
        Some(libc::SIGKILL),
        "the supervisor was not killed"
    );
    let killed_at = Instant::now();
    for (child, name) in &children {
        assert!(
            exited_within(*child, Duration::from_secs(2).saturating_sub(killed_at.elapsed())),
            "{name} ({child}) still running 2 s after the supervisor was killed"
        );
    }
    let left = residue_after(pid, Duration::from_secs(2));
    assert!(left.is_empty(), "2 s after the supervisor's death the run left {} entries behind: {left:?}", left.len());
    let plant_log = std::fs::read_to_string(out.join("logs/plant.log")).expect("logs/plant.log");
    assert!(
        plant_log.contains("supervisor is gone"),
        "the plant's log does not say the supervisor is gone:\n{plant_log}"
    );
    // Before it exits, the plant's drive holds the arm on its own: the last command repeated while the policy
    // allows, then the hold, never nothing.
    let held = plant_log
        .lines()
        .find(|line| line.contains("stopped by SIGTERM"))
        .unwrap_or_else(|| panic!("the plant's log does not say how it held the arm:\n{plant_log}"));
    let sources = held.split_once(" cycles (").map(|(_, rest)| rest).unwrap_or("");
    let cycles: u64 = held
        .split_once("held the arm for ")
        .and_then(|(_, rest)| rest.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no cycle count in {held:?}"));
    assert!(cycles >= 20, "the drive held for {cycles} cycles only: {held}");
    assert!(
        sources.trim_end_matches(") before exiting").ends_with("plant_watchdog"),
        "the drive did not end on its hold: {held}"
    );
    assert!(!sources.contains("controller"), "the drive applied a controller's torque with no supervisor: {held}");
}

/// With the supervisor and its children SIGKILLed at once nobody is left to clean up: the run's shared memory and
/// its root folder stay in /dev/shm until `supervisor clean`, which removes them through iceoryx2 and names the run.
#[test]
fn supervisor_clean_removes_what_a_run_killed_as_a_whole_left() {
    let _stack = stack_lock();
    let tmp = TempDir::new("clean");
    let (running, _group, children) = a_run_under_way(&tmp);
    let pid = running.pid();
    // SAFETY: kill with the negated pid of the process group this test started (spawn_supervisor's group 0).
    unsafe {
        libc::kill(-(pid as libc::pid_t), libc::SIGKILL);
    }
    let finished = running.finish();
    assert_eq!(std::os::unix::process::ExitStatusExt::signal(&finished.status), Some(libc::SIGKILL));
    for (child, name) in &children {
        assert!(exited_within(*child, Duration::from_secs(2)), "{name} ({child}) survived the group's SIGKILL");
    }
    let left = run_residue(pid);
    let root = format!("{}/{}ax-{pid}-", stack_rt::ipc::RUN_ROOT_PARENT, stack_rt::ipc::RUN_ROOT_PREFIX);
    assert!(left.iter().any(|entry| entry.starts_with(&root)), "no root folder {root}* left to clean: {left:?}");
    assert!(left.iter().any(|entry| !entry.starts_with(&root)), "no shared memory left to clean: {left:?}");
    let cleaned = std::process::Command::new(supervisor_bin()).arg("clean").output().expect("supervisor clean");
    let stdout = String::from_utf8_lossy(&cleaned.stdout);
    assert!(cleaned.status.success(), "supervisor clean: {}\n{stdout}", String::from_utf8_lossy(&cleaned.stderr));
    let line = stdout
        .lines()
        .find(|line| line.starts_with(&format!("ax-{pid}-")))
        .unwrap_or_else(|| panic!("supervisor clean does not name the run of {pid}:\n{stdout}"));
    assert!(line.contains(": cleaned ("), "{line}");
    let left = run_residue(pid);
    assert!(left.is_empty(), "supervisor clean left {left:?}");
}
