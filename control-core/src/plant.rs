//! The true plant of Eq. (1): H p'' + C p' + g + Fr(p') = tau - tau_d, integrated with explicit Euler.

use nalgebra::SVector;

use crate::model::Dynamics;
use crate::observer::nominal_acceleration;
use crate::signal::sign;
use crate::state::JointState;

/// Friction and disturbance of Table 3: Fr_i = coulomb_i sign(p'_i) + viscous_i p'_i, tau_d,i = amplitude_i sin(frequency t).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantUncertainty<const N: usize> {
    pub friction_coulomb: SVector<f64, N>,
    pub friction_viscous: SVector<f64, N>,
    pub disturbance_amplitude: SVector<f64, N>,
    /// rad/s.
    pub disturbance_frequency: f64,
}

impl<const N: usize> PlantUncertainty<N> {
    /// No friction, no disturbance.
    pub fn none() -> Self {
        Self {
            friction_coulomb: SVector::zeros(),
            friction_viscous: SVector::zeros(),
            disturbance_amplitude: SVector::zeros(),
            disturbance_frequency: 0.0,
        }
    }

    /// Fr(p').
    pub fn friction(&self, velocity: &SVector<f64, N>) -> SVector<f64, N> {
        SVector::from_fn(|i, _| self.friction_coulomb[i] * sign(velocity[i]) + self.friction_viscous[i] * velocity[i])
    }

    /// tau_d(t).
    pub fn disturbance(&self, time: f64) -> SVector<f64, N> {
        self.disturbance_amplitude * (self.disturbance_frequency * time).sin()
    }
}

/// The plant step could not be taken.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PlantStepError {
    #[error("the applied torque is not finite")]
    NonFiniteTorque,
    #[error("the true inertia matrix is not positive definite at this state")]
    SingularInertia,
    #[error("the state became non-finite")]
    Diverged,
}

/// What one Euler step computed, besides the new state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantStep<const N: usize> {
    /// The true p'' over the step (rad/s^2).
    pub acceleration: SVector<f64, N>,
    /// The true lumped uncertainty of Eq. (2) over the step: Delta = J u + W - p'' (rad/s^2), for plots and
    /// observer metrics only (a real robot does not know it).
    pub uncertainty: SVector<f64, N>,
}

/// The simulated arm: the true model, the nominal model (for the truth of Delta), friction, disturbance and the state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plant<M, const N: usize> {
    pub truth: M,
    pub nominal: M,
    pub uncertainty: PlantUncertainty<N>,
    pub state: JointState<N>,
}

impl<M: Dynamics<N>, const N: usize> Plant<M, N> {
    pub fn new(truth: M, nominal: M, uncertainty: PlantUncertainty<N>, initial: JointState<N>) -> Self {
        Self { truth, nominal, uncertainty, state: initial }
    }

    /// Applies `torque` over [t_k, t_k + dt] (t_k = `time`, computed by the caller as k dt so that every process agrees): p'' = H^-1 (tau - tau_d - C p' - g - Fr), then explicit Euler.
    pub fn step(&mut self, torque: &SVector<f64, N>, time: f64, dt: f64) -> Result<PlantStep<N>, PlantStepError> {
        if !torque.iter().all(|v| v.is_finite()) {
            return Err(PlantStepError::NonFiniteTorque);
        }
        let JointState { position, velocity } = self.state;
        let inertia = self.truth.mass_matrix(&position);
        let bias = self.truth.bias_torque(&position, &velocity) + self.uncertainty.friction(&velocity);
        let drive = torque - self.uncertainty.disturbance(time) - bias;
        let acceleration = inertia.cholesky().ok_or(PlantStepError::SingularInertia)?.solve(&drive);
        let predicted = nominal_acceleration(&self.nominal, &position, &velocity, torque)
            .map_err(|_| PlantStepError::SingularInertia)?;
        let next = JointState { position: position + velocity * dt, velocity: velocity + acceleration * dt };
        if !next.is_finite() {
            return Err(PlantStepError::Diverged);
        }
        self.state = next;
        Ok(PlantStep { acceleration, uncertainty: predicted - acceleration })
    }
}
