//! The numbers behind `supervisor model`: an arm's dynamics and tip kinematics at one state, as plain vectors.
//!
//! [`ModelReport::compute`] dispatches once on the arm's number of joints to the fixed-size [`SerialChain`]
//! (1 to [`MAX_REPORT_DOF`] joints). Matrices are lists of rows. It runs at the command line, not in a cycle.

use nalgebra::{SMatrix, SVector};
use serde::Serialize;

use control_core::model::{Dynamics, SerialChain};

use crate::urdf::{ArmDescription, UrdfLoadError};

/// The largest number of joints [`ModelReport::compute`] handles.
pub const MAX_REPORT_DOF: usize = 7;

/// An arm's model at one state (q, q'). Units: SI (rad or m per joint; N m or N per joint).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelReport {
    /// The chain joints' names, base to tip.
    pub joints: Vec<String>,
    /// H(q), rows.
    pub mass_matrix: Vec<Vec<f64>>,
    /// g(q).
    pub gravity: Vec<f64>,
    /// C(q, q') q'.
    pub coriolis: Vec<f64>,
    /// Tip link origin in the base frame (m).
    pub tip_position: [f64; 3],
    /// Tip link orientation in the base frame, rows of the rotation matrix.
    pub tip_rotation: [[f64; 3]; 3],
    /// Geometric Jacobian of the tip (6 rows: linear velocity, then angular velocity, base-frame axes).
    pub jacobian: Vec<Vec<f64>>,
}

/// Error of [`ModelReport::compute`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelReportError {
    /// q or q' has the wrong number of values.
    #[error("{quantity} has {given} values, the arm has {expected} joints ({joints})")]
    WrongLength { quantity: &'static str, given: usize, expected: usize, joints: String },
    /// q or q' holds a NaN or an infinity.
    #[error("{quantity} holds a value that is not finite")]
    NonFinite { quantity: &'static str },
    /// The arm has no joints or more than [`MAX_REPORT_DOF`].
    #[error("the arm has {dof} joints; the model report handles 1 to {MAX_REPORT_DOF}")]
    UnsupportedDof { dof: usize },
    /// The arm could not be turned into a chain.
    #[error(transparent)]
    Load(#[from] UrdfLoadError),
}

impl ModelReport {
    /// The report of `arm` at position `position` (q) and velocity `velocity` (q'), one value per joint each.
    pub fn compute(arm: &ArmDescription, position: &[f64], velocity: &[f64]) -> Result<Self, ModelReportError> {
        for (quantity, values) in [("q", position), ("dq", velocity)] {
            if values.len() != arm.dof() {
                return Err(ModelReportError::WrongLength {
                    quantity,
                    given: values.len(),
                    expected: arm.dof(),
                    joints: arm.joint_names().join(", "),
                });
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(ModelReportError::NonFinite { quantity });
            }
        }
        match arm.dof() {
            1 => report::<1>(arm, position, velocity),
            2 => report::<2>(arm, position, velocity),
            3 => report::<3>(arm, position, velocity),
            4 => report::<4>(arm, position, velocity),
            5 => report::<5>(arm, position, velocity),
            6 => report::<6>(arm, position, velocity),
            7 => report::<7>(arm, position, velocity),
            dof => Err(ModelReportError::UnsupportedDof { dof }),
        }
    }
}

/// The report with the arm as a `SerialChain<N>`.
fn report<const N: usize>(
    arm: &ArmDescription,
    position: &[f64],
    velocity: &[f64],
) -> Result<ModelReport, ModelReportError> {
    let chain: SerialChain<N> = arm.chain()?;
    let q = SVector::<f64, N>::from_column_slice(position);
    let dq = SVector::<f64, N>::from_column_slice(velocity);
    let pose = chain.tip_pose(&q);
    let rotation = pose.rotation.to_rotation_matrix();
    let r = rotation.matrix();
    let t = pose.translation.vector;
    Ok(ModelReport {
        joints: arm.joint_names().to_vec(),
        mass_matrix: rows(&chain.mass_matrix(&q)),
        gravity: chain.gravity_vector(&q).iter().copied().collect(),
        coriolis: chain.coriolis_times_velocity(&q, &dq).iter().copied().collect(),
        tip_position: [t.x, t.y, t.z],
        tip_rotation: std::array::from_fn(|row| std::array::from_fn(|col| r[(row, col)])),
        jacobian: rows(&chain.jacobian(&q)),
    })
}

/// A matrix as a list of rows.
fn rows<const R: usize, const C: usize>(matrix: &SMatrix<f64, R, C>) -> Vec<Vec<f64>> {
    matrix.row_iter().map(|row| row.iter().copied().collect()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::urdf::shipped_arm;

    fn arm(name: &str) -> ArmDescription {
        match shipped_arm(name).map(|a| a.description()) {
            Some(Ok(arm)) => arm,
            other => panic!("{name} loads: {other:?}"),
        }
    }

    #[test]
    fn report_matches_the_chain() {
        let arm = arm("ur5");
        let q = [0.1, -0.5, 1.2, 0.3, -0.7, 2.0];
        let dq = [0.5, -0.2, 0.1, 0.9, -1.0, 0.3];
        let report = match ModelReport::compute(&arm, &q, &dq) {
            Ok(report) => report,
            Err(e) => panic!("{e}"),
        };
        let chain: SerialChain<6> = match arm.chain() {
            Ok(chain) => chain,
            Err(e) => panic!("{e}"),
        };
        let (q, dq) = (SVector::<f64, 6>::from(q), SVector::<f64, 6>::from(dq));
        assert_eq!(report.joints.len(), 6);
        assert_eq!(report.mass_matrix[1][4], chain.mass_matrix(&q)[(1, 4)]);
        assert_eq!(report.jacobian.len(), 6);
        assert_eq!(report.jacobian[4][2], chain.jacobian(&q)[(4, 2)]);
        assert!(
            (SVector::<f64, 6>::from_column_slice(&report.coriolis) - chain.coriolis_matrix(&q, &dq) * dq).amax()
                < 1e-12
        );
        let pose = chain.tip_pose(&q);
        assert_eq!(report.tip_position[2], pose.translation.vector.z);
        assert_eq!(report.tip_rotation[0][1], pose.rotation.to_rotation_matrix().matrix()[(0, 1)]);
    }

    #[test]
    fn wrong_lengths_name_given_and_expected() {
        let arm = arm("panda");
        let error = ModelReport::compute(&arm, &[0.0; 6], &[0.0; 7]).err().map(|e| e.to_string());
        let message = error.unwrap_or_default();
        assert!(message.starts_with("q has 6 values, the arm has 7 joints (panda_joint1, "), "{message}");
        let error = ModelReport::compute(&arm, &[0.0; 7], &[0.0; 8]).err().map(|e| e.to_string());
        assert!(error.unwrap_or_default().starts_with("dq has 8 values, the arm has 7 joints"));
        let error = ModelReport::compute(&arm, &[f64::NAN; 7], &[0.0; 7]).err();
        assert_eq!(error, Some(ModelReportError::NonFinite { quantity: "q" }));
    }
}
