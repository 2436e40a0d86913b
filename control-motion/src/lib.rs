//! Online motion generation for a running reference: a jerk-limited motion from the reference's state at a
//! cycle (position, velocity, acceleration) to a goal at rest, or to a stop, within per-joint velocity,
//! acceleration and jerk limits. Ruckig (the upstream C++ library, through its `ruckig` crate) plans the motion;
//! it is then tabulated once on the cycle grid (`control-core`'s [`Motion`]), so that the reference of a cycle
//! is a lookup that allocates nothing, and every process that plans the same request from the same state gets
//! the same table bit for bit.
//!
//! A motion starts where the reference it replaces was at its first cycle, so a preemption has no jump in
//! position, velocity or acceleration; each cycle's change in acceleration stays within the jerk limit times
//! the period.
//!
//! It knows the math's types (`control-core`) and Ruckig, nothing of processes, files, or how a request came.

mod motion;

pub use control_core::reference::motion::{at_rest, Motion, OutOfOrder, Timeline};
pub use motion::{Limits, LimitsError, PlanError, Planner, Target};
