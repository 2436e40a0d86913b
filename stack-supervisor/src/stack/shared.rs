//! What the gate loop, the warden, the recorder and the status thread share: the children's identities and
//! indices, and the atomics through which the threads tell each other what happened ([`Shared`]).

use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};

use ipc_types::ProcessKind;
use stack_rt::monotonic_ns;

/// The three children, indexed 0..3 in this order everywhere.
pub const CHILDREN: [ProcessKind; 3] = [ProcessKind::Plant, ProcessKind::Observer, ProcessKind::Controller];

/// The plant's, the observer's and the controller's index in the per-child arrays.
pub const PLANT_IDX: usize = child_index(ProcessKind::Plant);
pub const OBSERVER_IDX: usize = child_index(ProcessKind::Observer);
pub const CONTROLLER_IDX: usize = child_index(ProcessKind::Controller);

/// Where `kind` is in [`CHILDREN`] and in every per-child array (the supervisor has no slot: 0).
pub const fn child_index(kind: ProcessKind) -> usize {
    match kind {
        ProcessKind::Plant => 0,
        ProcessKind::Observer => 1,
        ProcessKind::Controller => 2,
        ProcessKind::Supervisor => 0,
    }
}

/// Why the warden left a child dead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeftDeadWhy {
    /// It died `policy.max_restarts` times within `policy.restart_window_s`.
    RestartCap = 1,
    /// Restarts are off (`--no-restart`).
    RestartsOff = 2,
    /// Its restart could not be spawned.
    SpawnFailed = 3,
    /// An external process that did not come back within `--external-timeout`.
    ExternalGone = 4,
}

impl LeftDeadWhy {
    pub fn from_code(code: u32) -> Option<Self> {
        [Self::RestartCap, Self::RestartsOff, Self::SpawnFailed, Self::ExternalGone]
            .into_iter()
            .find(|w| *w as u32 == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::RestartCap => "restart cap",
            Self::RestartsOff => "restarts off",
            Self::SpawnFailed => "restart failed",
            Self::ExternalGone => "external gone",
        }
    }
}

impl Shared {
    /// Why `child_idx` was left dead at or after cycle `since`, if it was.
    pub fn left_dead_since(&self, child_idx: usize, since: u64) -> Option<LeftDeadWhy> {
        let seq = self.left_dead_seq[child_idx].load(Ordering::Acquire).checked_sub(1)?;
        (seq >= since).then(|| LeftDeadWhy::from_code(self.left_dead_why[child_idx].load(Ordering::Acquire))).flatten()
    }
}

/// What the warden, the gate loop, the recorder and the status thread share.
#[derive(Debug, Default)]
pub struct Shared {
    /// The gate loop's current seq.
    pub seq: AtomicU64,
    /// The child is known dead (from waitpid) and not yet restarted and ready again.
    pub dead: [AtomicBool; 3],
    /// The child is stopped by a stall injection.
    pub stalled: [AtomicBool; 3],
    /// When the child was last seen to die (CLOCK_MONOTONIC ns).
    pub death_ns: [AtomicU64; 3],
    /// When each injection was acted out (ns), by injection index; 0 until then.
    pub injected_ns: Vec<AtomicU64>,
    /// For kills: when the child that injection killed was spawned again (ns), by injection index.
    pub injection_respawn_ns: Vec<AtomicU64>,
    /// When the last restarted instance was spawned (ns).
    pub respawn_ns: [AtomicU64; 3],
    /// Restarts so far.
    pub restarts: [AtomicU32; 3],
    /// The pid of the running instance; 0 while none runs (not yet spawned, dead, or exited at the end).
    pub pid: [AtomicU32; 3],
    /// When the running instance was spawned (ns).
    pub spawned_ns: [AtomicU64; 3],
    /// A restart is pending: the gate loop hands the child its checkpoint.
    pub restore_pending: [AtomicBool; 3],
    /// The warden gave up restarting (cap reached or lockstep): the run must end.
    pub gave_up: AtomicBool,
    /// The run is ending: exits are expected.
    pub shutting_down: AtomicBool,
    /// The gate loop has taken the plant's final state.
    pub final_seen: AtomicBool,
    /// Deaths of each external role's process, and the instances adopted after one.
    pub external_deaths: [AtomicU64; 3],
    pub external_comebacks: [AtomicU64; 3],
    /// The pid of an external process found gone and not yet told on stderr (0: none).
    pub untold_external_death: [AtomicU32; 3],
    /// Completed cycles the gate loop could not hand to the recorder (its ring was full).
    pub telemetry_overflow: AtomicU64,
    /// Decision facts the gate loop could not hand to the recorder (its ring of arrivals was full).
    pub arrivals_dropped: AtomicU64,
    /// Nonzero once more than `stack.rate_slip_percent` of the plant's ticks were not kept in each of
    /// `stack.rate_slip_seconds` seconds in a row: the machine does not hold the run's rate, and the gate loop ends the
    /// run. It holds the slipped share of the last of those seconds in parts per million.
    pub rate_not_held_ppm: AtomicU64,
    /// The seq at which the recorder found the rate not held.
    pub rate_not_held_seq: AtomicU64,
    /// A child left dead: 1 + the seq at its last death (0: never), and why ([`LeftDeadWhy`] as a code).
    pub left_dead_seq: [AtomicU64; 3],
    pub left_dead_why: [AtomicU32; 3],
}

impl Shared {
    pub fn new(n_injections: usize) -> Self {
        let zeros = || (0..n_injections).map(|_| AtomicU64::new(0)).collect();
        Self { injected_ns: zeros(), injection_respawn_ns: zeros(), ..Self::default() }
    }

    /// Child `child_idx` was spawned as process `pid` (at its first launch or a restart).
    /// Gives up on a dead child: it stays dead (the arm held, or the controller degraded) for the rest of the run.
    pub fn leave_dead(&self, child_idx: usize, why: LeftDeadWhy) {
        self.left_dead_seq[child_idx].store(self.seq.load(Ordering::Acquire) + 1, Ordering::Release);
        self.left_dead_why[child_idx].store(why as u32, Ordering::Release);
        self.gave_up.store(true, Ordering::Release);
    }

    pub fn note_spawn(&self, child_idx: usize, pid: u32) {
        self.spawned_ns[child_idx].store(monotonic_ns(), Ordering::Release);
        self.pid[child_idx].store(pid, Ordering::Release);
    }

    /// Child `child_idx` has no running instance any more (it died or exited).
    pub fn note_exit(&self, child_idx: usize) {
        self.pid[child_idx].store(0, Ordering::Release);
    }
}
