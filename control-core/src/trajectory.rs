//! The reference z_d(t) a run tracks: the paper's end-effector trajectory (32) through the arm's inverse
//! kinematics, for the paper's arm.

use std::sync::Arc;

use nalgebra::{SVector, Vector3};

use crate::kinematics::{Arm3Kinematics, IkSolveError};
use crate::reference::{CartesianPath, JointTrajectory, Timeline, TrajectoryBuildError};
use crate::state::JointReference;

/// Eq. (32): X = 0.85 - 0.01 t, Y = 0.2 + 0.2 sin(0.5 t), Z = 0.7 + 0.2 cos(0.5 t) (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperTrajectory {
    pub kinematics: Arm3Kinematics,
}

/// A Cartesian point with its first two time derivatives (m, m/s, m/s^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartesianReference {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub acceleration: Vector3<f64>,
}

impl PaperTrajectory {
    pub fn new(kinematics: Arm3Kinematics) -> Self {
        Self { kinematics }
    }

    /// The Cartesian reference of Eq. (32) at `time` (s).
    pub fn cartesian(&self, time: f64) -> CartesianReference {
        let (sin, cos) = (0.5 * time).sin_cos();
        CartesianReference {
            position: Vector3::new(0.85 - 0.01 * time, 0.2 + 0.2 * sin, 0.7 + 0.2 * cos),
            velocity: Vector3::new(-0.01, 0.1 * cos, -0.1 * sin),
            acceleration: Vector3::new(0.0, -0.05 * sin, -0.05 * cos),
        }
    }

    /// The joint reference at `time`: elbow-up inverse kinematics, qd' = J^-1 X', qd'' = J^-1 (X'' - J' qd').
    pub fn joint_reference(&self, time: f64) -> Result<JointReference<3>, IkSolveError> {
        let c = self.cartesian(time);
        let (position, velocity, acceleration) =
            self.kinematics.joint_reference(&c.position, &c.velocity, &c.acceleration)?;
        Ok(JointReference { position, velocity, acceleration })
    }
}

/// The joint reference of a run, for the arm's N joints, evaluated without allocating. Cloning it allocates
/// nothing for a tabulated reference (the table is shared).
#[derive(Debug, Clone, PartialEq)]
pub enum Reference<const N: usize> {
    /// Eq. (32) on the paper's arm (N = 3), solved per cycle by the analytic inverse kinematics.
    Paper(PaperTrajectory),
    /// Another tip path on the paper's arm (N = 3), solved per cycle by the analytic inverse kinematics.
    Analytic { path: CartesianPath, kinematics: Arm3Kinematics },
    /// A joint-space reference (waypoints, a CSV table) or a tip path tabulated through the arm's inverse
    /// kinematics before the run.
    Table(Arc<JointTrajectory<N>>),
    /// `base` with commanded motions over it, each from its first cycle on (cycle k at t = k dt; a time off
    /// the grid takes the nearest cycle).
    Commanded { base: Box<Reference<N>>, timeline: Arc<Timeline<N>>, dt: f64 },
}

/// The reference of a scenario could not be built or evaluated.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ReferenceError {
    #[error(transparent)]
    Ik(#[from] IkSolveError),
    #[error(transparent)]
    Build(#[from] TrajectoryBuildError),
}

fn widen<const N: usize>(r: &JointReference<3>) -> JointReference<N> {
    let widen = |v: &Vector3<f64>| SVector::<f64, N>::from_fn(|i, _| v[i]);
    JointReference { position: widen(&r.position), velocity: widen(&r.velocity), acceleration: widen(&r.acceleration) }
}

impl<const N: usize> Reference<N> {
    /// z_d(t) with its first two derivatives at `time` (s).
    pub fn joint_reference(&self, time: f64) -> Result<JointReference<N>, IkSolveError> {
        match self {
            Self::Paper(paper) => Ok(widen(&paper.joint_reference(time)?)),
            Self::Analytic { path, kinematics } => {
                let c = path.at(time);
                let (position, velocity, acceleration) =
                    kinematics.joint_reference(&c.position, &c.velocity, &c.acceleration)?;
                Ok(widen(&JointReference { position, velocity, acceleration }))
            }
            Self::Table(table) => Ok(table.joint_reference(time)),
            Self::Commanded { base, timeline, dt } => {
                let seq = Self::cycle(time, *dt);
                match timeline.active(seq) {
                    Some(motion) => Ok(motion.at(seq)),
                    None => base.joint_reference(time),
                }
            }
        }
    }

    /// The cycle of `time` on a grid of period `dt`.
    fn cycle(time: f64, dt: f64) -> u64 {
        (time / dt).round().max(0.0) as u64
    }

    /// The period, for a reference that repeats (it then runs for any duration).
    pub fn period(&self) -> Option<f64> {
        match self {
            Self::Paper(_) => None,
            Self::Analytic { path, .. } => path.period(),
            Self::Table(table) => table.period(),
            Self::Commanded { base, timeline, .. } if timeline.motions().is_empty() => base.period(),
            Self::Commanded { .. } => None,
        }
    }

    /// When a reference that ends reaches its last point (s); after it, the reference holds that point.
    pub fn end_time(&self) -> Option<f64> {
        match self {
            Self::Paper(_) => None,
            Self::Analytic { path, .. } => path.end_time(),
            Self::Table(table) => table.end_time(),
            Self::Commanded { base, timeline, dt } => match timeline.motions().last() {
                Some(last) => Some(last.end_seq() as f64 * dt),
                None => base.end_time(),
            },
        }
    }

    /// The tip's Cartesian reference at `time`, for references given as a tip path.
    pub fn cartesian(&self, time: f64) -> Option<CartesianReference> {
        match self {
            Self::Paper(paper) => Some(paper.cartesian(time)),
            Self::Analytic { path, .. } => Some(path.at(time)),
            Self::Table(table) => table.cartesian(time),
            Self::Commanded { base, timeline, dt } => match timeline.active(Self::cycle(time, *dt)) {
                Some(_) => None,
                None => base.cartesian(time),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::ArmParams;

    #[test]
    fn joint_reference_reproduces_the_cartesian_path() {
        let trajectory = PaperTrajectory::new(Arm3Kinematics::from_params(&ArmParams::paper()));
        for step in 0..=40 {
            let time = step as f64 * 0.5;
            let reference = trajectory.joint_reference(time).expect("reachable");
            let c = trajectory.cartesian(time);
            let x = trajectory.kinematics.forward_kinematics(&reference.position);
            assert!((x - c.position).norm() < 1e-12, "t = {time}");
            let v = trajectory.kinematics.jacobian(&reference.position) * reference.velocity;
            assert!((v - c.velocity).norm() < 1e-12, "t = {time}");
        }
    }

    #[test]
    fn initial_joint_reference_matches_the_notes() {
        let trajectory = PaperTrajectory::new(Arm3Kinematics::from_params(&ArmParams::paper()));
        let q = trajectory.joint_reference(0.0).expect("reachable").position;
        for (got, expected) in q.iter().zip([0.2311, 1.1698, -1.1606]) {
            assert!((got - expected).abs() < 1e-4, "{q:?}");
        }
    }
}
