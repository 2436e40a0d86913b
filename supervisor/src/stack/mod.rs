//! `supervisor run`: the multi-process stack. The supervisor launches the children, starts the clock once they
//! are ready, runs the per-cycle gate (safety layer 1) with the graded policy (layer 3), records every cycle,
//! and shuts everything down cleanly, leaving nothing under /dev/shm or iceoryx2's root.

pub mod children;
pub mod gate;
pub mod inject;
pub mod misses;
pub mod report;

use std::path::PathBuf;

use control_core::scenario::Scenario;
use stack_rt::child::Mode;

use crate::latency::Budget;
use inject::Injection;

/// Everything `supervisor run` was asked for, validated.
#[derive(Debug, Clone)]
pub struct StackOptions {
    pub scenario: Scenario,
    pub mode: Mode,
    pub out_dir: PathBuf,
    pub budget: Budget,
    pub injections: Vec<Injection>,
    pub bin_dir: PathBuf,
    /// Ask for pinning, SCHED_FIFO and mlockall (a clear warning where denied).
    pub realtime_setup: bool,
    /// Restart dead children (realtime only; in lockstep a death ends the run with an error).
    pub restart: bool,
    /// Pin the processes as the scenario's [stack] says (otherwise let the kernel place them).
    pub pin: bool,
}
