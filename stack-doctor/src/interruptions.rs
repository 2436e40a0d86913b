//! What takes the stack's core away from it: a thread spins on the clock at the stack's priority, and every jump
//! between two consecutive reads longer than [`GAP_NS`] is a moment the core ran something else (an interrupt,
//! the kernel's tick, the hypervisor). Gaps that recur on a fixed period are reported as periodic sources with
//! their phase on CLOCK_MONOTONIC: the kernel's own tick keeps its phase, a source outside the guest's clock
//! (the host's timer on a VM) drifts against it.

use serde::Serialize;
use stack_rt::{monotonic_ns, StopSignal, NS_PER_MS, NS_PER_S, NS_PER_US};

/// A jump between two clock reads longer than this is a gap (a read takes about 30 ns).
pub const GAP_NS: u64 = 5_000;
/// The periods tried, shortest first: the kernel's tick at CONFIG_HZ = 1000, 500, 300, 250 and 100.
pub const CANDIDATE_PERIODS_NS: [u64; 5] = [NS_PER_MS, 2 * NS_PER_MS, 3_333_333, 4 * NS_PER_MS, 10 * NS_PER_MS];
/// The width of a phase bin when gaps are folded onto a period.
const PHASE_BIN_NS: u64 = 20 * NS_PER_US;
/// A source is periodic when this share of its periods, or more, had a gap in the same 60 us of phase.
const PERIODIC_SHARE: f64 = 0.8;
/// A period is tried only if the probe spans this many of it.
const MIN_PERIODS: u64 = 20;

/// One moment the spinning thread did not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Gap {
    /// CLOCK_MONOTONIC when the gap began (the last read before it).
    pub start_ns: u64,
    pub length_ns: u64,
}

/// Gaps that recur every `period_ns` at about the same phase.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PeriodicSource {
    pub period_us: f64,
    /// Gaps of this source, and the periods the probe spanned.
    pub count: u64,
    pub periods: u64,
    /// Where in the period (on CLOCK_MONOTONIC, from a multiple of the period) its gaps began, at the probe's start.
    pub phase_us: f64,
    /// How fast that phase moved (us per s): about 0 for the kernel's tick, which keeps the guest's clock.
    pub drift_us_per_s: f64,
    /// The standard error of that slope: the gaps' own jitter makes a short probe's drift uncertain.
    pub drift_error_us_per_s: f64,
    pub mean_us: f64,
    pub max_us: f64,
}

/// What the probe found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Interruptions {
    pub seconds: f64,
    pub core: usize,
    pub priority: i32,
    pub gaps: u64,
    /// The share of the probe's time the thread did not run (%).
    pub lost_percent: f64,
    pub longest_us: f64,
    pub periodic: Vec<PeriodicSource>,
    /// Gaps of no periodic source.
    pub other_gaps: u64,
    /// What the probe's thread was denied (pinning, SCHED_FIFO).
    pub denied: Vec<String>,
}

/// Spins on `core` at SCHED_FIFO `priority` for `duration_ns` (or until `stop`) and returns the gaps it saw. The
/// thread is gone when this returns. A spin at SCHED_FIFO holds the core: keep it well under the kernel's RT
/// throttling window (950 ms in every second by default).
pub fn spin_gaps(
    core: usize,
    priority: i32,
    duration_ns: u64,
    stop: &StopSignal,
) -> Result<(Vec<Gap>, Vec<String>), String> {
    let stop = stop.clone();
    let thread = std::thread::Builder::new()
        .name("doctor-spin".into())
        .spawn(move || {
            let mut denied = Vec::new();
            if let Err(e) = stack_rt::pin_current_thread(core) {
                denied.push(e.to_string());
            }
            if let Err(e) = stack_rt::set_fifo_priority(priority) {
                denied.push(e.to_string());
            }
            // Room for a gap every 100 us: more than any source reported here; the rest are dropped.
            let mut gaps = Vec::with_capacity((duration_ns / (100 * NS_PER_US)) as usize + 16);
            let start = monotonic_ns();
            let end = start + duration_ns;
            let mut last = start;
            loop {
                let now = monotonic_ns();
                if now - last > GAP_NS && gaps.len() < gaps.capacity() {
                    gaps.push(Gap { start_ns: last, length_ns: now - last });
                }
                last = now;
                if now >= end || stop.is_stop_requested() {
                    break;
                }
            }
            (gaps, denied)
        })
        .map_err(|e| format!("starting the spinning thread: {e}"))?;
    thread.join().map_err(|_| "the spinning thread panicked".to_string())
}

/// The periodic sources among `gaps`, seen over `[start_ns, start_ns + duration_ns)`. Each candidate period, the
/// shortest first, takes the gaps that fall in its busiest 60 us of phase if they fill [`PERIODIC_SHARE`] of its
/// periods; what it takes is not offered to the longer periods.
pub fn analyse(
    gaps: &[Gap],
    start_ns: u64,
    duration_ns: u64,
    core: usize,
    priority: i32,
    denied: Vec<String>,
) -> Interruptions {
    let lost_ns: u64 = gaps.iter().map(|g| g.length_ns).sum();
    let longest_ns = gaps.iter().map(|g| g.length_ns).max().unwrap_or(0);
    let mut left: Vec<Gap> = gaps.to_vec();
    let mut periodic = Vec::new();
    for period_ns in CANDIDATE_PERIODS_NS {
        let periods = duration_ns / period_ns;
        if periods < MIN_PERIODS || left.is_empty() {
            continue;
        }
        let bins = period_ns.div_ceil(PHASE_BIN_NS) as usize;
        let mut counts = vec![0u64; bins];
        for gap in &left {
            counts[((gap.start_ns % period_ns) / PHASE_BIN_NS) as usize] += 1;
        }
        // The busiest three neighbouring bins, the period taken as a circle.
        let window = |first: usize| (0..3).map(|k| counts[(first + k) % bins]).sum::<u64>();
        let first = (0..bins).max_by_key(|&b| window(b)).unwrap_or(0);
        if (window(first) as f64) < PERIODIC_SHARE * periods as f64 {
            continue;
        }
        let center_ns = (first as u64 * PHASE_BIN_NS + 3 * PHASE_BIN_NS / 2) % period_ns;
        // A gap's phase as an offset from the window's centre, in (-period/2, period/2].
        let offset = |gap: &Gap| {
            let phase = (gap.start_ns % period_ns) as i64 - center_ns as i64;
            let half = period_ns as i64 / 2;
            ((phase + half).rem_euclid(period_ns as i64)) - half
        };
        let (taken, rest): (Vec<Gap>, Vec<Gap>) =
            left.iter().partition(|gap| offset(gap).unsigned_abs() <= 3 * PHASE_BIN_NS / 2);
        left = rest;
        periodic.push(source(&taken, period_ns, periods, start_ns, center_ns, &offset));
    }
    Interruptions {
        seconds: duration_ns as f64 / NS_PER_S as f64,
        core,
        priority,
        gaps: gaps.len() as u64,
        lost_percent: if duration_ns == 0 { 0.0 } else { 100.0 * lost_ns as f64 / duration_ns as f64 },
        longest_us: us(longest_ns),
        periodic,
        other_gaps: left.len() as u64,
        denied,
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / NS_PER_US as f64
}

/// One source's figures; its drift is the least-squares slope of the gaps' phase against time.
fn source(
    taken: &[Gap],
    period_ns: u64,
    periods: u64,
    start_ns: u64,
    center_ns: u64,
    offset: &dyn Fn(&Gap) -> i64,
) -> PeriodicSource {
    let n = taken.len() as f64;
    let points: Vec<(f64, f64)> = taken
        .iter()
        .map(|g| ((g.start_ns.saturating_sub(start_ns)) as f64 / NS_PER_S as f64, offset(g) as f64 / 1e3))
        .collect();
    let mean_t = points.iter().map(|p| p.0).sum::<f64>() / n;
    let mean_o = points.iter().map(|p| p.1).sum::<f64>() / n;
    let var_t: f64 = points.iter().map(|p| (p.0 - mean_t).powi(2)).sum();
    let drift =
        if var_t > 0.0 { points.iter().map(|p| (p.0 - mean_t) * (p.1 - mean_o)).sum::<f64>() / var_t } else { 0.0 };
    let residuals: f64 = points.iter().map(|p| (p.1 - mean_o - drift * (p.0 - mean_t)).powi(2)).sum();
    let drift_error = if var_t > 0.0 && n > 2.0 { (residuals / (n - 2.0) / var_t).sqrt() } else { 0.0 };
    let phase_at_start = (center_ns as f64 / 1e3 + mean_o - drift * mean_t).rem_euclid(period_ns as f64 / 1e3);
    let lengths: Vec<u64> = taken.iter().map(|g| g.length_ns).collect();
    PeriodicSource {
        period_us: us(period_ns),
        count: taken.len() as u64,
        periods,
        phase_us: phase_at_start,
        drift_us_per_s: drift,
        drift_error_us_per_s: drift_error,
        mean_us: us(lengths.iter().sum::<u64>()) / n,
        max_us: us(lengths.iter().copied().max().unwrap_or(0)),
    }
}

/// Runs the probe for `seconds` on `core` at `priority` and analyses it.
pub fn probe(core: usize, priority: i32, seconds: f64, stop: &StopSignal) -> Result<Interruptions, String> {
    let duration_ns = (seconds * NS_PER_S as f64).round() as u64;
    let start_ns = monotonic_ns();
    let (gaps, denied) = spin_gaps(core, priority, duration_ns, stop)?;
    let measured_ns = monotonic_ns().saturating_sub(start_ns).min(duration_ns);
    Ok(analyse(&gaps, start_ns, measured_ns, core, priority, denied))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = NS_PER_MS;
    const US: u64 = NS_PER_US;

    /// Gaps of `length_ns` every `period_ns` from `phase_ns`, the phase moving `drift_ns_per_s`, over `duration_ns`.
    fn source_gaps(period_ns: u64, phase_ns: u64, drift_ns_per_s: i64, length_ns: u64, duration_ns: u64) -> Vec<Gap> {
        (0..duration_ns / period_ns)
            .map(|k| {
                let t = k * period_ns;
                let moved = drift_ns_per_s * t as i64 / NS_PER_S as i64;
                Gap { start_ns: (t as i64 + phase_ns as i64 + moved) as u64, length_ns }
            })
            .collect()
    }

    fn merged(mut sets: Vec<Vec<Gap>>) -> Vec<Gap> {
        let mut all: Vec<Gap> = sets.drain(..).flatten().collect();
        all.sort_by_key(|g| g.start_ns);
        all
    }

    #[test]
    fn a_host_timer_and_the_kernels_tick_are_told_apart_with_their_phase_and_drift() {
        // A 1 ms source at 800 us drifting 2 us/s (the host's timer on a VM), the 250 Hz tick at 3990 us, and three
        // stray gaps.
        let duration = 500 * MS;
        let gaps = merged(vec![
            source_gaps(MS, 800 * US, 2_000, 21 * US, duration),
            source_gaps(4 * MS, 3_990 * US, 0, 18 * US, duration),
            vec![
                Gap { start_ns: 1_234_567, length_ns: 40 * US },
                Gap { start_ns: 99_000_000, length_ns: 6 * US },
                Gap { start_ns: 300_500_000, length_ns: 250 * US },
            ],
        ]);
        let found = analyse(&gaps, 0, duration, 1, 80, vec![]);
        assert_eq!(found.gaps, 500 + 125 + 3);
        assert_eq!(found.periodic.len(), 2, "{found:?}");
        let (host, tick) = (&found.periodic[0], &found.periodic[1]);
        assert_eq!((host.period_us, host.count, host.periods), (1000.0, 500, 500));
        assert!((host.phase_us - 800.0).abs() < 0.5, "{host:?}");
        assert!((host.drift_us_per_s - 2.0).abs() < 0.05, "{host:?}");
        // Gaps exactly on their line leave no doubt about the slope.
        assert!(host.drift_error_us_per_s < 0.01, "{host:?}");
        assert!((host.mean_us - 21.0).abs() < 1e-9 && (host.max_us - 21.0).abs() < 1e-9, "{host:?}");
        assert_eq!((tick.period_us, tick.count, tick.periods), (4000.0, 125, 125));
        assert!((tick.phase_us - 3990.0).abs() < 0.5 && tick.drift_us_per_s.abs() < 0.05, "{tick:?}");
        assert_eq!(found.other_gaps, 3);
        assert_eq!(found.longest_us, 250.0);
        let lost = 500.0 * 21.0 + 125.0 * 18.0 + 40.0 + 6.0 + 250.0;
        assert!((found.lost_percent - 100.0 * lost / 500_000.0).abs() < 1e-9, "{}", found.lost_percent);
    }

    #[test]
    fn gaps_at_random_phases_are_no_periodic_source() {
        // A fixed pseudo-random sequence: 300 gaps scattered over 500 ms.
        let mut x: u64 = 0x2545_f491_4f6c_dd1d;
        let gaps: Vec<Gap> = (0..300)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                Gap { start_ns: x % (500 * MS), length_ns: 10 * US }
            })
            .collect();
        let found = analyse(&gaps, 0, 500 * MS, 1, 80, vec![]);
        assert!(found.periodic.is_empty(), "{:?}", found.periodic);
        assert_eq!(found.other_gaps, 300);
    }

    #[test]
    fn a_source_that_misses_too_many_of_its_periods_is_not_periodic() {
        // Every other millisecond only: half of the 1 ms periods, and as a 2 ms source every one of them.
        let gaps = source_gaps(2 * MS, 300 * US, 0, 10 * US, 500 * MS);
        let found = analyse(&gaps, 0, 500 * MS, 1, 80, vec![]);
        assert_eq!(found.periodic.len(), 1, "{found:?}");
        assert_eq!(found.periodic[0].period_us, 2000.0);
        // Too short a probe for any period: nothing is called periodic.
        let short = analyse(&gaps[..5], 0, 10 * MS, 1, 80, vec![]);
        assert!(short.periodic.is_empty() && short.other_gaps == 5, "{short:?}");
    }

    #[test]
    fn the_spinning_thread_reports_gaps_in_order_and_ends_on_time() {
        let stop = StopSignal::new().expect("a stop signal");
        let started = std::time::Instant::now();
        let (gaps, _denied) = spin_gaps(0, 1, 20 * MS, &stop).expect("the probe runs");
        assert!(started.elapsed() < std::time::Duration::from_secs(2));
        assert!(gaps.windows(2).all(|w| w[0].start_ns + w[0].length_ns <= w[1].start_ns), "{gaps:?}");
        assert!(gaps.iter().all(|g| g.length_ns > GAP_NS));
    }
}
