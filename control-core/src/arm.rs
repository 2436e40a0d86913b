//! The arm a scenario runs on, for any number of joints N: the paper's arm in closed form, or a serial chain
//! loaded from a URDF.
//!
//! The paper's arm keeps its closed-form model ([`Arm3`], [`Arm3Kinematics`]) so that its runs stay exactly what
//! they were; it exists only for N = 3 ([`ArmModel::paper`] refuses another N). A chain runs the generic
//! Newton-Euler and composite-rigid-body algorithms. Both are `Copy`, and every method here is allocation-free.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::kinematics::Arm3Kinematics;
use crate::model::arm3::Arm3;
use crate::model::{ArmParams, Dynamics, LinkInertial, SerialChain};

/// The model of an arm with N joints: dynamics (H, C, g) and the tip's position kinematics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmModel<const N: usize> {
    /// The paper's 3-DOF arm in closed form (N = 3 only).
    Paper(Arm3),
    /// A serial chain (from a URDF).
    Chain(SerialChain<N>),
}

/// An [`ArmModel::paper`] asked for with N != 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the paper's arm has 3 joints, not {n_joints}")]
pub struct PaperArmJointsError {
    pub n_joints: usize,
}

fn to3<const N: usize>(v: &SVector<f64, N>) -> Vector3<f64> {
    Vector3::new(v[0], v[1], v[2])
}

fn from3<const N: usize>(v: &Vector3<f64>) -> SVector<f64, N> {
    SVector::from_fn(|i, _| v[i])
}

fn matrix_from3<const N: usize>(m: &Matrix3<f64>) -> SMatrix<f64, N, N> {
    SMatrix::from_fn(|i, j| m[(i, j)])
}

impl<const N: usize> ArmModel<N> {
    /// The paper's arm with Table 2's parameters.
    pub fn paper() -> Result<Self, PaperArmJointsError> {
        if N == 3 {
            Ok(Self::Paper(Arm3::new(ArmParams::paper())))
        } else {
            Err(PaperArmJointsError { n_joints: N })
        }
    }

    /// The same arm with H, C and g multiplied by `factor` (the nominal model of Table 3: every mass and inertia
    /// scaled, which scales all three).
    pub fn scaled(&self, factor: f64) -> Self {
        match self {
            Self::Paper(arm) => Self::Paper(arm.scaled(factor)),
            Self::Chain(chain) => {
                let links =
                    chain.links().map(|l| LinkInertial { mass: l.mass * factor, inertia: l.inertia * factor, ..l });
                Self::Chain(
                    SerialChain::new(*chain.joints(), links, *chain.gravity()).with_tip_offset(*chain.tip_offset()),
                )
            }
        }
    }

    /// Position of the tip in the base frame (m).
    pub fn tip_position(&self, position: &SVector<f64, N>) -> Vector3<f64> {
        match self {
            Self::Paper(arm) => Arm3Kinematics::from_params(arm.params()).forward_kinematics(&to3(position)),
            Self::Chain(chain) => chain.tip_pose(position).translation.vector,
        }
    }

    /// The position rows of the tip's Jacobian (3 x N), so that the tip's velocity is J_p(q) q'.
    pub fn position_jacobian(&self, position: &SVector<f64, N>) -> SMatrix<f64, 3, N> {
        match self {
            Self::Paper(arm) => {
                let j = Arm3Kinematics::from_params(arm.params()).jacobian(&to3(position));
                SMatrix::from_fn(|r, c| j[(r, c)])
            }
            Self::Chain(chain) => chain.jacobian(position).fixed_rows::<3>(0).into_owned(),
        }
    }

    /// Manipulability of the tip's position task: sqrt(det(J_p J_p^T)) for N >= 3 (|det J| on the paper's arm),
    /// sqrt(det(J_p^T J_p)) for fewer joints (m^3, m^2 or m).
    pub fn manipulability(&self, position: &SVector<f64, N>) -> f64 {
        let j = self.position_jacobian(position);
        match self {
            Self::Paper(_) => Matrix3::from_fn(|r, c| j[(r, c)]).determinant().abs(),
            Self::Chain(_) if N >= 3 => (j * j.transpose()).determinant().max(0.0).sqrt(),
            Self::Chain(_) => (j.transpose() * j).cholesky().map_or(0.0, |c| c.l().diagonal().product()),
        }
    }
}

impl<const N: usize> Dynamics<N> for ArmModel<N> {
    fn mass_matrix(&self, position: &SVector<f64, N>) -> SMatrix<f64, N, N> {
        match self {
            Self::Paper(arm) => matrix_from3(&arm.mass_matrix(&to3(position))),
            Self::Chain(chain) => chain.mass_matrix(position),
        }
    }

    fn coriolis_matrix(&self, position: &SVector<f64, N>, velocity: &SVector<f64, N>) -> SMatrix<f64, N, N> {
        match self {
            Self::Paper(arm) => matrix_from3(&arm.coriolis_matrix(&to3(position), &to3(velocity))),
            Self::Chain(chain) => chain.coriolis_matrix(position, velocity),
        }
    }

    fn gravity_vector(&self, position: &SVector<f64, N>) -> SVector<f64, N> {
        match self {
            Self::Paper(arm) => from3(&arm.gravity_vector(&to3(position))),
            Self::Chain(chain) => chain.gravity_vector(position),
        }
    }

    fn bias_torque(&self, position: &SVector<f64, N>, velocity: &SVector<f64, N>) -> SVector<f64, N> {
        match self {
            Self::Paper(arm) => from3(&arm.bias_torque(&to3(position), &to3(velocity))),
            Self::Chain(chain) => chain.bias_vector(position, velocity),
        }
    }
}

impl<const N: usize> crate::reference::TipKinematics<N> for ArmModel<N> {
    fn tip_position(&self, q: &SVector<f64, N>) -> Vector3<f64> {
        ArmModel::tip_position(self, q)
    }

    fn position_jacobian(&self, q: &SVector<f64, N>) -> SMatrix<f64, 3, N> {
        ArmModel::position_jacobian(self, q)
    }
}
