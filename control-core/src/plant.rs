//! The true plant of Eq. (1): H p'' + C p' + g + Fr(p') = tau - tau_d, one step of `dt` at a time.
//!
//! Two friction models (docs/method.md, "Friction"). [`FrictionModel::Sign`] is Table 3's
//! `Fr = coulomb sign(p') + viscous p'` under explicit Euler, the paper's. [`FrictionModel::Stick`] is dry friction
//! with stiction as a physics engine solves it: the friction torque of each joint is bounded by its breakaway
//! torque at rest (the Stribeck curve down to Coulomb's level when it slides), and the step picks, within those
//! bounds, the torque of maximal dissipation, by semi-implicit Euler. A joint at rest stays exactly at rest
//! while the torque on it stays within the bound; nothing switches sign from step to step.

use nalgebra::{SMatrix, SVector};

use crate::model::Dynamics;
use crate::observer::nominal_acceleration;
use crate::signal::sign;
use crate::state::JointState;

/// How joint friction is modelled and integrated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize), serde(rename_all = "lowercase"))]
pub enum FrictionModel {
    /// Table 3: `coulomb sign(p') + viscous p'`, explicit Euler.
    Sign,
    /// Stiction, Stribeck and Coulomb friction as a bounded constraint, viscous friction implicit,
    /// semi-implicit Euler.
    Stick,
}

/// Friction and disturbance of the true arm (Table 3 for the paper's arm): tau_d,i = amplitude_i sin(frequency t).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantUncertainty<const N: usize> {
    pub friction_model: FrictionModel,
    /// Coulomb's level: the friction torque of a sliding joint (N m).
    pub friction_coulomb: SVector<f64, N>,
    /// N m s/rad.
    pub friction_viscous: SVector<f64, N>,
    /// The breakaway torque of a joint at rest, at or above Coulomb's level ([`FrictionModel::Stick`] only).
    pub friction_static: SVector<f64, N>,
    /// The Stribeck velocity: the bound falls from the static to Coulomb's level as exp(-(p'/v_s)^2) (rad/s).
    pub stribeck_velocity: SVector<f64, N>,
    pub disturbance_amplitude: SVector<f64, N>,
    /// rad/s.
    pub disturbance_frequency: f64,
}

impl<const N: usize> PlantUncertainty<N> {
    /// No friction, no disturbance.
    pub fn none() -> Self {
        Self {
            friction_model: FrictionModel::Sign,
            friction_coulomb: SVector::zeros(),
            friction_viscous: SVector::zeros(),
            friction_static: SVector::zeros(),
            stribeck_velocity: SVector::repeat(1.0),
            disturbance_amplitude: SVector::zeros(),
            disturbance_frequency: 0.0,
        }
    }

    /// Table 3's Fr(p').
    pub fn friction(&self, velocity: &SVector<f64, N>) -> SVector<f64, N> {
        SVector::from_fn(|i, _| self.friction_coulomb[i] * sign(velocity[i]) + self.friction_viscous[i] * velocity[i])
    }

    /// The bound on each joint's dry friction at `velocity`: the breakaway torque at rest, Coulomb's level when
    /// fast, the Stribeck curve between.
    pub fn dry_friction_bound(&self, velocity: &SVector<f64, N>) -> SVector<f64, N> {
        SVector::from_fn(|i, _| {
            let (coulomb, breakaway) = (self.friction_coulomb[i], self.friction_static[i]);
            if breakaway <= coulomb {
                return coulomb;
            }
            let ratio = velocity[i] / self.stribeck_velocity[i];
            coulomb + (breakaway - coulomb) * (-ratio * ratio).exp()
        })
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

/// What one step computed, besides the new state.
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

    /// Applies `torque` over [t_k, t_k + dt] (t_k = `time`, computed by the caller as k dt so that every process
    /// agrees), with the friction of [`PlantUncertainty::friction_model`].
    pub fn step(&mut self, torque: &SVector<f64, N>, time: f64, dt: f64) -> Result<PlantStep<N>, PlantStepError> {
        if !torque.iter().all(|v| v.is_finite()) {
            return Err(PlantStepError::NonFiniteTorque);
        }
        let JointState { position, velocity } = self.state;
        let inertia = self.truth.mass_matrix(&position);
        let bias = self.truth.bias_torque(&position, &velocity);
        let (next, acceleration) = match self.uncertainty.friction_model {
            FrictionModel::Sign => {
                // Table 3's plant, summed in this order so that its runs keep their digests.
                let drive = torque - self.uncertainty.disturbance(time) - (bias + self.uncertainty.friction(&velocity));
                let acceleration = inertia.cholesky().ok_or(PlantStepError::SingularInertia)?.solve(&drive);
                let next = JointState { position: position + velocity * dt, velocity: velocity + acceleration * dt };
                (next, acceleration)
            }
            FrictionModel::Stick => {
                let drive = torque - self.uncertainty.disturbance(time) - bias;
                let bound = self.uncertainty.dry_friction_bound(&velocity) * dt;
                let next_velocity = dry_friction_velocity(
                    &inertia,
                    &self.uncertainty.friction_viscous,
                    &(inertia * velocity + drive * dt),
                    &bound,
                    &velocity,
                    dt,
                )?;
                let next = JointState { position: position + next_velocity * dt, velocity: next_velocity };
                (next, (next_velocity - velocity) / dt)
            }
        };
        let predicted = nominal_acceleration(&self.nominal, &position, &velocity, torque)
            .map_err(|_| PlantStepError::SingularInertia)?;
        if !next.is_finite() {
            return Err(PlantStepError::Diverged);
        }
        self.state = next;
        Ok(PlantStep { acceleration, uncertainty: predicted - acceleration })
    }
}

/// Gauss-Seidel sweeps at most; the active set is settled in a few, the exact solve on it ends the search.
const MAX_SWEEPS: usize = 200;

/// The velocity after a step with dry friction: the minimiser of
/// `0.5 w^T (H + dt diag(viscous)) w - w^T momentum + sum_i bound_i |w_i|`, where `momentum` = H p' + dt (tau -
/// tau_d - C p' - g) and `bound` = dt times the dry friction bound. It is the maximal-dissipation friction
/// impulse within the bounds (each |f_i| <= bound_i, f_i opposing w_i when it moves; w_i = 0 exactly when the
/// bound holds the joint), found by Gauss-Seidel on the strictly convex problem until the set of joints at rest is
/// settled, then solved exactly on that set and checked against the optimality conditions. The set `previous`
/// (the velocity before the step) has, joints at rest and directions, is tried first: a step rarely changes it.
fn dry_friction_velocity<const N: usize>(
    inertia: &SMatrix<f64, N, N>,
    viscous: &SVector<f64, N>,
    momentum: &SVector<f64, N>,
    bound: &SVector<f64, N>,
    previous: &SVector<f64, N>,
    dt: f64,
) -> Result<SVector<f64, N>, PlantStepError> {
    let mut system = *inertia;
    for i in 0..N {
        system[(i, i)] += dt * viscous[i];
    }
    if let Some(exact) = solve_on_active_set(&system, momentum, bound, previous) {
        return Ok(exact);
    }
    let mut velocity = system.cholesky().ok_or(PlantStepError::SingularInertia)?.solve(momentum);
    for _ in 0..MAX_SWEEPS {
        let mut change = 0.0_f64;
        for i in 0..N {
            let coupled: f64 = (0..N).filter(|&j| j != i).map(|j| system[(i, j)] * velocity[j]).sum();
            let free = momentum[i] - coupled;
            let next = soft_threshold(free, bound[i]) / system[(i, i)];
            change = change.max((next - velocity[i]).abs());
            velocity[i] = next;
        }
        if let Some(exact) = solve_on_active_set(&system, momentum, bound, &velocity) {
            return Ok(exact);
        }
        if change == 0.0 {
            break;
        }
    }
    Ok(velocity)
}

/// `value` moved toward 0 by `bound`, 0 within it.
fn soft_threshold(value: f64, bound: f64) -> f64 {
    if value > bound {
        value - bound
    } else if value < -bound {
        value + bound
    } else {
        0.0
    }
}

/// The exact minimiser if `guess` has its joints at rest (0) and the directions of the others right: the linear
/// system on the moving joints with their friction at its bound, accepted only if every moving joint keeps its
/// direction and every joint at rest needs no more friction than its bound.
fn solve_on_active_set<const N: usize>(
    system: &SMatrix<f64, N, N>,
    momentum: &SVector<f64, N>,
    bound: &SVector<f64, N>,
    guess: &SVector<f64, N>,
) -> Option<SVector<f64, N>> {
    let mut reduced = SMatrix::<f64, N, N>::identity();
    let mut rhs = SVector::<f64, N>::zeros();
    for i in (0..N).filter(|&i| guess[i] != 0.0) {
        for j in (0..N).filter(|&j| guess[j] != 0.0) {
            reduced[(i, j)] = system[(i, j)];
        }
        rhs[i] = momentum[i] - bound[i] * guess[i].signum();
    }
    let exact = reduced.cholesky()?.solve(&rhs);
    let residual = momentum - system * exact;
    let consistent =
        (0..N).all(|i| if guess[i] == 0.0 { residual[i].abs() <= bound[i] } else { exact[i] * guess[i] > 0.0 });
    consistent.then_some(exact)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::arm3::{Arm3, ArmParams};

    fn paper_arm() -> Arm3 {
        Arm3::new(ArmParams::paper())
    }

    fn stick(coulomb: f64, breakaway: f64) -> PlantUncertainty<3> {
        PlantUncertainty {
            friction_model: FrictionModel::Stick,
            friction_coulomb: SVector::repeat(coulomb),
            friction_static: SVector::repeat(breakaway),
            stribeck_velocity: SVector::repeat(0.01),
            ..PlantUncertainty::none()
        }
    }

    /// The torque that holds the arm still at `position` (gravity), plus `extra`.
    fn holding_torque(position: SVector<f64, 3>, extra: SVector<f64, 3>) -> SVector<f64, 3> {
        let arm = paper_arm();
        arm.bias_torque(&position, &SVector::zeros()) + extra
    }

    #[test]
    fn a_joint_at_rest_under_less_than_its_breakaway_torque_stays_at_rest() {
        let position = SVector::from([0.3, -0.4, 0.9]);
        let arm = paper_arm();
        let mut plant = Plant::new(arm, arm, stick(1.0, 2.0), JointState { position, velocity: SVector::zeros() });
        // Net torques below the breakaway torque on every joint, of both signs.
        let torque = holding_torque(position, SVector::from([1.9, -1.5, 0.7]));
        for k in 0..5000 {
            plant.step(&torque, k as f64 * 1e-3, 1e-3).expect("steps");
            assert_eq!(plant.state.velocity, SVector::<f64, 3>::zeros(), "cycle {k}");
            assert_eq!(plant.state.position, position, "cycle {k}");
        }
    }

    #[test]
    fn above_the_breakaway_torque_the_joint_moves_and_slides_on_coulomb_friction() {
        let position = SVector::from([0.3, -0.4, 0.9]);
        let arm = paper_arm();
        let mut plant = Plant::new(arm, arm, stick(1.0, 2.0), JointState { position, velocity: SVector::zeros() });
        // 2.1 N m on joint 3 breaks it away; once it slides, only Coulomb's 1 N m holds it back.
        let torque = holding_torque(position, SVector::from([0.0, 0.0, 2.1]));
        plant.step(&torque, 0.0, 1e-3).expect("steps");
        assert!(plant.state.velocity[2] > 0.0, "joint 3 breaks away: {}", plant.state.velocity);
        for k in 1..200 {
            plant.step(&torque, k as f64 * 1e-3, 1e-3).expect("steps");
            assert!(plant.state.velocity[2] > 0.0, "joint 3 keeps sliding forward at cycle {k}");
        }
    }

    #[test]
    fn a_sliding_joint_comes_to_rest_and_stays_without_chattering() {
        let position = SVector::from([0.3, -0.4, 0.9]);
        let arm = paper_arm();
        let initial = JointState { position, velocity: SVector::from([0.0, 0.0, 0.5]) };
        let mut plant = Plant::new(arm, arm, stick(2.0, 2.0), initial);
        let mut sign_changes = 0;
        let mut previous = plant.state.velocity[2];
        for k in 0..3000 {
            // Gravity and the Coriolis terms compensated: only friction acts on the sliding joint.
            let torque = arm.bias_torque(&plant.state.position, &plant.state.velocity);
            plant.step(&torque, k as f64 * 1e-3, 1e-3).expect("steps");
            let now = plant.state.velocity[2];
            if now * previous < 0.0 {
                sign_changes += 1;
            }
            previous = now;
        }
        assert_eq!(sign_changes, 0, "the velocity never flips");
        assert_eq!(plant.state.velocity, SVector::<f64, 3>::zeros(), "at rest at the end");
    }

    #[test]
    fn the_active_set_solution_is_the_minimiser() {
        // Against a brute-force check: no coordinate move lowers the objective.
        let arm = paper_arm();
        let position = SVector::from([0.1, 0.7, -0.5]);
        let inertia = arm.mass_matrix(&position);
        let viscous = SVector::from([2.0, 2.0, 2.0]);
        let dt = 1e-3;
        for (momentum, bound) in [
            (SVector::from([0.05, -0.02, 0.001]), SVector::from([0.001, 0.001, 0.003])),
            (SVector::from([0.5, 0.2, -0.3]), SVector::from([0.0, 0.0, 0.0])),
            (SVector::from([0.001, 0.0, -0.0005]), SVector::from([0.01, 0.01, 0.01])),
        ] {
            // From rest and from a guess with every joint moving the wrong way: the same minimiser.
            let w =
                dry_friction_velocity(&inertia, &viscous, &momentum, &bound, &SVector::zeros(), dt).expect("solves");
            let other = dry_friction_velocity(&inertia, &viscous, &momentum, &bound, &-momentum, dt).expect("solves");
            assert!((w - other).amax() <= 1e-15, "{w} {other}");
            let system = inertia + SMatrix::from_diagonal(&(viscous * dt));
            let objective =
                |w: &SVector<f64, 3>| 0.5 * (w.transpose() * system * w)[0] - w.dot(&momentum) + bound.dot(&w.abs());
            let best = objective(&w);
            for i in 0..3 {
                for step in [1e-6, -1e-6, 1e-3, -1e-3] {
                    let mut moved = w;
                    moved[i] += step;
                    assert!(objective(&moved) >= best - 1e-15, "{momentum} {bound}: joint {i} by {step}");
                }
            }
        }
    }

    #[test]
    fn the_sign_model_is_table_3_under_explicit_euler() {
        let arm = paper_arm();
        let initial =
            JointState { position: SVector::from([0.2, 0.3, 0.4]), velocity: SVector::from([0.1, -0.2, 0.0]) };
        let uncertainty = PlantUncertainty {
            friction_coulomb: SVector::repeat(0.1),
            friction_viscous: SVector::repeat(2.0),
            ..PlantUncertainty::none()
        };
        let mut plant = Plant::new(arm, arm, uncertainty, initial);
        let torque = SVector::from([10.0, 20.0, 5.0]);
        let step = plant.step(&torque, 0.0, 1e-3).expect("steps");
        let drive = torque
            - uncertainty.disturbance(0.0)
            - (arm.bias_torque(&initial.position, &initial.velocity) + uncertainty.friction(&initial.velocity));
        let expected = arm.mass_matrix(&initial.position).cholesky().expect("SPD").solve(&drive);
        assert_eq!(step.acceleration, expected);
        assert_eq!(plant.state.position, initial.position + initial.velocity * 1e-3);
    }
}
