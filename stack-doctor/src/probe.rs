//! The probes on the stack's core: timer wake-up lateness on its grid at its priority, and the interruptions
//! a spinning thread sees, each judged against the stack's budget.

use std::fmt::Write as _;

use serde::Serialize;
use stack_rt::{StopSignal, NS_PER_S, NS_PER_US};

use crate::floor::{measure_floor, FloorSpec};
use crate::interruptions::Interruptions;
use crate::item::{Item, INTERRUPTIONS, TIMER_LATENCY};
use crate::target::StackTarget;

/// A p99 above this share of the budget WARNs; above the budget it FAILs.
pub const TIMER_P99_WARN_SHARE: f64 = 0.5;

/// What the timer-latency probe measured (us).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbeSummary {
    pub seconds: f64,
    pub core: usize,
    pub priority: i32,
    pub period_us: f64,
    /// Wake-ups measured.
    pub wakeups: u64,
    /// Grid ticks skipped because a wake-up came a whole period late or more.
    pub skipped_periods: u64,
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
    /// The budget's p99 bound on the plant's wake-up lateness.
    pub budget_p99_us: f64,
    /// `stack.gate_budget_us`: a wake-up later than this misses its cycle.
    pub gate_budget_us: u64,
    /// What the probe's thread was denied (pinning, SCHED_FIFO, mlockall, the core keeper).
    pub denied: Vec<String>,
}

/// The value at percentile `p` of sorted nanoseconds, in us (the nearest rank).
pub fn percentile_us(sorted_ns: &[u64], p: f64) -> f64 {
    if sorted_ns.is_empty() {
        return 0.0;
    }
    let rank = ((p / 100.0) * sorted_ns.len() as f64).ceil() as usize;
    sorted_ns[rank.clamp(1, sorted_ns.len()) - 1] as f64 / NS_PER_US as f64
}

/// The probe's figures from its wake-up lateness (ns).
pub fn summarize_probe(
    lateness_ns: &mut [u64],
    skipped_periods: u64,
    seconds: f64,
    target: &StackTarget,
    denied: Vec<String>,
) -> ProbeSummary {
    lateness_ns.sort_unstable();
    ProbeSummary {
        seconds,
        core: target.plant_core,
        priority: target.realtime_priority,
        period_us: target.period_ns as f64 / NS_PER_US as f64,
        wakeups: lateness_ns.len() as u64,
        skipped_periods,
        p50_us: percentile_us(lateness_ns, 50.0),
        p99_us: percentile_us(lateness_ns, 99.0),
        max_us: percentile_us(lateness_ns, 100.0),
        budget_p99_us: target.lateness_budget_p99_us,
        gate_budget_us: target.gate_budget_us,
        denied,
    }
}

/// Runs the probe: `seconds` of wake-ups on an absolute grid of the control period, on the plant's core at the
/// gate's SCHED_FIFO priority, memory locked and the core kept awake as the stack does: the bench's floor thread.
pub fn probe(target: &StackTarget, seconds: f64, stop: &StopSignal) -> Result<ProbeSummary, String> {
    let spec = FloorSpec {
        core: Some(target.plant_core),
        fifo_priority: Some(target.realtime_priority),
        lock_memory: target.lock_memory,
        zero_dma_latency: target.zero_dma_latency,
        keep_awake: target.keep_core_awake,
        duration_ns: (seconds * NS_PER_S as f64).round() as u64,
        period_ns: target.period_ns,
        pre_wake_ns: None,
    };
    let run = measure_floor(&spec, stop).map_err(|e| format!("the probe did not run: {e}"))?;
    if spec.lock_memory {
        // SAFETY: plain syscall; the floor thread's mlockall is the process's, undone here.
        unsafe { libc::munlockall() };
    }
    let mut denied: Vec<String> = run.rt.denials().map(|d| d.to_string()).collect();
    denied.extend(run.dma_latency_error);
    denied.extend(run.keeper_error);
    let mut lateness: Vec<u64> = run.samples.iter().map(|&(_, lateness)| lateness).collect();
    Ok(summarize_probe(&mut lateness, run.skipped_periods, seconds, target, denied))
}

/// The probe's verdict: p99 within half the budget, no wake-up later than the gate's deadline and no skipped
/// tick passes; p99 over the budget fails; anything between warns.
pub fn check_timer_latency(probe: &ProbeSummary) -> Item {
    let where_ = format!("on core {} at SCHED_FIFO {}", probe.core, probe.priority);
    if probe.wakeups == 0 {
        return Item::warn(
            TIMER_LATENCY,
            format!("no wake-up measured in {} s {where_}", probe.seconds),
            "run supervisor doctor with a longer probe",
        );
    }
    let mut found = format!(
        "p50 {:.1} us, p99 {:.1} us, max {:.1} us over {} wake-ups in {} s {where_}; p99 is {:.0}% of the {:.0} us budget",
        probe.p50_us,
        probe.p99_us,
        probe.max_us,
        probe.wakeups,
        probe.seconds,
        100.0 * probe.p99_us / probe.budget_p99_us,
        probe.budget_p99_us
    );
    let late = probe.max_us > probe.gate_budget_us as f64;
    if late {
        let _ = write!(
            found,
            "; the latest wake-up is past stack.gate_budget_us = {} us: a missed cycle",
            probe.gate_budget_us
        );
    }
    if probe.skipped_periods > 0 {
        let ticks = if probe.skipped_periods == 1 { "tick" } else { "ticks" };
        let _ = write!(found, "; {} {ticks} skipped (a wake-up a period late or more)", probe.skipped_periods);
    }
    if !probe.denied.is_empty() {
        let _ = write!(found, "; measured without what was denied: {}", probe.denied.join("; "));
    }
    let fix = "fix the WARN and FAIL items above (preemption, isolated cores, governor, SMT, virtualisation) and \
               measure again; supervisor bench sets the stack beside this floor";
    if probe.p99_us > probe.budget_p99_us {
        Item::fail(TIMER_LATENCY, found, fix)
    } else if probe.p99_us > TIMER_P99_WARN_SHARE * probe.budget_p99_us || late || probe.skipped_periods > 0 {
        Item::warn(TIMER_LATENCY, found, fix)
    } else {
        Item::pass(TIMER_LATENCY, found)
    }
}

pub const INTERRUPTIONS_PROBE_S: f64 = 0.5;
/// A core that loses more than this share of its time (%) to gaps WARNs.
pub const INTERRUPTIONS_LOST_WARN_PERCENT: f64 = 1.0;

/// The interruptions probe's verdict: no periodic source and under [`INTERRUPTIONS_LOST_WARN_PERCENT`] of the core
/// lost passes; anything else warns (a periodic interruption costs the cycle it lands in, at any rate).
pub fn check_interruptions(found: &Interruptions) -> Item {
    let mut text = format!(
        "{} gaps over {} us in {} s spinning on core {} at SCHED_FIFO {} ({:.2}% of its time), the longest {:.1} us",
        found.gaps,
        crate::interruptions::GAP_NS / NS_PER_US,
        found.seconds,
        found.core,
        found.priority,
        found.lost_percent,
        found.longest_us
    );
    if found.periodic.is_empty() {
        text.push_str("; no periodic source");
    }
    for source in &found.periodic {
        let _ = write!(
            text,
            "; every {:.0} us ({} of {} periods) at +{:.0} us, {:.1} us each (max {:.1}), its phase drifting \
             {:+.1} +- {:.1} us/s",
            source.period_us,
            source.count,
            source.periods,
            source.phase_us,
            source.mean_us,
            source.max_us,
            source.drift_us_per_s,
            source.drift_error_us_per_s
        );
    }
    if !found.denied.is_empty() {
        let _ = write!(text, "; measured without what was denied: {}", found.denied.join("; "));
    }
    if found.periodic.is_empty() && found.lost_percent <= INTERRUPTIONS_LOST_WARN_PERCENT {
        return Item::pass(INTERRUPTIONS, text);
    }
    Item::warn(
        INTERRUPTIONS,
        text,
        "a source on the kernel's tick period (1/CONFIG_HZ) whose phase stays put from one run of the doctor to the \
         next is the tick: nohz_full on the stack's cores stops it; one that moves between runs, or has another \
         period, comes from outside the kernel (on a VM the host's timer: host \
         cores dedicated to the vCPUs; on bare metal firmware, SMIs: the BIOS's power and management settings)",
    )
}

/// The quick checks' FAILs for `supervisor run`, one line each (`doctor: FAIL NAME: FOUND; fix: FIX`); the

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::Verdict;
    use crate::target::testing::target;

    #[test]
    fn the_probe_is_judged_against_the_budget() {
        use Verdict::{Fail, Pass, Warn};
        let t = target();
        // (lateness us of 100 wake-ups: 99 at `low`, 1 at `high`), skipped -> verdict, a piece of `found`
        let cases = [
            (10, 20, 0, Pass, "p99 10.0 us"),
            (130, 130, 0, Warn, "p99 is 52% of the 250 us budget"),
            (260, 260, 0, Fail, "p99 260.0 us"),
            (10, 700, 0, Warn, "past stack.gate_budget_us = 600 us"),
            (10, 20, 2, Warn, "2 ticks skipped"),
        ];
        for (low, high, skipped, verdict, needle) in cases {
            let mut lateness: Vec<u64> = (0..99).map(|_| low * 1_000).chain([high * 1_000]).collect();
            let summary = summarize_probe(&mut lateness, skipped, 0.1, &t, Vec::new());
            assert_eq!(summary.wakeups, 100);
            assert_eq!(summary.max_us, high as f64);
            let item = check_timer_latency(&summary);
            assert_eq!(item.verdict, verdict, "{summary:?}: {item:?}");
            assert!(item.found.contains(needle), "{item:?} lacks {needle:?}");
        }
        let none = summarize_probe(&mut [], 0, 0.1, &t, vec!["SCHED_FIFO denied".into()]);
        assert_eq!(check_timer_latency(&none).verdict, Warn);
        assert_eq!(t.lateness_budget_p99_us, 250.0, "the default budget's plant_tick_lateness p99");
    }

    #[test]
    fn the_probe_measures_wake_ups() {
        let stop = StopSignal::new().expect("stop signal");
        let core = *stack_rt::available_cores().first().expect("a usable core");
        let t =
            StackTarget { cores: vec![core], plant_core: core, lock_memory: false, keep_core_awake: false, ..target() };
        let summary = probe(&t, 0.05, &stop).expect("the probe runs");
        assert_eq!(summary.wakeups + summary.skipped_periods, 50, "{summary:?}");
        assert!(summary.p50_us <= summary.p99_us && summary.p99_us <= summary.max_us, "{summary:?}");
    }

    #[test]
    fn a_periodic_interruption_warns_and_a_quiet_core_passes() {
        use crate::interruptions::PeriodicSource;
        let quiet = Interruptions {
            seconds: 0.5,
            core: 1,
            priority: 80,
            gaps: 3,
            lost_percent: 0.01,
            longest_us: 12.0,
            periodic: vec![],
            other_gaps: 3,
            denied: vec![],
        };
        let item = check_interruptions(&quiet);
        assert_eq!(item.verdict, Verdict::Pass, "{item:?}");
        assert!(item.found.contains("no periodic source") && item.fix.is_none(), "{item:?}");
        let lossy = Interruptions { lost_percent: 1.5, ..quiet.clone() };
        assert_eq!(check_interruptions(&lossy).verdict, Verdict::Warn);
        let host = PeriodicSource {
            period_us: 1000.0,
            count: 500,
            periods: 500,
            phase_us: 800.0,
            drift_us_per_s: 2.0,
            drift_error_us_per_s: 0.4,
            mean_us: 21.0,
            max_us: 30.0,
        };
        let item = check_interruptions(&Interruptions { periodic: vec![host], other_gaps: 0, gaps: 500, ..quiet });
        assert_eq!(item.verdict, Verdict::Warn, "{item:?}");
        assert!(item.found.contains("every 1000 us (500 of 500 periods) at +800 us, 21.0 us each"), "{}", item.found);
        assert!(item.found.contains("drifting +2.0 +- 0.4 us/s"), "{}", item.found);
        assert!(item.fix.is_some_and(|fix| fix.contains("nohz_full")));
    }
}
