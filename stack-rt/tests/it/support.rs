//! Per-test isolation and the leftover check.

use std::path::{Path, PathBuf};

use stack_rt::Isolation;

/// Start of the per-test iceoryx2 root paths, `/tmp/srt-{tag}` (short: socket paths hold at
/// most 107 bytes).
pub const TEST_ROOT_START: &str = "/tmp/srt-";
/// iceoryx2's default root path, checked too in case something ignores the configured one.
pub const DEFAULT_ROOT: &str = "/tmp/iceoryx2";
pub const SHM_DIR: &str = "/dev/shm";

/// A test's isolation. Derefs to [`Isolation`]. Dropping it (also while a failed test unwinds)
/// removes the run's residue and empty directories, best effort; [`assert_clean`] checks first.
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

/// A unique isolation with its own root path `{TEST_ROOT_START}{tag}`. Keep the base short
/// (at most 8 bytes): root path and tag share the 107-byte socket path budget.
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

/// Everything iceoryx2 left behind for `isolation`: /dev/shm entries with its prefix, any file
/// under its root path, and files with its prefix under the default root path.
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

/// Removes the (empty) directory tree iceoryx2 created under the test's root path. Uses
/// `remove_dir`, which fails on a non-empty directory, so it never deletes a file.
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
/// iceoryx2 keeps one file per prefix on purpose (the global management segment, a node
/// counter); everything else must already be gone. `remove_run_residue` then removes that one.
pub fn assert_clean(isolation: &Isolation) {
    let found: Vec<PathBuf> =
        leftovers(isolation).into_iter().filter(|path| !path.to_string_lossy().ends_with(".global_mgmt")).collect();
    assert!(found.is_empty(), "iceoryx2 resources left behind: {found:#?}");
    assert_eq!(stack_rt::remove_run_residue(&isolation.config()), Ok(true));
    let found = leftovers(isolation);
    assert!(found.is_empty(), "left behind after remove_run_residue: {found:#?}");
    remove_empty_dirs(&isolation.root_path());
}

/// Percentile of sorted values.
pub fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// "p50 .. max" line in microseconds.
pub fn summary_us(label: &str, mut values_ns: Vec<u64>) -> String {
    values_ns.sort_unstable();
    let us = |ns: u64| ns as f64 / 1000.0;
    format!(
        "{label}: n={} p50={:.1}us p90={:.1}us p99={:.1}us p99.9={:.1}us max={:.1}us",
        values_ns.len(),
        us(percentile(&values_ns, 50.0)),
        us(percentile(&values_ns, 90.0)),
        us(percentile(&values_ns, 99.0)),
        us(percentile(&values_ns, 99.9)),
        us(values_ns.last().copied().unwrap_or(0)),
    )
}
