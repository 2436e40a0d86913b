//! Writers that stream a run's telemetry to disk while it runs.
//!
//! - [`mcap`]: the run as an MCAP file (JSON messages with JSON Schemas) for Foxglove and PlotJuggler.

pub mod mcap;
