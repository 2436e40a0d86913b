//! Checks for the tests of this module's joint tables: continuity, derivatives against finite differences.

use control_core::state::JointReference;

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
