//! Closed-form tip paths with analytic first and second derivatives.

use core::f64::consts::PI;

use nalgebra::{Unit, Vector3};

use crate::trajectory::CartesianReference;

/// Tolerance on |u| = |v| = 1 and u . v = 0 for the plane of a path.
pub const PLANE_TOLERANCE: f64 = 1e-9;

/// A path's parameters are not usable. `field` is the parameter's name (`radius`, `u`, ...).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CartesianPathError {
    #[error("{field} = {value} must be a finite number")]
    NotFinite { field: &'static str, value: f64 },
    #[error("{field} = {value} must be positive")]
    NotPositive { field: &'static str, value: f64 },
    #[error("{field} has length {norm}, must be a unit vector (within {PLANE_TOLERANCE})")]
    NotUnit { field: &'static str, norm: f64 },
    #[error("u and v must be orthogonal (u . v = {dot}, tolerance {PLANE_TOLERANCE})")]
    NotOrthogonal { dot: f64 },
}

fn finite_vector(field: &'static str, value: &Vector3<f64>) -> Result<(), CartesianPathError> {
    match value.iter().find(|v| !v.is_finite()) {
        Some(&value) => Err(CartesianPathError::NotFinite { field, value }),
        None => Ok(()),
    }
}

fn positive(field: &'static str, value: f64) -> Result<f64, CartesianPathError> {
    if !value.is_finite() {
        Err(CartesianPathError::NotFinite { field, value })
    } else if value <= 0.0 {
        Err(CartesianPathError::NotPositive { field, value })
    } else {
        Ok(value)
    }
}

/// The in-plane unit vectors (u, v) of a path.
type Plane = (Unit<Vector3<f64>>, Unit<Vector3<f64>>);

/// The plane (u, v): both unit and orthogonal within [`PLANE_TOLERANCE`]; the vectors are not normalised
/// silently, so that a typo in a file is an error and not a different plane.
fn plane(u: Vector3<f64>, v: Vector3<f64>) -> Result<Plane, CartesianPathError> {
    finite_vector("u", &u)?;
    finite_vector("v", &v)?;
    for (field, axis) in [("u", &u), ("v", &v)] {
        let norm = axis.norm();
        if (norm - 1.0).abs() > PLANE_TOLERANCE {
            return Err(CartesianPathError::NotUnit { field, norm });
        }
    }
    let dot = u.dot(&v);
    if dot.abs() > PLANE_TOLERANCE {
        return Err(CartesianPathError::NotOrthogonal { dot });
    }
    Ok((Unit::new_normalize(u), Unit::new_normalize(v)))
}

/// A circle in the plane (u, v) through `center`: p = c + r (cos(w t + phase) u + sin(w t + phase) v),
/// w = 2 pi / period. Units: m, s, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    center: Vector3<f64>,
    radius: f64,
    u: Unit<Vector3<f64>>,
    v: Unit<Vector3<f64>>,
    period: f64,
    phase: f64,
}

impl Circle {
    pub fn new(
        center: Vector3<f64>,
        radius: f64,
        u: Vector3<f64>,
        v: Vector3<f64>,
        period: f64,
        phase: f64,
    ) -> Result<Self, CartesianPathError> {
        finite_vector("center", &center)?;
        let radius = positive("radius", radius)?;
        let period = positive("period", period)?;
        if !phase.is_finite() {
            return Err(CartesianPathError::NotFinite { field: "phase", value: phase });
        }
        let (u, v) = plane(u, v)?;
        Ok(Self { center, radius, u, v, period, phase })
    }

    pub fn period(&self) -> f64 {
        self.period
    }

    /// p, p' = r w (-sin u + cos v), p'' = -r w^2 (cos u + sin v), at angle w t + phase.
    pub fn at(&self, time: f64) -> CartesianReference {
        let w = 2.0 * PI / self.period;
        let (sin, cos) = (w * time + self.phase).sin_cos();
        let (u, v) = (self.u.into_inner(), self.v.into_inner());
        let radial = u * cos + v * sin;
        CartesianReference {
            position: self.center + radial * self.radius,
            velocity: (v * cos - u * sin) * (self.radius * w),
            acceleration: radial * (-self.radius * w * w),
        }
    }
}

/// The lemniscate of Gerono in the plane (u, v): p = c + a sin(w t) u + (b / 2) sin(2 w t) v, w = 2 pi / period.
/// `a` is the half width along u, `b / 2` the half height along v. Units: m, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lemniscate {
    center: Vector3<f64>,
    a: f64,
    b: f64,
    u: Unit<Vector3<f64>>,
    v: Unit<Vector3<f64>>,
    period: f64,
}

impl Lemniscate {
    pub fn new(
        center: Vector3<f64>,
        a: f64,
        b: f64,
        u: Vector3<f64>,
        v: Vector3<f64>,
        period: f64,
    ) -> Result<Self, CartesianPathError> {
        finite_vector("center", &center)?;
        let a = positive("a", a)?;
        let b = positive("b", b)?;
        let period = positive("period", period)?;
        let (u, v) = plane(u, v)?;
        Ok(Self { center, a, b, u, v, period })
    }

    pub fn period(&self) -> f64 {
        self.period
    }

    /// p, p' = a w cos(w t) u + b w cos(2 w t) v, p'' = -a w^2 sin(w t) u - 2 b w^2 sin(2 w t) v.
    pub fn at(&self, time: f64) -> CartesianReference {
        let w = 2.0 * PI / self.period;
        let (sin1, cos1) = (w * time).sin_cos();
        let (sin2, cos2) = (2.0 * w * time).sin_cos();
        let (u, v) = (self.u.into_inner(), self.v.into_inner());
        CartesianReference {
            position: self.center + u * (self.a * sin1) + v * (0.5 * self.b * sin2),
            velocity: u * (self.a * w * cos1) + v * (self.b * w * cos2),
            acceleration: u * (-self.a * w * w * sin1) + v * (-2.0 * self.b * w * w * sin2),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::test_support::{as_joint, assert_c2_at, assert_derivatives_consistent};

    fn tilted_plane() -> (Vector3<f64>, Vector3<f64>) {
        let u = Vector3::new(1.0, 1.0, 0.0).normalize();
        let v = Vector3::new(-1.0, 1.0, 2.0f64.sqrt()).normalize();
        (u, v)
    }

    #[test]
    fn circle_is_a_circle_with_consistent_derivatives() {
        let (u, v) = tilted_plane();
        let center = Vector3::new(0.5, 0.1, 0.6);
        let circle = Circle::new(center, 0.15, u, v, 2.5, 0.4).expect("valid");
        for k in 0..50 {
            let p = circle.at(0.1 * k as f64).position;
            assert!(((p - center).norm() - 0.15).abs() < 1e-15);
            assert!((p - center).dot(&u.cross(&v)).abs() < 1e-15);
        }
        let start = circle.at(0.0).position;
        assert!((start - (center + 0.15 * (0.4f64.cos() * u + 0.4f64.sin() * v))).norm() < 1e-15);
        assert!((circle.at(2.5 * 3.0).position - start).norm() < 1e-14);
        assert_derivatives_consistent(&|t| as_joint(circle.at(t)), -1.0, 6.0);
        assert_c2_at(&|t| as_joint(circle.at(t)), 2.5, 1e-8);
    }

    #[test]
    fn lemniscate_crosses_its_center_and_is_periodic() {
        let (u, v) = tilted_plane();
        let center = Vector3::new(0.4, 0.0, 0.5);
        let path = Lemniscate::new(center, 0.2, 0.1, u, v, 4.0).expect("valid");
        assert!((path.at(0.0).position - center).norm() < 1e-15);
        assert!((path.at(2.0).position - center).norm() < 1e-15);
        assert!((path.at(1.0).position - (center + 0.2 * u)).norm() < 1e-15);
        assert!((path.at(0.5).position - (center + 0.2 * 0.5f64.sqrt() * u + 0.05 * v)).norm() < 1e-15);
        assert_derivatives_consistent(&|t| as_joint(path.at(t)), -1.0, 9.0);
        assert_c2_at(&|t| as_joint(path.at(t)), 4.0, 1e-8);
    }

    #[test]
    fn bad_parameters_name_the_field() {
        let (u, v) = (Vector3::x(), Vector3::y());
        let c = Vector3::zeros();
        let cases: [(Result<Circle, CartesianPathError>, CartesianPathError); 7] = [
            (Circle::new(c, 0.0, u, v, 1.0, 0.0), CartesianPathError::NotPositive { field: "radius", value: 0.0 }),
            (Circle::new(c, 1.0, u, v, -1.0, 0.0), CartesianPathError::NotPositive { field: "period", value: -1.0 }),
            (
                Circle::new(c, f64::INFINITY, u, v, 1.0, 0.0),
                CartesianPathError::NotFinite { field: "radius", value: f64::INFINITY },
            ),
            (Circle::new(c, 1.0, 2.0 * u, v, 1.0, 0.0), CartesianPathError::NotUnit { field: "u", norm: 2.0 }),
            (Circle::new(c, 1.0, u, 0.5 * v, 1.0, 0.0), CartesianPathError::NotUnit { field: "v", norm: 0.5 }),
            (
                Circle::new(c, 1.0, u, Vector3::new(0.6, 0.8, 0.0), 1.0, 0.0),
                CartesianPathError::NotOrthogonal { dot: 0.6 },
            ),
            (
                Circle::new(Vector3::new(0.0, f64::INFINITY, 0.0), 1.0, u, v, 1.0, 0.0),
                CartesianPathError::NotFinite { field: "center", value: f64::INFINITY },
            ),
        ];
        for (got, expected) in cases {
            assert_eq!(got.expect_err("refused"), expected);
        }
        assert_eq!(
            Lemniscate::new(c, 1.0, 0.0, u, v, 1.0).expect_err("refused"),
            CartesianPathError::NotPositive { field: "b", value: 0.0 }
        );
        assert_eq!(
            CartesianPathError::NotUnit { field: "u", norm: 2.0 }.to_string(),
            "u has length 2, must be a unit vector (within 0.000000001)"
        );
    }
}
