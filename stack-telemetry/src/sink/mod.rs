//! The outputs of a stack run, each behind one [`Sink`]: the recorder thread hands every sink each cycle, event,
//! final decision and live status in the same order, and knows none of them by name.
//!
//! - [`csv`]: `telemetry.csv` (rotated when asked) and `misses.csv`.
//! - [`mcap`]: `telemetry.mcap` (with the `mcap` feature).
//! - [`hlog`]: `latency.hlog`, the HDR histograms' interval log.
//! - [`decisions`]: `decisions.csv`, what the run's timing decided, for the replay.
//! - [`live`]: the live status on the run's [`LiveBoard`](crate::live::LiveBoard).

pub mod csv;
pub mod decisions;
pub mod hlog;
pub mod live;
#[cfg(feature = "mcap")]
pub mod mcap;

use std::path::PathBuf;

use control_core::metrics::CycleRecord;
use control_core::replay::Decisions;

use crate::live::{JointStatus, LiveVerdict};
use crate::record::{CycleTiming, Miss, MissCounts, RunEvent, StackCounters};

/// Whether this build writes `telemetry.mcap` (the `mcap` feature).
pub const MCAP_BUILT_IN: bool = cfg!(feature = "mcap");

/// Why a sink could not create or write its file. A sink that may go on without its file (the MCAP one) does not
/// return errors: it says what went wrong in [`Sink::finish`]'s warnings.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    #[error("creating {}: {source}", path.display())]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl SinkError {
    pub fn create(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| Self::Create { path, source }
    }

    pub fn write(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Self {
        let path = path.into();
        move |source| Self::Write { path, source }
    }
}

/// One recorded cycle as the sinks see it.
#[derive(Debug, Clone, Copy)]
pub struct Cycle<'a> {
    pub record: &'a CycleRecord,
    pub timing: &'a CycleTiming,
    /// The cycle's miss and its cause, if it missed.
    pub miss: Option<&'a Miss>,
    /// The cycle's tick on the wall clock (ns since the Unix epoch).
    pub log_time_ns: u64,
}

/// The run so far, for the live status: about ten times a second and once at the end.
#[derive(Debug, Clone)]
pub struct RunStatus<'a> {
    pub newest: &'a CycleRecord,
    pub records: u64,
    pub counters: &'a StackCounters,
    pub misses: &'a MissCounts,
    pub band_violations: u64,
    pub joints: Vec<JointStatus>,
    /// The budget evaluated on the run so far (once a second).
    pub verdict: Option<LiveVerdict>,
}

/// One output of a run. Every method but [`Sink::write`] has a default that does nothing.
pub trait Sink: Send {
    /// Takes one recorded cycle, in seq order.
    fn write(&mut self, cycle: &Cycle<'_>) -> Result<(), SinkError>;

    /// Takes an event of the run, at `log_time_ns` on the wall clock (ns since the Unix epoch).
    fn event(&mut self, _log_time_ns: u64, _event: &RunEvent) -> Result<(), SinkError> {
        Ok(())
    }

    /// Takes the final decisions of cycle `seq` (they come some cycles after its record, in seq order).
    fn decided(&mut self, _seq: u64, _decisions: &Decisions) -> Result<(), SinkError> {
        Ok(())
    }

    /// Takes the latency histograms' interval log text closed since the last call.
    fn interval_log(&mut self, _text: &[u8]) -> Result<(), SinkError> {
        Ok(())
    }

    /// Takes the run's live status.
    fn status(&mut self, _status: &RunStatus<'_>) {}

    /// Whether this sink's file starts a new part with the next cycle, at plant time `time_s` (the sink whose
    /// file decides the rotation says so; the others follow).
    fn rotation_due(&self, _time_s: f64) -> bool {
        false
    }

    /// Starts part `part` of the rotated files with the next cycle, at plant time `time_s`.
    fn rotate(&mut self, _part: u32, _time_s: f64) -> Result<(), SinkError> {
        Ok(())
    }

    /// Writes out what is buffered, so that the file is current (while no cycle comes).
    fn flush(&mut self) -> Result<(), SinkError> {
        Ok(())
    }

    /// Completes the file; returns what went wrong that did not stop the run.
    fn finish(self: Box<Self>) -> Result<Vec<String>, SinkError>;
}

/// The sink of `telemetry.mcap` in `dir` (numbered parts when `rotated`), or, in a build without the `mcap`
/// feature, the note that says there is none.
pub fn mcap_sink(dir: &std::path::Path, joint_names: Vec<String>, rotated: bool) -> Result<Box<dyn Sink>, String> {
    #[cfg(feature = "mcap")]
    {
        Ok(Box::new(mcap::McapSink::create(dir, joint_names, rotated)))
    }
    #[cfg(not(feature = "mcap"))]
    {
        let _ = (dir, joint_names, rotated);
        Err("telemetry.mcap not written: MCAP is not built in (stack-telemetry without its `mcap` feature)".into())
    }
}
