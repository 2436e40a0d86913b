//! The stack's cores: their frequency governor, SMT siblings and isolation from the scheduler.

use std::collections::BTreeMap;

use crate::item::{Item, CPU_GOVERNOR, ISOLATED_CORES, SMT};
use crate::kernel::{boot_parameter, CMDLINE};
use crate::root::{Root, UNREADABLE_FIX};
use crate::target::{list_text, Context};

const CPU_DIR: &str = "/sys/devices/system/cpu";

/// The ids of `cpuN` folders under /sys/devices/system/cpu, sorted.
fn cpu_ids(root: &Root) -> Result<Vec<usize>, String> {
    let mut ids: Vec<usize> =
        root.list(CPU_DIR)?.iter().filter_map(|name| name.strip_prefix("cpu")?.parse().ok()).collect();
    ids.sort_unstable();
    Ok(ids)
}

const GOVERNOR_FIX: &str = "cpupower frequency-set -g performance (or: echo performance | tee \
     /sys/devices/system/cpu/cpu*/cpufreq/scaling_governor)";

/// The frequency governor of each core: `performance` on every stack core passes, anything else warns. Without
/// a cpufreq interface: PASS in a VM (the host sets the frequency), WARN on bare metal.
pub fn check_cpu_governor(root: &Root, ctx: &Context) -> Item {
    let ids = match cpu_ids(root) {
        Ok(ids) => ids,
        Err(error) => return Item::warn(CPU_GOVERNOR, error, UNREADABLE_FIX),
    };
    let governors: BTreeMap<usize, Result<String, String>> =
        ids.iter().map(|&id| (id, root.read_trimmed(&format!("{CPU_DIR}/cpu{id}/cpufreq/scaling_governor")))).collect();
    if governors.values().all(Result::is_err) {
        return if ctx.virt.is_vm() {
            Item::pass(CPU_GOVERNOR, "no cpufreq interface: a VM, whose host sets the frequency")
        } else {
            Item::warn(
                CPU_GOVERNOR,
                format!("no cpufreq interface ({CPU_DIR}/cpu*/cpufreq): the frequency policy is not visible"),
                "set the firmware's power profile to performance, or load the cpufreq driver (intel_pstate, \
                 amd-pstate, acpi-cpufreq) and set the performance governor",
            )
        };
    }
    let found = governors
        .iter()
        .map(|(id, g)| format!("cpu{id} {}", g.as_deref().unwrap_or("unreadable")))
        .collect::<Vec<_>>()
        .join(", ");
    let mut slow = Vec::new();
    let mut missing = Vec::new();
    for core in &ctx.target.cores {
        match governors.get(core) {
            Some(Ok(g)) if g == "performance" => {}
            Some(Ok(g)) => slow.push(format!("cpu{core} {g}")),
            Some(Err(error)) => missing.push(error.clone()),
            None => missing.push(format!("could not read {CPU_DIR}/cpu{core}: no such core")),
        }
    }
    if !missing.is_empty() {
        return Item::warn(CPU_GOVERNOR, format!("{found}; {}", missing.join("; ")), GOVERNOR_FIX);
    }
    if slow.is_empty() {
        Item::pass(CPU_GOVERNOR, found)
    } else {
        Item::warn(
            CPU_GOVERNOR,
            format!("{found}: the stack's {} can lower its clock between cycles", slow.join(", ")),
            GOVERNOR_FIX,
        )
    }
}

/// SMT: off (or not supported) passes; on warns (a sibling thread shares the stack core's pipeline).
pub fn check_smt(root: &Root, ctx: &Context) -> Item {
    let guest =
        if ctx.virt.is_vm() { ", as this guest sees its vCPUs (the host's siblings are not visible)" } else { "" };
    let control = root.read_trimmed(&format!("{CPU_DIR}/smt/control")).ok();
    match root.read_trimmed(&format!("{CPU_DIR}/smt/active")) {
        Ok(active) if active == "0" => {
            let control = control.map(|c| format!(" (control: {c})")).unwrap_or_default();
            Item::pass(SMT, format!("off{control}{guest}"))
        }
        Ok(active) if active == "1" => {
            let siblings: Vec<String> = ctx
                .target
                .cores
                .iter()
                .filter_map(|core| {
                    let list = root.read_trimmed(&format!("{CPU_DIR}/cpu{core}/topology/thread_siblings_list")).ok()?;
                    Some(format!("core {core} shares its physical core with {list}"))
                })
                .collect();
            let detail = if siblings.is_empty() { String::new() } else { format!(": {}", siblings.join(", ")) };
            Item::warn(
                SMT,
                format!("on{detail}{guest}; a sibling's work slows the stack's core"),
                "nosmt on the kernel command line, or at once: echo off > /sys/devices/system/cpu/smt/control; \
                 or keep the stack cores' siblings idle (isolcpus on them too)",
            )
        }
        Ok(other) => Item::warn(SMT, format!("{CPU_DIR}/smt/active = `{other}`"), UNREADABLE_FIX),
        Err(error) => match control.as_deref() {
            Some(c @ ("notsupported" | "notimplemented" | "forceoff" | "off")) => {
                Item::pass(SMT, format!("off (control: {c}){guest}"))
            }
            _ => Item::warn(SMT, error, UNREADABLE_FIX),
        },
    }
}

/// A kernel CPU list (`0-3,8,10-11`; empty: none).
pub fn parse_cpu_list(text: &str) -> Result<Vec<usize>, String> {
    let mut cores = Vec::new();
    for part in text.trim().split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || format!("`{text}` is not a CPU list");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                if a > b || b - a > 65_536 {
                    return Err(bad());
                }
                cores.extend(a..=b);
            }
            None => cores.push(part.parse().map_err(|_| bad())?),
        }
    }
    cores.sort_unstable();
    cores.dedup();
    Ok(cores)
}

/// The cores of `isolcpus=` on the kernel command line, past its flags (`isolcpus=nohz,domain,1-3`).
fn isolcpus_parameter(cmdline: &str) -> Option<Result<Vec<usize>, String>> {
    let value = boot_parameter(cmdline, "isolcpus")?;
    let list: Vec<&str> =
        value.split(',').skip_while(|part| part.chars().next().is_some_and(|c| c.is_ascii_alphabetic())).collect();
    Some(parse_cpu_list(&list.join(",")))
}

/// Isolated cores: every stack core isolated passes; none isolated warns; cores isolated but not the stack's fails
/// (the settings and the machine disagree).
pub fn check_isolated_cores(root: &Root, ctx: &Context) -> Item {
    let cmdline = root.read_trimmed(CMDLINE).ok();
    let isolated = match root.read_trimmed(&format!("{CPU_DIR}/isolated")) {
        Ok(text) => parse_cpu_list(&text).map(|c| (c, format!("{CPU_DIR}/isolated"))),
        Err(error) => match cmdline.as_deref().and_then(isolcpus_parameter) {
            Some(list) => list.map(|c| (c, format!("isolcpus= in {CMDLINE}"))),
            None if cmdline.is_some() => Ok((Vec::new(), format!("no isolcpus= in {CMDLINE}"))),
            None => Err(error),
        },
    };
    let (isolated, source) = match isolated {
        Ok(found) => found,
        Err(error) => return Item::warn(ISOLATED_CORES, error, UNREADABLE_FIX),
    };
    let nohz = match root.read_trimmed(&format!("{CPU_DIR}/nohz_full")) {
        Ok(text) => parse_cpu_list(&text).ok(),
        Err(_) => cmdline.as_deref().and_then(|c| boot_parameter(c, "nohz_full")).and_then(|v| parse_cpu_list(v).ok()),
    };
    let cores = &ctx.target.cores;
    let found = format!(
        "isolated: {} ({source}); nohz_full: {}; the stack's cores: {}",
        list_text(&isolated),
        nohz.as_deref().map_or("none".into(), list_text),
        ctx.target.cores_text()
    );
    let list = ctx.target.cores_text().replace(", ", ",");
    if cores.iter().all(|c| isolated.contains(c)) {
        return Item::pass(ISOLATED_CORES, found);
    }
    if isolated.is_empty() {
        return Item::warn(
            ISOLATED_CORES,
            format!("{found}; nothing keeps the rest of the system off them"),
            format!("isolcpus={list} nohz_full={list} rcu_nocbs={list} on the kernel command line"),
        );
    }
    let isolated_list = list_text(&isolated).replace(", ", ",");
    Item::fail(
        ISOLATED_CORES,
        format!("{found}; cores are isolated, but not all of the stack's"),
        format!(
            "set [stack] cpu_plant, cpu_observer, cpu_controller and cpu_supervisor to isolated cores \
             ({isolated_list}), or isolate {list} (isolcpus={list} nohz_full={list} on the kernel command line)"
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::Verdict;
    use crate::kernel::CMDLINE;
    use crate::target::testing::{assert_cases, FileCase};
    use crate::virt::testing::{CPUINFO_METAL, CPUINFO_VM};

    #[test]
    fn core_checks_give_their_verdicts_on_fake_trees() {
        use Verdict::{Fail, Pass, Warn};
        let cases: Vec<FileCase> = vec![
            (
                "governor performance",
                vec![
                    ("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor", "performance\n"),
                    ("/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor", "performance\n"),
                ],
                check_cpu_governor,
                Pass,
                "cpu0 performance, cpu1 performance",
            ),
            (
                "governor powersave",
                vec![
                    ("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor", "performance\n"),
                    ("/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor", "powersave\n"),
                ],
                check_cpu_governor,
                Warn,
                "the stack's cpu1 powersave",
            ),
            (
                "governor powersave off the stack",
                vec![
                    ("/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor", "powersave\n"),
                    ("/sys/devices/system/cpu/cpu1/cpufreq/scaling_governor", "performance\n"),
                ],
                check_cpu_governor,
                Pass,
                "cpu0 powersave",
            ),
            (
                "no cpufreq in a VM",
                vec![
                    ("/sys/devices/system/cpu/cpu0/online", "1\n"),
                    ("/sys/devices/system/cpu/cpu1/online", "1\n"),
                    CPUINFO_VM,
                ],
                check_cpu_governor,
                Pass,
                "a VM",
            ),
            (
                "no cpufreq on bare metal",
                vec![("/sys/devices/system/cpu/cpu1/online", "1\n"), CPUINFO_METAL],
                check_cpu_governor,
                Warn,
                "no cpufreq interface",
            ),
            ("no cpu folder", vec![], check_cpu_governor, Warn, "could not read /sys/devices/system/cpu"),
            ("SMT off", vec![("/sys/devices/system/cpu/smt/active", "0\n")], check_smt, Pass, "off"),
            (
                "SMT on",
                vec![
                    ("/sys/devices/system/cpu/smt/active", "1\n"),
                    ("/sys/devices/system/cpu/cpu1/topology/thread_siblings_list", "1,3\n"),
                ],
                check_smt,
                Warn,
                "core 1 shares its physical core with 1,3",
            ),
            (
                "SMT not supported",
                vec![("/sys/devices/system/cpu/smt/control", "notsupported\n")],
                check_smt,
                Pass,
                "notsupported",
            ),
            ("SMT unreadable", vec![], check_smt, Warn, "could not read /sys/devices/system/cpu/smt/active"),
            (
                "isolated matching",
                vec![("/sys/devices/system/cpu/isolated", "1\n"), ("/sys/devices/system/cpu/nohz_full", "1\n")],
                check_isolated_cores,
                Pass,
                "isolated: 1 (/sys/devices/system/cpu/isolated); nohz_full: 1",
            ),
            (
                "none isolated",
                vec![("/sys/devices/system/cpu/isolated", "\n")],
                check_isolated_cores,
                Warn,
                "isolated: none",
            ),
            (
                "isolated elsewhere",
                vec![("/sys/devices/system/cpu/isolated", "2-3\n")],
                check_isolated_cores,
                Fail,
                "isolated: 2, 3",
            ),
            (
                "isolcpus on the command line",
                vec![(CMDLINE, "quiet isolcpus=nohz,domain,1 nohz_full=1\n")],
                check_isolated_cores,
                Pass,
                "isolated: 1 (isolcpus= in /proc/cmdline); nohz_full: 1",
            ),
            (
                "isolation unreadable",
                vec![],
                check_isolated_cores,
                Warn,
                "could not read /sys/devices/system/cpu/isolated",
            ),
        ];
        assert_cases(cases);
    }

    #[test]
    fn cpu_lists_and_isolcpus_parse() {
        let lists: [(&str, Result<Vec<usize>, ()>); 6] = [
            ("", Ok(vec![])),
            ("1", Ok(vec![1])),
            ("0-2,5", Ok(vec![0, 1, 2, 5])),
            (" 3,1-2 \n", Ok(vec![1, 2, 3])),
            ("2-1", Err(())),
            ("a", Err(())),
        ];
        for (text, expected) in lists {
            assert_eq!(parse_cpu_list(text).map_err(|_| ()), expected, "{text:?}");
        }
        assert_eq!(isolcpus_parameter("isolcpus=managed_irq,domain,2-3"), Some(Ok(vec![2, 3])));
        assert_eq!(isolcpus_parameter("isolcpus=1,3"), Some(Ok(vec![1, 3])));
    }
}
