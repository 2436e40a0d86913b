//! The Zenoh bridge of a run (`supervisor run --zenoh`, the scenario's `[remote]` section): a status of the run
//! read back with `stack-bridge subscribe`, a bridge killed mid-run restarted without costing the run a cycle,
//! and bad endpoints refused before anything starts.
//!
//! `a_run_with_zenoh_publishes_its_status` needs the supervisor's status thread (the publisher of
//! `{run_tag}/status`): without it the bridge has nothing to forward and the subscriber times out.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, fixture, run_args, run_supervisor, spawn_supervisor, stack_lock, timeout_for, GroupGuard,
    RunOutput, StackRun, TempDir,
};

/// `stack-bridge`, beside the supervisor like the children.
fn bridge_bin() -> PathBuf {
    let supervisor = crate::support::supervisor_bin();
    let bin = supervisor.parent().expect("the supervisor binary has a folder").join("stack-bridge");
    assert!(
        bin.is_file(),
        "{} is missing: build the workspace first (cargo build --release --workspace)",
        bin.display()
    );
    bin
}

/// A loopback port nothing listens on (the OS's pick; free when this returns).
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("binding a loopback port");
    listener.local_addr().expect("its address").port()
}

/// The pid in `logs/bridge.pid` once it is there and differs from `not`, within `within`.
fn bridge_pid(out: &Path, not: Option<u32>, within: Duration) -> Option<u32> {
    let until = Instant::now() + within;
    loop {
        let pid = std::fs::read_to_string(out.join("logs/bridge.pid")).ok().and_then(|t| t.trim().parse().ok());
        if pid.is_some() && pid != not {
            return pid;
        }
        if Instant::now() >= until {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The command line of process `pid`, its arguments joined by spaces.
fn cmdline(pid: u32) -> String {
    let raw = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    raw.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect::<Vec<_>>().join(" ")
}

#[test]
fn a_run_with_zenoh_publishes_its_status() {
    let _stack = stack_lock();
    let tmp = TempDir::new("zenoh-status");
    let out = tmp.join("run");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let duration = 6.0;
    let running = spawn_supervisor(
        &tmp,
        "zenoh-status",
        run_args(&out, "realtime", duration, &["--zenoh".into(), endpoint.clone()]),
        timeout_for(duration),
    );
    let _guard = GroupGuard(running.pid());
    let subscribed = Command::new(bridge_bin())
        .args(["subscribe", "--endpoint", &endpoint, "--once", "--timeout", "20"])
        .stdin(Stdio::null())
        .output()
        .expect("running stack-bridge subscribe");
    let pid = running.pid();
    let finished = running.finish();
    finished.assert_success();
    let stdout = String::from_utf8_lossy(&subscribed.stdout);
    let stderr = String::from_utf8_lossy(&subscribed.stderr);
    assert!(subscribed.status.success(), "subscribe: {}\n{stderr}\n--- bridge.log\n{}", subscribed.status, log(&out));
    let status: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(status["pid"].as_u64(), Some(u64::from(pid)), "the status of this run's supervisor: {stdout}");
    let run_tag = status["run_tag"].as_str().unwrap_or_default();
    assert!(run_tag.starts_with(&format!("ax-{pid}-")), "the run tag of this run: {stdout}");
    let run = StackRun { out: RunOutput::read(&out), finished };
    run.assert_complete(duration);
}

fn log(out: &Path) -> String {
    std::fs::read_to_string(out.join("logs/bridge.log")).unwrap_or_else(|e| format!("(no bridge.log: {e})"))
}

#[test]
fn a_killed_bridge_is_restarted_and_the_run_loses_no_cycle() {
    let _stack = stack_lock();
    let tmp = TempDir::new("zenoh-kill");
    let out = tmp.join("run");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let duration = 6.0;
    // The scenario's [remote] names another port: the command line's --zenoh wins.
    let scenario = tmp.join("remote.toml");
    std::fs::write(&scenario, "preset = \"paper\"\n\n[remote]\nzenoh = \"tcp/127.0.0.1:1\"\nlisten = true\n")
        .expect("writing the scenario");
    let extra = ["--scenario".to_string(), scenario.display().to_string(), "--zenoh".into(), endpoint.clone()];
    let running =
        spawn_supervisor(&tmp, "zenoh-kill", run_args(&out, "realtime", duration, &extra), timeout_for(duration));
    let _guard = GroupGuard(running.pid());
    let first = bridge_pid(&out, None, Duration::from_secs(20)).expect("logs/bridge.pid within 20 s");
    let command = cmdline(first);
    assert!(command.contains("stack-bridge publish"), "bridge.pid names {first}: {command}");
    assert!(command.contains(&format!("--endpoint {endpoint} --listen")), "{command}");
    std::thread::sleep(Duration::from_secs(1));
    // SAFETY: kill with the pid of the run's bridge, read from the file the supervisor wrote.
    unsafe {
        libc::kill(first as libc::pid_t, libc::SIGKILL);
    }
    let second = bridge_pid(&out, Some(first), Duration::from_secs(10));
    let finished = running.finish();
    finished.assert_success();
    assert!(second.is_some(), "the bridge was not restarted within 10 s\n--- bridge.log\n{}", log(&out));
    let run = StackRun { out: RunOutput::read(&out), finished };
    run.assert_complete(duration);
    let exits: Vec<&str> =
        run.value("child_exits").as_array().expect("child_exits").iter().flat_map(|v| v.as_str()).collect();
    assert!(
        exits.iter().any(|e| e.starts_with("bridge: signal: 9") && e.contains("(restart 1 of 3)")),
        "the bridge's death is not in child_exits: {exits:?}"
    );
    assert_eq!(exits.iter().filter(|e| e.starts_with("bridge:")).count(), 1, "one bridge event only: {exits:?}");
    assert!(!out.join("logs/bridge.pid").exists(), "logs/bridge.pid left after the run");
    assert!(out.join("logs/bridge.log").is_file(), "no logs/bridge.log");
    assert_eq!(run.scenario_value("remote", "zenoh"), format!("\"{endpoint}\""), "the run's scenario.toml");
}

#[test]
fn bad_zenoh_endpoints_are_refused_before_anything_starts() {
    // (arguments after `supervisor run`, a substring stderr must hold).
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--zenoh".into(), "not-an-endpoint".into()], "invalid value 'not-an-endpoint' for '--zenoh <ENDPOINT>'"),
        (vec!["--zenoh".into(), "not-an-endpoint".into()], "expected tcp/HOST:PORT"),
        (vec!["--zenoh".into(), "tcp/127.0.0.1:99999".into()], "port `99999` is not a number from 1 to 65535"),
        (
            vec!["--scenario".into(), fixture("remote_bad_endpoint.toml").display().to_string()],
            "scenario key `remote.zenoh`: expected tcp/HOST:PORT",
        ),
        (vec!["--scenario".into(), fixture("remote_wrong_type.toml").display().to_string()], "`remote.listen`"),
        (vec!["--scenario".into(), fixture("remote_unknown_key.toml").display().to_string()], "unknown field `router`"),
    ];
    let tmp = TempDir::new("zenoh-bad");
    for (idx, (args, expected)) in cases.into_iter().enumerate() {
        let out = tmp.join(&format!("out-{idx}"));
        let mut argv = vec!["run".to_string()];
        argv.extend(args);
        argv.extend(["--out".to_string(), out.display().to_string()]);
        let shown = argv.join(" ");
        let finished = run_supervisor(&tmp, &format!("case-{idx}"), &argv, Duration::from_secs(30));
        assert_eq!(finished.status.code(), Some(2), "supervisor {shown}: {}\n{}", finished.status, finished.stderr);
        assert!(
            finished.stderr.contains(expected),
            "supervisor {shown}: stderr lacks {expected:?}:\n{}",
            finished.stderr
        );
        assert!(!out.exists(), "supervisor {shown}: the run's folder was made");
        assert_no_residue(&shown, finished.pid);
    }
}
