//! iceoryx2 setup: per-run isolated configs, nodes without iceoryx2's signal handling, typed
//! ports opened from `ipc-types`' topic specs with their QoS, and dead-node cleanup.
//!
//! Every port here is an `ipc::Service` port: not `Send`, create it on the thread that uses it.

use std::fmt;
use std::path::{Path, PathBuf};

use iceoryx2::config::Config;
use iceoryx2::node::{NodeCreationFailure, NodeListFailure, NodeView};
use iceoryx2::port::listener::{Listener, ListenerCreateError};
use iceoryx2::port::notifier::{Notifier, NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::{Subscriber, SubscriberCreateError};
use iceoryx2::port::update_connections::{ConnectionFailure, UpdateConnections};
use iceoryx2::port::{LoanError, ReceiveError, SendError};
use iceoryx2::prelude::{
    ipc, CallbackProgression, EventId, FileName, LogLevel, Node, NodeBuilder, NodeName, NodeState, SemanticString,
    ServiceName, SignalHandlingMode,
};
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use ipc_types::{EventSpec, ServiceNames, TopicSpec, WirePayload, EVENT_ID_SAMPLE};

use crate::clock::monotonic_ns;
use crate::origin::PublisherFilter;
use crate::seq::{SeqGate, SeqVerdict};

/// The iceoryx2 node type of the stack.
pub type IpcNode = Node<ipc::Service>;
/// A publisher of payload `T`.
pub type IpcPublisher<T> = Publisher<ipc::Service, T, ()>;
/// A subscriber of payload `T`.
pub type IpcSubscriber<T> = Subscriber<ipc::Service, T, ()>;
/// An event notifier.
pub type IpcNotifier = Notifier<ipc::Service>;
/// An event listener.
pub type IpcListener = Listener<ipc::Service>;
/// An open publish-subscribe service.
pub type PubSubService<T> = publish_subscribe::PortFactory<ipc::Service, T, ()>;
/// An open event service.
pub type EventService = event::PortFactory<ipc::Service>;

// ---------------------------------------------------------------------------------------------
// Isolation and config
// ---------------------------------------------------------------------------------------------

/// Longest run tag [`Isolation::new`] accepts.
pub const MAX_RUN_TAG_LEN: usize = 40;

/// Where a run's root folder lives: the tmpfs that also holds its shared memory. Creating and removing
/// nodes, services and event sockets (every start and restart of a process) then never waits on a disk's
/// journal, and a reboot leaves nothing behind.
pub const RUN_ROOT_PARENT: &str = "/dev/shm";
/// A run's root folder in [`RUN_ROOT_PARENT`] is this followed by its run tag.
pub const RUN_ROOT_PREFIX: &str = "iox2-";

/// The root folder of the run tagged `run_tag`: `/dev/shm/iox2-{run_tag}`.
pub fn run_root(run_tag: &str) -> PathBuf {
    Path::new(RUN_ROOT_PARENT).join(format!("{RUN_ROOT_PREFIX}{run_tag}"))
}

/// Longest unix socket path (`sun_path` holds 108 bytes including the NUL).
const MAX_SOCKET_PATH_LEN: usize = 107;
/// What iceoryx2 adds to `{root}{prefix}` for a listener's socket: a u128 id of up to 39
/// digits and ".event".
const SOCKET_NAME_TAIL_LEN: usize = 39 + ".event".len();

/// A run tag or root path that can not isolate a stack.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IsolationCreateError {
    /// The run tag is empty or longer than [`MAX_RUN_TAG_LEN`].
    TagLength { len: usize },
    /// The run tag contains a character other than `[A-Za-z0-9.-]`.
    TagCharacter,
    /// The root path is not absolute or not UTF-8.
    RootPath,
    /// Root path plus run tag leave no room for iceoryx2's event socket names (unix socket
    /// paths are limited to 107 bytes): `len` is the longest socket path they would give.
    SocketPathTooLong { len: usize },
}

impl fmt::Display for IsolationCreateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TagLength { len } => {
                write!(f, "run tag has {len} bytes, 1 to {MAX_RUN_TAG_LEN} are allowed")
            }
            Self::TagCharacter => write!(f, "run tag may contain only [A-Za-z0-9.-]"),
            Self::RootPath => write!(f, "iceoryx2 root path must be an absolute UTF-8 path"),
            Self::SocketPathTooLong { len } => write!(
                f,
                "root path and run tag give event socket paths of up to {len} bytes, at most {MAX_SOCKET_PATH_LEN} work; shorten them"
            ),
        }
    }
}

impl std::error::Error for IsolationCreateError {}

/// Everything that keeps one stack instance apart from another on the same machine: the
/// iceoryx2 `global.prefix` (all shared memory, sockets and node files start with it), an
/// optional `global.root_path`, and the service-name prefix.
///
/// The tag allows no `_`, and the file prefix is `"{tag}_"`, so no run's prefix is a prefix of
/// another run's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Isolation {
    run_tag: String,
    root_path: Option<PathBuf>,
}

impl Isolation {
    /// Isolation by `run_tag` (`[A-Za-z0-9.-]`, at most [`MAX_RUN_TAG_LEN`] bytes), with
    /// iceoryx2's default root path (`/tmp/iceoryx2/`).
    pub fn new(run_tag: &str) -> Result<Self, IsolationCreateError> {
        if run_tag.is_empty() || run_tag.len() > MAX_RUN_TAG_LEN {
            return Err(IsolationCreateError::TagLength { len: run_tag.len() });
        }
        if !run_tag.chars().all(|c| c.is_ascii_alphanumeric() || c == '.' || c == '-') {
            return Err(IsolationCreateError::TagCharacter);
        }
        let isolation = Self { run_tag: run_tag.to_owned(), root_path: None };
        isolation.check_socket_path_len()?;
        Ok(isolation)
    }

    fn root_path_text(&self) -> String {
        let mut text = self.root_path().to_string_lossy().into_owned();
        if !text.ends_with('/') {
            text.push('/');
        }
        text
    }

    fn check_socket_path_len(&self) -> Result<(), IsolationCreateError> {
        let len = self.root_path_text().len() + self.file_prefix().len() + SOCKET_NAME_TAIL_LEN;
        if len > MAX_SOCKET_PATH_LEN {
            return Err(IsolationCreateError::SocketPathTooLong { len });
        }
        Ok(())
    }

    /// A tag unique to this process and call: `"{base}-{pid}-{counter}-{time}"`. For tests and
    /// ad-hoc runs; `base` must satisfy the rules of [`Isolation::new`].
    pub fn unique(base: &str) -> Result<Self, IsolationCreateError> {
        use std::sync::atomic::{AtomicU64, Ordering};
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let counter = COUNTER.fetch_add(1, Ordering::Relaxed);
        // Guards against a stale leftover of an earlier process with the same pid.
        let time = (monotonic_ns() / 1_000) % 0x1_0000;
        Self::new(&format!("{base}-{}-{counter}-{time:x}", std::process::id()))
    }

    /// Also moves iceoryx2's root path (node and service files, event sockets) to `root_path`,
    /// an absolute path. Root path and run tag together must stay short: the listeners' unix
    /// sockets are `{root}/{tag}_{id}.event` and such a path holds at most 107 bytes.
    pub fn with_root_path(mut self, root_path: &Path) -> Result<Self, IsolationCreateError> {
        if root_path.to_str().is_none() || !root_path.is_absolute() {
            return Err(IsolationCreateError::RootPath);
        }
        self.root_path = Some(root_path.to_owned());
        self.check_socket_path_len()?;
        Ok(self)
    }

    /// Moves iceoryx2's root path to the run's own folder, [`run_root`]: what the supervisor does.
    pub fn in_run_root(self) -> Result<Self, IsolationCreateError> {
        let root = run_root(&self.run_tag);
        self.with_root_path(&root)
    }

    pub fn run_tag(&self) -> &str {
        &self.run_tag
    }

    /// The iceoryx2 `global.prefix`: every file iceoryx2 creates for this run starts with it.
    pub fn file_prefix(&self) -> String {
        format!("{}_", self.run_tag)
    }

    /// The root path in use (iceoryx2's default if none was set).
    pub fn root_path(&self) -> PathBuf {
        match &self.root_path {
            Some(path) => path.clone(),
            None => PathBuf::from(Config::default().global.root_path().to_string()),
        }
    }

    /// The iceoryx2 config of this run. Pass it to every node; a node created without a config
    /// would load the global one and warn `No config file was loaded`.
    pub fn config(&self) -> Config {
        let mut config = Config::default();
        // Both were validated in the constructors, so these conversions can not fail.
        if let Ok(prefix) = FileName::new(self.file_prefix().as_bytes()) {
            config.global.prefix = prefix;
        }
        if self.root_path.is_some() {
            if let Ok(path) = iceoryx2::prelude::Path::new(self.root_path_text().as_bytes()) {
                config.global.set_root_path(&path);
            }
        }
        config
    }

    /// Service names under the run tag.
    pub fn service_names(&self) -> ServiceNames {
        // The run tag's character set is a subset of the one ServiceNames accepts.
        ServiceNames::new(&self.run_tag).expect("a valid run tag is a valid service prefix")
    }
}

/// Sets iceoryx2's log level for the whole process (it logs to stderr). `Warn` shows the
/// messages worth seeing (for example stale resources found); `Error` is quieter.
pub fn set_ipc_log_level(level: LogLevel) {
    iceoryx2::prelude::set_log_level(level);
}

// ---------------------------------------------------------------------------------------------
// Node
// ---------------------------------------------------------------------------------------------

/// A node could not be created.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeCreateError {
    /// The node name is not a valid iceoryx2 node name.
    InvalidName,
    Node(NodeCreationFailure),
}

impl fmt::Display for NodeCreateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidName => write!(f, "invalid iceoryx2 node name"),
            Self::Node(e) => write!(f, "iceoryx2 node creation failed: {e}"),
        }
    }
}

impl std::error::Error for NodeCreateError {}

impl From<NodeCreationFailure> for NodeCreateError {
    fn from(e: NodeCreationFailure) -> Self {
        Self::Node(e)
    }
}

/// Creates a node named `name` with `config` and iceoryx2's signal handling disabled (use
/// [`crate::install_stop_handler`]). With the default config, creating a node also cleans up
/// the resources of dead nodes of the same prefix.
pub fn create_node(config: &Config, name: &str) -> Result<IpcNode, NodeCreateError> {
    let name = NodeName::new(name).map_err(|_| NodeCreateError::InvalidName)?;
    Ok(NodeBuilder::new()
        .name(&name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()?)
}

// ---------------------------------------------------------------------------------------------
// Services and ports
// ---------------------------------------------------------------------------------------------

/// A service or port could not be opened or created.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PortCreateError {
    /// The service name is not a valid iceoryx2 service name.
    InvalidServiceName,
    PubSubService(PublishSubscribeOpenOrCreateError),
    EventService(EventOpenOrCreateError),
    Publisher(PublisherCreateError),
    Subscriber(SubscriberCreateError),
    Notifier(NotifierCreateError),
    Listener(ListenerCreateError),
}

impl fmt::Display for PortCreateError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::InvalidServiceName => write!(f, "invalid iceoryx2 service name"),
            Self::PubSubService(e) => write!(f, "opening the publish-subscribe service failed: {e:?}"),
            Self::EventService(e) => write!(f, "opening the event service failed: {e:?}"),
            Self::Publisher(e) => write!(f, "creating the publisher failed: {e:?}"),
            Self::Subscriber(e) => write!(f, "creating the subscriber failed: {e:?}"),
            Self::Notifier(e) => write!(f, "creating the notifier failed: {e:?}"),
            Self::Listener(e) => write!(f, "creating the listener failed: {e:?}"),
        }
    }
}

impl std::error::Error for PortCreateError {}

macro_rules! from_iceoryx_error {
    ($($source:ty => $variant:ident),+ $(,)?) => {
        $(
            impl From<$source> for PortCreateError {
                fn from(e: $source) -> Self {
                    Self::$variant(e)
                }
            }
        )+
    };
}

from_iceoryx_error!(
    PublishSubscribeOpenOrCreateError => PubSubService,
    EventOpenOrCreateError => EventService,
    PublisherCreateError => Publisher,
    SubscriberCreateError => Subscriber,
    NotifierCreateError => Notifier,
    ListenerCreateError => Listener,
);

fn service_name(name: &str) -> Result<ServiceName, PortCreateError> {
    ServiceName::new(name).map_err(|_| PortCreateError::InvalidServiceName)
}

/// Opens (or creates) the publish-subscribe service of `spec` with its QoS. Keep the returned
/// service only if you need it (dynamic config, `try_cleanup_dead_nodes`); ports outlive it.
pub fn open_pubsub<T: WirePayload>(node: &IpcNode, spec: &TopicSpec<T>) -> Result<PubSubService<T>, PortCreateError> {
    let qos = spec.qos;
    Ok(node
        .service_builder(&service_name(&spec.name)?)
        .publish_subscribe::<T>()
        .max_publishers(qos.max_publishers)
        .max_subscribers(qos.max_subscribers)
        .max_nodes(qos.max_nodes)
        .history_size(qos.history_size)
        .subscriber_max_buffer_size(qos.subscriber_buffer_size)
        .subscriber_max_borrowed_samples(qos.subscriber_max_borrowed_samples)
        .enable_safe_overflow(qos.safe_overflow)
        .open_or_create()?)
}

/// Opens (or creates) the event service of `spec` with its QoS.
pub fn open_event(node: &IpcNode, spec: &EventSpec) -> Result<EventService, PortCreateError> {
    let qos = spec.qos;
    Ok(node
        .service_builder(&service_name(&spec.name)?)
        .event()
        .max_notifiers(qos.max_notifiers)
        .max_listeners(qos.max_listeners)
        .max_nodes(qos.max_nodes)
        .event_id_max_value(qos.event_id_max_value)
        .open_or_create()?)
}

/// A publisher on the topic of `spec`.
pub fn create_publisher<T: WirePayload>(
    node: &IpcNode,
    spec: &TopicSpec<T>,
) -> Result<IpcPublisher<T>, PortCreateError> {
    Ok(open_pubsub(node, spec)?
        .publisher_builder()
        .max_loaned_samples(spec.qos.publisher_max_loaned_samples)
        .create()?)
}

/// A subscriber on the topic of `spec`, with the QoS buffer size (and so the full history).
pub fn create_subscriber<T: WirePayload>(
    node: &IpcNode,
    spec: &TopicSpec<T>,
) -> Result<IpcSubscriber<T>, PortCreateError> {
    Ok(open_pubsub(node, spec)?.subscriber_builder().buffer_size(spec.qos.subscriber_buffer_size).create()?)
}

/// A notifier on the event service of `spec`; `notify()` sends [`EVENT_ID_SAMPLE`].
pub fn create_notifier(node: &IpcNode, spec: &EventSpec) -> Result<IpcNotifier, PortCreateError> {
    Ok(open_event(node, spec)?.notifier_builder().default_event_id(EventId::new(EVENT_ID_SAMPLE)).create()?)
}

/// A listener on the event service of `spec`; attach it to a [`crate::Waiter`].
pub fn create_listener(node: &IpcNode, spec: &EventSpec) -> Result<IpcListener, PortCreateError> {
    Ok(open_event(node, spec)?.listener_builder().create()?)
}

// ---------------------------------------------------------------------------------------------
// Outlet and inlet
// ---------------------------------------------------------------------------------------------

/// A sample could not be published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PublishError {
    Loan(LoanError),
    Send(SendError),
    /// The sample was sent, but waking the listeners failed.
    Notify(NotifierNotifyError),
}

impl fmt::Display for PublishError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Loan(e) => write!(f, "loaning a sample failed: {e:?}"),
            Self::Send(e) => write!(f, "sending a sample failed: {e:?}"),
            Self::Notify(e) => write!(f, "the sample was sent but notifying failed: {e:?}"),
        }
    }
}

impl std::error::Error for PublishError {}

/// The sending end of a topic: a publisher plus a notifier on the topic's event service.
#[derive(Debug)]
pub struct Outlet<T: WirePayload> {
    publisher: IpcPublisher<T>,
    notifier: IpcNotifier,
}

impl<T: WirePayload> Outlet<T> {
    pub fn create(node: &IpcNode, spec: &TopicSpec<T>) -> Result<Self, PortCreateError> {
        Ok(Self { publisher: create_publisher(node, spec)?, notifier: create_notifier(node, &spec.event)? })
    }

    /// Stamps `header.sent_ns` with the current time, sends `value` zero-copy and wakes the
    /// listeners. Returns the stamp. Allocates nothing of its own (iceoryx2's `loan_uninit`
    /// allocates a small shared state per sample).
    pub fn publish(&self, value: &T) -> Result<u64, PublishError> {
        let sample = self.publisher.loan_uninit().map_err(PublishError::Loan)?;
        let mut value = *value;
        let sent_ns = monotonic_ns();
        value.header_mut().sent_ns = sent_ns;
        sample.write_payload(value).send().map_err(PublishError::Send)?;
        self.notifier.notify().map_err(PublishError::Notify)?;
        Ok(sent_ns)
    }

    /// Sends `template` as a warm-up sample (its header replaced by [`ipc_types::Header::warmup`]): every
    /// subscriber maps this publisher's segment and the notifier connects to its listeners now, not in the
    /// first real cycle. Receivers drop it uncounted and see it in [`Inlet::take_warmup`].
    pub fn publish_warmup(&self, template: &T) -> Result<u64, PublishError> {
        let mut value = *template;
        *value.header_mut() = ipc_types::Header::warmup();
        self.publish(&value)
    }

    /// Connects subscribers that appeared since the last send and hands them the history.
    /// A publisher that waits a long time between sends (lockstep, startup) should call this
    /// on every wake-up, or late subscribers get nothing until the next send.
    pub fn update_connections(&self) -> Result<(), ConnectionFailure> {
        self.publisher.update_connections()
    }

    pub fn publisher(&self) -> &IpcPublisher<T> {
        &self.publisher
    }

    pub fn notifier(&self) -> &IpcNotifier {
        &self.notifier
    }
}

/// A sample accepted by an [`Inlet`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received<T> {
    pub value: T,
    /// CLOCK_MONOTONIC time of receipt, ns.
    pub recv_ns: u64,
    /// Number of seqs skipped between the previously accepted sample and this one.
    pub missed: u64,
    /// The pid of the process whose node published the sample (0 if iceoryx2 could not tell).
    pub publisher_pid: u32,
}

/// The receiving end of a topic. A sample is taken if, in this order: its publisher's process is trusted
/// ([`PublisherFilter`], by default this process's tree), it is not a warm-up, no field is malformed
/// ([`WirePayload::check`]), and its header passes the [`SeqGate`] (run, seq). Every sample dropped is counted by
/// why. Its listener is created separately ([`create_listener`] on `spec.event`) and attached to a
/// [`crate::Waiter`].
#[derive(Debug)]
pub struct Inlet<T: WirePayload> {
    subscriber: IpcSubscriber<T>,
    filter: PublisherFilter,
    gate: SeqGate,
    /// A warm-up sample was dropped since the last [`Inlet::take_warmup`].
    warmup_pending: bool,
    /// Whom a line on stderr names when the inlet is dropped, if it dropped samples ([`Inlet::reporting_drops`]).
    drop_report: Option<String>,
}

impl<T: WirePayload> Drop for Inlet<T> {
    fn drop(&mut self) {
        let Some(label) = &self.drop_report else { return };
        let c = self.gate.counts();
        if c.dropped() > 0 {
            eprintln!(
                "{label}: dropped samples: foreign {} | malformed {} | other run {} | stale {} | duplicate {} | future {}",
                c.foreign, c.malformed, c.other_run, c.stale, c.duplicate, c.future
            );
        }
    }
}

impl<T: WirePayload> Inlet<T> {
    pub fn create(node: &IpcNode, spec: &TopicSpec<T>, gate: SeqGate) -> Result<Self, PortCreateError> {
        Ok(Self {
            subscriber: create_subscriber(node, spec)?,
            filter: PublisherFilter::this_process(),
            gate,
            warmup_pending: false,
            drop_report: None,
        })
    }

    /// When dropped, writes a line on stderr naming `label` with the samples it dropped by why (none if it
    /// dropped nothing).
    pub fn reporting_drops(mut self, label: impl Into<String>) -> Self {
        self.drop_report = Some(label.into());
        self
    }

    /// Takes samples of the publishers `filter` trusts instead.
    pub fn with_filter(mut self, filter: PublisherFilter) -> Self {
        self.filter = filter;
        self
    }

    /// Whether a warm-up sample ([`ipc_types::WARMUP_RUN_ID`]) was received (and dropped) since the last call.
    pub fn take_warmup(&mut self) -> bool {
        std::mem::take(&mut self.warmup_pending)
    }

    /// The oldest queued sample that passes the gate, or `None` when none is queued.
    pub fn receive(&mut self) -> Result<Option<Received<T>>, ReceiveError> {
        use iceoryx2::service::header::payload_header::PayloadHeader;
        while let Some(sample) = self.subscriber.receive()? {
            let recv_ns = monotonic_ns();
            let node_id = sample.header().node_id();
            let pid = node_id.pid::<ipc::Service>().map_or(0, |pid| pid.value() as u32);
            if !self.filter.trusts(node_id.value(), pid) {
                self.gate.count_foreign();
                continue;
            }
            let value = *sample.payload();
            drop(sample);
            if value.header().is_warmup() {
                self.gate.check(value.header());
                self.warmup_pending = true;
                continue;
            }
            if value.check().is_err() {
                self.gate.count_malformed();
                continue;
            }
            match self.gate.check(value.header()) {
                SeqVerdict::Accept { missed } => {
                    return Ok(Some(Received { value, recv_ns, missed, publisher_pid: pid }))
                }
                SeqVerdict::WarmUp => self.warmup_pending = true,
                SeqVerdict::OtherRun | SeqVerdict::Stale | SeqVerdict::Duplicate | SeqVerdict::Future => {}
            }
        }
        Ok(None)
    }

    /// Drains the queue and returns the newest sample that passed the gate; `missed` counts
    /// every seq skipped, including the accepted samples that were superseded.
    pub fn receive_latest(&mut self) -> Result<Option<Received<T>>, ReceiveError> {
        let mut latest: Option<Received<T>> = None;
        while let Some(mut received) = self.receive()? {
            if let Some(previous) = latest {
                received.missed += previous.missed + 1;
            }
            latest = Some(received);
        }
        Ok(latest)
    }

    pub fn gate(&self) -> &SeqGate {
        &self.gate
    }

    pub fn gate_mut(&mut self) -> &mut SeqGate {
        &mut self.gate
    }

    /// The filter, to trust a process it does not (see [`PublisherFilter::adopt`]).
    pub fn filter_mut(&mut self) -> &mut PublisherFilter {
        &mut self.filter
    }

    pub fn filter(&self) -> &PublisherFilter {
        &self.filter
    }

    pub fn subscriber(&self) -> &IpcSubscriber<T> {
        &self.subscriber
    }
}

// ---------------------------------------------------------------------------------------------
// Dead nodes
// ---------------------------------------------------------------------------------------------

/// Nodes of one config (prefix), by state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NodeCensus {
    pub alive: usize,
    pub dead: usize,
    /// Inaccessible (another user) or undefined (inconsistent) nodes.
    pub other: usize,
}

/// Counts the nodes of `config`'s prefix. About 0.6 ms: not for the real-time loop.
pub fn node_census(config: &Config) -> Result<NodeCensus, NodeListFailure> {
    let mut census = NodeCensus::default();
    IpcNode::list(config, |state| {
        match state {
            NodeState::Alive(_) => census.alive += 1,
            NodeState::Dead(_) => census.dead += 1,
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => census.other += 1,
        }
        CallbackProgression::Continue
    })?;
    Ok(census)
}

/// Outcome of [`cleanup_dead_nodes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DeadNodeCleanup {
    pub found: usize,
    pub removed: usize,
    pub failed: usize,
    /// Process id of the last dead node found, for logs.
    pub last_dead_pid: Option<u32>,
}

/// Removes the stale resources of every dead node of `config`'s prefix (a process that was
/// SIGKILLed or called `std::process::exit`). Not for the real-time loop. A node that is being
/// cleaned up by another process counts as removed.
pub fn cleanup_dead_nodes(config: &Config) -> Result<DeadNodeCleanup, NodeListFailure> {
    use iceoryx2::node::NodeCleanupFailure;
    let mut cleanup = DeadNodeCleanup::default();
    IpcNode::list(config, |state| {
        if let NodeState::Dead(view) = state {
            cleanup.found += 1;
            cleanup.last_dead_pid = view.details().as_ref().map(|d| d.process_id().value() as u32);
            match view.try_remove_stale_resources() {
                Ok(())
                | Err(NodeCleanupFailure::ResourcesAlreadyCleanedUp)
                | Err(NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode) => cleanup.removed += 1,
                Err(_) => cleanup.failed += 1,
            }
        }
        CallbackProgression::Continue
    })?;
    Ok(cleanup)
}

/// The run's residue could not be removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunResidueRemoveError {
    /// Nodes of the run are still alive (or could not be classified); nothing was removed.
    NodesRemain {
        alive: usize,
        other: usize,
    },
    List(NodeListFailure),
    /// iceoryx2 failed to remove the segment.
    Remove,
}

impl fmt::Display for RunResidueRemoveError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NodesRemain { alive, other } => {
                write!(f, "{alive} live and {other} unclassified nodes of the run remain; residue kept")
            }
            Self::List(e) => write!(f, "listing the run's nodes failed: {e}"),
            Self::Remove => write!(f, "iceoryx2 failed to remove the global management segment"),
        }
    }
}

impl std::error::Error for RunResidueRemoveError {}

impl From<NodeListFailure> for RunResidueRemoveError {
    fn from(e: NodeListFailure) -> Self {
        Self::List(e)
    }
}

/// Removes what iceoryx2 deliberately keeps after the last node of a prefix is gone: the
/// "global management segment" (`/dev/shm/{prefix}..._node.0_10_0.global_mgmt`, a node counter
/// shared by all nodes of the prefix). With a fresh prefix per run it would pile up, one file per
/// run. Returns whether a segment was removed.
///
/// First cleans dead nodes, then refuses if any node of the run is still alive. Call it only when
/// no process of the run can start any more (the supervisor, after reaping every child and
/// dropping its own node): iceoryx2 requires that no process uses the prefix during the removal.
pub fn remove_run_residue(config: &Config) -> Result<bool, RunResidueRemoveError> {
    cleanup_dead_nodes(config)?;
    let census = node_census(config)?;
    if census.alive > 0 || census.dead > 0 || census.other > 0 {
        return Err(RunResidueRemoveError::NodesRemain { alive: census.alive + census.dead, other: census.other });
    }
    // SAFETY: no node of this prefix exists (checked above); the caller guarantees that none
    // is being created. This is iceoryx2's only API for the segment (hidden `testing` module).
    unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(config) }
        .map_err(|_| RunResidueRemoveError::Remove)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_tags_are_validated() {
        let long = "a".repeat(MAX_RUN_TAG_LEN + 1);
        let cases: [(&str, Result<(), IsolationCreateError>); 5] = [
            ("run-1.a", Ok(())),
            ("", Err(IsolationCreateError::TagLength { len: 0 })),
            (&long, Err(IsolationCreateError::TagLength { len: MAX_RUN_TAG_LEN + 1 })),
            ("run_1", Err(IsolationCreateError::TagCharacter)),
            ("run/1", Err(IsolationCreateError::TagCharacter)),
        ];
        for (tag, expected) in cases {
            assert_eq!(Isolation::new(tag).map(|_| ()), expected, "{tag:?}");
        }
    }

    #[test]
    fn isolation_sets_prefix_and_root_path() {
        let isolation = Isolation::new("abc").unwrap().with_root_path(Path::new("/tmp/x")).unwrap();
        let config = isolation.config();
        assert_eq!(config.global.prefix.to_string(), "abc_");
        assert_eq!(config.global.root_path().to_string(), "/tmp/x/");
        assert_eq!(isolation.root_path(), PathBuf::from("/tmp/x"));
        assert_eq!(isolation.service_names().state().name, "abc/state");
        assert_eq!(
            Isolation::new("abc").unwrap().with_root_path(Path::new("relative")),
            Err(IsolationCreateError::RootPath)
        );
    }

    #[test]
    fn socket_paths_must_fit() {
        let longest_tag = "a".repeat(MAX_RUN_TAG_LEN);
        assert!(Isolation::new(&longest_tag).is_ok(), "the longest tag fits the default root path");
        let long_root = format!("/tmp/{}", "r".repeat(40));
        assert_eq!(
            Isolation::new(&longest_tag).unwrap().with_root_path(Path::new(&long_root)),
            Err(IsolationCreateError::SocketPathTooLong { len: long_root.len() + 1 + MAX_RUN_TAG_LEN + 1 + 45 })
        );
        assert!(Isolation::new("run-1").unwrap().with_root_path(Path::new(&long_root)).is_ok());
    }

    #[test]
    fn a_run_root_is_its_own_folder_on_dev_shm_and_fits_the_longest_supervisor_tag() {
        let isolation = Isolation::new("ax-12-0-3f1a").unwrap().in_run_root().unwrap();
        assert_eq!(isolation.root_path(), PathBuf::from("/dev/shm/iox2-ax-12-0-3f1a"));
        assert_eq!(isolation.config().global.root_path().to_string(), "/dev/shm/iox2-ax-12-0-3f1a/");
        // The supervisor's tag at the largest pid (2^22), a counter of 3 digits and 4 hex digits of time.
        assert!(Isolation::new("ax-4194304-999-ffff").unwrap().in_run_root().is_ok());
        assert!(matches!(
            Isolation::new(&"a".repeat(MAX_RUN_TAG_LEN)).unwrap().in_run_root(),
            Err(IsolationCreateError::SocketPathTooLong { .. })
        ));
    }

    #[test]
    fn unique_isolations_differ() {
        let first = Isolation::unique("t").unwrap();
        let second = Isolation::unique("t").unwrap();
        assert_ne!(first.run_tag(), second.run_tag());
        assert!(!first.file_prefix().starts_with(&second.file_prefix()));
    }
}
