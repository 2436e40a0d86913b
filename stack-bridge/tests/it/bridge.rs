//! The bridge forwards a run's statuses and joint states and nothing of another run, stops when the run
//! finishes, when its supervisor is gone or on SIGTERM, and keeps trying a peer that is not there yet.

use std::time::Duration;

use crate::support::{free_port, json, spawn_bridge, subscriber, FakeRun, OTHER_RUN_TAG};

const WITHIN: Duration = Duration::from_secs(30);

#[test]
fn statuses_and_joint_states_reach_a_subscriber_and_finished_stops_the_bridge() {
    let run = FakeRun::start(0);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut bridge = run.bridge(&endpoint, &[]);

    let mut once = subscriber(&endpoint, &["--once", "--timeout", "30"]);
    let line = once.line().unwrap_or_else(|| panic!("no status line\n--- subscriber\n{}", once.stderr()));
    assert!(once.finish(WITHIN).success(), "subscribe --once: {}", once.stderr());
    let status = json(&line);
    assert_eq!(status["run_tag"], run.run_tag.as_str(), "{line}");
    assert_eq!(status["state"], "running", "{line}");
    assert!(status["seq"].as_u64().is_some_and(|seq| seq >= 1000), "{line}");
    assert_eq!(status["joint_names"], serde_json::json!(["shoulder", "elbow", "wrist"]), "{line}");

    let mut joints = subscriber(&endpoint, &["--once", "--joint-states", "--timeout", "30"]);
    let line = joints.line().unwrap_or_else(|| panic!("no joint states line\n--- subscriber\n{}", joints.stderr()));
    assert!(joints.finish(WITHIN).success(), "subscribe --joint-states: {}", joints.stderr());
    let states = json(&line);
    assert_eq!(states["names"], serde_json::json!(["shoulder", "elbow", "wrist"]), "{line}");
    assert_eq!(states["position"], serde_json::json!([0.1, 0.2, 0.30000000000000004]), "{line}");
    assert_eq!(states["effort"], serde_json::json!([-1.0, -2.0, -3.0]), "{line}");
    let seq = states["seq"].as_u64().unwrap_or_else(|| panic!("no seq: {line}"));
    assert!(seq >= 1000, "{line}");
    assert_eq!(states["t"].as_f64(), Some(seq as f64 * 1e-3), "{line}");

    // A stream of statuses: this run's only, each once, in order (the other run's samples were dropped).
    let mut stream = subscriber(&endpoint, &["--timeout", "30"]);
    let mut seqs = Vec::new();
    for _ in 0..10 {
        let line = stream.line().unwrap_or_else(|| panic!("the stream ended\n--- subscriber\n{}", stream.stderr()));
        let status = json(&line);
        assert_ne!(status["run_tag"], OTHER_RUN_TAG, "a status of another run was forwarded: {line}");
        seqs.push(status["seq"].as_u64().unwrap_or_else(|| panic!("no seq: {line}")));
    }
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "seqs not increasing: {seqs:?}");
    drop(stream);

    run.finish();
    let exit = bridge.finish(WITHIN);
    assert!(exit.success(), "the bridge exited with {exit}\n--- stderr\n{}", bridge.stderr());
    assert!(bridge.stderr().contains("the run finished"), "{}", bridge.stderr());
}

#[test]
fn the_bridge_stops_when_the_supervisor_of_its_statuses_is_gone() {
    let mut supervisor = std::process::Command::new("sleep").arg("60").spawn().expect("starting sleep");
    let run = FakeRun::start(supervisor.id());
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut bridge = run.bridge(&endpoint, &[]);
    // It runs while the supervisor does: a status reaches a subscriber.
    let mut once = subscriber(&endpoint, &["--once", "--timeout", "30"]);
    assert!(once.line().is_some(), "no status\n--- bridge\n{}\n--- subscriber\n{}", bridge.stderr(), once.stderr());
    assert_eq!(bridge.exit_within(Duration::ZERO), None, "the bridge stopped while its supervisor runs");
    supervisor.kill().expect("killing the stand-in supervisor");
    supervisor.wait().expect("reaping it");
    let exit = bridge.finish(WITHIN);
    assert!(exit.success(), "the bridge exited with {exit}\n--- stderr\n{}", bridge.stderr());
    assert!(bridge.stderr().contains("the supervisor is gone"), "{}", bridge.stderr());
}

#[test]
fn a_bridge_that_connects_keeps_trying_without_spinning_and_stops_on_sigterm() {
    let run = FakeRun::start(0);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    // Nothing listens there yet: the bridge keeps running and trying.
    let mut bridge = run.bridge(&endpoint, &["--connect"]);
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(bridge.exit_within(Duration::ZERO), None, "the bridge gave up\n--- stderr\n{}", bridge.stderr());
    let cpu = bridge.cpu_time();
    assert!(cpu < Duration::from_millis(1500), "the bridge used {cpu:?} of CPU in 3 s with no peer: it spins");
    // A monitor that listens there now: the bridge's retries find it.
    let mut monitor = subscriber(&endpoint, &["--listen", "--once", "--timeout", "30"]);
    let line = monitor
        .line()
        .unwrap_or_else(|| panic!("no status\n--- bridge\n{}\n--- monitor\n{}", bridge.stderr(), monitor.stderr()));
    assert_eq!(json(&line)["run_tag"], run.run_tag.as_str(), "{line}");
    bridge.signal(libc::SIGTERM);
    let exit = bridge.finish(WITHIN);
    assert!(exit.success(), "the bridge exited with {exit}\n--- stderr\n{}", bridge.stderr());
    assert!(bridge.stderr().contains("stopped; exiting"), "{}", bridge.stderr());
}

#[test]
fn subscribe_times_out_with_a_clear_message() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut once = subscriber(&endpoint, &["--once", "--timeout", "1"]);
    assert_eq!(once.line(), None, "a line from nowhere");
    let exit = once.finish(WITHIN);
    assert_eq!(exit.code(), Some(2), "{}", once.stderr());
    let message = once.stderr();
    assert!(message.contains(&format!("no status within 1 s through {endpoint}")), "{message}");
}

#[test]
fn bad_endpoints_are_refused_naming_the_flag() {
    let cases: [&[&str]; 3] = [
        &["subscribe", "--endpoint", "not-an-endpoint"],
        &["subscribe", "--endpoint", "tcp/127.0.0.1:0"],
        &["publish", "--run-tag", "x", "--root", "/tmp/x", "--run-id", "1", "--endpoint", "udp/1.2.3.4:5"],
    ];
    for args in cases {
        let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
        let mut proc = spawn_bridge("bad", &args);
        let exit = proc.finish(WITHIN);
        assert_eq!(exit.code(), Some(2), "{args:?}: {}", proc.stderr());
        assert!(proc.stderr().contains("--endpoint <ENDPOINT>"), "{args:?}: {}", proc.stderr());
    }
}

#[test]
fn a_subscriber_hears_the_statuses_again_after_its_bridge_comes_back() {
    let run = FakeRun::start(0);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut bridge = run.bridge(&endpoint, &[]);
    let mut stream = subscriber(&endpoint, &["--timeout", "60"]);
    let line = stream.line().unwrap_or_else(|| panic!("no status\n--- subscriber\n{}", stream.stderr()));
    let before = json(&line)["seq"].as_u64().expect("seq");
    // The bridge's end of the network goes away at once, and a new one listens on the same port later.
    bridge.signal(libc::SIGKILL);
    bridge.finish(WITHIN);
    std::thread::sleep(Duration::from_secs(2));
    let mut bridge = run.bridge(&endpoint, &[]);
    // What the subscriber had queued comes first; then the new bridge's statuses, later seqs.
    let newest = before + 2000 / 50;
    let again = (0..200).find_map(|_| {
        let line = stream.line()?;
        json(&line)["seq"].as_u64().filter(|seq| *seq > newest)
    });
    assert!(
        again.is_some(),
        "no status from the new bridge\n--- bridge\n{}\n--- subscriber\n{}",
        bridge.stderr(),
        stream.stderr()
    );
    assert_eq!(bridge.exit_within(Duration::ZERO), None, "the new bridge stopped");
}
