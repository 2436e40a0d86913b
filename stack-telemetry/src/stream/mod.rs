//! What a stack run streams to disk while it runs.
//!
//! - [`mcap`]: the run as an MCAP file (JSON messages with JSON Schemas) for Foxglove and PlotJuggler (with the
//!   `mcap` feature).
//! - [`rotate`]: new parts of the streamed files every so much plant time or so many bytes.

#[cfg(feature = "mcap")]
pub mod mcap;
pub mod rotate;
