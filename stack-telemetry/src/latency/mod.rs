//! Latency measurement of a run: a fixed set of named HDR histograms, their HdrHistogram interval log, the
//! percentile summary and the budget that says what must hold.
//!
//! - [`LatencySet`] owns one interval histogram and one run-total histogram per name. Values are nanoseconds,
//!   tracked from 1 ns to 10 s with 3 significant digits; every histogram is created with those bounds when the
//!   set is built and is never resized, so [`LatencySet::record`] neither allocates nor panics (it saturates).
//! - About once a second the caller closes the current interval with [`LatencySet::tick_interval`]: each
//!   interval histogram is appended to the set's pending interval log text in the standard V2 format (one line
//!   per histogram, tagged `Tag=<name>`, compressed as the Java tools expect) and cleared. The caller moves
//!   the pending text to `latency.hlog` with [`LatencySet::drain_log`].
//! - After the run, [`LatencySet::summary`] gives [`Percentiles`] in microseconds per name (`latency_us` in
//!   `summary.json`), and a [`Budget`] (TOML) is evaluated against the totals and the caller's counters into a
//!   [`BudgetVerdict`] that prints one PASS or FAIL line per check.
//!
//! The pieces: [`hist`] the histogram set and its ids, [`hlog`] the V2 interval log it writes, [`budget`] the
//! budget and its verdict, [`rolling`] the last 1, 10 and 60 s of a run for the live status.

pub mod budget;
pub mod hist;
pub mod hlog;
pub mod rolling;

pub use budget::{
    Budget, BudgetLine, BudgetLoadError, BudgetNote, BudgetUnit, BudgetVerdict, ControlBound, CountBound,
    HistogramSource, LatencyBound, PercentileRank,
};
pub use hist::{HistId, LatencySet, LatencySetCreateError, Percentiles};
pub use hlog::IntervalCloseError;

use crate::record::CycleTiming;

/// The stack's measures that span two stamps of a cycle, in the order of [`stack_hops`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StackHop {
    StateToObserver,
    StateToController,
    EstimateToController,
    CommandToSupervisor,
    ActuatorToPlant,
    EndToEnd,
    ComputeSupervisor,
    DecisionAfterTick,
}

impl StackHop {
    pub const COUNT: usize = 8;
    pub const ALL: [StackHop; Self::COUNT] = [
        StackHop::StateToObserver,
        StackHop::StateToController,
        StackHop::EstimateToController,
        StackHop::CommandToSupervisor,
        StackHop::ActuatorToPlant,
        StackHop::EndToEnd,
        StackHop::ComputeSupervisor,
        StackHop::DecisionAfterTick,
    ];

    /// The name of its histogram.
    pub fn histogram(self) -> &'static str {
        match self {
            StackHop::StateToObserver => HOP_STATE_TO_OBSERVER,
            StackHop::StateToController => HOP_STATE_TO_CONTROLLER,
            StackHop::EstimateToController => HOP_ESTIMATE_TO_CONTROLLER,
            StackHop::CommandToSupervisor => HOP_COMMAND_TO_SUPERVISOR,
            StackHop::ActuatorToPlant => HOP_ACTUATOR_TO_PLANT,
            StackHop::EndToEnd => END_TO_END,
            StackHop::ComputeSupervisor => COMPUTE_SUPERVISOR,
            StackHop::DecisionAfterTick => GATE_DECISION_AFTER_TICK,
        }
    }
}

/// The (from, to) stamps of each [`StackHop`] of a cycle, in [`StackHop::ALL`]'s order (0: unknown).
pub fn stack_hops(t: &CycleTiming) -> [(u64, u64); StackHop::COUNT] {
    [
        (t.state_sent_ns, t.observer_state_recv_ns),
        (t.state_sent_ns, t.controller_state_recv_ns),
        (t.estimate_sent_ns, t.controller_estimate_recv_ns),
        (t.command_sent_ns, t.supervisor_command_recv_ns),
        (t.actuator_sent_ns, t.plant_command_recv_ns),
        (t.state_sent_ns, t.plant_command_recv_ns),
        (t.supervisor_command_recv_ns.max(t.supervisor_state_recv_ns), t.actuator_sent_ns),
        (t.tick_ns, t.actuator_sent_ns),
    ]
}

/// File name of a run's interval log, in the run's output folder.
pub const HLOG_FILE_NAME: &str = "latency.hlog";

/// Lowest value a histogram discerns (ns).
pub const LOWEST_DISCERNIBLE_NS: u64 = 1;
/// Highest value a histogram tracks (ns); larger values are recorded as this one.
pub const HIGHEST_TRACKABLE_NS: u64 = 10_000_000_000;
/// Significant decimal digits of every histogram: values are kept within 0.1 %.
pub const SIGNIFICANT_DIGITS: u8 = 3;

/// Nanoseconds per microsecond, the unit of the summary and the budget.
const NS_PER_US: f64 = stack_rt::NS_PER_US as f64;

/// Plant tick lateness against the absolute 1 ms grid.
pub const PLANT_TICK_LATENESS: &str = "plant_tick_lateness";
/// Hop: state x_k stamped by the plant -> received by the observer.
pub const HOP_STATE_TO_OBSERVER: &str = "hop_state_to_observer";
/// Hop: state x_k stamped by the plant -> received by the controller.
pub const HOP_STATE_TO_CONTROLLER: &str = "hop_state_to_controller";
/// Hop: estimate Delta_hat_k stamped by the observer -> received by the controller.
pub const HOP_ESTIMATE_TO_CONTROLLER: &str = "hop_estimate_to_controller";
/// Hop: command u_k stamped by the controller -> received by the supervisor.
pub const HOP_COMMAND_TO_SUPERVISOR: &str = "hop_command_to_supervisor";
/// Hop: actuator command k stamped by the supervisor -> received by the plant.
pub const HOP_ACTUATOR_TO_PLANT: &str = "hop_actuator_to_plant";
/// End to end: x_k sent by the plant -> actuator command k received by the plant.
pub const END_TO_END: &str = "end_to_end";
/// Compute time of one observer step.
pub const COMPUTE_OBSERVER: &str = "compute_observer";
/// Compute time of one controller step.
pub const COMPUTE_CONTROLLER: &str = "compute_controller";
/// Compute time of one supervisor gate step.
pub const COMPUTE_SUPERVISOR: &str = "compute_supervisor";
/// Compute time of one plant step.
pub const COMPUTE_PLANT: &str = "compute_plant";
/// When the gate decided, after t_k.
pub const GATE_DECISION_AFTER_TICK: &str = "gate_decision_after_tick";

/// The stack's histograms, in the order they appear in each interval of the log.
pub const STACK_HISTOGRAMS: &[&str] = &[
    PLANT_TICK_LATENESS,
    HOP_STATE_TO_OBSERVER,
    HOP_STATE_TO_CONTROLLER,
    HOP_ESTIMATE_TO_CONTROLLER,
    HOP_COMMAND_TO_SUPERVISOR,
    HOP_ACTUATOR_TO_PLANT,
    END_TO_END,
    COMPUTE_OBSERVER,
    COMPUTE_CONTROLLER,
    COMPUTE_SUPERVISOR,
    COMPUTE_PLANT,
    GATE_DECISION_AFTER_TICK,
];

/// Counter: deadline misses attributable to the stack (not to a fault that a test injected).
pub const DEADLINE_MISSES_STACK: &str = "deadline_misses_stack";
/// Counter: cycles missing from the record (gaps in the seq).
pub const LOST_CYCLES: &str = "lost_cycles";

/// The budget a run is held to when no budget file is given.
pub const DEFAULT_BUDGET_TOML: &str = r#"# Default latency budget of a run.
[[latency]]
metric = "end_to_end"
percentile = 99.0
max_us = 250.0

[[latency]]
metric = "end_to_end"
percentile = 99.9
max_us = 500.0

# The plant's wake-up lateness is the machine's, not the stack's: reported, not held.
[[latency]]
metric = "plant_tick_lateness"
percentile = 99.0
max_us = 250.0
informational = true

[[count]]
metric = "deadline_misses_stack"
max = 0

[[count]]
metric = "lost_cycles"
max = 0

# Control health: a run that lost control fails, however good its latency.
# The share of cycles the gate's latched hold was in charge.
[[control]]
metric = "latched_hold_fraction"
max = 0.01

# The share of cycles some joint's error was outside the paper's band (14).
[[control]]
metric = "band_violation_fraction"
max = 0.01

# The largest tracking error on any joint after the metrics' start (metrics.rmse_from).
[[control]]
metric = "max_tracking_error_rad"
max = 0.05
"#;

/// What the unit tests of the latency modules share.
#[cfg(test)]
mod test_support {
    use std::time::{Duration, SystemTime};

    use hdrhistogram::Histogram;

    use super::hist::new_histogram;
    use super::{HistId, LatencySet};

    pub const T0_NS: u64 = 5_000_000_000;
    pub const SECOND_NS: u64 = 1_000_000_000;

    pub fn wall_start() -> SystemTime {
        SystemTime::UNIX_EPOCH + Duration::from_millis(1_700_000_000_123)
    }

    pub fn set_of(names: &[&str]) -> LatencySet {
        match LatencySet::new(names, T0_NS, wall_start()) {
            Ok(set) => set,
            Err(e) => panic!("cannot build a latency set of {names:?}: {e}"),
        }
    }

    pub fn id(set: &LatencySet, name: &str) -> HistId {
        set.id(name).unwrap_or_else(|| panic!("no histogram `{name}`"))
    }

    /// A histogram of `values_us` microseconds, recorded as nanoseconds.
    pub fn histogram_us(values_us: impl IntoIterator<Item = u64>) -> Histogram<u64> {
        let mut h = new_histogram().expect("histogram bounds are valid");
        for v in values_us {
            h.saturating_record(v * 1_000);
        }
        h
    }

    /// HDR reports the highest value equivalent to the sample: at or above it, within 0.1 %.
    pub fn check_hdr(what: &str, got_us: f64, expected_us: f64) {
        assert!(
            got_us >= expected_us && got_us <= expected_us * (1.0 + 1e-3),
            "{what}: got {got_us} us, expected {expected_us} us within 0.1 % above"
        );
    }
}

/// A counting global allocator for this crate's unit tests. It counts only on a thread that armed it, so the
/// tests running beside it on other threads are neither counted nor slowed. A crate has one global allocator:
/// another `#[global_allocator]` in this crate's unit tests must reuse this one.
#[cfg(test)]
mod alloc_count {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        static ARMED: Cell<bool> = const { Cell::new(false) };
        static COUNT: Cell<u64> = const { Cell::new(0) };
    }

    struct CountingAllocator;

    fn note() {
        let _ = ARMED.try_with(|armed| {
            if armed.get() {
                let _ = COUNT.try_with(|count| count.set(count.get() + 1));
            }
        });
    }

    // SAFETY: every call is forwarded unchanged to the system allocator; counting touches only
    // thread-locals with constant initializers, which never allocate.
    unsafe impl GlobalAlloc for CountingAllocator {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            note();
            unsafe { System.alloc(layout) }
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            note();
            unsafe { System.alloc_zeroed(layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            note();
            unsafe { System.realloc(ptr, layout, new_size) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    #[global_allocator]
    static GLOBAL: CountingAllocator = CountingAllocator;

    /// Number of allocations (including reallocations) that `f` makes on this thread.
    pub fn count_allocations(f: impl FnOnce()) -> u64 {
        COUNT.with(|count| count.set(0));
        ARMED.with(|armed| armed.set(true));
        f();
        ARMED.with(|armed| armed.set(false));
        COUNT.with(|count| count.get())
    }
}
