//! The record of a stack run and the files it is written to.
//!
//! This crate holds the per-cycle record types beyond the offline record ([`record`]: timings, decision facts,
//! events, missed cycles by cause, counters, fault episodes), the [`sink::Sink`] trait with one sink per output
//! (`telemetry.csv`, `misses.csv`, `telemetry.mcap` with the `mcap` feature, `latency.hlog`, `decisions.csv`, and
//! the live status on a [`live::LiveBoard`]), the latency histograms and budget ([`latency`]), the live status
//! document and the registry of running stacks ([`live`]), the decisions of a run and their file format
//! ([`decisions`]), and the rotation of streamed files ([`stream`]). It knows nothing of processes, their
//! launch, ports or restarts: the supervisor's recorder thread feeds the sinks.

pub mod decisions;
pub mod latency;
pub mod live;
pub mod record;
pub mod sink;
pub mod stream;
