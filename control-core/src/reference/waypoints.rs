//! Waypoints joined by minimum-jerk quintics, at rest at every waypoint.

use nalgebra::{SVector, Vector3};

use crate::state::JointReference;
use crate::trajectory::CartesianReference;

/// Waypoints could not be built. `index` is the waypoint's position in the lists.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum WaypointsBuildError {
    #[error("waypoints need at least one point")]
    Empty,
    #[error("{times} times but {points} points")]
    LengthMismatch { times: usize, points: usize },
    #[error("times[{index}] = {time} must be finite and not negative")]
    BadTime { index: usize, time: f64 },
    #[error("times[{index}] = {time} is not after the previous {previous}")]
    TimesNotIncreasing { index: usize, time: f64, previous: f64 },
    #[error("points[{index}][{coordinate}] = {value} is not finite")]
    PointNotFinite { index: usize, coordinate: usize, value: f64 },
}

/// Points x_k (D values each) at times t_k, joined by minimum-jerk quintics: on [t_k, t_k+1], with
/// T = t_k+1 - t_k and s = (t - t_k) / T,
/// x = x_k + (x_k+1 - x_k) (10 s^3 - 15 s^4 + 6 s^5), so x' = x'' = 0 at every waypoint.
/// Before t_0 the first point is held, after the last time the last.
#[derive(Debug, Clone, PartialEq)]
pub struct Waypoints<const D: usize> {
    times: Vec<f64>,
    points: Vec<SVector<f64, D>>,
}

/// Waypoints in joint space (rad).
pub type JointWaypoints<const N: usize> = Waypoints<N>;
/// Waypoints of the tip (m).
pub type CartesianWaypoints = Waypoints<3>;

impl<const D: usize> Waypoints<D> {
    /// `times` strictly increasing from t_0 >= 0, one point per time.
    pub fn new(times: Vec<f64>, points: Vec<SVector<f64, D>>) -> Result<Self, WaypointsBuildError> {
        if times.len() != points.len() {
            return Err(WaypointsBuildError::LengthMismatch { times: times.len(), points: points.len() });
        }
        if times.is_empty() {
            return Err(WaypointsBuildError::Empty);
        }
        for (index, &time) in times.iter().enumerate() {
            if !time.is_finite() || time < 0.0 {
                return Err(WaypointsBuildError::BadTime { index, time });
            }
            if index > 0 && time <= times[index - 1] {
                return Err(WaypointsBuildError::TimesNotIncreasing { index, time, previous: times[index - 1] });
            }
        }
        for (index, point) in points.iter().enumerate() {
            if let Some((coordinate, &value)) = point.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(WaypointsBuildError::PointNotFinite { index, coordinate, value });
            }
        }
        Ok(Self { times, points })
    }

    pub fn times(&self) -> &[f64] {
        &self.times
    }

    pub fn points(&self) -> &[SVector<f64, D>] {
        &self.points
    }

    /// The last waypoint's time (s): the point is held from then on.
    pub fn end_time(&self) -> f64 {
        self.times[self.times.len() - 1]
    }

    /// x, x', x'' at `time`: the quintic of the segment holding it, found by binary search. Allocates nothing.
    /// x' = (dx / T) (30 s^2 - 60 s^3 + 30 s^4), x'' = (dx / T^2) (60 s - 180 s^2 + 120 s^3).
    pub fn sample(&self, time: f64) -> (SVector<f64, D>, SVector<f64, D>, SVector<f64, D>) {
        let last = self.times.len() - 1;
        let rest = |k: usize| (self.points[k], SVector::zeros(), SVector::zeros());
        if time <= self.times[0] {
            return rest(0);
        }
        if time >= self.times[last] {
            return rest(last);
        }
        // times[k] <= time < times[k + 1]; a NaN time lands on segment 0 (and gives NaN), never out of bounds.
        let k = self.times.partition_point(|&t| t <= time).saturating_sub(1).min(last - 1);
        let duration = self.times[k + 1] - self.times[k];
        let s = (time - self.times[k]) / duration;
        let delta = self.points[k + 1] - self.points[k];
        let (s2, s3) = (s * s, s * s * s);
        let shape = s3 * (10.0 - 15.0 * s + 6.0 * s2);
        let rate = 30.0 * s2 * (1.0 - 2.0 * s + s2) / duration;
        let curvature = 60.0 * s * (1.0 - 3.0 * s + 2.0 * s2) / (duration * duration);
        (self.points[k] + delta * shape, delta * rate, delta * curvature)
    }

    /// The waypoints as a joint reference (D = the number of joints).
    pub fn joint_reference(&self, time: f64) -> JointReference<D> {
        let (position, velocity, acceleration) = self.sample(time);
        JointReference { position, velocity, acceleration }
    }
}

impl Waypoints<3> {
    /// The waypoints as a tip reference.
    pub fn cartesian(&self, time: f64) -> CartesianReference {
        let (position, velocity, acceleration): (Vector3<f64>, _, _) = self.sample(time);
        CartesianReference { position, velocity, acceleration }
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector2;

    use super::*;
    use crate::reference::test_support::{assert_c2_at, assert_derivatives_consistent};

    fn example() -> Waypoints<2> {
        Waypoints::new(
            vec![0.5, 1.0, 2.5, 2.7],
            vec![Vector2::new(0.0, 1.0), Vector2::new(1.0, -1.0), Vector2::new(0.5, 0.5), Vector2::new(-0.2, 0.0)],
        )
        .expect("valid")
    }

    #[test]
    fn passes_every_point_at_rest_and_holds_outside() {
        let w = example();
        for (&t, p) in w.times().iter().zip(w.points()) {
            for time in [t, t - 1e-12, t + 1e-12] {
                let r = w.joint_reference(time);
                assert!((r.position - p).norm() < 1e-9, "t = {time}");
                assert!(r.velocity.norm() < 1e-9 && r.acceleration.norm() < 1e-5, "t = {time}: {r:?}");
            }
        }
        assert_eq!(w.joint_reference(0.0).position, w.points()[0]);
        assert_eq!(w.joint_reference(9.0).position, w.points()[3]);
        assert_eq!(w.joint_reference(9.0).velocity, Vector2::zeros());
        assert_eq!(w.end_time(), 2.7);
        // Midway the quintic is half way, at its peak velocity 15/8 dx/T.
        let mid = w.joint_reference(1.75);
        assert!((mid.position - Vector2::new(0.75, -0.25)).norm() < 1e-15);
        assert!((mid.velocity - Vector2::new(-0.5, 1.5) * (15.0 / 8.0 / 1.5)).norm() < 1e-14);
    }

    #[test]
    fn is_c2_everywhere() {
        let w = example();
        for &t in w.times() {
            assert_c2_at(&|t| w.joint_reference(t), t, 1e-6);
        }
        assert_derivatives_consistent(&|t| w.joint_reference(t), 0.0, 3.0);
    }

    #[test]
    fn a_nan_time_does_not_panic() {
        assert!(example().joint_reference(f64::NAN).position[0].is_nan());
    }

    #[test]
    fn a_single_point_is_held() {
        let w = Waypoints::new(vec![0.0], vec![Vector3::new(0.1, 0.2, 0.3)]).expect("valid");
        assert_eq!(w.cartesian(5.0).position, Vector3::new(0.1, 0.2, 0.3));
    }

    #[test]
    fn bad_waypoints_name_the_index() {
        let p = |x: f64| Vector2::new(x, 0.0);
        let cases = [
            (Waypoints::new(vec![], vec![]), WaypointsBuildError::Empty),
            (
                Waypoints::new(vec![0.0], vec![p(0.0), p(1.0)]),
                WaypointsBuildError::LengthMismatch { times: 1, points: 2 },
            ),
            (
                Waypoints::new(vec![-0.1, 1.0], vec![p(0.0), p(1.0)]),
                WaypointsBuildError::BadTime { index: 0, time: -0.1 },
            ),
            (
                Waypoints::new(vec![0.0, 1.0, 1.0], vec![p(0.0), p(1.0), p(2.0)]),
                WaypointsBuildError::TimesNotIncreasing { index: 2, time: 1.0, previous: 1.0 },
            ),
            (
                Waypoints::new(vec![0.0, 1.0], vec![p(0.0), Vector2::new(1.0, f64::INFINITY)]),
                WaypointsBuildError::PointNotFinite { index: 1, coordinate: 1, value: f64::INFINITY },
            ),
        ];
        for (got, expected) in cases {
            assert_eq!(got.expect_err("refused"), expected);
        }
    }
}
