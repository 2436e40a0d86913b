//! What is made of a run once it is over, and the runs made to compare against.
//!
//! This crate holds the end-of-run report of a stack run ([`run_report`]: `summary.json`, the printed tables and
//! the figures), the outputs shared with the offline run ([`summary`]), the replay check of a recorded run
//! ([`replay`]), the offline reference run and the comparison of the control laws ([`offline`]), the paper's
//! figures and the latency plots ([`plots`], SVG, with the `plots` feature) and the gain search ([`tune`]). It
//! sits above `stack-supervisor` and `stack-telemetry`: it reads what a run returned or left in its folder, and
//! neither runs nor watches a live stack.

pub mod offline;
#[cfg(feature = "plots")]
pub mod plots;
pub mod replay;
pub mod run_report;
pub mod summary;
pub mod tune;

/// The note printed where figures would be written, in a build without the `plots` feature.
pub const FIGURES_NOT_BUILT_IN: &str = "figures: not written (stack-analysis built without its `plots` feature)";
