//! `stack-bridge publish`: one run's iceoryx2 status topic in, its status and joint states out over Zenoh.
//!
//! The bridge opens the status topic as a subscriber with a node of its own, and nothing else of the run: it
//! never sees a topic of the cycle, so nothing it does (or fails to do) reaches the stack. It polls the topic
//! (a status comes ten times a second) and puts every status on Zenoh with congestion control `Drop`, so a slow
//! or absent network costs it nothing but the samples. A session that cannot be opened (the listening port
//! taken, say) is reported and tried again with a backoff.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use ipc_types::StatusSample;
use stack_rt::child::{die_with_parent, ChildError};
use stack_rt::StopSignal;
use stack_rt::{
    create_node, Inlet, Isolation, IsolationCreateError, NodeCreateError, PortCreateError, PublisherFilter, SeqGate,
};
use stack_supervisor::remote::ZenohEndpoint;
use stack_telemetry::live::LiveStatus;
use zenoh::qos::CongestionControl::Drop;
use zenoh::Wait;

use crate::messages::{stack_prefix, JointStates};
use crate::session::{self, Problems, Role};

/// What `publish` is asked for.
#[derive(Debug, Clone)]
pub struct PublishArgs {
    pub run_tag: String,
    pub root: PathBuf,
    pub run_id: u64,
    pub endpoint: ZenohEndpoint,
    pub role: Role,
    /// The supervisor that launched the bridge: it stops when that one is gone.
    pub parent_pid: Option<u32>,
}

/// Why the bridge could not attach to the run.
#[derive(Debug, thiserror::Error)]
pub enum PublishError {
    #[error("--run-tag {tag} / --root {root}: {source}")]
    Isolation { tag: String, root: String, source: IsolationCreateError },
    #[error("iceoryx2 node: {0}")]
    Node(#[from] NodeCreateError),
    #[error("the run's status topic {name}: {source}")]
    StatusTopic { name: String, source: PortCreateError },
    #[error("--parent-pid: {0}")]
    Parent(#[from] ChildError),
}

/// Why the bridge stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// SIGINT or SIGTERM.
    Stopped,
    /// A status said `finished` (it was forwarded first).
    Finished,
    /// The supervisor (from `--parent-pid` or the status) is gone.
    SupervisorGone,
}

/// How often the topic is polled.
const POLL: Duration = Duration::from_millis(20);
/// How often the session's connections are counted (and a change reported).
const CENSUS_PERIOD: Duration = Duration::from_secs(1);
/// Waits between attempts to open the session: from the first, doubling up to the last.
const OPEN_BACKOFF: (Duration, Duration) = (Duration::from_secs(1), Duration::from_secs(10));
/// After the final status, before the session closes: time for the last samples to leave.
const LINGER: Duration = Duration::from_millis(200);

/// Forwards the run's statuses until a stop, a finished run or the supervisor's end.
pub fn publish(args: &PublishArgs, stop: &StopSignal) -> Result<Ended, PublishError> {
    if args.parent_pid.is_some() {
        die_with_parent(args.parent_pid)?;
    }
    let isolation = Isolation::new(&args.run_tag).and_then(|i| i.with_root_path(&args.root)).map_err(|source| {
        PublishError::Isolation { tag: args.run_tag.clone(), root: args.root.display().to_string(), source }
    })?;
    let config = isolation.config();
    let node = create_node(&config, "bridge")?;
    let topic = isolation.service_names().status();
    let mut inlet = Inlet::<StatusSample>::create(&node, &topic, SeqGate::new(args.run_id))
        .map_err(|source| PublishError::StatusTopic { name: topic.name.clone(), source })?
        .with_filter(args.parent_pid.map_or_else(PublisherFilter::parent_tree, PublisherFilter::tree_of));
    let mut link = Link::new(args);
    let mut supervisor_pid = args.parent_pid;
    let ended = loop {
        if stop.is_stop_requested() {
            break Ended::Stopped;
        }
        let mut finished = false;
        loop {
            match inlet.receive() {
                Ok(Some(received)) => {
                    link.problems.clear("iceoryx2");
                    if let Some(status) = link.forward(received.value.json()) {
                        supervisor_pid = supervisor_pid.or(Some(status.pid).filter(|pid| *pid != 0));
                        finished |= status.state == "finished";
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    link.problems.report("iceoryx2", format_args!("receiving from {}: {e:?}", topic.name));
                    break;
                }
            }
        }
        if finished {
            break Ended::Finished;
        }
        if supervisor_pid.is_some_and(|pid| !process_exists(pid)) {
            break Ended::SupervisorGone;
        }
        link.maintain();
        std::thread::sleep(POLL);
    };
    // The run's iceoryx2 side goes first: the supervisor waits for its monitors' nodes to go before it cleans up.
    drop(inlet);
    drop(node);
    if ended == Ended::Finished {
        std::thread::sleep(LINGER);
    }
    drop(link);
    Ok(ended)
}

/// Whether a process `pid` exists (one we may not signal exists too).
fn process_exists(pid: u32) -> bool {
    // SAFETY: kill with signal 0 only checks that the process exists.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// The Zenoh side of the bridge: the session when it is open, and when to try again when it is not.
struct Link {
    endpoint: ZenohEndpoint,
    role: Role,
    run_tag: String,
    /// This machine's name, for a status that names no host.
    local_host: String,
    session: Option<zenoh::Session>,
    next_open: Instant,
    backoff: Duration,
    next_census: Instant,
    /// Routers and peers connected at the last census.
    connected: Option<(usize, usize)>,
    problems: Problems,
}

impl Link {
    fn new(args: &PublishArgs) -> Self {
        let now = Instant::now();
        let mut link = Self {
            endpoint: args.endpoint.clone(),
            role: args.role,
            run_tag: args.run_tag.clone(),
            local_host: host_name(),
            session: None,
            next_open: now,
            backoff: OPEN_BACKOFF.0,
            next_census: now,
            connected: None,
            problems: Problems::default(),
        };
        link.maintain();
        link
    }

    /// Opens the session when it is due, and reports a change in what it is connected to.
    fn maintain(&mut self) {
        let now = Instant::now();
        if self.session.is_none() && now >= self.next_open {
            let opened = session::config(std::slice::from_ref(&self.endpoint), self.role)
                .and_then(|config| zenoh::open(config).wait());
            match opened {
                Ok(session) => {
                    self.problems.clear("zenoh session");
                    let how = match self.role {
                        Role::Listen => "listening on",
                        Role::Connect => "connecting to",
                    };
                    eprintln!("stack-bridge: zenoh: {how} {}", self.endpoint);
                    self.session = Some(session);
                    self.backoff = OPEN_BACKOFF.0;
                }
                Err(e) => {
                    let retry = self.backoff;
                    self.problems.report(
                        "zenoh session",
                        format_args!("opening it on {}: {e}; trying again every {} s", self.endpoint, retry.as_secs()),
                    );
                    self.next_open = now + retry;
                    self.backoff = (retry * 2).min(OPEN_BACKOFF.1);
                }
            }
        }
        if let Some(session) = &self.session {
            if now >= self.next_census {
                self.next_census = now + CENSUS_PERIOD;
                let info = session.info();
                let count = (info.routers_zid().wait().count(), info.peers_zid().wait().count());
                if self.connected != Some(count) {
                    self.connected = Some(count);
                    eprintln!("stack-bridge: zenoh: {} routers and {} peers connected", count.0, count.1);
                }
            }
        }
    }

    /// Puts the status `json` and its joint states on Zenoh; returns the status if it could be read.
    fn forward(&mut self, json: &[u8]) -> Option<LiveStatus> {
        let status = match LiveStatus::from_json(json) {
            Ok(status) => status,
            Err(e) => {
                self.problems.report("status", e);
                return None;
            }
        };
        self.problems.clear("status");
        let host = if status.host.is_empty() { &self.local_host } else { &status.host };
        let prefix = stack_prefix(host, &self.run_tag);
        let joint_states = serde_json::to_vec(&JointStates::of(&status)).unwrap_or_default();
        if let Some(session) = &self.session {
            // Drop, not Block: a congested or absent network loses samples and never holds the bridge up.
            let put = |key: String, payload: Vec<u8>| session.put(key, payload).congestion_control(Drop).wait();
            let put = put(format!("{prefix}/status"), json.to_vec())
                .and_then(|()| put(format!("{prefix}/joint_states"), joint_states));
            match put {
                Ok(()) => self.problems.clear("zenoh put"),
                Err(e) => self.problems.report("zenoh put", format_args!("{prefix}: {e}")),
            }
        }
        Some(status)
    }
}

/// This machine's host name (`unknown` if it has none).
pub fn host_name() -> String {
    let mut buffer = [0u8; 256];
    // SAFETY: gethostname writes at most `len` bytes into the buffer we own.
    let rc = unsafe { libc::gethostname(buffer.as_mut_ptr().cast(), buffer.len()) };
    let end = buffer.iter().position(|b| *b == 0).unwrap_or(buffer.len());
    if rc != 0 || end == 0 {
        return "unknown".into();
    }
    String::from_utf8_lossy(&buffer[..end]).into_owned()
}
