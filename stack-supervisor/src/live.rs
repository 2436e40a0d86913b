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

/// One joint at the newest recorded cycle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct JointStatus {
    /// rad (m for a prismatic joint).
    pub position: f64,
    pub velocity: f64,
    pub reference: f64,
    /// position - reference.
    pub error: f64,
    /// The controller's band (NaN when the cycle had no command); serialised as null then.
    pub band_upper: Option<f64>,
    pub band_lower: Option<f64>,
    /// Applied torque (N m).
    pub torque: f64,
    /// Largest |error| so far (after the metrics' start, `metrics.rmse_from`).
    pub max_error: f64,
    /// Tracking RMSE so far (after `metrics.rmse_from`).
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

    /// Whether the supervisor that wrote the entry still runs.
    pub fn is_alive(&self) -> bool {
        // SAFETY: kill with signal 0 only checks that the process exists and may be signalled.
        self.pid != 0 && unsafe { libc::kill(self.pid as libc::pid_t, 0) } == 0
    }
}
