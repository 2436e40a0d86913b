//! The stages of one control cycle, as the offline runner and the processes both call them:
//!
//! | stage | who runs it | what it does |
//! |---|---|---|
//! | [`ObserveStage::observe`] | `observer-proc` | Delta_hat_k from x_(k-1), x_k and the torque applied over k-1 |
//! | [`ControlStage::control`] | `controller-proc` | u_k from x_k, z_d(t_k) and Delta_hat_k |
//! | [`Gate::decide`](crate::safety::Gate::decide) | the supervisor | u_k, the previous command (a miss, under the latch threshold), or the hold |
//! | [`DriveWatchdog::apply`](crate::safety::DriveWatchdog::apply) | `plant-proc` | what the drive applies over k |
//! | [`Plant::step`](crate::plant::Plant::step) | `plant-proc` | x_(k+1) |
//!
//! Each stage owns what it must remember between cycles and what a restarted process gets back from its
//! checkpoint ([`ObserverSnapshot`], [`ControllerSnapshot`], [`PlantSnapshot`]). Because the offline runner and
//! the processes run these same functions on the same values, offline == lockstep holds on every path: a law
//! that fails, an observer that fails, a missed command, a hold and the re-arm after it.

use nalgebra::SVector;

use crate::controller::ControlInput;
use crate::laws::{self, AnyController, AnyObserver};
use crate::metrics::{FLAG_CONTROLLER_ERROR, FLAG_DEGRADED, FLAG_REARMED};
use crate::observer::{CheckpointRestoreError, UncertaintyObserver};
use crate::safety::CommandSource;
use crate::state::{JointReference, JointState};
use crate::trajectory::Reference;

/// What an injected `nan` fault does to a stage's output: its first joint's value becomes NaN, for one cycle.
pub fn corrupt<const N: usize>(values: &mut SVector<f64, N>) {
    values[0] = f64::NAN;
}

/// How x_k relates to the state the observer saw before.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Continuity {
    /// x_(k-1) was known: the observer advanced (or, on a failed update, kept its estimate).
    Advanced,
    /// Cycle 0: nothing to advance from.
    Initial,
    /// x_(k-1) is unknown (lost, or not finite): the estimate is kept.
    Gap,
}

/// The observer's output for cycle k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation<const N: usize> {
    pub estimate: SVector<f64, N>,
    pub continuity: Continuity,
}

/// The observer between cycles: the law, the last finite state it saw and the estimate it gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserveStage<const N: usize> {
    pub observer: AnyObserver<N>,
    /// x_j and its seq j: the newest finite state seen.
    previous: Option<(u64, JointState<N>)>,
    estimate: SVector<f64, N>,
}

impl<const N: usize> ObserveStage<N> {
    pub fn new(observer: AnyObserver<N>) -> Self {
        Self { estimate: observer.estimate(), observer, previous: None }
    }

    /// Delta_hat_k from x_k (`state`, as published) and the torque applied over k-1. The observer advances only
    /// from x_(k-1); a failed update (a non-finite input) keeps the last estimate.
    pub fn observe(&mut self, seq: u64, state: &JointState<N>, applied: &SVector<f64, N>, dt: f64) -> Observation<N> {
        let continuity = match self.previous {
            Some((previous_seq, before)) if previous_seq + 1 == seq => {
                if let Ok(estimate) = self.observer.update(&before, applied, state, dt) {
                    self.estimate = estimate;
                }
                Continuity::Advanced
            }
            None if seq == 0 => Continuity::Initial,
            _ => Continuity::Gap,
        };
        if state.is_finite() {
            self.previous = Some((seq, *state));
        }
        Observation { estimate: self.estimate, continuity }
    }

    pub fn estimate(&self) -> SVector<f64, N> {
        self.estimate
    }

    /// One observation on a copy: code and data come into the caches, nothing changes.
    pub fn warm_up(&self, initial: &JointState<N>, dt: f64) {
        let mut copy = *self;
        copy.previous = Some((0, *initial));
        let _ = copy.observe(1, initial, &SVector::zeros(), dt);
    }

    pub fn snapshot(&self) -> ObserverSnapshot<N> {
        let mut law = [0.0; SNAPSHOT_LAW_CAPACITY];
        let law_len = self.observer.save(&mut law);
        ObserverSnapshot { law, law_len, previous: self.previous, estimate: self.estimate }
    }

    /// Takes the state of `snapshot`; the law refuses one of another kind or size.
    pub fn restore(&mut self, snapshot: &ObserverSnapshot<N>) -> Result<(), SnapshotError> {
        self.observer.restore(&snapshot.law[..snapshot.law_len])?;
        self.previous = snapshot.previous;
        self.estimate = snapshot.estimate;
        Ok(())
    }
}

/// The controller's output for cycle k.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Control<const N: usize> {
    /// u_k (N m); NaN on every joint when the step failed: the gate rejects it as invalid in the same cycle.
    pub torque: SVector<f64, N>,
    /// The band in use (rad); NaN when the step failed.
    pub band_high: SVector<f64, N>,
    pub band_low: SVector<f64, N>,
    /// The law's sliding variable; NaN when the step failed.
    pub surface: SVector<f64, N>,
    /// `metrics::FLAG_*` bits: re-armed, degraded (no fresh estimate), the step failed.
    pub flags: u32,
}

/// The controller between cycles: the law, the trajectory and the last good estimate it ran on.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlStage<const N: usize> {
    pub controller: AnyController<N>,
    pub trajectory: Reference<N>,
    estimate: SVector<f64, N>,
    estimate_seq: u64,
    dt: f64,
}

impl<const N: usize> ControlStage<N> {
    /// `controller` on `trajectory`, starting from the observer's initial `estimate`, with the cycle's `dt` (s)
    /// (see [`crate::setup::Laws::control_stage`]).
    pub fn new(controller: AnyController<N>, trajectory: Reference<N>, estimate: SVector<f64, N>, dt: f64) -> Self {
        Self { controller, trajectory, estimate, estimate_seq: 0, dt }
    }

    /// u_k from x_k (`state`, as published), the source of the torque applied over k-1 (after a hold the law
    /// re-arms its envelope) and Delta_hat_k if it came for this cycle. Without a finite one the law runs on the
    /// last good estimate and the output is flagged degraded.
    pub fn control(
        &mut self,
        seq: u64,
        state: &JointState<N>,
        applied_source: CommandSource,
        estimate: Option<SVector<f64, N>>,
    ) -> Control<N> {
        if applied_source.is_hold() {
            self.controller.request_rearm();
        }
        let mut flags = 0;
        match estimate.filter(|e| e.iter().all(|v| v.is_finite())) {
            Some(estimate) => {
                self.estimate = estimate;
                self.estimate_seq = seq;
            }
            None => flags |= FLAG_DEGRADED,
        }
        let time = laws::cycle_time(seq, self.dt);
        let output = self.trajectory.joint_reference(time).ok().and_then(|reference| {
            let input =
                ControlInput { time, state: *state, reference, uncertainty_estimate: self.estimate, dt: self.dt };
            self.controller.step(&input).ok()
        });
        match output {
            Some(out) => {
                if out.rearmed {
                    flags |= FLAG_REARMED;
                }
                Control {
                    torque: out.torque,
                    band_high: out.band_high,
                    band_low: out.band_low,
                    surface: out.surface,
                    flags,
                }
            }
            None => {
                let nan = SVector::repeat(f64::NAN);
                Control {
                    torque: nan,
                    band_high: nan,
                    band_low: nan,
                    surface: nan,
                    flags: flags | FLAG_CONTROLLER_ERROR,
                }
            }
        }
    }

    /// The seq of the estimate the law last ran on.
    pub fn estimate_seq(&self) -> u64 {
        self.estimate_seq
    }

    /// One step on a copy from `initial` at t = 0: code, data and lazily bound libm symbols come into the
    /// caches, nothing changes.
    pub fn warm_up(&self, initial: &JointState<N>) {
        let mut copy = self.clone();
        let _ = copy.control(0, initial, CommandSource::Controller, Some(self.estimate));
    }

    pub fn snapshot(&self) -> ControllerSnapshot<N> {
        let mut law = [0.0; SNAPSHOT_LAW_CAPACITY];
        let law_len = self.controller.save(&mut law);
        ControllerSnapshot { law, law_len, estimate: self.estimate, estimate_seq: self.estimate_seq }
    }

    pub fn restore(&mut self, snapshot: &ControllerSnapshot<N>) -> Result<(), SnapshotError> {
        self.controller.restore(&snapshot.law[..snapshot.law_len])?;
        self.estimate = snapshot.estimate;
        self.estimate_seq = snapshot.estimate_seq;
        Ok(())
    }
}

/// z_d(t_k) for cycle `seq`, as the gate and the controller compute it.
pub fn reference<const N: usize>(
    trajectory: &Reference<N>,
    seq: u64,
    dt: f64,
) -> Result<JointReference<N>, crate::kinematics::IkSolveError> {
    trajectory.joint_reference(laws::cycle_time(seq, dt))
}

/// Room for a law's own values in a snapshot: the APPTMC's phase, anchor time and seven values per joint.
pub const SNAPSHOT_LAW_CAPACITY: usize = 2 + 7 * crate::MAX_JOINTS;

/// A snapshot that cannot be taken back.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SnapshotError {
    #[error("layout version {found}, this build reads version {expected}")]
    Version { expected: u32, found: u32 },
    #[error("{found} values, the layout has {expected}")]
    Length { expected: usize, found: usize },
    #[error("{found} values, the layout has {min} to {max}")]
    LengthRange { min: usize, max: usize, found: usize },
    #[error("value {index} is not finite")]
    NonFinite { index: usize },
    #[error("value {index} = {value} is not a valid {what}")]
    BadValue { index: usize, value: f64, what: &'static str },
    #[error("the law's state: {0}")]
    Law(#[from] CheckpointRestoreError),
}

/// A typed snapshot's flat layout: a version, and the values in a fixed order. Every value must be finite.
pub trait SnapshotLayout: Sized {
    /// Bumped whenever the order or meaning of the values changes: a restarted process refuses another version.
    const VERSION: u32;

    /// Writes the values into `out`; returns how many.
    fn encode(&self, out: &mut [f64]) -> usize;

    /// Reads values written by `encode` of the same version.
    fn decode(values: &[f64]) -> Result<Self, SnapshotError>;
}

fn check_finite(values: &[f64]) -> Result<(), SnapshotError> {
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(SnapshotError::NonFinite { index }),
        None => Ok(()),
    }
}

fn seq_value(values: &[f64], index: usize) -> Result<u64, SnapshotError> {
    let value = values[index];
    if value >= 0.0 && value.fract() == 0.0 && value < 2f64.powi(53) {
        Ok(value as u64)
    } else {
        Err(SnapshotError::BadValue { index, value, what: "cycle seq" })
    }
}

/// The number of the law's own values in a snapshot of `values` that ends in `tail` values of the stage's.
fn law_len(values: &[f64], tail: usize) -> Result<usize, SnapshotError> {
    values.len().checked_sub(tail).filter(|n| *n <= SNAPSHOT_LAW_CAPACITY).ok_or(SnapshotError::LengthRange {
        min: tail,
        max: tail + SNAPSHOT_LAW_CAPACITY,
        found: values.len(),
    })
}

fn vector<const N: usize>(values: &[f64], at: usize) -> SVector<f64, N> {
    SVector::from_column_slice(&values[at..at + N])
}

fn joint_state<const N: usize>(values: &[f64], at: usize) -> JointState<N> {
    JointState { position: vector(values, at), velocity: vector(values, at + N) }
}

/// The observer's checkpoint: the law's own values, the newest finite state and its seq, the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObserverSnapshot<const N: usize> {
    pub law: [f64; SNAPSHOT_LAW_CAPACITY],
    pub law_len: usize,
    pub previous: Option<(u64, JointState<N>)>,
    pub estimate: SVector<f64, N>,
}

/// Values after the law's in an observer snapshot: has-previous (1), its seq (1), x (2 N), estimate (N).
const fn observer_tail(n_joints: usize) -> usize {
    2 + 3 * n_joints
}

impl<const N: usize> SnapshotLayout for ObserverSnapshot<N> {
    const VERSION: u32 = 2;

    fn encode(&self, out: &mut [f64]) -> usize {
        let n = self.law_len;
        out[..n].copy_from_slice(&self.law[..n]);
        let (seq, state) = self.previous.unwrap_or((0, JointState::zeros()));
        out[n] = f64::from(u8::from(self.previous.is_some()));
        out[n + 1] = seq as f64;
        out[n + 2..n + 2 + N].copy_from_slice(state.position.as_slice());
        out[n + 2 + N..n + 2 + 2 * N].copy_from_slice(state.velocity.as_slice());
        out[n + 2 + 2 * N..n + 2 + 3 * N].copy_from_slice(self.estimate.as_slice());
        n + observer_tail(N)
    }

    fn decode(values: &[f64]) -> Result<Self, SnapshotError> {
        check_finite(values)?;
        let law_len = law_len(values, observer_tail(N))?;
        let tail = &values[law_len..];
        let previous = match tail[0] {
            0.0 => None,
            1.0 => Some((seq_value(tail, 1).map_err(|e| offset(e, law_len))?, joint_state(tail, 2))),
            value => return Err(SnapshotError::BadValue { index: law_len, value, what: "flag (0 or 1)" }),
        };
        let mut law = [0.0; SNAPSHOT_LAW_CAPACITY];
        law[..law_len].copy_from_slice(&values[..law_len]);
        Ok(Self { law, law_len, previous, estimate: vector(tail, 2 + 2 * N) })
    }
}

fn offset(error: SnapshotError, by: usize) -> SnapshotError {
    match error {
        SnapshotError::BadValue { index, value, what } => SnapshotError::BadValue { index: index + by, value, what },
        SnapshotError::NonFinite { index } => SnapshotError::NonFinite { index: index + by },
        other => other,
    }
}

/// The controller's checkpoint: the law's own values, the last good estimate and its seq.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerSnapshot<const N: usize> {
    pub law: [f64; SNAPSHOT_LAW_CAPACITY],
    pub law_len: usize,
    pub estimate: SVector<f64, N>,
    pub estimate_seq: u64,
}

impl<const N: usize> SnapshotLayout for ControllerSnapshot<N> {
    const VERSION: u32 = 2;

    fn encode(&self, out: &mut [f64]) -> usize {
        let n = self.law_len;
        out[..n].copy_from_slice(&self.law[..n]);
        out[n..n + N].copy_from_slice(self.estimate.as_slice());
        out[n + N] = self.estimate_seq as f64;
        n + N + 1
    }

    fn decode(values: &[f64]) -> Result<Self, SnapshotError> {
        check_finite(values)?;
        // Values after the law's: the estimate (N), its seq (1).
        let law_len = law_len(values, N + 1)?;
        let tail = &values[law_len..];
        let mut law = [0.0; SNAPSHOT_LAW_CAPACITY];
        law[..law_len].copy_from_slice(&values[..law_len]);
        let estimate_seq = seq_value(tail, N).map_err(|e| offset(e, law_len))?;
        Ok(Self { law, law_len, estimate: vector(tail, 0), estimate_seq })
    }
}

/// The plant's checkpoint: x_(k+1), and what was applied over k (torque, true uncertainty, source, and whether
/// command k came in time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantSnapshot<const N: usize> {
    pub state: JointState<N>,
    pub applied: SVector<f64, N>,
    pub uncertainty: SVector<f64, N>,
    pub source: CommandSource,
    /// Actuator command k came by the watchdog deadline.
    pub command_in_time: bool,
}

/// Values in a plant snapshot: x (2 N), applied torque (N), uncertainty (N), source code (1), command in time (1).
const fn plant_len(n_joints: usize) -> usize {
    4 * n_joints + 2
}

impl<const N: usize> SnapshotLayout for PlantSnapshot<N> {
    const VERSION: u32 = 3;

    fn encode(&self, out: &mut [f64]) -> usize {
        out[..N].copy_from_slice(self.state.position.as_slice());
        out[N..2 * N].copy_from_slice(self.state.velocity.as_slice());
        out[2 * N..3 * N].copy_from_slice(self.applied.as_slice());
        out[3 * N..4 * N].copy_from_slice(self.uncertainty.as_slice());
        out[4 * N] = f64::from(self.source.code());
        out[4 * N + 1] = f64::from(u8::from(self.command_in_time));
        plant_len(N)
    }

    fn decode(values: &[f64]) -> Result<Self, SnapshotError> {
        if values.len() != plant_len(N) {
            return Err(SnapshotError::Length { expected: plant_len(N), found: values.len() });
        }
        check_finite(values)?;
        let code = values[4 * N];
        let source = (code.fract() == 0.0 && code >= 0.0)
            .then(|| CommandSource::try_from(code as u32).ok())
            .flatten()
            .ok_or(SnapshotError::BadValue { index: 4 * N, value: code, what: "command source code" })?;
        let command_in_time = match values[4 * N + 1] {
            0.0 => false,
            1.0 => true,
            value => return Err(SnapshotError::BadValue { index: 4 * N + 1, value, what: "flag (0 or 1)" }),
        };
        Ok(Self {
            state: joint_state(values, 0),
            applied: vector(values, 2 * N),
            uncertainty: vector(values, 3 * N),
            source,
            command_in_time,
        })
    }
}
