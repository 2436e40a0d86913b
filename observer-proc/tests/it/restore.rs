//! A restarted observer refuses a checkpoint that is not its own, of another layout version, or corrupt, and
//! says which: the supervisor then sees a child that died at start-up, not one that runs on a wrong state.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ipc_types::{Checkpoint, Header, ProcessKind};
use stack_rt::child::state_checkpoint_kind;
use stack_rt::{create_node, remove_run_residue, Isolation, Outlet};

const RUN_ID: u64 = 1;
/// The observer's layout version (`control_core::cycle::ObserverSnapshot::VERSION`).
const OBSERVER_VERSION: u32 =
    <control_core::cycle::ObserverSnapshot<3> as control_core::cycle::SnapshotLayout>::VERSION;

/// Starts `observer-proc --resume` and offers it `checkpoint` on its restore topic until it exits; returns its
/// exit code and stderr.
fn resume_with(label: &str, checkpoint: Checkpoint) -> (Option<i32>, String) {
    let isolation = Isolation::unique("obs-restore").expect("isolation");
    let root = PathBuf::from(format!("/tmp/or-{}", isolation.run_tag()));
    let isolation = isolation.with_root_path(&root).expect("root path");
    let dir = std::env::temp_dir().join(format!("observer-restore-{label}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let scenario = dir.join("scenario.toml");
    std::fs::write(&scenario, "preset = \"paper\"\n").expect("scenario");
    let node = create_node(&isolation.config(), "test-supervisor").expect("node");
    let restore: Outlet<Checkpoint> =
        Outlet::create(&node, &isolation.service_names().restore(ProcessKind::Observer)).expect("restore topic");
    let mut child = Command::new(env!("CARGO_BIN_EXE_observer-proc"))
        .args(["--run-tag", isolation.run_tag(), "--root"])
        .arg(&root)
        .args(["--run-id", &RUN_ID.to_string(), "--mode", "lockstep", "--resume", "--scenario"])
        .arg(&scenario)
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .expect("observer-proc starts");
    // As the supervisor does: the checkpoint again and again, until the restarted child has taken it.
    let until = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break Some(status);
        }
        if Instant::now() > until {
            let _ = child.kill();
            break None;
        }
        let _ = restore.publish(&checkpoint);
        let _ = restore.update_connections();
        std::thread::sleep(Duration::from_millis(2));
    };
    let output = child.wait_with_output().expect("stderr");
    drop(restore);
    drop(node);
    let _ = stack_rt::cleanup_dead_nodes(&isolation.config());
    let _ = remove_run_residue(&isolation.config());
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&dir);
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .expect("/dev/shm")
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .filter(|name| name.starts_with(&isolation.file_prefix()))
        .collect();
    assert!(left.is_empty(), "{label}: left {left:?} in /dev/shm");
    (status.and_then(|s| s.code()), String::from_utf8_lossy(&output.stderr).into_owned())
}

fn checkpoint(process: ProcessKind, version: u32, values: &[f64]) -> Checkpoint {
    Checkpoint::new(Header::new(RUN_ID, 41, 0), process, state_checkpoint_kind(version), values).expect("fits")
}

#[test]
fn a_foreign_other_version_or_corrupt_checkpoint_is_refused_naming_why() {
    // A USOSMO snapshot of the paper scenario: the law's 9 values, then has-previous, its seq, x (6), estimate (3).
    let mut good = vec![0.0; 9];
    good.extend([1.0, 41.0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let mut nan = good.clone();
    nan[3] = f64::NAN;
    let mut bad_flag = good.clone();
    bad_flag[9] = 0.5;
    let cases = [
        (
            "foreign",
            checkpoint(ProcessKind::Controller, OBSERVER_VERSION, &good),
            "the checkpoint is controller's, not observer's",
        ),
        ("version", checkpoint(ProcessKind::Observer, 9, &good), "layout version 9; this build reads version 2"),
        ("nan", checkpoint(ProcessKind::Observer, OBSERVER_VERSION, &nan), "is corrupt: value 3 is not finite"),
        ("flag", checkpoint(ProcessKind::Observer, OBSERVER_VERSION, &bad_flag), "value 9 = 0.5 is not a valid flag"),
        ("short", checkpoint(ProcessKind::Observer, OBSERVER_VERSION, &good[..5]), "5 values, the layout has 11 to"),
    ];
    for (label, offered, expected) in cases {
        let (code, stderr) = resume_with(label, offered);
        assert_eq!(code, Some(1), "{label}: the observer must refuse to run: {stderr}");
        assert!(stderr.contains(expected), "{label}: stderr lacks {expected:?}: {stderr}");
    }
}
