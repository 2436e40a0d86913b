//! Runs and records the multi-process torque-control stack.
//!
//! A stack run launches `plant-proc`, `observer-proc` and `controller-proc` as child processes, gates every
//! 1 kHz cycle in this process (deadline, finiteness and limits of u_k; hold otherwise), restarts children that
//! die, acts out injected faults, and records every cycle with its timestamps into the sinks of
//! `stack-telemetry` (`telemetry.csv`, `telemetry.mcap`, `latency.hlog`, `misses.csv`, `decisions.csv`, the live
//! status). It returns the run ([`stack::StackRun`]); the end-of-run report and figures are `stack-analysis`'s.
//! It must not know how a run is reported or drawn, nor the benchmarks and fault campaigns built on it
//! (`stack-bench`, `stack-faults`): they call it.
//!
//! - [`stack`]: the stack run ([`stack::run_stack`] with [`stack::StackOptions`]), its record
//!   ([`stack::StackRun`]), fault injection ([`stack::Injection`]) and deadline-miss analysis.
//! - [`remote`]: the `[remote]` section: where the Zenoh bridge takes the live status off the machine.
//! - [`hostile_launch`]: the detached start of `stack-faults`' hostile-sample injector.
//! - [`clean`]: removing what runs whose supervisor was killed left behind.
//! - [`setup`]: loading a scenario with overrides and naming the output folder.
//!
//! # Example
//!
//! A lockstep run (deterministic, no clock) of one second of the paper scenario:
//!
//! ```no_run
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
pub mod remote;
pub mod setup;
pub mod stack;
