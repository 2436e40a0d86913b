//! Joint-space state and reference types shared by every law.

use nalgebra::SVector;

/// Measured joint state z = [p, p'] (rad, rad/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointState<const N: usize> {
    pub position: SVector<f64, N>,
    pub velocity: SVector<f64, N>,
}

impl<const N: usize> JointState<N> {
    pub fn zeros() -> Self {
        Self { position: SVector::zeros(), velocity: SVector::zeros() }
    }

    /// Whether every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.position.iter().chain(self.velocity.iter()).all(|v| v.is_finite())
    }
}

/// Desired joint trajectory z_d with its first two derivatives (rad, rad/s, rad/s^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointReference<const N: usize> {
    pub position: SVector<f64, N>,
    pub velocity: SVector<f64, N>,
    pub acceleration: SVector<f64, N>,
}
