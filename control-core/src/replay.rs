//! Re-execution of a recorded run: the stages of [`crate::cycle`] in one loop, as [`crate::sim`] runs them, with
//! what the run's timing decided imposed cycle by cycle ([`Decisions`]): which stages ran, which outputs reached
//! the gate in time, whether the drive got its command, where a restarted process resumed. The laws themselves
//! are recomputed, so a replay that matches the record bit for bit shows that nothing but those decisions shaped
//! the run.

use nalgebra::SVector;

use crate::arm::ArmModel;
use crate::cycle::{
    self, ControlStage, ControllerSnapshot, ObserveStage, ObserverSnapshot, PlantSnapshot, SnapshotLayout,
};
use crate::kinematics::IkSolveError;
use crate::laws;
use crate::metrics::{pad_reference, pad_state, CycleRecord, FLAG_CONTROLLER_ERROR, FLAG_DEGRADED, FLAG_REARMED};
use crate::plant::{Plant, PlantStepError};
use crate::safety::{Candidate, CommandSource, DriveWatchdog, Gate};
use crate::setup::Setup;
use crate::trajectory::{Reference, ReferenceError};
use crate::{pad, Joints};

/// Bits of [`Decisions::bits`]: what went the nominal way in a cycle.
pub mod decided {
    /// The observer computed Delta_hat_k.
    pub const OBSERVER_STEPPED: u32 = 1 << 0;
    /// Delta_hat_k had reached the supervisor when it recorded cycle k.
    pub const ESTIMATE_AT_GATE: u32 = 1 << 1;
    /// The controller computed u_k.
    pub const CONTROLLER_STEPPED: u32 = 1 << 2;
    /// u_k was computed on Delta_hat_k (not flagged degraded).
    pub const CONTROLLER_FRESH: u32 = 1 << 3;
    /// u_k reached the gate by its deadline.
    pub const COMMAND_ON_TIME: u32 = 1 << 4;
    /// The drive got actuator command k by its watchdog deadline.
    pub const PLANT_COMMAND_IN_TIME: u32 = 1 << 5;
    /// Every bit above: a cycle that went the nominal way.
    pub const NOMINAL: u32 = (1 << 6) - 1;
    /// The gate was told the controller is down (dead or stalled).
    pub const CONTROLLER_DOWN: u32 = 1 << 8;
    /// An injected `nan` fault corrupted the published x_k.
    pub const NAN_PLANT: u32 = 1 << 9;
    /// An injected `nan` fault corrupted the published Delta_hat_k.
    pub const NAN_OBSERVER: u32 = 1 << 10;
    /// An injected `nan` fault corrupted the published u_k.
    pub const NAN_CONTROLLER: u32 = 1 << 11;
    /// The plant's grid slipped at tick k (recorded for the reader; it changes no value).
    pub const GRID_SLIP: u32 = 1 << 12;
}

/// The stages that run in processes of their own, in the order of [`Decisions::restores`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restartable {
    Plant = 0,
    Observer = 1,
    Controller = 2,
}

impl Restartable {
    pub const ALL: [Self; 3] = [Self::Plant, Self::Observer, Self::Controller];

    pub fn name(self) -> &'static str {
        match self {
            Self::Plant => "plant",
            Self::Observer => "observer",
            Self::Controller => "controller",
        }
    }
}

/// Where a restarted process resumed: the seq of its checkpoint and the checkpoint's digest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resume {
    pub seq: u64,
    pub digest: u64,
}

/// What the run's timing decided in one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decisions {
    /// [`decided`] bits.
    pub bits: u32,
    /// A process that resumed in this cycle, by [`Restartable`]: the observer and the controller at their first
    /// step after the restart, the plant before it applies this cycle's command.
    pub restores: [Option<Resume>; 3],
}

impl Decisions {
    pub const NOMINAL: Self = Self { bits: decided::NOMINAL, restores: [None; 3] };

    pub fn has(&self, bit: u32) -> bool {
        self.bits & bit != 0
    }

    pub fn is_nominal(&self) -> bool {
        *self == Self::NOMINAL
    }
}

impl Default for Decisions {
    fn default() -> Self {
        Self::NOMINAL
    }
}

/// Why a replay could not go on.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ReplayError {
    #[error("the reference: {0}")]
    Build(#[from] ReferenceError),
    #[error("the reference is unreachable at t = {time} s: {source}")]
    Reference { time: f64, source: IkSolveError },
    #[error("the plant failed at t = {time} s: {source}")]
    Plant { time: f64, source: PlantStepError },
    #[error("cycle {seq}: the {process} resumed from its checkpoint of seq {from}, which the replay no longer holds")]
    NoSnapshot { seq: u64, process: &'static str, from: u64 },
    #[error(
        "cycle {seq}: the {process} resumed from a checkpoint of seq {from} with digest {recorded:016x}; the replay's \
         state of that seq has digest {replayed:016x}"
    )]
    SnapshotDiffers { seq: u64, process: &'static str, from: u64, recorded: u64, replayed: u64 },
    #[error("cycle {seq}: the controller ran on Delta_hat_{seq}, which the observer never computed in the replay")]
    NoEstimate { seq: u64 },
    #[error("cycle {seq}: u_{seq} reached the gate, but the controller never computed it in the replay")]
    NoCommand { seq: u64 },
}

/// One replayed cycle: its record as the supervisor writes it, and the gate's own decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayedCycle {
    pub record: CycleRecord,
    pub gate_source: CommandSource,
    /// The gate's torque (the record's torque is what the drive applied).
    pub gate_torque: Joints,
}

/// Snapshots kept for a resume: a restarted process takes back one of its last few.
const SNAPSHOT_RING: usize = 256;

struct SnapshotRing<T> {
    slots: Vec<Option<(u64, T)>>,
}

impl<T: Copy> SnapshotRing<T> {
    fn new() -> Self {
        Self { slots: vec![None; SNAPSHOT_RING] }
    }

    fn put(&mut self, seq: u64, snapshot: T) {
        self.slots[(seq % SNAPSHOT_RING as u64) as usize] = Some((seq, snapshot));
    }

    fn get(&self, seq: u64) -> Option<T> {
        self.slots[(seq % SNAPSHOT_RING as u64) as usize].filter(|(s, _)| *s == seq).map(|(_, snapshot)| snapshot)
    }
}

/// The whole chain of a run in one process, replayed one cycle at a time.
pub struct Replayer<const N: usize> {
    plant: Plant<ArmModel<N>, N>,
    watchdog: DriveWatchdog<ArmModel<N>, N>,
    /// A drive watchdog as a restarted plant makes it.
    fresh_watchdog: DriveWatchdog<ArmModel<N>, N>,
    /// The true uncertainty over the last cycle, and whether its command came in time: the rest of the plant's
    /// checkpoint.
    uncertainty: SVector<f64, N>,
    command_in_time: bool,
    observe: ObserveStage<N>,
    shadow: ObserveStage<N>,
    control: ControlStage<N>,
    gate: Gate<ArmModel<N>, N>,
    trajectory: Reference<N>,
    dt: f64,
    observer_snapshots: SnapshotRing<ObserverSnapshot<N>>,
    controller_snapshots: SnapshotRing<ControllerSnapshot<N>>,
    plant_snapshots: SnapshotRing<PlantSnapshot<N>>,
    digest: fn(&[f64]) -> u64,
    values: Vec<f64>,
}

impl<const N: usize> Replayer<N> {
    /// The chain of `setup` at cycle 0, as the stack starts it. `digest` is the checkpoint digest the processes
    /// report when they resume.
    pub fn new(setup: &Setup<N>, digest: fn(&[f64]) -> u64) -> Self {
        let laws = &setup.laws;
        let watchdog = laws.drive_watchdog();
        Self {
            plant: setup.plant(),
            watchdog,
            fresh_watchdog: watchdog,
            uncertainty: SVector::repeat(f64::NAN),
            command_in_time: false,
            observe: ObserveStage::new(setup.observer(laws.observer)),
            shadow: ObserveStage::new(setup.observer(laws.observer.other())),
            control: setup.control_stage(),
            gate: laws.gate(),
            trajectory: setup.reference.clone(),
            dt: laws.dt,
            observer_snapshots: SnapshotRing::new(),
            controller_snapshots: SnapshotRing::new(),
            plant_snapshots: SnapshotRing::new(),
            digest,
            values: vec![0.0; 4 * cycle::SNAPSHOT_LAW_CAPACITY],
        }
    }

    fn plant_snapshot(&self) -> PlantSnapshot<N> {
        PlantSnapshot {
            state: self.plant.state,
            applied: self.watchdog.applied,
            uncertainty: self.uncertainty,
            source: self.watchdog.applied_source,
            command_in_time: self.command_in_time,
        }
    }

    fn check_digest(
        &mut self,
        seq: u64,
        process: Restartable,
        resume: Resume,
        snapshot: &impl SnapshotLayout,
    ) -> Result<(), ReplayError> {
        let n = snapshot.encode(&mut self.values);
        let replayed = (self.digest)(&self.values[..n]);
        if replayed == resume.digest {
            Ok(())
        } else {
            Err(ReplayError::SnapshotDiffers {
                seq,
                process: process.name(),
                from: resume.seq,
                recorded: resume.digest,
                replayed,
            })
        }
    }

    fn resume<T: SnapshotLayout + Copy>(
        &mut self,
        seq: u64,
        process: Restartable,
        resume: Resume,
        snapshot: Option<T>,
    ) -> Result<T, ReplayError> {
        let snapshot = snapshot.ok_or(ReplayError::NoSnapshot { seq, process: process.name(), from: resume.seq })?;
        self.check_digest(seq, process, resume, &snapshot)?;
        Ok(snapshot)
    }

    /// Cycle `seq` with `decisions` imposed. `completed`: the drive's report of cycle `seq` came (x_(seq+1)); the
    /// last cycle of a run that was stopped has none, and its record keeps the gate's torque.
    pub fn step(&mut self, seq: u64, decisions: &Decisions, completed: bool) -> Result<ReplayedCycle, ReplayError> {
        use decided::*;
        let dt = self.dt;
        let time = laws::cycle_time(seq, dt);
        let plant_snapshot = self.plant_snapshot();
        self.plant_snapshots.put(seq, plant_snapshot);
        let mut state = self.plant.state;
        if decisions.has(NAN_PLANT) {
            cycle::corrupt(&mut state.position);
        }
        let applied_before = self.watchdog.applied;
        let applied_source_before = self.watchdog.applied_source;

        // The observer.
        if let Some(resume) = decisions.restores[Restartable::Observer as usize] {
            let snapshot = self.observer_snapshots.get(resume.seq);
            let snapshot = self.resume(seq, Restartable::Observer, resume, snapshot)?;
            let _ = self.observe.restore(&snapshot);
        }
        let estimate = if decisions.has(OBSERVER_STEPPED) {
            let mut estimate = self.observe.observe(seq, &state, &applied_before, dt).estimate;
            self.observer_snapshots.put(seq, self.observe.snapshot());
            if decisions.has(NAN_OBSERVER) {
                cycle::corrupt(&mut estimate);
            }
            Some(estimate)
        } else {
            None
        };
        let shadow_estimate = pad(&self.shadow.observe(seq, &state, &applied_before, dt).estimate);

        // The controller.
        if let Some(resume) = decisions.restores[Restartable::Controller as usize] {
            let snapshot = self.controller_snapshots.get(resume.seq);
            let snapshot = self.resume(seq, Restartable::Controller, resume, snapshot)?;
            let _ = self.control.restore(&snapshot);
        }
        let command = if decisions.has(CONTROLLER_STEPPED) {
            let fresh = if decisions.has(CONTROLLER_FRESH) {
                Some(estimate.ok_or(ReplayError::NoEstimate { seq })?)
            } else {
                None
            };
            let mut command = self.control.control(seq, &state, applied_source_before, fresh);
            self.controller_snapshots.put(seq, self.control.snapshot());
            if decisions.has(NAN_CONTROLLER) {
                cycle::corrupt(&mut command.torque);
            }
            Some(command)
        } else {
            None
        };

        // The gate.
        let reference =
            cycle::reference(&self.trajectory, seq, dt).map_err(|source| ReplayError::Reference { time, source })?;
        let on_time =
            if decisions.has(COMMAND_ON_TIME) { Some(command.ok_or(ReplayError::NoCommand { seq })?) } else { None };
        let candidate = on_time.map_or(Candidate::Missing, |c| Candidate::Arrived(c.torque));
        let position_error = state.position - reference.position;
        let decision = self.gate.decide(&state, &position_error, candidate, decisions.has(CONTROLLER_DOWN));

        // The drive and the arm.
        let (torque, source, uncertainty) = if completed {
            if let Some(resume) = decisions.restores[Restartable::Plant as usize] {
                self.check_digest(seq, Restartable::Plant, resume, &plant_snapshot)?;
                self.watchdog = DriveWatchdog {
                    applied: plant_snapshot.applied,
                    applied_source: plant_snapshot.source,
                    ..self.fresh_watchdog
                };
            }
            let in_time = decisions.has(PLANT_COMMAND_IN_TIME);
            let (torque, source) =
                self.watchdog.apply(&self.plant.state, in_time.then_some((decision.torque, decision.source)));
            let step = self.plant.step(&torque, time, dt).map_err(|source| ReplayError::Plant { time, source })?;
            self.uncertainty = step.uncertainty;
            self.command_in_time = in_time;
            (pad(&torque), source, pad(&step.uncertainty))
        } else {
            (pad(&decision.torque), decision.source, Joints::repeat(f64::NAN))
        };

        let nan = Joints::repeat(f64::NAN);
        let mut flags = 0;
        if let Some(c) = &on_time {
            flags = c.flags & (FLAG_REARMED | FLAG_DEGRADED | FLAG_CONTROLLER_ERROR);
        }
        let record = CycleRecord {
            seq,
            time,
            state: pad_state(&state),
            reference: pad_reference(&reference),
            band_high: on_time.map_or(nan, |c| pad(&c.band_high)),
            band_low: on_time.map_or(nan, |c| pad(&c.band_low)),
            uncertainty,
            estimate: estimate.filter(|_| decisions.has(ESTIMATE_AT_GATE)).map_or(nan, |e| pad(&e)),
            shadow_estimate,
            torque,
            source,
            surface: nan,
            flags,
        };
        Ok(ReplayedCycle { record, gate_source: decision.source, gate_torque: pad(&decision.torque) })
    }

    /// The state of every stage after the last replayed cycle, as each process would checkpoint it.
    pub fn states(&self) -> ReplayStates<N> {
        ReplayStates {
            plant: self.plant_snapshot(),
            observer: self.observe.snapshot(),
            controller: self.control.snapshot(),
            gate: format!("{:?}", self.gate),
        }
    }
}

/// Every stage's state at a point of a replay (a breakpoint for a post-mortem).
#[derive(Debug, Clone)]
pub struct ReplayStates<const N: usize> {
    pub plant: PlantSnapshot<N>,
    pub observer: ObserverSnapshot<N>,
    pub controller: ControllerSnapshot<N>,
    /// The gate's state (its policy counters, latch and hold law), as Rust's debug format prints it.
    pub gate: String,
}
