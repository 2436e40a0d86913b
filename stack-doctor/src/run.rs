//! The doctor's runs: every check in report order with the probes (`supervisor doctor`), and the quick checks'
//! FAILs at the start of `supervisor run`.

use control_scenario::scenario::Scenario;
use stack_rt::StopSignal;
use stack_supervisor::stack::StackOptions;

use crate::cores::{check_cpu_governor, check_isolated_cores, check_smt};
use crate::item::{
    Item, Verdict, INTERRUPTIONS, MLOCKALL, PINNING, RLIMIT_MEMLOCK, RLIMIT_RTPRIO, SCHED_FIFO, STEAL_TIME,
    TIMER_LATENCY,
};
use crate::kernel::{check_preemption, check_rt_throttling};
use crate::limits::{
    check_mlockall, check_pinning, check_rlimit_memlock, check_rlimit_rtprio, check_sched_fifo, read_capabilities,
    read_limit, try_grants, LimitKind,
};
use crate::probe::{check_interruptions, check_timer_latency, probe, INTERRUPTIONS_PROBE_S};
use crate::report::Report;
use crate::root::Root;
use crate::system::{
    check_clocksource, check_irqbalance, check_steal_time, check_transparent_hugepages, read_core_times,
};
use crate::target::{Context, StackTarget};
use crate::virt::check_virtualisation;

pub fn quick_items(root: &Root, ctx: &Context, steal: Item) -> Vec<Item> {
    let caps = read_capabilities(root);
    let grants = try_grants(&ctx.target);
    vec![
        check_preemption(root),
        check_rt_throttling(root),
        check_rlimit_rtprio(&read_limit(LimitKind::RtPrio), &caps, &ctx.target),
        check_rlimit_memlock(&read_limit(LimitKind::MemLock), &caps, &ctx.target),
        check_sched_fifo(&grants, &ctx.target),
        check_mlockall(&grants),
        check_pinning(&grants, &ctx.target),
        check_cpu_governor(root, ctx),
        check_smt(root, ctx),
        check_isolated_cores(root, ctx),
        check_clocksource(root),
        check_virtualisation(&ctx.virt),
        steal,
        check_irqbalance(root, ctx),
        check_transparent_hugepages(root),
    ]
}

/// `supervisor doctor`: the quick checks, then the timer-latency probe of `probe_seconds` (none for 0) with the
/// steal time over it (since boot without a probe).
pub fn doctor(root: &Root, scenario: &Scenario, probe_seconds: f64, stop: &StopSignal) -> Report {
    let ctx = Context::read(root, StackTarget::of(scenario));
    if probe_seconds <= 0.0 {
        let steal = check_steal_time(None, &read_core_times(root), &ctx, "since boot");
        return Report::new(ctx.target.clone(), quick_items(root, &ctx, steal), None);
    }
    // The probe runs after the other checks and alone: the trial thread is gone by then.
    let mut items = quick_items(root, &ctx, Item::pass(STEAL_TIME, ""));
    eprintln!(
        "doctor: timer-latency probe, {probe_seconds} s on core {} at SCHED_FIFO {}",
        ctx.target.plant_core, ctx.target.realtime_priority
    );
    let start = read_core_times(root);
    let measured = probe(&ctx.target, probe_seconds, stop);
    let end = read_core_times(root);
    let window = format!("during the {probe_seconds} s probe");
    if let Some(steal) = items.iter_mut().find(|i| i.name == STEAL_TIME) {
        *steal = check_steal_time(Some(&start), &end, &ctx, &window);
    }
    let (item, summary) = match measured {
        Ok(summary) => (check_timer_latency(&summary), Some(summary)),
        Err(error) => (Item::warn(TIMER_LATENCY, error, "run supervisor doctor again"), None),
    };
    items.push(item);
    let seconds = INTERRUPTIONS_PROBE_S.min(probe_seconds);
    eprintln!("doctor: interruptions probe, {seconds} s spinning on core {}", ctx.target.plant_core);
    let spun = crate::interruptions::probe(ctx.target.plant_core, ctx.target.realtime_priority, seconds, stop);
    let (item, interruptions) = match spun {
        Ok(found) => (check_interruptions(&found), Some(found)),
        Err(error) => (Item::warn(INTERRUPTIONS, error, "run supervisor doctor again"), None),
    };
    items.push(item);
    let mut report = Report::new(ctx.target, items, summary);
    report.interruptions = interruptions;
    report
}

/// How long the interruptions probe spins (at most the probe's time): well inside the kernel's RT throttling window.

/// SCHED_FIFO and memory items are left out without `realtime_setup`, pinning without `pin`.
pub fn startup_fail_lines(root: &Root, scenario: &Scenario, realtime_setup: bool, pin: bool) -> Vec<String> {
    let ctx = Context::read(root, StackTarget::of(scenario));
    let steal = check_steal_time(None, &read_core_times(root), &ctx, "since boot");
    let skipped = |name: &str| {
        (!realtime_setup && [SCHED_FIFO, MLOCKALL, RLIMIT_RTPRIO, RLIMIT_MEMLOCK].contains(&name))
            || (!pin && name == PINNING)
    };
    quick_items(root, &ctx, steal)
        .into_iter()
        .filter(|item| item.verdict == Verdict::Fail && !skipped(item.name))
        .map(|item| format!("doctor: FAIL {}: {}; fix: {}", item.name, item.found, item.fix.unwrap_or_default()))
        .collect()
}

/// At the start of `supervisor run`: prints [`startup_fail_lines`] on stderr for a realtime run (a lockstep run
/// does not depend on the machine's timing); the run goes on.
pub fn print_startup_fails(options: &StackOptions) {
    if options.mode != stack_rt::child::Mode::Realtime {
        return;
    }
    for line in startup_fail_lines(&Root::system(), &options.scenario, options.realtime_setup, options.pin) {
        eprintln!("{line}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::{ISOLATED_CORES, PREEMPTION, TRANSPARENT_HUGEPAGES};
    use crate::kernel::KERNEL_VERSION;
    use crate::root::testing::Fake;
    use crate::system::THP;
    use crate::target::testing::target;

    #[test]
    fn on_an_empty_tree_every_check_warns_that_it_could_not_read() {
        let fake = Fake::new();
        let root = fake.root();
        let ctx = Context::read(&root, target());
        let steal = check_steal_time(None, &read_core_times(&root), &ctx, "since boot");
        let items = [
            check_preemption(&root),
            check_rt_throttling(&root),
            check_rlimit_rtprio(&Err("could not read RLIMIT_RTPRIO: x".into()), &read_capabilities(&root), &ctx.target),
            check_cpu_governor(&root, &ctx),
            check_smt(&root, &ctx),
            check_isolated_cores(&root, &ctx),
            check_clocksource(&root),
            check_virtualisation(&ctx.virt),
            steal,
            check_irqbalance(&root, &ctx),
            check_transparent_hugepages(&root),
        ];
        for item in items {
            assert_eq!(item.verdict, Verdict::Warn, "{item:?}");
            assert!(item.found.contains("could not read"), "{item:?}");
        }
    }

    #[test]
    fn a_run_is_told_its_fails_only() {
        let scenario = stack_supervisor::setup::ScenarioChoice::default().load().expect("the paper scenario");
        let fake = Fake::with(&[
            (KERNEL_VERSION, "#1 SMP Tue"),
            ("/sys/devices/system/cpu/isolated", "0\n"),
            (THP, "[always] madvise never\n"),
        ]);
        let root = fake.root();
        let lines = startup_fail_lines(&root, &scenario, true, true);
        assert!(lines.iter().all(|l| l.starts_with("doctor: FAIL ") && l.contains("; fix: ")), "{lines:?}");
        for name in [PREEMPTION, ISOLATED_CORES] {
            assert!(lines.iter().any(|l| l.starts_with(&format!("doctor: FAIL {name}: "))), "{name}: {lines:?}");
        }
        // A WARN is not a FAIL.
        assert!(!lines.iter().any(|l| l.contains(TRANSPARENT_HUGEPAGES)), "{lines:?}");
        // Without SCHED_FIFO and memory locking, or pinning, their items say nothing.
        let unasked = startup_fail_lines(&root, &scenario, false, false);
        let quiet = [SCHED_FIFO, MLOCKALL, RLIMIT_RTPRIO, RLIMIT_MEMLOCK, PINNING];
        assert!(!unasked.iter().any(|l| quiet.iter().any(|name| l.starts_with(&format!("doctor: FAIL {name}: ")))));
        assert!(unasked.iter().any(|l| l.starts_with("doctor: FAIL preemption: ")), "{unasked:?}");
    }
}
