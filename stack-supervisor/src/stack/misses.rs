//! Why each missed cycle missed, from the stamps its samples carry: the plant woke late, a process that had its
//! input and the core to itself did not run (the vCPU was away), an injected fault was in effect, or the stack.
//!
//! The chain of a cycle is strictly ordered on one core: the plant (highest SCHED_FIFO priority) publishes x_k and
//! blocks, the observer runs, then the controller, then the gate, then the plant again. At every instant of a cycle
//! one process of the chain holds its input and is the highest-priority runnable one, and each segment between
//! two stamps is straight-line code or one hand-over (a notify, a switch) that takes 1-44 us here (p50 to p99.9).
//! A segment of [`VM_STALL_NS`] or more therefore means the core ran none of the stack's code for most of it: the
//! hypervisor had the vCPU (or the kernel did). The plant's next wake-up (t_(k+1) - pre-wake) ends the window in
//! which this holds: from then the plant, at the top, may take the core on its own.

use std::ops::Range;

use control_core::safety::CommandSource;
use ipc_types::{command_flags, estimate_flags};
use stack_rt::{NS_PER_S, NS_PER_US};

use stack_telemetry::record::CycleTiming;
pub use stack_telemetry::record::{Miss, MissCause, MissCounts, StallSite};

/// A segment of the chain this long was not running. The p99.9 of a healthy step or hop is 44 us at most here, its
/// p99.99 58 us, and fewer than one in a million segments of cycles that did not miss take this long. It does not
/// scale with the period: what a segment costs does not.
pub const VM_STALL_NS: u64 = 100_000;

/// The cycle's time windows (from the scenario's `[stack]` section).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleWindows {
    /// The deadlines are in force (a realtime run); lockstep waits for every sample.
    pub deadlines: bool,
    pub period_ns: u64,
    pub gate_budget_ns: u64,
    pub controller_wait_ns: u64,
    pub watchdog_ns: u64,
    pub plant_pre_wake_ns: u64,
}

impl CycleWindows {
    pub fn of(scenario: &control_scenario::scenario::Scenario, realtime: bool) -> Self {
        let stack = crate::setup::StackSection::stack(scenario);
        let us = |v: u64| v * NS_PER_US;
        CycleWindows {
            deadlines: realtime,
            period_ns: (scenario.dt * NS_PER_S as f64).round() as u64,
            gate_budget_ns: us(stack.gate_budget_us),
            controller_wait_ns: us(stack.controller_wait_us),
            watchdog_ns: us(stack.watchdog_us),
            plant_pre_wake_ns: us(stack.plant_pre_wake_us),
        }
    }
}

/// Whether a cycle missed: the gate got no usable u_k by its deadline (it held or repeated), the gate published
/// after its deadline (whatever it published, even if the plant still took it before its watchdog), or the plant
/// got no actuator command by its watchdog (it held or repeated on its own). `applied` is what the plant applied.
pub fn missed(timing: &CycleTiming, applied: CommandSource, windows: &CycleWindows) -> bool {
    let plant_missed = applied == CommandSource::PlantWatchdog
        || (applied == CommandSource::RepeatLast && timing.gate_source != Some(CommandSource::RepeatLast));
    let gate_late = windows.deadlines && timing.actuator_sent_ns > timing.tick_ns + windows.gate_budget_ns;
    matches!(timing.gate_source, Some(CommandSource::HoldDeadline | CommandSource::RepeatLast))
        || gate_late
        || plant_missed
}

/// Classifies every missed cycle. `applied[i]` is what the plant applied in cycle `i`; `injected` are the cycle
/// ranges in which an injected fault was in effect.
pub fn classify(
    timings: &[CycleTiming],
    applied: &[CommandSource],
    injected: &[Range<usize>],
    windows: &CycleWindows,
) -> Vec<Miss> {
    timings
        .iter()
        .zip(applied)
        .enumerate()
        .filter_map(|(cycle_idx, (timing, source))| {
            let in_fault = injected.iter().any(|range| range.contains(&cycle_idx));
            classify_one(cycle_idx, timing, *source, timings.get(cycle_idx + 1), in_fault, windows)
        })
        .collect()
}

/// The miss of cycle `cycle_idx` and its cause, if it missed. `next` is the next recorded cycle's timing, and
/// `in_fault` whether an injected fault was in effect in this cycle.
pub fn classify_one(
    cycle_idx: usize,
    timing: &CycleTiming,
    applied: CommandSource,
    next: Option<&CycleTiming>,
    in_fault: bool,
    windows: &CycleWindows,
) -> Option<Miss> {
    if !missed(timing, applied, windows) {
        return None;
    }
    let (cause, site, evidence_ns) = if timing.lateness_ns >= windows.gate_budget_ns / 2 {
        (MissCause::PlantWakeup, None, timing.lateness_ns)
    } else if in_fault {
        (MissCause::Injected, None, 0)
    } else {
        match longest_stall(timing, next, windows) {
            Some((site, span_ns)) => (MissCause::VcpuAway, Some(site), span_ns),
            None => (MissCause::Stack, None, 0),
        }
    };
    Some(Miss { cycle_idx, cause, site, evidence_ns })
}

/// The longest segment of the cycle that stalled for [`VM_STALL_NS`] or more, if one did. `next` is the next
/// cycle's timing: it tells whether a process that published nothing for this cycle was alive and when it ran.
pub fn longest_stall(t: &CycleTiming, next: Option<&CycleTiming>, w: &CycleWindows) -> Option<(StallSite, u64)> {
    let tick = t.tick_ns;
    let gate_deadline = tick + w.gate_budget_ns;
    // From the plant's next wake-up on, the plant may hold the core on its own right.
    let window_end = tick + w.period_ns - w.plant_pre_wake_ns;
    // A segment counts if it began before the deadline it made the chain miss; its end is clipped to the window.
    let span = |from: u64, to: u64, deadline: u64, end: u64| -> u64 {
        if from == 0 || from >= deadline {
            return 0;
        }
        to.min(end).saturating_sub(from)
    };
    let stamped = |from: u64, to: u64| if to == 0 { 0 } else { span(from, to, gate_deadline, window_end) };
    let controller_input = t.controller_state_recv_ns.max(t.controller_estimate_recv_ns);
    // The controller's first stamp after Delta_hat_k was sent is when it ran: it takes x_k first, then the estimate
    // (an estimate that came after its own deadline leaves no receipt stamp, the state's still tells).
    let controller_ran = if t.controller_state_recv_ns >= t.estimate_sent_ns {
        t.controller_state_recv_ns
    } else {
        t.controller_estimate_recv_ns
    };
    let gate_input = t.supervisor_state_recv_ns.max(t.supervisor_command_recv_ns);
    // A process that published nothing for this cycle but did for the next one, not restarted in between, was
    // alive: it next ran when it took the next cycle's input.
    let next_ran = |published_next: bool, restored_next: bool, ran_ns: u64| {
        (published_next && !restored_next).then_some(if ran_ns == 0 { window_end } else { ran_ns })
    };
    let observer_skipped = next
        .filter(|_| t.estimate_sent_ns == 0)
        .and_then(|n| {
            next_ran(
                n.estimate_sent_ns != 0,
                n.estimate_flags & estimate_flags::RESTORED != 0,
                n.observer_state_recv_ns,
            )
        })
        .map_or(0, |ran| span(t.state_sent_ns, ran, gate_deadline, window_end));
    // Without Delta_hat_k the controller waits for its own deadline before it goes on.
    let controller_woken = if t.estimate_sent_ns != 0 { t.estimate_sent_ns } else { tick + w.controller_wait_ns };
    let controller_skipped = next
        .filter(|_| t.command_sent_ns == 0 && t.state_sent_ns != 0)
        .and_then(|n| {
            next_ran(n.command_sent_ns != 0, n.command_flags & command_flags::RESTORED != 0, n.controller_state_recv_ns)
        })
        .map_or(0, |ran| span(controller_woken, ran, gate_deadline, window_end));
    // The plant waits for the actuator command until its watchdog, and nothing outranks it.
    let watchdog = tick + w.watchdog_ns;
    let plant_got = if t.plant_command_recv_ns != 0 { t.plant_command_recv_ns } else { watchdog };
    let candidates = [
        (StallSite::PlantStep, stamped(tick + t.lateness_ns, t.state_sent_ns)),
        (StallSite::StateToObserver, stamped(t.state_sent_ns, t.observer_state_recv_ns)),
        (StallSite::ObserverStep, stamped(t.observer_state_recv_ns, t.estimate_sent_ns)),
        (StallSite::ObserverSkipped, observer_skipped),
        (StallSite::EstimateToController, stamped(t.estimate_sent_ns, controller_ran)),
        (StallSite::ControllerStep, stamped(controller_input, t.command_sent_ns)),
        (StallSite::ControllerSkipped, controller_skipped),
        (StallSite::CommandToGate, stamped(t.command_sent_ns, t.supervisor_command_recv_ns)),
        (
            StallSite::GateStep,
            if t.supervisor_command_recv_ns == 0 { 0 } else { stamped(gate_input, t.actuator_sent_ns) },
        ),
        (StallSite::ActuatorToPlant, span(t.actuator_sent_ns, plant_got, watchdog, watchdog)),
    ];
    candidates.into_iter().filter(|&(_, ns)| ns >= VM_STALL_NS).max_by_key(|&(_, ns)| ns)
}

#[cfg(test)]
mod tests {
    use super::*;

    const US: u64 = 1_000;
    const TICK: u64 = 1_000_000_000;
    const WINDOWS: CycleWindows = CycleWindows {
        deadlines: true,
        period_ns: 1_000 * US,
        gate_budget_ns: 600 * US,
        controller_wait_ns: 350 * US,
        watchdog_ns: 900 * US,
        plant_pre_wake_ns: 150 * US,
    };

    /// A healthy cycle: every stamp `at` us after the tick, in chain order.
    fn healthy() -> CycleTiming {
        let at = |us: u64| TICK + us * US;
        CycleTiming {
            tick_ns: TICK,
            lateness_ns: 100,
            state_sent_ns: at(5),
            supervisor_state_recv_ns: at(90),
            observer_state_recv_ns: at(30),
            estimate_sent_ns: at(45),
            observer_compute_ns: 5 * US,
            controller_state_recv_ns: at(60),
            controller_estimate_recv_ns: at(62),
            command_sent_ns: at(80),
            controller_compute_ns: 5 * US,
            supervisor_command_recv_ns: at(95),
            actuator_sent_ns: at(110),
            plant_command_recv_ns: at(120),
            gate_source: Some(CommandSource::Controller),
            command_flags: 0,
            estimate_flags: 0,
            states_missed: 0,
        }
    }

    /// The next cycle, a period later.
    fn next_of(t: &CycleTiming) -> CycleTiming {
        let shift = |ns: u64| if ns == 0 { 0 } else { ns + WINDOWS.period_ns };
        CycleTiming {
            tick_ns: shift(t.tick_ns),
            state_sent_ns: shift(t.state_sent_ns),
            supervisor_state_recv_ns: shift(t.supervisor_state_recv_ns),
            observer_state_recv_ns: shift(t.observer_state_recv_ns),
            estimate_sent_ns: shift(t.estimate_sent_ns),
            controller_state_recv_ns: shift(t.controller_state_recv_ns),
            controller_estimate_recv_ns: shift(t.controller_estimate_recv_ns),
            command_sent_ns: shift(t.command_sent_ns),
            supervisor_command_recv_ns: shift(t.supervisor_command_recv_ns),
            actuator_sent_ns: shift(t.actuator_sent_ns),
            plant_command_recv_ns: shift(t.plant_command_recv_ns),
            ..*t
        }
    }

    fn at(us: u64) -> u64 {
        TICK + us * US
    }

    /// The gate repeated the last command at its (late) deadline: u_k never came in time.
    fn missed_at_deadline(mut t: CycleTiming) -> CycleTiming {
        t.gate_source = Some(CommandSource::RepeatLast);
        t
    }

    fn check(case: &str, timing: CycleTiming, next: CycleTiming, expected: Option<(StallSite, u64)>) {
        let got = longest_stall(&timing, Some(&next), &WINDOWS);
        assert_eq!(got.map(|(site, ns)| (site, ns / US)), expected, "{case}");
    }

    #[test]
    fn each_stalled_segment_is_found_where_it_happened() {
        let base = healthy();
        let next = next_of(&base);
        check("healthy", base, next, None);

        let mut t = base;
        t.observer_state_recv_ns = at(400);
        t.estimate_sent_ns = at(410);
        t.controller_state_recv_ns = at(420);
        t.controller_estimate_recv_ns = at(421);
        t.command_sent_ns = at(430);
        t.supervisor_command_recv_ns = at(440);
        t.actuator_sent_ns = at(450);
        check("a hop to the observer", t, next, Some((StallSite::StateToObserver, 395)));

        let mut t = missed_at_deadline(base);
        t.supervisor_command_recv_ns = at(2_100);
        t.actuator_sent_ns = at(2_110);
        // u_k was sent at 80 us; the gate ran at 2.1 ms: clipped to the plant's next wake-up at 850 us.
        check("a hop to the gate, clipped", t, next, Some((StallSite::CommandToGate, 770)));

        let mut t = base;
        t.actuator_sent_ns = at(1_475);
        check("the gate's own step", t, next, Some((StallSite::GateStep, 755)));

        let mut t = missed_at_deadline(base);
        t.controller_state_recv_ns = at(770);
        t.controller_estimate_recv_ns = 0;
        t.command_sent_ns = at(1_248);
        t.supervisor_command_recv_ns = at(1_284);
        t.actuator_sent_ns = at(1_290);
        // Delta_hat_k sent at 45 us; the controller first ran at 770 us, past its own deadline, and went on
        // degraded: no estimate receipt, but its receipt of x_k says when it ran.
        check("the controller ran late after the estimate", t, next, Some((StallSite::EstimateToController, 725)));

        let mut t = base;
        t.command_sent_ns = at(1_430);
        check("the controller's step", t, next, Some((StallSite::ControllerStep, 788)));

        let mut t = base;
        t.plant_command_recv_ns = 0;
        // The gate published at 110 us; the plant got nothing before its watchdog at 900 us.
        check("the actuator command to the plant", t, next, Some((StallSite::ActuatorToPlant, 790)));

        let mut t = base;
        t.observer_state_recv_ns = at(95);
        check("90 us is slow, not a stall", t, next, None);
        t.observer_state_recv_ns = at(105);
        check("100 us is a stall", t, next, Some((StallSite::StateToObserver, 100)));

        let mut t = base;
        t.lateness_ns = 250 * US;
        t.state_sent_ns = at(480);
        t.observer_state_recv_ns = at(500);
        // The plant's step starts when it woke (late, but by less than half the budget).
        check("the plant's step after a late wake-up", t, next, Some((StallSite::PlantStep, 230)));

        let mut t = base;
        t.command_sent_ns = at(700);
        t.supervisor_command_recv_ns = at(1_000);
        // The hop began after the deadline (600 us): it cannot have made the chain miss it; the controller's
        // step (62 -> 700 us) did.
        check("a segment after the deadline does not count", t, next, Some((StallSite::ControllerStep, 638)));
    }

    #[test]
    fn a_process_that_published_nothing_stalled_only_if_it_was_alive() {
        let base = healthy();
        let mut t = missed_at_deadline(base);
        t.observer_state_recv_ns = 0;
        t.estimate_sent_ns = 0;
        t.controller_state_recv_ns = 0;
        t.controller_estimate_recv_ns = 0;
        t.command_sent_ns = 0;
        t.supervisor_command_recv_ns = 0;
        t.actuator_sent_ns = at(1_322);
        let mut next = next_of(&base);
        next.estimate_flags = estimate_flags::STATE_GAP;
        // x_k sent at 5 us; the observer next ran with x_(k+1): clipped at 850 us.
        check("the observer skipped x_k", t, next, Some((StallSite::ObserverSkipped, 845)));

        let mut restarted = next;
        restarted.estimate_flags = estimate_flags::RESTORED;
        restarted.command_flags = command_flags::RESTORED;
        check("a restarted observer was dead, not stalled", t, restarted, None);

        let mut dead = next;
        dead.estimate_sent_ns = 0;
        dead.command_sent_ns = 0;
        check("a process that never came back was dead", t, dead, None);

        let mut t = missed_at_deadline(base);
        t.controller_state_recv_ns = 0;
        t.controller_estimate_recv_ns = 0;
        t.command_sent_ns = 0;
        t.supervisor_command_recv_ns = 0;
        t.actuator_sent_ns = at(2_618);
        // Delta_hat_k sent at 45 us woke the controller, which next ran for k+1.
        check("the controller skipped its cycle", t, next_of(&base), Some((StallSite::ControllerSkipped, 805)));
    }

    #[test]
    fn causes_take_precedence_in_order() {
        let late_plant = {
            let mut t = missed_at_deadline(healthy());
            t.lateness_ns = 400 * US;
            t
        };
        let stalled = {
            let mut t = missed_at_deadline(healthy());
            t.supervisor_command_recv_ns = at(900);
            t
        };
        let slow = {
            let mut t = missed_at_deadline(healthy());
            t.supervisor_command_recv_ns = at(170);
            t
        };
        let ok = healthy();
        let timings = [ok, late_plant, stalled, slow, stalled, ok];
        let applied = [CommandSource::Controller, CommandSource::RepeatLast, CommandSource::RepeatLast]
            .into_iter()
            .chain([CommandSource::RepeatLast, CommandSource::RepeatLast, CommandSource::Controller])
            .collect::<Vec<_>>();
        let misses = classify(&timings, &applied, std::slice::from_ref(&(4..5)), &WINDOWS);
        let got: Vec<_> = misses.iter().map(|m| (m.cycle_idx, m.cause, m.site)).collect();
        assert_eq!(
            got,
            [
                (1, MissCause::PlantWakeup, None),
                (2, MissCause::VcpuAway, Some(StallSite::CommandToGate)),
                (3, MissCause::Stack, None),
                (4, MissCause::Injected, None),
            ]
        );
        let counts = MissCounts::of(&misses);
        assert_eq!((counts.plant_wakeup, counts.vcpu_away, counts.injected, counts.stack), (1, 1, 1, 1));
        assert_eq!(counts.by_site[StallSite::CommandToGate as usize], 1);
    }

    #[test]
    fn every_site_is_listed_once_at_its_own_index() {
        // MissCounts::by_site is indexed by `site as usize`.
        for (idx, site) in StallSite::ALL.iter().enumerate() {
            assert_eq!(*site as usize, idx, "{}", site.as_str());
        }
    }

    #[test]
    fn the_plant_missing_the_command_is_a_miss_too() {
        let t = healthy();
        assert!(!missed(&t, CommandSource::Controller, &WINDOWS));
        assert!(missed(&t, CommandSource::PlantWatchdog, &WINDOWS));
        assert!(missed(&t, CommandSource::RepeatLast, &WINDOWS), "the gate sent u_k, the plant repeated on its own");
        assert!(missed(&missed_at_deadline(t), CommandSource::RepeatLast, &WINDOWS));
    }

    #[test]
    fn a_gate_that_publishes_after_its_deadline_missed_even_if_the_plant_took_it() {
        let mut t = healthy();
        t.supervisor_command_recv_ns = at(590);
        t.actuator_sent_ns = at(600);
        assert!(!missed(&t, CommandSource::Controller, &WINDOWS), "published at the deadline");
        t.actuator_sent_ns = at(601);
        t.plant_command_recv_ns = at(610);
        assert!(missed(&t, CommandSource::Controller, &WINDOWS), "u_k published 1 us late, applied by the plant");
        let lockstep = CycleWindows { deadlines: false, ..WINDOWS };
        assert!(!missed(&t, CommandSource::Controller, &lockstep), "lockstep has no deadline");
        // Put down to a cause like any other miss: here the controller's step stalled (62 -> 580 us).
        t.command_sent_ns = at(580);
        let miss = classify_one(7, &t, CommandSource::Controller, None, false, &WINDOWS).expect("a miss");
        assert_eq!((miss.cycle_idx, miss.cause, miss.site), (7, MissCause::VcpuAway, Some(StallSite::ControllerStep)));
    }
}
