//! Trajectories as files: the `[trajectory]` section of a scenario and its validation into a
//! [`control_core::reference::TrajectorySpec`], and joint tables from CSV rows `t, q1..qN`.

pub mod csv;
pub mod section;

pub use csv::{load_joint_csv, parse_joint_csv, CsvLoadError, CsvParseError};
pub use section::{TrajectorySection, TrajectorySectionError, WaypointSpace};
