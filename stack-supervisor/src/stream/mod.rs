//! What a stack run streams to disk while it runs: the telemetry files, rotated when asked ([`rotate`]).

pub mod rotate;
