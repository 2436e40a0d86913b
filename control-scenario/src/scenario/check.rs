//! The checks every section's validation uses: a finite scalar passing a test, per-joint values.

use nalgebra::DVector;

use super::{PerJoint, ScenarioLoadError};

pub(super) fn invalid(key: &str, value: impl core::fmt::Display, reason: &str) -> ScenarioLoadError {
    ScenarioLoadError::Invalid { key: key.to_owned(), value: value.to_string(), reason: reason.to_owned() }
}

/// Checks a scalar: finite, and `test` holds.
pub(super) fn check(key: &str, value: f64, test: impl Fn(f64) -> bool, reason: &str) -> Result<f64, ScenarioLoadError> {
    if !value.is_finite() {
        return Err(invalid(key, value, "must be a finite number"));
    }
    if !test(value) {
        return Err(invalid(key, value, reason));
    }
    Ok(value)
}

/// Checks a per-joint key: `n_joints` values (or one for all), each finite and passing `test`.
pub(super) fn check_joints(
    key: &str,
    value: &PerJoint,
    n_joints: usize,
    test: impl Fn(f64) -> bool,
    reason: &str,
) -> Result<DVector<f64>, ScenarioLoadError> {
    let values = value.values(key, n_joints)?;
    for (joint_idx, v) in values.iter().enumerate() {
        check(&format!("{key}[{joint_idx}]"), *v, &test, reason)?;
    }
    Ok(DVector::from_vec(values))
}

pub(super) fn positive(v: f64) -> bool {
    v > 0.0
}

pub(super) fn non_negative(v: f64) -> bool {
    v >= 0.0
}

pub(super) fn any(_: f64) -> bool {
    true
}
