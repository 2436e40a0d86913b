//! The APPTMC paper's method, its baselines and the 3-DOF arm as plain library code.
//!
//! No I/O, no clock, no IPC, no logging and no allocation per step: every `step` works on
//! fixed-size nalgebra types. The processes and the offline runner compose these pieces.

pub mod controller;
pub mod cycle;
pub mod feasibility;
pub mod kinematics;
pub mod laws;
pub mod metrics;
pub mod model;
pub mod observer;
pub mod plant;
pub mod ppf;
pub mod reference;
pub mod safety;
pub mod scenario;
pub mod signal;
pub mod sim;
pub mod sliding;
pub mod state;
pub mod trajectory;
