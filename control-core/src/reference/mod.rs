//! Trajectories as data: tip paths (circle, lemniscate, waypoints), joint waypoints and joint tables, all
//! turned before the run into a [`JointTrajectory`] whose per-cycle evaluation allocates nothing.
//!
//! - [`path`]: closed-form tip paths with analytic derivatives.
//! - [`waypoints`]: minimum-jerk quintics through waypoints, in joint or tip space.
//! - [`spline`]: C2 cubic joint tables ([`JointSpline`]), uniform or not, periodic or not.
//! - [`ik`]: damped-least-squares IK for any serial arm ([`TipKinematics`]) and the joint table of a tip path.
//! - [`joint_trajectory`]: the unified [`JointTrajectory`].
//! - [`motion`]: commanded motions tabulated per cycle ([`Motion`]) and the [`Timeline`] of a commanded run.
//!
//! The paper's Eq. (32) with its closed-form IK stays in [`crate::trajectory`]; here it is one more tip path,
//! tabulated through the IK of any arm.

pub mod ik;
pub mod joint_trajectory;
pub mod motion;
pub mod path;
pub mod spline;
pub mod waypoints;

#[cfg(any(test, feature = "test-checks"))]
#[doc(hidden)]
pub mod test_support;

pub use ik::{
    ik_table, solve_tip_position, table_tracking_error, IkSettings, IkTableError, IkTableSettings, TableTrackingError,
    TipIkError, TipKinematics,
};
pub use joint_trajectory::{CartesianPath, JointTrajectory, TrajectoryBuildError, TrajectorySpec};
pub use motion::{Motion, Timeline};
pub use path::{CartesianPathError, Circle, Lemniscate};
pub use spline::{JointSpline, SplineBuildError, SplineEnds};
pub use waypoints::{CartesianWaypoints, JointWaypoints, Waypoints, WaypointsBuildError};
