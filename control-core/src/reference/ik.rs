//! Damped-least-squares inverse kinematics of the tip position for any serial arm, and joint tables of a
//! Cartesian path solved with it.
//!
//! A Cartesian path becomes a joint reference before the run: the path is sampled on a grid, the IK is solved
//! at each sample (warm-started from the previous one) and a C2 spline is fitted through the solutions
//! ([`ik_table`]). The per-cycle cost is then a spline evaluation, not an iterative solve, and a point the arm
//! cannot reach fails at start-up, naming its time, instead of during the run.

use nalgebra::{SMatrix, SVector, Vector3};

use super::spline::{JointSpline, SplineBuildError, SplineEnds};
use crate::kinematics::Arm3Kinematics;
use crate::trajectory::CartesianReference;

/// The position kinematics of an arm's tip, which is all the IK needs.
pub trait TipKinematics<const N: usize> {
    /// Tip position in the base frame (m).
    fn tip_position(&self, q: &SVector<f64, N>) -> Vector3<f64>;
    /// Position rows of the geometric Jacobian, 3 x N.
    fn position_jacobian(&self, q: &SVector<f64, N>) -> SMatrix<f64, 3, N>;
}

impl TipKinematics<3> for Arm3Kinematics {
    fn tip_position(&self, q: &Vector3<f64>) -> Vector3<f64> {
        self.forward_kinematics(q)
    }

    fn position_jacobian(&self, q: &Vector3<f64>) -> SMatrix<f64, 3, 3> {
        self.jacobian(q)
    }
}

/// Settings of the damped-least-squares solver ([`solve_tip_position`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkSettings {
    /// Damping lambda (m): keeps the step bounded near singular configurations.
    pub damping: f64,
    /// Gain k of the posture term in the null space (per iteration, 0 < k <= 1).
    pub posture_gain: f64,
    /// Converged when the tip error is below this (m) ...
    pub position_tolerance: f64,
    /// ... and the posture step is below this (rad), so the solution does not depend on the warm start.
    pub posture_tolerance: f64,
    /// Iterations before giving up.
    pub max_iterations: usize,
    /// Largest joint step of one iteration (rad, Euclidean norm).
    pub max_step: f64,
}

impl Default for IkSettings {
    fn default() -> Self {
        Self {
            damping: 1e-3,
            posture_gain: 0.5,
            position_tolerance: 1e-10,
            posture_tolerance: 1e-12,
            max_iterations: 500,
            max_step: 0.25,
        }
    }
}

/// The IK found no joint position within tolerance.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TipIkError {
    #[error("IK did not converge in {iterations} iterations: residual {residual:.1e} m")]
    NotConverged { iterations: usize, residual: f64 },
    #[error("IK produced a non-finite joint position")]
    NotFinite,
}

/// Damped least squares with a posture term in the null space, iterated from `q_start`:
/// e = x_target - x(q), dq = J^T (J J^T + lambda^2 I)^-1 e + (I - J^+ J) k (q_rest - q), J^+ = J^T (J J^T)^-1,
/// until |e| < `position_tolerance` and the posture step is below `posture_tolerance`. For a redundant arm
/// (N > 3) the fixed point is the solution nearest `q_rest` along the self-motion, the same whatever the warm
/// start; for N = 3 the null space is empty. Allocates nothing.
pub fn solve_tip_position<const N: usize, K: TipKinematics<N>>(
    arm: &K,
    target: &Vector3<f64>,
    q_start: &SVector<f64, N>,
    q_rest: &SVector<f64, N>,
    settings: &IkSettings,
) -> Result<SVector<f64, N>, TipIkError> {
    let mut q = *q_start;
    let mut residual = f64::INFINITY;
    let damping_squared = settings.damping * settings.damping;
    for _ in 0..settings.max_iterations {
        let error = target - arm.tip_position(&q);
        residual = error.norm();
        if !residual.is_finite() {
            return Err(TipIkError::NotFinite);
        }
        let jacobian = arm.position_jacobian(&q);
        let jacobian_t = jacobian.transpose();
        let gram = jacobian * jacobian_t;
        let damped = (gram + SMatrix::<f64, 3, 3>::identity() * damping_squared).try_inverse();
        let Some(damped) = damped else { return Err(TipIkError::NotFinite) };
        let task_step = jacobian_t * (damped * error);
        let posture_step = match gram.try_inverse() {
            Some(gram_inverse) if N > 3 => {
                let projector = SMatrix::<f64, N, N>::identity() - jacobian_t * gram_inverse * jacobian;
                projector * ((q_rest - q) * settings.posture_gain)
            }
            _ => SVector::zeros(),
        };
        if residual < settings.position_tolerance && posture_step.norm() < settings.posture_tolerance {
            return Ok(q);
        }
        let mut step = task_step + posture_step;
        let length = step.norm();
        if length > settings.max_step {
            step *= settings.max_step / length;
        }
        q += step;
    }
    // The posture may still be settling; the position is what must hold.
    let residual_now = (target - arm.tip_position(&q)).norm();
    if residual_now < settings.position_tolerance {
        return Ok(q);
    }
    Err(TipIkError::NotConverged { iterations: settings.max_iterations, residual: residual.min(residual_now) })
}

/// How a Cartesian path is tabulated in joint space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkTableSettings<const N: usize> {
    /// Largest grid step h (s); the grid is made uniform with the end on a knot, so the step used is
    /// (end - start) / ceil((end - start) / h).
    pub step: f64,
    /// Warm start of the first sample's IK (rad): picks the branch.
    pub seed: SVector<f64, N>,
    /// Posture the null-space term pulls toward (rad); unused for N = 3.
    pub rest: SVector<f64, N>,
    pub solver: IkSettings,
}

impl<const N: usize> IkTableSettings<N> {
    /// A 1 ms grid with the default solver.
    pub fn new(seed: SVector<f64, N>, rest: SVector<f64, N>) -> Self {
        Self { step: 1e-3, seed, rest, solver: IkSettings::default() }
    }
}

/// Time as printed in errors: up to microseconds, without trailing zeros.
fn seconds(time: f64) -> String {
    let text = format!("{time:.6}");
    text.trim_end_matches('0').trim_end_matches('.').to_owned()
}

/// A joint table of a Cartesian path could not be built.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkTableError {
    #[error("table span [{start}, {end}] s must be finite with end > start")]
    BadSpan { start: f64, end: f64 },
    #[error("table step h = {step} s must be positive and finite")]
    BadStep { step: f64 },
    #[error("path is not finite at t = {} s", seconds(*.time))]
    PathNotFinite { time: f64 },
    #[error("IK did not converge at t = {} s: residual {:.1e} m", seconds(*.time), .residual)]
    NotConverged { time: f64, residual: f64 },
    #[error("IK produced a non-finite joint position at t = {} s", seconds(*.time))]
    NotFinite { time: f64 },
    #[error("periodic table does not close: the IK at the period's end differs from its start by {gap:.1e} rad")]
    DoesNotClose { gap: f64 },
    #[error("joint table: {0}")]
    Spline(#[from] SplineBuildError),
}

/// Joint solutions closer than this (rad) at the start and end of a period are the same posture.
pub const PERIODIC_CLOSURE_TOLERANCE: f64 = 1e-8;

/// The joint table of the tip path `path` over [start, end]: IK at each knot of a uniform grid (the first
/// warm-started from `settings.seed`, each next one from the previous solution), then a C2 spline per joint.
/// Periodic (`periodic`, with end - start one period): the spline has periodic end conditions, and the IK at
/// `end` must land back on the solution at `start` (else [`IkTableError::DoesNotClose`]: the arm changed
/// branch or posture over the loop). Otherwise the ends are clamped with slopes from the samples.
pub fn ik_table<const N: usize, K: TipKinematics<N>>(
    arm: &K,
    path: impl Fn(f64) -> Vector3<f64>,
    start: f64,
    end: f64,
    periodic: bool,
    settings: &IkTableSettings<N>,
) -> Result<JointSpline<N>, IkTableError> {
    if !(start.is_finite() && end.is_finite() && end > start) {
        return Err(IkTableError::BadSpan { start, end });
    }
    if !(settings.step.is_finite() && settings.step > 0.0) {
        return Err(IkTableError::BadStep { step: settings.step });
    }
    let span = end - start;
    let min_segments = if periodic { 3 } else { 1 };
    let segments = ((span / settings.step - 1e-9).ceil() as usize).max(min_segments);
    let step = span / segments as f64;
    let solve = |i: usize, warm: &SVector<f64, N>| {
        let time = if i == segments { end } else { start + i as f64 * step };
        let target = path(time);
        if !target.iter().all(|v| v.is_finite()) {
            return Err(IkTableError::PathNotFinite { time });
        }
        solve_tip_position(arm, &target, warm, &settings.rest, &settings.solver).map_err(|e| match e {
            TipIkError::NotConverged { residual, .. } => IkTableError::NotConverged { time, residual },
            TipIkError::NotFinite => IkTableError::NotFinite { time },
        })
    };
    let mut samples = Vec::with_capacity(segments + 1);
    let mut warm = settings.seed;
    for i in 0..segments {
        warm = solve(i, &warm)?;
        samples.push(warm);
    }
    let last = solve(segments, &warm)?;
    if periodic {
        let gap = (last - samples[0]).norm();
        if gap > PERIODIC_CLOSURE_TOLERANCE {
            return Err(IkTableError::DoesNotClose { gap });
        }
        samples.push(samples[0]);
        Ok(JointSpline::uniform(start, step, samples, SplineEnds::Periodic)?)
    } else {
        samples.push(last);
        Ok(JointSpline::uniform(start, step, samples, SplineEnds::SlopesFromSamples)?)
    }
}

/// Largest errors of a joint table against the path it tabulates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableTrackingError {
    /// max |x(q(t)) - p(t)| (m).
    pub position: f64,
    /// max |J(q(t)) q'(t) - p'(t)| (m/s).
    pub velocity: f64,
}

/// The table's tracking errors at `times` (pick times between the knots to see the interpolation error).
pub fn table_tracking_error<const N: usize, K: TipKinematics<N>>(
    arm: &K,
    table: &JointSpline<N>,
    path: impl Fn(f64) -> CartesianReference,
    times: impl IntoIterator<Item = f64>,
) -> TableTrackingError {
    let mut worst = TableTrackingError { position: 0.0, velocity: 0.0 };
    for time in times {
        let reference = table.joint_reference(time);
        let expected = path(time);
        let position = (arm.tip_position(&reference.position) - expected.position).norm();
        let velocity = (arm.position_jacobian(&reference.position) * reference.velocity - expected.velocity).norm();
        worst.position = worst.position.max(position);
        worst.velocity = worst.velocity.max(velocity);
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::test_arm::{seven_link_arm, three_link_arm};
    use super::*;
    use crate::reference::path::{Circle, Lemniscate};
    use crate::reference::test_support::assert_c2_at;

    fn rest7() -> SVector<f64, 7> {
        SVector::from([0.0, 0.4, 0.0, -0.6, 0.0, -0.5, 0.0])
    }

    #[test]
    fn dls_converges_on_a_redundant_arm_and_the_posture_stays_bounded() {
        let arm = seven_link_arm();
        let settings = IkSettings::default();
        let rest = rest7();
        for target in [Vector3::new(0.5, 0.1, 0.5), Vector3::new(0.3, -0.4, 0.7), Vector3::new(-0.2, 0.5, 0.2)] {
            let q = solve_tip_position(&arm, &target, &rest, &rest, &settings).expect("converges");
            assert!((arm.tip_position(&q) - target).norm() < 1e-10, "{target:?}");
            assert!((q - rest).norm() < 3.0, "posture drifted: {q:?}");
            // The same posture from another warm start: the null-space fixed point does not depend on it.
            let other = solve_tip_position(&arm, &target, &(rest * 0.5), &rest, &settings).expect("converges");
            assert!((other - q).norm() < 1e-8, "{target:?}: {q:?} vs {other:?}");
        }
    }

    #[test]
    fn dls_converges_on_the_paper_arm() {
        let arm = Arm3Kinematics::new(0.4, 0.5, 0.5);
        let expected = Vector3::new(0.3, 0.6, -0.9);
        let target = arm.forward_kinematics(&expected);
        let q =
            solve_tip_position(&arm, &target, &Vector3::new(0.2, 0.5, -0.7), &Vector3::zeros(), &IkSettings::default())
                .expect("converges");
        assert!((q - expected).norm() < 1e-9, "{q:?}");
    }

    #[test]
    fn an_unreachable_target_reports_its_residual() {
        let arm = three_link_arm();
        let settings = IkSettings { max_iterations: 200, ..IkSettings::default() };
        let err = solve_tip_position(
            &arm,
            &Vector3::new(2.0, 0.0, 0.4),
            &Vector3::new(0.0, 0.3, 0.3),
            &Vector3::zeros(),
            &settings,
        )
        .expect_err("out of reach");
        let TipIkError::NotConverged { residual, .. } = err else { panic!("{err:?}") };
        // At best the arm points at the target, stretched: 2.0 - 0.95 m short.
        assert!((1.05..1.06).contains(&residual), "{residual}");
    }

    fn circle() -> Circle {
        Circle::new(Vector3::new(0.45, 0.1, 0.5), 0.12, Vector3::x(), Vector3::z(), 2.0, 0.0).expect("valid")
    }

    #[test]
    fn periodic_table_reproduces_the_circle_and_wraps() {
        let arm = seven_link_arm();
        let path = circle();
        let settings = IkTableSettings::new(rest7(), rest7());
        let table = ik_table(&arm, |t| path.at(t).position, 0.0, 2.0, true, &settings).expect("reachable");
        assert_eq!(table.period(), Some(2.0));
        let off_grid = (0..4000).map(|k| 0.0003 + k as f64 * 0.0011);
        let error = table_tracking_error(&arm, &table, |t| path.at(t), off_grid);
        assert!(error.position < 1e-6, "{error:?}");
        assert!(error.velocity < 1e-7, "{error:?}");
        for t in [0.0, 2.0, 4.0, -2.0] {
            assert_c2_at(&|t| table.joint_reference(t), t, 1e-7);
        }
        // The posture stays near rest over the loop.
        for (_, q) in table.samples() {
            assert!((q - rest7()).norm() < 1.5, "{q:?}");
        }
    }

    #[test]
    fn open_table_of_a_lemniscate_on_a_three_joint_arm() {
        let arm = three_link_arm();
        let path =
            Lemniscate::new(Vector3::new(0.5, 0.0, 0.6), 0.15, 0.1, Vector3::y(), Vector3::z(), 3.0).expect("valid");
        let settings = IkTableSettings::new(Vector3::new(0.0, 0.3, -0.9), Vector3::zeros());
        let table = ik_table(&arm, |t| path.at(t).position, 0.0, 1.7, false, &settings).expect("reachable");
        assert_eq!(table.period(), None);
        let off_grid = (0..1500).map(|k| 0.00037 + k as f64 * 0.00113);
        let error = table_tracking_error(&arm, &table, |t| path.at(t), off_grid);
        assert!(error.position < 1e-6, "{error:?}");
        assert!(error.velocity < 1e-7, "{error:?}");
    }

    #[test]
    fn table_errors_name_the_time_and_residual() {
        let arm = three_link_arm();
        // Leaves the workspace (reach 0.95 m from the shoulder) at about t = 1.5 s.
        let path = |t: f64| Vector3::new(0.5 + 0.3 * t, 0.0, 0.4);
        let settings =
            IkTableSettings { step: 0.01, ..IkTableSettings::new(Vector3::new(0.0, 0.3, -0.9), Vector3::zeros()) };
        let err = ik_table(&arm, path, 0.0, 3.0, false, &settings).expect_err("out of reach");
        let IkTableError::NotConverged { time, residual } = err else { panic!("{err:?}") };
        assert!((time - 1.5).abs() < 0.011 && residual > 0.0, "{err}");
        assert!(err.to_string().starts_with(&format!("IK did not converge at t = {} s: residual", seconds(time))));
        assert_eq!(
            IkTableError::NotConverged { time: 3.215, residual: 2.1e-3 }.to_string(),
            "IK did not converge at t = 3.215 s: residual 2.1e-3 m"
        );
    }

    #[test]
    fn a_periodic_table_of_a_non_closing_path_is_refused() {
        let arm = three_link_arm();
        let settings = IkTableSettings::new(Vector3::new(0.0, 0.3, -0.9), Vector3::zeros());
        let err = ik_table(&arm, |t| Vector3::new(0.6 + 0.01 * t, 0.0, 0.5), 0.0, 1.0, true, &settings);
        assert!(matches!(err, Err(IkTableError::DoesNotClose { .. })), "{err:?}");
    }
}

/// Test arms with their own kinematics, for the tests of this module and of the references built on it.
#[cfg(test)]
pub(crate) mod test_arm {
    use nalgebra::{Rotation3, SMatrix, SVector, Unit, Vector3};

    use super::TipKinematics;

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
}
