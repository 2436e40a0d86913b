//! What the workspace's tests share, and only tests (every crate takes it as a dev-dependency): unique
//! temporary run folders ([`temp`]), the check that a run left nothing of iceoryx2 behind ([`shm`]), a
//! per-thread counting allocator ([`alloc`]), child processes that never outlive a failed test ([`process`]), a
//! tmux server of its own for terminal UIs ([`tmux`]), a replayable random source ([`rng`]) and percentiles
//! ([`stats`]). It knows the stack's naming of runs (stack-rt's run tags and roots) and nothing of the control
//! method, the scenario or the supervisor's files: what a run wrote is read by the tests of the crate that
//! wrote it.

pub mod alloc;
pub mod process;
pub mod rng;
pub mod shm;
pub mod stats;
pub mod temp;
pub mod tmux;

use std::sync::{Mutex, MutexGuard, PoisonError};

/// Tests that run whole stacks compete for the machine's cores: within one test binary they take this lock
/// and run one at a time.
static STACK_LOCK: Mutex<()> = Mutex::new(());

/// Takes the stack lock (a test that failed while holding it does not stop the others).
pub fn stack_lock() -> MutexGuard<'static, ()> {
    STACK_LOCK.lock().unwrap_or_else(PoisonError::into_inner)
}
