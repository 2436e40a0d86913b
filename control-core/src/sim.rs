//! The offline mode: plant, observer, controller and gate composed in one process and one loop, in the exact
//! order the multi-process stack runs them (plant -> observer -> controller -> gate -> plant). It is the
//! reference the lockstep and realtime modes are compared with, bit for bit. It runs the same stages
//! ([`crate::cycle`]) as the processes, so the two agree by construction.

use nalgebra::{DVector, SVector};

use crate::cycle::{self, ObserveStage};
use crate::kinematics::IkSolveError;
use crate::laws::{self, ObserverKind};
use crate::metrics::{self, pad_reference, pad_state, CycleRecord};
use crate::plant::PlantStepError;
use crate::safety::Candidate;
use crate::setup::Setup;
use crate::{pad, Joints};

/// The offline run could not go on.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum OfflineRunError {
    #[error("the reference is unreachable at t = {time} s: {source}")]
    Reference { time: f64, source: IkSolveError },
    #[error("the reference: {0}")]
    Build(#[from] crate::trajectory::ReferenceError),
    #[error("the plant failed at t = {time} s: {source}")]
    Plant { time: f64, source: PlantStepError },
    #[error("an offline run needs a finite run.duration (inf runs only in the stack, until it is stopped)")]
    UntilStopped,
}

/// A shadow observer: runs beside the active one on the same signals, for the comparison figures.
#[derive(Debug, Clone, PartialEq)]
pub struct ShadowObserver {
    pub kind: ObserverKind,
    pub velocity_error: DVector<f64>,
    pub estimate: DVector<f64>,
}

/// The stage whose output an injected fault corrupts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultedStage {
    /// The published state x_k (the plant's own state is untouched).
    Plant,
    /// The published Delta_hat_k.
    Observer,
    /// The published u_k.
    Controller,
}

/// A `nan` fault: the stage's output of cycle `at_seq` gets a NaN (see [`cycle::corrupt`]), as the stack's
/// in-band `nan` fault does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NanFault {
    pub stage: FaultedStage,
    pub at_seq: u64,
}

/// Options of an offline run.
#[derive(Debug, Clone, PartialEq)]
pub struct OfflineOptions {
    /// The shadow observer (usually the other kind with the run's initial errors); none: no shadow.
    pub shadow: Option<ShadowObserver>,
    /// Faults to inject.
    pub faults: Vec<NanFault>,
}

impl OfflineOptions {
    /// The other observer in the shadow, with the run's initial errors, and no faults.
    pub fn with_default_shadow<const N: usize>(laws: &crate::setup::Laws<N>) -> Self {
        Self {
            shadow: Some(ShadowObserver {
                kind: laws.observer.other(),
                velocity_error: DVector::from_column_slice(laws.observer_velocity_error.as_slice()),
                estimate: DVector::from_column_slice(laws.observer_estimate.as_slice()),
            }),
            faults: Vec::new(),
        }
    }

    fn faulted(&self, stage: FaultedStage, seq: u64) -> bool {
        self.faults.iter().any(|f| f.stage == stage && f.at_seq == seq)
    }
}

/// The records of an offline run and its figures.
#[derive(Debug, Clone)]
pub struct OfflineRun {
    pub records: Vec<CycleRecord>,
    pub figures: metrics::ControlFigures,
}

/// Runs `setup` for its `cycles`: the stages of [`cycle`] in the stack's order (plant -> observer ->
/// controller -> gate -> drive watchdog -> plant step), on the values the processes would exchange.
pub fn run_offline<const N: usize>(setup: &Setup<N>, options: &OfflineOptions) -> Result<OfflineRun, OfflineRunError> {
    let laws = &setup.laws;
    if laws.until_stopped() {
        return Err(OfflineRunError::UntilStopped);
    }
    let (trajectory, initial) = (&setup.reference, setup.initial);
    let mut plant = setup.plant();
    let mut observe = ObserveStage::new(setup.observer(laws.observer));
    let mut shadow = options.shadow.as_ref().map(|s| {
        assert_eq!(s.velocity_error.len(), N, "a shadow observer's initial errors have N entries");
        assert_eq!(s.estimate.len(), N, "a shadow observer's initial errors have N entries");
        let velocity_error = SVector::<f64, N>::from_column_slice(s.velocity_error.as_slice());
        let estimate = SVector::<f64, N>::from_column_slice(s.estimate.as_slice());
        ObserveStage::new(laws.observer_with_initial_error(s.kind, &initial, &velocity_error, &estimate))
    });
    let mut control = setup.control_stage();
    let mut gate = laws.gate();
    let mut watchdog = laws.drive_watchdog();
    let dt = laws.dt;
    let mut records = Vec::with_capacity(laws.cycles as usize);
    let nan = Joints::repeat(f64::NAN);
    for seq in 0..laws.cycles {
        let time = laws::cycle_time(seq, dt);
        let mut state = plant.state;
        if options.faulted(FaultedStage::Plant, seq) {
            cycle::corrupt(&mut state.position);
        }
        let mut estimate = observe.observe(seq, &state, &watchdog.applied, dt).estimate;
        if options.faulted(FaultedStage::Observer, seq) {
            cycle::corrupt(&mut estimate);
        }
        let shadow_estimate =
            shadow.as_mut().map_or(nan, |s| pad(&s.observe(seq, &state, &watchdog.applied, dt).estimate));
        let mut command = control.control(seq, &state, watchdog.applied_source, Some(estimate));
        if options.faulted(FaultedStage::Controller, seq) {
            cycle::corrupt(&mut command.torque);
        }
        let reference =
            cycle::reference(trajectory, seq, dt).map_err(|source| OfflineRunError::Reference { time, source })?;
        let position_error = state.position - reference.position;
        let decision = gate.decide(&state, &position_error, Candidate::Arrived(command.torque), false);
        let (torque, source) = watchdog.apply(&plant.state, Some((decision.torque, decision.source)));
        let step = plant.step(&torque, time, dt).map_err(|source| OfflineRunError::Plant { time, source })?;
        records.push(CycleRecord {
            seq,
            time,
            state: pad_state(&state),
            reference: pad_reference(&reference),
            band_high: pad(&command.band_high),
            band_low: pad(&command.band_low),
            uncertainty: pad(&step.uncertainty),
            estimate: pad(&estimate),
            shadow_estimate,
            torque: pad(&torque),
            source,
            surface: pad(&command.surface),
            flags: command.flags,
        });
    }
    let figures = laws.figures(&records);
    Ok(OfflineRun { records, figures })
}
