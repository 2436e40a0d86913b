//! The Zenoh bridge of a run (`supervisor run --zenoh`, the scenario's `[remote]` section): a status of the run
//! read back with `stack-bridge subscribe`, two stacks watched at once by `supervisor monitor --zenoh` (once as
//! JSON, then as the terminal UI's fleet table in tmux), a bridge killed mid-run restarted without costing the
//! run a cycle, and bad endpoints refused before anything starts.
//!
//! `a_run_with_zenoh_publishes_its_status` needs the supervisor's status thread (the publisher of
//! `{run_tag}/status`): without it the bridge has nothing to forward and the subscriber times out.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{
    assert_no_residue, fixture, run_args, run_supervisor, spawn_supervisor, stack_lock, supervisor_bin, timeout_for,
    GroupGuard, RunOutput, StackRun, TempDir, Tmux,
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

/// The command line of process `pid`, its arguments joined by spaces. The supervisor writes the pid when
/// `spawn` returns, which can be before the kernel has set up the new program's arguments (the close-on-exec pipe
/// that `spawn` waits on closes earlier in `execve`): an empty command line is read again, for up to 2 s.
fn cmdline(pid: u32) -> String {
    let until = Instant::now() + Duration::from_secs(2);
    loop {
        let raw = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        if !raw.is_empty() || Instant::now() >= until {
            return raw
                .split(|b| *b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect::<Vec<_>>()
                .join(" ");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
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

#[test]
fn monitor_over_zenoh_shows_two_stacks_as_a_fleet() {
    let tmux = Tmux::start();
    let _stack = stack_lock();
    let tmp = TempDir::new("zenoh-fleet");
    let duration = 12.0;
    // Two stacks as on two hosts, each with its bridge listening on a port of its own; the second one off the
    // real-time core so that the two do not share it.
    let stacks: Vec<(PathBuf, String)> =
        ["left", "right"].iter().map(|name| (tmp.join(name), format!("tcp/127.0.0.1:{}", free_port()))).collect();
    let running: Vec<_> = stacks
        .iter()
        .enumerate()
        .map(|(idx, (out, endpoint))| {
            let mut extra = vec!["--zenoh".to_string(), endpoint.clone()];
            if idx == 1 {
                extra.extend(["--no-rt".to_string(), "--no-pin".to_string()]);
            }
            let label = format!("run-{idx}");
            spawn_supervisor(&tmp, &label, run_args(out, "realtime", duration, &extra), timeout_for(duration))
        })
        .collect();
    let _guards: Vec<_> = running.iter().map(|r| GroupGuard(r.pid())).collect();
    let pids: Vec<u64> = running.iter().map(|r| u64::from(r.pid())).collect();
    let mut monitor = vec!["monitor".to_string()];
    for (_, endpoint) in &stacks {
        monitor.extend(["--zenoh".to_string(), endpoint.clone()]);
    }

    // --once --json: an array with the newest status of every stack heard of, through either endpoint.
    let once: Vec<String> =
        monitor.iter().cloned().chain(["--once", "--json", "--timeout", "20"].map(String::from)).collect();
    let until = Instant::now() + Duration::from_secs(30);
    let fleet = loop {
        let printed = run_supervisor(&tmp, "monitor-once", &once, Duration::from_secs(40));
        assert!(printed.status.success(), "monitor --zenoh --once --json: {}\n{}", printed.status, printed.stderr);
        let fleet: serde_json::Value =
            serde_json::from_str(&printed.stdout).unwrap_or_else(|e| panic!("not JSON ({e}):\n{}", printed.stdout));
        let statuses = fleet.as_array().unwrap_or_else(|| panic!("not an array: {fleet:#}"));
        if statuses.len() == 2 || Instant::now() > until {
            break statuses.clone();
        }
        std::thread::sleep(Duration::from_millis(500));
    };
    let mut seen: Vec<u64> = fleet.iter().map(|s| s["pid"].as_u64().expect("pid")).collect();
    seen.sort_unstable();
    let mut expected = pids.clone();
    expected.sort_unstable();
    assert_eq!(seen, expected, "one status per stack, both stacks");
    for status in &fleet {
        assert_eq!(status["version"], 1, "{status:#}");
        assert!(status["seq"].as_u64().is_some(), "{status:#}");
    }
    let run_tags: Vec<String> = fleet.iter().map(|s| s["run_tag"].as_str().expect("run_tag").to_string()).collect();

    // The terminal UI: the fleet table names both runs; q quits.
    let session = "fleet";
    let stderr = tmp.join("tui.stderr");
    let shell = format!("'{}' {} 2>'{}'", supervisor_bin().display(), monitor.join(" "), stderr.display());
    let started = tmux.command(&["new-session", "-d", "-s", session, "-x", "180", "-y", "60", &shell]);
    assert!(started.status.success(), "tmux new-session: {}", String::from_utf8_lossy(&started.stderr));
    let until = Instant::now() + Duration::from_secs(15);
    loop {
        let screen = tmux.capture(session);
        let table = screen.contains(" stacks ") && run_tags.iter().all(|tag| screen.contains(tag.as_str()));
        if table {
            break;
        }
        assert!(
            Instant::now() < until && tmux.has_session(session),
            "the fleet table did not show {run_tags:?} within 15 s:\n{screen}\n--- stderr\n{}",
            std::fs::read_to_string(&stderr).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    tmux.quit_with_q(session);
    let said = std::fs::read_to_string(&stderr).unwrap_or_default();
    assert!(said.trim().is_empty(), "the monitor said:\n{said}");

    for (running, (out, _)) in running.into_iter().zip(&stacks) {
        let finished = running.finish();
        finished.assert_success();
        StackRun { out: RunOutput::read(out), finished }.assert_complete(duration);
    }
}

#[test]
fn monitor_over_zenoh_names_an_endpoint_with_no_stack_behind_it() {
    let tmp = TempDir::new("zenoh-nobody");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let args = ["monitor", "--zenoh", &endpoint, "--once", "--timeout", "2"];
    let finished = run_supervisor(&tmp, "monitor", args, Duration::from_secs(30));
    assert_eq!(finished.status.code(), Some(2), "{}", finished.stderr);
    let expected = format!("no status within 2 s through {endpoint}");
    assert!(finished.stderr.contains(&expected), "stderr lacks {expected:?}:\n{}", finished.stderr);
    assert!(finished.stdout.is_empty(), "printed {:?}", finished.stdout);
    for (args, expected) in [
        (vec!["monitor", "--zenoh", "not-an-endpoint", "--once"], "--zenoh not-an-endpoint: expected tcp/HOST:PORT"),
        (vec!["monitor", "some-run", "--zenoh", &endpoint, "--once"], "cannot be used with"),
    ] {
        let finished = run_supervisor(&tmp, "bad", &args, Duration::from_secs(30));
        assert_eq!(finished.status.code(), Some(2), "{args:?}: {}", finished.stderr);
        assert!(finished.stderr.contains(expected), "{args:?}: stderr lacks {expected:?}:\n{}", finished.stderr);
    }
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
