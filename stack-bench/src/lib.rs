//! Benchmarks of the control stack.
//!
//! - [`bench`]: every latency figure of the stack beside the floor it cannot beat on this machine: a 1 kHz
//!   SCHED_FIFO thread and cyclictest, raw iceoryx2 round trips, then the stack itself, with one percentile
//!   table, the target ratios, an HdrHistogram interval log and percentile plots.
//! - [`faultbench`]: one child killed many times in one realtime run; restart and resume times and the largest
//!   tracking error per episode.
//! - [`chaos`]: random faults of every kind on every child in one realtime run, each episode checked against
//!   the safety invariants.
//! - [`soak`]: one long realtime run with every process's resident memory sampled: its growth over the run.
//! - [`doctor`]: whether the machine is ready for the stack's real-time cycle: kernel, limits, cores, clock,
//!   virtualisation, and a timer-latency probe on the stack's core, each item PASS, WARN or FAIL with a fix.
//!
//! The stack runs come from [`stack_supervisor`].

pub mod bench;
pub mod chaos;
pub mod doctor;
pub mod faultbench;
pub mod interruptions;
pub mod rates;
pub mod soak;
