//! Where the monitor's statuses come from.
//!
//! A [`StatusSource`] hands the newest status of each stack it sees. [`LocalSource`] subscribes to one stack on
//! this machine over iceoryx2; a source that forwards the statuses of several machines (over Zenoh, say)
//! implements the same trait, and the terminal UI then shows the fleet.

use std::path::{Path, PathBuf};

use ipc_types::StatusSample;
use stack_rt::{create_node, Inlet, IpcNode, Isolation, PublisherFilter, SeqGate};
use stack_supervisor::stack::status::STATUS_FILE_NAME;
use stack_telemetry::live::{LiveEntry, LiveStatus};

use super::MonitorError;

/// Statuses of one or more stacks.
pub trait StatusSource {
    /// The newest status of each stack seen so far (the last one kept after its stack has ended), in a stable
    /// order; empty until the first arrives. Does not block.
    fn poll(&mut self) -> Result<Vec<LiveStatus>, MonitorError>;
}

/// The state a status is given when its stack's supervisor went away without a `finished` status.
pub const GONE: &str = "gone";

/// One stack on this machine, through its status topic.
pub struct LocalSource {
    entry: LiveEntry,
    attached: Option<Attached>,
    last: Option<LiveStatus>,
}

/// The monitor's iceoryx2 presence in the run: dropped as soon as the run ends, so that the supervisor can remove
/// the run's files.
struct Attached {
    // Declared before the node: the port goes first.
    inlet: Inlet<StatusSample>,
    _node: IpcNode,
    config: iceoryx2::config::Config,
}

impl LocalSource {
    /// Subscribes to the status of the stack `entry` describes.
    pub fn attach(entry: LiveEntry) -> Result<Self, MonitorError> {
        let run_tag = entry.run_tag.clone();
        let root = PathBuf::from(&entry.root);
        // A node created after the run removed its root would recreate the folder and leave it behind.
        if !root.is_dir() || !entry.is_alive() {
            return Err(MonitorError::Ended { run_tag, root: entry.root.clone() });
        }
        let isolation = Isolation::new(&entry.run_tag)
            .and_then(|i| i.with_root_path(&root))
            .map_err(|source| MonitorError::Isolation { run_tag: run_tag.clone(), source })?;
        let config = isolation.config();
        let node = create_node(&config, "monitor")
            .map_err(|source| MonitorError::Node { run_tag: run_tag.clone(), source })?;
        // Only the run's own supervisor publishes its status.
        let inlet = Inlet::create(&node, &isolation.service_names().status(), SeqGate::new(entry.run_id))
            .map_err(|source| MonitorError::Port { run_tag, source })?
            .with_filter(PublisherFilter::tree_of(entry.pid));
        Ok(Self { entry, attached: Some(Attached { inlet, _node: node, config }), last: None })
    }

    pub fn run_tag(&self) -> &str {
        &self.entry.run_tag
    }

    /// Leaves the run's iceoryx2 files. If the supervisor is gone and no node of the run is left, the run's files
    /// are removed here as the supervisor would have (it may have tried while this monitor was still attached).
    fn detach(&mut self) {
        let Some(attached) = self.attached.take() else { return };
        let config = attached.config.clone();
        drop(attached);
        if !self.entry.is_alive() {
            let _ = stack_rt::cleanup_dead_nodes(&config);
            // Refuses while any node of the run (a child shutting down) is still alive.
            if stack_rt::remove_run_residue(&config).is_ok() {
                let _ = std::fs::remove_dir_all(&self.entry.root);
            }
        }
    }

    /// The run's last `status.json`, in state [`GONE`] unless it says `finished`.
    fn last_written(&self) -> Option<LiveStatus> {
        let mut status = read_status_file(Path::new(&self.entry.out_dir))?;
        if status.state != "finished" {
            status.state = GONE.into();
        }
        Some(status)
    }
}

/// `status.json` of the run folder `dir`, if it can be read.
pub fn read_status_file(dir: &Path) -> Option<LiveStatus> {
    let bytes = std::fs::read(dir.join(STATUS_FILE_NAME)).ok()?;
    LiveStatus::from_json(&bytes).ok()
}

impl StatusSource for LocalSource {
    fn poll(&mut self) -> Result<Vec<LiveStatus>, MonitorError> {
        if let Some(attached) = self.attached.as_mut() {
            let received = attached
                .inlet
                .receive_latest()
                .map_err(|source| MonitorError::Receive { run_tag: self.entry.run_tag.clone(), source })?;
            if let Some(received) = received {
                let status = LiveStatus::from_json(received.value.json())
                    .map_err(|source| MonitorError::Parse { run_tag: self.entry.run_tag.clone(), source })?;
                self.last = Some(status);
            }
            let finished = self.last.as_ref().is_some_and(|s| s.state == "finished");
            if finished {
                self.detach();
            } else if !self.entry.is_alive() {
                self.detach();
                // The supervisor ended without a last status reaching us: its last file says how far it got.
                let last = self.last_written().or_else(|| self.last.take());
                self.last = last.map(|mut s| {
                    if s.state != "finished" {
                        s.state = GONE.into();
                    }
                    s
                });
            }
        }
        Ok(self.last.iter().cloned().collect())
    }
}
