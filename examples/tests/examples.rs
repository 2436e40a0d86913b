//! Runs each example program and checks what it printed, and that its run left nothing in /dev/shm.
//!
//! `cargo test` builds the examples before the tests; they are found at target/<profile>/examples/<name>,
//! beside this test's folder (target/<profile>/deps). `injected_fault` also needs the stack's binaries:
//! `cargo build --release -p supervisor -p plant-proc -p observer-proc -p controller-proc` (or the whole
//! workspace) first, and the tests with `cargo test --release`.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{PoisonError, RwLock};
use std::time::{Duration, Instant};

/// The realtime run takes the machine to itself (it has two cores); the other examples may share it.
static MACHINE: RwLock<()> = RwLock::new(());

/// What an example did: exit code (None if killed by a signal), stdout, stderr.
struct Ran {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

impl Ran {
    /// Panics with the whole output unless the example exited with 0.
    fn assert_success(&self, name: &str) {
        assert_eq!(self.code, Some(0), "{name} failed\n--- stdout\n{}\n--- stderr\n{}", self.stdout, self.stderr);
    }

    /// The rest of the stdout line that starts with `start`.
    fn line(&self, start: &str) -> &str {
        let line = self.stdout.lines().find_map(|line| line.trim_start().strip_prefix(start));
        line.unwrap_or_else(|| panic!("no line {start:?} in\n{}", self.stdout)).trim()
    }
}

fn example_binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test's own path");
    let profile_dir = exe.parent().and_then(Path::parent).expect("target/<profile>/deps/<test>");
    let path = profile_dir.join("examples").join(name);
    assert!(path.is_file(), "{} is not built (cargo test builds the examples)", path.display());
    path
}

/// Runs example `name` with `args`; past `timeout` it is killed and the test fails.
fn run_example(name: &str, args: &[&str], timeout: Duration) -> Ran {
    let mut child = Command::new(example_binary(name))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {name}: {e}"));
    // Read both pipes while it runs, so that a full pipe never blocks it.
    let read = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = pipe.read_to_string(&mut text);
            text
        })
    };
    let stdout = read(Box::new(child.stdout.take().expect("piped stdout")));
    let stderr = read(Box::new(child.stderr.take().expect("piped stderr")));
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("waiting for the example") {
            break status;
        }
        if started.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{name} still running after {timeout:?}; killed it");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Ran { code: status.code(), stdout: stdout.join().unwrap_or_default(), stderr: stderr.join().unwrap_or_default() }
}

/// Entries of `dir` whose names start with `prefix`; with `recursive`, also in its subfolders.
fn entries_starting(dir: &Path, prefix: &str, recursive: bool, found: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let path = entry.path();
        if entry.file_name().to_string_lossy().starts_with(prefix) {
            found.push(path);
        } else if recursive && entry.file_type().is_ok_and(|kind| kind.is_dir()) {
            entries_starting(&path, prefix, recursive, found);
        }
    }
}

/// Asserts that nothing of the iceoryx2 run tagged `tag` is left in /dev/shm, in its root folder or under
/// iceoryx2's default root.
fn assert_no_residue(tag: &str) {
    let mut found = Vec::new();
    entries_starting(Path::new("/dev/shm"), &format!("{tag}_"), false, &mut found);
    // iceoryx2 keeps its node and service files below the run's root folder, in folders named by node id.
    let root = stack_rt::run_root(tag);
    if root.exists() {
        found.push(root);
    }
    entries_starting(Path::new("/tmp/iceoryx2"), &format!("{tag}_"), true, &mut found);
    assert!(found.is_empty(), "run {tag} left {found:?}");
}

#[test]
fn pubsub_pair_receives_every_sample() {
    let _shared = MACHINE.read().unwrap_or_else(PoisonError::into_inner);
    let ran = run_example("pubsub_pair", &["--samples", "500"], Duration::from_secs(30));
    ran.assert_success("pubsub_pair");
    assert_eq!(ran.line("received"), "500 of 500 samples");
    assert!(ran.line("latency sent->recv:").starts_with("p50 "), "{}", ran.stdout);
    assert_no_residue(ran.line("run tag:"));
}

#[test]
fn pubsub_pair_rejects_an_unknown_flag() {
    let ran = run_example("pubsub_pair", &["--sample", "5"], Duration::from_secs(10));
    assert_eq!(ran.code, Some(2), "stdout {:?}", ran.stdout);
    assert!(ran.stderr.contains("unknown flag \"--sample\""), "{}", ran.stderr);
    assert!(ran.stdout.is_empty(), "it ran anyway: {}", ran.stdout);
}

#[test]
fn lockstep_chain_matches_the_offline_run_bit_for_bit() {
    let _shared = MACHINE.read().unwrap_or_else(PoisonError::into_inner);
    let ran = run_example("lockstep_chain", &["--cycles", "2000"], Duration::from_secs(60));
    ran.assert_success("lockstep_chain");
    assert_eq!(ran.line("bit-identical:"), "yes");
    assert!(ran.line("chain:").starts_with("2000 cycles in"), "{}", ran.stdout);
    assert_no_residue(ran.line("run tag:"));
}

#[test]
fn injected_fault_holds_the_arm_in_the_kill_cycle_and_loses_nothing() {
    let _alone = MACHINE.write().unwrap_or_else(PoisonError::into_inner);
    let ran = run_example("injected_fault", &[], Duration::from_secs(150));
    ran.assert_success("injected_fault");
    assert_eq!(ran.line("held in the cycle of the kill:"), "yes");
    assert_eq!(ran.line("lost cycles"), "0");
    assert_eq!(ran.line("restarts"), "1");
    assert!(ran.line("control resumed").ends_with("ms after the kill"), "{}", ran.stdout);
    // The supervisor's iceoryx2 run is tagged ax-<its pid>-..., its root folder /dev/shm/iox2-ax-<its pid>-...
    let pid = ran.line("supervisor run (pid").split(')').next().expect("the pid");
    let mut found = Vec::new();
    entries_starting(Path::new("/dev/shm"), &format!("ax-{pid}-"), false, &mut found);
    entries_starting(Path::new(stack_rt::ipc::RUN_ROOT_PARENT), &format!("iox2-ax-{pid}-"), false, &mut found);
    assert!(found.is_empty(), "the stack run left {found:?}");
}
