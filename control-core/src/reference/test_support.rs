//! Checks shared by the tests of this module: continuity, derivatives against finite differences, a test arm.

use nalgebra::{Rotation3, SMatrix, SVector, Unit, Vector3};

use super::ik::TipKinematics;
use crate::state::JointReference;
use crate::trajectory::CartesianReference;

/// A Cartesian reference as a 3-joint one, so that the same checks serve both.
pub fn as_joint(c: CartesianReference) -> JointReference<3> {
    JointReference { position: c.position, velocity: c.velocity, acceleration: c.acceleration }
}

/// q, q' and q'' agree just before and just after `time` to `tolerance` (relative to 1 + the value).
pub fn assert_c2_at<const N: usize>(f: &dyn Fn(f64) -> JointReference<N>, time: f64, tolerance: f64) {
    let epsilon = 1e-12 * (1.0 + time.abs());
    let (before, after) = (f(time - epsilon), f(time + epsilon));
    for (name, a, b) in [
        ("position", before.position, after.position),
        ("velocity", before.velocity, after.velocity),
        ("acceleration", before.acceleration, after.acceleration),
    ] {
        let gap = (a - b).norm();
        assert!(gap <= tolerance * (1.0 + a.norm()), "{name} jumps by {gap:e} at t = {time}: {a:?} -> {b:?}");
    }
}

/// Over [from, to]: q' is the central difference of q and q'' that of q', to 1e-6 relative. The tolerance on
/// q'' adds |q''(t + d) - q''(t - d)|, the central difference's own error where the jerk steps (a spline's
/// knots, a quintic's ends); jumps are [`assert_c2_at`]'s to find. Keep [from, to] off the points where a
/// table starts or stops holding.
pub fn assert_derivatives_consistent<const N: usize>(f: &dyn Fn(f64) -> JointReference<N>, from: f64, to: f64) {
    let delta = 1e-6;
    let samples = 1999;
    for k in 0..=samples {
        let time = from + (to - from) * k as f64 / samples as f64;
        let (minus, here, plus) = (f(time - delta), f(time), f(time + delta));
        let velocity = (plus.position - minus.position) / (2.0 * delta);
        let acceleration = (plus.velocity - minus.velocity) / (2.0 * delta);
        let tolerance_v = 1e-6 * (1.0 + here.velocity.norm());
        let tolerance_a = 1e-6 * (1.0 + here.acceleration.norm()) + (plus.acceleration - minus.acceleration).norm();
        assert!(
            (velocity - here.velocity).norm() < tolerance_v,
            "t = {time}: velocity {:?}, difference of position {velocity:?}",
            here.velocity
        );
        assert!(
            (acceleration - here.acceleration).norm() < tolerance_a,
            "t = {time}: acceleration {:?}, difference of velocity {acceleration:?}",
            here.acceleration
        );
    }
}

/// A spatial serial arm for the tests: joint i turns about `axes[i]` (in the frame after joints 0..i), then
/// link i is the offset `links[i]` in the frame after joint i. Tip = the end of the last link.
#[derive(Debug, Clone, Copy)]
pub struct TestArm<const N: usize> {
    pub axes: [Unit<Vector3<f64>>; N],
    pub links: [Vector3<f64>; N],
}

impl<const N: usize> TestArm<N> {
    /// Joint origins p_i, world axes z_i and the tip.
    fn frames(&self, q: &SVector<f64, N>) -> ([Vector3<f64>; N], [Vector3<f64>; N], Vector3<f64>) {
        let mut rotation = Rotation3::identity();
        let mut origin = Vector3::zeros();
        let mut origins = [Vector3::zeros(); N];
        let mut axes = [Vector3::zeros(); N];
        for joint_idx in 0..N {
            origins[joint_idx] = origin;
            axes[joint_idx] = rotation * self.axes[joint_idx].into_inner();
            rotation *= Rotation3::from_axis_angle(&self.axes[joint_idx], q[joint_idx]);
            origin += rotation * self.links[joint_idx];
        }
        (origins, axes, origin)
    }
}

impl<const N: usize> TipKinematics<N> for TestArm<N> {
    fn tip_position(&self, q: &SVector<f64, N>) -> Vector3<f64> {
        self.frames(q).2
    }

    /// Column i = z_i x (tip - p_i).
    fn position_jacobian(&self, q: &SVector<f64, N>) -> SMatrix<f64, 3, N> {
        let (origins, axes, tip) = self.frames(q);
        SMatrix::from_fn(|row, col| axes[col].cross(&(tip - origins[col]))[row])
    }
}

/// A 7-joint arm, yaw, then pitch, roll, pitch, roll, pitch, roll, links 0.3 m to 0.1 m (reach 1.2 m).
pub fn seven_link_arm() -> TestArm<7> {
    let (x, y, z) = (Vector3::x_axis(), Vector3::y_axis(), Vector3::z_axis());
    TestArm {
        axes: [z, y, x, y, x, y, x],
        links: [
            Vector3::new(0.0, 0.0, 0.3),
            Vector3::new(0.25, 0.0, 0.0),
            Vector3::new(0.2, 0.0, 0.0),
            Vector3::new(0.15, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
        ],
    }
}

/// A 3-joint arm: yaw, pitch, pitch (not redundant).
pub fn three_link_arm() -> TestArm<3> {
    TestArm {
        axes: [Vector3::z_axis(), Vector3::y_axis(), Vector3::y_axis()],
        links: [Vector3::new(0.0, 0.0, 0.4), Vector3::new(0.5, 0.0, 0.0), Vector3::new(0.45, 0.0, 0.0)],
    }
}

#[test]
fn test_arm_jacobian_matches_finite_differences() {
    let arm = seven_link_arm();
    let q = SVector::<f64, 7>::from_fn(|i, _| 0.3 + 0.17 * i as f64);
    let jacobian = arm.position_jacobian(&q);
    for joint_idx in 0..7 {
        let mut step = SVector::<f64, 7>::zeros();
        step[joint_idx] = 1e-6;
        let column = (arm.tip_position(&(q + step)) - arm.tip_position(&(q - step))) / 2e-6;
        assert!((column - jacobian.column(joint_idx)).norm() < 1e-8, "joint {joint_idx}");
    }
}
