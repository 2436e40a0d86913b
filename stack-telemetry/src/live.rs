//! The live view of a running stack: the status document the recorder keeps up to date ([`LiveStatus`], on a
//! [`LiveBoard`]), and the registry through which a monitor finds running stacks ([`LiveEntry`]).
//!
//! The same document is published over iceoryx2 (`{prefix}/status`), written to the run folder as `status.json`
//! once a second, forwarded over Zenoh by the bridge, and shown by `supervisor monitor`.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, PoisonError};

use serde::{Deserialize, Serialize};

/// Version of the [`LiveStatus`] document; a reader refuses another.
pub const LIVE_STATUS_VERSION: u32 = 1;

/// Percentiles of one latency over a window (us); all zero with `count` 0 when the window saw no sample.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct WindowPercentiles {
    pub p50: f64,
    pub p99: f64,
    pub p99_9: f64,
    pub max: f64,
    pub count: u64,
}

/// One latency (a hop, a compute time, the plant's lateness) over the last 1, 10 and 60 s of the run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LatencyWindows {
    pub name: String,
    pub last_1s: WindowPercentiles,
    pub last_10s: WindowPercentiles,
    pub last_60s: WindowPercentiles,
}

/// Missed cycles so far, by cause.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MissesByCause {
    pub total: u64,
    pub plant_wakeup: u64,
    pub vcpu_away: u64,
    pub injected: u64,
    pub stack: u64,
}

/// Held or repeated cycles so far, by cause.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct HoldsByCause {
    pub total: u64,
    pub deadline: u64,
    pub invalid: u64,
    pub latched: u64,
    pub plant_watchdog: u64,
    pub repeat_last: u64,
}

/// One child process as the supervisor sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChildStatus {
    /// plant, observer, controller.
    pub name: String,
    /// 0 while none runs.
    pub pid: u32,
    /// running, dead, stalled, restoring, given_up, stopped.
    pub state: String,
    /// Since the running instance was spawned (s).
    pub uptime_s: f64,
    pub restarts: u32,
}

/// Reads `null` as NaN: serde_json writes a non-finite number as `null` (a value fault can put NaN in a sample,
/// and a figure is NaN before the metrics' start).
fn nan_if_null<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(deserializer)?.unwrap_or(f64::NAN))
}

/// One joint at the newest recorded cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct JointStatus {
    /// rad (m for a prismatic joint).
    #[serde(deserialize_with = "nan_if_null")]
    pub position: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub velocity: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub reference: f64,
    /// position - reference.
    #[serde(deserialize_with = "nan_if_null")]
    pub error: f64,
    /// The controller's band (NaN when the cycle had no command); serialised as null then.
    pub band_upper: Option<f64>,
    pub band_lower: Option<f64>,
    /// Applied torque (N m).
    #[serde(deserialize_with = "nan_if_null")]
    pub torque: f64,
    /// Largest |error| so far (after the metrics' start, `metrics.rmse_from`; NaN, null in JSON, before it).
    #[serde(deserialize_with = "nan_if_null")]
    pub max_error: f64,
    /// Tracking RMSE so far (after `metrics.rmse_from`; NaN, null in JSON, before it).
    #[serde(deserialize_with = "nan_if_null")]
    pub rmse: f64,
}

/// The verdict so far: the latency budget and control health, as the end of the run will judge them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LiveVerdict {
    pub pass: bool,
    /// One line per failed check, e.g. `end_to_end p99 312.4 us > 250 us`.
    pub failures: Vec<String>,
}

/// The status of a running stack.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LiveStatus {
    pub version: u32,
    pub run_tag: String,
    /// The supervisor's pid.
    pub pid: u32,
    pub out_dir: String,
    /// Host name, so that a fleet view can tell stacks apart.
    pub host: String,
    /// starting, running, stopping, finished.
    pub state: String,
    pub mode: String,
    pub arm: String,
    pub controller: String,
    pub observer: String,
    pub joint_names: Vec<String>,
    /// Plant time of the newest recorded cycle (s).
    pub elapsed_s: f64,
    /// The run's length (s); None when it runs until stopped.
    pub duration_s: Option<f64>,
    /// Seq of the newest recorded cycle.
    pub seq: u64,
    pub cycles_recorded: u64,
    pub lost_cycles: u64,
    pub telemetry_overflow: u64,
    pub degraded_cycles: u64,
    pub band_violations: u64,
    pub latency: Vec<LatencyWindows>,
    pub misses: MissesByCause,
    pub holds: HoldsByCause,
    pub children: Vec<ChildStatus>,
    pub joints: Vec<JointStatus>,
    pub verdict: LiveVerdict,
    /// Wall-clock time of this document (ms since the Unix epoch).
    pub updated_unix_ms: u64,
}

impl LiveStatus {
    /// The end-to-end p99 over the last second (us); None while that window saw no cycle.
    pub fn e2e_p99_last_1s(&self) -> Option<f64> {
        self.latency.iter().find(|l| l.name == "end_to_end").filter(|l| l.last_1s.count > 0).map(|l| l.last_1s.p99)
    }

    /// Parses a status document, refusing another version.
    pub fn from_json(bytes: &[u8]) -> Result<Self, LiveStatusParseError> {
        let value: serde_json::Value = serde_json::from_slice(bytes).map_err(LiveStatusParseError::Json)?;
        let version = value.get("version").and_then(serde_json::Value::as_u64).unwrap_or(0);
        if version != u64::from(LIVE_STATUS_VERSION) {
            return Err(LiveStatusParseError::Version { found: version });
        }
        serde_json::from_value(value).map_err(LiveStatusParseError::Json)
    }
}

/// A status document that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LiveStatusParseError {
    #[error("status is not valid JSON of the expected shape: {0}")]
    Json(#[source] serde_json::Error),
    #[error("status version {found}, this build reads version {LIVE_STATUS_VERSION}")]
    Version { found: u64 },
}

/// The newest status, shared between the recorder (which fills in the run's figures) and the status thread (which
/// adds the children and publishes it). Off the real-time path: the gate loop never touches it.
#[derive(Debug, Default)]
pub struct LiveBoard {
    status: Mutex<LiveStatus>,
}

impl LiveBoard {
    pub fn new(status: LiveStatus) -> Self {
        Self { status: Mutex::new(status) }
    }

    /// Changes the status in place.
    pub fn update(&self, change: impl FnOnce(&mut LiveStatus)) {
        change(&mut self.status.lock().unwrap_or_else(PoisonError::into_inner));
    }

    /// A copy of the newest status.
    pub fn snapshot(&self) -> LiveStatus {
        self.status.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }
}

// ---- The registry of running stacks ----

/// Where running stacks announce themselves: one `<run_tag>.json` per stack, removed when it ends.
pub fn registry_dir() -> PathBuf {
    std::env::temp_dir().join("robot-stack-live")
}

/// What a monitor needs to attach to a running stack.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LiveEntry {
    pub run_tag: String,
    /// iceoryx2's root path of the run.
    pub root: String,
    pub run_id: u64,
    /// The supervisor's pid (an entry whose process is gone is stale).
    pub pid: u32,
    pub out_dir: String,
    /// When the run started (ms since the Unix epoch).
    pub started_unix_ms: u64,
}

impl LiveEntry {
    /// The registry file of this entry.
    pub fn path_in(&self, dir: &Path) -> PathBuf {
        dir.join(format!("{}.json", self.run_tag))
    }

    /// Whether the supervisor that wrote the entry still runs (a zombie does not).
    pub fn is_alive(&self) -> bool {
        process_is_alive(self.pid)
    }
}

/// Whether process `pid` exists and has not exited (a zombie, exited but not yet reaped, counts as gone).
pub fn process_is_alive(pid: u32) -> bool {
    if pid == 0 || pid > i32::MAX as u32 {
        return false;
    }
    // SAFETY: kill with signal 0 only checks that the process exists and may be signalled.
    let exists = unsafe { libc::kill(pid as libc::pid_t, 0) } == 0
        || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM);
    if !exists {
        return false;
    }
    // The state letter follows the parenthesised command name, which may itself hold spaces or parentheses.
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => !matches!(stat.rfind(')').and_then(|i| stat[i + 1..].split_whitespace().next()), Some("Z" | "X")),
        Err(_) => true,
    }
}

/// A registry entry could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error("creating the registry folder {}: {source}", dir.display())]
    CreateDir {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing the registry entry {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A registered stack: its entry is removed when this is dropped.
#[derive(Debug)]
pub struct RegisteredGuard {
    path: PathBuf,
}

impl RegisteredGuard {
    /// The entry's file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for RegisteredGuard {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Writes `bytes` to `path` so that a reader sees the old file or the new one, never a part: a temporary file
/// beside it, then a rename over it.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // Not ending in `.json`: a half-written file is never taken for an entry.
    let temp = path.with_file_name(format!(".{name}.{}.tmp", std::process::id()));
    let written = std::fs::write(&temp, bytes).and_then(|()| std::fs::rename(&temp, path));
    if written.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    written
}

/// Announces a running stack in [`registry_dir`] until the guard is dropped.
pub fn register(entry: &LiveEntry) -> Result<RegisteredGuard, RegisterError> {
    register_in(&registry_dir(), entry)
}

fn register_in(dir: &Path, entry: &LiveEntry) -> Result<RegisteredGuard, RegisterError> {
    std::fs::create_dir_all(dir).map_err(|source| RegisterError::CreateDir { dir: dir.to_path_buf(), source })?;
    let path = entry.path_in(dir);
    // Serialising these plain fields cannot fail.
    let bytes = serde_json::to_vec_pretty(entry).unwrap_or_default();
    write_atomically(&path, &bytes).map_err(|source| RegisterError::Write { path: path.clone(), source })?;
    Ok(RegisteredGuard { path })
}

/// The stacks running now, newest first. Entries whose supervisor is gone are removed; unreadable ones skipped.
pub fn list_live() -> Vec<LiveEntry> {
    list_live_in(&registry_dir())
}

fn list_live_in(dir: &Path) -> Vec<LiveEntry> {
    let Ok(files) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut live = Vec::new();
    for path in files.flatten().map(|f| f.path()) {
        if path.extension().is_none_or(|e| e != "json") {
            continue;
        }
        let Some(entry) = std::fs::read(&path).ok().and_then(|b| serde_json::from_slice::<LiveEntry>(&b).ok()) else {
            continue;
        };
        if entry.is_alive() {
            live.push(entry);
        } else {
            let _ = std::fs::remove_file(&path);
        }
    }
    live.sort_by(|a, b| b.started_unix_ms.cmp(&a.started_unix_ms).then_with(|| a.run_tag.cmp(&b.run_tag)));
    live
}

/// No running stack fits what was asked for.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ResolveError {
    #[error("no running stack found in {} (start one with `supervisor run`)", dir.display())]
    NoneRunning { dir: PathBuf },
    #[error("no running stack matches {run}; running: {}", running_list(running))]
    NoMatch {
        run: String,
        /// `run_tag (out_dir)` of each running stack.
        running: Vec<String>,
    },
}

fn running_list(running: &[String]) -> String {
    if running.is_empty() {
        "none".into()
    } else {
        running.join(", ")
    }
}

/// The running stack `run` names: a run tag, or a run's output folder; `None` picks the newest running stack.
pub fn resolve(run: Option<&str>) -> Result<LiveEntry, ResolveError> {
    resolve_in(&registry_dir(), run)
}

fn resolve_in(dir: &Path, run: Option<&str>) -> Result<LiveEntry, ResolveError> {
    let live = list_live_in(dir);
    let Some(run) = run else {
        return live.into_iter().next().ok_or_else(|| ResolveError::NoneRunning { dir: dir.to_path_buf() });
    };
    // A folder is compared after canonicalisation (the supervisor registers its canonical out_dir).
    let folder = std::fs::canonicalize(run).ok();
    let matches = |entry: &LiveEntry| {
        entry.run_tag == run
            || folder.as_ref().is_some_and(|f| std::fs::canonicalize(&entry.out_dir).is_ok_and(|o| o == *f))
    };
    if let Some(found) = live.iter().find(|e| matches(e)) {
        return Ok(found.clone());
    }
    let running = live.iter().map(|e| format!("{} ({})", e.run_tag, e.out_dir)).collect();
    Err(ResolveError::NoMatch { run: run.to_string(), running })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A registry folder of its own per test (the tests run in parallel), removed at the end.
    struct Registry(PathBuf);

    impl Registry {
        fn new(label: &str) -> Self {
            let dir = std::env::temp_dir().join(format!("live-registry-test-{label}-{}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            Self(dir)
        }
    }

    impl Drop for Registry {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    /// A pid no process has: above the kernel's largest (pid_max is at most 2^22).
    const GONE_PID: u32 = 0x7fff_0000;

    fn entry(tag: &str, pid: u32, out_dir: &Path, started_unix_ms: u64) -> LiveEntry {
        LiveEntry {
            run_tag: tag.into(),
            root: stack_rt::run_root(tag).display().to_string(),
            run_id: 1,
            pid,
            out_dir: out_dir.display().to_string(),
            started_unix_ms,
        }
    }

    #[test]
    fn resolve_finds_by_tag_folder_or_newest_and_drops_stale_entries() {
        let registry = Registry::new("resolve");
        let me = std::process::id();
        let old_dir = registry.0.join("runs/old");
        let new_dir = registry.0.join("runs/new");
        std::fs::create_dir_all(&old_dir).unwrap();
        std::fs::create_dir_all(&new_dir).unwrap();
        let _old = register_in(&registry.0, &entry("ax-old", me, &old_dir.canonicalize().unwrap(), 1_000)).unwrap();
        let _new = register_in(&registry.0, &entry("ax-new", me, &new_dir.canonicalize().unwrap(), 2_000)).unwrap();
        let stale = register_in(&registry.0, &entry("ax-stale", GONE_PID, &new_dir, 3_000)).unwrap();
        let stale_path = stale.path().to_path_buf();
        std::mem::forget(stale);
        assert!(stale_path.is_file());
        // A folder given by another spelling of its path (a `..` in it) matches once canonicalised.
        let old_by_other_path = registry.0.join("runs/new/../old");
        let cases: [(Option<&str>, Result<&str, ()>); 6] = [
            (None, Ok("ax-new")),
            (Some("ax-old"), Ok("ax-old")),
            (Some(new_dir.to_str().unwrap()), Ok("ax-new")),
            (Some(old_by_other_path.to_str().unwrap()), Ok("ax-old")),
            (Some("ax-stale"), Err(())),
            (Some("no-such-run"), Err(())),
        ];
        for (run, expected) in cases {
            let found = resolve_in(&registry.0, run);
            match expected {
                Ok(tag) => assert_eq!(found.map(|e| e.run_tag), Ok(tag.to_string()), "{run:?}"),
                Err(()) => {
                    let message = found.expect_err("no match").to_string();
                    assert!(message.contains(run.unwrap()), "{run:?}: {message}");
                    assert!(message.contains("ax-old") && message.contains("ax-new"), "{message}");
                    let running = message.split("running: ").nth(1).unwrap_or_default();
                    assert!(!running.contains("ax-stale"), "a stale entry is not listed as running: {message}");
                }
            }
        }
        assert!(!stale_path.exists(), "the entry of a gone supervisor is removed");
    }

    #[test]
    fn resolve_without_running_stacks_says_where_it_looked() {
        let registry = Registry::new("none");
        let none = resolve_in(&registry.0, None).expect_err("nothing registered");
        assert_eq!(none, ResolveError::NoneRunning { dir: registry.0.clone() });
        assert!(none.to_string().starts_with(&format!("no running stack found in {}", registry.0.display())));
        let named = resolve_in(&registry.0, Some("ax-1")).expect_err("nothing registered").to_string();
        assert_eq!(named, "no running stack matches ax-1; running: none");
    }

    #[test]
    fn an_entry_lasts_as_long_as_its_guard() {
        let registry = Registry::new("guard");
        let guard = register_in(&registry.0, &entry("ax-guard", std::process::id(), &registry.0, 5)).unwrap();
        let listed = list_live_in(&registry.0);
        assert_eq!(listed.iter().map(|e| e.run_tag.as_str()).collect::<Vec<_>>(), ["ax-guard"]);
        let left: Vec<_> = std::fs::read_dir(&registry.0).unwrap().flatten().map(|f| f.file_name()).collect();
        assert_eq!(left.len(), 1, "no temporary file is left beside the entry: {left:?}");
        drop(guard);
        assert!(list_live_in(&registry.0).is_empty());
    }

    #[test]
    fn a_status_with_non_finite_figures_reads_back() {
        let joint = JointStatus { position: f64::NAN, rmse: f64::NAN, max_error: 0.0, ..Default::default() };
        let status = LiveStatus { version: LIVE_STATUS_VERSION, joints: vec![joint], ..Default::default() };
        let json = serde_json::to_vec(&status).unwrap();
        let back = LiveStatus::from_json(&json).expect("a status with NaN figures reads back");
        assert!(back.joints[0].position.is_nan() && back.joints[0].rmse.is_nan());
        assert_eq!(back.joints[0].max_error, 0.0);
    }
}
