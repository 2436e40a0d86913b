//! Runs and records the multi-process torque-control stack.
//!
//! A stack run launches `plant-proc`, `observer-proc` and `controller-proc` as child processes, gates every
//! 1 kHz cycle in this process (deadline, finiteness and limits of u_k; hold otherwise), restarts children that
//! die, acts out injected faults, records every cycle with its timestamps, and writes `telemetry.csv`,
//! `summary.json`, `latency.hlog`, `misses.csv` and the figures into the run's folder. The same crate runs the
//! scenario in one process (`offline`) as the reference, and compares the control laws (`offline::compare`).
//!
//! - [`stack`]: the stack run ([`stack::run_stack`] with [`stack::StackOptions`]), its record
//!   ([`stack::StackRun`]), fault injection ([`stack::Injection`]), deadline-miss analysis and report.
//! - [`offline`]: the reference run and the controller and observer comparison.
//! - [`latency`]: the histogram set, its interval log and the latency budget.
//! - [`live`]: the status of a running stack and the registry through which monitors find it.
//! - [`remote`]: the `[remote]` section: where the Zenoh bridge takes the live status off the machine.
//! - [`plots`]: the paper's figures and the latency plots (SVG).
//! - [`stream`]: the run's telemetry streamed to disk as it runs (CSV and MCAP, rotated when asked).
//! - [`replay`]: re-executing a recorded run in one process, checked against its record.
//! - [`report`]: `telemetry.csv`, `summary.json` and the printed tables.
//! - [`clean`]: removing what runs whose supervisor was killed left behind.
//! - [`setup`]: loading a scenario with overrides and naming the output folder.
//!
//! # Example
//!
//! A lockstep run (deterministic, no clock) of one second of the paper scenario, its figures read back:
//!
//! ```no_run
//! use stack_supervisor::latency::Budget;
//! use stack_supervisor::setup::{output_dir, ScenarioChoice};
//! use stack_supervisor::stack::{self, Mode, StackOptions};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let scenario = ScenarioChoice { duration: Some(1.0), ..Default::default() }.load()?;
//! let out_dir = output_dir(Some("runs/example".as_ref()), "example")?;
//! let options = StackOptions::new(scenario, Mode::Lockstep, out_dir, stack::default_bin_dir()?);
//! let stop = stack_rt::install_stop_handler()?;
//! let run = stack::run_stack(&options, &stop)?;
//! println!("{} cycles, {} deadline misses", run.records, run.counters.deadline_misses);
//! # Ok(())
//! # }
//! ```
//!
//! The workspace's `examples` crate has programs to copy: a pub/sub pair on the stack's ports, a lockstep chain of
//! the cycle's stages, and a run with an injected fault.

pub mod clean;
pub mod hostile_launch;
pub mod latency;
pub mod live;
pub mod offline;
pub mod plots;
pub mod remote;
pub mod replay;
pub mod report;
pub mod setup;
pub mod stack;
pub mod stream;
pub mod tune;
