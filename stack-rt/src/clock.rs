//! CLOCK_MONOTONIC helpers. All stamps of the stack are nanoseconds on this clock.

/// Nanoseconds per microsecond.
pub const NS_PER_US: u64 = 1_000;
/// Nanoseconds per millisecond.
pub const NS_PER_MS: u64 = 1_000_000;
/// Nanoseconds per second.
pub const NS_PER_S: u64 = 1_000_000_000;

/// Current CLOCK_MONOTONIC time, ns.
pub fn monotonic_ns() -> u64 {
    let mut now = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `now` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) };
    timespec_to_ns(&now)
}

/// Sleeps until the absolute CLOCK_MONOTONIC time `deadline_ns` (clock_nanosleep with
/// TIMER_ABSTIME). A signal does not shorten the sleep: on EINTR it sleeps again towards the
/// same absolute deadline, so no drift accumulates. Returns at once if the deadline has passed.
///
/// Use [`crate::Waiter::wait_until`] instead where a stop request must end the sleep.
pub fn sleep_until_ns(deadline_ns: u64) {
    let deadline = ns_to_timespec(deadline_ns);
    loop {
        // SAFETY: `deadline` is a valid timespec; the remainder pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &deadline, core::ptr::null_mut())
        };
        // clock_nanosleep returns the error number instead of setting errno.
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Busy-waits until the absolute CLOCK_MONOTONIC time `deadline_ns`; returns how long it spun.
/// Bounded by the deadline alone: call it only for a short final stretch after a sleep (a
/// SCHED_FIFO thread that spins long starves its core).
pub fn spin_until_ns(deadline_ns: u64) -> u64 {
    let start = monotonic_ns();
    let mut now = start;
    while now < deadline_ns {
        std::hint::spin_loop();
        now = monotonic_ns();
    }
    now - start
}

pub(crate) fn ns_to_timespec(ns: u64) -> libc::timespec {
    libc::timespec { tv_sec: (ns / NS_PER_S) as libc::time_t, tv_nsec: (ns % NS_PER_S) as libc::c_long }
}

pub(crate) fn timespec_to_ns(ts: &libc::timespec) -> u64 {
    (ts.tv_sec as u64) * NS_PER_S + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_does_not_go_back() {
        let mut last = monotonic_ns();
        for _ in 0..1000 {
            let now = monotonic_ns();
            assert!(now >= last);
            last = now;
        }
    }

    #[test]
    fn sleep_until_reaches_the_absolute_deadline() {
        let deadline = monotonic_ns() + 2 * NS_PER_MS;
        sleep_until_ns(deadline);
        assert!(monotonic_ns() >= deadline);
        // A deadline in the past returns at once.
        let before = monotonic_ns();
        sleep_until_ns(before - NS_PER_MS);
        assert!(monotonic_ns() - before < 100 * NS_PER_MS);
    }

    #[test]
    fn timespec_conversion_roundtrips() {
        for ns in [0, 1, NS_PER_S - 1, NS_PER_S, 123 * NS_PER_S + 456_789] {
            assert_eq!(timespec_to_ns(&ns_to_timespec(ns)), ns);
        }
    }
}
