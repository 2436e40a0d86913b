//! C2 joint tables: one cubic spline per joint through samples q_i at knots t_i.
//!
//! Between knots t_i and t_{i+1} (h_i = t_{i+1} - t_i), with M_i = q''(t_i):
//! q(t) = M_i (t_{i+1} - t)^3 / (6 h_i) + M_{i+1} (t - t_i)^3 / (6 h_i)
//!      + (q_i / h_i - M_i h_i / 6) (t_{i+1} - t) + (q_{i+1} / h_i - M_{i+1} h_i / 6) (t - t_i),
//! and the M_i solve the continuity of q' at every knot (a tridiagonal system, cyclic when periodic):
//! h_{i-1} M_{i-1} + 2 (h_{i-1} + h_i) M_i + h_i M_{i+1} = 6 (d_i - d_{i-1}), d_i = (q_{i+1} - q_i) / h_i.
//!
//! Evaluation allocates nothing: a uniform grid finds the segment in O(1), given knots by binary search.

use core::ops::{Mul, Sub};

use nalgebra::SVector;

use crate::state::JointReference;

/// The end conditions of a spline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SplineEnds<const N: usize> {
    /// q'' = 0 at both ends.
    Natural,
    /// Given end velocities (rad/s); zero velocities make holding the end points outside the table C1.
    Clamped { start_velocity: SVector<f64, N>, end_velocity: SVector<f64, N> },
    /// Clamped, with each end velocity the derivative of the cubic through the four samples nearest that end
    /// (O(h^3) accurate): for tables of a path that is still moving at its ends.
    SlopesFromSamples,
    /// q(t + T) = q(t) with T = t_n - t_0: q, q' and q'' continuous across the wrap. The last sample must equal
    /// the first.
    Periodic,
}

/// A spline could not be built from its samples.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum SplineBuildError {
    #[error("a spline needs at least 2 samples, got {found}")]
    TooFewSamples { found: usize },
    #[error("a periodic spline needs at least 4 samples (3 segments), got {found}")]
    TooFewPeriodicSamples { found: usize },
    #[error("{knots} knots but {samples} samples")]
    LengthMismatch { knots: usize, samples: usize },
    #[error("knot {index}: t = {time} is not after the previous {previous}")]
    KnotsNotIncreasing { index: usize, time: f64, previous: f64 },
    #[error("knot {index}: t = {time} is not finite")]
    KnotNotFinite { index: usize, time: f64 },
    #[error("grid step h = {step} must be positive and finite")]
    BadStep { step: f64 },
    #[error("sample {index}, joint {joint_idx}: {value} is not finite")]
    SampleNotFinite { index: usize, joint_idx: usize, value: f64 },
    #[error("periodic spline: the last sample differs from the first by {gap} rad at joint {joint_idx}")]
    PeriodicEndsDiffer { joint_idx: usize, gap: f64 },
}

/// Where the knots are.
#[derive(Debug, Clone, PartialEq)]
enum Knots {
    /// t_i = start + i step, i = 0..=segments.
    Uniform { start: f64, step: f64, segments: usize },
    /// Strictly increasing knots.
    Given(Vec<f64>),
}

/// A C2 cubic spline per joint through samples of q, evaluated as a [`JointReference`].
///
/// Outside [t_0, t_n] a non-periodic table holds its end sample with zero velocity and acceleration; a periodic
/// table wraps t into [t_0, t_0 + T).
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpline<const N: usize> {
    knots: Knots,
    positions: Vec<SVector<f64, N>>,
    /// q'' at each knot (M_i).
    second_derivatives: Vec<SVector<f64, N>>,
    periodic: bool,
}

impl<const N: usize> JointSpline<N> {
    /// A spline through `samples[i]` at t = start + i step.
    pub fn uniform(
        start: f64,
        step: f64,
        samples: Vec<SVector<f64, N>>,
        ends: SplineEnds<N>,
    ) -> Result<Self, SplineBuildError> {
        if !(step.is_finite() && step > 0.0) {
            return Err(SplineBuildError::BadStep { step });
        }
        if !start.is_finite() {
            return Err(SplineBuildError::KnotNotFinite { index: 0, time: start });
        }
        let segments = samples.len().saturating_sub(1);
        Self::build(Knots::Uniform { start, step, segments }, samples, ends)
    }

    /// A spline through `samples[i]` at `knots[i]` (strictly increasing, any spacing).
    pub fn from_knots(
        knots: Vec<f64>,
        samples: Vec<SVector<f64, N>>,
        ends: SplineEnds<N>,
    ) -> Result<Self, SplineBuildError> {
        if knots.len() != samples.len() {
            return Err(SplineBuildError::LengthMismatch { knots: knots.len(), samples: samples.len() });
        }
        for (index, &time) in knots.iter().enumerate() {
            if !time.is_finite() {
                return Err(SplineBuildError::KnotNotFinite { index, time });
            }
            if index > 0 && time <= knots[index - 1] {
                return Err(SplineBuildError::KnotsNotIncreasing { index, time, previous: knots[index - 1] });
            }
        }
        Self::build(Knots::Given(knots), samples, ends)
    }

    fn build(knots: Knots, positions: Vec<SVector<f64, N>>, ends: SplineEnds<N>) -> Result<Self, SplineBuildError> {
        let count = positions.len();
        if count < 2 {
            return Err(SplineBuildError::TooFewSamples { found: count });
        }
        for (index, sample) in positions.iter().enumerate() {
            if let Some((joint_idx, &value)) = sample.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(SplineBuildError::SampleNotFinite { index, joint_idx, value });
            }
        }
        let mut spline =
            Self { knots, positions, second_derivatives: Vec::new(), periodic: matches!(ends, SplineEnds::Periodic) };
        let segments = count - 1;
        let steps: Vec<f64> = (0..segments).map(|i| spline.knot(i + 1) - spline.knot(i)).collect();
        let q = &spline.positions;
        let slopes: Vec<SVector<f64, N>> = (0..segments).map(|i| (q[i + 1] - q[i]) / steps[i]).collect();
        spline.second_derivatives = match ends {
            SplineEnds::Periodic => {
                if count < 4 {
                    return Err(SplineBuildError::TooFewPeriodicSamples { found: count });
                }
                let gap = q[segments] - q[0];
                if let Some((joint_idx, &gap)) = gap.iter().enumerate().find(|(_, g)| g.abs() > 1e-9) {
                    return Err(SplineBuildError::PeriodicEndsDiffer { joint_idx, gap });
                }
                periodic_second_derivatives(&steps, &slopes)
            }
            SplineEnds::Natural => open_second_derivatives(&steps, &slopes, None),
            SplineEnds::Clamped { start_velocity, end_velocity } => {
                open_second_derivatives(&steps, &slopes, Some((start_velocity, end_velocity)))
            }
            SplineEnds::SlopesFromSamples => {
                let first: Vec<f64> = (0..count.min(4)).map(|i| spline.knot(i)).collect();
                let last: Vec<f64> = (0..count.min(4)).map(|i| spline.knot(segments - i)).collect();
                let start_velocity = lagrange_slope(&first, &q[..first.len()]);
                let tail: Vec<SVector<f64, N>> = (0..last.len()).map(|i| q[segments - i]).collect();
                let end_velocity = lagrange_slope(&last, &tail);
                open_second_derivatives(&steps, &slopes, Some((start_velocity, end_velocity)))
            }
        };
        Ok(spline)
    }

    /// Knot i.
    fn knot(&self, i: usize) -> f64 {
        match &self.knots {
            Knots::Uniform { start, step, .. } => start + i as f64 * step,
            Knots::Given(knots) => knots[i],
        }
    }

    /// Number of segments (samples - 1).
    fn segments(&self) -> usize {
        self.positions.len() - 1
    }

    /// First knot (s).
    pub fn start_time(&self) -> f64 {
        self.knot(0)
    }

    /// Last knot (s).
    pub fn end_time(&self) -> f64 {
        self.knot(self.segments())
    }

    /// T = t_n - t_0 when periodic.
    pub fn period(&self) -> Option<f64> {
        self.periodic.then(|| self.end_time() - self.start_time())
    }

    /// The knots and samples the spline passes through.
    pub fn samples(&self) -> impl Iterator<Item = (f64, SVector<f64, N>)> + '_ {
        self.positions.iter().enumerate().map(|(i, q)| (self.knot(i), *q))
    }

    /// The segment holding `time` (already inside [t_0, t_n]).
    fn segment(&self, time: f64) -> usize {
        let last = self.segments() - 1;
        match &self.knots {
            Knots::Uniform { start, step, .. } => {
                let index = ((time - start) / step).floor();
                if index <= 0.0 {
                    0
                } else {
                    (index as usize).min(last)
                }
            }
            Knots::Given(knots) => knots.partition_point(|&k| k <= time).saturating_sub(1).min(last),
        }
    }

    /// q, q', q'' at `time` (s), by the segment formula in the module doc. Allocates nothing.
    pub fn joint_reference(&self, time: f64) -> JointReference<N> {
        let (start, end) = (self.start_time(), self.end_time());
        let time = if self.periodic {
            start + (time - start).rem_euclid(end - start)
        } else if time <= start {
            return self.hold(0);
        } else if time >= end {
            return self.hold(self.segments());
        } else {
            time
        };
        let i = self.segment(time);
        let (t0, t1) = (self.knot(i), self.knot(i + 1));
        let h = t1 - t0;
        let (before, after) = (t1 - time, time - t0);
        let (m0, m1) = (&self.second_derivatives[i], &self.second_derivatives[i + 1]);
        let (q0, q1) = (&self.positions[i], &self.positions[i + 1]);
        let position = m0 * (before * before * before / (6.0 * h))
            + m1 * (after * after * after / (6.0 * h))
            + (q0 / h - m0 * (h / 6.0)) * before
            + (q1 / h - m1 * (h / 6.0)) * after;
        let velocity = m1 * (after * after / (2.0 * h)) - m0 * (before * before / (2.0 * h)) + (q1 - q0) / h
            - (m1 - m0) * (h / 6.0);
        let acceleration = m0 * (before / h) + m1 * (after / h);
        JointReference { position, velocity, acceleration }
    }

    fn hold(&self, i: usize) -> JointReference<N> {
        JointReference { position: self.positions[i], velocity: SVector::zeros(), acceleration: SVector::zeros() }
    }
}

/// M_0..M_n of an open spline: natural (M_0 = M_n = 0) or clamped with end velocities (s_0, s_n):
/// 2 h_0 M_0 + h_0 M_1 = 6 (d_0 - s_0), h_{n-1} M_{n-1} + 2 h_{n-1} M_n = 6 (s_n - d_{n-1}).
fn open_second_derivatives<const N: usize>(
    steps: &[f64],
    slopes: &[SVector<f64, N>],
    clamped: Option<(SVector<f64, N>, SVector<f64, N>)>,
) -> Vec<SVector<f64, N>> {
    let n = steps.len();
    let mut sub = vec![0.0; n + 1];
    let mut diag = vec![1.0; n + 1];
    let mut sup = vec![0.0; n + 1];
    let mut rhs = vec![SVector::<f64, N>::zeros(); n + 1];
    for i in 1..n {
        sub[i] = steps[i - 1];
        diag[i] = 2.0 * (steps[i - 1] + steps[i]);
        sup[i] = steps[i];
        rhs[i] = (slopes[i] - slopes[i - 1]) * 6.0;
    }
    if let Some((start_velocity, end_velocity)) = clamped {
        diag[0] = 2.0 * steps[0];
        sup[0] = steps[0];
        rhs[0] = (slopes[0] - start_velocity) * 6.0;
        sub[n] = steps[n - 1];
        diag[n] = 2.0 * steps[n - 1];
        rhs[n] = (end_velocity - slopes[n - 1]) * 6.0;
    }
    solve_tridiagonal(&sub, &diag, &sup, rhs)
}

/// M_0..M_n of a periodic spline (M_n = M_0): the cyclic system of the module doc with indices mod n,
/// solved by Sherman-Morrison on a tridiagonal one.
fn periodic_second_derivatives<const N: usize>(steps: &[f64], slopes: &[SVector<f64, N>]) -> Vec<SVector<f64, N>> {
    let n = steps.len();
    let prev = |i: usize| (i + n - 1) % n;
    let sub: Vec<f64> = (0..n).map(|i| steps[prev(i)]).collect();
    let mut diag: Vec<f64> = (0..n).map(|i| 2.0 * (steps[prev(i)] + steps[i])).collect();
    let sup: Vec<f64> = steps.to_vec();
    let rhs: Vec<SVector<f64, N>> = (0..n).map(|i| (slopes[i] - slopes[prev(i)]) * 6.0).collect();
    // Corners: A[0][n-1] = beta = sub[0], A[n-1][0] = alpha = sup[n-1].
    let (alpha, beta) = (sup[n - 1], sub[0]);
    let gamma = -diag[0];
    diag[0] -= gamma;
    diag[n - 1] -= alpha * beta / gamma;
    let x = solve_tridiagonal(&sub, &diag, &sup, rhs);
    let mut u = vec![0.0; n];
    u[0] = gamma;
    u[n - 1] = alpha;
    let z = solve_tridiagonal(&sub, &diag, &sup, u);
    let fact = (x[0] + x[n - 1] * (beta / gamma)) * (1.0 / (1.0 + z[0] + beta * z[n - 1] / gamma));
    let mut second: Vec<SVector<f64, N>> = x.iter().zip(&z).map(|(xi, zi)| xi - fact * *zi).collect();
    second.push(second[0]);
    second
}

/// Thomas algorithm for sub[i] x[i-1] + diag[i] x[i] + sup[i] x[i+1] = rhs[i] (sub[0], sup[n-1] unused).
/// The systems here are strictly diagonally dominant, so no pivoting is needed.
fn solve_tridiagonal<T>(sub: &[f64], diag: &[f64], sup: &[f64], mut rhs: Vec<T>) -> Vec<T>
where
    T: Copy + Sub<Output = T> + Mul<f64, Output = T>,
{
    let n = rhs.len();
    let mut modified_sup = vec![0.0; n];
    let mut pivot = diag[0];
    modified_sup[0] = sup[0] / pivot;
    rhs[0] = rhs[0] * (1.0 / pivot);
    for i in 1..n {
        pivot = diag[i] - sub[i] * modified_sup[i - 1];
        modified_sup[i] = sup[i] / pivot;
        rhs[i] = (rhs[i] - rhs[i - 1] * sub[i]) * (1.0 / pivot);
    }
    for i in (0..n - 1).rev() {
        rhs[i] = rhs[i] - rhs[i + 1] * modified_sup[i];
    }
    rhs
}

/// Derivative at x_0 of the Lagrange polynomial through (x_j, y_j), j = 0..k (k <= 3):
/// L_0'(x_0) = sum_{m != 0} 1 / (x_0 - x_m), L_j'(x_0) = prod_{m != 0, j} (x_0 - x_m) / prod_{m != j} (x_j - x_m).
fn lagrange_slope<const N: usize>(x: &[f64], y: &[SVector<f64, N>]) -> SVector<f64, N> {
    let mut slope = y[0] * x[1..].iter().map(|xm| 1.0 / (x[0] - xm)).sum::<f64>();
    for j in 1..x.len() {
        let numerator: f64 = (1..x.len()).filter(|&m| m != j).map(|m| x[0] - x[m]).product();
        let denominator: f64 = (0..x.len()).filter(|&m| m != j).map(|m| x[j] - x[m]).product();
        slope += y[j] * (numerator / denominator);
    }
    slope
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector2;

    use super::*;
    use crate::reference::test_support::{assert_c2_at, assert_derivatives_consistent};

    fn sample(t: f64) -> Vector2<f64> {
        Vector2::new((2.0 * t).sin(), 0.3 * t * t - t)
    }

    #[test]
    fn passes_through_every_sample_and_is_c2_at_knots() {
        let uniform: Vec<f64> = (0..=20).map(|i| 0.1 * i as f64).collect();
        let uneven: Vec<f64> = (0..=20).map(|i| 0.1 * i as f64 + 0.03 * (i as f64 * 1.7).sin()).collect();
        for ends in [
            SplineEnds::Natural,
            SplineEnds::SlopesFromSamples,
            SplineEnds::Clamped { start_velocity: Vector2::new(1.0, -2.0), end_velocity: Vector2::zeros() },
        ] {
            for knots in [&uniform, &uneven] {
                let samples = knots.iter().map(|&t| sample(t)).collect();
                let spline = JointSpline::from_knots(knots.clone(), samples, ends).expect("builds");
                for (t, q) in spline.samples() {
                    assert!((spline.joint_reference(t).position - q).norm() < 1e-12, "{ends:?} t = {t}");
                }
                for &t in &knots[1..knots.len() - 1] {
                    assert_c2_at(&|t| spline.joint_reference(t), t, 1e-8);
                }
                assert_derivatives_consistent(&|t| spline.joint_reference(t), 1e-5, knots[20] - 1e-5);
            }
        }
    }

    #[test]
    fn end_conditions_hold() {
        let knots: Vec<f64> = (0..=10).map(|i| 0.2 * i as f64).collect();
        let samples: Vec<Vector2<f64>> = knots.iter().map(|&t| sample(t)).collect();
        let natural = JointSpline::from_knots(knots.clone(), samples.clone(), SplineEnds::Natural).expect("builds");
        assert!(natural.joint_reference(1e-12).acceleration.norm() < 1e-9);
        assert!(natural.joint_reference(2.0 - 1e-12).acceleration.norm() < 1e-9);
        let (start_velocity, end_velocity) = (Vector2::new(1.0, 2.0), Vector2::new(-3.0, 0.5));
        let clamped = JointSpline::from_knots(knots, samples, SplineEnds::Clamped { start_velocity, end_velocity })
            .expect("builds");
        assert!((clamped.joint_reference(1e-12).velocity - start_velocity).norm() < 1e-9);
        assert!((clamped.joint_reference(2.0 - 1e-12).velocity - end_velocity).norm() < 1e-9);
        // Outside the table: hold the end samples.
        let after = clamped.joint_reference(5.0);
        assert_eq!(after.position, sample(2.0));
        assert_eq!((after.velocity, after.acceleration), (Vector2::zeros(), Vector2::zeros()));
        assert_eq!(clamped.joint_reference(-1.0).position, sample(0.0));
    }

    #[test]
    fn slopes_from_samples_reproduce_a_smooth_function() {
        let samples = (0..=1000).map(|i| sample(i as f64 * 1e-3)).collect();
        let spline = JointSpline::uniform(0.0, 1e-3, samples, SplineEnds::SlopesFromSamples).expect("builds");
        for t in [0.0005, 0.3337, 0.9995] {
            let r = spline.joint_reference(t);
            let expected_velocity = Vector2::new(2.0 * (2.0 * t).cos(), 0.6 * t - 1.0);
            let expected_acceleration = Vector2::new(-4.0 * (2.0 * t).sin(), 0.6);
            assert!((r.position - sample(t)).norm() < 1e-12, "t = {t}");
            assert!((r.velocity - expected_velocity).norm() < 1e-8, "t = {t}");
            assert!((r.acceleration - expected_acceleration).norm() < 1e-4, "t = {t}");
        }
    }

    #[test]
    fn periodic_spline_wraps_continuously() {
        let period = 1.5;
        let n = 300;
        let step = period / n as f64;
        let f = |t: f64| {
            let w = 2.0 * core::f64::consts::PI / period;
            Vector2::new((w * t).sin() + 0.2 * (2.0 * w * t).cos(), (w * t).cos())
        };
        let samples: Vec<Vector2<f64>> = (0..=n).map(|i| f(i as f64 * step)).collect();
        let spline = JointSpline::uniform(0.25, step, samples, SplineEnds::Periodic).expect("builds");
        assert_eq!(spline.period(), Some(1.5));
        for t in [0.25, 1.75, 3.25] {
            assert_c2_at(&|t| spline.joint_reference(t), t, 1e-8);
        }
        let a = spline.joint_reference(0.4);
        let b = spline.joint_reference(0.4 + 3.0 * period);
        let c = spline.joint_reference(0.4 - 2.0 * period);
        assert!((a.position - b.position).norm() < 1e-12 && (a.position - c.position).norm() < 1e-12);
        assert_derivatives_consistent(&|t| spline.joint_reference(t), -1.0, 4.0);
    }

    #[test]
    fn non_finite_times_do_not_panic() {
        let knots = vec![0.0, 0.5, 1.0, 1.5];
        let samples: Vec<Vector2<f64>> = knots.iter().map(|&t| sample(t)).collect();
        let given = JointSpline::from_knots(knots, samples.clone(), SplineEnds::Natural).expect("builds");
        let periodic =
            JointSpline::uniform(0.0, 0.5, vec![samples[0], samples[1], samples[2], samples[0]], SplineEnds::Periodic)
                .expect("builds");
        for time in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            let _ = (given.joint_reference(time), periodic.joint_reference(time));
        }
    }

    #[test]
    fn bad_inputs_are_refused() {
        let two = || vec![Vector2::zeros(), Vector2::new(1.0, 1.0)];
        let check = |got: Result<JointSpline<2>, SplineBuildError>, expected: SplineBuildError| {
            assert_eq!(got.expect_err("refused"), expected);
        };
        check(
            JointSpline::from_knots(vec![0.0], vec![Vector2::zeros()], SplineEnds::Natural),
            SplineBuildError::TooFewSamples { found: 1 },
        );
        check(
            JointSpline::from_knots(vec![0.0, 0.0], two(), SplineEnds::Natural),
            SplineBuildError::KnotsNotIncreasing { index: 1, time: 0.0, previous: 0.0 },
        );
        check(
            JointSpline::from_knots(vec![0.0, 1.0, 2.0], two(), SplineEnds::Natural),
            SplineBuildError::LengthMismatch { knots: 3, samples: 2 },
        );
        check(JointSpline::uniform(0.0, 0.0, two(), SplineEnds::Natural), SplineBuildError::BadStep { step: 0.0 });
        check(
            JointSpline::uniform(0.0, 1.0, vec![Vector2::new(0.0, f64::NAN), Vector2::zeros()], SplineEnds::Natural)
                .map_err(|e| match e {
                    SplineBuildError::SampleNotFinite { index, joint_idx, .. } => {
                        SplineBuildError::SampleNotFinite { index, joint_idx, value: 0.0 }
                    }
                    other => other,
                }),
            SplineBuildError::SampleNotFinite { index: 0, joint_idx: 1, value: 0.0 },
        );
        check(
            JointSpline::uniform(0.0, 1.0, vec![Vector2::zeros(); 3], SplineEnds::Periodic),
            SplineBuildError::TooFewPeriodicSamples { found: 3 },
        );
        let open = vec![Vector2::zeros(), Vector2::zeros(), Vector2::zeros(), Vector2::new(0.0, 0.5)];
        check(
            JointSpline::uniform(0.0, 1.0, open, SplineEnds::Periodic),
            SplineBuildError::PeriodicEndsDiffer { joint_idx: 1, gap: 0.5 },
        );
    }
}
