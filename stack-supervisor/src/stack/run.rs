//! A stack run as a whole: what [`run_stack`](super::run_stack) returns, and the record of a cycle under
//! construction on its way from the gate loop to the recorder.

use control_core::metrics::{ControlFigures, CycleRecord};
use control_core::replay::Decisions;
use stack_telemetry::latency::LatencySet;
use stack_telemetry::record::{CycleTiming, FaultEpisode, MissCounts, StackCounters};

/// Everything a stack run produced. The per-cycle record went to the run folder as it ran; what stays in memory
/// is bounded whatever the run's length.
pub struct StackRun {
    /// Cycles recorded.
    pub records: u64,
    /// The cycles a run of this length should have had: the scenario's, or those ticked before it was stopped.
    pub cycles_expected: u64,
    /// The control figures of every recorded cycle.
    pub figures: ControlFigures,
    /// Every `plot_stride`-th record, for the figures.
    pub plot: Vec<CycleRecord>,
    pub plot_stride: u64,
    pub latency: LatencySet,
    pub counters: StackCounters,
    pub faults: Vec<FaultEpisode>,
    /// The missed cycles by cause (each is in misses.csv and telemetry.csv).
    pub miss_counts: MissCounts,
    pub restarts: [u32; 3],
    pub rt_warnings: Vec<String>,
    /// The cores a [`CoreKeeper`] kept awake during the run (`stack.keep_core_awake`; realtime and pinned only).
    pub kept_cores: Vec<usize>,
    pub child_exits: Vec<String>,
    pub wall_time_s: f64,
    pub prefix: String,
    /// Stopped by a signal before its end (or, for a run until stopped, at all), or because the machine did not
    /// hold the run's rate ([`StackRun::rate_not_held`]).
    pub stopped: bool,
    /// The run was ended because the plant's grid slipped second after second.
    pub rate_not_held: Option<RateNotHeld>,
    /// Children the warden gave up on, and why.
    pub left_dead: Vec<LeftDead>,
    /// The roles run by an external process (`--external`), and what became of it.
    pub external: Vec<ExternalRole>,
}

/// A role whose process was started by hand.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ExternalRole {
    pub process: String,
    /// Times its process was seen gone during the run (it is held, not restarted).
    pub deaths: u64,
    /// New instances adopted after a death.
    pub comebacks: u64,
    /// The pid of the last instance adopted.
    pub last_pid: u32,
}

/// A child left dead for the rest of the run.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LeftDead {
    pub process: String,
    /// Plant time of its last death.
    pub at_s: f64,
    pub reason: String,
}

/// Why a run was ended for its rate: the plant skipped more than a share of its ticks in each of some seconds in a
/// row.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RateNotHeld {
    pub rate_hz: f64,
    /// The share of the ticks skipped in the last of those seconds.
    pub slipped_share: f64,
    /// The bound on the share, and the seconds in a row over it.
    pub share_bound: f64,
    pub seconds: u32,
    /// Plant time when the recorder found it.
    pub at_s: f64,
}

impl std::fmt::Display for RateNotHeld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "this machine cannot hold {:.0} Hz here: {:.1} % of the ticks were not kept (skipped by the plant's grid, \
             woken a period late or more, or lost before the gate) in each of {} seconds in a row, over the {:.0} % \
             allowed; the run was ended at t = {:.3} s",
            self.rate_hz,
            self.slipped_share * 100.0,
            self.seconds,
            self.share_bound * 100.0,
            self.at_s
        )
    }
}

impl StackRun {
    /// Appends a later run of the same measurement: the counts, latency totals and counters add up and faults
    /// follow on; the control figures and the plotted record stay this run's (intervals and budget are per run).
    pub fn absorb(&mut self, later: StackRun) {
        self.records += later.records;
        self.cycles_expected += later.cycles_expected;
        self.latency.add_totals(&later.latency);
        self.counters.add(&later.counters);
        self.miss_counts.absorb(&later.miss_counts);
        self.faults.extend(later.faults);
        for (mine, theirs) in self.restarts.iter_mut().zip(later.restarts) {
            *mine += theirs;
        }
        self.rt_warnings
            .extend(later.rt_warnings.into_iter().filter(|w| !self.rt_warnings.contains(w)).collect::<Vec<_>>());
        self.child_exits.extend(later.child_exits);
        for core in later.kept_cores {
            if !self.kept_cores.contains(&core) {
                self.kept_cores.push(core);
            }
        }
        self.wall_time_s += later.wall_time_s;
        self.rate_not_held = self.rate_not_held.or(later.rate_not_held);
        self.left_dead.extend(later.left_dead);
        self.external.extend(later.external);
        self.stopped |= later.stopped;
    }
}

/// The record under construction for cycle k (completed when state k+1 reports what was applied).
pub(super) struct Pending {
    pub(super) record: CycleRecord,
    pub(super) timing: CycleTiming,
    /// What the cycle's timing decided, as far as the gate loop knew it at the cycle's end (the rest comes as
    /// [`Arrival`]s).
    pub(super) decisions: Decisions,
}
