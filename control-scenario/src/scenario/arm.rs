//! The `[arm]` section: which arm, its joint count, its joint limits, the posture and the model error.

use nalgebra::DVector;

use super::check::{any, check, check_joints, invalid};
use super::{ArmChoice, ArmSection, JointLimits, ScenarioLoadError};
use crate::urdf::{shipped_arm, ArmDescription};

/// The arm of a scenario with what follows from it.
pub(super) struct ArmValues {
    pub arm: ArmChoice,
    pub n_joints: usize,
    pub joint_limits: JointLimits,
    pub posture: DVector<f64>,
}

/// The `[arm]` section checked: an arm of 1 to [`control_core::MAX_JOINTS`] joints, its limits (the URDF's, or
/// none for the paper's arm) and the posture (by default the middle of each joint's range).
pub(super) fn arm(section: &ArmSection) -> Result<ArmValues, ScenarioLoadError> {
    let arm = arm_choice(section)?;
    let n_joints = match &arm {
        ArmChoice::Paper => 3,
        ArmChoice::Urdf(description) => description.dof(),
    };
    if !(1..=control_core::MAX_JOINTS).contains(&n_joints) {
        return Err(invalid(
            "arm.urdf",
            section.urdf.as_deref().unwrap_or(""),
            &format!("its chain has {n_joints} joints; this build runs 1 to {} joints", control_core::MAX_JOINTS),
        ));
    }
    let joint_limits = match &arm {
        ArmChoice::Paper => JointLimits::unbounded(n_joints),
        ArmChoice::Urdf(description) => JointLimits {
            lower: DVector::from_iterator(n_joints, description.limits().iter().map(|l| l.position_lower)),
            upper: DVector::from_iterator(n_joints, description.limits().iter().map(|l| l.position_upper)),
            velocity: DVector::from_iterator(n_joints, description.limits().iter().map(|l| l.velocity)),
        },
    };
    let posture = match &section.posture {
        Some(posture) => check_joints("arm.posture", posture, n_joints, any, "")?,
        // The middle of each joint's range (0 where a joint has none).
        None => DVector::from_iterator(
            n_joints,
            joint_limits.lower.iter().zip(joint_limits.upper.iter()).map(|(lo, hi)| {
                if lo.is_finite() && hi.is_finite() {
                    0.5 * (lo + hi)
                } else {
                    0.0
                }
            }),
        ),
    };
    Ok(ArmValues { arm, n_joints, joint_limits, posture })
}

/// `arm.model_error`: the nominal model is (1 - model_error) times the true one.
pub(super) fn model_error(section: &ArmSection) -> Result<f64, ScenarioLoadError> {
    check("arm.model_error", section.model_error, |v| (0.0..1.0).contains(&v), "must be in [0, 1)")
}

/// The arm of the `[arm]` section: the paper's closed form, a shipped arm or a URDF file.
fn arm_choice(section: &ArmSection) -> Result<ArmChoice, ScenarioLoadError> {
    let Some(urdf) = &section.urdf else {
        for (key, value) in [("arm.base", &section.base), ("arm.tip", &section.tip)] {
            if let Some(value) = value {
                return Err(invalid(key, value, "needs arm.urdf (the paper's arm has no links to choose)"));
            }
        }
        return Ok(ArmChoice::Paper);
    };
    let (base, tip) = (section.base.as_deref(), section.tip.as_deref());
    let description = match shipped_arm(urdf) {
        Some(shipped) => ArmDescription::from_urdf_str(
            shipped.urdf,
            base.or(Some(shipped.base_link)),
            tip.or(Some(shipped.tip_link)),
        ),
        None => ArmDescription::from_urdf_file(urdf, base, tip),
    }
    .map_err(|source| ScenarioLoadError::Urdf { urdf: urdf.clone(), source })?;
    Ok(ArmChoice::Urdf(description))
}
