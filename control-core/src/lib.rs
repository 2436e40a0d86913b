//! The APPTMC paper's method, its baselines and the arms it runs on as plain library code.
//!
//! No I/O, no clock, no IPC, no logging, no file formats and no allocation per step: every `step` works on
//! fixed-size nalgebra types. A run is described by plain values ([`setup::Setup`]); reading them from a
//! scenario file, and arms from URDF, is `control-scenario`'s. The processes and the offline runner compose
//! these pieces. It must not know that processes exist, iceoryx2, wall-clock time, cores, files or the TOML
//! schema: time is an argument (t_k = k dt).
//!
//! The laws and the stages are generic over the number of joints N; a program reads the arm at start-up and
//! picks its N once with [`with_joints!`]. Records and reports, which are not on the step path, carry
//! [`MAX_JOINTS`] values per joint vector ([`Joints`]) and the run's joint count beside them.

use nalgebra::SVector;

pub mod arm;
pub mod controller;
pub mod cycle;
pub mod kinematics;
pub mod laws;
pub mod metrics;
pub mod model;
pub mod observer;
pub mod plant;
pub mod ppf;
pub mod reference;
pub mod replay;
pub mod safety;
pub mod setup;
pub mod signal;
pub mod sim;
pub mod sliding;
pub mod state;
pub mod trajectory;

/// The most joints an arm may have: every program is built for N = 1..=MAX_JOINTS.
pub const MAX_JOINTS: usize = 7;

/// A joint vector padded to [`MAX_JOINTS`]: the first n values are the arm's, the rest zero (records, reports).
pub type Joints = SVector<f64, MAX_JOINTS>;

/// `values` padded with zeros to [`MAX_JOINTS`].
pub fn pad<const N: usize>(values: &SVector<f64, N>) -> Joints {
    let mut out = Joints::zeros();
    out.fixed_rows_mut::<N>(0).copy_from(values);
    out
}

/// The first N values of a padded joint vector.
pub fn unpad<const N: usize>(values: &Joints) -> SVector<f64, N> {
    values.fixed_rows::<N>(0).into_owned()
}

/// Runs `$body` with `$n` (a runtime joint count, validated to 1..=[`MAX_JOINTS`]) bound to the const `$N`:
/// the one place a program turns the arm's joint count into a type.
///
/// ```
/// fn zeros<const N: usize>() -> usize { nalgebra::SVector::<f64, N>::zeros().len() }
/// let n = 6;
/// assert_eq!(control_core::with_joints!(n, N => zeros::<N>()), 6);
/// ```
#[macro_export]
macro_rules! with_joints {
    ($n:expr, $N:ident => $body:expr) => {
        match $n {
            1 => {
                const $N: usize = 1;
                $body
            }
            2 => {
                const $N: usize = 2;
                $body
            }
            3 => {
                const $N: usize = 3;
                $body
            }
            4 => {
                const $N: usize = 4;
                $body
            }
            5 => {
                const $N: usize = 5;
                $body
            }
            6 => {
                const $N: usize = 6;
                $body
            }
            7 => {
                const $N: usize = 7;
                $body
            }
            other => unreachable!("{other} joints: an arm has 1..={} joints", $crate::MAX_JOINTS),
        }
    };
}
