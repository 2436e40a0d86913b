//! Signed powers and the sign function of Section 2.2: `[z]^0 = sign(z)` (0 at 0), `[z]^phi = |z|^phi sign(z)`.

use nalgebra::SVector;

/// `[z]^0`: 1 for z > 0, 0 for z = 0, -1 otherwise (the paper's convention, not `f64::signum`).
#[inline]
pub fn sign(value: f64) -> f64 {
    if value > 0.0 {
        1.0
    } else if value < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// `[z]^phi = |z|^phi sign(z)` for phi > 0.
#[inline]
pub fn signed_power(value: f64, exponent: f64) -> f64 {
    sign(value) * value.abs().powf(exponent)
}

/// Element-wise `[z]^phi` of a vector.
#[inline]
pub fn signed_power_vec<const N: usize>(value: &SVector<f64, N>, exponent: f64) -> SVector<f64, N> {
    value.map(|v| signed_power(v, exponent))
}

/// Element-wise `[z]^0` of a vector.
#[inline]
pub fn sign_vec<const N: usize>(value: &SVector<f64, N>) -> SVector<f64, N> {
    value.map(sign)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sign_is_zero_at_zero() {
        for (value, expected) in [(2.0, 1.0), (-0.5, -1.0), (0.0, 0.0), (-0.0, 0.0)] {
            assert_eq!(sign(value), expected, "sign({value})");
        }
    }

    #[test]
    fn signed_power_keeps_the_sign() {
        for (value, exponent, expected) in
            [(4.0, 0.5, 2.0), (-4.0, 0.5, -2.0), (-8.0, 1.0 / 3.0, -2.0), (0.0, 1.5, 0.0)]
        {
            let got = signed_power(value, exponent);
            assert!((got - expected).abs() < 1e-12, "[{value}]^{exponent} = {got}, expected {expected}");
        }
    }
}
