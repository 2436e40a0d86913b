//! The machine around the cores: clock source, steal time, irqbalance and transparent huge pages.

use std::collections::BTreeMap;

use crate::item::{Item, CLOCKSOURCE, IRQBALANCE, STEAL_TIME, TRANSPARENT_HUGEPAGES};
use crate::root::{Root, UNREADABLE_FIX};
use crate::target::Context;

pub(crate) const CLOCKSOURCE_DIR: &str = "/sys/devices/system/clocksource/clocksource0";

/// The clock source: the TSC (x86) or the architected counter (arm64) passes; anything else warns.
pub fn check_clocksource(root: &Root) -> Item {
    let current = match root.read_trimmed(&format!("{CLOCKSOURCE_DIR}/current_clocksource")) {
        Ok(current) => current,
        Err(error) => return Item::warn(CLOCKSOURCE, error, UNREADABLE_FIX),
    };
    let available = root.read_trimmed(&format!("{CLOCKSOURCE_DIR}/available_clocksource")).unwrap_or_default();
    let available = if available.is_empty() { String::new() } else { format!(" (available: {available})") };
    if matches!(current.as_str(), "tsc" | "arch_sys_counter") {
        return Item::pass(CLOCKSOURCE, format!("{current}{available}"));
    }
    Item::warn(
        CLOCKSOURCE,
        format!("{current}{available}: slower to read and less steady than the TSC"),
        "clocksource=tsc on the kernel command line where the TSC is stable (constant_tsc and nonstop_tsc in \
         /proc/cpuinfo), or at once: echo tsc > /sys/devices/system/clocksource/clocksource0/current_clocksource",
    )
}

/// Per core: (all time, steal time), in clock ticks, from /proc/stat's `cpuN` lines.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CoreTimes(pub BTreeMap<usize, (u64, u64)>);

/// /proc/stat's `cpuN` lines.
pub fn read_core_times(root: &Root) -> Result<CoreTimes, String> {
    const STAT: &str = "/proc/stat";
    let text = root.read(STAT)?;
    let mut times = BTreeMap::new();
    for line in text.lines() {
        let mut fields = line.split_whitespace();
        let Some(id) = fields.next().and_then(|f| f.strip_prefix("cpu")).and_then(|id| id.parse::<usize>().ok()) else {
            continue;
        };
        // user nice system idle iowait irq softirq steal [guest guest_nice]: guest time is inside user time.
        let values: Vec<u64> = fields.take(8).filter_map(|f| f.parse().ok()).collect();
        if values.len() == 8 {
            times.insert(id, (values.iter().sum(), values[7]));
        }
    }
    if times.is_empty() {
        return Err(format!("could not read {STAT}: no cpuN lines"));
    }
    Ok(CoreTimes(times))
}

/// Steal on a stack core below this share of its time passes.
pub const STEAL_WARN_FROM: f64 = 0.005;
/// Steal from this share fails.
pub const STEAL_FAIL_FROM: f64 = 0.05;

/// Steal time on the stack's cores between `start` (`None`: since boot) and `end`, over `window` (`since boot`,
/// `during the 5 s probe`): below 0.5% of their time passes, below 5% warns, more fails.
pub fn check_steal_time(
    start: Option<&Result<CoreTimes, String>>,
    end: &Result<CoreTimes, String>,
    ctx: &Context,
    window: &str,
) -> Item {
    let empty = Ok(CoreTimes::default());
    let start = start.unwrap_or(&empty);
    let (start, end) = match (start, end) {
        (Ok(start), Ok(end)) => (start, end),
        (Err(error), _) | (_, Err(error)) => return Item::warn(STEAL_TIME, error.clone(), UNREADABLE_FIX),
    };
    let (mut total, mut steal) = (0u64, 0u64);
    for core in &ctx.target.cores {
        let Some(&(t1, s1)) = end.0.get(core) else {
            return Item::warn(STEAL_TIME, format!("could not read /proc/stat: no cpu{core} line"), UNREADABLE_FIX);
        };
        let (t0, s0) = start.0.get(core).copied().unwrap_or((0, 0));
        total += t1.saturating_sub(t0);
        steal += s1.saturating_sub(s0);
    }
    if total == 0 {
        return Item::warn(
            STEAL_TIME,
            format!("no time accounted on core {} {window}", ctx.target.cores_text()),
            UNREADABLE_FIX,
        );
    }
    let share = steal as f64 / total as f64;
    let found =
        format!("{:.2}% of core {}'s time {window} ({steal} of {total} ticks)", 100.0 * share, ctx.target.cores_text());
    let fix = "give the VM dedicated host cores (no overcommit), or run on bare metal";
    if share >= STEAL_FAIL_FROM {
        Item::fail(STEAL_TIME, format!("{found}: the host ran something else on the vCPU"), fix)
    } else if share >= STEAL_WARN_FROM {
        Item::warn(STEAL_TIME, format!("{found}: the host ran something else on the vCPU"), fix)
    } else {
        Item::pass(STEAL_TIME, found)
    }
}

/// irqbalance: not running passes; running warns (it moves interrupts onto any core, the stack's included).
pub fn check_irqbalance(root: &Root, ctx: &Context) -> Item {
    let entries = match root.list("/proc") {
        Ok(entries) => entries,
        Err(error) => return Item::warn(IRQBALANCE, error, UNREADABLE_FIX),
    };
    let mut pids: Vec<u32> = entries
        .iter()
        .filter_map(|name| name.parse::<u32>().ok())
        .filter(|pid| root.read_trimmed(&format!("/proc/{pid}/comm")).is_ok_and(|comm| comm == "irqbalance"))
        .collect();
    pids.sort_unstable();
    match pids.first() {
        None => Item::pass(IRQBALANCE, "not running (no irqbalance in /proc/*/comm)"),
        Some(pid) => Item::warn(
            IRQBALANCE,
            format!("running (pid {pid}): it moves interrupts onto any core, the stack's included"),
            format!(
                "systemctl disable --now irqbalance, or keep it off the stack's cores: \
                 IRQBALANCE_BANNED_CPULIST={} in /etc/default/irqbalance",
                ctx.target.cores_text().replace(", ", ",")
            ),
        ),
    }
}

pub(crate) const THP: &str = "/sys/kernel/mm/transparent_hugepage/enabled";

/// Transparent huge pages: `always` warns; `madvise` or `never` passes.
pub fn check_transparent_hugepages(root: &Root) -> Item {
    let text = match root.read_trimmed(THP) {
        Ok(text) => text,
        Err(error) => return Item::warn(TRANSPARENT_HUGEPAGES, error, UNREADABLE_FIX),
    };
    let current = text.split_whitespace().find_map(|w| w.strip_prefix('[')?.strip_suffix(']')).unwrap_or(&text);
    match current {
        "madvise" | "never" => Item::pass(TRANSPARENT_HUGEPAGES, format!("{current} ({THP}: {text})")),
        "always" => Item::warn(
            TRANSPARENT_HUGEPAGES,
            format!(
                "always ({THP}: {text}): a page fault can stop to find and clear 2 MiB, and khugepaged compacts memory"
            ),
            format!("echo madvise > {THP} (at boot: transparent_hugepage=madvise on the kernel command line)"),
        ),
        other => {
            Item::warn(TRANSPARENT_HUGEPAGES, format!("`{other}` ({THP}: {text})"), format!("echo madvise > {THP}"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::Verdict;
    use crate::target::testing::{assert_cases, Check, FileCase};

    #[test]
    fn machine_checks_give_their_verdicts_on_fake_trees() {
        use Verdict::{Fail, Pass, Warn};
        let clocksource: Check = |root, _| check_clocksource(root);
        let steal: Check = |root, ctx| check_steal_time(None, &read_core_times(root), ctx, "since boot");
        let thp: Check = |root, _| check_transparent_hugepages(root);
        let stat = |steal1: u64| {
            format!(
                "cpu  10 0 10 100 0 0 0 0 0 0\ncpu0 0 0 0 1000 0 0 0 0 0 0\ncpu1 0 0 0 {} 0 0 0 {steal1} 0 0\n",
                1000 - steal1
            )
        };
        let (stat_0, stat_2, stat_10) = (stat(0), stat(20), stat(100));
        let (stat_0, stat_2, stat_10) = (stat_0.as_str(), stat_2.as_str(), stat_10.as_str());
        let current = format!("{CLOCKSOURCE_DIR}/current_clocksource");
        let current = current.as_str();
        let cases: Vec<FileCase> = vec![
            ("tsc", vec![(current, "tsc\n")], clocksource, Pass, "tsc"),
            ("kvm-clock", vec![(current, "kvm-clock\n")], clocksource, Warn, "kvm-clock"),
            ("hpet", vec![(current, "hpet\n")], clocksource, Warn, "hpet"),
            ("clocksource unreadable", vec![], clocksource, Warn, "could not read /sys/devices/system/clocksource"),
            ("no steal", vec![("/proc/stat", stat_0)], steal, Pass, "0.00% of core 1's time since boot"),
            ("2% steal", vec![("/proc/stat", stat_2)], steal, Warn, "2.00%"),
            ("10% steal", vec![("/proc/stat", stat_10)], steal, Fail, "10.00%"),
            (
                "no stack core in /proc/stat",
                vec![("/proc/stat", "cpu0 1 2 3 4 5 6 7 8 0 0\n")],
                steal,
                Warn,
                "no cpu1 line",
            ),
            ("steal unreadable", vec![], steal, Warn, "could not read /proc/stat"),
            (
                "irqbalance running",
                vec![("/proc/1/comm", "init\n"), ("/proc/523/comm", "irqbalance\n")],
                check_irqbalance,
                Warn,
                "pid 523",
            ),
            ("irqbalance not running", vec![("/proc/1/comm", "init\n")], check_irqbalance, Pass, "not running"),
            ("THP always", vec![(THP, "[always] madvise never\n")], thp, Warn, "always"),
            ("THP madvise", vec![(THP, "always [madvise] never\n")], thp, Pass, "madvise"),
            ("THP never", vec![(THP, "always madvise [never]\n")], thp, Pass, "never"),
            ("THP unreadable", vec![], thp, Warn, "could not read /sys/kernel/mm/transparent_hugepage/enabled"),
        ];
        assert_cases(cases);
    }
}
