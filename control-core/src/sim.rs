//! The offline mode: plant, observer, controller and gate composed in one process and one loop, in the exact
//! order the multi-process stack runs them (plant -> observer -> controller -> gate -> plant). It is the
//! reference the lockstep and realtime modes are compared with, bit for bit.

use nalgebra::Vector3;

use crate::controller::ControlInput;
use crate::kinematics::IkSolveError;
use crate::laws::{self, AnyController, AnyObserver};
use crate::metrics::{self, CycleRecord, FLAG_CONTROLLER_ERROR, FLAG_REARMED};
use crate::observer::UncertaintyObserver;
use crate::plant::PlantStepError;
use crate::safety::{Candidate, Gate};
use crate::scenario::{ObserverKind, Scenario};

/// The offline run could not go on.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum OfflineRunError {
    #[error("the reference is unreachable at t = {time} s: {source}")]
    Reference { time: f64, source: IkSolveError },
    #[error("the plant failed at t = {time} s: {source}")]
    Plant { time: f64, source: PlantStepError },
}

/// A shadow observer: runs beside the active one on the same signals, for the comparison figures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShadowObserver {
    pub kind: ObserverKind,
    pub velocity_error: Vector3<f64>,
    pub estimate: Vector3<f64>,
}

/// Options of an offline run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OfflineOptions {
    /// The shadow observer; by default the other kind with the scenario's initial errors.
    pub shadow: Option<ShadowObserver>,
}

impl OfflineOptions {
    /// The other observer in the shadow, with the scenario's initial errors.
    pub fn with_default_shadow(scenario: &Scenario) -> Self {
        Self {
            shadow: Some(ShadowObserver {
                kind: scenario.observer.other(),
                velocity_error: scenario.observer_velocity_error,
                estimate: scenario.observer_estimate,
            }),
        }
    }
}

/// The records of an offline run and its figures.
#[derive(Debug, Clone)]
pub struct OfflineRun {
    pub records: Vec<CycleRecord>,
    pub figures: metrics::ControlFigures,
}

/// Runs the scenario for its `cycles`.
pub fn run_offline(scenario: &Scenario, options: &OfflineOptions) -> Result<OfflineRun, OfflineRunError> {
    let trajectory = laws::trajectory();
    let initial = laws::initial_state(scenario).map_err(|source| OfflineRunError::Reference { time: 0.0, source })?;
    let mut plant = laws::plant(scenario, initial);
    let mut observer = AnyObserver::new(scenario, scenario.observer, &initial);
    let mut shadow = options
        .shadow
        .map(|s| AnyObserver::with_initial_error(scenario, s.kind, &initial, &s.velocity_error, &s.estimate));
    let mut controller = AnyController::new(scenario, scenario.controller);
    let mut gate = Gate::new(laws::hold_law(scenario), scenario.torque_limit, scenario.policy);
    let dt = scenario.dt;
    let mut records = Vec::with_capacity(scenario.cycles as usize);
    let mut previous: Option<(crate::state::JointState<3>, Vector3<f64>)> = None;
    let mut estimate = observer.estimate();
    let mut shadow_estimate = shadow.as_ref().map_or(Vector3::repeat(f64::NAN), |s| s.estimate());
    for seq in 0..scenario.cycles {
        let time = laws::cycle_time(seq, dt);
        let state = plant.state;
        if let Some((before, applied)) = previous {
            // A failed update keeps the last estimate, exactly as the stack's controller does when the observer is lost.
            if let Ok(e) = observer.update(&before, &applied, &state, dt) {
                estimate = e;
            }
            if let Some(s) = shadow.as_mut() {
                if let Ok(e) = s.update(&before, &applied, &state, dt) {
                    shadow_estimate = e;
                }
            }
        }
        let reference =
            trajectory.joint_reference(time).map_err(|source| OfflineRunError::Reference { time, source })?;
        // Control resumes after a hold: the controller re-arms its envelope from the error it finds.
        if records.last().is_some_and(|r: &CycleRecord| r.source.is_hold()) {
            controller.request_rearm();
        }
        let input = ControlInput { time, state, reference, uncertainty_estimate: estimate, dt };
        let (candidate, output, flags) = match controller.step(&input) {
            Ok(out) => (Candidate::Arrived(out.torque), Some(out), if out.rearmed { FLAG_REARMED } else { 0 }),
            Err(_) => (Candidate::Missing, None, FLAG_CONTROLLER_ERROR),
        };
        let position_error = state.position - reference.position;
        let decision = gate.decide(&state, &position_error, candidate, false);
        let step = plant.step(&decision.torque, time, dt).map_err(|source| OfflineRunError::Plant { time, source })?;
        let band = output.map_or((Vector3::repeat(f64::NAN), Vector3::repeat(f64::NAN)), |o| (o.band_high, o.band_low));
        records.push(CycleRecord {
            seq,
            time,
            state,
            reference,
            band_high: band.0,
            band_low: band.1,
            uncertainty: step.uncertainty,
            estimate,
            shadow_estimate,
            torque: decision.torque,
            source: decision.source,
            surface: output.map_or(Vector3::repeat(f64::NAN), |o| o.surface),
            flags,
        });
        previous = Some((state, decision.torque));
    }
    let figures =
        metrics::control_figures(&records, &trajectory.kinematics, &laws::paper_band(scenario), &scenario.metrics);
    Ok(OfflineRun { records, figures })
}
