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

/// Where a realtime grid's ticks go against the kernel's periodic tick.
///
/// Linux keeps its tick on multiples of its period on CLOCK_MONOTONIC, so on whole milliseconds for HZ 100, 250 or
/// 1000 (not with `skew_tick=1`), and on a core kept awake each tick takes the core away for 10-40 us on a VM. A grid of period P
/// meets the whole milliseconds at the same offsets from its ticks in every stretch of g = gcd(P, 1 ms). Each
/// cycle is busy from `busy_before_ns` ahead of its tick (the plant's pre-wake) to `busy_after_ns` past it (the
/// gate's budget); the placement puts the whole milliseconds in the middle of the rest of that stretch. A busy part
/// longer than the stretch cannot be cleared; the whole milliseconds then fall in the middle of the overlap. A grid on
/// whole or half milliseconds at 2 or 4 kHz would instead meet the kernel's tick right at one of its ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GridPlacement {
    pub period_ns: u64,
    pub busy_before_ns: u64,
    pub busy_after_ns: u64,
}

impl GridPlacement {
    /// The stretch after which the ticks meet the whole milliseconds at the same offsets again: gcd(P, 1 ms).
    /// 1 ns when the period and 1 ms share no other factor (3 kHz's 333 333 ns): then nothing is placed.
    pub fn stretch_ns(&self) -> u64 {
        gcd(self.period_ns.max(1), NS_PER_MS)
    }

    /// How far after a tick the next whole millisecond falls, in [0, g): the middle of the free part.
    pub fn kernel_tick_offset_ns(&self) -> u64 {
        let g = i128::from(self.stretch_ns());
        let middle = (i128::from(self.busy_after_ns) + g - i128::from(self.busy_before_ns)).div_euclid(2);
        middle.rem_euclid(g) as u64
    }

    /// The first tick at or after `not_before_ns` so placed.
    pub fn first_tick_ns(&self, not_before_ns: u64) -> u64 {
        let g = self.stretch_ns();
        // Whole milliseconds are multiples of g, so a tick g - offset past a multiple of g has them at +offset.
        let residue = (g - self.kernel_tick_offset_ns()) % g;
        let tick = not_before_ns / g * g + residue;
        if tick >= not_before_ns {
            tick
        } else {
            tick + g
        }
    }
}

/// `tick_ns` moved later by whole milliseconds until it is at `earliest_ns` or after: a tick placed by
/// [`GridPlacement`] keeps its place.
pub fn later_by_whole_ms(tick_ns: u64, earliest_ns: u64) -> u64 {
    tick_ns + earliest_ns.saturating_sub(tick_ns).div_ceil(NS_PER_MS) * NS_PER_MS
}

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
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

    /// The distance from a whole millisecond at `offset_ns` past a tick to the busy part of the cycles around it.
    fn clearance_ns(placement: &GridPlacement, offset_ns: u64) -> i64 {
        let (before, after) = (placement.busy_before_ns as i64, placement.busy_after_ns as i64);
        let period = placement.period_ns as i64;
        let offset = offset_ns as i64 % period;
        // Past this tick's busy end, and ahead of the next tick's busy start.
        (offset - after).min(period - before - offset)
    }

    #[test]
    fn the_kernels_tick_falls_in_the_middle_of_the_free_part_of_each_cycle() {
        // The default deadlines at 1 kHz and the bench's, scaled with the period, at 2, 4 and 8 kHz.
        for (period_us, pre_wake_us, budget_us) in [(1000, 150, 600), (500, 75, 300), (250, 37, 150), (125, 18, 75)] {
            let placement = GridPlacement {
                period_ns: period_us * NS_PER_US,
                busy_before_ns: pre_wake_us * NS_PER_US,
                busy_after_ns: budget_us * NS_PER_US,
            };
            let free_ns = ((period_us - pre_wake_us - budget_us) * NS_PER_US) as i64;
            let not_before = 7 * NS_PER_S + 123_456_789;
            let first = placement.first_tick_ns(not_before);
            assert!(first >= not_before && first < not_before + placement.period_ns, "{placement:?}: {first}");
            // Every whole millisecond over 40 ms of ticks is clear of the busy part by half the free part.
            let mut whole_ms = (first / NS_PER_MS + 1) * NS_PER_MS;
            while whole_ms < first + 40 * NS_PER_MS {
                let tick = first + (whole_ms - first) / placement.period_ns * placement.period_ns;
                let clearance = clearance_ns(&placement, whole_ms - tick);
                assert!((clearance - free_ns / 2).abs() <= 1, "{placement:?}: {whole_ms} is {clearance} ns clear");
                whole_ms += NS_PER_MS;
            }
        }
    }

    #[test]
    fn a_grid_on_half_milliseconds_would_meet_the_kernels_tick_at_4_khz() {
        // The placement is what keeps it off: the same grid from a half millisecond has a whole one on a tick.
        let placement = GridPlacement { period_ns: 250 * NS_PER_US, busy_before_ns: 37_000, busy_after_ns: 150_000 };
        assert_eq!(clearance_ns(&placement, (NS_PER_MS / 2) % placement.period_ns), -150_000);
        let first = placement.first_tick_ns(5 * NS_PER_S);
        assert_eq!((5 * NS_PER_S + NS_PER_MS - first) % placement.period_ns, placement.kernel_tick_offset_ns());
        assert_eq!(placement.kernel_tick_offset_ns(), 181_500);
    }

    #[test]
    fn a_placed_tick_moved_later_keeps_its_place() {
        let placement = GridPlacement { period_ns: 250 * NS_PER_US, busy_before_ns: 37_000, busy_after_ns: 150_000 };
        let first = placement.first_tick_ns(2 * NS_PER_S);
        for earliest in [first, first + 1, first + 3 * NS_PER_MS + 17, first + 250_000] {
            let moved = later_by_whole_ms(first, earliest);
            assert!(moved >= earliest && moved < earliest + NS_PER_MS, "{earliest}: {moved}");
            assert_eq!(moved % placement.stretch_ns(), first % placement.stretch_ns(), "{earliest}: {moved}");
        }
        assert_eq!(later_by_whole_ms(first, first - 5), first, "a tick already late enough stays");
    }

    #[test]
    fn a_period_with_no_common_stretch_with_the_millisecond_is_left_where_it_is() {
        let placement = GridPlacement { period_ns: 333_333, busy_before_ns: 50_000, busy_after_ns: 200_000 };
        assert_eq!(placement.stretch_ns(), 1);
        assert_eq!(placement.first_tick_ns(1_000_000_007), 1_000_000_007);
        // A 2 ms period meets whole milliseconds every 1 ms: both stay clear.
        let slow = GridPlacement { period_ns: 2 * NS_PER_MS, busy_before_ns: 150_000, busy_after_ns: 600_000 };
        assert_eq!(slow.stretch_ns(), NS_PER_MS);
        let first = slow.first_tick_ns(3 * NS_PER_S);
        // Both whole milliseconds of a cycle, one in its first half and one in its second, are clear.
        let mut seen = Vec::new();
        for whole_ms in (1..=4).map(|k| 3 * NS_PER_S + k * NS_PER_MS) {
            let offset = (whole_ms - first) % slow.period_ns;
            assert!(clearance_ns(&slow, offset) >= 0, "a whole millisecond {offset} ns after a tick");
            seen.push(offset);
        }
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 2, "{seen:?}");
    }
}
