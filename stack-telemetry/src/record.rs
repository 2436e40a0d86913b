//! The per-cycle record of a stack run beyond the offline one: timings, decision facts, events, missed cycles by
//! cause, the run's counters and its fault episodes.

use control_core::metrics::CycleRecord;
use control_core::replay::Resume;
use control_core::safety::CommandSource;

/// Per-cycle timings the stack adds to the offline record (CLOCK_MONOTONIC ns; 0 when unknown).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CycleTiming {
    pub tick_ns: u64,
    pub lateness_ns: u64,
    pub state_sent_ns: u64,
    pub supervisor_state_recv_ns: u64,
    pub observer_state_recv_ns: u64,
    pub estimate_sent_ns: u64,
    pub observer_compute_ns: u64,
    pub controller_state_recv_ns: u64,
    pub controller_estimate_recv_ns: u64,
    pub command_sent_ns: u64,
    pub controller_compute_ns: u64,
    pub supervisor_command_recv_ns: u64,
    pub actuator_sent_ns: u64,
    pub plant_command_recv_ns: u64,
    /// What the gate decided (the plant may still have held on its own: see the record's source).
    pub gate_source: Option<CommandSource>,
    pub command_flags: u32,
    pub estimate_flags: u32,
    /// Plant states that never reached the gate just before this one (their cycles are lost).
    pub states_missed: u64,
}

/// Counters of a stack run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StackCounters {
    /// Cycles whose record is missing (seq gaps in the state stream, or never completed).
    pub lost_cycles: u64,
    /// Cycles whose u_k missed the gate's deadline (held or repeated), plus plant watchdog holds.
    pub deadline_misses: u64,
    /// Of those, the ones explained by none of the causes below.
    pub deadline_misses_stack: u64,
    /// Of those, the ones whose plant tick woke so late that the chain could not make the deadline.
    pub deadline_misses_plant_wakeup: u64,
    /// Of those, the ones in which a process of the chain that had its input and was the highest-priority
    /// runnable one did not run for a stall's length (100 us) or more: the vCPU was away (on
    /// this VM a busy loop sees gaps of up to ~650 us that the guest does not account as steal).
    pub deadline_misses_vcpu_away: u64,
    /// Of those, the ones while an injected fault was in effect.
    pub deadline_misses_injected: u64,
    pub hold_cycles: u64,
    pub hold_deadline: u64,
    pub hold_invalid: u64,
    pub hold_latched: u64,
    pub hold_plant_watchdog: u64,
    /// Cycles whose u_k missed the deadline and the previous command was applied again.
    pub repeat_last: u64,
    /// Cycles the controller ran on a stale estimate.
    pub degraded_cycles: u64,
    /// Commands that arrived after their cycle was closed.
    pub late_commands: u64,
    /// Samples dropped by the supervisor's inlets: another run's, stale, duplicate.
    pub dropped_other_run: u64,
    pub dropped_stale: u64,
    pub dropped_duplicate: u64,
    /// State, estimate and command samples with a seq ahead of the run's clock.
    pub dropped_future: u64,
    /// Samples of a process outside the stack, on every topic the supervisor reads (its checkpoints too).
    pub dropped_foreign: u64,
    /// Samples with a field no sender writes (a code of no variant, a joint count out of range...), on every
    /// topic the supervisor reads.
    pub dropped_malformed: u64,
    /// Commands rejected as non-finite or over the limits.
    pub invalid_commands: u64,
    /// Non-finite torques the plant applied (must be 0), as the plant reports them.
    pub non_finite_applied: u64,
    /// Actuator commands the gate published with a torque non-finite or over the limit on some joint (must be 0):
    /// the gate's output checked as it goes out, independently of what the plant reports it applied.
    pub bad_torque_published: u64,
    /// States the supervisor never received (seq gaps in its state stream).
    pub state_gaps: u64,
    /// Completed cycles the recorder could not take (its ring was full); they count as lost.
    pub telemetry_overflow: u64,
}

/// One fault episode: the fault, and what was measured of it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FaultEpisode {
    pub kind: String,
    pub target: String,
    pub at_s: f64,
    #[serde(flatten)]
    pub measures: EpisodeMeasures,
    /// Why control never resumed, when a policy stopped it: the target was left dead (`restart cap`,
    /// `restarts off`, `restart failed`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub not_resumed: Option<String>,
    /// The cycles (indices in the record) in which the fault was in effect: injection to resume.
    #[serde(skip)]
    pub cycles: std::ops::Range<usize>,
}

/// What was measured of a fault episode; the default is an episode never measured (no times, no hold, no error).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct EpisodeMeasures {
    /// Injection -> first cycle the gate held (us).
    pub detect_us: Option<f64>,
    /// Injection -> the hold torque published (us).
    pub hold_us: Option<f64>,
    /// Injection -> the restarted process spawned (ms), for kills.
    pub restart_ms: Option<f64>,
    /// Injection -> control resumed: the controller's torque applied again (ms).
    pub resume_ms: Option<f64>,
    pub hold_cycles: u64,
    /// Largest |z_e| on any joint from the injection to resume (rad).
    pub max_error_rad: f64,
}

impl FaultEpisode {
    /// An episode the recorder never measured (the run ended first).
    pub fn unmeasured(kind: &str, target: &str, at_s: f64) -> Self {
        FaultEpisode {
            kind: kind.into(),
            target: target.into(),
            at_s,
            measures: EpisodeMeasures::default(),
            not_resumed: None,
            cycles: 0..0,
        }
    }
}

impl StackCounters {
    /// Counts what a recorded cycle says of itself: its hold or repeat by source, and a degraded command.
    pub fn count_record(&mut self, record: &CycleRecord) {
        let source = record.source;
        if source.is_hold() {
            self.hold_cycles += 1;
        }
        match source {
            CommandSource::HoldDeadline => self.hold_deadline += 1,
            CommandSource::HoldInvalid => self.hold_invalid += 1,
            CommandSource::HoldLatched => self.hold_latched += 1,
            CommandSource::PlantWatchdog | CommandSource::HoldStartup => self.hold_plant_watchdog += 1,
            CommandSource::RepeatLast => self.repeat_last += 1,
            CommandSource::Controller => {}
        }
        if record.flags & control_core::metrics::FLAG_DEGRADED != 0 {
            self.degraded_cycles += 1;
        }
    }

    /// Adds the counters of another run (a measurement taken in slices).
    pub fn add(&mut self, other: &StackCounters) {
        // Destructured so that a new counter cannot be left out here.
        let StackCounters {
            lost_cycles: _,
            deadline_misses: _,
            deadline_misses_stack: _,
            deadline_misses_plant_wakeup: _,
            deadline_misses_vcpu_away: _,
            deadline_misses_injected: _,
            hold_cycles: _,
            hold_deadline: _,
            hold_invalid: _,
            hold_latched: _,
            hold_plant_watchdog: _,
            repeat_last: _,
            degraded_cycles: _,
            late_commands: _,
            dropped_other_run: _,
            dropped_stale: _,
            dropped_duplicate: _,
            dropped_future: _,
            dropped_foreign: _,
            dropped_malformed: _,
            invalid_commands: _,
            non_finite_applied: _,
            bad_torque_published: _,
            state_gaps: _,
            telemetry_overflow: _,
        } = other;
        self.lost_cycles += other.lost_cycles;
        self.deadline_misses += other.deadline_misses;
        self.deadline_misses_stack += other.deadline_misses_stack;
        self.deadline_misses_plant_wakeup += other.deadline_misses_plant_wakeup;
        self.deadline_misses_vcpu_away += other.deadline_misses_vcpu_away;
        self.deadline_misses_injected += other.deadline_misses_injected;
        self.hold_cycles += other.hold_cycles;
        self.hold_deadline += other.hold_deadline;
        self.hold_invalid += other.hold_invalid;
        self.hold_latched += other.hold_latched;
        self.hold_plant_watchdog += other.hold_plant_watchdog;
        self.repeat_last += other.repeat_last;
        self.degraded_cycles += other.degraded_cycles;
        self.late_commands += other.late_commands;
        self.dropped_other_run += other.dropped_other_run;
        self.dropped_stale += other.dropped_stale;
        self.dropped_duplicate += other.dropped_duplicate;
        self.dropped_future += other.dropped_future;
        self.dropped_foreign += other.dropped_foreign;
        self.dropped_malformed += other.dropped_malformed;
        self.invalid_commands += other.invalid_commands;
        self.non_finite_applied += other.non_finite_applied;
        self.bad_torque_published += other.bad_torque_published;
        self.state_gaps += other.state_gaps;
        self.telemetry_overflow += other.telemetry_overflow;
    }
}

/// A fact about cycle `seq` that the gate loop learned from a sample: `bits` to set, or a restore. Arrivals go to
/// the recorder on a ring of their own, as they come.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Arrival {
    pub seq: u64,
    pub bits: u32,
    /// A restarted process resumed in cycle `seq` (index by [`control_core::replay::Restartable`]).
    pub restore: Option<(u8, Resume)>,
}

/// Something that happened in a run, as the recorder streams it (the MCAP file's `/events`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum RunEvent {
    /// Cycle `seq` missed its deadline.
    Miss { seq: u64, cause: MissCause, site: Option<StallSite>, evidence_us: f64 },
    /// From cycle `seq` the plant applied a hold (`source` names which).
    HoldStarted { seq: u64, source: &'static str },
    /// Cycle `seq` was the first after a hold of `cycles` cycles.
    HoldEnded { seq: u64, cycles: u64 },
    /// A child was spawned again (its `count`th restart).
    Restart { seq: u64, process: &'static str, count: u32 },
    /// The restart policy gave up on a child: the arm stays held.
    GaveUp { seq: u64, process: &'static str },
    /// An injected fault was acted out.
    Fault { seq: u64, kind: String, target: String },
    /// Cycles the recorder could not take (its ring was full); they count as lost.
    Overflow { seq: u64, cycles: u64 },
}

// ---- Missed cycles: what each was put down to ----

/// What a missed cycle is put down to, in this order of precedence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MissCause {
    /// The plant's tick woke so late (half the gate's budget or more) that the chain could not make the deadline.
    PlantWakeup,
    /// An injected fault (`--inject`) was in effect.
    Injected,
    /// A process that had its input and was the highest-priority runnable one did not run for a stall's
    /// length (100 us) or more: the vCPU was away.
    VcpuAway,
    /// None of the above: the stack's own slowness.
    Stack,
}

impl MissCause {
    pub fn as_str(self) -> &'static str {
        match self {
            MissCause::PlantWakeup => "plant_wakeup",
            MissCause::Injected => "injected",
            MissCause::VcpuAway => "vcpu_away",
            MissCause::Stack => "stack",
        }
    }
}

/// Where in the chain the vCPU was away.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StallSite {
    /// The plant, from its tick to its publish of x_k.
    PlantStep,
    /// x_k published, the observer not yet running.
    StateToObserver,
    /// The observer, from x_k to its publish of Delta_hat_k.
    ObserverStep,
    /// The observer had x_k and published nothing for it: it next ran when x_(k+1) was there.
    ObserverSkipped,
    /// Delta_hat_k published, the controller not yet running.
    EstimateToController,
    /// The controller, from its last input to its publish of u_k.
    ControllerStep,
    /// The controller had its input and published nothing for cycle k: it next ran for k+1.
    ControllerSkipped,
    /// u_k published, the gate not yet running.
    CommandToGate,
    /// The gate, from u_k to its publish of the actuator command.
    GateStep,
    /// The actuator command published, the plant not running before its watchdog.
    ActuatorToPlant,
}

impl StallSite {
    pub const ALL: [StallSite; 10] = [
        StallSite::PlantStep,
        StallSite::StateToObserver,
        StallSite::ObserverStep,
        StallSite::ObserverSkipped,
        StallSite::EstimateToController,
        StallSite::ControllerStep,
        StallSite::ControllerSkipped,
        StallSite::CommandToGate,
        StallSite::GateStep,
        StallSite::ActuatorToPlant,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            StallSite::PlantStep => "plant_step",
            StallSite::StateToObserver => "state_to_observer",
            StallSite::ObserverStep => "observer_step",
            StallSite::ObserverSkipped => "observer_skipped",
            StallSite::EstimateToController => "estimate_to_controller",
            StallSite::ControllerStep => "controller_step",
            StallSite::ControllerSkipped => "controller_skipped",
            StallSite::CommandToGate => "command_to_gate",
            StallSite::GateStep => "gate_step",
            StallSite::ActuatorToPlant => "actuator_to_plant",
        }
    }
}

/// One missed cycle and the evidence for its cause.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct Miss {
    /// Index of the cycle in the run's record.
    pub cycle_idx: usize,
    pub cause: MissCause,
    /// For [`MissCause::VcpuAway`], the segment that stalled (the longest, if several did).
    pub site: Option<StallSite>,
    /// The evidence: the tick's lateness for a late plant, the stalled segment's length for the vCPU (ns).
    pub evidence_ns: u64,
}

/// Counts of a run's misses by cause, and of the vCPU stalls by site.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MissCounts {
    pub plant_wakeup: u64,
    pub injected: u64,
    pub vcpu_away: u64,
    pub stack: u64,
    pub by_site: [u64; StallSite::ALL.len()],
}

impl MissCounts {
    pub fn of(misses: &[Miss]) -> Self {
        let mut counts = MissCounts::default();
        for miss in misses {
            counts.add(miss);
        }
        counts
    }

    /// Counts one more miss.
    pub fn add(&mut self, miss: &Miss) {
        match miss.cause {
            MissCause::PlantWakeup => self.plant_wakeup += 1,
            MissCause::Injected => self.injected += 1,
            MissCause::VcpuAway => self.vcpu_away += 1,
            MissCause::Stack => self.stack += 1,
        }
        if let Some(site) = miss.site {
            self.by_site[site as usize] += 1;
        }
    }

    /// Every miss counted.
    pub fn total(&self) -> u64 {
        self.plant_wakeup + self.injected + self.vcpu_away + self.stack
    }

    /// Adds the counts of another run.
    pub fn absorb(&mut self, other: &MissCounts) {
        self.plant_wakeup += other.plant_wakeup;
        self.injected += other.injected;
        self.vcpu_away += other.vcpu_away;
        self.stack += other.stack;
        for (mine, theirs) in self.by_site.iter_mut().zip(other.by_site) {
            *mine += theirs;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_of_two_runs_add_up() {
        let one =
            StackCounters { deadline_misses: 3, deadline_misses_vcpu_away: 1, late_commands: 2, ..Default::default() };
        let mut sum = StackCounters { deadline_misses: 4, telemetry_overflow: 5, ..Default::default() };
        sum.add(&one);
        assert_eq!(
            (sum.deadline_misses, sum.deadline_misses_vcpu_away, sum.late_commands, sum.telemetry_overflow),
            (7, 1, 2, 5)
        );
    }
}
