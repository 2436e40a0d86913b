//! Why a scenario's reference cannot be tracked: the error of [`super::check`], which a scenario's loading
//! error carries too.

use control_core::kinematics::IkSolveError;

/// Why the reference cannot be tracked; the first violation in time.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Infeasible {
    #[error("the reference cannot be built: {0}")]
    Unbuildable(#[from] control_core::reference::TrajectoryBuildError),
    #[error(
        "run.duration = inf needs a reference that repeats (circle, lemniscate) or ends (waypoints, csv); this one \
         goes on changing for ever (the paper's Eq. 32 drifts 0.01 m/s in x and leaves the workspace)"
    )]
    Endless,
    #[error("the reference leaves the arm's reach at t = {time:.3} s: {source}")]
    Unreachable { time: f64, source: IkSolveError },
    #[error(
        "the reference comes too close to a singularity at t = {time:.3} s: manipulability {manipulability:.3e} \
         is under limits.min_manipulability = {floor:.3e}"
    )]
    NearSingular { time: f64, manipulability: f64, floor: f64 },
    #[error(
        "the reference puts joint {joint} at {value:.4} at t = {time:.3} s, outside its limits [{lower:.4}, {upper:.4}]",
        joint = joint_idx + 1
    )]
    Position { time: f64, joint_idx: usize, value: f64, lower: f64, upper: f64 },
    #[error(
        "the reference moves joint {joint} at {value:.4} per s at t = {time:.3} s, beyond its velocity limit {limit:.4}",
        joint = joint_idx + 1
    )]
    Velocity { time: f64, joint_idx: usize, value: f64, limit: f64 },
    #[error(
        "the reference needs {value:.1} N m on joint {joint} at t = {time:.3} s, beyond limits.torque[{joint_idx}] = \
         {limit:.1} N m (the nominal model's torque along the reference, before any feedback)",
        joint = joint_idx + 1
    )]
    Torque { time: f64, joint_idx: usize, value: f64, limit: f64 },
}
