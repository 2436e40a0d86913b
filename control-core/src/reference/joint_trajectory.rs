//! One joint reference type for every trajectory kind, built once before the run.

use nalgebra::SVector;

use super::ik::{ik_table, IkTableError, IkTableSettings, TipKinematics};
use super::path::{Circle, Lemniscate};
use super::spline::JointSpline;
use super::waypoints::Waypoints;
use crate::kinematics::Arm3Kinematics;
use crate::model::ArmParams;
use crate::state::JointReference;
use crate::trajectory::{CartesianReference, PaperTrajectory};

/// A tip path, in closed form or by waypoints.
#[derive(Debug, Clone, PartialEq)]
pub enum CartesianPath {
    /// Eq. (32), as [`PaperTrajectory::cartesian`] (aperiodic: X drifts by -0.01 m/s).
    Paper(PaperTrajectory),
    Circle(Circle),
    Lemniscate(Lemniscate),
    Waypoints(Waypoints<3>),
}

impl CartesianPath {
    /// The paper's path, Eq. (32).
    pub fn paper() -> Self {
        // The Cartesian path of Eq. (32) does not depend on the arm; the kinematics only serve PaperTrajectory's own IK.
        Self::Paper(PaperTrajectory::new(Arm3Kinematics::from_params(&ArmParams::paper())))
    }

    /// The tip reference at `time` (s).
    pub fn at(&self, time: f64) -> CartesianReference {
        match self {
            Self::Paper(paper) => paper.cartesian(time),
            Self::Circle(circle) => circle.at(time),
            Self::Lemniscate(lemniscate) => lemniscate.at(time),
            Self::Waypoints(waypoints) => waypoints.cartesian(time),
        }
    }

    /// When a path that ends reaches its last point (s).
    pub fn end_time(&self) -> Option<f64> {
        match self {
            Self::Waypoints(waypoints) => Some(waypoints.end_time()),
            Self::Paper(_) | Self::Circle(_) | Self::Lemniscate(_) => None,
        }
    }

    /// The period (s) of a closed path.
    pub fn period(&self) -> Option<f64> {
        match self {
            Self::Circle(circle) => Some(circle.period()),
            Self::Lemniscate(lemniscate) => Some(lemniscate.period()),
            Self::Paper(_) | Self::Waypoints(_) => None,
        }
    }
}

/// The validated content of a `[trajectory]` section: what to follow, before any IK.
#[derive(Debug, Clone, PartialEq)]
pub enum TrajectorySpec<const N: usize> {
    /// The paper's Eq. (32).
    Paper,
    Cartesian(CartesianPath),
    JointWaypoints(Waypoints<N>),
    /// A joint table read from CSV.
    JointTable(JointSpline<N>),
}

/// A trajectory could not be turned into a joint reference.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TrajectoryBuildError {
    #[error("run duration {duration} s must be positive and finite to tabulate an aperiodic path")]
    BadDuration { duration: f64 },
    #[error(transparent)]
    IkTable(#[from] IkTableError),
}

/// A joint reference z_d(t) with z_d' and z_d'', from any trajectory kind. Cartesian kinds are tabulated
/// through the arm's IK when built ([`ik_table`]), so [`Self::joint_reference`] is a spline or quintic
/// evaluation in every case: it allocates nothing and cannot fail.
#[derive(Debug, Clone, PartialEq)]
pub enum JointTrajectory<const N: usize> {
    JointWaypoints(Waypoints<N>),
    JointTable(JointSpline<N>),
    /// A tip path and its joint table.
    Cartesian {
        path: CartesianPath,
        table: JointSpline<N>,
    },
}

impl<const N: usize> JointTrajectory<N> {
    /// Builds the joint reference of `spec` for `arm`. Closed paths are tabulated over one period with periodic
    /// ends; the paper's path over [0, `duration`]; Cartesian waypoints over [0, last time].
    pub fn new<K: TipKinematics<N>>(
        spec: TrajectorySpec<N>,
        arm: &K,
        settings: &IkTableSettings<N>,
        duration: f64,
    ) -> Result<Self, TrajectoryBuildError> {
        let path = match spec {
            TrajectorySpec::JointWaypoints(waypoints) => return Ok(Self::JointWaypoints(waypoints)),
            TrajectorySpec::JointTable(table) => return Ok(Self::JointTable(table)),
            TrajectorySpec::Paper => CartesianPath::paper(),
            TrajectorySpec::Cartesian(path) => path,
        };
        let (end, periodic) = match &path {
            CartesianPath::Circle(_) | CartesianPath::Lemniscate(_) => (path.period().unwrap_or(0.0), true),
            CartesianPath::Paper(_) => {
                if !(duration.is_finite() && duration > 0.0) {
                    return Err(TrajectoryBuildError::BadDuration { duration });
                }
                (duration, false)
            }
            // At rest from the last waypoint on: the table need not go further.
            CartesianPath::Waypoints(waypoints) => (waypoints.end_time().max(settings.step), false),
        };
        let table = ik_table(arm, |t| path.at(t).position, 0.0, end, periodic, settings)?;
        Ok(Self::Cartesian { path, table })
    }

    /// z_d, z_d', z_d'' at `time` (s). Allocates nothing.
    pub fn joint_reference(&self, time: f64) -> JointReference<N> {
        match self {
            Self::JointWaypoints(waypoints) => waypoints.joint_reference(time),
            Self::JointTable(table) | Self::Cartesian { table, .. } => table.joint_reference(time),
        }
    }

    /// The period (s) of a closed path: the reference repeats, so a run may last any duration.
    pub fn period(&self) -> Option<f64> {
        match self {
            Self::Cartesian { table, .. } => table.period(),
            Self::JointWaypoints(_) | Self::JointTable(_) => None,
        }
    }

    /// When the reference comes to rest at its final point (s); None for a periodic one.
    pub fn end_time(&self) -> Option<f64> {
        match self {
            Self::JointWaypoints(waypoints) => Some(waypoints.end_time()),
            Self::JointTable(table) => Some(table.end_time()),
            Self::Cartesian { path: CartesianPath::Waypoints(waypoints), .. } => Some(waypoints.end_time()),
            Self::Cartesian { table, .. } => table.period().is_none().then(|| table.end_time()),
        }
    }

    /// The tip reference of a Cartesian kind at `time` (s), for plots and metrics.
    pub fn cartesian(&self, time: f64) -> Option<CartesianReference> {
        match self {
            Self::Cartesian { path, .. } => Some(path.at(time)),
            Self::JointWaypoints(_) | Self::JointTable(_) => None,
        }
    }

    /// The joint position at t = 0 (rad), e.g. to start the arm on the reference.
    pub fn initial_position(&self) -> SVector<f64, N> {
        self.joint_reference(0.0).position
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{Vector2, Vector3};

    use super::*;
    use crate::reference::ik::table_tracking_error;
    use crate::reference::ik::test_arm::three_link_arm;
    use crate::reference::test_support::{assert_c2_at, assert_derivatives_consistent};

    fn settings() -> IkTableSettings<3> {
        IkTableSettings::new(Vector3::new(0.0, 1.0, -1.5), Vector3::zeros())
    }

    #[test]
    fn every_kind_gives_a_continuous_reference() {
        // The paper's arm: the paper's path is in its workspace.
        let arm = Arm3Kinematics::from_params(&ArmParams::paper());
        let circle =
            Circle::new(Vector3::new(0.5, 0.0, 0.5), 0.1, Vector3::y(), Vector3::z(), 1.5, 0.3).expect("valid");
        let lemniscate =
            Lemniscate::new(Vector3::new(0.5, 0.0, 0.5), 0.1, 0.08, Vector3::y(), Vector3::z(), 2.0).expect("valid");
        let tip_waypoints = Waypoints::new(
            vec![0.2, 1.0, 1.6],
            vec![Vector3::new(0.5, 0.0, 0.5), Vector3::new(0.6, 0.1, 0.4), Vector3::new(0.5, -0.1, 0.6)],
        )
        .expect("valid");
        let joint_waypoints =
            Waypoints::new(vec![0.0, 1.0], vec![Vector3::zeros(), Vector3::new(0.3, 0.2, -0.1)]).expect("valid");
        let cases: [(TrajectorySpec<3>, Option<f64>, Option<f64>); 5] = [
            (TrajectorySpec::Cartesian(CartesianPath::Circle(circle)), Some(1.5), None),
            (TrajectorySpec::Cartesian(CartesianPath::Lemniscate(lemniscate)), Some(2.0), None),
            (TrajectorySpec::Cartesian(CartesianPath::Waypoints(tip_waypoints)), None, Some(1.6)),
            (TrajectorySpec::JointWaypoints(joint_waypoints), None, Some(1.0)),
            (TrajectorySpec::Paper, None, Some(1.0)),
        ];
        for (spec, period, end_time) in cases {
            let name = format!("{spec:?}");
            let trajectory = JointTrajectory::new(spec, &arm, &settings(), 1.0).expect(&name);
            assert_eq!((trajectory.period(), trajectory.end_time()), (period, end_time), "{name}");
            // Off t = 0 and the end, where an aperiodic table starts and stops holding.
            let to = end_time.map_or(3.5, |end| end - 1e-5);
            assert_derivatives_consistent(&|t| trajectory.joint_reference(t), 1e-5, to);
            if let Some(period) = period {
                assert_c2_at(&|t| trajectory.joint_reference(t), period, 1e-7);
            }
            if let JointTrajectory::Cartesian { table, path } = &trajectory {
                let times = (0..1000).map(|k| 0.00041 + k as f64 * 0.000997);
                let error = table_tracking_error(&arm, table, |t| path.at(t), times);
                // Minimum-jerk waypoints step their jerk at every waypoint, which a cubic table follows to O(h^2)
                // in velocity there (about 1e-7 m/s at h = 1 ms); the smooth paths do to about 1e-9 m/s.
                assert!(error.position < 1e-6 && error.velocity < 1e-6, "{name}: {error:?}");
                assert!(trajectory.cartesian(0.5).is_some());
            } else {
                assert!(trajectory.cartesian(0.5).is_none());
            }
        }
    }

    #[test]
    fn a_joint_table_passes_through() {
        let table = JointSpline::from_knots(
            vec![0.0, 1.0, 3.0],
            vec![Vector2::zeros(), Vector2::new(1.0, 0.0), Vector2::new(0.0, 1.0)],
            super::super::spline::SplineEnds::Natural,
        )
        .expect("builds");
        let trajectory = JointTrajectory::JointTable(table);
        assert_eq!(trajectory.end_time(), Some(3.0));
        assert_eq!(trajectory.joint_reference(1.0).position, Vector2::new(1.0, 0.0));
    }

    #[test]
    fn the_paper_path_needs_a_duration() {
        let err = JointTrajectory::new(TrajectorySpec::Paper, &three_link_arm(), &settings(), 0.0);
        assert_eq!(err, Err(TrajectoryBuildError::BadDuration { duration: 0.0 }));
    }
}
