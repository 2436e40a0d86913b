//! What a run is made of, as plain values for the arm's N: the models, the friction and disturbance, the laws and
//! their gains, the safety layer's limits, the timing and the metrics window ([`Laws`]), and the reference with
//! x_0 on it ([`Setup`]). The offline runner, the replay runner and the processes build every part of a run
//! from these; a reader of configuration files fills them in.

use nalgebra::SVector;

use crate::arm::ArmModel;
use crate::cycle::ControlStage;
use crate::laws::{AnyController, AnyObserver, ControllerKind, Gains, ObserverKind};
use crate::metrics::{ControlFigures, CycleRecord, FiguresAccumulator, MetricsWindow};
use crate::plant::{Plant, PlantUncertainty};
use crate::ppf::Envelope;
use crate::safety::{DriveWatchdog, Gate, HoldGains, HoldLaw, PolicyParams};
use crate::state::JointState;
use crate::trajectory::Reference;

/// The cycle count of a run until stopped: no run reaches it.
pub const UNTIL_STOPPED_CYCLES: u64 = u64::MAX;

/// Joint position and velocity limits (rad or m, rad/s or m/s); infinite where there is none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointRange<const N: usize> {
    pub lower: SVector<f64, N>,
    pub upper: SVector<f64, N>,
    pub velocity: SVector<f64, N>,
}

/// Everything of a run but its reference.
#[derive(Debug, Clone, PartialEq)]
pub struct Laws<const N: usize> {
    /// The arm as the plant integrates it (with its payload).
    pub true_model: ArmModel<N>,
    /// The model the observer, the controller and the hold law use.
    pub nominal_model: ArmModel<N>,
    /// Friction and disturbance of the true arm.
    pub uncertainty: PlantUncertainty<N>,
    pub controller: ControllerKind,
    pub observer: ObserverKind,
    pub gains: Gains,
    /// The observers' initial velocity error and estimate.
    pub observer_velocity_error: SVector<f64, N>,
    pub observer_estimate: SVector<f64, N>,
    pub hold: HoldGains<N>,
    /// The torque limits the gate and the drive watchdog enforce (N m).
    pub torque_limit: SVector<f64, N>,
    pub joint_limits: JointRange<N>,
    pub policy: PolicyParams,
    /// The paper's band anchored at t = 0 with z_e(0): what the baselines and `ppf_violations` measure against.
    pub band: Envelope<N>,
    /// s.
    pub dt: f64,
    /// Cycles of the run, or [`UNTIL_STOPPED_CYCLES`].
    pub cycles: u64,
    pub metrics: MetricsWindow,
}

impl<const N: usize> Laws<N> {
    /// The plant at x_0 (`initial`).
    pub fn plant(&self, initial: JointState<N>) -> Plant<ArmModel<N>, N> {
        Plant::new(self.true_model.clone(), self.nominal_model.clone(), self.uncertainty, initial)
    }

    pub fn hold_law(&self) -> HoldLaw<ArmModel<N>, N> {
        HoldLaw::new(self.hold, self.nominal_model.clone())
    }

    /// The supervisor's gate.
    pub fn gate(&self) -> Gate<ArmModel<N>, N> {
        let limits = &self.joint_limits;
        Gate::new(self.hold_law(), self.torque_limit, self.policy).with_joint_limits(
            limits.lower,
            limits.upper,
            limits.velocity,
        )
    }

    /// The plant's drive watchdog.
    pub fn drive_watchdog(&self) -> DriveWatchdog<ArmModel<N>, N> {
        DriveWatchdog::new(self.hold_law(), self.torque_limit, self.policy)
    }

    /// The controller of `kind` on the nominal model.
    pub fn controller(&self, kind: ControllerKind) -> AnyController<N> {
        AnyController::new(kind, &self.gains, self.nominal_model.clone(), self.band)
    }

    /// The observer of `kind` started at x_0 with the run's initial observer errors.
    pub fn observer(&self, kind: ObserverKind, initial: &JointState<N>) -> AnyObserver<N> {
        self.observer_with_initial_error(kind, initial, &self.observer_velocity_error, &self.observer_estimate)
    }

    /// As [`Laws::observer`] with explicit initial errors (the observer comparison).
    pub fn observer_with_initial_error(
        &self,
        kind: ObserverKind,
        initial: &JointState<N>,
        velocity_error: &SVector<f64, N>,
        estimate: &SVector<f64, N>,
    ) -> AnyObserver<N> {
        AnyObserver::new(kind, &self.gains, self.nominal_model.clone(), initial, velocity_error, estimate)
    }

    /// The run's controller on `trajectory`, starting from the observers' initial estimate.
    pub fn control_stage(&self, trajectory: Reference<N>) -> ControlStage<N> {
        ControlStage::new(self.controller(self.controller), trajectory, self.observer_estimate, self.dt)
    }

    /// A [`FiguresAccumulator`] on the true arm and the paper's band.
    pub fn figures_accumulator(&self) -> FiguresAccumulator<N> {
        FiguresAccumulator::new(self.true_model.clone(), self.band, self.metrics)
    }

    /// The figures of `records`, on the true arm and the paper's band.
    pub fn figures(&self, records: &[CycleRecord]) -> ControlFigures {
        crate::metrics::control_figures(records, &self.true_model, &self.band, &self.metrics)
    }

    /// A run until stopped.
    pub fn until_stopped(&self) -> bool {
        self.cycles == UNTIL_STOPPED_CYCLES
    }
}

/// A run ready to go: its [`Laws`], its reference z_d(t) and x_0 on it.
#[derive(Debug, Clone, PartialEq)]
pub struct Setup<const N: usize> {
    pub laws: Laws<N>,
    pub reference: Reference<N>,
    pub initial: JointState<N>,
}

impl<const N: usize> Setup<N> {
    /// The plant at x_0.
    pub fn plant(&self) -> Plant<ArmModel<N>, N> {
        self.laws.plant(self.initial)
    }

    /// The run's controller on its reference.
    pub fn control_stage(&self) -> ControlStage<N> {
        self.laws.control_stage(self.reference.clone())
    }

    /// The observer of `kind` at x_0.
    pub fn observer(&self, kind: ObserverKind) -> AnyObserver<N> {
        self.laws.observer(kind, &self.initial)
    }
}
