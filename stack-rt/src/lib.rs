//! Runtime support shared by the stack's processes.
//!
//! - [`ipc`]: per-run [`Isolation`] (iceoryx2 `global.prefix`, root path, service names),
//!   [`create_node`] without iceoryx2's signal handling, typed ports from `ipc-types`' topic
//!   specs ([`Outlet`], [`Inlet`], [`create_listener`], ...), dead-node cleanup.
//! - [`wait`]: [`Waiter`], the loop's one blocking call (epoll over listener fds, a timerfd with
//!   an absolute deadline, and the stop eventfd).
//! - [`signal`]: [`StopSignal`] and the SIGINT/SIGTERM handler.
//! - [`clock`]: [`monotonic_ns`], [`sleep_until_ns`].
//! - [`rt`]: core pinning, SCHED_FIFO, mlockall, each reporting what was denied.
//! - [`origin`]: [`PublisherFilter`], dropping samples of processes outside the stack.
//! - [`seq`]: [`SeqGate`], dropping samples of another run and stale, duplicate or future seqs.
//! - [`settings`]: [`StackSettings`], the scenario file's `[stack]` section (deadlines, priorities, cores).
//! - [`child`] and [`task`]: the life of a child process: start-up, the [`task::Task`] a role implements and
//!   the drivers that own its ports, waits, warm-up, resume, FINAL, faults and checkpoints.
//!
//! It knows the wire (`ipc-types`) and the operating system, nothing of the control math.
//!
//! Invariants: nothing here allocates in [`Waiter::wait_until`], [`Outlet::publish`] or
//! [`Inlet::receive`] (iceoryx2's `loan_uninit` allocates a small shared state per sample);
//! no iceoryx2 timeout is used as a clock.

pub mod child;
pub mod clock;
pub mod ipc;
pub mod origin;
pub mod rt;
pub mod seq;
pub mod settings;
pub mod signal;
pub mod task;
pub mod wait;

pub use clock::{monotonic_ns, sleep_until_ns, spin_until_ns, GridPlacement, NS_PER_MS, NS_PER_S, NS_PER_US};
pub use ipc::{
    cleanup_dead_nodes, create_listener, create_node, create_notifier, create_publisher, create_subscriber,
    node_census, open_event, open_pubsub, remove_run_residue, run_root, set_ipc_log_level, DeadNodeCleanup,
    EventService, Inlet, IpcListener, IpcNode, IpcNotifier, IpcPublisher, IpcSubscriber, Isolation,
    IsolationCreateError, NodeCensus, NodeCreateError, Outlet, PortCreateError, PubSubService, PublishError, Received,
    RunResidueRemoveError,
};
pub use origin::{trust_process, PublisherFilter};
pub use rt::{
    apply_rt, available_cores, lock_memory, pin_current_thread, set_fifo_priority, set_normal_scheduling, CoreKeeper,
    RtReport, RtRequest, RtSetupError,
};
pub use seq::{SeqCounts, SeqGate, SeqVerdict, GRID_SLACK_CYCLES};
pub use settings::{SettingsError, StackSettings};
pub use signal::{install_stop_handler, StopSignal, StopSignalCreateError};
pub use wait::{ListenerId, ReadySet, Waiter, WaiterError, Woken, MAX_LISTENERS};

/// iceoryx2's log levels, for [`set_ipc_log_level`].
pub use iceoryx2::prelude::LogLevel;
