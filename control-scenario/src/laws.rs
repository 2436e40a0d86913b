//! A validated [`Scenario`] assembled into control-core's parts for the arm's N: the models, the reference and
//! x_0, the plant, the laws, the gate and the drive watchdog, and the whole run as a [`Setup`].

use std::path::Path;
use std::sync::Arc;

use control_core::arm::ArmModel;
use control_core::cycle::ControlStage;
use control_core::kinematics::{Arm3Kinematics, IkSolveError};
use control_core::model::{ArmParams, LinkInertial};
use control_core::plant::{Plant, PlantUncertainty};
use control_core::ppf::Envelope;
use control_core::reference::{IkTableSettings, JointTrajectory, TrajectorySpec};
use control_core::safety::{DriveWatchdog, Gate, HoldGains, HoldLaw};
use control_core::setup::{JointRange, Laws, Setup};
use control_core::state::JointState;
use control_core::trajectory::{PaperTrajectory, Reference, ReferenceError};
use nalgebra::{DVector, SVector};

pub use control_core::laws::{cycle_time, AnyController, AnyObserver, ControllerKind, Gains, ObserverKind};

use crate::scenario::{ArmChoice, Payload, Scenario};
use crate::trajectory::TrajectorySection;

/// A per-joint scenario value as the arm's vector; the scenario has validated its length, and `N` is the
/// scenario's `n_joints` (see [`control_core::with_joints!`]).
pub fn joints<const N: usize>(values: &DVector<f64>) -> SVector<f64, N> {
    assert_eq!(values.len(), N, "a scenario's per-joint values have n_joints entries");
    SVector::from_column_slice(values.as_slice())
}

/// The arm's true model: the scenario's arm with its payload.
pub fn true_model<const N: usize>(scenario: &Scenario) -> ArmModel<N> {
    arm_model(scenario, scenario.uncertainty.payload.as_ref())
}

/// The nominal model the observer, the controller and the hold law use: H0 = (1 - model_error) H of the arm
/// without its payload.
pub fn nominal_model<const N: usize>(scenario: &Scenario) -> ArmModel<N> {
    arm_model(scenario, None).scaled(scenario.nominal_scale)
}

fn arm_model<const N: usize>(scenario: &Scenario, payload: Option<&Payload>) -> ArmModel<N> {
    assert_eq!(scenario.n_joints, N, "the program's N is the scenario's n_joints");
    match &scenario.arm {
        ArmChoice::Paper => ArmModel::paper().expect("a scenario on the paper's arm has 3 joints"),
        ArmChoice::Urdf(description) => {
            let chain = description.chain::<N>().expect("a validated scenario's chain has n_joints joints");
            ArmModel::Chain(match payload {
                Some(payload) => chain.with_tip_load(&LinkInertial::with_diagonal_inertia(
                    payload.mass,
                    payload.offset.into(),
                    payload.inertia_diagonal(),
                )),
                None => chain,
            })
        }
    }
}

/// The paper's trajectory (32) on the paper's arm.
pub fn paper_trajectory() -> PaperTrajectory {
    PaperTrajectory::new(Arm3Kinematics::from_params(&ArmParams::paper()))
}

/// Grid step of an inverse-kinematics table (s). The table is a C2 cubic spline through the solved samples, so
/// its position error is of order h^4 |q''''|: under 1e-9 rad on the shipped paths, at a fifth of the build
/// time of a 1 ms grid.
pub const IK_TABLE_STEP: f64 = 0.005;

/// The scenario's reference z_d(t). On the paper's arm a tip path is solved per cycle in closed form; on an arm
/// from a URDF it is tabulated here through the arm's inverse kinematics, from the scenario's posture.
pub fn trajectory<const N: usize>(scenario: &Scenario) -> Result<Reference<N>, ReferenceError> {
    assert_eq!(scenario.n_joints, N, "the program's N is the scenario's n_joints");
    let spec = scenario.trajectory.validate::<N>(Path::new(".")).expect("a validated scenario's trajectory");
    let analytic = match (&scenario.arm, &scenario.trajectory, &spec) {
        (ArmChoice::Paper, TrajectorySection::Paper {}, _) => return Ok(Reference::Paper(paper_trajectory())),
        (ArmChoice::Paper, _, TrajectorySpec::Cartesian(path)) => Some(path.clone()),
        _ => None,
    };
    if let Some(path) = analytic {
        return Ok(Reference::Analytic { path, kinematics: Arm3Kinematics::from_params(&ArmParams::paper()) });
    }
    let posture = joints::<N>(&scenario.posture);
    let table = JointTrajectory::new(
        spec,
        &true_model::<N>(scenario),
        &IkTableSettings { step: IK_TABLE_STEP, ..IkTableSettings::new(posture, posture) },
        scenario.duration,
    )?;
    Ok(Reference::Table(Arc::new(table)))
}

/// x_0: the reference at t = 0 plus the scenario's initial errors.
pub fn initial_state<const N: usize>(scenario: &Scenario) -> Result<JointState<N>, ReferenceError> {
    Ok(initial_state_on(scenario, &trajectory::<N>(scenario)?)?)
}

/// x_0 on an already built reference (building one may take tens of ms: see [`trajectory`]).
pub fn initial_state_on<const N: usize>(
    scenario: &Scenario,
    reference: &Reference<N>,
) -> Result<JointState<N>, IkSolveError> {
    let reference = reference.joint_reference(0.0)?;
    Ok(JointState {
        position: reference.position + joints::<N>(&scenario.initial_position_error),
        velocity: reference.velocity + joints::<N>(&scenario.initial_velocity_error),
    })
}

/// Friction and disturbance of the scenario.
pub fn uncertainty<const N: usize>(scenario: &Scenario) -> PlantUncertainty<N> {
    let u = &scenario.uncertainty;
    PlantUncertainty {
        friction_model: u.friction_model,
        friction_coulomb: joints(&u.friction_coulomb),
        friction_viscous: joints(&u.friction_viscous),
        friction_static: joints(&u.friction_static),
        stribeck_velocity: joints(&u.stribeck_velocity),
        disturbance_amplitude: joints(&u.disturbance_amplitude),
        disturbance_frequency: u.disturbance_frequency,
    }
}

/// The paper's band anchored at t = 0 with z_e(0): what `ppf_violations` counts against.
pub fn paper_band<const N: usize>(scenario: &Scenario) -> Envelope<N> {
    Envelope::new(&scenario.apptmc.ppf, 0.0, &joints(&scenario.initial_position_error))
}

/// The torque limits the gate and the drive watchdog enforce (N m).
pub fn torque_limit<const N: usize>(scenario: &Scenario) -> SVector<f64, N> {
    joints(&scenario.torque_limit)
}

/// The constants of every law of the scenario.
pub fn gains(scenario: &Scenario) -> Gains {
    Gains {
        apptmc: scenario.apptmc,
        baseline: scenario.baseline,
        computed_torque: scenario.computed_torque,
        usosmo: scenario.usosmo,
        tosmo: scenario.tosmo,
    }
}

/// Everything of the scenario's run but its reference, for the arm's N.
pub fn laws<const N: usize>(scenario: &Scenario) -> Laws<N> {
    let limits = &scenario.joint_limits;
    Laws {
        true_model: true_model(scenario),
        nominal_model: nominal_model(scenario),
        uncertainty: uncertainty(scenario),
        controller: scenario.controller,
        observer: scenario.observer,
        gains: gains(scenario),
        observer_velocity_error: joints(&scenario.observer_velocity_error),
        observer_estimate: joints(&scenario.observer_estimate),
        hold: HoldGains { stiffness: joints(&scenario.hold_stiffness), damping: joints(&scenario.hold_damping) },
        torque_limit: torque_limit(scenario),
        joint_limits: JointRange {
            lower: joints(&limits.lower),
            upper: joints(&limits.upper),
            velocity: joints(&limits.velocity),
        },
        policy: scenario.policy,
        band: paper_band(scenario),
        dt: scenario.dt,
        cycles: scenario.cycles,
        metrics: scenario.metrics,
    }
}

/// The scenario's run on an already built reference, with x_0 on it.
pub fn setup_on<const N: usize>(scenario: &Scenario, reference: Reference<N>) -> Result<Setup<N>, IkSolveError> {
    let initial = initial_state_on(scenario, &reference)?;
    Ok(Setup { laws: laws(scenario), reference, initial })
}

/// The plant of the scenario, at x_0.
pub fn plant<const N: usize>(scenario: &Scenario, initial: JointState<N>) -> Plant<ArmModel<N>, N> {
    laws(scenario).plant(initial)
}

/// The hold law of the scenario.
pub fn hold_law<const N: usize>(scenario: &Scenario) -> HoldLaw<ArmModel<N>, N> {
    laws(scenario).hold_law()
}

/// The supervisor's gate of the scenario.
pub fn gate<const N: usize>(scenario: &Scenario) -> Gate<ArmModel<N>, N> {
    laws(scenario).gate()
}

/// The plant's drive watchdog of the scenario.
pub fn drive_watchdog<const N: usize>(scenario: &Scenario) -> DriveWatchdog<ArmModel<N>, N> {
    laws(scenario).drive_watchdog()
}

/// The scenario's controller of `kind`.
pub fn controller<const N: usize>(scenario: &Scenario, kind: ControllerKind) -> AnyController<N> {
    laws(scenario).controller(kind)
}

/// The scenario's observer of `kind`, started at x_0 with the scenario's initial observer errors.
pub fn observer<const N: usize>(scenario: &Scenario, kind: ObserverKind, initial: &JointState<N>) -> AnyObserver<N> {
    laws(scenario).observer(kind, initial)
}

/// As [`observer`] with explicit initial errors (the observer comparison).
pub fn observer_with_initial_error<const N: usize>(
    scenario: &Scenario,
    kind: ObserverKind,
    initial: &JointState<N>,
    velocity_error: &SVector<f64, N>,
    estimate: &SVector<f64, N>,
) -> AnyObserver<N> {
    laws(scenario).observer_with_initial_error(kind, initial, velocity_error, estimate)
}

/// The scenario's controller stage, starting from the observer's initial estimate.
pub fn control_stage<const N: usize>(scenario: &Scenario) -> Result<ControlStage<N>, ReferenceError> {
    Ok(control_stage_on(scenario, trajectory(scenario)?))
}

/// As [`control_stage`], on a reference already built for the scenario.
pub fn control_stage_on<const N: usize>(scenario: &Scenario, trajectory: Reference<N>) -> ControlStage<N> {
    laws(scenario).control_stage(trajectory)
}

/// The arm of a scenario for code off the step path (reports, plots), which works on padded joint vectors
/// ([`control_core::Joints`]) and learns the joint count at run time.
pub struct ArmView {
    n_joints: usize,
    tip: Box<dyn Fn(&control_core::Joints) -> nalgebra::Vector3<f64> + Send + Sync>,
}

impl ArmView {
    /// The scenario's true arm.
    pub fn of(scenario: &Scenario) -> Self {
        control_core::with_joints!(scenario.n_joints, N => {
            let model = true_model::<N>(scenario);
            Self {
                n_joints: N,
                tip: Box::new(move |q: &control_core::Joints| model.tip_position(&control_core::unpad::<N>(q))),
            }
        })
    }

    pub fn n_joints(&self) -> usize {
        self.n_joints
    }

    /// The tip's position in the base frame at the joint position `q` (m).
    pub fn tip_position(&self, q: &control_core::Joints) -> nalgebra::Vector3<f64> {
        (self.tip)(q)
    }
}

impl std::fmt::Debug for ArmView {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArmView").field("n_joints", &self.n_joints).finish_non_exhaustive()
    }
}
