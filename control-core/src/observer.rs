//! Lumped-uncertainty observers: the fixed-time USOSMO (10), (11) and the finite-time TOSMO baseline [39].
//!
//! Both estimate Delta of Eq. (2), z2' = J u + W - Delta, from the measured state and the torque actually applied.
//! One `update` advances the estimate from cycle k-1 to cycle k with explicit Euler: it needs x_(k-1), the torque
//! applied over [t_(k-1), t_k] and x_k, which is exactly what the plant reports at cycle k.

use nalgebra::{SMatrix, SVector};

use crate::model::Dynamics;
use crate::signal::{sign, signed_power};
use crate::state::JointState;

/// The nominal model could not be inverted at this state (J = H0^-1 does not exist).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ObserverUpdateError {
    #[error("the nominal inertia matrix is not positive definite at this state")]
    SingularInertia,
    #[error("the input state or torque is not finite")]
    NonFiniteInput,
}

/// A checkpoint could not be restored.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CheckpointRestoreError {
    #[error("checkpoint holds {got} values, {expected} expected")]
    WrongLength { expected: usize, got: usize },
    #[error("checkpoint value {index} is not finite")]
    NonFinite { index: usize },
    #[error("checkpoint value {index} = {value} is not a valid {what}")]
    BadCode { index: usize, value: f64, what: &'static str },
}

/// J u + W of Eq. (2): H0^-1 (u - C0 p' - g0), the acceleration the nominal model predicts.
pub fn nominal_acceleration<M: Dynamics<N>, const N: usize>(
    model: &M,
    position: &SVector<f64, N>,
    velocity: &SVector<f64, N>,
    torque: &SVector<f64, N>,
) -> Result<SVector<f64, N>, ObserverUpdateError> {
    let inertia: SMatrix<f64, N, N> = model.mass_matrix(position);
    let bias = model.bias_torque(position, velocity);
    let cholesky = inertia.cholesky().ok_or(ObserverUpdateError::SingularInertia)?;
    Ok(cholesky.solve(&(torque - bias)))
}

/// Constants of the USOSMO (10), (11).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UsosmoParams {
    pub theta1: f64,
    pub theta2: f64,
    pub alpha: f64,
}

/// Psi_1 = [x]^(1/2) + alpha [x]^(3/2) and Psi_2 = 1/2 [x]^0 + 2 alpha x + 3/2 alpha^2 [x]^2 of Eq. (11).
#[inline]
fn usosmo_injections(alpha: f64, z2_tilde: f64) -> (f64, f64) {
    let psi1 = signed_power(z2_tilde, 0.5) + alpha * signed_power(z2_tilde, 1.5);
    let psi2 = 0.5 * sign(z2_tilde) + 2.0 * alpha * z2_tilde + 1.5 * alpha * alpha * signed_power(z2_tilde, 2.0);
    (psi1, psi2)
}

/// The uniform second-order sliding mode observer of Eq. (10) with decision 13 of docs/method.md:
/// z2_hat' = J u + W - Delta_hat + theta1 Psi1(z2_tilde), Delta_hat' = -theta2 Psi2(z2_tilde), z2_tilde = z2 - z2_hat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Usosmo<M, const N: usize> {
    pub params: UsosmoParams,
    pub model: M,
    /// z2_hat: the estimated joint velocity.
    pub velocity_estimate: SVector<f64, N>,
    /// Delta_hat: the estimated lumped uncertainty.
    pub uncertainty_estimate: SVector<f64, N>,
    /// z2_tilde at the latest cycle.
    pub velocity_error: SVector<f64, N>,
}

impl<M: Dynamics<N>, const N: usize> Usosmo<M, N> {
    /// Starts at z2_hat(0) = p'(0) + `velocity_offset` and Delta_hat(0) = `initial_estimate` (decision 21 of docs/method.md).
    pub fn new(
        params: UsosmoParams,
        model: M,
        initial: &JointState<N>,
        velocity_offset: &SVector<f64, N>,
        initial_estimate: &SVector<f64, N>,
    ) -> Self {
        let velocity_estimate = initial.velocity + velocity_offset;
        Self {
            params,
            model,
            velocity_estimate,
            uncertainty_estimate: *initial_estimate,
            velocity_error: initial.velocity - velocity_estimate,
        }
    }
}

/// Constants of the TOSMO (docs/method.md, "The baselines"): Levant's gains k1 = 3 L^(1/3), k2 = 1.5 L^(1/2), k3 = 1.1 L.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TosmoParams {
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
}

impl TosmoParams {
    /// Levant's gains for a Lipschitz constant `lipschitz` (L).
    pub fn levant(lipschitz: f64) -> Self {
        Self { k1: 3.0 * lipschitz.cbrt(), k2: 1.5 * lipschitz.sqrt(), k3: 1.1 * lipschitz }
    }
}

/// The third-order sliding mode observer [39], x1_tilde = p - x1_hat:
/// x1_hat' = x2_hat + k1 [x1_tilde]^(2/3); x2_hat' = J u + W(p, x2_hat) + x3_hat + k2 [x1_tilde]^(1/3);
/// x3_hat' = k3 [x1_tilde]^0; Delta_hat = -x3_hat.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tosmo<M, const N: usize> {
    pub params: TosmoParams,
    pub model: M,
    pub position_estimate: SVector<f64, N>,
    pub velocity_estimate: SVector<f64, N>,
    /// x3_hat = -Delta_hat.
    pub third_state: SVector<f64, N>,
    /// x1_tilde at the latest cycle.
    pub position_error: SVector<f64, N>,
}

impl<M: Dynamics<N>, const N: usize> Tosmo<M, N> {
    /// Starts at x1_hat = p(0), x2_hat = p'(0) + `velocity_offset`, x3_hat = -`initial_estimate`.
    pub fn new(
        params: TosmoParams,
        model: M,
        initial: &JointState<N>,
        velocity_offset: &SVector<f64, N>,
        initial_estimate: &SVector<f64, N>,
    ) -> Self {
        Self {
            params,
            model,
            position_estimate: initial.position,
            velocity_estimate: initial.velocity + velocity_offset,
            third_state: -initial_estimate,
            position_error: SVector::zeros(),
        }
    }
}

/// The interface the processes and the offline runner use for any observer.
pub trait UncertaintyObserver<const N: usize> {
    /// Advances from cycle k-1 to k. `previous` is x_(k-1), `applied_torque` the torque applied over
    /// [t_(k-1), t_k], `current` is x_k. Returns Delta_hat_k.
    fn update(
        &mut self,
        previous: &JointState<N>,
        applied_torque: &SVector<f64, N>,
        current: &JointState<N>,
        dt: f64,
    ) -> Result<SVector<f64, N>, ObserverUpdateError>;

    /// The current Delta_hat.
    fn estimate(&self) -> SVector<f64, N>;

    /// Writes the full internal state into `out`; returns the number of values written.
    fn save(&self, out: &mut [f64]) -> usize;

    /// Restores the state written by `save`.
    fn restore(&mut self, values: &[f64]) -> Result<(), CheckpointRestoreError>;
}

fn check_inputs<const N: usize>(
    previous: &JointState<N>,
    applied_torque: &SVector<f64, N>,
    current: &JointState<N>,
) -> Result<(), ObserverUpdateError> {
    if previous.is_finite() && current.is_finite() && applied_torque.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ObserverUpdateError::NonFiniteInput)
    }
}

/// Copies `parts` one after another into `out` and returns the count written.
fn save_parts<const N: usize>(parts: &[&SVector<f64, N>], out: &mut [f64]) -> usize {
    let mut at = 0;
    for part in parts {
        out[at..at + N].copy_from_slice(part.as_slice());
        at += N;
    }
    at
}

/// Reads `parts.len()` vectors back from `values`, validating length and finiteness first.
fn restore_parts<const N: usize>(
    parts: &mut [&mut SVector<f64, N>],
    values: &[f64],
) -> Result<(), CheckpointRestoreError> {
    let expected = parts.len() * N;
    if values.len() != expected {
        return Err(CheckpointRestoreError::WrongLength { expected, got: values.len() });
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(CheckpointRestoreError::NonFinite { index });
    }
    for (part_idx, part) in parts.iter_mut().enumerate() {
        part.as_mut_slice().copy_from_slice(&values[part_idx * N..(part_idx + 1) * N]);
    }
    Ok(())
}

impl<M: Dynamics<N>, const N: usize> UncertaintyObserver<N> for Usosmo<M, N> {
    fn update(
        &mut self,
        previous: &JointState<N>,
        applied_torque: &SVector<f64, N>,
        current: &JointState<N>,
        dt: f64,
    ) -> Result<SVector<f64, N>, ObserverUpdateError> {
        check_inputs(previous, applied_torque, current)?;
        let predicted = nominal_acceleration(&self.model, &previous.position, &previous.velocity, applied_torque)?;
        let UsosmoParams { theta1, theta2, alpha } = self.params;
        for joint_idx in 0..N {
            let (psi1, psi2) = usosmo_injections(alpha, self.velocity_error[joint_idx]);
            self.velocity_estimate[joint_idx] +=
                dt * (predicted[joint_idx] - self.uncertainty_estimate[joint_idx] + theta1 * psi1);
            self.uncertainty_estimate[joint_idx] -= dt * theta2 * psi2;
        }
        self.velocity_error = current.velocity - self.velocity_estimate;
        Ok(self.uncertainty_estimate)
    }

    fn estimate(&self) -> SVector<f64, N> {
        self.uncertainty_estimate
    }

    fn save(&self, out: &mut [f64]) -> usize {
        save_parts(&[&self.velocity_estimate, &self.uncertainty_estimate, &self.velocity_error], out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), CheckpointRestoreError> {
        let (mut a, mut b, mut c) = (self.velocity_estimate, self.uncertainty_estimate, self.velocity_error);
        restore_parts(&mut [&mut a, &mut b, &mut c], values)?;
        (self.velocity_estimate, self.uncertainty_estimate, self.velocity_error) = (a, b, c);
        Ok(())
    }
}

impl<M: Dynamics<N>, const N: usize> UncertaintyObserver<N> for Tosmo<M, N> {
    fn update(
        &mut self,
        previous: &JointState<N>,
        applied_torque: &SVector<f64, N>,
        current: &JointState<N>,
        dt: f64,
    ) -> Result<SVector<f64, N>, ObserverUpdateError> {
        check_inputs(previous, applied_torque, current)?;
        // W(p, x2_hat): the nominal model evaluated at the estimated velocity.
        let predicted = nominal_acceleration(&self.model, &previous.position, &self.velocity_estimate, applied_torque)?;
        let TosmoParams { k1, k2, k3 } = self.params;
        for joint_idx in 0..N {
            let error = self.position_error[joint_idx];
            self.position_estimate[joint_idx] +=
                dt * (self.velocity_estimate[joint_idx] + k1 * signed_power(error, 2.0 / 3.0));
            self.velocity_estimate[joint_idx] +=
                dt * (predicted[joint_idx] + self.third_state[joint_idx] + k2 * signed_power(error, 1.0 / 3.0));
            self.third_state[joint_idx] += dt * k3 * sign(error);
        }
        self.position_error = current.position - self.position_estimate;
        Ok(-self.third_state)
    }

    fn estimate(&self) -> SVector<f64, N> {
        -self.third_state
    }

    fn save(&self, out: &mut [f64]) -> usize {
        save_parts(&[&self.position_estimate, &self.velocity_estimate, &self.third_state, &self.position_error], out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), CheckpointRestoreError> {
        let (mut a, mut b, mut c, mut d) =
            (self.position_estimate, self.velocity_estimate, self.third_state, self.position_error);
        restore_parts(&mut [&mut a, &mut b, &mut c, &mut d], values)?;
        (self.position_estimate, self.velocity_estimate, self.third_state, self.position_error) = (a, b, c, d);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix1, Vector1};

    /// A unit point mass: H = 1, C = 0, g = 0, so J u + W = u.
    #[derive(Debug, Clone, Copy, PartialEq)]
    struct PointMass;

    impl Dynamics<1> for PointMass {
        fn mass_matrix(&self, _: &Vector1<f64>) -> Matrix1<f64> {
            Matrix1::new(1.0)
        }
        fn coriolis_matrix(&self, _: &Vector1<f64>, _: &Vector1<f64>) -> Matrix1<f64> {
            Matrix1::new(0.0)
        }
        fn gravity_vector(&self, _: &Vector1<f64>) -> Vector1<f64> {
            Vector1::new(0.0)
        }
    }

    /// Runs an observer on p'' = u - Delta(t) with Delta = a sin(t) + b, returns the last time |error| > tol.
    fn convergence_time(observer: &mut dyn UncertaintyObserver<1>, offset_error: f64) -> f64 {
        let dt = 1e-3;
        let mut state = JointState { position: Vector1::new(0.0), velocity: Vector1::new(0.0) };
        let mut last_bad = 0.0;
        for k in 0..10_000 {
            let t = k as f64 * dt;
            let delta = 2.0 * t.sin() + offset_error;
            let torque = Vector1::new((0.5 * t).cos());
            let next = JointState {
                position: state.position + dt * state.velocity,
                velocity: state.velocity + dt * (torque - Vector1::new(delta)),
            };
            let estimate = observer.update(&state, &torque, &next, dt).expect("finite");
            let truth = 2.0 * (t + dt).sin() + offset_error;
            if (estimate[0] - truth).abs() > 0.1 {
                last_bad = t + dt;
            }
            state = next;
        }
        last_bad
    }

    #[test]
    fn usosmo_converges_in_a_time_that_barely_depends_on_the_initial_error() {
        let params = UsosmoParams { theta1: 10.0, theta2: 60.0, alpha: 2.0 * 30f64.sqrt() };
        let start = JointState { position: Vector1::new(0.0), velocity: Vector1::new(0.0) };
        let times: Vec<f64> = [1.0, 10.0, 100.0]
            .iter()
            .map(|&offset| {
                let mut observer = Usosmo::new(params, PointMass, &start, &Vector1::zeros(), &Vector1::zeros());
                convergence_time(&mut observer, offset)
            })
            .collect();
        assert!(times.iter().all(|&t| t < 2.0), "convergence times {times:?}");
        assert!(times[2] < times[0] + 1.0, "fixed time: {times:?}");
    }

    #[test]
    fn tosmo_converges_more_slowly_from_a_large_initial_error() {
        let start = JointState { position: Vector1::new(0.0), velocity: Vector1::new(0.0) };
        let times: Vec<f64> = [1.0, 10.0]
            .iter()
            .map(|&offset| {
                let mut observer =
                    Tosmo::new(TosmoParams::levant(10.0), PointMass, &start, &Vector1::zeros(), &Vector1::zeros());
                convergence_time(&mut observer, offset)
            })
            .collect();
        assert!(times[0] < 9.0, "TOSMO did not converge: {times:?}");
        assert!(times[1] > times[0], "finite time grows with the initial error: {times:?}");
    }

    #[test]
    fn checkpoint_round_trip_is_exact() {
        let params = UsosmoParams { theta1: 10.0, theta2: 60.0, alpha: 1.0 };
        let start = JointState { position: Vector1::new(0.1), velocity: Vector1::new(0.2) };
        let mut a = Usosmo::new(params, PointMass, &start, &Vector1::new(0.3), &Vector1::new(0.4));
        a.update(&start, &Vector1::new(1.0), &start, 1e-3).expect("finite");
        let mut buffer = [0.0; 16];
        let n = a.save(&mut buffer);
        let mut b = Usosmo::new(params, PointMass, &start, &Vector1::zeros(), &Vector1::zeros());
        b.restore(&buffer[..n]).expect("restores");
        assert_eq!(a, b);
        assert!(matches!(b.restore(&buffer[..n - 1]), Err(CheckpointRestoreError::WrongLength { .. })));
        buffer[1] = f64::NAN;
        assert!(matches!(b.restore(&buffer[..n]), Err(CheckpointRestoreError::NonFinite { index: 1 })));
    }
}
