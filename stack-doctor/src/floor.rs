//! The machine's floor: one thread waking on an absolute 1 kHz grid (clock_nanosleep TIMER_ABSTIME), its
//! lateness measured the way cyclictest measures it: now - intended wake-up, taken as soon as the sleep returns.
//! Like cyclictest, a wake-up more than a period late skips the grid ticks already past (and counts them) rather
//! than bursting through them. The plant ticks the stack's clock the same way, so the two compare directly.

use std::io::Write;

use stack_rt::{
    apply_rt, monotonic_ns, set_normal_scheduling, sleep_until_ns, spin_until_ns, RtReport, RtRequest, StopSignal,
    NS_PER_MS,
};

/// How the floor thread runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FloorSpec {
    pub core: Option<usize>,
    pub fifo_priority: Option<i32>,
    pub lock_memory: bool,
    /// Hold /dev/cpu_dma_latency at 0 while measuring (as the stack does with `stack.zero_dma_latency`).
    pub zero_dma_latency: bool,
    /// Keep the thread's core out of idle while measuring (as the stack does with `stack.keep_core_awake`).
    pub keep_awake: bool,
    pub duration_ns: u64,
    pub period_ns: u64,
    /// Sleep until this long before each tick, then spin to it: the plant's strategy
    /// (`stack.plant_pre_wake_us`). The lateness is still taken against the tick.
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
    /// Why the core could not be kept awake, when it was asked for.
    pub keeper_error: Option<String>,
}

impl FloorRun {
    /// Appends a later slice of the same measurement.
    pub fn absorb(&mut self, later: FloorRun) {
        self.samples.extend(later.samples);
        self.skipped_periods += later.skipped_periods;
        if self.dma_latency_error.is_none() {
            self.dma_latency_error = later.dma_latency_error;
        }
        if self.keeper_error.is_none() {
            self.keeper_error = later.keeper_error;
        }
    }
}

/// Opens /dev/cpu_dma_latency and writes 0; the request lasts while the file stays open.
pub fn hold_zero_dma_latency() -> std::io::Result<std::fs::File> {
    let mut file = std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency")?;
    file.write_all(&0i32.to_ne_bytes())?;
    Ok(file)
}

/// Why the floor thread gave no measurement.
#[derive(Debug, thiserror::Error)]
pub enum FloorError {
    #[error("starting the floor thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error("the floor thread panicked")]
    Panicked,
}

/// Measures the floor on a fresh thread (so that pinning and SCHED_FIFO stay with it). The loop allocates
/// nothing: the samples are preallocated for the whole duration.
pub fn measure_floor(spec: &FloorSpec, stop: &StopSignal) -> Result<FloorRun, FloorError> {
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
            let (_keeper, keeper_errors) = match spec.core {
                Some(core) if spec.keep_awake => stack_rt::CoreKeeper::start(&[core]),
                _ => stack_rt::CoreKeeper::start(&[]),
            };
            let keeper_error = keeper_errors.first().map(|e| e.to_string());
            let period_ns = spec.period_ns.max(1);
            let mut samples = Vec::with_capacity((spec.duration_ns / period_ns + 16) as usize);
            let rt = apply_rt(&RtRequest {
                core: spec.core,
                fifo_priority: spec.fifo_priority,
                lock_memory: spec.lock_memory,
            });
            let pre_wake_ns = spec.pre_wake_ns.unwrap_or(0);
            let mut skipped_periods = 0u64;
            // The grid starts a little ahead (the first wake-up is a real sleep) at whatever phase the clock has,
            // as cyclictest's does. Not on a whole millisecond: the kernel's own tick (250 Hz here, on whole
            // milliseconds, running whenever the core is kept awake) would land on every fourth wake-up and add
            // its ~20 us to it; the plant's grid is placed clear of it too (stack_rt::GridPlacement).
            let start = monotonic_ns() + 10 * NS_PER_MS;
            let end = start + spec.duration_ns;
            let mut next = start;
            while next < end && !stop.is_stop_requested() {
                sleep_until_ns(next.saturating_sub(pre_wake_ns));
                if pre_wake_ns > 0 {
                    spin_until_ns(next);
                }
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
            }
            let _ = set_normal_scheduling();
            FloorRun { samples, skipped_periods, rt, dma_latency_error, keeper_error }
        })
        .map_err(FloorError::Thread)?
        .join()
        .map_err(|_| FloorError::Panicked)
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
            keep_awake: false,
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
            // The grid keeps the phase it started at, whatever the wake-ups did.
            let first = run.samples[0].0;
            assert!(run.samples.iter().all(|&(tick, _)| (tick - first) % NS_PER_MS == 0));
        }
    }
}
