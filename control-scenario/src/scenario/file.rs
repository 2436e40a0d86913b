//! The scenario file as written: its sections as serde reads them (`deny_unknown_fields`), before validation.

use serde::{Deserialize, Serialize};

use super::check::invalid;
use super::{ControllerKind, FrictionModel, ObserverKind, ScenarioLoadError};
use crate::trajectory::TrajectorySection;

/// A per-joint key: one value for every joint, or a list with one value per joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PerJoint {
    All(f64),
    Each(Vec<f64>),
}

impl PerJoint {
    /// Every value times `factor`.
    pub fn scale(&mut self, factor: f64) {
        match self {
            Self::All(value) => *value *= factor,
            Self::Each(values) => values.iter_mut().for_each(|value| *value *= factor),
        }
    }

    /// The values for `n_joints` joints: a single value repeated, or the list if it has exactly that many.
    pub(super) fn values(&self, key: &str, n_joints: usize) -> Result<Vec<f64>, ScenarioLoadError> {
        match self {
            Self::All(value) => Ok(vec![*value; n_joints]),
            Self::Each(values) if values.len() == n_joints => Ok(values.clone()),
            Self::Each(values) => Err(invalid(
                key,
                format!("{values:?}"),
                &format!(
                    "has {} values, the arm has {n_joints} joints (give {n_joints} values, or one for all)",
                    values.len()
                ),
            )),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub preset: String,
    pub run: RunSection,
    pub arm: ArmSection,
    pub initial: InitialSection,
    pub uncertainty: UncertaintySection,
    pub ppf: PpfSection,
    pub surface: SurfaceSection,
    pub super_twisting: SuperTwistingSection,
    pub usosmo: UsosmoSection,
    pub tosmo: TosmoSection,
    pub observer_initial: ObserverInitialSection,
    pub baseline: BaselineSection,
    pub computed_torque: ComputedTorqueSection,
    pub limits: LimitsSection,
    pub hold: HoldSection,
    pub metrics: MetricsSection,
    pub policy: PolicySection,
    pub trajectory: TrajectorySection,
    /// Absent: every limit from its default (see [`MotionSection`]).
    #[serde(default, skip_serializing_if = "MotionSection::is_empty")]
    pub motion: MotionSection,
    /// `[[commands]]`: the commands of a scripted session, in the order of their cycles (docs/commands.md).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub commands: Vec<CommandEntry>,
}

/// One `[[commands]]` entry: the fields of a command script's line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandEntry {
    pub cycle: u64,
    pub id: u64,
    /// `move`, `move_tip` or `stop`.
    pub request: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub values: Vec<f64>,
}

/// `[motion]`: the limits of the motions commands make (moves, stops, the way onto a trajectory).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionSection {
    /// rad/s. Default: the joint's velocity limit where it has one, else [`super::DEFAULT_MOTION_VELOCITY`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_velocity: Option<PerJoint>,
    /// rad/s^2. Default: [`super::MOTION_ACCELERATION_PER_VELOCITY`] times max_velocity.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_acceleration: Option<PerJoint>,
    /// rad/s^3. Default: [`super::MOTION_JERK_PER_ACCELERATION`] times max_acceleration.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_jerk: Option<PerJoint>,
    /// The longest a motion may last (s). Default: [`super::DEFAULT_LONGEST_MOTION`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub longest: Option<f64>,
}

impl MotionSection {
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    pub duration: f64,
    pub dt: f64,
    pub controller: ControllerKind,
    pub observer: ObserverKind,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmSection {
    pub model_error: f64,
    /// The arm: a shipped name (`arm3`, `ur5`, `panda`) or a URDF file. Absent: the paper's arm in closed form.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub urdf: Option<String>,
    /// The chain's base and tip links (defaults: the shipped arm's, or the URDF's root and its one leaf).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip: Option<String>,
    /// The posture (rad or m per joint) inverse kinematics starts from and its null space pulls toward.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub posture: Option<PerJoint>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialSection {
    pub position_error: PerJoint,
    pub velocity_error: PerJoint,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UncertaintySection {
    /// `sign` (Table 3) or `stick` (stiction as a constraint). Absent: `sign` on the paper's arm, `stick` on a URDF.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction_model: Option<FrictionModel>,
    pub friction_coulomb: PerJoint,
    pub friction_viscous: PerJoint,
    /// The breakaway torque at rest (N m, `stick` only). Absent: Coulomb's level.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction_static: Option<PerJoint>,
    /// The Stribeck velocity (rad/s, `stick` only). Absent: [`super::DEFAULT_STRIBECK_VELOCITY`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stribeck_velocity: Option<PerJoint>,
    pub disturbance_amplitude: PerJoint,
    pub disturbance_frequency: f64,
    /// A mass the true arm carries and the nominal model does not know (kg, URDF arms only). Absent: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload_mass: Option<f64>,
    /// Where the payload's centre is, in the tip link's frame (m). Absent: the tip link's origin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub payload_offset: Option<[f64; 3]>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PpfSection {
    pub upper_initial: f64,
    pub lower_initial: f64,
    pub steady_state: f64,
    pub decay_rate: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfaceSection {
    pub beta: f64,
    pub h: f64,
    pub sigma0: f64,
    pub sigma1: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SuperTwistingSection {
    pub epsilon: f64,
    pub v10: f64,
    pub v20: f64,
    pub v30: f64,
    pub v40: f64,
    pub delta_omega: f64,
    pub rho_initial: f64,
    pub rho_max: f64,
    pub rearm_fill: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UsosmoSection {
    pub theta1: f64,
    pub theta2: f64,
    pub alpha: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TosmoSection {
    pub lipschitz: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserverInitialSection {
    pub velocity_error: PerJoint,
    pub estimate: PerJoint,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineSection {
    pub c: f64,
    pub beta: f64,
    pub gamma: f64,
    pub switching_gain: f64,
    pub error_floor: f64,
    pub use_estimate: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComputedTorqueSection {
    pub natural_frequency: f64,
    pub damping_ratio: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsSection {
    /// Default for an arm from a URDF: its effort limits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub torque: Option<PerJoint>,
    pub min_manipulability: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HoldSection {
    /// Default for an arm from a URDF: [`super::HOLD_BANDWIDTH`]^2 H_ii(posture) on the nominal model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stiffness: Option<PerJoint>,
    /// Default for an arm from a URDF: 2 [`super::HOLD_BANDWIDTH`] H_ii(posture) (critically damped).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damping: Option<PerJoint>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsSection {
    pub rmse_from: f64,
    pub chattering_from: f64,
    pub observer_threshold: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySection {
    pub latch_after_misses: u32,
    pub release_after_healthy: u32,
    pub safety_envelope: f64,
    pub restart_backoff_ms: u64,
    pub max_restarts: u32,
    pub restart_window_s: f64,
    pub repeat_last_on_miss: bool,
}
