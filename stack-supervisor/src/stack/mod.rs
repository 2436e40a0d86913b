//! The multi-process stack. The supervisor launches the children ([`launch`]), starts the clock once they are
//! ready, runs the per-cycle gate (safety layer 1) with the graded policy (layer 3) in [`gate_loop`], restarts
//! dead children ([`children`], on the warden thread), records every cycle into the sinks of `stack-telemetry`
//! ([`recorder`]), publishes the live status ([`status`]), and shuts everything down cleanly, leaving nothing
//! under /dev/shm or iceoryx2's root. As it records, [`misses`] puts each missed deadline down to a cause and
//! [`episodes`] measures each injected fault. The threads share the atomics of [`shared`]; [`run_stack`] returns
//! the run ([`StackRun`]), whose report and figures `stack-analysis` writes.

pub mod bridge;
pub mod children;
pub mod episodes;
pub mod gate_loop;
pub mod inject;
pub mod launch;
pub mod misses;
mod ports;
pub mod recorder;
pub mod run;
pub mod shared;
pub mod status;
pub mod watch;

use std::path::PathBuf;

use control_scenario::scenario::Scenario;

use stack_telemetry::latency::Budget;

pub use children::default_bin_dir;
pub use inject::{parse_injection, FaultAction, Injection, MAX_INJECTIONS};
pub use launch::{run_stack, StackError};
pub use ports::PortsError;
pub use run::{ExternalRole, LeftDead, RateNotHeld, StackRun};
pub use stack_rt::child::Mode;
pub use stack_telemetry::record::{CycleTiming, EpisodeMeasures, FaultEpisode, StackCounters};
pub use watch::{CycleWatch, Watch};

/// Everything a stack run is asked for, validated.
#[derive(Debug, Clone)]
pub struct StackOptions {
    pub scenario: Scenario,
    pub mode: Mode,
    pub out_dir: PathBuf,
    pub budget: Budget,
    pub injections: Vec<Injection>,
    /// Stalls of the recorder thread (`--inject stall:recorder@TIME+DURATION`), in no particular order.
    pub recorder_stalls: Vec<inject::RecorderStall>,
    /// Windows of forged samples from a process outside the stack (`--inject hostile@TIME+DURATION`).
    pub hostile: Vec<inject::HostileWindow>,
    pub bin_dir: PathBuf,
    /// Ask for pinning, SCHED_FIFO and mlockall (a clear warning where denied).
    pub realtime_setup: bool,
    /// Restart dead children (realtime only; in lockstep a death ends the run with an error).
    pub restart: bool,
    /// Pin the processes as the scenario's [stack] says (otherwise let the kernel place them).
    pub pin: bool,
    /// Start new parts of the streamed telemetry files every so often (`--rotate`); None: one file each.
    pub rotation: Option<stack_telemetry::stream::rotate::Rotation>,
    /// Redraw a one-line live status (progress, end-to-end p99, misses, holds) on stderr while the run lasts;
    /// `supervisor run` sets it when its stdout is a terminal.
    pub live_line: bool,
    /// Checks run on the recorder thread while the run goes on (`supervisor chaos`).
    pub watch: Option<Watch>,
    /// The roles (by child index) whose process is started by hand, not by the supervisor (`--external`).
    pub external: [bool; 3],
    /// How long to wait for an external process to announce itself.
    pub external_timeout: std::time::Duration,
}

impl StackOptions {
    /// A run of `scenario` in `mode` into `out_dir` (which must exist), with the children's binaries from
    /// `bin_dir`, the default latency budget, no injections, and the real-time set-up, pinning and restarts that
    /// `supervisor run` asks for by default, and no live line.
    pub fn new(scenario: Scenario, mode: Mode, out_dir: PathBuf, bin_dir: PathBuf) -> Self {
        Self {
            scenario,
            mode,
            out_dir,
            budget: Budget::default_budget(),
            injections: Vec::new(),
            recorder_stalls: Vec::new(),
            hostile: Vec::new(),
            bin_dir,
            realtime_setup: true,
            restart: true,
            pin: true,
            rotation: None,
            live_line: false,
            watch: None,
            external: [false; 3],
            external_timeout: std::time::Duration::from_secs(30),
        }
    }
}
