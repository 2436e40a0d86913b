//! Raw iceoryx2 between processes: this one (the initiator) and one or more peers, the supervisor binary
//! re-executed as `supervisor bench-peer` (hidden), each pinned as its [`RtRequest`] says.
//!
//! - Event ping-pong: at each tick of an absolute 1 kHz grid the initiator stamps t0, sends a ping (an
//!   `ipc_types::Header` carrying the seq) and notifies; the peer wakes on its listener in `stack_rt::Waiter`
//!   (epoll), receives it, sends it back as the pong and notifies; the initiator wakes the same way and takes t1
//!   as soon as the pong is in hand. The round trip is t1 - t0: two event wake-ups across processes, the pattern
//!   of every hop of the stack. Both ends at the stack's SCHED_FIFO priority.
//! - Busy-poll ping-pong: the same without events, back to back, both ends spinning on `receive()`: the
//!   transport's own cost. At SCHED_OTHER: RT throttling stalls a spinning SCHED_FIFO thread for ~50 ms a second.
//! - Relay: the event ping-pong through several peers in a ring, hop `i` forwarding on topic `hop<i>` what it
//!   took from `hop<i-1>`. With three peers on one core at descending priorities it is the stack's chain
//!   (plant, observer, controller, gate, plant) with no work in it: the floor of the chain at a rate. Each peer
//!   stamps `sent_ns` as it forwards, so the initiator also learns when the last hop left.
//!
//! The services live under a fresh `Isolation::unique` tag and root path; the initiator creates them before it
//! starts the peer, stops the peer with a ping of seq [`STOP_SEQ`] (SIGKILL after a grace period), and then
//! removes everything the run left in /dev/shm and under the root path.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use clap::{Args, ValueEnum};
use iceoryx2::prelude::ServiceName;
use ipc_types::{EventSpec, Header, EVENT_QOS};
use stack_rt::child::RtArgs;
use stack_rt::{
    apply_rt, create_listener, create_node, create_notifier, install_stop_handler, monotonic_ns, set_ipc_log_level,
    set_normal_scheduling, sleep_until_ns, IpcNode, IpcNotifier, IpcPublisher, IpcSubscriber, Isolation,
    IsolationCreateError, LogLevel, NodeCreateError, PortCreateError, PubSubService, RtReport, RtRequest, StopSignal,
    StopSignalCreateError, Waiter, WaiterError, Woken, NS_PER_MS, NS_PER_S,
};

/// The seq of the ping that tells the peer to stop.
pub const STOP_SEQ: u64 = u64::MAX;
/// Round trips before the measurement (connections settle; the first sends are slow).
pub const WARMUP_ROUND_TRIPS: u64 = 100;
/// A pong not back within this is lost.
const PONG_TIMEOUT_NS: u64 = NS_PER_S;
/// This many lost pongs in a row end the run with an error (the peer is gone).
const MAX_CONSECUTIVE_LOST: u64 = 5;
/// How long the peer may take to answer its first ping.
const HANDSHAKE_TIMEOUT_NS: u64 = 10 * NS_PER_S;
/// How often the handshake ping is repeated.
const HANDSHAKE_RETRY_NS: u64 = 10 * NS_PER_MS;
/// How long the peer may take to exit after the stop ping.
const PEER_EXIT_GRACE: Duration = Duration::from_secs(2);
/// Queue depth of each direction (a ping or pong is always taken before the next is sent).
const BUFFER_SIZE: usize = 8;

/// Which ping-pong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PingPongMode {
    /// Publisher + notifier -> listener epoll wake-up, paced at 1 kHz.
    Event,
    /// Spinning on `receive()`, back to back.
    BusyPoll,
}

impl PingPongMode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Event => "event",
            Self::BusyPoll => "busy-poll",
        }
    }
}

/// How long a ping-pong runs (after its warm-up).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Until {
    /// Nanoseconds of measurement.
    Duration(u64),
    /// Round trips (completed or lost); the tests use it.
    #[cfg_attr(not(test), allow(dead_code))]
    Count(u64),
}

/// One ping-pong run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PingPongSpec {
    pub mode: PingPongMode,
    pub until: Until,
    /// Event mode: the grid period (1 ms at 1 kHz).
    pub period_ns: u64,
    pub initiator: RtRequest,
    /// The peers in the order a ping passes them; one for a ping-pong, more for a relay.
    pub peers: Vec<RtRequest>,
    pub warmup: u64,
    /// Event mode: where tick 0 goes against the kernel's tick, as a stack of the same deadlines places its grid
    /// (`None`: on a whole millisecond).
    pub placement: Option<stack_rt::GridPlacement>,
}

/// One measured round trip (CLOCK_MONOTONIC ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RoundTrip {
    /// The grid tick the ping was sent for (event mode; 0 back to back).
    pub tick_ns: u64,
    /// When the initiator sent the ping (t0).
    pub sent_ns: u64,
    /// t1 - t0: the ping back in the initiator's hand.
    pub round_trip_ns: u64,
    /// When the last peer sent it on, after t0: the ring's hops but the last.
    pub last_sent_ns: u64,
}

/// What a ping-pong measured (the round trips themselves went to the caller's sink).
#[derive(Debug, Clone, PartialEq)]
pub struct PingPongRun {
    pub mode: PingPongMode,
    /// Completed, measured round trips.
    pub round_trips: u64,
    /// Pings whose pong did not come back within 1 s.
    pub lost: u64,
    /// Pongs of an earlier ping that arrived late and were discarded.
    pub stale: u64,
    /// Wall time of the measurement, after the warm-up (ns).
    pub measured_ns: u64,
    pub initiator_rt: RtReport,
    /// The peer's exit and its warnings (RT denials).
    pub peer_exit: String,
    pub peer_stderr: String,
    /// The iceoryx2 file prefix of the run (nothing in /dev/shm starts with it afterwards).
    pub prefix: String,
    pub notes: Vec<String>,
}

/// The hidden `supervisor bench-peer` command line.
#[derive(Debug, Clone, Args)]
pub struct PeerArgs {
    /// The run's isolation tag.
    #[arg(long)]
    pub run_tag: String,
    /// The run's iceoryx2 root path.
    #[arg(long)]
    pub root: PathBuf,
    #[arg(long, value_enum)]
    pub mode: PingPongMode,
    /// Pinning, SCHED_FIFO (event mode only), mlockall.
    #[command(flatten)]
    pub rt: RtArgs,
    /// The initiator's pid: the peer stops when it is gone.
    #[arg(long)]
    pub parent_pid: Option<u32>,
    /// This peer's place in the ring, from 1: it takes `hop<N-1>` and sends on `hop<N>`.
    #[arg(long, default_value_t = 1)]
    pub hop: usize,
    /// The number of peers in the ring; the last sends back to the initiator.
    #[arg(long, default_value_t = 1)]
    pub hops: usize,
}

/// How the peer process is started.
#[derive(Debug, Clone)]
pub struct PeerLauncher {
    program: PathBuf,
    leading_args: Vec<String>,
    /// Pass the peer's arguments in this environment variable (joined by U+001F) instead of the command line.
    args_env: Option<&'static str>,
}

impl PeerLauncher {
    /// This executable (the supervisor) with the hidden `bench-peer` subcommand.
    pub fn this_executable() -> Result<PeerLauncher, PingPongError> {
        let program = std::env::current_exe().map_err(PingPongError::CurrentExe)?;
        Ok(PeerLauncher { program, leading_args: vec!["bench-peer".into()], args_env: None })
    }

    fn command(&self, peer_args: &[String]) -> Command {
        let mut command = Command::new(&self.program);
        command.args(&self.leading_args);
        match self.args_env {
            Some(var) => {
                command.env(var, peer_args.join("\u{1f}"));
            }
            None => {
                command.args(peer_args);
            }
        }
        command
    }
}

/// Why a ping-pong (either end) failed.
#[derive(Debug, thiserror::Error)]
pub enum PingPongError {
    #[error("refusing to busy-poll at SCHED_FIFO: RT throttling stalls a spinning FIFO thread ~50 ms a second")]
    PeerBusyPollAtFifo,
    #[error("a busy-poll ping-pong must not run at SCHED_FIFO (RT throttling)")]
    BusyPollAtFifo,
    #[error("a ping-pong needs at least one peer")]
    NoPeer,
    #[error("--hop {hop} --hops {hops}: the hop must be from 1 to the number of hops")]
    Hop { hop: usize, hops: usize },
    #[error("stop handler: {0}")]
    StopHandler(#[from] StopSignalCreateError),
    /// The peer could not arrange to die with the initiator (prctl).
    #[error("{0}")]
    DieWithParent(stack_rt::child::ChildError),
    #[error("--run-tag {run_tag} --root {}: {source}", root.display())]
    PeerIsolation {
        run_tag: String,
        root: PathBuf,
        #[source]
        source: IsolationCreateError,
    },
    #[error("isolation: {0}")]
    Isolation(#[source] IsolationCreateError),
    #[error("iceoryx2 node: {0}")]
    Node(#[from] NodeCreateError),
    /// An iceoryx2 call failed; `detail` is its error as iceoryx2 describes it.
    #[error("{what}: {detail}")]
    Ipc { what: String, detail: String },
    #[error(transparent)]
    Port(#[from] PortCreateError),
    #[error("waiter: {0}")]
    Waiter(#[source] WaiterError),
    #[error("wait: {0}")]
    Wait(#[source] WaiterError),
    #[error("locating the supervisor's executable: {0}")]
    CurrentExe(#[source] std::io::Error),
    #[error("starting the ping-pong peer {}: {source}", program.display())]
    SpawnPeer {
        program: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("stopped")]
    Stopped,
    #[error("the peer exited during start-up ({0})")]
    PeerExited(ExitStatus),
    #[error("the peer did not answer within {} s", HANDSHAKE_TIMEOUT_NS / NS_PER_S)]
    PeerSilent,
    #[error("{lost} pongs in a row did not come back within {} s", PONG_TIMEOUT_NS as f64 / NS_PER_S as f64)]
    PongsLost { lost: u64 },
    #[error("starting the ping-pong thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error("the ping-pong thread panicked")]
    ThreadPanicked,
    #[error("{mode} ping-pong: {source} (peer: {peer_exit}) {peer_stderr}")]
    Measure {
        mode: &'static str,
        peer_exit: String,
        peer_stderr: String,
        #[source]
        source: Box<PingPongError>,
    },
}

impl PingPongError {
    /// An iceoryx2 error of `what`, kept as iceoryx2's description of it.
    fn ipc<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> Self {
        let what = what.into();
        move |e| Self::Ipc { what, detail: format!("{e:?}") }
    }
}

/// The peer's side of `supervisor bench-peer`: sends every ping on to the next hop (the last peer back to the
/// initiator) until the stop ping, a stop signal, or the initiator's exit.
pub fn run_peer(args: &PeerArgs) -> Result<(), PingPongError> {
    if args.hop == 0 || args.hop > args.hops {
        return Err(PingPongError::Hop { hop: args.hop, hops: args.hops });
    }
    if args.mode == PingPongMode::BusyPoll && args.rt.fifo_priority.is_some() {
        return Err(PingPongError::PeerBusyPollAtFifo);
    }
    let stop = install_stop_handler()?;
    stack_rt::child::die_with_parent(args.parent_pid).map_err(PingPongError::DieWithParent)?;
    let rt = apply_rt(&args.rt.request());
    for denial in rt.denials() {
        eprintln!("bench-peer: warning: {denial}");
    }
    set_ipc_log_level(LogLevel::Warn);
    let isolation = Isolation::new(&args.run_tag).and_then(|i| i.with_root_path(&args.root)).map_err(|source| {
        PingPongError::PeerIsolation { run_tag: args.run_tag.clone(), root: args.root.clone(), source }
    })?;
    let node = create_node(&isolation.config(), "bench-peer")?;
    let result = (|| {
        let (from, to) = (hop_topic(args.hop - 1), hop_topic(args.hop % (args.hops + 1)));
        let mut ends = Ends::open(&node, isolation.run_tag(), &from, &to, args.mode, &stop)?;
        echo(&mut ends, &stop, args.parent_pid)
    })();
    drop(node);
    result
}

fn parent_gone(parent_pid: Option<u32>) -> bool {
    // SAFETY: getppid has no preconditions.
    parent_pid.is_some_and(|parent| unsafe { libc::getppid() } as u32 != parent)
}

fn echo(ends: &mut Ends, stop: &StopSignal, parent_pid: Option<u32>) -> Result<(), PingPongError> {
    let mut last_check_ns = monotonic_ns();
    loop {
        while let Some(sample) = ends.subscriber.receive().map_err(PingPongError::ipc("receiving a ping"))? {
            let header = *sample.payload();
            drop(sample);
            // The next peer of a relay stops on the same ping.
            ends.send(Header { sent_ns: monotonic_ns(), ..header })?;
            if header.seq == STOP_SEQ {
                return Ok(());
            }
        }
        match &mut ends.waiter {
            Some(waiter) => match waiter.wait_until(monotonic_ns() + NS_PER_S).map_err(PingPongError::Wait)? {
                Woken::Stop => return Ok(()),
                Woken::Deadline if parent_gone(parent_pid) => return Ok(()),
                Woken::Deadline | Woken::Event(_) => {}
            },
            None => {
                if stop.is_stop_requested() {
                    return Ok(());
                }
                let now = monotonic_ns();
                if now - last_check_ns > NS_PER_S {
                    last_check_ns = now;
                    if parent_gone(parent_pid) {
                        return Ok(());
                    }
                }
                core::hint::spin_loop();
            }
        }
    }
}

/// The topic of hop `index`: the initiator sends on `hop0`, peer `i` on `hop<i>`, and the last peer's topic is
/// the one the initiator takes.
fn hop_topic(index: usize) -> String {
    format!("hop{index}")
}

/// One end's ports: it publishes on one topic and subscribes to the other; in event mode it notifies on its
/// topic's event service and waits on the other's.
struct Ends {
    publisher: IpcPublisher<Header>,
    subscriber: IpcSubscriber<Header>,
    notifier: Option<IpcNotifier>,
    waiter: Option<Waiter>,
}

fn pubsub(node: &IpcNode, name: &str) -> Result<PubSubService<Header>, PingPongError> {
    let service_name = ServiceName::new(name).map_err(PingPongError::ipc(format!("service name `{name}`")))?;
    node.service_builder(&service_name)
        .publish_subscribe::<Header>()
        .max_publishers(1)
        .max_subscribers(1)
        .max_nodes(4)
        .history_size(0)
        .subscriber_max_buffer_size(BUFFER_SIZE)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(PingPongError::ipc(format!("service `{name}`")))
}

fn event_spec(tag: &str, topic: &str) -> EventSpec {
    EventSpec { name: format!("{tag}/bench/event/{topic}"), qos: EVENT_QOS }
}

impl Ends {
    fn open(
        node: &IpcNode,
        tag: &str,
        in_topic: &str,
        out_topic: &str,
        mode: PingPongMode,
        stop: &StopSignal,
    ) -> Result<Ends, PingPongError> {
        let out_service = pubsub(node, &format!("{tag}/bench/{out_topic}"))?;
        let in_service = pubsub(node, &format!("{tag}/bench/{in_topic}"))?;
        let publisher = out_service.publisher_builder().create().map_err(PingPongError::ipc("publisher"))?;
        let subscriber = in_service
            .subscriber_builder()
            .buffer_size(BUFFER_SIZE)
            .create()
            .map_err(PingPongError::ipc("subscriber"))?;
        let (notifier, waiter) = match mode {
            PingPongMode::BusyPoll => (None, None),
            PingPongMode::Event => {
                let notifier = create_notifier(node, &event_spec(tag, out_topic))?;
                let listener = create_listener(node, &event_spec(tag, in_topic))?;
                let mut waiter = Waiter::new(stop).map_err(PingPongError::Waiter)?;
                waiter.attach(listener).map_err(PingPongError::Waiter)?;
                (Some(notifier), Some(waiter))
            }
        };
        Ok(Ends { publisher, subscriber, notifier, waiter })
    }

    fn send(&self, header: Header) -> Result<(), PingPongError> {
        self.publisher.send_copy(header).map_err(PingPongError::ipc("sending"))?;
        if let Some(notifier) = &self.notifier {
            notifier.notify().map_err(PingPongError::ipc("notifying"))?;
        }
        Ok(())
    }
}

/// How a wait for a pong ended.
enum Awaited {
    /// The pong, received at this time, and its last peer's send stamp (ns).
    Pong(u64, u64),
    Timeout,
    Stop,
}

struct Initiator<'a> {
    ends: Ends,
    stop: &'a StopSignal,
    run_id: u64,
    stale: u64,
}

impl Initiator<'_> {
    /// Sends ping `seq` for grid tick `tick_ns`; returns its send stamp t0.
    fn ping(&self, seq: u64, tick_ns: u64) -> Result<u64, PingPongError> {
        let sent_ns = monotonic_ns();
        self.ends.send(Header { run_id: self.run_id, seq, cycle_start_ns: tick_ns, sent_ns })?;
        Ok(sent_ns)
    }

    /// Waits until the pong of `seq` is in hand or `deadline_ns` passes. Pongs of earlier pings are discarded.
    fn await_pong(&mut self, seq: u64, deadline_ns: u64) -> Result<Awaited, PingPongError> {
        let mut deadline_passed = false;
        loop {
            while let Some(sample) = self.ends.subscriber.receive().map_err(PingPongError::ipc("receiving a pong"))? {
                let received_ns = monotonic_ns();
                let header = *sample.payload();
                drop(sample);
                if header.run_id == self.run_id && header.seq == seq {
                    return Ok(Awaited::Pong(received_ns, header.sent_ns));
                }
                self.stale += 1;
            }
            if deadline_passed {
                return Ok(Awaited::Timeout);
            }
            match &mut self.ends.waiter {
                Some(waiter) => match waiter.wait_until(deadline_ns).map_err(PingPongError::Wait)? {
                    Woken::Stop => return Ok(Awaited::Stop),
                    // One more look: the pong may have come with the deadline.
                    Woken::Deadline => deadline_passed = true,
                    Woken::Event(_) => {}
                },
                None => {
                    if self.stop.is_stop_requested() {
                        return Ok(Awaited::Stop);
                    }
                    deadline_passed = monotonic_ns() >= deadline_ns;
                    core::hint::spin_loop();
                }
            }
        }
    }

    /// Pings until the ping comes back through every peer (their ports may not be connected yet); returns the
    /// next seq.
    fn handshake(&mut self, peers: &mut [Child]) -> Result<u64, PingPongError> {
        let give_up_ns = monotonic_ns() + HANDSHAKE_TIMEOUT_NS;
        let mut seq = 0;
        loop {
            let sent_ns = self.ping(seq, 0)?;
            match self.await_pong(seq, sent_ns + HANDSHAKE_RETRY_NS)? {
                Awaited::Pong(..) => return Ok(seq + 1),
                Awaited::Stop => return Err(PingPongError::Stopped),
                Awaited::Timeout => {}
            }
            if let Some(status) = peers.iter_mut().find_map(|peer| peer.try_wait().ok().flatten()) {
                return Err(PingPongError::PeerExited(status));
            }
            if monotonic_ns() > give_up_ns {
                return Err(PingPongError::PeerSilent);
            }
            seq += 1;
        }
    }

    /// The warm-up and the measurement. Event mode paces the pings on an absolute grid (skipping ticks already
    /// past, like the floor); busy-poll sends the next ping as soon as the pong is in.
    fn measure(
        &mut self,
        spec: &PingPongSpec,
        first_seq: u64,
        on_sample: &mut dyn FnMut(RoundTrip),
    ) -> Result<(u64, u64, u64), PingPongError> {
        let paced = spec.mode == PingPongMode::Event;
        let period_ns = spec.period_ns.max(1);
        let (mut round_trips, mut lost, mut consecutive_lost) = (0u64, 0u64, 0u64);
        let mut seq = first_seq;
        let mut index = 0u64;
        let not_before_ns = (monotonic_ns() / NS_PER_MS + 2) * NS_PER_MS;
        let mut next_tick_ns = spec.placement.map_or(not_before_ns, |placement| placement.first_tick_ns(not_before_ns));
        let mut window_start_ns = None;
        loop {
            if index == spec.warmup && window_start_ns.is_none() {
                window_start_ns = Some(if paced { next_tick_ns } else { monotonic_ns() });
            }
            let measuring = index >= spec.warmup;
            if let Some(start) = window_start_ns {
                let done = match spec.until {
                    Until::Count(n) => round_trips + lost >= n,
                    Until::Duration(d) => (if paced { next_tick_ns } else { monotonic_ns() }) >= start + d,
                };
                if done {
                    let end = if paced { next_tick_ns } else { monotonic_ns() };
                    return Ok((round_trips, lost, end.saturating_sub(start)));
                }
            }
            if paced {
                sleep_until_ns(next_tick_ns);
            }
            let tick_ns = if paced { next_tick_ns } else { 0 };
            let sent_ns = self.ping(seq, tick_ns)?;
            match self.await_pong(seq, sent_ns + PONG_TIMEOUT_NS)? {
                Awaited::Pong(received_ns, last_sent_ns) => {
                    consecutive_lost = 0;
                    if measuring {
                        on_sample(RoundTrip { tick_ns, sent_ns, round_trip_ns: received_ns - sent_ns, last_sent_ns });
                        round_trips += 1;
                    }
                }
                Awaited::Timeout => {
                    consecutive_lost += 1;
                    if measuring {
                        lost += 1;
                    }
                    if consecutive_lost >= MAX_CONSECUTIVE_LOST {
                        return Err(PingPongError::PongsLost { lost: consecutive_lost });
                    }
                }
                Awaited::Stop => return Err(PingPongError::Stopped),
            }
            seq += 1;
            index += 1;
            if paced {
                let now = monotonic_ns();
                next_tick_ns += period_ns;
                while next_tick_ns < now {
                    next_tick_ns += period_ns;
                }
            }
        }
    }
}

/// Starts peer `hop` (from 1) of `hops`, run as `rt` says.
fn spawn_peer(
    launcher: &PeerLauncher,
    isolation: &Isolation,
    mode: PingPongMode,
    (hop, hops): (usize, usize),
    rt: &RtRequest,
) -> Result<Child, PingPongError> {
    let mut args = vec![
        "--run-tag".to_string(),
        isolation.run_tag().to_string(),
        "--root".into(),
        isolation.root_path().display().to_string(),
        "--mode".into(),
        mode.name().into(),
        "--parent-pid".into(),
        std::process::id().to_string(),
        "--hop".into(),
        hop.to_string(),
        "--hops".into(),
        hops.to_string(),
    ];
    if let Some(core) = rt.core {
        args.extend(["--core".to_string(), core.to_string()]);
    }
    if let Some(priority) = rt.fifo_priority {
        args.extend(["--fifo-priority".to_string(), priority.to_string()]);
    }
    if rt.lock_memory {
        args.push("--lock-memory".into());
    }
    launcher
        .command(&args)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|source| PingPongError::SpawnPeer { program: launcher.program.clone(), source })
}

/// Waits for the peer to exit (SIGKILL after the grace period); returns its exit and its stderr.
fn finish_peer(peer: &mut Child) -> (String, String) {
    let until = Instant::now() + PEER_EXIT_GRACE;
    let status = loop {
        match peer.try_wait() {
            Ok(Some(status)) => break Some(status),
            Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(2)),
            _ => break None,
        }
    };
    let exit = match status {
        Some(status) => status.to_string(),
        None => {
            let _ = peer.kill();
            match peer.wait() {
                Ok(status) => format!("killed after {} s ({status})", PEER_EXIT_GRACE.as_secs()),
                Err(e) => format!("could not be reaped: {e}"),
            }
        }
    };
    let mut stderr = String::new();
    if let Some(mut pipe) = peer.stderr.take() {
        let _ = pipe.read_to_string(&mut stderr);
    }
    (exit, stderr)
}

/// Runs one ping-pong on a fresh thread (pinned and prioritised as `spec.initiator` says, while each peer runs
/// as its entry of `spec.peers` says); every measured round trip goes to `on_sample`. Leaves nothing of the run
/// in /dev/shm or under its root path.
pub fn run_pingpong(
    spec: &PingPongSpec,
    launcher: &PeerLauncher,
    stop: &StopSignal,
    on_sample: &mut (dyn FnMut(RoundTrip) + Send),
) -> Result<PingPongRun, PingPongError> {
    if spec.peers.is_empty() {
        return Err(PingPongError::NoPeer);
    }
    if spec.mode == PingPongMode::BusyPoll
        && (spec.initiator.fifo_priority.is_some() || spec.peers.iter().any(|peer| peer.fifo_priority.is_some()))
    {
        return Err(PingPongError::BusyPollAtFifo);
    }
    std::thread::scope(|scope| {
        std::thread::Builder::new()
            .name(format!("pingpong-{}", spec.mode.name()))
            .spawn_scoped(scope, || initiate(spec, launcher, stop, on_sample))
            .map_err(PingPongError::Thread)?
            .join()
            .map_err(|_| PingPongError::ThreadPanicked)?
    })
}

fn initiate(
    spec: &PingPongSpec,
    launcher: &PeerLauncher,
    stop: &StopSignal,
    on_sample: &mut (dyn FnMut(RoundTrip) + Send),
) -> Result<PingPongRun, PingPongError> {
    set_ipc_log_level(LogLevel::Warn);
    let isolation = Isolation::unique("bp").map_err(PingPongError::Isolation)?;
    let root = stack_rt::run_root(isolation.run_tag());
    let isolation = isolation.in_run_root().map_err(PingPongError::Isolation)?;
    let config = isolation.config();
    let run_id = (monotonic_ns() ^ (u64::from(std::process::id()) << 40)).max(1);
    let outcome = (|| -> Result<PingPongRun, PingPongError> {
        let node = create_node(&config, "bench-initiator")?;
        let hops = spec.peers.len();
        // Every service exists before a peer opens it (two peers creating one at once would race).
        let tag = isolation.run_tag();
        let mut services = Vec::new();
        let mut events = Vec::new();
        for index in 0..=hops {
            services.push(pubsub(&node, &format!("{tag}/bench/{}", hop_topic(index)))?);
            events.push(stack_rt::open_event(&node, &event_spec(tag, &hop_topic(index)))?);
        }
        let ends = Ends::open(&node, tag, &hop_topic(hops), &hop_topic(0), spec.mode, stop)?;
        let mut peers = Vec::with_capacity(hops);
        for (index, rt) in spec.peers.iter().enumerate() {
            match spawn_peer(launcher, &isolation, spec.mode, (index + 1, hops), rt) {
                Ok(peer) => peers.push(peer),
                Err(error) => {
                    for mut peer in peers {
                        let _ = peer.kill();
                        let _ = peer.wait();
                    }
                    return Err(error);
                }
            }
        }
        // After the spawns: the peers must not inherit this thread's pinning or priority.
        let initiator_rt = apply_rt(&spec.initiator);
        let mut initiator = Initiator { ends, stop, run_id, stale: 0 };
        let measured = initiator.handshake(&mut peers).and_then(|first| initiator.measure(spec, first, on_sample));
        let _ = set_normal_scheduling();
        let _ = initiator.ping(STOP_SEQ, 0);
        let finished: Vec<(String, String)> = peers.iter_mut().map(finish_peer).collect();
        let join = |part: fn(&(String, String)) -> &str| finished.iter().map(part).collect::<Vec<_>>().join("; ");
        let (peer_exit, peer_stderr) = (join(|f| &f.0), join(|f| f.1.trim()));
        drop((services, events));
        let stale = initiator.stale;
        drop(initiator);
        drop(node);
        let (round_trips, lost, measured_ns) = measured.map_err(|source| PingPongError::Measure {
            mode: spec.mode.name(),
            peer_exit: peer_exit.clone(),
            peer_stderr: peer_stderr.trim().to_owned(),
            source: Box::new(source),
        })?;
        Ok(PingPongRun {
            mode: spec.mode,
            round_trips,
            lost,
            stale,
            measured_ns,
            initiator_rt,
            peer_exit,
            peer_stderr,
            prefix: isolation.file_prefix(),
            notes: Vec::new(),
        })
    })();
    // Whatever happened, nothing of this run stays behind.
    let _ = stack_rt::cleanup_dead_nodes(&config);
    let residue = stack_rt::remove_run_residue(&config);
    let _ = std::fs::remove_dir_all(&root);
    let mut run: PingPongRun = outcome?;
    if let Err(e) = residue {
        run.notes.push(format!("iceoryx2 residue not removed: {e}"));
    }
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// In the tests the peer is this test binary re-executed to run [`peer_process`] alone, its arguments in
    /// this variable (libtest takes no arguments of ours).
    const PEER_ARGS_ENV: &str = "SUPERVISOR_BENCH_PEER_ARGS";

    #[derive(Parser)]
    struct PeerCli {
        #[command(flatten)]
        args: PeerArgs,
    }

    fn test_launcher() -> PeerLauncher {
        PeerLauncher {
            program: std::env::current_exe().expect("test executable"),
            leading_args: ["--exact", "pingpong::tests::peer_process", "--nocapture", "--test-threads=1"]
                .map(String::from)
                .to_vec(),
            args_env: Some(PEER_ARGS_ENV),
        }
    }

    /// The peer, when this binary was started by [`test_launcher`]; otherwise nothing.
    #[test]
    fn peer_process() {
        let Ok(joined) = std::env::var(PEER_ARGS_ENV) else { return };
        let cli = PeerCli::try_parse_from(std::iter::once("bench-peer").chain(joined.split('\u{1f}')))
            .unwrap_or_else(|e| panic!("peer arguments: {e}"));
        run_peer(&cli.args).unwrap_or_else(|e| panic!("peer: {e}"));
    }

    fn shm_entries(prefix: &str) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|entries| {
                entries
                    .flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|name| name.starts_with(prefix))
                    .collect()
            })
            .unwrap_or_default()
    }

    #[test]
    fn ping_pongs_between_two_processes_count_every_round_trip_and_leave_nothing() {
        const ROUND_TRIPS: u64 = 300;
        let stop = StopSignal::new().expect("stop signal");
        let launcher = test_launcher();
        for mode in [PingPongMode::Event, PingPongMode::BusyPoll] {
            let spec = PingPongSpec {
                mode,
                until: Until::Count(ROUND_TRIPS),
                period_ns: NS_PER_MS,
                initiator: RtRequest::default(),
                peers: vec![RtRequest::default()],
                warmup: 10,
                placement: None,
            };
            let mut samples = Vec::new();
            let mut on_sample = |trip: RoundTrip| samples.push((trip.sent_ns, trip.round_trip_ns));
            let run = run_pingpong(&spec, &launcher, &stop, &mut on_sample).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!((run.round_trips, run.lost), (ROUND_TRIPS, 0), "{run:?}");
            assert_eq!(samples.len() as u64, ROUND_TRIPS);
            assert!(samples.windows(2).all(|w| w[1].0 > w[0].0), "round trips in send order");
            assert!(run.peer_exit.contains("exit status: 0"), "{run:?}");
            assert!(run.notes.is_empty(), "{run:?}");
            assert_eq!(shm_entries(&run.prefix), Vec::<String>::new(), "left in /dev/shm");
            let root = stack_rt::run_root(run.prefix.trim_end_matches('_'));
            assert!(!root.exists(), "{} left behind", root.display());
        }
    }

    #[test]
    fn a_relay_passes_every_ping_through_each_peer_in_turn() {
        const ROUND_TRIPS: u64 = 200;
        let stop = StopSignal::new().expect("stop signal");
        let spec = PingPongSpec {
            mode: PingPongMode::Event,
            until: Until::Count(ROUND_TRIPS),
            period_ns: NS_PER_MS,
            initiator: RtRequest::default(),
            peers: vec![RtRequest::default(); 3],
            warmup: 10,
            // As the chain's floor runs it: its ticks where the stack's are (whole milliseconds at t_k + 725 us).
            placement: Some(stack_rt::GridPlacement {
                period_ns: NS_PER_MS,
                busy_before_ns: 150_000,
                busy_after_ns: 600_000,
            }),
        };
        let mut trips = Vec::new();
        let run = run_pingpong(&spec, &test_launcher(), &stop, &mut |trip| trips.push(trip))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((run.round_trips, run.lost, trips.len() as u64), (ROUND_TRIPS, 0, ROUND_TRIPS), "{run:?}");
        // The last peer stamped each ping after the initiator sent it and before it came back.
        for trip in &trips {
            assert!(trip.sent_ns < trip.last_sent_ns, "{trip:?}");
            assert!(trip.last_sent_ns < trip.sent_ns + trip.round_trip_ns, "{trip:?}");
            assert!(trip.tick_ns != 0 && trip.tick_ns <= trip.sent_ns, "paced on the grid: {trip:?}");
            assert_eq!(trip.tick_ns % NS_PER_MS, 275_000, "placed against the kernel's tick: {trip:?}");
        }
        let exits: Vec<&str> = run.peer_exit.split("; ").collect();
        assert_eq!(exits, ["exit status: 0"; 3], "every peer stopped on the stop ping: {run:?}");
        assert_eq!(shm_entries(&run.prefix), Vec::<String>::new(), "left in /dev/shm");
    }

    #[test]
    fn a_peer_outside_the_ring_is_refused() {
        let cli = PeerCli::try_parse_from(["bench-peer", "--run-tag", "t", "--root", "/tmp/x", "--mode", "event"])
            .expect("arguments");
        let args = PeerArgs { hop: 4, hops: 3, ..cli.args };
        let error = run_peer(&args).expect_err("refused");
        assert!(error.to_string().contains("--hop 4 --hops 3"), "{error}");
        let error = run_pingpong(
            &PingPongSpec {
                mode: PingPongMode::Event,
                until: Until::Count(1),
                period_ns: NS_PER_MS,
                initiator: RtRequest::default(),
                peers: Vec::new(),
                warmup: 0,
                placement: None,
            },
            &test_launcher(),
            &StopSignal::new().expect("stop signal"),
            &mut |_| {},
        )
        .expect_err("refused");
        assert!(error.to_string().contains("at least one peer"), "{error}");
    }

    #[test]
    fn busy_poll_refuses_sched_fifo() {
        let stop = StopSignal::new().expect("stop signal");
        let spec = PingPongSpec {
            mode: PingPongMode::BusyPoll,
            until: Until::Count(1),
            period_ns: NS_PER_MS,
            initiator: RtRequest::default(),
            peers: vec![RtRequest { fifo_priority: Some(80), ..RtRequest::default() }],
            warmup: 0,
            placement: None,
        };
        let error = run_pingpong(&spec, &test_launcher(), &stop, &mut |_| {}).expect_err("refused");
        assert!(error.to_string().contains("SCHED_FIFO"), "{error}");
    }
}
