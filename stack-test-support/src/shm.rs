//! What iceoryx2 leaves under /dev/shm and its root folders, and the checks that a test or a run left nothing.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use stack_rt::Isolation;

/// Start of the per-test iceoryx2 root paths, `/tmp/srt-{tag}` (short: socket paths hold at most 107 bytes).
pub const TEST_ROOT_START: &str = "/tmp/srt-";
/// iceoryx2's default root path, checked too in case something ignores the configured one.
pub const DEFAULT_ROOT: &str = "/tmp/iceoryx2";
pub const SHM_DIR: &str = "/dev/shm";

/// A test's isolation. Derefs to [`Isolation`]. Dropping it (also while a failed test unwinds) removes the run's
/// residue and empty directories, best effort; [`assert_clean`] checks first.
pub struct TestRun {
    isolation: Isolation,
}

impl std::ops::Deref for TestRun {
    type Target = Isolation;

    fn deref(&self) -> &Isolation {
        &self.isolation
    }
}

impl Drop for TestRun {
    fn drop(&mut self) {
        let _ = stack_rt::remove_run_residue(&self.isolation.config());
        remove_empty_dirs(&self.isolation.root_path());
    }
}

/// A unique isolation with its own root path `{TEST_ROOT_START}{tag}`. Keep the base short (at most 8 bytes):
/// root path and tag share the 107-byte socket path budget.
pub fn isolation(base: &str) -> TestRun {
    let isolation = Isolation::unique(base).expect("valid base tag");
    let root = PathBuf::from(format!("{TEST_ROOT_START}{}", isolation.run_tag()));
    TestRun { isolation: isolation.with_root_path(&root).expect("short absolute root path") }
}

/// Files (not directories) below `dir`, recursively; empty if `dir` does not exist.
fn files_below(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        match entry.file_type() {
            Ok(kind) if kind.is_dir() => files_below(&path, out),
            _ => out.push(path),
        }
    }
}

/// Everything iceoryx2 left behind for `isolation`: /dev/shm entries with its prefix, any file under its root
/// path, and files with its prefix under the default root path.
pub fn leftovers(isolation: &Isolation) -> Vec<PathBuf> {
    let prefix = isolation.file_prefix();
    let mut found = Vec::new();
    if let Ok(entries) = std::fs::read_dir(SHM_DIR) {
        for entry in entries.flatten() {
            if entry.file_name().to_string_lossy().starts_with(&prefix) {
                found.push(entry.path());
            }
        }
    }
    files_below(&isolation.root_path(), &mut found);
    let mut default_root = Vec::new();
    files_below(Path::new(DEFAULT_ROOT), &mut default_root);
    found.extend(
        default_root
            .into_iter()
            .filter(|path| path.file_name().is_some_and(|n| n.to_string_lossy().starts_with(&prefix))),
    );
    found
}

/// Removes the (empty) directory tree iceoryx2 created under the test's root path. Uses `remove_dir`, which
/// fails on a non-empty directory, so it never deletes a file.
fn remove_empty_dirs(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        if entry.file_type().is_ok_and(|kind| kind.is_dir()) {
            remove_empty_dirs(&entry.path());
        }
    }
    let _ = std::fs::remove_dir(dir);
}

/// Asserts that nothing of `isolation` is left, then removes its empty root directories.
///
/// iceoryx2 keeps one file per prefix on purpose (the global management segment, a node counter); everything
/// else must already be gone. `remove_run_residue` then removes that one.
pub fn assert_clean(isolation: &Isolation) {
    let found: Vec<PathBuf> =
        leftovers(isolation).into_iter().filter(|path| !path.to_string_lossy().ends_with(".global_mgmt")).collect();
    assert!(found.is_empty(), "iceoryx2 resources left behind: {found:#?}");
    assert_eq!(stack_rt::remove_run_residue(&isolation.config()), Ok(true));
    let found = leftovers(isolation);
    assert!(found.is_empty(), "left behind after remove_run_residue: {found:#?}");
    remove_empty_dirs(&isolation.root_path());
}

/// What of a supervisor's run is left: /dev/shm entries named `ax-<pid>-...` and the run's root folder
/// `{RUN_ROOT_PARENT}/{RUN_ROOT_PREFIX}ax-<pid>-...`, where `pid` is the supervisor's (the run tag starts with it).
pub fn run_residue(supervisor_pid: u32) -> Vec<String> {
    let tag = format!("ax-{supervisor_pid}-");
    let root = format!("{}{tag}", stack_rt::ipc::RUN_ROOT_PREFIX);
    let mut left = Vec::new();
    for (dir, prefix) in [(SHM_DIR, tag.as_str()), (stack_rt::ipc::RUN_ROOT_PARENT, root.as_str())] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.starts_with(prefix) {
                    left.push(format!("{dir}/{name}"));
                }
            }
        }
    }
    left
}

/// Waits up to `within` for the run's residue to go; returns what is left.
pub fn residue_after(supervisor_pid: u32, within: Duration) -> Vec<String> {
    let until = Instant::now() + within;
    loop {
        let left = run_residue(supervisor_pid);
        if left.is_empty() || Instant::now() >= until {
            return left;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Fails the test if the supervisor's run left anything under /dev/shm or its root.
pub fn assert_no_residue(label: &str, supervisor_pid: u32) {
    let left = run_residue(supervisor_pid);
    assert!(left.is_empty(), "{label}: the run left {} entries behind: {left:?}", left.len());
}

/// Live processes (not zombies) launched with `--run-tag ax-<supervisor_pid>-...`: the run's children.
pub fn run_children(supervisor_pid: u32) -> Vec<(u32, String)> {
    let tag = format!("ax-{supervisor_pid}-");
    let mut found = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else { return found };
    for entry in entries.flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else { continue };
        let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
        let tagged = args.windows(2).any(|w| w[0] == b"--run-tag" && w[1].starts_with(tag.as_bytes()));
        if tagged && is_alive(pid) {
            let name = args.first().map(|a| String::from_utf8_lossy(a).into_owned()).unwrap_or_default();
            found.push((pid, name));
        }
    }
    found
}

/// Whether `pid` exists and is not a zombie.
pub fn is_alive(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return false };
    // The state follows the parenthesised command name, which may itself hold spaces or parentheses.
    let state = stat.rfind(')').and_then(|i| stat[i + 1..].split_whitespace().next());
    !matches!(state, Some("Z") | Some("X") | None)
}
