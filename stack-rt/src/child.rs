//! What every child process (plant, observer, controller) shares: its command line, its start-up
//! (scenario, real-time setup, stop handler, node), the ready handshake, checkpoint restore, the
//! in-band fault schedule, and the conversions between wire and library types.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, ValueEnum};
use ipc_types::{Checkpoint, EventSpec, FaultCommand, FaultKind, Header, ProcessKind, ServiceNames, Trust};

use crate::settings::{SettingsError, StackSettings};
use crate::{
    apply_rt, create_listener, create_node, install_stop_handler, monotonic_ns, set_ipc_log_level, Inlet, IpcNode,
    Isolation, LogLevel, Outlet, PortCreateError, PublishError, PublisherFilter, RtReport, RtRequest, SeqGate,
    StopSignal, Waiter, WaiterError,
};

/// How the stack is clocked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// The plant is the clock: an absolute 1 ms grid; deadlines apply.
    Realtime,
    /// No clock: every process waits for its input; deterministic, as fast as the IPC allows.
    Lockstep,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Realtime => "realtime",
            Self::Lockstep => "lockstep",
        }
    }
}

/// The real-time requests of a process's command line: pinning, SCHED_FIFO, mlockall (see [`RtRequest`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Args)]
pub struct RtArgs {
    /// Pin to this core.
    #[arg(long)]
    pub core: Option<usize>,
    /// Ask for SCHED_FIFO at this priority.
    #[arg(long)]
    pub fifo_priority: Option<i32>,
    /// Ask for mlockall.
    #[arg(long)]
    pub lock_memory: bool,
}

impl RtArgs {
    pub fn request(&self) -> RtRequest {
        RtRequest { core: self.core, fifo_priority: self.fifo_priority, lock_memory: self.lock_memory }
    }
}

/// The command line every child takes (the supervisor writes it; a person can too, to debug one process).
#[derive(Debug, Clone, Args)]
pub struct ChildArgs {
    /// The run's isolation tag (iceoryx2 prefix and service names).
    #[arg(long)]
    pub run_tag: String,
    /// iceoryx2's root path for this run (absolute, short).
    #[arg(long)]
    pub root: Option<PathBuf>,
    /// The run id every sample carries.
    #[arg(long)]
    pub run_id: u64,
    /// The resolved scenario file.
    #[arg(long)]
    pub scenario: PathBuf,
    #[arg(long, value_enum)]
    pub mode: Mode,
    #[command(flatten)]
    pub rt: RtArgs,
    /// Resume from the checkpoint the supervisor hands back (after a restart).
    #[arg(long)]
    pub resume: bool,
    /// The supervisor's pid: the child asks to be stopped when it dies, and refuses to start without it.
    #[arg(long)]
    pub parent_pid: Option<u32>,
    /// For a process started by hand for `supervisor run --external`: the supervisor's pid. The process trusts
    /// the samples of the supervisor and its children, and ends when the supervisor is gone (it is not the
    /// supervisor's child, so it takes no death signal from it).
    #[arg(long, conflicts_with = "parent_pid")]
    pub supervisor_pid: Option<u32>,
}

impl ChildArgs {
    /// Reads the role's configuration from the `--scenario` file with `load`; an error names the file.
    pub fn load_scenario<C, E>(&self, load: impl FnOnce(&std::path::Path) -> Result<C, E>) -> Result<C, ChildError>
    where
        E: std::error::Error + Send + Sync + 'static,
    {
        load(&self.scenario).map_err(|e| self.scenario_error(e))
    }

    /// A configuration error about the `--scenario` file.
    pub fn scenario_error(&self, source: impl std::error::Error + Send + Sync + 'static) -> ChildError {
        ChildError::config(format!("scenario {}", self.scenario.display()), source)
    }
}

/// Everything a child has after start-up.
pub struct ChildContext {
    pub args: ChildArgs,
    /// The run's iceoryx2 config (for cleanup at exit).
    pub config: iceoryx2::config::Config,
    /// The scenario file's `[stack]` section (the role reads the rest of the file).
    pub settings: StackSettings,
    pub names: ServiceNames,
    pub node: IpcNode,
    pub stop: StopSignal,
    /// What the start-up applied of the real-time request: pinning and mlockall. SCHED_FIFO waits for
    /// [`ChildContext::enter_realtime`].
    pub rt: RtReport,
    /// The SCHED_FIFO priority asked for, taken on by [`ChildContext::enter_realtime`].
    pub fifo_priority: Option<i32>,
    /// The run's period (`run.dt`) in a realtime run: the receivers drop seqs ahead of its clock.
    pub grid_period_ns: Option<u64>,
    /// When the phases of this process's start ended, for the line it writes once it is ready.
    pub startup: StartupTimes,
}

/// When the phases of a process's start ended (CLOCK_MONOTONIC, ns), up to its node. A restart's start-up is
/// most of the time control is away, so each start writes where its time went ([`StartupTimes::ready_line`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StartupTimes {
    /// [`run_child`] was entered, right after the arguments were parsed.
    pub started_ns: u64,
    /// The role's `configure` returned: the scenario read, its reference built and checked.
    pub configured_ns: u64,
    /// The `[stack]` settings were read, the stop handler installed and pinning and mlockall applied (or
    /// denied); SCHED_FIFO waits for [`ChildContext::enter_realtime`].
    pub rt_ns: u64,
    /// The iceoryx2 node was created.
    pub node_ns: u64,
}

/// When the phases of a start ended after the node, in the driver of [`crate::task`] (CLOCK_MONOTONIC, ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadyPhases {
    /// The role's task was built: the driver was entered.
    pub task_ns: u64,
    /// Its output and common ports were created.
    pub ports_ns: u64,
    /// It took its checkpoint back (a restart).
    pub restored_ns: Option<u64>,
}

impl StartupTimes {
    /// `"{process}-proc: ready 66.3 ms after its start (scenario and model 31.0 ms, real-time setup 9.0 ms,
    /// node 1.0 ms, task 0.2 ms, ports 18.0 ms, restore 3.0 ms)"`, `ready_ns` being when it announced itself. The
    /// phases leave out the input subscribers and the warm-up step.
    pub fn ready_line(&self, process: ProcessKind, phases: &ReadyPhases, ready_ns: u64) -> String {
        let ms = |from: u64, to: u64| to.saturating_sub(from) as f64 / 1e6;
        let restore = match phases.restored_ns {
            Some(at) => format!(", restore {:.1} ms", ms(phases.ports_ns, at)),
            None => String::new(),
        };
        format!(
            "{}-proc: ready {:.1} ms after its start (scenario and model {:.1} ms, real-time setup {:.1} ms, \
             node {:.1} ms, task {:.1} ms, ports {:.1} ms{restore})",
            process.as_str(),
            ms(self.started_ns, ready_ns),
            ms(self.started_ns, self.configured_ns),
            ms(self.configured_ns, self.rt_ns),
            ms(self.rt_ns, self.node_ns),
            ms(self.node_ns, phases.task_ns),
            ms(phases.task_ns, phases.ports_ns),
        )
    }
}

/// Notices, for a process started by hand (`--supervisor-pid`), that the supervisor is gone, and then stops the
/// process as the kernel's death signal stops a child: SIGTERM to itself (the plant holds for 200 ms, then every
/// process exits). A child of the supervisor gets the death signal and needs no watch.
#[derive(Debug, Clone, Copy)]
pub struct SupervisorWatch {
    pid: Option<u32>,
    next_check_ns: u64,
}

/// How often a process started by hand looks for its supervisor.
const SUPERVISOR_CHECK_NS: u64 = 50 * crate::NS_PER_MS;

impl SupervisorWatch {
    pub fn new(args: &ChildArgs) -> Self {
        Self { pid: args.supervisor_pid, next_check_ns: 0 }
    }

    /// Looks (one `kill(pid, 0)`, at most every 50 ms); raises SIGTERM once the supervisor is gone.
    pub fn check(&mut self) {
        let Some(pid) = self.pid else { return };
        let now = monotonic_ns();
        if now < self.next_check_ns {
            return;
        }
        self.next_check_ns = now + SUPERVISOR_CHECK_NS;
        // SAFETY: kill with signal 0 only checks that the process exists.
        let refused = unsafe { libc::kill(pid as libc::pid_t, 0) } != 0;
        if refused && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH) {
            self.pid = None;
            // SAFETY: raise with a valid signal number; the process's own stop handler takes it.
            unsafe { libc::raise(libc::SIGTERM) };
        }
    }
}

/// Checkpoint kind: the process has created its ports and is ready (no state).
pub const CHECKPOINT_READY: u32 = 1;
/// Checkpoint kind (low byte): the process's full state; the layout version is in the bits above
/// ([`state_checkpoint_kind`]).
pub const CHECKPOINT_STATE: u32 = 2;
const CHECKPOINT_KIND_MASK: u32 = 0xff;
const CHECKPOINT_VERSION_SHIFT: u32 = 8;
/// How long a process started by hand waits for the supervisor to adopt it.
pub const ADOPTION_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a restarted process waits for its checkpoint.
pub const RESTORE_TIMEOUT: Duration = Duration::from_millis(500);

/// The `kind` of a state checkpoint in layout `version`.
pub const fn state_checkpoint_kind(version: u32) -> u32 {
    CHECKPOINT_STATE | version << CHECKPOINT_VERSION_SHIFT
}

/// Whether `kind` is a state checkpoint (of any layout version).
pub const fn is_state_checkpoint(kind: u32) -> bool {
    kind & CHECKPOINT_KIND_MASK == CHECKPOINT_STATE
}

/// A child could not start, or its loop failed. The message names the process's step that failed.
#[derive(Debug, thiserror::Error)]
pub enum ChildError {
    #[error("scenario {path}: {message}")]
    Scenario { path: String, message: String },
    #[error("scenario {path}: {source}")]
    Settings { path: String, source: SettingsError },
    #[error("stop handler: {0}")]
    StopHandler(#[from] crate::StopSignalCreateError),
    #[error("prctl(PR_SET_PDEATHSIG) failed")]
    DeathSignal,
    #[error("the supervisor is already gone")]
    ParentGone,
    #[error(
        "the supervisor did not adopt this process within {timeout_ms} ms: is its role external (`supervisor run \
         --external ROLE`) and vacant, with no other instance running?"
    )]
    NotAdopted { timeout_ms: u128 },
    #[error("--run-tag {tag}: {source}")]
    RunTag { tag: String, source: crate::IsolationCreateError },
    #[error("--root {root}: {source}")]
    Root { root: String, source: crate::IsolationCreateError },
    #[error("iceoryx2 node: {0}")]
    Node(#[from] crate::NodeCreateError),
    #[error("{what}: {source}")]
    Port { what: String, source: PortCreateError },
    #[error("waiter: {0}")]
    Waiter(#[from] WaiterError),
    #[error("publishing {what}: {source}")]
    Publish { what: &'static str, source: PublishError },
    #[error("publishing cycle {seq} on {topic}: {source}")]
    PublishCycle { topic: String, seq: u64, source: PublishError },
    #[error("receiving {what}: {source}")]
    Receive { what: &'static str, source: iceoryx2::port::ReceiveError },
    #[error("checkpoint: {0}")]
    Restore(#[from] RestoreError),
    #[error("{context}: {source}")]
    Config { context: String, source: Box<dyn std::error::Error + Send + Sync> },
    #[error("{context}: {source}")]
    Role { context: String, source: Box<dyn std::error::Error + Send + Sync> },
}

impl ChildError {
    /// A role's own error, with what it was doing.
    pub fn role(context: impl Into<String>, source: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self::Role { context: context.into(), source: Box::new(source) }
    }

    /// A role's configuration (its scenario, its model) is unusable: the process does not start.
    pub fn config(context: impl Into<String>, source: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self::Config { context: context.into(), source: Box::new(source) }
    }

    /// 2 for what keeps the process from starting (command line, configuration, the parent), 1 for a failure of
    /// the running loop.
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Scenario { .. }
            | Self::Settings { .. }
            | Self::Config { .. }
            | Self::RunTag { .. }
            | Self::Root { .. }
            | Self::DeathSignal
            | Self::ParentGone
            | Self::NotAdopted { .. }
            | Self::StopHandler(_)
            | Self::Node(_) => 2,
            _ => 1,
        }
    }

    fn port(what: impl Into<String>) -> impl FnOnce(PortCreateError) -> Self {
        let what = what.into();
        move |source| Self::Port { what, source }
    }
}

/// A checkpoint a restarted process refuses.
#[derive(Debug, thiserror::Error)]
pub enum RestoreError {
    #[error("no checkpoint for {process} within {timeout_ms} ms")]
    Timeout { process: ProcessKind, timeout_ms: u128 },
    #[error("restore topic: {0}")]
    Port(#[from] PortCreateError),
    #[error("restore topic: {0}")]
    Receive(#[from] iceoryx2::port::ReceiveError),
    #[error("the checkpoint is {found}'s, not {expected}'s")]
    Foreign { expected: ProcessKind, found: String },
    #[error("{process}'s checkpoint is of kind {kind}, not a state checkpoint")]
    NotState { process: ProcessKind, kind: u32 },
    #[error("{process}'s checkpoint has layout version {found}; this build reads version {expected}")]
    Version { process: ProcessKind, expected: u32, found: u32 },
    #[error("{process}'s checkpoint (layout version {version}) is corrupt: {source}")]
    Corrupt { process: ProcessKind, version: u32, source: Box<dyn std::error::Error + Send + Sync> },
}

/// Starts a child: reads the scenario's `[stack]` settings, applies the real-time request but SCHED_FIFO (a
/// warning line per denial; [`ChildContext::enter_realtime`] takes the priority once the process is ready),
/// installs the SIGINT/SIGTERM handler and creates the node. Errors name what failed.
pub fn start_child(process: ProcessKind, args: ChildArgs) -> Result<ChildContext, ChildError> {
    start_child_at(process, args, StartupTimes { started_ns: monotonic_ns(), ..StartupTimes::default() })
}

fn start_child_at(
    process: ProcessKind,
    args: ChildArgs,
    mut startup: StartupTimes,
) -> Result<ChildContext, ChildError> {
    startup.configured_ns = monotonic_ns();
    let path = args.scenario.display().to_string();
    let text = std::fs::read_to_string(&args.scenario)
        .map_err(|e| ChildError::Scenario { path: path.clone(), message: e.to_string() })?;
    let document: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ChildError::Scenario { path: path.clone(), message: e.to_string() })?;
    let settings = StackSettings::from_section(document.get(crate::settings::SECTION), None)
        .map_err(|source| ChildError::Settings { path, source })?;
    let stop = install_stop_handler()?;
    if args.parent_pid.is_some() {
        die_with_parent(args.parent_pid)?;
    }
    // SCHED_FIFO only once the process is ready: a restart's start-up on the chain's core at SCHED_FIFO would
    // hold up the running chain for as long as it takes (with preempt=none, for the whole of each system call).
    let request = args.rt.request();
    let rt = apply_rt(&RtRequest { fifo_priority: None, ..request });
    startup.rt_ns = monotonic_ns();
    for denial in rt.denials() {
        eprintln!("{}: warning: {denial}; running without it", process.as_str());
    }
    set_ipc_log_level(LogLevel::Warn);
    let mut isolation =
        Isolation::new(&args.run_tag).map_err(|source| ChildError::RunTag { tag: args.run_tag.clone(), source })?;
    if let Some(root) = &args.root {
        isolation = isolation
            .with_root_path(root)
            .map_err(|source| ChildError::Root { root: root.display().to_string(), source })?;
    }
    let node = create_node(&isolation.config(), process.as_str())?;
    startup.node_ns = monotonic_ns();
    let grid_period_ns = match args.mode {
        Mode::Realtime => document
            .get("run")
            .and_then(|run| run.get("dt"))
            .and_then(toml::Value::as_float)
            .filter(|dt| dt.is_finite() && *dt > 0.0)
            .map(|dt| (dt * 1e9).round() as u64),
        Mode::Lockstep => None,
    };
    Ok(ChildContext {
        names: isolation.service_names(),
        config: isolation.config(),
        args,
        settings,
        node,
        stop,
        rt,
        fifo_priority: request.fifo_priority,
        grid_period_ns,
        startup,
    })
}

/// The ports every child has beside its own topics.
pub struct CommonPorts {
    /// Its checkpoints (and the ready announcement) to the supervisor.
    pub checkpoint: Outlet<Checkpoint>,
    /// In-band faults from the supervisor (see [`FaultSchedule`]).
    pub fault: Inlet<FaultCommand>,
    /// The external processes the supervisor adopted, from the supervisor alone (see [`CommonPorts::poll_trust`]).
    pub trust: Inlet<Trust>,
    /// The loop's one blocking call, on the listeners of the events passed to [`ChildContext::common_ports`].
    pub waiter: Waiter,
}

impl CommonPorts {
    /// Trusts, in every receiver of this process, the external processes the supervisor names on its trust topic.
    /// Called before each state is received; a run without external roles sends none.
    /// Returns the pids of the newest sample taken, if any.
    pub fn poll_trust(&mut self) -> Option<[u32; 3]> {
        let mut newest = None;
        while let Ok(Some(received)) = self.trust.receive() {
            for pid in received.value.named() {
                crate::trust_process(pid);
            }
            newest = Some(received.value.pids);
        }
        newest
    }
}

impl ChildContext {
    /// Takes on the SCHED_FIFO priority asked for, if any: called once the process is ready, before its first
    /// cycle. A denial is a warning line, and the process runs on without it.
    pub fn enter_realtime(&self) {
        let Some(priority) = self.fifo_priority else { return };
        if let Err(denial) = crate::set_fifo_priority(priority) {
            eprintln!("{}: warning: {denial}; running without it", self_name(&self.args));
        }
    }

    /// Creates `process`'s checkpoint outlet, the fault inlet and a waiter that wakes on `events`.
    pub fn common_ports(&self, process: ProcessKind, events: &[EventSpec]) -> Result<CommonPorts, ChildError> {
        let (node, names) = (&self.node, &self.names);
        let checkpoint =
            Outlet::create(node, &names.checkpoint(process)).map_err(ChildError::port("checkpoint topic"))?;
        let fault = Inlet::create(node, &names.fault(), SeqGate::new(self.args.run_id))
            .map_err(ChildError::port("fault topic"))?
            .with_filter(self.publisher_filter())
            .reporting_drops(format!("{}: fault topic", self_name(&self.args)));
        let trust = Inlet::create(node, &names.trust(), SeqGate::new(self.args.run_id))
            .map_err(ChildError::port("trust topic"))?
            .with_filter(self.publisher_filter().root().map_or_else(PublisherFilter::any, PublisherFilter::only))
            .reporting_drops(format!("{}: trust topic", self_name(&self.args)));
        let mut waiter = Waiter::new(&self.stop)?;
        for event in events {
            let listener = create_listener(node, event).map_err(ChildError::port(format!("event {}", event.name)))?;
            waiter.attach(listener)?;
        }
        Ok(CommonPorts { checkpoint, fault, trust, waiter })
    }

    /// Creates an outlet of the role's own, naming it in the error.
    pub fn outlet<T: ipc_types::WirePayload>(
        &self,
        what: &str,
        spec: &ipc_types::TopicSpec<T>,
    ) -> Result<Outlet<T>, ChildError> {
        Outlet::create(&self.node, spec).map_err(ChildError::port(what))
    }

    /// Creates an inlet of the role's own that takes this run's samples from `first_seq` on, from the stack's
    /// processes only, and in a realtime run none ahead of its clock.
    pub fn inlet<T: ipc_types::WirePayload>(
        &self,
        what: &str,
        spec: &ipc_types::TopicSpec<T>,
        first_seq: u64,
    ) -> Result<Inlet<T>, ChildError> {
        let mut gate = SeqGate::starting_at(self.args.run_id, first_seq);
        if let Some(period_ns) = self.grid_period_ns {
            gate = gate.on_grid(period_ns);
        }
        Ok(Inlet::create(&self.node, spec, gate)
            .map_err(ChildError::port(what))?
            .with_filter(self.publisher_filter())
            .reporting_drops(format!("{}: {what}", self_name(&self.args))))
    }

    /// The publishers a child takes samples from: the supervisor's tree (the supervisor and the processes it
    /// launched). A child started by hand, without `--parent-pid`, trusts its parent's tree.
    pub fn publisher_filter(&self) -> PublisherFilter {
        self.args
            .parent_pid
            .or(self.args.supervisor_pid)
            .map_or_else(PublisherFilter::parent_tree, PublisherFilter::tree_of)
    }

    /// Whether the supervisor that launched this child is gone (it was killed: this child is an orphan).
    pub fn parent_gone(&self) -> bool {
        // SAFETY: getppid has no preconditions.
        let orphan = self.args.parent_pid.is_some_and(|parent| unsafe { libc::getppid() } as u32 != parent);
        // SAFETY: kill with signal 0 only checks that the process exists.
        let supervisor_gone = self.args.supervisor_pid.is_some_and(|pid| {
            let refused = unsafe { libc::kill(pid as libc::pid_t, 0) } != 0;
            refused && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
        });
        orphan || supervisor_gone
    }

    /// Ends the child: drops its node; if the supervisor is gone, the last child out removes what the supervisor
    /// would have (its dead node, the run's residue file and root folder), so nothing stays in /dev/shm.
    pub fn finish(self) {
        // The supervisor stops its children with SIGINT; SIGTERM comes from the kernel when the supervisor's
        // launching thread dies (PR_SET_PDEATHSIG). The other threads of a killed supervisor die a moment later,
        // and only then does getppid() change: wait for that.
        let mut orphan = self.parent_gone();
        if !orphan && self.stop.stop_signal_number() == Some(libc::SIGTERM) {
            let until = monotonic_ns() + 300 * crate::NS_PER_MS;
            while !orphan && monotonic_ns() < until {
                std::thread::sleep(Duration::from_millis(2));
                orphan = self.parent_gone();
            }
        }
        let config = self.config.clone();
        let root = self.args.root.clone();
        drop(self.node);
        if !orphan {
            return;
        }
        eprintln!(
            "{}: the supervisor is gone; stopping (the plant's drive watchdog holds the arm)",
            self_name(&self.args)
        );
        // Cleaning up after a SIGKILLed peer can wait on state the dead process held: never at SCHED_FIFO (it would
        // starve its core), and never for long. A helper thread does it; after the deadline the process exits
        // anyway (its own node is already gone).
        let _ = crate::set_normal_scheduling();
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        let spawned = std::thread::Builder::new().name("orphan-cleanup".into()).spawn(move || {
            let until = monotonic_ns() + 500 * crate::NS_PER_MS;
            while monotonic_ns() < until {
                let _ = crate::cleanup_dead_nodes(&config);
                if crate::remove_run_residue(&config).is_ok() {
                    if let Some(root) = &root {
                        let _ = std::fs::remove_dir_all(root);
                    }
                    break;
                }
                // Another child of the run is still up: it will be the last one out, or this one tries again.
                std::thread::sleep(Duration::from_millis(5));
            }
            let _ = done_tx.send(());
        });
        if spawned.is_ok() && done_rx.recv_timeout(Duration::from_millis(800)).is_err() {
            eprintln!("orphan cleanup did not finish within 800 ms; exiting without it");
            std::process::exit(3);
        }
    }
}

fn self_name(_args: &ChildArgs) -> String {
    std::env::args().next().and_then(|a| a.rsplit('/').next().map(str::to_owned)).unwrap_or_else(|| "child".into())
}

/// A child's whole life: start-up, `run`, clean exit. Start-up and configuration errors exit with 2, failures of
/// the loop with 1 ([`ChildError::exit_code`]); either way the message names the process and the cause.
///
/// `configure` reads the role's own configuration (its scenario) before anything of the run is created, so that
/// a bad one leaves nothing behind; `run` gets what it returned.
pub fn run_child<C>(
    process: ProcessKind,
    args: ChildArgs,
    configure: impl FnOnce(&ChildArgs) -> Result<C, ChildError>,
    run: impl FnOnce(&ChildContext, C) -> Result<(), ChildError>,
) -> std::process::ExitCode {
    let name = format!("{}-proc", process.as_str());
    let started_ns = monotonic_ns();
    let config = match configure(&args) {
        Ok(config) => config,
        Err(error) => {
            eprintln!("{name}: {error}");
            return std::process::ExitCode::from(2);
        }
    };
    let ctx = match start_child_at(process, args, StartupTimes { started_ns, ..StartupTimes::default() }) {
        Ok(ctx) => ctx,
        Err(error) => {
            eprintln!("{name}: {error}");
            return std::process::ExitCode::from(2);
        }
    };
    let result = run(&ctx, config);
    ctx.finish();
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("{name}: {error}");
            std::process::ExitCode::from(error.exit_code())
        }
    }
}

/// Where a restarted process resumed: the seq of the checkpoint it took back and that checkpoint's
/// [`Checkpoint::digest`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resumed {
    pub seq: u64,
    pub digest: u64,
}

impl Resumed {
    /// The ready announcement's values: the seq, then the digest's low and high 32 bits (each exact in an f64).
    pub fn encode(&self) -> [f64; 3] {
        [self.seq as f64, f64::from(self.digest as u32), f64::from((self.digest >> 32) as u32)]
    }

    /// Reads the values of a ready announcement: `None` for a first start (no values) or values that are not
    /// three exact integers in range.
    pub fn decode(values: &[f64]) -> Option<Self> {
        let [seq, low, high] = values else { return None };
        let exact = |v: f64, max: f64| (v >= 0.0 && v.fract() == 0.0 && v <= max).then_some(v as u64);
        let half = f64::from(u32::MAX);
        Some(Self { seq: exact(*seq, 2f64.powi(53))?, digest: exact(*low, half)? | exact(*high, half)? << 32 })
    }
}

/// Publishes the ready announcement: the supervisor starts the clock once every child has sent it. A restarted
/// child says where it resumed (`resumed`).
pub fn announce_ready(
    outlet: &Outlet<Checkpoint>,
    process: ProcessKind,
    run_id: u64,
    resumed: Option<Resumed>,
) -> Result<(), ChildError> {
    let values = resumed.map(|r| r.encode());
    let checkpoint = Checkpoint::new(
        Header::new(run_id, 0, monotonic_ns()),
        process,
        CHECKPOINT_READY,
        values.as_ref().map_or(&[][..], |v| &v[..]),
    )
    .expect("three values fit");
    outlet.publish(&checkpoint).map(|_| ()).map_err(|source| ChildError::Publish { what: "ready", source })
}

/// Waits up to `RESTORE_TIMEOUT` for the checkpoint the supervisor hands back to a restarted `process`, and
/// checks that it is `process`'s and in layout `version`. Polls, because history reaches a new subscriber
/// without an event.
pub fn wait_for_restore(ctx: &ChildContext, process: ProcessKind, version: u32) -> Result<Checkpoint, RestoreError> {
    let mut inlet = Inlet::<Checkpoint>::create(&ctx.node, &ctx.names.restore(process), SeqGate::new(ctx.args.run_id))?
        .with_filter(ctx.publisher_filter())
        .reporting_drops(format!("{}: restore topic", self_name(&ctx.args)));
    let until = monotonic_ns() + RESTORE_TIMEOUT.as_nanos() as u64;
    while monotonic_ns() < until && !ctx.stop.is_stop_requested() {
        if let Some(received) = inlet.receive_latest()? {
            return check_checkpoint(received.value, process, version);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    Err(RestoreError::Timeout { process, timeout_ms: RESTORE_TIMEOUT.as_millis() })
}

/// Refuses a checkpoint of another process, of another kind or of another layout version.
pub fn check_checkpoint(
    checkpoint: Checkpoint,
    process: ProcessKind,
    version: u32,
) -> Result<Checkpoint, RestoreError> {
    if checkpoint.process != process.code() {
        let found =
            checkpoint.process().map_or_else(|_| format!("process code {}", checkpoint.process), |p| p.to_string());
        return Err(RestoreError::Foreign { expected: process, found });
    }
    if !is_state_checkpoint(checkpoint.kind) {
        return Err(RestoreError::NotState { process, kind: checkpoint.kind });
    }
    if checkpoint.kind != state_checkpoint_kind(version) {
        return Err(RestoreError::Version {
            process,
            expected: version,
            found: checkpoint.kind >> CHECKPOINT_VERSION_SHIFT,
        });
    }
    Ok(checkpoint)
}

/// In-band faults scheduled for this process (at most a few pending at once; no allocation per cycle).
#[derive(Debug, Clone, Copy, Default)]
pub struct FaultSchedule {
    pending: [Option<(u64, FaultKind, u64)>; 8],
}

impl FaultSchedule {
    /// Takes every fault command for `process` queued on `inlet`.
    pub fn poll(&mut self, inlet: &mut Inlet<FaultCommand>, process: ProcessKind) {
        while let Ok(Some(received)) = inlet.receive() {
            let command = received.value;
            let (Ok(target), Ok(kind)) = (command.target(), command.kind()) else { continue };
            if target != process {
                continue;
            }
            if let Some(slot) = self.pending.iter_mut().find(|s| s.is_none()) {
                *slot = Some((command.at_seq, kind, command.late_us));
            }
        }
    }

    /// The fault to act out at `seq`, if any (removed from the schedule).
    pub fn take(&mut self, seq: u64) -> Option<(FaultKind, u64)> {
        let slot = self.pending.iter_mut().find(|s| matches!(s, Some((at, _, _)) if *at == seq))?;
        slot.take().map(|(_, kind, late_us)| (kind, late_us))
    }
}

/// Acts out a `Late` fault: sleeps `late_us` from now (the process answers that much later, once).
pub fn act_late(late_us: u64) {
    crate::sleep_until_ns(monotonic_ns() + late_us * crate::NS_PER_US);
}

/// Whether every value of a wire vector is finite.
pub fn all_finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

/// Asks the kernel to send SIGTERM to this process when its parent dies (the supervisor), and checks that the
/// parent is still there. Linux only; elsewhere a no-op.
pub fn die_with_parent(expected_parent: Option<u32>) -> Result<(), ChildError> {
    // SAFETY: prctl with PR_SET_PDEATHSIG takes a signal number and touches no memory of ours.
    let rc = unsafe { libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong, 0, 0, 0) };
    if rc != 0 {
        return Err(ChildError::DeathSignal);
    }
    if let Some(parent) = expected_parent {
        // SAFETY: getppid has no preconditions.
        if unsafe { libc::getppid() } as u32 != parent {
            return Err(ChildError::ParentGone);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn foreign_and_other_version_checkpoints_are_refused() {
        let header = Header::new(1, 5, 0);
        let ours = Checkpoint::new(header, ProcessKind::Observer, state_checkpoint_kind(3), &[1.0]).unwrap();
        assert!(check_checkpoint(ours, ProcessKind::Observer, 3).is_ok());
        let message = check_checkpoint(ours, ProcessKind::Controller, 3).unwrap_err().to_string();
        assert!(message.contains("observer's, not controller's"), "{message}");
        let message = check_checkpoint(ours, ProcessKind::Observer, 4).unwrap_err().to_string();
        assert!(message.contains("layout version 3; this build reads version 4"), "{message}");
        let ready = Checkpoint::new(header, ProcessKind::Observer, CHECKPOINT_READY, &[]).unwrap();
        let message = check_checkpoint(ready, ProcessKind::Observer, 0).unwrap_err().to_string();
        assert!(message.contains("kind 1, not a state checkpoint"), "{message}");
        assert!(is_state_checkpoint(state_checkpoint_kind(7)) && !is_state_checkpoint(CHECKPOINT_READY));
    }

    proptest::proptest! {
        /// A ready announcement of any values is a resume point or none, never a panic, and one that reads back
        /// encodes to the same values.
        #[test]
        fn any_ready_values_decode_or_are_none(values in proptest::collection::vec(proptest::num::f64::ANY, 0..5)) {
            if let Some(resumed) = Resumed::decode(&values) {
                proptest::prop_assert_eq!(&resumed.encode()[..], &values[..]);
            }
        }
    }

    #[test]
    fn the_ready_line_splits_the_start_up_into_its_phases() {
        let ms = crate::NS_PER_MS;
        let startup =
            StartupTimes { started_ns: 1_000 * ms, configured_ns: 1_031 * ms, rt_ns: 1_040 * ms, node_ns: 1_041 * ms };
        let phases = ReadyPhases { task_ns: 1_042 * ms, ports_ns: 1_060 * ms, restored_ns: Some(1_063 * ms) };
        assert_eq!(
            startup.ready_line(ProcessKind::Controller, &phases, 1_065 * ms + ms / 2),
            "controller-proc: ready 65.5 ms after its start (scenario and model 31.0 ms, real-time setup 9.0 ms, \
             node 1.0 ms, task 1.0 ms, ports 18.0 ms, restore 3.0 ms)"
        );
        // A first start has nothing to restore.
        let first = ReadyPhases { restored_ns: None, ..phases };
        let line = startup.ready_line(ProcessKind::Plant, &first, 1_061 * ms);
        assert!(line.starts_with("plant-proc: ready 61.0 ms after its start ("), "{line}");
        assert!(line.ends_with("ports 18.0 ms)"), "{line}");
    }

    #[test]
    fn the_resume_point_reads_back_and_bad_values_are_none() {
        let resumed = Resumed { seq: 123_456_789, digest: 0xdead_beef_0123_4567 };
        assert_eq!(Resumed::decode(&resumed.encode()), Some(resumed));
        assert_eq!(Resumed::decode(&[]), None);
        assert_eq!(Resumed::decode(&[1.0, 2.0]), None);
        assert_eq!(Resumed::decode(&[1.5, 2.0, 3.0]), None);
        assert_eq!(Resumed::decode(&[1.0, f64::from(u32::MAX) + 1.0, 3.0]), None);
        assert_eq!(Resumed::decode(&[-1.0, 2.0, 3.0]), None);
    }

    #[test]
    fn fault_schedule_takes_each_fault_once() {
        let mut schedule = FaultSchedule::default();
        schedule.pending[0] = Some((5, FaultKind::Nan, 0));
        schedule.pending[1] = Some((9, FaultKind::Late, 700));
        assert_eq!(schedule.take(4), None);
        assert_eq!(schedule.take(5), Some((FaultKind::Nan, 0)));
        assert_eq!(schedule.take(5), None);
        assert_eq!(schedule.take(9), Some((FaultKind::Late, 700)));
    }
}
