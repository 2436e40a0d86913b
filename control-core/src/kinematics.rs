//! Position kinematics of the paper's 3-DOF arm: forward map, Jacobian, its derivative and analytic inverse.
//!
//! Convention as in [`crate::model::arm3`] (docs/method.md, "The arm"): q1 yaws about the vertical z0,
//! q2 is link 2's elevation above the horizontal, q3 the elbow angle relative to link 2. The end effector sits at
//!
//! r = l2 cos q2 + l3 cos(q2 + q3),  X = r cos q1,  Y = r sin q1,  Z = l1 + l2 sin q2 + l3 sin(q2 + q3).
//!
//! The Jacobian's determinant has magnitude r l2 l3 abs(sin q3), so the arm is singular on the base axis
//! (r = 0) and with the elbow stretched or folded (q3 = 0 or pi). Every function here is allocation-free.

use nalgebra::{Matrix3, Vector3};

use crate::model::ArmParams;

/// Smallest horizontal distance from the base axis at which the base yaw q1 is still defined (m).
pub const BASE_AXIS_TOLERANCE: f64 = 1e-9;

/// Smallest |det J| / (l2 l3 (l2 + l3)) = |r sin q3| / (l2 + l3) at which the Jacobian is treated as invertible.
///
/// Near a stretched elbow, rounding alone puts q3 about 1e-8 rad off zero (acos is steep at 1), so the tolerance
/// sits well above that: below it, q' = J^-1 X' would exceed X' by a factor of about 1e6.
pub const JACOBIAN_SINGULARITY_TOLERANCE: f64 = 1e-6;

/// Slack on the reach limits that absorbs rounding when a target lies exactly on the workspace boundary (-).
const REACH_ROUNDING: f64 = 1e-12;

/// Joint reference (q_d, q_d', q_d'') = (position, velocity, acceleration) (rad, rad/s, rad/s^2).
pub type JointReference = (Vector3<f64>, Vector3<f64>, Vector3<f64>);

/// Error of [`Arm3Kinematics::inverse_kinematics`] and [`Arm3Kinematics::joint_reference`].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkSolveError {
    /// A target position, velocity or acceleration entry is NaN or infinite.
    #[error("the Cartesian target is not finite")]
    NonFiniteTarget,
    /// The target's distance from the shoulder lies outside the annulus [|l2 - l3|, l2 + l3] the arm can reach.
    #[error("target is {distance} m from the shoulder, outside the reach [{min_reach}, {max_reach}] m")]
    Unreachable { distance: f64, min_reach: f64, max_reach: f64 },
    /// The target lies on the base axis (r = 0), where the base yaw q1 is undefined.
    #[error("target is {radius} m from the base axis, where the base yaw is undefined")]
    SingularBaseAxis { radius: f64 },
    /// The Jacobian is singular at the solved joint position (elbow stretched or folded, or on the base axis).
    #[error("the Jacobian is singular at this joint position")]
    SingularJacobian,
}

/// Link lengths of the arm, which are all its position kinematics needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arm3Kinematics {
    /// Shoulder height l1 above the base (m).
    pub l1: f64,
    /// Upper-arm length l2 (m).
    pub l2: f64,
    /// Forearm length l3 (elbow to end effector) (m).
    pub l3: f64,
}

impl From<&ArmParams> for Arm3Kinematics {
    fn from(params: &ArmParams) -> Self {
        Self::from_params(params)
    }
}

impl Arm3Kinematics {
    /// Kinematics from explicit link lengths (m).
    pub fn new(l1: f64, l2: f64, l3: f64) -> Self {
        Self { l1, l2, l3 }
    }

    /// Kinematics from the arm's parameters (their `link_lengths`).
    pub fn from_params(params: &ArmParams) -> Self {
        let [l1, l2, l3] = params.link_lengths;
        Self { l1, l2, l3 }
    }

    /// End-effector position X(q) in the base frame (m), from joint angles q (rad).
    ///
    /// X = r cos q1, Y = r sin q1, Z = l1 + l2 sin q2 + l3 sin(q2 + q3), with r = l2 cos q2 + l3 cos(q2 + q3).
    pub fn forward_kinematics(&self, position: &Vector3<f64>) -> Vector3<f64> {
        let (s1, c1) = position[0].sin_cos();
        let (s2, c2) = position[1].sin_cos();
        let (s23, c23) = (position[1] + position[2]).sin_cos();
        let r = self.l2 * c2 + self.l3 * c23;
        Vector3::new(r * c1, r * s1, self.l1 + self.l2 * s2 + self.l3 * s23)
    }

    /// Jacobian J(q) = dX/dq, so that X' = J(q) q'.
    ///
    /// Symbols: r = l2 c2 + l3 c23 (horizontal reach), h = l2 s2 + l3 s23 (height above the shoulder).
    /// J = [[-r s1, -h c1, -l3 s23 c1], [r c1, -h s1, -l3 s23 s1], [0, r, l3 c23]].
    pub fn jacobian(&self, position: &Vector3<f64>) -> Matrix3<f64> {
        let (s1, c1) = position[0].sin_cos();
        let (s2, c2) = position[1].sin_cos();
        let (s23, c23) = (position[1] + position[2]).sin_cos();
        let r = self.l2 * c2 + self.l3 * c23;
        let h = self.l2 * s2 + self.l3 * s23;
        #[rustfmt::skip]
        let jacobian = Matrix3::new(
            -r * s1, -h * c1, -self.l3 * s23 * c1,
             r * c1, -h * s1, -self.l3 * s23 * s1,
             0.0,     r,       self.l3 * c23,
        );
        jacobian
    }

    /// Time derivative J'(q, q') of the Jacobian, so that X'' = J q'' + J' q'.
    ///
    /// Symbols as in [`Self::jacobian`], with r' = -h q2' - l3 s23 q3' and h' = r q2' + l3 c23 q3'.
    pub fn jacobian_dot(&self, position: &Vector3<f64>, velocity: &Vector3<f64>) -> Matrix3<f64> {
        let (s1, c1) = position[0].sin_cos();
        let (s2, c2) = position[1].sin_cos();
        let (s23, c23) = (position[1] + position[2]).sin_cos();
        let (dq1, dq2, dq3) = (velocity[0], velocity[1], velocity[2]);
        let dq23 = dq2 + dq3;
        let l3 = self.l3;
        let r = self.l2 * c2 + l3 * c23;
        let h = self.l2 * s2 + l3 * s23;
        let dr = -h * dq2 - l3 * s23 * dq3;
        let dh = r * dq2 + l3 * c23 * dq3;
        #[rustfmt::skip]
        let jacobian_dot = Matrix3::new(
            -dr * s1 - r * c1 * dq1, -dh * c1 + h * s1 * dq1, -l3 * c23 * dq23 * c1 + l3 * s23 * s1 * dq1,
             dr * c1 - r * s1 * dq1, -dh * s1 - h * c1 * dq1, -l3 * c23 * dq23 * s1 - l3 * s23 * c1 * dq1,
             0.0,                     dr,                     -l3 * s23 * dq23,
        );
        jacobian_dot
    }

    /// Analytic inverse kinematics, elbow-up branch (q3 <= 0), base facing the target (r > 0) (rad).
    ///
    /// Symbols: r = sqrt(X^2 + Y^2), z = Z - l1 (height above the shoulder), D = cos q3.
    /// q1 = atan2(Y, X), D = (r^2 + z^2 - l2^2 - l3^2) / (2 l2 l3), q3 = -acos D,
    /// q2 = atan2(z, r) - atan2(l3 sin q3, l2 + l3 cos q3).
    pub fn inverse_kinematics(&self, target: &Vector3<f64>) -> Result<Vector3<f64>, IkSolveError> {
        if !target.iter().all(|v| v.is_finite()) {
            return Err(IkSolveError::NonFiniteTarget);
        }
        let (x, y) = (target[0], target[1]);
        let z = target[2] - self.l1;
        let r = x.hypot(y);
        if r < BASE_AXIS_TOLERANCE {
            return Err(IkSolveError::SingularBaseAxis { radius: r });
        }
        let (l2, l3) = (self.l2, self.l3);
        let cos_elbow = (r * r + z * z - l2 * l2 - l3 * l3) / (2.0 * l2 * l3);
        if cos_elbow.is_nan() || cos_elbow.abs() > 1.0 + REACH_ROUNDING {
            return Err(IkSolveError::Unreachable {
                distance: r.hypot(z),
                min_reach: (l2 - l3).abs(),
                max_reach: l2 + l3,
            });
        }
        let q3 = -cos_elbow.clamp(-1.0, 1.0).acos();
        let (s3, c3) = q3.sin_cos();
        let q2 = z.atan2(r) - (l3 * s3).atan2(l2 + l3 * c3);
        Ok(Vector3::new(y.atan2(x), q2, q3))
    }

    /// Joint references from a Cartesian reference: q_d = IK(X), q_d' = J^-1 X', q_d'' = J^-1 (X'' - J' q_d').
    ///
    /// Symbols: X = `position`, X' = `velocity`, X'' = `acceleration` (m, m/s, m/s^2); returns (q_d, q_d', q_d'')
    /// (rad, rad/s, rad/s^2). Fails where the inverse kinematics fails or the Jacobian is singular.
    pub fn joint_reference(
        &self,
        position: &Vector3<f64>,
        velocity: &Vector3<f64>,
        acceleration: &Vector3<f64>,
    ) -> Result<JointReference, IkSolveError> {
        if !(velocity.iter().all(|v| v.is_finite()) && acceleration.iter().all(|v| v.is_finite())) {
            return Err(IkSolveError::NonFiniteTarget);
        }
        let q = self.inverse_kinematics(position)?;
        let jacobian = self.jacobian(&q);
        let scale = self.l2 * self.l3 * (self.l2 + self.l3);
        let determinant = jacobian.determinant();
        if determinant.is_nan() || determinant.abs() <= JACOBIAN_SINGULARITY_TOLERANCE * scale {
            return Err(IkSolveError::SingularJacobian);
        }
        let inverse = jacobian.try_inverse().ok_or(IkSolveError::SingularJacobian)?;
        let dq = inverse * velocity;
        let ddq = inverse * (acceleration - self.jacobian_dot(&q, &dq) * dq);
        Ok((q, dq, ddq))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kinematics() -> Arm3Kinematics {
        Arm3Kinematics::from(&ArmParams::paper())
    }

    /// Trajectory (32) and its first two time derivatives at time t (s).
    fn trajectory(t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let (s, c) = (0.5 * t).sin_cos();
        (
            Vector3::new(0.85 - 0.01 * t, 0.2 + 0.2 * s, 0.7 + 0.2 * c),
            Vector3::new(-0.01, 0.1 * c, -0.1 * s),
            Vector3::new(0.0, -0.05 * s, -0.05 * c),
        )
    }

    /// Trajectory (32) sampled every 10 ms over t in [0, 20] s.
    fn trajectory_times() -> impl Iterator<Item = f64> {
        (0..=2000).map(|k| f64::from(k) * 0.01)
    }

    const CONFIGURATIONS: [[f64; 3]; 6] = [
        [0.0, 0.0, 0.0],
        [0.2311, 1.1698, -1.1606],
        [0.3, -0.7, 1.2],
        [-2.1, 2.4, -0.35],
        [1.0, 0.5, -2.8],
        [3.0, -1.9, 0.05],
    ];

    #[test]
    fn forward_kinematics_at_known_poses() {
        let (l1, l2, l3) = (0.25, 0.7, 0.6);
        let half_pi = std::f64::consts::FRAC_PI_2;
        let check = |q: [f64; 3], expected: [f64; 3]| {
            let x = kinematics().forward_kinematics(&Vector3::from(q));
            assert!((x - Vector3::from(expected)).amax() < 1e-15, "fk({q:?}) = {x:?}, expected {expected:?}");
        };
        check([0.0, 0.0, 0.0], [l2 + l3, 0.0, l1]);
        check([half_pi, 0.0, 0.0], [0.0, l2 + l3, l1]);
        check([0.0, half_pi, -half_pi], [l3, 0.0, l1 + l2]);
        check([0.0, 0.0, half_pi], [l2, 0.0, l1 + l3]);
        check([std::f64::consts::PI, 0.0, 0.0], [-(l2 + l3), 0.0, l1]);
    }

    #[test]
    fn inverse_kinematics_gives_paper_initial_reference() {
        let (x0, _, _) = trajectory(0.0);
        assert!((x0 - Vector3::new(0.85, 0.2, 0.9)).amax() < 1e-15);
        let q = match kinematics().inverse_kinematics(&x0) {
            Ok(q) => q,
            Err(e) => panic!("q_d(0) must exist: {e}"),
        };
        let expected = Vector3::new(0.2311, 1.1698, -1.1606);
        assert!((q - expected).amax() < 1e-4, "q_d(0) = {q:?}");
        assert!(q[2] < 0.0, "elbow-up branch has q3 < 0");
    }

    #[test]
    fn inverse_kinematics_round_trips_along_trajectory() {
        let kinematics = kinematics();
        for t in trajectory_times() {
            let (x, _, _) = trajectory(t);
            let q = match kinematics.inverse_kinematics(&x) {
                Ok(q) => q,
                Err(e) => panic!("trajectory (32) is reachable, t = {t}: {e}"),
            };
            let error = (kinematics.forward_kinematics(&q) - x).amax();
            assert!(error < 1e-12, "round trip error {error} at t = {t}");
            assert!(q[2] < 0.0, "elbow-up branch at t = {t}");
        }
    }

    #[test]
    fn inverse_kinematics_recovers_elbow_up_configurations() {
        let kinematics = kinematics();
        for q in CONFIGURATIONS.iter().map(|q| Vector3::from(*q)).filter(|q| q[2] < 0.0) {
            let x = kinematics.forward_kinematics(&q);
            match kinematics.inverse_kinematics(&x) {
                Ok(solved) => {
                    let error = (kinematics.forward_kinematics(&solved) - x).amax();
                    assert!(error < 1e-12, "round trip error {error} from {q:?}");
                }
                Err(e) => panic!("fk({q:?}) must be reachable: {e}"),
            }
        }
    }

    #[test]
    fn inverse_kinematics_errors_name_the_cause() {
        let kinematics = kinematics();
        let check = |target: [f64; 3], expected: fn(&IkSolveError) -> bool| {
            let result = kinematics.inverse_kinematics(&Vector3::from(target));
            assert!(matches!(&result, Err(e) if expected(e)), "{target:?} gave {result:?}");
        };
        check([f64::NAN, 0.0, 0.5], |e| *e == IkSolveError::NonFiniteTarget);
        check([0.0, f64::INFINITY, 0.5], |e| *e == IkSolveError::NonFiniteTarget);
        check([3.0, 0.0, 0.25], |e| matches!(e, IkSolveError::Unreachable { distance, .. } if *distance == 3.0));
        check([0.05, 0.0, 0.25], |e| matches!(e, IkSolveError::Unreachable { min_reach, .. } if *min_reach > 0.09));
        check([0.0, 0.0, 1.0], |e| matches!(e, IkSolveError::SingularBaseAxis { .. }));
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let kinematics = kinematics();
        let step = 1e-6;
        for q in CONFIGURATIONS {
            let q = Vector3::from(q);
            let jacobian = kinematics.jacobian(&q);
            for joint_idx in 0..3 {
                let dq = Vector3::ith(joint_idx, step);
                let column = (kinematics.forward_kinematics(&(q + dq)) - kinematics.forward_kinematics(&(q - dq)))
                    / (2.0 * step);
                assert!((jacobian.column(joint_idx) - column).amax() < 1e-9, "column {joint_idx} at {q:?}");
            }
        }
    }

    #[test]
    fn jacobian_determinant_is_r_l2_l3_sin_q3() {
        let kinematics = kinematics();
        for q in CONFIGURATIONS {
            let q = Vector3::from(q);
            let r = kinematics.l2 * q[1].cos() + kinematics.l3 * (q[1] + q[2]).cos();
            let expected = r * kinematics.l2 * kinematics.l3 * q[2].sin();
            assert!((kinematics.jacobian(&q).determinant().abs() - expected.abs()).abs() < 1e-14);
        }
    }

    #[test]
    fn jacobian_dot_matches_finite_differences() {
        let kinematics = kinematics();
        let step = 1e-6;
        let velocities = [[0.0, 0.0, 0.0], [1.5, -2.0, 0.7], [-0.4, 0.9, 3.1]];
        for (q, dq) in CONFIGURATIONS.iter().zip(velocities.iter().cycle()) {
            let (q, dq) = (Vector3::from(*q), Vector3::from(*dq));
            let numeric =
                (kinematics.jacobian(&(q + dq * step)) - kinematics.jacobian(&(q - dq * step))) / (2.0 * step);
            let error = (kinematics.jacobian_dot(&q, &dq) - numeric).amax();
            assert!(error < 1e-8, "J' differs by {error} at {q:?}");
        }
    }

    #[test]
    fn joint_reference_satisfies_differential_kinematics() {
        let kinematics = kinematics();
        let step = 1e-5;
        for t in trajectory_times().step_by(50) {
            let (x, dx, ddx) = trajectory(t);
            let (q, dq, ddq) = match kinematics.joint_reference(&x, &dx, &ddx) {
                Ok(reference) => reference,
                Err(e) => panic!("joint reference at t = {t}: {e}"),
            };
            let jacobian = kinematics.jacobian(&q);
            assert!((jacobian * dq - dx).amax() < 1e-12, "J q' != X' at t = {t}");
            assert!((jacobian * ddq + kinematics.jacobian_dot(&q, &dq) * dq - ddx).amax() < 1e-12);
            // The joint velocity is also the time derivative of the inverse kinematics along the path.
            let ik = |time: f64| kinematics.inverse_kinematics(&trajectory(time).0).unwrap_or_default();
            let numeric = (ik(t + step) - ik(t - step)) / (2.0 * step);
            assert!((numeric - dq).amax() < 1e-8, "q_d' differs from d/dt IK at t = {t}");
            let numeric_acceleration = (ik(t + step) - q * 2.0 + ik(t - step)) / (step * step);
            assert!((numeric_acceleration - ddq).amax() < 1e-4, "q_d'' differs from d2/dt2 IK at t = {t}");
        }
    }

    #[test]
    fn joint_reference_rejects_singular_and_non_finite_inputs() {
        let kinematics = kinematics();
        let zero = Vector3::zeros();
        // Arm stretched horizontally: q3 = 0, so J is singular.
        let stretched = Vector3::new(kinematics.l2 + kinematics.l3, 0.0, kinematics.l1);
        assert_eq!(kinematics.joint_reference(&stretched, &zero, &zero), Err(IkSolveError::SingularJacobian));
        let (x, _, _) = trajectory(0.0);
        let bad = Vector3::new(0.0, f64::NAN, 0.0);
        assert_eq!(kinematics.joint_reference(&x, &bad, &zero), Err(IkSolveError::NonFiniteTarget));
        assert_eq!(kinematics.joint_reference(&x, &zero, &bad), Err(IkSolveError::NonFiniteTarget));
    }
}
