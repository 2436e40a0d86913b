//! The laws a run can select, behind one enum each: the controller and the observer, their kinds and gains.
//!
//! Enums rather than trait objects: no allocation, and a process holds exactly one of each.

use nalgebra::SVector;

use crate::arm::ArmModel;
use crate::controller::{
    Apptmc, ApptmcParams, BaselineKind, BaselineParams, ComputedTorqueParams, ComputedTorquePd, ControlInput,
    ControlOutput, ControlStepError, SlidingModeBaseline,
};
use crate::observer::{
    CheckpointRestoreError, ObserverUpdateError, Tosmo, TosmoParams, UncertaintyObserver, Usosmo, UsosmoParams,
};
use crate::ppf::Envelope;
use crate::state::JointState;

/// Which control law runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize), serde(rename_all = "lowercase"))]
pub enum ControllerKind {
    Apptmc,
    Smc,
    Tsmc,
    Ftsmc,
    /// The computed-torque PD, a reference outside the paper.
    Ctpd,
}

impl ControllerKind {
    /// The paper's four.
    pub const ALL: [ControllerKind; 4] = [Self::Apptmc, Self::Smc, Self::Tsmc, Self::Ftsmc];
    /// The paper's four and the computed-torque PD.
    pub const WITH_REFERENCE: [ControllerKind; 5] = [Self::Apptmc, Self::Smc, Self::Tsmc, Self::Ftsmc, Self::Ctpd];

    pub fn name(self) -> &'static str {
        match self {
            Self::Apptmc => "apptmc",
            Self::Smc => "smc",
            Self::Tsmc => "tsmc",
            Self::Ftsmc => "ftsmc",
            Self::Ctpd => "ctpd",
        }
    }

    /// The baseline this names, if it is one.
    pub fn baseline(self) -> Option<BaselineKind> {
        match self {
            Self::Apptmc | Self::Ctpd => None,
            Self::Smc => Some(BaselineKind::Smc),
            Self::Tsmc => Some(BaselineKind::Tsmc),
            Self::Ftsmc => Some(BaselineKind::Ftsmc),
        }
    }
}

/// Which observer feeds the controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize), serde(rename_all = "lowercase"))]
pub enum ObserverKind {
    Usosmo,
    Tosmo,
}

impl ObserverKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Usosmo => "usosmo",
            Self::Tosmo => "tosmo",
        }
    }

    /// The other observer, run in the shadow for the comparison figures.
    pub fn other(self) -> Self {
        match self {
            Self::Usosmo => Self::Tosmo,
            Self::Tosmo => Self::Usosmo,
        }
    }
}

/// The constants of every law a run may select (the controllers' and the observers').
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    pub apptmc: ApptmcParams,
    pub baseline: BaselineParams,
    pub computed_torque: ComputedTorqueParams,
    pub usosmo: UsosmoParams,
    pub tosmo: TosmoParams,
}

/// t_k = k dt, computed the same way in every process.
#[inline]
pub fn cycle_time(seq: u64, dt: f64) -> f64 {
    seq as f64 * dt
}

/// Any of the five controllers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnyController<const N: usize> {
    Apptmc(Apptmc<ArmModel<N>, N>),
    Baseline(SlidingModeBaseline<ArmModel<N>>, Envelope<N>),
    ComputedTorque(ComputedTorquePd<ArmModel<N>>, Envelope<N>),
}

impl<const N: usize> AnyController<N> {
    /// The controller of `kind` on the nominal `model`, with `gains`; a baseline and the computed-torque PD
    /// report their error against `band` (the paper's band anchored at t = 0).
    pub fn new(kind: ControllerKind, gains: &Gains, model: ArmModel<N>, band: Envelope<N>) -> Self {
        if kind == ControllerKind::Ctpd {
            return Self::ComputedTorque(ComputedTorquePd::new(gains.computed_torque, model), band);
        }
        match kind.baseline() {
            None => Self::Apptmc(Apptmc::new(gains.apptmc, model)),
            Some(baseline) => Self::Baseline(SlidingModeBaseline::new(baseline, gains.baseline, model), band),
        }
    }

    pub fn step(&mut self, input: &ControlInput<N>) -> Result<ControlOutput<N>, ControlStepError> {
        match self {
            Self::Apptmc(law) => law.step(input),
            Self::Baseline(law, band) => law.step(input, band),
            Self::ComputedTorque(law, band) => law.step(input, band),
        }
    }

    /// Control resumes after a hold: the APPTMC re-arms its envelope; the others have nothing to re-arm.
    pub fn request_rearm(&mut self) {
        if let Self::Apptmc(law) = self {
            law.request_rearm();
        }
    }

    pub fn save(&self, out: &mut [f64]) -> usize {
        match self {
            Self::Apptmc(law) => law.save(out),
            Self::Baseline(..) | Self::ComputedTorque(..) => 0,
        }
    }

    pub fn restore(&mut self, values: &[f64]) -> Result<(), CheckpointRestoreError> {
        match self {
            Self::Apptmc(law) => law.restore(values),
            Self::Baseline(..) | Self::ComputedTorque(..) if values.is_empty() => Ok(()),
            Self::Baseline(..) | Self::ComputedTorque(..) => {
                Err(CheckpointRestoreError::WrongLength { expected: 0, got: values.len() })
            }
        }
    }
}

/// Either observer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AnyObserver<const N: usize> {
    Usosmo(Usosmo<ArmModel<N>, N>),
    Tosmo(Tosmo<ArmModel<N>, N>),
}

impl<const N: usize> AnyObserver<N> {
    /// The observer of `kind` on the nominal `model`, with `gains`, started at x_0 (`initial`) with the given
    /// initial velocity error and estimate.
    pub fn new(
        kind: ObserverKind,
        gains: &Gains,
        model: ArmModel<N>,
        initial: &JointState<N>,
        velocity_error: &SVector<f64, N>,
        estimate: &SVector<f64, N>,
    ) -> Self {
        match kind {
            ObserverKind::Usosmo => Self::Usosmo(Usosmo::new(gains.usosmo, model, initial, velocity_error, estimate)),
            ObserverKind::Tosmo => Self::Tosmo(Tosmo::new(gains.tosmo, model, initial, velocity_error, estimate)),
        }
    }
}

impl<const N: usize> UncertaintyObserver<N> for AnyObserver<N> {
    fn update(
        &mut self,
        previous: &JointState<N>,
        applied_torque: &SVector<f64, N>,
        current: &JointState<N>,
        dt: f64,
    ) -> Result<SVector<f64, N>, ObserverUpdateError> {
        match self {
            Self::Usosmo(o) => o.update(previous, applied_torque, current, dt),
            Self::Tosmo(o) => o.update(previous, applied_torque, current, dt),
        }
    }

    fn estimate(&self) -> SVector<f64, N> {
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
