//! Real-time setup: core pinning, SCHED_FIFO, mlockall. Each step reports plainly what was
//! denied, so a process can print a clear warning and carry on without it.

use std::fmt;

use crate::signal::{errno_text, last_errno};

/// A real-time setting was not applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtSetupError {
    /// The core does not exist or is not in this process's allowed set.
    CoreNotAvailable { core: usize, n_cores: usize },
    /// sched_setaffinity refused the core.
    PinDenied { core: usize, errno: i32 },
    /// The priority is outside SCHED_FIFO's range.
    PriorityOutOfRange { priority: i32, min: i32, max: i32 },
    /// sched_setscheduler(SCHED_FIFO) was refused (EPERM: no CAP_SYS_NICE / RLIMIT_RTPRIO).
    FifoDenied { priority: i32, errno: i32 },
    /// mlockall was refused (EPERM: no CAP_IPC_LOCK; ENOMEM: RLIMIT_MEMLOCK too small).
    MemoryLockDenied { errno: i32 },
    /// sched_setscheduler(SCHED_IDLE) was refused for a core keeper's thread.
    IdleDenied { core: usize, errno: i32 },
    /// A core keeper's thread could not be started.
    KeeperSpawn { core: usize },
}

impl fmt::Display for RtSetupError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::CoreNotAvailable { core, n_cores } => write!(
                f,
                "core pinning denied: core {core} is not available ({n_cores} cores usable); running unpinned"
            ),
            Self::PinDenied { core, errno } => write!(
                f,
                "core pinning denied: sched_setaffinity(core {core}) failed: {}; running unpinned",
                errno_text(errno)
            ),
            Self::PriorityOutOfRange { priority, min, max } => {
                write!(f, "SCHED_FIFO denied: priority {priority} is outside {min}..={max}; running SCHED_OTHER")
            }
            Self::FifoDenied { priority, errno } => write!(
                f,
                "SCHED_FIFO priority {priority} denied: {}{}; running SCHED_OTHER",
                errno_text(errno),
                if errno == libc::EPERM { " (needs root, CAP_SYS_NICE or an rtprio limit)" } else { "" }
            ),
            Self::MemoryLockDenied { errno } => write!(
                f,
                "mlockall(MCL_CURRENT|MCL_FUTURE) denied: {}{}; memory may be paged out",
                errno_text(errno),
                match errno {
                    libc::EPERM => " (needs root or CAP_IPC_LOCK)",
                    libc::ENOMEM => " (RLIMIT_MEMLOCK too small: raise memlock in limits.conf)",
                    _ => "",
                }
            ),
            Self::IdleDenied { core, errno } => write!(
                f,
                "keeping core {core} awake denied: sched_setscheduler(SCHED_IDLE) failed: {}; it idles",
                errno_text(errno)
            ),
            Self::KeeperSpawn { core } => {
                write!(f, "keeping core {core} awake denied: its thread could not be started; it idles")
            }
        }
    }
}

impl std::error::Error for RtSetupError {}

/// Ids of the cores this process may run on.
pub fn available_cores() -> Vec<usize> {
    core_affinity::get_core_ids().unwrap_or_default().into_iter().map(|core| core.id).collect()
}

/// How many cores the machine has online.
fn online_cores() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n > 0 {
        n as usize
    } else {
        available_cores().len()
    }
}

/// Pins the calling thread to `core` (threads it spawns afterwards inherit the mask; a child
/// process inherits it across fork/exec). `core` may lie outside the thread's current mask: a
/// thread spawned by a pinned one inherits that one core and must still be able to move.
pub fn pin_current_thread(core: usize) -> Result<(), RtSetupError> {
    let n_cores = online_cores();
    if core >= n_cores {
        return Err(RtSetupError::CoreNotAvailable { core, n_cores });
    }
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        Ok(())
    } else {
        Err(RtSetupError::PinDenied { core, errno: last_errno() })
    }
}

/// Switches the calling thread to SCHED_FIFO at `priority` (1..=99 on Linux). Never busy-spin
/// at SCHED_FIFO: RT throttling stalls the thread for about 50 ms every second.
pub fn set_fifo_priority(priority: i32) -> Result<(), RtSetupError> {
    // SAFETY: plain syscalls without pointers.
    let (min, max) =
        unsafe { (libc::sched_get_priority_min(libc::SCHED_FIFO), libc::sched_get_priority_max(libc::SCHED_FIFO)) };
    if priority < min || priority > max {
        return Err(RtSetupError::PriorityOutOfRange { priority, min, max });
    }
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: pid 0 is the calling thread; `param` is valid.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(RtSetupError::FifoDenied { priority, errno: last_errno() });
    }
    Ok(())
}

/// Switches the calling thread back to SCHED_OTHER (for tests and for non-real-time threads
/// spawned by a real-time one, which inherit its policy).
pub fn set_normal_scheduling() -> Result<(), RtSetupError> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as above.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &param) } != 0 {
        return Err(RtSetupError::FifoDenied { priority: 0, errno: last_errno() });
    }
    Ok(())
}

/// Locks all current and future pages of the process in RAM: mlockall(MCL_CURRENT|MCL_FUTURE).
pub fn lock_memory() -> Result<(), RtSetupError> {
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(RtSetupError::MemoryLockDenied { errno: last_errno() });
    }
    Ok(())
}

/// What a process asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtRequest {
    pub core: Option<usize>,
    pub fifo_priority: Option<i32>,
    pub lock_memory: bool,
}

/// What [`apply_rt`] achieved, step by step (`None`: not requested).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RtReport {
    pub pinned: Option<Result<usize, RtSetupError>>,
    pub fifo: Option<Result<i32, RtSetupError>>,
    pub memory_locked: Option<Result<(), RtSetupError>>,
}

impl RtReport {
    /// The denied steps, for a warning line each.
    pub fn denials(&self) -> impl Iterator<Item = RtSetupError> + '_ {
        let pinned = self.pinned.and_then(|r| r.err());
        let fifo = self.fifo.and_then(|r| r.err());
        let memory_locked = self.memory_locked.and_then(|r| r.err());
        [pinned, fifo, memory_locked].into_iter().flatten()
    }

    pub fn is_complete(&self) -> bool {
        self.denials().next().is_none()
    }
}

/// Applies `request` to the calling thread (pinning, FIFO) and process (mlockall), in that
/// order, continuing past denials.
pub fn apply_rt(request: &RtRequest) -> RtReport {
    RtReport {
        pinned: request.core.map(|core| pin_current_thread(core).map(|()| core)),
        fifo: request.fifo_priority.map(|priority| set_fifo_priority(priority).map(|()| priority)),
        memory_locked: request.lock_memory.then(lock_memory),
    }
}

/// Keeps cores out of idle while it lives: on each, a thread pinned to it at SCHED_IDLE spins. It runs only
/// when nothing else on the core wants to (SCHED_IDLE yields to every other thread, SCHED_FIFO ones at once),
/// so it takes no time from the stack; what it changes is that the vCPU never halts. On this nested VM a vCPU
/// that halts between two cycles comes back to a cold core (the hypervisor runs other work on it meanwhile) and
/// the whole chain runs 3-4x slower than on a kept core; `idle=poll` or `/dev/cpu_dma_latency = 0` would do the
/// same for every core of the machine and cost the VM its CPU quota on both. The price: 100% of each kept core,
/// as the host sees it.
pub struct CoreKeeper {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    kept: Vec<usize>,
}

impl CoreKeeper {
    /// Starts one spinner per core of `cores`. A core whose thread cannot be pinned or put at SCHED_IDLE gets
    /// none (an unpinned or normal-priority spinner would take CPU from the work); the errors say which.
    pub fn start(cores: &[usize]) -> (CoreKeeper, Vec<RtSetupError>) {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let mut keeper = CoreKeeper { stop: stop.clone(), threads: Vec::new(), kept: Vec::new() };
        let mut errors = Vec::new();
        let mut unique: Vec<usize> = cores.to_vec();
        unique.sort_unstable();
        unique.dedup();
        for core in unique {
            let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), RtSetupError>>(1);
            let stop = stop.clone();
            let spawned =
                std::thread::Builder::new().name(format!("keep-core-{core}")).stack_size(64 * 1024).spawn(move || {
                    let setup = pin_current_thread(core).and_then(|()| set_idle_scheduling(core));
                    let ok = setup.is_ok();
                    let _ = ready_tx.send(setup);
                    // A plain load, no spin-loop hint: a PAUSE loop invites the hypervisor's pause-loop exiting
                    // to take the vCPU away, which is what this thread is here to prevent.
                    while ok && !stop.load(Ordering::Relaxed) {}
                });
            let Ok(handle) = spawned else {
                errors.push(RtSetupError::KeeperSpawn { core });
                continue;
            };
            match ready_rx.recv() {
                Ok(Ok(())) => keeper.kept.push(core),
                Ok(Err(e)) => errors.push(e),
                Err(_) => errors.push(RtSetupError::KeeperSpawn { core }),
            }
            keeper.threads.push(handle);
        }
        (keeper, errors)
    }

    /// The cores being kept awake.
    pub fn kept_cores(&self) -> &[usize] {
        &self.kept
    }
}

impl Drop for CoreKeeper {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

/// Switches the calling thread to SCHED_IDLE (it runs only when nothing else on its core wants to).
fn set_idle_scheduling(core: usize) -> Result<(), RtSetupError> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 is the calling thread; `param` is valid.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } != 0 {
        return Err(RtSetupError::IdleDenied { core, errno: last_errno() });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_core_keeper_spins_on_each_core_once_and_stops_when_dropped() {
        let cores = available_cores();
        let first = *cores.first().expect("a usable core");
        let (keeper, errors) = CoreKeeper::start(&[first, first]);
        assert!(errors.is_empty(), "{errors:?}");
        assert_eq!(keeper.kept_cores(), &[first], "one spinner per core");
        // SCHED_IDLE: the spinner leaves this (normal) thread its core; it is policy 5 in its task's stat.
        let policy = std::fs::read_dir("/proc/self/task")
            .expect("tasks")
            .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("stat")).ok())
            .filter(|stat| stat.contains(&format!("(keep-core-{first})")))
            .map(|stat| stat.rsplit(')').next().unwrap_or("").split_whitespace().nth(38).unwrap_or("").to_string())
            .collect::<Vec<_>>();
        assert_eq!(policy, ["5"], "the spinner's scheduling policy (SCHED_IDLE = 5)");
        let started = std::time::Instant::now();
        drop(keeper);
        assert!(started.elapsed() < std::time::Duration::from_secs(5), "the spinner did not stop");
    }

    #[test]
    fn a_core_that_does_not_exist_is_not_kept() {
        let (keeper, errors) = CoreKeeper::start(&[4096]);
        assert!(keeper.kept_cores().is_empty());
        assert!(matches!(errors.as_slice(), [RtSetupError::CoreNotAvailable { core: 4096, .. }]), "{errors:?}");
    }

    #[test]
    fn errors_say_what_was_denied() {
        let cases = [
            (RtSetupError::CoreNotAvailable { core: 9, n_cores: 2 }, "core 9 is not available"),
            (RtSetupError::FifoDenied { priority: 80, errno: libc::EPERM }, "SCHED_FIFO priority 80 denied"),
            (RtSetupError::MemoryLockDenied { errno: libc::ENOMEM }, "RLIMIT_MEMLOCK"),
            (RtSetupError::PriorityOutOfRange { priority: 0, min: 1, max: 99 }, "outside 1..=99"),
            (RtSetupError::IdleDenied { core: 1, errno: libc::EPERM }, "keeping core 1 awake denied"),
        ];
        for (error, expected) in cases {
            let text = error.to_string();
            assert!(text.contains(expected), "{text:?} lacks {expected:?}");
        }
    }

    #[test]
    fn report_lists_denials_only() {
        let report = RtReport {
            pinned: Some(Ok(0)),
            fifo: Some(Err(RtSetupError::FifoDenied { priority: 80, errno: libc::EPERM })),
            memory_locked: None,
        };
        assert_eq!(report.denials().count(), 1);
        assert!(!report.is_complete());
        assert!(RtReport::default().is_complete());
    }
}
