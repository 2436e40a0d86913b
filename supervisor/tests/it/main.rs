//! Integration tests of `supervisor` with real processes: each test runs the built `supervisor` binary (which
//! launches the real plant-proc, observer-proc and controller-proc) and reads the run folder it wrote.
//!
//! Needs `cargo build --release --workspace` first (the children's binaries must be beside the supervisor's).
//! The stack tests take a global lock: the machine has two cores and the stacks would compete for them.
//! The realtime tests assert behaviour (which cycles were held, that control resumed), never a latency figure.
//! The soak runs only with APPTMC_SLOW_TESTS=1. `docs` needs no built binaries: it checks the links of the user
//! documentation.

mod chaos;
mod command_line;
mod commands;
mod comparison;
mod determinism;
mod docs;
mod external;
mod faults;
mod hostile;
mod model;
mod monitor;
mod mujoco;
mod placement;
mod python;
mod remote;
mod replay;
mod shutdown;
mod soak;
mod support;
mod until_stopped;
