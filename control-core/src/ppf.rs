//! Modified prescribed performance functions (14) and the error transformation (15)-(24).

use core::f64::consts::PI;

use nalgebra::SVector;

use crate::signal::sign;

/// Design constants of the two performance functions of Eq. (14).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PpfParams {
    /// P_0: initial upper bound (rad), larger than the initial error.
    pub upper_initial: f64,
    /// P_1: initial lower bound (rad), the largest overshoot allowed.
    pub lower_initial: f64,
    /// P_inf: steady-state bound of both functions (rad).
    pub steady_state: f64,
    /// r: decay rate (1/s).
    pub decay_rate: f64,
}

/// Error of the error transformation (17): the tracking error is on or outside its band.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TransformError {
    #[error("joint {joint_idx}: tracking error {error:e} rad is outside its prescribed band (bound {bound:e} rad)")]
    OutsideBand { joint_idx: usize, error: f64, bound: f64 },
}

/// The value of the selected performance function and its first two time derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeValue<const N: usize> {
    /// P(t) per joint (rad).
    pub value: SVector<f64, N>,
    /// P'(t) per joint (rad/s).
    pub rate: SVector<f64, N>,
    /// P''(t) per joint (rad/s^2).
    pub curvature: SVector<f64, N>,
}

/// The prescribed band of Eq. (14) for every joint, anchored at a time and an initial error.
///
/// The paper anchors it at t = 0 with z_e(0). After a hold the controller re-arms it from the current error
/// (`rearm`), so the recovery follows a prescribed envelope of the same shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope<const N: usize> {
    /// The time the functions start from (s).
    pub anchor_time: f64,
    /// P_0 per joint (rad).
    pub upper_initial: SVector<f64, N>,
    /// P_1 per joint (rad).
    pub lower_initial: SVector<f64, N>,
    /// P_inf (rad).
    pub steady_state: f64,
    /// r (1/s).
    pub decay_rate: f64,
    /// sign(z_e(anchor)) per joint, never 0.
    pub reference_sign: SVector<f64, N>,
}

impl<const N: usize> Envelope<N> {
    /// The paper's band anchored at `anchor_time` with the initial error `initial_error`.
    /// A joint whose initial error is exactly 0 takes the sign +1 (Eq. (14) requires z_e(0) != 0).
    pub fn new(params: &PpfParams, anchor_time: f64, initial_error: &SVector<f64, N>) -> Self {
        Self {
            anchor_time,
            upper_initial: SVector::repeat(params.upper_initial),
            lower_initial: SVector::repeat(params.lower_initial),
            steady_state: params.steady_state,
            decay_rate: params.decay_rate,
            reference_sign: initial_error.map(|e| if e < 0.0 { -1.0 } else { 1.0 }),
        }
    }

    /// Re-arms the band at `time` from the error `error`: each joint's P_0 becomes the larger of the design P_0 and
    /// `|error| / fill` (0 < fill < 1), P_1 scales with it, and the sign reference becomes the current error's sign.
    pub fn rearm(&mut self, params: &PpfParams, time: f64, error: &SVector<f64, N>, fill: f64) {
        self.anchor_time = time;
        for joint_idx in 0..N {
            let needed = error[joint_idx].abs() / fill;
            let upper = params.upper_initial.max(needed);
            self.upper_initial[joint_idx] = upper;
            self.lower_initial[joint_idx] = params.lower_initial * upper / params.upper_initial;
            self.reference_sign[joint_idx] = if error[joint_idx] < 0.0 { -1.0 } else { 1.0 };
        }
    }

    /// P_u(t) = (P_0 - P_inf) e^(-r t) + P_inf and P_l(t) = (P_1 - P_inf) e^(-r t) + P_inf of Eq. (14), per joint.
    pub fn bounds(&self, time: f64) -> (SVector<f64, N>, SVector<f64, N>) {
        let decay = (-self.decay_rate * (time - self.anchor_time).max(0.0)).exp();
        let upper = self.upper_initial.map(|p0| (p0 - self.steady_state) * decay + self.steady_state);
        let lower = self.lower_initial.map(|p1| (p1 - self.steady_state) * decay + self.steady_state);
        (upper, lower)
    }

    /// The band in absolute terms (upper limit, lower limit) per joint: (P_u, -P_l) for a positive
    /// reference sign and (P_l, -P_u) for a negative one.
    pub fn limits(&self, time: f64) -> (SVector<f64, N>, SVector<f64, N>) {
        let (upper, lower) = self.bounds(time);
        let mut high = SVector::zeros();
        let mut low = SVector::zeros();
        for joint_idx in 0..N {
            if self.reference_sign[joint_idx] > 0.0 {
                high[joint_idx] = upper[joint_idx];
                low[joint_idx] = -lower[joint_idx];
            } else {
                high[joint_idx] = lower[joint_idx];
                low[joint_idx] = -upper[joint_idx];
            }
        }
        (high, low)
    }

    /// Whether every joint's error lies strictly inside its band (14): -P_l < z_e sign(z_e(0)) < P_u.
    pub fn contains(&self, time: f64, error: &SVector<f64, N>) -> bool {
        let (upper, lower) = self.bounds(time);
        (0..N).all(|joint_idx| {
            let signed = error[joint_idx] * self.reference_sign[joint_idx];
            -lower[joint_idx] < signed && signed < upper[joint_idx]
        })
    }

    /// P(t), P'(t), P''(t) of Eqs. (15), (19), (22): P_u where sign(z_e z_e(0)) >= 0, P_l where it is negative
    /// (decision 15 of docs/method.md: at 0 the upper function is used).
    pub fn select(&self, time: f64, error: &SVector<f64, N>) -> EnvelopeValue<N> {
        let decay = (-self.decay_rate * (time - self.anchor_time).max(0.0)).exp();
        let r = self.decay_rate;
        let mut out = EnvelopeValue { value: SVector::zeros(), rate: SVector::zeros(), curvature: SVector::zeros() };
        for joint_idx in 0..N {
            let start = if sign(error[joint_idx] * self.reference_sign[joint_idx]) >= 0.0 {
                self.upper_initial[joint_idx]
            } else {
                self.lower_initial[joint_idx]
            };
            let span = start - self.steady_state;
            out.value[joint_idx] = span * decay + self.steady_state;
            out.rate[joint_idx] = -r * span * decay;
            out.curvature[joint_idx] = r * r * span * decay;
        }
        out
    }
}

/// The transformed errors of Eqs. (17), (20) and the terms Theta, P_bar of Eq. (24), per joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransformedError<const N: usize> {
    /// q1 = tan(pi z_e1 / (2 P)), Eq. (17).
    pub position: SVector<f64, N>,
    /// q2 = q1' = Theta (z_e2 - 2 P' atan(q1) / pi), Eq. (20).
    pub velocity: SVector<f64, N>,
    /// Theta = pi (1 + q1^2) / (2 P), Eq. (24) with decision 14 of docs/method.md (diagonal, one entry per joint).
    pub gain: SVector<f64, N>,
    /// P_bar of Eq. (24).
    pub offset: SVector<f64, N>,
}

/// Transforms the tracking error (z_e1, z_e2) through the band's current value, Eqs. (17), (20), (24).
/// Symbols: z_e1 = position_error, z_e2 = velocity_error, P = envelope.value. Units: rad, rad/s.
pub fn transform_error<const N: usize>(
    position_error: &SVector<f64, N>,
    velocity_error: &SVector<f64, N>,
    envelope: &EnvelopeValue<N>,
) -> Result<TransformedError<N>, TransformError> {
    let mut out = TransformedError {
        position: SVector::zeros(),
        velocity: SVector::zeros(),
        gain: SVector::zeros(),
        offset: SVector::zeros(),
    };
    for joint_idx in 0..N {
        let p = envelope.value[joint_idx];
        let p_dot = envelope.rate[joint_idx];
        let p_ddot = envelope.curvature[joint_idx];
        let ze1 = position_error[joint_idx];
        let ze2 = velocity_error[joint_idx];
        // The transform is defined on |z_e1| < P only; tan blows up at the boundary.
        if !(ze1.abs() < p) || !(p > 0.0) {
            return Err(TransformError::OutsideBand { joint_idx, error: ze1, bound: p });
        }
        let q1 = (PI * ze1 / (2.0 * p)).tan();
        let one_q1 = 1.0 + q1 * q1;
        let theta = PI * one_q1 / (2.0 * p);
        let atan_q1 = q1.atan();
        let q2 = theta * (ze2 - 2.0 * p_dot * atan_q1 / PI);
        let p_bar =
            2.0 / PI * (p_ddot * atan_q1 + 2.0 * p_dot * q2 / one_q1 - 2.0 * p * q1 * q2 * q2 / (one_q1 * one_q1));
        out.position[joint_idx] = q1;
        out.velocity[joint_idx] = q2;
        out.gain[joint_idx] = theta;
        out.offset[joint_idx] = p_bar;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector1;

    const PAPER: PpfParams =
        PpfParams { upper_initial: 0.023, lower_initial: 0.006, steady_state: 0.0015, decay_rate: 3.0 };

    fn check_select(error: f64, reference: f64, time: f64, expected_start: f64) {
        let envelope = Envelope::<1>::new(&PAPER, 0.0, &Vector1::new(reference));
        let value = envelope.select(time, &Vector1::new(error));
        let expected = (expected_start - PAPER.steady_state) * (-3.0 * time).exp() + PAPER.steady_state;
        assert!((value.value[0] - expected).abs() < 1e-15, "error {error} reference {reference}");
    }

    #[test]
    fn selects_upper_on_the_side_of_the_initial_error_and_lower_across_zero() {
        check_select(0.004, 0.005, 0.5, PAPER.upper_initial);
        check_select(-0.001, 0.005, 0.5, PAPER.lower_initial);
        check_select(-0.004, -0.005, 0.5, PAPER.upper_initial);
        check_select(0.001, -0.005, 0.5, PAPER.lower_initial);
        check_select(0.0, 0.005, 0.5, PAPER.upper_initial);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let envelope = Envelope::<1>::new(&PAPER, 0.0, &Vector1::new(0.005));
        let e = Vector1::new(0.001);
        let h = 1e-6;
        for time in [0.0, 0.3, 1.7] {
            let mid = envelope.select(time + h, &e);
            let up = envelope.select(time + 2.0 * h, &e);
            let lo = envelope.select(time, &e);
            assert!(((up.value[0] - lo.value[0]) / (2.0 * h) - mid.rate[0]).abs() < 1e-8);
            assert!(((up.rate[0] - lo.rate[0]) / (2.0 * h) - mid.curvature[0]).abs() < 1e-6);
        }
    }

    #[test]
    fn transform_inverts_eq_15_and_differentiates_like_eq_20() {
        // z_e1 = P T(q1) with T = 2 atan(q1) / pi, and q1' from a finite difference along a smooth error.
        let envelope = Envelope::<1>::new(&PAPER, 0.0, &Vector1::new(0.005));
        let error_at = |t: f64| 0.005 * (-2.0 * t).exp() * (1.0 + 0.3 * (5.0 * t).sin());
        let rate_at =
            |t: f64| 0.005 * (-2.0 * t).exp() * (-2.0 * (1.0 + 0.3 * (5.0 * t).sin()) + 1.5 * (5.0 * t).cos());
        let t = 0.4;
        let h = 1e-7;
        let q_at = |t: f64| {
            transform_error(
                &Vector1::new(error_at(t)),
                &Vector1::new(rate_at(t)),
                &envelope.select(t, &Vector1::new(error_at(t))),
            )
            .expect("inside the band")
        };
        let now = q_at(t);
        let envelope_now = envelope.select(t, &Vector1::new(error_at(t)));
        let back = envelope_now.value[0] * 2.0 / PI * now.position[0].atan();
        assert!((back - error_at(t)).abs() < 1e-15);
        let numeric = (q_at(t + h).position[0] - q_at(t - h).position[0]) / (2.0 * h);
        assert!(
            (numeric - now.velocity[0]).abs() < 1e-5 * now.velocity[0].abs().max(1.0),
            "{numeric} vs {}",
            now.velocity[0]
        );
    }

    #[test]
    fn outside_the_band_is_an_error_naming_the_joint() {
        let envelope = Envelope::<2>::new(&PAPER, 0.0, &nalgebra::Vector2::new(0.005, 0.005));
        let error = nalgebra::Vector2::new(0.001, 0.03);
        let result = transform_error(&error, &nalgebra::Vector2::zeros(), &envelope.select(0.0, &error));
        assert!(matches!(result, Err(TransformError::OutsideBand { joint_idx: 1, .. })), "{result:?}");
    }

    #[test]
    fn rearm_puts_the_error_inside_a_band_that_shrinks_to_the_same_steady_state() {
        let mut envelope = Envelope::<1>::new(&PAPER, 0.0, &Vector1::new(0.005));
        let far = Vector1::new(-0.08);
        assert!(!envelope.contains(3.0, &far));
        envelope.rearm(&PAPER, 3.0, &far, 0.8);
        assert!(envelope.contains(3.0, &far));
        let (upper, _) = envelope.bounds(3.0);
        assert!((upper[0] - 0.1).abs() < 1e-12);
        let (late, _) = envelope.bounds(30.0);
        assert!((late[0] - PAPER.steady_state).abs() < 1e-12);
    }
}
