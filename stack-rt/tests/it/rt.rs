//! Real-time setup on this machine. Denials are legitimate outcomes (an unprivileged user),
//! so each test accepts the specific denial error and checks the effect when granted.

use std::thread;

use stack_rt::{
    available_cores, lock_memory, pin_current_thread, set_fifo_priority, set_normal_scheduling, RtSetupError,
};

#[test]
fn pinning_moves_the_thread_to_the_core() {
    let cores = available_cores();
    assert!(!cores.is_empty());
    let core = *cores.last().unwrap();
    thread::spawn(move || {
        pin_current_thread(core).unwrap();
        // SAFETY: a zeroed cpu_set_t is valid; sched_getaffinity fills it.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        let rc = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
        assert_eq!(rc, 0);
        // SAFETY: `set` is initialized.
        assert_eq!(unsafe { libc::CPU_COUNT(&set) }, 1);
        assert!(unsafe { libc::CPU_ISSET(core, &set) });
        assert_eq!(unsafe { libc::sched_getcpu() }, core as i32);
    })
    .join()
    .unwrap();

    assert_eq!(pin_current_thread(10_000), Err(RtSetupError::CoreNotAvailable { core: 10_000, n_cores: cores.len() }));
}

#[test]
fn fifo_is_granted_or_plainly_denied() {
    thread::spawn(|| {
        match set_fifo_priority(1) {
            Ok(()) => {
                // SAFETY: plain syscall.
                assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_FIFO);
                set_normal_scheduling().unwrap();
                assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
            }
            Err(error) => {
                assert!(matches!(error, RtSetupError::FifoDenied { priority: 1, .. }));
                eprintln!("warning: {error}");
            }
        }
        for priority in [0, 100] {
            assert!(matches!(
                set_fifo_priority(priority),
                Err(RtSetupError::PriorityOutOfRange { min: 1, max: 99, .. })
            ));
        }
    })
    .join()
    .unwrap();
}

fn locked_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmLck:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn memory_lock_is_granted_or_plainly_denied() {
    match lock_memory() {
        Ok(()) => {
            assert!(locked_kib() > 0);
            // SAFETY: plain syscall; undoes the lock for the rest of the test binary.
            assert_eq!(unsafe { libc::munlockall() }, 0);
        }
        Err(error) => {
            assert!(matches!(error, RtSetupError::MemoryLockDenied { .. }));
            eprintln!("warning: {error}");
        }
    }
}
