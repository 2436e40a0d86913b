//! A hook into the recorder thread for checks that run while the run goes on: each cycle once its decisions are
//! final, and each fault episode once its measures are known (`supervisor chaos` checks its invariants this way).

use std::sync::{Arc, Mutex};

use control_core::metrics::CycleRecord;
use control_core::replay::Decisions;
use control_core::safety::CommandSource;

use stack_telemetry::record::FaultEpisode;

/// What the recorder hands to a watch. Calls come from the recorder thread, off the real-time path, in order.
pub trait CycleWatch: Send {
    /// Cycle `record`, with what the gate decided for it and its decisions, final: [`super::decisions::LATE_ALLOWANCE`]
    /// cycles after the recorder took it. Cycles come in seq order, each once.
    fn cycle(&mut self, record: &CycleRecord, gate_source: Option<CommandSource>, decisions: &Decisions);

    /// The episode of injection `index` ended in the cycle of `end_seq`: control resumed, the fault had no effect,
    /// or the next injection began. Episodes still open when the run ends are measured then, with the last seq.
    /// Each episode comes once, at the latest after the run's last cycle.
    fn episode_ended(&mut self, index: usize, episode: &FaultEpisode, end_seq: u64);
}

/// A shared watch on a stack run ([`super::StackOptions::watch`]).
#[derive(Clone)]
pub struct Watch(pub Arc<Mutex<dyn CycleWatch>>);

impl std::fmt::Debug for Watch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Watch")
    }
}

impl Watch {
    pub(super) fn cycle(&self, record: &CycleRecord, gate_source: Option<CommandSource>, decisions: &Decisions) {
        if let Ok(mut watch) = self.0.lock() {
            watch.cycle(record, gate_source, decisions);
        }
    }

    pub(super) fn episode_ended(&self, index: usize, episode: &FaultEpisode, end_seq: u64) {
        if let Ok(mut watch) = self.0.lock() {
            watch.episode_ended(index, episode, end_seq);
        }
    }
}
