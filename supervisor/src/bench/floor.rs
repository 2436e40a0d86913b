//! The machine's floor: one thread waking on an absolute 1 kHz grid (clock_nanosleep TIMER_ABSTIME), its
//! lateness measured the way cyclictest measures it: now - intended wake-up, taken as soon as the sleep returns.
//! Like cyclictest, a wake-up more than a period late skips the grid ticks already past (and counts them) rather
//! than bursting through them. The plant ticks the stack's clock the same way, so the two compare directly.

use std::io::Write;

use stack_rt::{
    apply_rt, monotonic_ns, set_normal_scheduling, sleep_until_ns, RtReport, RtRequest, StopSignal, NS_PER_MS,
};

/// How the floor thread runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FloorSpec {
    pub core: Option<usize>,
    pub fifo_priority: Option<i32>,
    pub lock_memory: bool,
    /// Hold /dev/cpu_dma_latency at 0 while measuring (as the stack does with `stack.zero_dma_latency`).
    pub zero_dma_latency: bool,
    pub duration_ns: u64,
    pub period_ns: u64,
    /// Arm a timer this long before each tick that wakes nobody (an unread timerfd): the core then comes out
    /// of idle shortly before the tick, as it does in the stack, whose processes leave deadline timers armed.
    pub pre_wake_ns: Option<u64>,
}

/// What the floor thread measured.
#[derive(Debug, Clone)]
pub struct FloorRun {
    /// (intended wake-up, lateness) per wake-up, CLOCK_MONOTONIC ns.
    pub samples: Vec<(u64, u64)>,
    /// Grid ticks skipped because a wake-up came more than a period late.
    pub skipped_periods: u64,
    /// What the thread got of pinning, SCHED_FIFO and mlockall.
    pub rt: RtReport,
    /// Why /dev/cpu_dma_latency could not be held, when it was asked for.
    pub dma_latency_error: Option<String>,
}

/// Opens /dev/cpu_dma_latency and writes 0; the request lasts while the file stays open.
pub fn hold_zero_dma_latency() -> std::io::Result<std::fs::File> {
    let mut file = std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency")?;
    file.write_all(&0i32.to_ne_bytes())?;
    Ok(file)
}

/// A timerfd that is armed and never read: its expiry is an interrupt on the core, nothing more.
struct PreWake(std::os::fd::OwnedFd);

impl PreWake {
    fn new() -> Option<PreWake> {
        use std::os::fd::FromRawFd;
        // SAFETY: plain syscall; the descriptor is owned from here on.
        let fd = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        // SAFETY: `fd` is a fresh, open descriptor.
        (fd >= 0).then(|| PreWake(unsafe { std::os::fd::OwnedFd::from_raw_fd(fd) }))
    }

    /// Arms the timer at the absolute CLOCK_MONOTONIC time `at_ns`.
    fn arm(&self, at_ns: u64) {
        use std::os::fd::AsRawFd;
        let spec = libc::itimerspec {
            it_interval: libc::timespec { tv_sec: 0, tv_nsec: 0 },
            it_value: libc::timespec {
                tv_sec: (at_ns / 1_000_000_000) as libc::time_t,
                tv_nsec: (at_ns % 1_000_000_000) as libc::c_long,
            },
        };
        // SAFETY: a valid timerfd and itimerspec; the old value is not requested.
        unsafe { libc::timerfd_settime(self.0.as_raw_fd(), libc::TFD_TIMER_ABSTIME, &spec, std::ptr::null_mut()) };
    }
}

/// Measures the floor on a fresh thread (so that pinning and SCHED_FIFO stay with it). The loop allocates
/// nothing: the samples are preallocated for the whole duration.
pub fn measure_floor(spec: &FloorSpec, stop: &StopSignal) -> Result<FloorRun, String> {
    let spec = *spec;
    let stop = stop.clone();
    std::thread::Builder::new()
        .name("floor".into())
        .spawn(move || {
            let mut dma_latency_error = None;
            let _dma = if spec.zero_dma_latency {
                hold_zero_dma_latency().map_err(|e| dma_latency_error = Some(format!("/dev/cpu_dma_latency: {e}"))).ok()
            } else {
                None
            };
            let period_ns = spec.period_ns.max(1);
            let mut samples = Vec::with_capacity((spec.duration_ns / period_ns + 16) as usize);
            let rt = apply_rt(&RtRequest {
                core: spec.core,
                fifo_priority: spec.fifo_priority,
                lock_memory: spec.lock_memory,
            });
            let pre_wake = spec.pre_wake_ns.and_then(|pre| PreWake::new().map(|timer| (timer, pre)));
            let mut skipped_periods = 0u64;
            // The grid starts on a whole millisecond a little ahead, so the first wake-up is a real sleep.
            let start = (monotonic_ns() / NS_PER_MS + 10) * NS_PER_MS;
            let end = start + spec.duration_ns;
            let mut next = start;
            while next < end && !stop.is_stop_requested() {
                sleep_until_ns(next);
                let now = monotonic_ns();
                if samples.len() < samples.capacity() {
                    samples.push((next, now.saturating_sub(next)));
                }
                next += period_ns;
                while next < now {
                    if next < end {
                        skipped_periods += 1;
                    }
                    next += period_ns;
                }
                if let Some((timer, pre)) = &pre_wake {
                    timer.arm(next.saturating_sub(*pre));
                }
            }
            let _ = set_normal_scheduling();
            FloorRun { samples, skipped_periods, rt, dma_latency_error }
        })
        .map_err(|e| format!("starting the floor thread: {e}"))?
        .join()
        .map_err(|_| "the floor thread panicked".to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wakes_once_per_period_and_counts_every_wake_up() {
        let stop = StopSignal::new().expect("stop signal");
        let spec = FloorSpec {
            core: None,
            fifo_priority: None,
            lock_memory: false,
            zero_dma_latency: false,
            duration_ns: 50 * NS_PER_MS,
            period_ns: NS_PER_MS,
            pre_wake_ns: None,
        };
        for pre_wake_ns in [None, Some(100 * stack_rt::NS_PER_US)] {
            let run = measure_floor(&FloorSpec { pre_wake_ns, ..spec }, &stop).expect("runs");
            // Every grid tick is either woken on or skipped.
            assert_eq!(run.samples.len() as u64 + run.skipped_periods, 50);
            assert!(run.samples.windows(2).all(|w| w[1].0 > w[0].0 && (w[1].0 - w[0].0) % NS_PER_MS == 0));
            assert!(run.rt.pinned.is_none() && run.rt.fifo.is_none());
        }
    }
}
