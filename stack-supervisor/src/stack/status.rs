//! The status thread: publishes the run's live status for monitors and keeps `status.json` in the run folder.
//!
//! Ten times a second it takes the board's newest status (the run's figures), adds what only the supervisor
//! knows at that moment (the children, the run's state, the host, the time), and publishes it on
//! `{prefix}/status`; once a second it also writes it to `status.json`. It registers the run where monitors look
//! for running stacks while it lasts. At the end it publishes and writes a last status in state `finished`.
//!
//! It runs at normal priority on the helper core and shares nothing with the gate loop but the board's mutex
//! (which the gate loop does not take) and [`Shared`]'s atomics: a slow or failing status never delays a cycle,
//! and a failure here costs the live view, never the run.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{self, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use ipc_types::{Header, StatusSample, TopicSpec};
use stack_rt::{create_node, monotonic_ns, IpcNode, Outlet, StopSignal, NS_PER_S};

use super::shared::{Shared, CHILDREN};
use stack_telemetry::live::{self, ChildStatus, LiveBoard, LiveEntry, LiveStatus};

/// How often the status is published.
const PUBLISH_PERIOD: Duration = Duration::from_millis(100);
/// How often `status.json` is rewritten.
const FILE_PERIOD: Duration = Duration::from_secs(1);
/// How often the one-line status on stderr is redrawn.
const LINE_PERIOD: Duration = Duration::from_millis(500);
/// How long the end waits for attached monitors to detach (they do on the `finished` status), so that the run's
/// iceoryx2 files can be removed with no node of another process left on them.
const DETACH_WAIT: Duration = Duration::from_secs(1);
/// The name of the file the status is kept in, in the run folder.
pub const STATUS_FILE_NAME: &str = "status.json";

/// What the status thread needs to know of the run.
pub(super) struct StatusPlan {
    pub(super) config: iceoryx2::config::Config,
    pub(super) topic: TopicSpec<StatusSample>,
    pub(super) entry: LiveEntry,
    pub(super) out_dir: PathBuf,
    pub(super) helper_core: Option<usize>,
    /// Redraw the one-line status on stderr.
    pub(super) live_line: bool,
    /// The cycle period (s).
    pub(super) dt: f64,
    /// The supervisor's own iceoryx2 nodes of this run, besides the status thread's.
    pub(super) own_nodes: usize,
}

/// The running status thread.
pub(super) struct StatusThread {
    finish: mpsc::Sender<()>,
    handle: JoinHandle<Vec<String>>,
}

impl StatusThread {
    /// Starts the thread.
    pub(super) fn start(
        plan: StatusPlan,
        board: Arc<LiveBoard>,
        shared: Arc<Shared>,
        stop: StopSignal,
    ) -> std::io::Result<Self> {
        let (finish, finish_rx) = mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("status".into())
            .spawn(move || status_thread(plan, &board, &shared, &stop, &finish_rx))?;
        Ok(Self { finish, handle })
    }

    /// Publishes the `finished` status, waits for the thread and returns its warnings.
    pub(super) fn finish(self) -> Vec<String> {
        let _ = self.finish.send(());
        self.handle.join().unwrap_or_else(|_| vec!["supervisor: live status: the status thread panicked".into()])
    }
}

/// The status thread's loop.
fn status_thread(
    plan: StatusPlan,
    board: &LiveBoard,
    shared: &Shared,
    stop: &StopSignal,
    finish: &mpsc::Receiver<()>,
) -> Vec<String> {
    // On the helper core first, then at normal priority (see the recorder thread for why in this order).
    if let Some(core) = plan.helper_core {
        let _ = stack_rt::pin_current_thread(core);
    }
    let _ = stack_rt::set_normal_scheduling();
    let mut warnings = Vec::new();
    let mut warn = |text: String| warnings.push(format!("supervisor: live status: {text}"));
    let host = host_name();
    let mut publisher = match Publisher::open(&plan) {
        Ok(publisher) => Some(publisher),
        Err(e) => {
            warn(format!("{e}; `supervisor monitor` cannot attach to this run"));
            None
        }
    };
    let file = plan.out_dir.join(STATUS_FILE_NAME);
    let mut line = plan.live_line.then(LiveLine::default);
    let mut registered = None;
    let mut register_tried = false;
    let mut next_file = Instant::now();
    let mut file_failed = false;
    let mut publish_failed = false;
    loop {
        let finished = !matches!(finish.recv_timeout(PUBLISH_PERIOD), Err(RecvTimeoutError::Timeout));
        let status = compose(board.snapshot(), shared, stop, &host, plan.dt, finished);
        let json = serde_json::to_vec(&status);
        if let (Some(publisher), Ok(json)) = (publisher.as_mut(), &json) {
            if let Err(e) = publisher.publish(json) {
                if !std::mem::replace(&mut publish_failed, true) {
                    warn(e);
                }
            }
        }
        // Registered once the status can be received: a monitor that finds the run can attach at once.
        if !register_tried && publisher.is_some() {
            register_tried = true;
            match live::register(&plan.entry) {
                Ok(guard) => registered = Some(guard),
                Err(e) => warn(format!("{e}; `supervisor monitor` will not find this run")),
            }
        }
        if finished || Instant::now() >= next_file {
            next_file = Instant::now() + FILE_PERIOD;
            let written = serde_json::to_vec_pretty(&status)
                .map_err(std::io::Error::other)
                .and_then(|bytes| live::write_atomically(&file, &bytes));
            if let Err(e) = written {
                if !std::mem::replace(&mut file_failed, true) {
                    warn(format!("writing {}: {e}", file.display()));
                }
            }
        }
        if let Some(line) = line.as_mut() {
            line.show(&status);
        }
        if finished {
            break;
        }
    }
    if let Some(line) = line.as_mut() {
        line.clear();
    }
    if let Some(publisher) = &publisher {
        if publisher.oversize > 0 {
            warn(format!(
                "{} status documents exceeded the sample's {} bytes and were not sent",
                publisher.oversize,
                ipc_types::STATUS_JSON_CAPACITY
            ));
        }
        wait_for_monitors(&plan.config, plan.own_nodes + 1, DETACH_WAIT);
    }
    drop(registered);
    drop(publisher);
    warnings
}

/// Waits until no more than `own` nodes of the run are alive (monitors detach when they see `finished`), or
/// `within` has passed.
fn wait_for_monitors(config: &iceoryx2::config::Config, own: usize, within: Duration) {
    let until = Instant::now() + within;
    while Instant::now() < until {
        match stack_rt::node_census(config) {
            Ok(census) if census.alive > own => std::thread::sleep(Duration::from_millis(20)),
            _ => return,
        }
    }
}

/// The board's status completed with the children, the run's state, the host and the time.
fn compose(
    mut status: LiveStatus,
    shared: &Shared,
    stop: &StopSignal,
    host: &str,
    dt: f64,
    finished: bool,
) -> LiveStatus {
    let seq = shared.seq.load(Ordering::Acquire);
    // Until the recorder reports recorded cycles, the gate loop's cycle counter says how far the run is.
    if status.cycles_recorded == 0 {
        status.seq = seq;
        status.elapsed_s = control_scenario::laws::cycle_time(seq, dt);
    }
    status.state = if finished {
        "finished"
    } else if stop.is_stop_requested() || shared.shutting_down.load(Ordering::Acquire) {
        "stopping"
    } else if seq > 0 || status.seq > 0 {
        "running"
    } else {
        "starting"
    }
    .into();
    status.version = live::LIVE_STATUS_VERSION;
    status.pid = std::process::id();
    status.host = host.to_string();
    status.children = children(shared);
    status.updated_unix_ms = unix_ms();
    status
}

/// Each child as the warden's atomics describe it.
fn children(shared: &Shared) -> Vec<ChildStatus> {
    let now_ns = monotonic_ns();
    CHILDREN
        .iter()
        .enumerate()
        .map(|(idx, kind)| {
            let pid = shared.pid[idx].load(Ordering::Acquire);
            let state = if shared.stalled[idx].load(Ordering::Acquire) {
                "stalled"
            } else if shared.dead[idx].load(Ordering::Acquire) {
                if pid != 0 {
                    // Spawned again, not yet ready with its checkpoint.
                    "restoring"
                } else if shared.gave_up.load(Ordering::Acquire) && !shared.restore_pending[idx].load(Ordering::Acquire)
                {
                    "given_up"
                } else {
                    "dead"
                }
            } else if pid == 0 {
                "stopped"
            } else {
                "running"
            };
            let spawned_ns = shared.spawned_ns[idx].load(Ordering::Acquire);
            let uptime_s = if pid == 0 { 0.0 } else { now_ns.saturating_sub(spawned_ns) as f64 / NS_PER_S as f64 };
            ChildStatus {
                name: kind.as_str().to_string(),
                pid,
                state: state.into(),
                uptime_s,
                restarts: shared.restarts[idx].load(Ordering::Acquire),
            }
        })
        .collect()
}

/// Milliseconds since the Unix epoch (0 if the clock is before it).
pub(super) fn unix_ms() -> u64 {
    SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// This machine's host name (empty if it cannot be read).
fn host_name() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most `buf.len()` bytes into the buffer it is given.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let len = buf.iter().position(|b| *b == 0).unwrap_or(buf.len());
    if ok {
        String::from_utf8_lossy(&buf[..len]).into_owned()
    } else {
        String::new()
    }
}

/// The status topic's sending end, with its own node.
struct Publisher {
    // Declared before the node: the port goes first.
    outlet: Outlet<StatusSample>,
    _node: IpcNode,
    sample: Box<StatusSample>,
    run_id: u64,
    seq: u64,
    /// Documents that did not fit a sample.
    oversize: u64,
}

impl Publisher {
    fn open(plan: &StatusPlan) -> Result<Self, String> {
        let node = create_node(&plan.config, "status").map_err(|e| format!("iceoryx2 node: {e}"))?;
        let outlet = Outlet::create(&node, &plan.topic).map_err(|e| format!("status topic: {e}"))?;
        Ok(Self { outlet, _node: node, sample: Box::default(), run_id: plan.entry.run_id, seq: 0, oversize: 0 })
    }

    /// Sends one document; one over the sample's capacity is counted and not sent.
    fn publish(&mut self, json: &[u8]) -> Result<(), String> {
        if self.sample.set_json(json).is_err() {
            self.oversize += 1;
            return Ok(());
        }
        // The seq counts status samples, so that a monitor's seq gate takes each once.
        self.sample.header = Header::new(self.run_id, self.seq, 0);
        self.seq += 1;
        self.outlet.publish(&self.sample).map(drop).map_err(|e| format!("publishing: {e}"))
    }
}

/// The one-line status redrawn in place on stderr.
#[derive(Default)]
struct LiveLine {
    last: Option<Instant>,
    shown: bool,
}

impl LiveLine {
    fn show(&mut self, status: &LiveStatus) {
        if self.last.is_some_and(|t| t.elapsed() < LINE_PERIOD) {
            return;
        }
        self.last = Some(Instant::now());
        self.shown = true;
        let mut err = std::io::stderr().lock();
        // Carriage return and erase-line: the line is rewritten in place.
        let _ = write!(err, "\r\x1b[2K{}", line_text(status));
        let _ = err.flush();
    }

    /// Erases the line, so that the report starts on a clean one.
    fn clear(&mut self) {
        if self.shown {
            let mut err = std::io::stderr().lock();
            let _ = write!(err, "\r\x1b[2K");
            let _ = err.flush();
        }
    }
}

/// `  12.3 / 20.0 s | e2e p99 (1 s) 84 us | misses 3 | holds 0`.
fn line_text(status: &LiveStatus) -> String {
    let length = match status.duration_s {
        Some(duration) => format!("{:6.1} / {duration:.1} s", status.elapsed_s),
        None => format!("{:6.1} s, until stopped", status.elapsed_s),
    };
    let e2e = status.e2e_p99_last_1s().map_or_else(|| "-".to_string(), |p99| format!("{p99:.0} us"));
    format!("{length} | e2e p99 (1 s) {e2e} | misses {} | holds {}", status.misses.total, status.holds.total)
}

#[cfg(test)]
mod tests {
    use super::*;
    use stack_telemetry::live::{LatencyWindows, WindowPercentiles};

    #[test]
    fn the_live_line_shows_progress_latency_misses_and_holds() {
        let mut status = LiveStatus { elapsed_s: 12.34, duration_s: Some(20.0), ..LiveStatus::default() };
        status.misses.total = 3;
        assert_eq!(line_text(&status), "  12.3 / 20.0 s | e2e p99 (1 s) - | misses 3 | holds 0");
        let p99 = WindowPercentiles { p99: 84.2, count: 1000, ..WindowPercentiles::default() };
        status.latency.push(LatencyWindows { name: "end_to_end".into(), last_1s: p99, last_10s: p99, last_60s: p99 });
        status.duration_s = None;
        status.holds.total = 2;
        assert_eq!(line_text(&status), "  12.3 s, until stopped | e2e p99 (1 s) 84 us | misses 3 | holds 2");
    }

    #[test]
    fn children_are_described_from_the_warden_threads_atomics() {
        let shared = Shared::new(0);
        let states = |shared: &Shared| children(shared).into_iter().map(|c| c.state).collect::<Vec<_>>();
        assert_eq!(states(&shared), ["stopped", "stopped", "stopped"]);
        for idx in 0..3 {
            shared.note_spawn(idx, 100 + idx as u32);
        }
        assert_eq!(states(&shared), ["running", "running", "running"]);
        // The observer is stalled; the controller died and waits for its restart.
        shared.stalled[1].store(true, Ordering::Release);
        shared.dead[2].store(true, Ordering::Release);
        shared.restore_pending[2].store(true, Ordering::Release);
        shared.note_exit(2);
        assert_eq!(states(&shared), ["running", "stalled", "dead"]);
        shared.note_spawn(2, 200);
        shared.restarts[2].store(1, Ordering::Release);
        let controller = &children(&shared)[2];
        assert_eq!((controller.state.as_str(), controller.pid, controller.restarts), ("restoring", 200, 1));
        // The plant died past the restart cap.
        shared.dead[0].store(true, Ordering::Release);
        shared.note_exit(0);
        shared.gave_up.store(true, Ordering::Release);
        assert_eq!(states(&shared)[0], "given_up");
    }
}
