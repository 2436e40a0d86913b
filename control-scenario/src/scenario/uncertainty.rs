//! The `[uncertainty]` section: friction, disturbance and the payload of the true arm.

use nalgebra::DVector;

use super::check::{any, check, check_joints, invalid, non_negative, positive};
use super::{ArmChoice, FrictionModel, Payload, PerJoint, ScenarioLoadError, UncertaintySection, UncertaintyValues};

/// rad/s: where the Stribeck curve has fallen to 1/e of the way from the breakaway torque to Coulomb's level.
pub const DEFAULT_STRIBECK_VELOCITY: f64 = 0.01;

/// The `[uncertainty]` section checked: every value finite, friction not negative, the breakaway torque at or
/// above Coulomb's level, and the `stick` model's keys only with it.
pub(super) fn uncertainty(
    u: &UncertaintySection,
    arm: &ArmChoice,
    n_joints: usize,
) -> Result<UncertaintyValues, ScenarioLoadError> {
    let friction_model = u.friction_model.unwrap_or(match arm {
        ArmChoice::Paper => FrictionModel::Sign,
        ArmChoice::Urdf(_) => FrictionModel::Stick,
    });
    let non_negative_joints =
        |key: &str, value: &PerJoint| check_joints(key, value, n_joints, non_negative, "must not be negative");
    let friction_coulomb = non_negative_joints("uncertainty.friction_coulomb", &u.friction_coulomb)?;
    if friction_model == FrictionModel::Sign {
        for (key, value) in [
            ("uncertainty.friction_static", &u.friction_static),
            ("uncertainty.stribeck_velocity", &u.stribeck_velocity),
        ] {
            if value.is_some() {
                return Err(invalid(
                    key,
                    "(given)",
                    "needs uncertainty.friction_model = \"stick\" (the sign model has no stiction)",
                ));
            }
        }
    }
    let friction_static = match &u.friction_static {
        Some(value) => non_negative_joints("uncertainty.friction_static", value)?,
        None => friction_coulomb.clone(),
    };
    for (joint_idx, (breakaway, coulomb)) in friction_static.iter().zip(friction_coulomb.iter()).enumerate() {
        if breakaway < coulomb {
            return Err(invalid(
                &format!("uncertainty.friction_static[{joint_idx}]"),
                breakaway,
                &format!("must not be below uncertainty.friction_coulomb[{joint_idx}] = {coulomb} (the breakaway torque is at least Coulomb's level)"),
            ));
        }
    }
    let stribeck_velocity = match &u.stribeck_velocity {
        Some(value) => check_joints("uncertainty.stribeck_velocity", value, n_joints, positive, "must be positive")?,
        None => DVector::repeat(n_joints, DEFAULT_STRIBECK_VELOCITY),
    };
    Ok(UncertaintyValues {
        friction_model,
        friction_coulomb,
        friction_viscous: non_negative_joints("uncertainty.friction_viscous", &u.friction_viscous)?,
        friction_static,
        stribeck_velocity,
        disturbance_amplitude: check_joints(
            "uncertainty.disturbance_amplitude",
            &u.disturbance_amplitude,
            n_joints,
            any,
            "",
        )?,
        disturbance_frequency: check(
            "uncertainty.disturbance_frequency",
            u.disturbance_frequency,
            non_negative,
            "must not be negative",
        )?,
        payload: payload(u, arm)?,
    })
}

fn payload(u: &UncertaintySection, arm: &ArmChoice) -> Result<Option<Payload>, ScenarioLoadError> {
    let Some(mass) = u.payload_mass else {
        if u.payload_offset.is_some() {
            return Err(invalid("uncertainty.payload_offset", "(given)", "needs uncertainty.payload_mass"));
        }
        return Ok(None);
    };
    if matches!(arm, ArmChoice::Paper) {
        return Err(invalid("uncertainty.payload_mass", mass, "needs an arm from a URDF (arm.urdf)"));
    }
    let mass = check("uncertainty.payload_mass", mass, positive, "must be positive (leave it out for none)")?;
    let offset = u.payload_offset.unwrap_or([0.0; 3]);
    for (axis, value) in offset.iter().enumerate() {
        check(&format!("uncertainty.payload_offset[{axis}]"), *value, any, "")?;
    }
    Ok(Some(Payload { mass, offset }))
}
