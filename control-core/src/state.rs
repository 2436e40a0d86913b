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

    /// The state from position and velocity arrays, or NaN on every joint when there are none (a sample of
    /// another arm): every stage then treats it as a corrupt measurement.
    pub fn from_arrays(arrays: Option<([f64; N], [f64; N])>) -> Self {
        match arrays {
            Some((position, velocity)) => Self { position: position.into(), velocity: velocity.into() },
            None => Self { position: SVector::repeat(f64::NAN), velocity: SVector::repeat(f64::NAN) },
        }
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
