//! The non-singular integral sliding surface (25) and the adaptive super-twisting reaching law (8), (9), (29).

use nalgebra::SVector;

use crate::signal::{sign, signed_power};

/// Constants of the NISMS (25).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfaceParams {
    /// beta > 0.
    pub beta: f64,
    /// h >= 2, an integer in the paper (3).
    pub h: f64,
    /// sigma_0.
    pub sigma0: f64,
    /// sigma_1.
    pub sigma1: f64,
}

/// The integrand N of Eq. (25): N = [sigma_1 ([q2]^(beta/(h-1)) + sigma_0 [q1]^(beta/h))]^((h-2)/beta).
/// Symbols: q1 = transformed position error, q2 = its rate.
#[inline]
pub fn surface_integrand(params: &SurfaceParams, q1: f64, q2: f64) -> f64 {
    let inner = params.sigma1
        * (signed_power(q2, params.beta / (params.h - 1.0)) + params.sigma0 * signed_power(q1, params.beta / params.h));
    signed_power(inner, (params.h - 2.0) / params.beta)
}

/// The NISMS s = q2 - q2(0) + integral of N, Eq. (25). The integral is kept as a state (explicit Euler), so s(0) = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlidingSurface<const N: usize> {
    pub params: SurfaceParams,
    /// q2 at the anchor (t = 0, or when the controller re-armed).
    pub initial_rate: SVector<f64, N>,
    /// The integral of N up to the current cycle.
    pub integral: SVector<f64, N>,
}

impl<const N: usize> SlidingSurface<N> {
    pub fn new(params: SurfaceParams) -> Self {
        Self { params, initial_rate: SVector::zeros(), integral: SVector::zeros() }
    }

    /// Starts the surface at the current transformed rate, so that s = 0 now.
    pub fn anchor(&mut self, q2: &SVector<f64, N>) {
        self.initial_rate = *q2;
        self.integral = SVector::zeros();
    }

    /// Returns (s, N) for the current cycle and advances the integral by `dt` N.
    pub fn evaluate(
        &mut self,
        q1: &SVector<f64, N>,
        q2: &SVector<f64, N>,
        dt: f64,
    ) -> (SVector<f64, N>, SVector<f64, N>) {
        let integrand =
            SVector::<f64, N>::from_fn(|joint_idx, _| surface_integrand(&self.params, q1[joint_idx], q2[joint_idx]));
        let surface = q2 - self.initial_rate + self.integral;
        self.integral += integrand * dt;
        (surface, integrand)
    }
}

/// Constants of the adaptive super-twisting law, Eqs. (8), (9).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuperTwistingParams {
    /// epsilon: growth rate of rho_0 (1/s).
    pub epsilon: f64,
    pub v10: f64,
    pub v20: f64,
    pub v30: f64,
    pub v40: f64,
    /// delta_omega: rho_0 grows while |s| >= delta_omega.
    pub delta_omega: f64,
    /// rho_0(0).
    pub rho_initial: f64,
    /// The cap on rho_0 (decision 20 of docs/method.md); infinity for none.
    pub rho_max: f64,
}

/// The adaptive super-twisting reaching term u_astw of Eq. (29) with gains (8) and adaptation (9), per joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuperTwisting<const N: usize> {
    pub params: SuperTwistingParams,
    /// rho_0 per joint.
    pub rho: SVector<f64, N>,
    /// The integral of v3 [s]^0 + v4 s up to the current cycle.
    pub integral: SVector<f64, N>,
}

impl<const N: usize> SuperTwisting<N> {
    pub fn new(params: SuperTwistingParams) -> Self {
        Self { params, rho: SVector::repeat(params.rho_initial), integral: SVector::zeros() }
    }

    /// u_astw = v1 [s]^(1/2) + v2 s + integral (v3 [s]^0 + v4 s) with v1 = v10 sqrt(rho), v2 = v20 rho,
    /// v3 = v30 rho, v4 = v40 rho^2 (8); then advances the integral and rho_0 (9) by one step of `dt`.
    pub fn evaluate(&mut self, surface: &SVector<f64, N>, dt: f64) -> SVector<f64, N> {
        let p = &self.params;
        let mut out = SVector::zeros();
        for joint_idx in 0..N {
            let s = surface[joint_idx];
            let rho = self.rho[joint_idx];
            let (v1, v2, v3, v4) = (p.v10 * rho.sqrt(), p.v20 * rho, p.v30 * rho, p.v40 * rho * rho);
            out[joint_idx] = v1 * signed_power(s, 0.5) + v2 * s + self.integral[joint_idx];
            self.integral[joint_idx] += dt * (v3 * sign(s) + v4 * s);
            if s.abs() >= p.delta_omega {
                self.rho[joint_idx] = (rho + p.epsilon * dt).min(p.rho_max);
            }
        }
        out
    }

    /// Clears the integral term (used when the controller re-arms after a hold); rho_0 is kept.
    pub fn reset_integral(&mut self) {
        self.integral = SVector::zeros();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector1;

    const PAPER_SURFACE: SurfaceParams = SurfaceParams { beta: 3.0, h: 3.0, sigma0: 50.0, sigma1: 10.0 };

    #[test]
    fn integrand_with_paper_exponents() {
        // Decision 17 of docs/method.md: exponents 3/2, 1 and 1/3.
        for (q1, q2) in [(0.1, 0.2), (-0.3, 0.05), (0.0, -1.0), (2.0, 0.0)] {
            let expected = signed_power(10.0 * (signed_power(q2, 1.5) + 50.0 * q1), 1.0 / 3.0);
            assert!((surface_integrand(&PAPER_SURFACE, q1, q2) - expected).abs() < 1e-12);
        }
    }

    #[test]
    fn surface_is_zero_at_its_anchor() {
        let mut surface = SlidingSurface::<1>::new(PAPER_SURFACE);
        let (q1, q2) = (Vector1::new(0.4), Vector1::new(-1.3));
        surface.anchor(&q2);
        let (s, _) = surface.evaluate(&q1, &q2, 1e-3);
        assert_eq!(s[0], 0.0);
    }

    #[test]
    fn the_sliding_motion_drives_the_transformed_error_to_zero() {
        // On s = 0, q2' = -N (26): integrate it and check that q1 and q2 reach a small neighbourhood of 0.
        let tuned = SurfaceParams { sigma0: 10.0, sigma1: 50.0, ..PAPER_SURFACE };
        let (mut q1, mut q2) = (0.5, 0.0);
        let dt = 1e-4;
        for _ in 0..100_000 {
            let n = surface_integrand(&tuned, q1, q2);
            q1 += dt * q2;
            q2 -= dt * n;
        }
        assert!(q1.abs() < 1e-3 && q2.abs() < 1e-2, "q1 {q1} q2 {q2}");
    }

    #[test]
    fn super_twisting_stabilises_a_perturbed_first_order_surface() {
        // s' = chi(t) - u_astw (30) with a bounded, Lipschitz perturbation.
        let params = SuperTwistingParams {
            epsilon: 3.0,
            v10: 2.0,
            v20: 6.0,
            v30: 10.0,
            v40: 100.0,
            delta_omega: 1e-3,
            rho_initial: 1.0,
            rho_max: 20.0,
        };
        let mut law = SuperTwisting::<1>::new(params);
        let mut s = Vector1::new(1.0);
        let dt = 1e-4;
        let mut worst_late = 0.0_f64;
        for k in 0..50_000 {
            let t = k as f64 * dt;
            let u = law.evaluate(&s, dt);
            s[0] += dt * (2.0 * (3.0 * t).sin() - u[0]);
            if t > 3.0 {
                worst_late = worst_late.max(s[0].abs());
            }
        }
        assert!(worst_late < 1e-3, "|s| after 3 s reached {worst_late}");
        assert!(law.rho[0] <= 20.0);
    }
}
