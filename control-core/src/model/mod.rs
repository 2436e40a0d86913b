//! Rigid-body dynamics of serial arms: the closed form of the paper's arm and a generic chain with its tip
//! kinematics (`control-scenario` builds chains from URDF).

use nalgebra::{SMatrix, SVector};

/// Joint-space dynamics H(p) p'' + C(p, p') p' + g(p) of an n-joint arm (Eq. 1 without friction and disturbance).
pub trait Dynamics<const N: usize> {
    /// Inertia matrix H(p), symmetric positive definite.
    fn mass_matrix(&self, position: &SVector<f64, N>) -> SMatrix<f64, N, N>;
    /// Centripetal and Coriolis matrix C(p, p') (Christoffel form, so H' - 2C is skew-symmetric).
    fn coriolis_matrix(&self, position: &SVector<f64, N>, velocity: &SVector<f64, N>) -> SMatrix<f64, N, N>;
    /// Gravity torque vector g(p).
    fn gravity_vector(&self, position: &SVector<f64, N>) -> SVector<f64, N>;

    /// Bias torques C(p, p') p' + g(p): what every law and the plant need of C. A model with a cheaper way than
    /// forming C (one Newton-Euler pass) overrides it.
    fn bias_torque(&self, position: &SVector<f64, N>, velocity: &SVector<f64, N>) -> SVector<f64, N> {
        self.coriolis_matrix(position, velocity) * velocity + self.gravity_vector(position)
    }
}

pub mod arm3;
pub mod chain;

pub use arm3::{Arm3, ArmParams, ArmParamsValidateError};
pub use chain::{ChainJoint, JointKind, LinkInertial, SerialChain};

/// Standard gravitational acceleration used by the paper's arm (m/s^2).
pub const STANDARD_GRAVITY: f64 = 9.81;

/// Error of [`forward_dynamics`]: the joint accelerations could not be solved for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AccelerationSolveError {
    /// The Cholesky factorisation of H(p) failed, so H(p) is not symmetric positive definite at this position.
    #[error("the mass matrix is not positive definite at this position")]
    MassMatrixNotPositiveDefinite,
    /// The solved accelerations contain a NaN or an infinity.
    #[error("the solved joint accelerations are not finite")]
    NonFiniteAcceleration,
}

/// Joint torques of the rigid-body model, Eq. (1) without friction and disturbance: tau = H(p) p'' + C(p, p') p' + g(p).
///
/// Symbols: p = `position`, p' = `velocity`, p'' = `acceleration`. Units: rad, rad/s, rad/s^2, N m.
pub fn inverse_dynamics<const N: usize, D: Dynamics<N> + ?Sized>(
    model: &D,
    position: &SVector<f64, N>,
    velocity: &SVector<f64, N>,
    acceleration: &SVector<f64, N>,
) -> SVector<f64, N> {
    model.mass_matrix(position) * acceleration
        + model.coriolis_matrix(position, velocity) * velocity
        + model.gravity_vector(position)
}

/// Joint accelerations of the rigid-body model, Eq. (1) solved for p'': p'' = H(p)^-1 (tau - C(p, p') p' - g(p)).
///
/// `torque` is the net joint torque (the caller subtracts friction and disturbance first). The solve uses a Cholesky
/// factorisation of H(p) on the stack, so it does not allocate. Units: rad, rad/s, N m, rad/s^2.
pub fn forward_dynamics<const N: usize, D: Dynamics<N> + ?Sized>(
    model: &D,
    position: &SVector<f64, N>,
    velocity: &SVector<f64, N>,
    torque: &SVector<f64, N>,
) -> Result<SVector<f64, N>, AccelerationSolveError> {
    let mass_matrix = model.mass_matrix(position);
    let rhs = torque - model.coriolis_matrix(position, velocity) * velocity - model.gravity_vector(position);
    let cholesky = mass_matrix.cholesky().ok_or(AccelerationSolveError::MassMatrixNotPositiveDefinite)?;
    let acceleration = cholesky.solve(&rhs);
    if acceleration.iter().all(|a| a.is_finite()) {
        Ok(acceleration)
    } else {
        Err(AccelerationSolveError::NonFiniteAcceleration)
    }
}
