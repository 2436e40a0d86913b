//! The laws selected by a scenario, behind one enum each, built from a validated `Scenario`.
//!
//! Enums rather than trait objects: no allocation, and a process holds exactly one of each.

use nalgebra::{SVector, Vector3};

use crate::controller::{Apptmc, ControlInput, ControlOutput, ControlStepError, SlidingModeBaseline};
use crate::kinematics::Arm3Kinematics;
use crate::model::arm3::Arm3;
use crate::model::ArmParams;
use crate::observer::{CheckpointRestoreError, ObserverUpdateError, Tosmo, UncertaintyObserver, Usosmo};
use crate::plant::Plant;
use crate::ppf::Envelope;
use crate::safety::HoldLaw;
use crate::scenario::{ControllerKind, ObserverKind, Scenario};
use crate::state::JointState;
use crate::trajectory::PaperTrajectory;

/// The arm's true model, from Table 2.
pub fn true_model() -> Arm3 {
    Arm3::new(ArmParams::paper())
}

/// The nominal model the observer, the controller and the hold law use: H0 = (1 - model_error) H.
pub fn nominal_model(scenario: &Scenario) -> Arm3 {
    true_model().scaled(scenario.nominal_scale)
}

/// The trajectory (32) on the paper's arm.
pub fn trajectory() -> PaperTrajectory {
    PaperTrajectory::new(Arm3Kinematics::from_params(&ArmParams::paper()))
}

/// t_k = k dt, computed the same way in every process.
#[inline]
pub fn cycle_time(seq: u64, dt: f64) -> f64 {
    seq as f64 * dt
}

/// x_0: the reference at t = 0 plus the scenario's initial errors.
pub fn initial_state(scenario: &Scenario) -> Result<JointState<3>, crate::kinematics::IkSolveError> {
    let reference = trajectory().joint_reference(0.0)?;
    Ok(JointState {
        position: reference.position + scenario.initial_position_error,
        velocity: reference.velocity + scenario.initial_velocity_error,
    })
}

/// The plant of the scenario, at x_0.
pub fn plant(scenario: &Scenario, initial: JointState<3>) -> Plant<Arm3, 3> {
    Plant::new(true_model(), nominal_model(scenario), scenario.uncertainty, initial)
}

/// The paper's band anchored at t = 0 with z_e(0): what `ppf_violations` counts against.
pub fn paper_band(scenario: &Scenario) -> Envelope<3> {
    Envelope::new(&scenario.apptmc.ppf, 0.0, &scenario.initial_position_error)
}

/// The hold law of the scenario.
pub fn hold_law(scenario: &Scenario) -> HoldLaw<Arm3, 3> {
    HoldLaw::new(scenario.hold, nominal_model(scenario))
}

/// Any of the four controllers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnyController {
    Apptmc(Apptmc<Arm3, 3>),
    Baseline(SlidingModeBaseline<Arm3>, Envelope<3>),
}

impl AnyController {
    pub fn new(scenario: &Scenario, kind: ControllerKind) -> Self {
        let model = nominal_model(scenario);
        match kind.baseline() {
            None => Self::Apptmc(Apptmc::new(scenario.apptmc, model)),
            Some(baseline) => {
                Self::Baseline(SlidingModeBaseline::new(baseline, scenario.baseline, model), paper_band(scenario))
            }
        }
    }

    pub fn step(&mut self, input: &ControlInput<3>) -> Result<ControlOutput<3>, ControlStepError> {
        match self {
            Self::Apptmc(law) => law.step(input),
            Self::Baseline(law, band) => law.step(input, band),
        }
    }

    /// Control resumes after a hold: the APPTMC re-arms its envelope; the baselines have nothing to re-arm.
    pub fn request_rearm(&mut self) {
        if let Self::Apptmc(law) = self {
            law.request_rearm();
        }
    }

    pub fn save(&self, out: &mut [f64]) -> usize {
        match self {
            Self::Apptmc(law) => law.save(out),
            Self::Baseline(..) => 0,
        }
    }

    pub fn restore(&mut self, values: &[f64]) -> Result<(), CheckpointRestoreError> {
        match self {
            Self::Apptmc(law) => law.restore(values),
            Self::Baseline(..) if values.is_empty() => Ok(()),
            Self::Baseline(..) => Err(CheckpointRestoreError::WrongLength { expected: 0, got: values.len() }),
        }
    }
}

/// Either observer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnyObserver {
    Usosmo(Usosmo<Arm3, 3>),
    Tosmo(Tosmo<Arm3, 3>),
}

impl AnyObserver {
    /// The scenario's observer of `kind`, started at x_0 with the scenario's initial observer errors.
    pub fn new(scenario: &Scenario, kind: ObserverKind, initial: &JointState<3>) -> Self {
        Self::with_initial_error(
            scenario,
            kind,
            initial,
            &scenario.observer_velocity_error,
            &scenario.observer_estimate,
        )
    }

    /// As `new` with explicit initial errors (the observer comparison).
    pub fn with_initial_error(
        scenario: &Scenario,
        kind: ObserverKind,
        initial: &JointState<3>,
        velocity_error: &Vector3<f64>,
        estimate: &Vector3<f64>,
    ) -> Self {
        let model = nominal_model(scenario);
        match kind {
            ObserverKind::Usosmo => {
                Self::Usosmo(Usosmo::new(scenario.usosmo, model, initial, velocity_error, estimate))
            }
            ObserverKind::Tosmo => Self::Tosmo(Tosmo::new(scenario.tosmo, model, initial, velocity_error, estimate)),
        }
    }
}

impl UncertaintyObserver<3> for AnyObserver {
    fn update(
        &mut self,
        previous: &JointState<3>,
        applied_torque: &SVector<f64, 3>,
        current: &JointState<3>,
        dt: f64,
    ) -> Result<SVector<f64, 3>, ObserverUpdateError> {
        match self {
            Self::Usosmo(o) => o.update(previous, applied_torque, current, dt),
            Self::Tosmo(o) => o.update(previous, applied_torque, current, dt),
        }
    }

    fn estimate(&self) -> SVector<f64, 3> {
        match self {
            Self::Usosmo(o) => o.estimate(),
            Self::Tosmo(o) => o.estimate(),
        }
    }

    fn save(&self, out: &mut [f64]) -> usize {
        match self {
            Self::Usosmo(o) => o.save(out),
            Self::Tosmo(o) => o.save(out),
        }
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), CheckpointRestoreError> {
        match self {
            Self::Usosmo(o) => o.restore(values),
            Self::Tosmo(o) => o.restore(values),
        }
    }
}
