//! Whether a scenario's reference can be tracked at all, checked over the whole run before anything runs: every
//! target within reach (inverse kinematics), the arm away from its singularities (manipulability |det J| above
//! the scenario's floor), and the torque the nominal model needs along the reference, H0(q_d) q_d'' +
//! C0(q_d, q_d') q_d' + g0(q_d), within the torque limits. Feedback needs torque on top of that, so a reference
//! that fails here cannot be tracked by any law; one that passes may still be too demanding for a given one.

use control_core::model::Dynamics;
use control_core::reference::motion::Motion;
use control_core::state::JointReference;
use nalgebra::SVector;

use crate::laws;
use crate::scenario::Scenario;

pub mod infeasible;

pub use infeasible::Infeasible;

/// The margins a feasible reference kept.
#[derive(Debug, Clone, PartialEq)]
pub struct Feasibility {
    /// The smallest manipulability along a tip path and when (s); infinite for a joint-space reference.
    pub min_manipulability: (f64, f64),
    /// The largest share of the torque limit the reference needs on each joint (|tau_j| / limit_j).
    pub torque_share: Vec<f64>,
}

/// Checks the reference at every cycle of the run (for a periodic reference, of its first period if the run is
/// longer: every later period repeats it; for one that ends, up to a second after its end, from which it holds its
/// last point).
pub fn check(scenario: &Scenario) -> Result<Feasibility, Infeasible> {
    control_core::with_joints!(scenario.n_joints, N => check_joints::<N>(scenario))
}

fn check_joints<const N: usize>(scenario: &Scenario) -> Result<Feasibility, Infeasible> {
    let trajectory = laws::trajectory::<N>(scenario).map_err(|e| match e {
        control_core::trajectory::ReferenceError::Ik(source) => Infeasible::Unreachable { time: 0.0, source },
        control_core::trajectory::ReferenceError::Build(source) => Infeasible::Unbuildable(source),
    })?;
    // A periodic reference repeats its first period; one that ends holds its last point after its end.
    let cycles = match (trajectory.period(), trajectory.end_time()) {
        (Some(period), _) => scenario.cycles.min((period / scenario.dt).ceil() as u64 + 1),
        (None, Some(end)) => scenario.cycles.min(((end + 1.0) / scenario.dt).ceil() as u64 + 1),
        (None, None) if scenario.until_stopped() => return Err(Infeasible::Endless),
        (None, None) => scenario.cycles,
    };
    let tip_path = trajectory.cartesian(0.0).is_some();
    let mut checks = SampleCheck::<N>::new(scenario);
    for seq in 0..cycles {
        let time = laws::cycle_time(seq, scenario.dt);
        let reference = trajectory.joint_reference(time).map_err(|source| Infeasible::Unreachable { time, source })?;
        checks.check(time, &reference, tip_path)?;
    }
    Ok(checks.feasibility)
}

/// Checks a commanded motion as the scenario's reference is checked, at every cycle of its table: joint
/// positions and velocities within the limits, and the nominal torque along it within the torque limits (a
/// motion is in joint space: its manipulability is not checked). The margins it kept.
pub fn check_motion<const N: usize>(scenario: &Scenario, motion: &Motion<N>) -> Result<Feasibility, Infeasible> {
    let mut checks = SampleCheck::<N>::new(scenario);
    for (i, reference) in motion.samples().iter().enumerate() {
        checks.check(laws::cycle_time(motion.start_seq() + i as u64, scenario.dt), reference, false)?;
    }
    Ok(checks.feasibility)
}

/// The checks of one reference sample, and the margins kept so far.
struct SampleCheck<const N: usize> {
    model: control_core::arm::ArmModel<N>,
    torque_limit: SVector<f64, N>,
    lower: SVector<f64, N>,
    upper: SVector<f64, N>,
    velocity_limit: SVector<f64, N>,
    floor: f64,
    feasibility: Feasibility,
}

impl<const N: usize> SampleCheck<N> {
    fn new(scenario: &Scenario) -> Self {
        SampleCheck {
            model: laws::nominal_model::<N>(scenario),
            torque_limit: laws::torque_limit::<N>(scenario),
            lower: laws::joints::<N>(&scenario.joint_limits.lower),
            upper: laws::joints::<N>(&scenario.joint_limits.upper),
            velocity_limit: laws::joints::<N>(&scenario.joint_limits.velocity),
            floor: scenario.min_manipulability,
            feasibility: Feasibility { min_manipulability: (f64::INFINITY, 0.0), torque_share: vec![0.0; N] },
        }
    }

    /// The reference at `time`; `tip_path`: it follows a tip path, whose Jacobian must stay away from singular
    /// (a joint-space reference need not).
    fn check(&mut self, time: f64, reference: &JointReference<N>, tip_path: bool) -> Result<(), Infeasible> {
        let (q, dq, ddq) = (reference.position, reference.velocity, reference.acceleration);
        let (model, margins) = (&self.model, &mut self.feasibility);
        if tip_path {
            let manipulability = model.manipulability(&q);
            if manipulability < margins.min_manipulability.0 {
                margins.min_manipulability = (manipulability, time);
            }
            if !(manipulability >= self.floor) {
                return Err(Infeasible::NearSingular { time, manipulability, floor: self.floor });
            }
        }
        let (lower, upper, velocity_limit) = (&self.lower, &self.upper, &self.velocity_limit);
        for joint_idx in 0..N {
            let value = q[joint_idx];
            if !(lower[joint_idx] <= value && value <= upper[joint_idx]) {
                return Err(Infeasible::Position {
                    time,
                    joint_idx,
                    value,
                    lower: lower[joint_idx],
                    upper: upper[joint_idx],
                });
            }
            let value = dq[joint_idx];
            if !(value.abs() <= velocity_limit[joint_idx]) {
                return Err(Infeasible::Velocity { time, joint_idx, value, limit: velocity_limit[joint_idx] });
            }
        }
        let torque = model.mass_matrix(&q) * ddq + model.bias_torque(&q, &dq);
        let limit = &self.torque_limit;
        for joint_idx in 0..N {
            let value = torque[joint_idx];
            if !(value.abs() <= limit[joint_idx]) {
                return Err(Infeasible::Torque { time, joint_idx, value, limit: limit[joint_idx] });
            }
            margins.torque_share[joint_idx] = f64::max(margins.torque_share[joint_idx], value.abs() / limit[joint_idx]);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_papers_run_is_feasible_with_margin() {
        let scenario = Scenario::preset("paper").expect("paper loads");
        let feasible = check(&scenario).expect("the paper's 20 s are feasible");
        assert!(feasible.min_manipulability.0 > 10.0 * scenario.min_manipulability, "{feasible:?}");
        assert!(feasible.torque_share.iter().all(|share| *share < 0.5), "{feasible:?}");
    }

    #[test]
    fn eq_32_run_past_its_base_axis_crossing_is_refused_there() {
        // Eq. (32) run long enough passes near the base axis (about t = 84.8 s), where joint 1 would have to spin:
        // the manipulability floor refuses it first, the torque limit a little later.
        let long = Scenario::preset("paper").expect("paper loads").with_duration(190.0).expect("190 s");
        match check(&long) {
            Err(Infeasible::NearSingular { time, manipulability, floor }) => {
                assert!((84.5..85.0).contains(&time), "refused at {time} s");
                assert!(manipulability < floor);
            }
            other => panic!("expected the singularity refusal, got {other:?}"),
        }
        let mut without_floor = long.clone();
        without_floor.min_manipulability = 0.0;
        match check(&without_floor) {
            Err(Infeasible::Torque { time, joint_idx: 0, value, limit }) => {
                assert!((84.5..85.0).contains(&time), "refused at {time} s");
                assert!(value.abs() > limit);
            }
            other => panic!("expected a torque refusal on joint 1, got {other:?}"),
        }
        let message = check(&without_floor).unwrap_err().to_string();
        assert!(message.contains("on joint 1 at t = 84.8"), "{message}");
    }

    #[test]
    fn a_floor_above_the_references_manipulability_is_refused() {
        let scenario = Scenario::from_toml_str("[limits]\nmin_manipulability = 0.3", None).expect("the floor loads");
        let error = check(&scenario).expect_err("the reference dips under 0.3");
        assert!(matches!(error, Infeasible::NearSingular { floor, .. } if floor == 0.3), "{error}");
    }
}
