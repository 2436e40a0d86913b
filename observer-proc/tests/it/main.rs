//! observer-proc run alone: bad command lines and scenario files fail before anything starts, naming the cause.
//! (This test also makes `cargo test --workspace` build the binary, which the supervisor's stack tests launch.)

mod restore;

use std::process::Command;

/// Runs the binary with `args`; returns (exit code, stderr).
fn run(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_observer-proc")).args(args).output().expect("observer-proc runs");
    (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_invocations_name_the_problem() {
    let dir = std::env::temp_dir().join(format!("observer-proc-it-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let bad_scenario = dir.join("bad.toml");
    std::fs::write(&bad_scenario, "[ppf]\nupper_initial = -1.0\n").expect("write");
    let bad = bad_scenario.to_str().expect("utf-8 path");
    // A tag of this test's own: a child that refuses to start must leave nothing of the run behind.
    let tag = &format!("observer-cli-{}", std::process::id());
    let cases: [(&[&str], i32, &str); 4] = [
        (
            &["--run-tag", tag, "--run-id", "1", "--scenario", "/nonexistent.toml", "--mode", "realtime"],
            2,
            "/nonexistent.toml",
        ),
        (&["--run-tag", tag, "--run-id", "1", "--scenario", bad, "--mode", "lockstep"], 2, "ppf.upper_initial"),
        (&["--run-tag", tag, "--run-id", "1", "--scenario", bad, "--mode", "fast"], 2, "fast"),
        (&["--run-tag", tag, "--run-id", "1", "--scenario", bad, "--mode", "lockstep", "--core", "x"], 2, "--core"),
    ];
    for (args, code, expected) in cases {
        let (got, stderr) = run(args);
        assert_eq!(got, Some(code), "{args:?}: {stderr}");
        assert!(stderr.contains(expected), "{args:?}: stderr lacks {expected:?}: {stderr}");
    }
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .expect("/dev/shm")
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|name| name.contains(tag.as_str()))
        .collect();
    assert!(left.is_empty(), "a refused start left {left:?} in /dev/shm");
    let _ = std::fs::remove_dir_all(&dir);
}
