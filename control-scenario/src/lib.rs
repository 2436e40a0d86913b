//! Scenarios for `control-core`: the TOML schema and its validation section by section ([`scenario`]), arms
//! from URDF and the shipped arm3, UR5 and Panda ([`urdf`], [`model_summary`]), the shipped scenarios,
//! trajectory sections and CSV tables ([`trajectory`]), the feasibility check ([`feasibility`]), and a
//! validated scenario assembled into the math's parts ([`laws`]), with the offline run, the replay runner and
//! the figures of a scenario ([`sim`], [`replay`], [`metrics`]). It reads files and knows the schema; it holds
//! no control law, and nothing here runs in a cycle.

pub mod commands;
pub mod feasibility;
pub mod laws;
pub mod metrics;
pub mod model_summary;
pub mod prepared;
pub mod replay;
pub mod scenario;
pub mod sim;
pub mod trajectory;
pub mod urdf;

pub use model_summary::{ModelReport, ModelReportError, MAX_REPORT_DOF};
pub use urdf::{
    chain_from_urdf_file, chain_from_urdf_str, shipped_arm, shipped_urdf, ArmDescription, ChainEnd, JointLimits,
    ShippedArm, UrdfLoadError, ARM3_URDF, PANDA_URDF, SHIPPED_ARMS, UR5_URDF,
};
