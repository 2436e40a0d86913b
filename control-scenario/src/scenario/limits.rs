//! The safety sections: `[limits]` (torque, manipulability), `[hold]` (the hold law's gains), `[policy]`, and
//! `[motion]` (the limits of commanded motions).

use control_core::safety::PolicyParams;
use nalgebra::{DVector, SVector};

use super::check::{check, check_joints, invalid, non_negative, positive};
use super::{
    ArmChoice, HoldSection, JointLimits, LimitsSection, MotionLimits, MotionSection, PolicySection, ScenarioLoadError,
    DEFAULT_LONGEST_MOTION, DEFAULT_MOTION_VELOCITY, HOLD_BANDWIDTH, MOTION_ACCELERATION_PER_VELOCITY,
    MOTION_JERK_PER_ACCELERATION,
};

/// `limits.torque`: given, or an arm from a URDF's effort limits.
pub(super) fn torque_limit(
    l: &LimitsSection,
    arm: &ArmChoice,
    n_joints: usize,
) -> Result<DVector<f64>, ScenarioLoadError> {
    match (&l.torque, arm) {
        (Some(torque), _) => check_joints("limits.torque", torque, n_joints, positive, "must be positive"),
        (None, ArmChoice::Urdf(description)) => {
            let effort = DVector::from_iterator(n_joints, description.limits().iter().map(|l| l.effort));
            if let Some(joint_idx) = effort.iter().position(|e| !(e.is_finite() && *e > 0.0)) {
                return Err(invalid(
                    "limits.torque",
                    "(from the URDF's effort limits)",
                    &format!(
                        "joint `{}` has no positive effort limit in the URDF: give limits.torque",
                        description.joint_names()[joint_idx]
                    ),
                ));
            }
            Ok(effort)
        }
        (None, ArmChoice::Paper) => Err(invalid("limits.torque", "(missing)", "must be given")),
    }
}

/// `limits.min_manipulability` checked.
pub(super) fn min_manipulability(l: &LimitsSection) -> Result<f64, ScenarioLoadError> {
    check("limits.min_manipulability", l.min_manipulability, non_negative, "must not be negative")
}

/// The `[hold]` section: Kp and Kd, given or (an arm from a URDF) from its nominal inertia at `posture`.
pub(super) fn hold(
    h: &HoldSection,
    arm: &ArmChoice,
    posture: &DVector<f64>,
    nominal_scale: f64,
) -> Result<(DVector<f64>, DVector<f64>), ScenarioLoadError> {
    let n_joints = posture.len();
    let stiffness = match &h.stiffness {
        Some(k) => check_joints("hold.stiffness", k, n_joints, non_negative, "must not be negative")?,
        None => default_hold_gain(arm, posture, nominal_scale, HOLD_BANDWIDTH * HOLD_BANDWIDTH, "hold.stiffness")?,
    };
    let damping = match &h.damping {
        Some(k) => check_joints("hold.damping", k, n_joints, non_negative, "must not be negative")?,
        None => default_hold_gain(arm, posture, nominal_scale, 2.0 * HOLD_BANDWIDTH, "hold.damping")?,
    };
    Ok((stiffness, damping))
}

/// The `[policy]` section checked.
pub(super) fn policy(p: &PolicySection) -> Result<PolicyParams, ScenarioLoadError> {
    if p.latch_after_misses == 0 {
        return Err(invalid("policy.latch_after_misses", p.latch_after_misses, "must be at least 1"));
    }
    check("policy.safety_envelope", p.safety_envelope, positive, "must be positive")?;
    check("policy.restart_window_s", p.restart_window_s, positive, "must be positive")?;
    Ok(PolicyParams {
        latch_after_misses: p.latch_after_misses,
        release_after_healthy: p.release_after_healthy,
        safety_envelope: p.safety_envelope,
        repeat_last_on_miss: p.repeat_last_on_miss,
    })
}

/// A hold gain per joint from the arm's nominal inertia at `posture`: `factor` H0_ii(posture).
fn default_hold_gain(
    arm: &ArmChoice,
    posture: &DVector<f64>,
    nominal_scale: f64,
    factor: f64,
    key: &str,
) -> Result<DVector<f64>, ScenarioLoadError> {
    let ArmChoice::Urdf(description) = arm else {
        return Err(invalid(key, "(missing)", "must be given for the paper's arm"));
    };
    control_core::with_joints!(posture.len(), N => {
        use control_core::model::Dynamics;
        let chain = description.chain::<N>().map_err(|source| ScenarioLoadError::Urdf {
            urdf: description.base_link().to_owned(),
            source,
        })?;
        let inertia = chain.mass_matrix(&SVector::<f64, N>::from_column_slice(posture.as_slice()));
        Ok(DVector::from_iterator(N, inertia.diagonal().iter().map(|h| factor * nominal_scale * h)))
    })
}

/// The `[motion]` section: each limit given (positive; a velocity within the joint's own limit) or from its
/// default.
pub(super) fn motion(m: &MotionSection, joints: &JointLimits) -> Result<MotionLimits, ScenarioLoadError> {
    let n_joints = joints.velocity.len();
    let velocity = match &m.max_velocity {
        Some(v) => {
            let velocity = check_joints("motion.max_velocity", v, n_joints, positive, "must be positive")?;
            if let Some(j) = (0..n_joints).find(|&j| velocity[j] > joints.velocity[j]) {
                return Err(invalid(
                    &format!("motion.max_velocity[{j}]"),
                    velocity[j],
                    &format!("must not exceed the joint's velocity limit {}", joints.velocity[j]),
                ));
            }
            velocity
        }
        None => joints.velocity.map(|limit| if limit.is_finite() { limit } else { DEFAULT_MOTION_VELOCITY }),
    };
    let acceleration = match &m.max_acceleration {
        Some(a) => check_joints("motion.max_acceleration", a, n_joints, positive, "must be positive")?,
        None => &velocity * MOTION_ACCELERATION_PER_VELOCITY,
    };
    let jerk = match &m.max_jerk {
        Some(j) => check_joints("motion.max_jerk", j, n_joints, positive, "must be positive")?,
        None => &acceleration * MOTION_JERK_PER_ACCELERATION,
    };
    let longest = match m.longest {
        Some(s) => check("motion.longest", s, positive, "must be positive")?,
        None => DEFAULT_LONGEST_MOTION,
    };
    Ok(MotionLimits { velocity, acceleration, jerk, longest })
}
