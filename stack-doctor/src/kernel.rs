//! The kernel's preemption model and its RT throttling.

use std::io::Read;

use crate::item::{Item, PREEMPTION, RT_THROTTLING};
use crate::root::{unreadable, Root, UNREADABLE_FIX};

pub(crate) const KERNEL_VERSION: &str = "/proc/sys/kernel/version";
const KERNEL_REALTIME: &str = "/sys/kernel/realtime";
const DEBUGFS_PREEMPT: &str = "/sys/kernel/debug/sched/preempt";
pub(crate) const CMDLINE: &str = "/proc/cmdline";
const KMSG: &str = "/dev/kmsg";

const RT_KERNEL_FIX: &str = "a PREEMPT_RT kernel (Debian: apt install linux-image-rt-amd64, or -arm64)";
const PREEMPT_FULL_FIX: &str = "boot with preempt=full (GRUB_CMDLINE_LINUX in /etc/default/grub, then update-grub; \
     at once: echo full > /sys/kernel/debug/sched/preempt), or a PREEMPT_RT kernel \
     (Debian: apt install linux-image-rt-amd64)";

/// The kernel's preemption model: PREEMPT_RT passes; full (or lazy) preemption warns; none and voluntary fail.
pub fn check_preemption(root: &Root) -> Item {
    let version = root.read_trimmed(KERNEL_VERSION);
    let realtime = root.read_trimmed(KERNEL_REALTIME).ok().is_some_and(|v| v == "1");
    if realtime {
        return Item::pass(PREEMPTION, format!("PREEMPT_RT ({KERNEL_REALTIME} = 1)"));
    }
    let version = match version {
        Ok(version) => version,
        Err(error) => {
            return Item::warn(PREEMPTION, error, format!("{UNREADABLE_FIX}; uname -v names the preemption model"))
        }
    };
    let words: Vec<&str> = version.split_whitespace().collect();
    let has = |word: &str| words.contains(&word);
    let uname = format!("uname -v: {version}");
    if has("PREEMPT_RT") || words.windows(2).any(|w| w == ["PREEMPT", "RT"]) {
        return Item::pass(PREEMPTION, format!("PREEMPT_RT ({uname})"));
    }
    if has("PREEMPT_DYNAMIC") {
        return match dynamic_mode(root) {
            Ok((mode, source)) => judge_mode(&format!("PREEMPT_DYNAMIC, mode {mode} ({source})"), &mode),
            Err(tried) => Item::warn(
                PREEMPTION,
                format!("PREEMPT_DYNAMIC, current mode unknown ({tried})"),
                format!(
                    "read it: mount -t debugfs none /sys/kernel/debug && cat {DEBUGFS_PREEMPT}; \
                     for 1 kHz: preempt=full on the kernel command line, or a PREEMPT_RT kernel"
                ),
            ),
        };
    }
    if has("PREEMPT_LAZY") {
        return judge_mode(&format!("PREEMPT_LAZY ({uname})"), "lazy");
    }
    if has("PREEMPT") {
        return judge_mode(&format!("PREEMPT, full preemption ({uname})"), "full");
    }
    judge_mode(&format!("no kernel preemption, built none or voluntary ({uname})"), "none")
}

/// The verdict of a preemption mode.
fn judge_mode(found: &str, mode: &str) -> Item {
    match mode {
        "full" | "lazy" => Item::warn(
            PREEMPTION,
            format!("{found}: preemptible, but interrupts and spinlocks are not made preemptible as on PREEMPT_RT"),
            RT_KERNEL_FIX,
        ),
        "none" | "voluntary" => Item::fail(
            PREEMPTION,
            format!("{found}: a wake-up waits for the kernel code running on the core to give way"),
            PREEMPT_FULL_FIX,
        ),
        other => Item::warn(PREEMPTION, format!("{found}: unknown mode `{other}`"), PREEMPT_FULL_FIX),
    }
}

/// The current mode of a PREEMPT_DYNAMIC kernel and where it was read, or what was tried.
fn dynamic_mode(root: &Root) -> Result<(String, String), String> {
    let mut tried = Vec::new();
    // `none voluntary (full) lazy`: the current mode in parentheses.
    match root.read_trimmed(DEBUGFS_PREEMPT) {
        Ok(text) => {
            let current =
                text.split_whitespace().find_map(|w| w.strip_prefix('(')?.strip_suffix(')').map(str::to_owned));
            match current {
                Some(mode) => return Ok((mode, DEBUGFS_PREEMPT.into())),
                None => tried.push(format!("{DEBUGFS_PREEMPT} has no current mode: `{text}`")),
            }
        }
        Err(error) => tried.push(error),
    }
    match root.read_trimmed(CMDLINE) {
        Ok(cmdline) => match boot_parameter(&cmdline, "preempt") {
            Some(mode) => return Ok((mode.to_owned(), format!("preempt={mode} in {CMDLINE}"))),
            None => tried.push(format!("no preempt= in {CMDLINE}")),
        },
        Err(error) => tried.push(error),
    }
    match find_in_kernel_log(root, "Dynamic Preempt: ") {
        Ok(Some(line)) => {
            let mode = line.split_whitespace().next().unwrap_or("").to_owned();
            return Ok((mode.clone(), format!("the kernel log at boot: Dynamic Preempt: {mode}")));
        }
        Ok(None) => tried.push(format!("no `Dynamic Preempt:` in {KMSG}")),
        Err(error) => tried.push(error),
    }
    // The kernel's build configuration names its default mode.
    if let Ok(release) = root.read_trimmed("/proc/sys/kernel/osrelease") {
        let config = format!("/boot/config-{release}");
        if let Ok(text) = root.read(&config) {
            let modes = [
                ("CONFIG_PREEMPT_NONE=y", "none"),
                ("CONFIG_PREEMPT_VOLUNTARY=y", "voluntary"),
                ("CONFIG_PREEMPT=y", "full"),
                ("CONFIG_PREEMPT_LAZY=y", "lazy"),
            ];
            if let Some((_, mode)) = modes.iter().find(|(line, _)| text.lines().any(|l| l.trim() == *line)) {
                return Ok(((*mode).to_owned(), format!("the default of {config}; a boot parameter may change it")));
            }
        }
    }
    Err(tried.join("; "))
}

/// The value of `name=` on a kernel command line (the last one counts, as for the kernel).
pub(crate) fn boot_parameter<'a>(cmdline: &'a str, name: &str) -> Option<&'a str> {
    // Arguments after ` -- ` are the init process's.
    let kernel = cmdline.split(" -- ").next().unwrap_or(cmdline);
    kernel.split_whitespace().filter_map(|arg| arg.strip_prefix(name)?.strip_prefix('=')).next_back()
}

/// The rest of the first kernel log line that holds `needle` after it, read from /dev/kmsg (one record per read,
/// never blocking) or from a plain file standing for it.
fn find_in_kernel_log(root: &Root, needle: &str) -> Result<Option<String>, String> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(root.path(KMSG))
        .map_err(|e| unreadable(KMSG, &e))?;
    let mut buffer = vec![0u8; 16 * 1024];
    let mut pending = String::new();
    // Bounded: the log is a ring of at most a few MiB.
    for _ in 0..200_000 {
        match file.read(&mut buffer) {
            Ok(0) => break,
            Ok(n) => {
                pending.push_str(&String::from_utf8_lossy(&buffer[..n]));
                if let Some(at) = pending.find(needle) {
                    let rest = &pending[at + needle.len()..];
                    return Ok(Some(rest.lines().next().unwrap_or("").trim().to_owned()));
                }
                // Keep the last, possibly cut, line of a plain file.
                let keep = pending.rfind('\n').map_or(0, |at| at + 1);
                pending.drain(..keep);
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
            // A record overwritten while reading: go on with the next.
            Err(e) if e.raw_os_error() == Some(libc::EPIPE) => continue,
            Err(e) => return Err(unreadable(KMSG, &e)),
        }
    }
    Ok(None)
}

const RT_RUNTIME: &str = "/proc/sys/kernel/sched_rt_runtime_us";
const RT_PERIOD: &str = "/proc/sys/kernel/sched_rt_period_us";
/// Below this share of the period for SCHED_FIFO threads, throttling FAILs.
const RT_RUNTIME_FAIL_BELOW: f64 = 0.5;

/// RT throttling: -1 (never) passes; a runtime of half the period or more warns; less fails.
pub fn check_rt_throttling(root: &Root) -> Item {
    let runtime = match root.read_trimmed(RT_RUNTIME) {
        Ok(text) => match text.parse::<i64>() {
            Ok(v) => v,
            Err(_) => {
                return Item::warn(RT_THROTTLING, format!("{RT_RUNTIME} = `{text}`: not a number"), UNREADABLE_FIX)
            }
        },
        Err(error) => return Item::warn(RT_THROTTLING, error, UNREADABLE_FIX),
    };
    if runtime < 0 {
        return Item::pass(
            RT_THROTTLING,
            format!("sched_rt_runtime_us = {runtime}: SCHED_FIFO threads are never throttled"),
        );
    }
    let fix = "sysctl -w kernel.sched_rt_runtime_us=-1 (to keep it: kernel.sched_rt_runtime_us = -1 in \
               /etc/sysctl.d/90-realtime.conf); a runaway SCHED_FIFO thread can then hold its core";
    let period = root.read_trimmed(RT_PERIOD).ok().and_then(|t| t.parse::<i64>().ok()).filter(|&p| p > 0);
    let Some(period) = period else {
        return Item::warn(
            RT_THROTTLING,
            format!("sched_rt_runtime_us = {runtime}, sched_rt_period_us unknown (could not read {RT_PERIOD})"),
            fix,
        );
    };
    let share = runtime as f64 / period as f64;
    let found = format!(
        "sched_rt_runtime_us = {runtime} of sched_rt_period_us = {period} ({:.0}%): SCHED_FIFO threads that run \
         longer than that in a period are stopped until it ends",
        100.0 * share
    );
    if share < RT_RUNTIME_FAIL_BELOW {
        Item::fail(RT_THROTTLING, found, fix)
    } else {
        Item::warn(RT_THROTTLING, found, fix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::item::Verdict;
    use crate::target::testing::{assert_cases, Check, FileCase};

    const V_DYNAMIC: (&str, &str) = (KERNEL_VERSION, "#1 SMP PREEMPT_DYNAMIC Debian 6.12.1-1");

    #[test]
    fn preemption_and_throttling_give_their_verdicts_on_fake_trees() {
        use Verdict::{Fail, Pass, Warn};
        let preemption: Check = |root, _| check_preemption(root);
        let throttling: Check = |root, _| check_rt_throttling(root);
        let cases: Vec<FileCase> = vec![
            ("PREEMPT_RT", vec![(KERNEL_VERSION, "#1 SMP PREEMPT_RT Debian 6.12.1-1")], preemption, Pass, "PREEMPT_RT"),
            ("realtime flag", vec![(KERNEL_REALTIME, "1\n")], preemption, Pass, "/sys/kernel/realtime = 1"),
            (
                "debugfs full",
                vec![V_DYNAMIC, (DEBUGFS_PREEMPT, "none voluntary (full) lazy\n")],
                preemption,
                Warn,
                "mode full",
            ),
            (
                "debugfs voluntary",
                vec![V_DYNAMIC, (DEBUGFS_PREEMPT, "none (voluntary) full\n")],
                preemption,
                Fail,
                "mode voluntary",
            ),
            (
                "debugfs lazy",
                vec![V_DYNAMIC, (DEBUGFS_PREEMPT, "none voluntary full (lazy)\n")],
                preemption,
                Warn,
                "mode lazy",
            ),
            (
                "preempt=full",
                vec![V_DYNAMIC, (CMDLINE, "quiet preempt=full\n")],
                preemption,
                Warn,
                "preempt=full in /proc/cmdline",
            ),
            ("preempt=none", vec![V_DYNAMIC, (CMDLINE, "preempt=none\n")], preemption, Fail, "mode none"),
            (
                "kernel log",
                vec![
                    V_DYNAMIC,
                    (CMDLINE, "quiet\n"),
                    (KMSG, "6,1,0,-;Linux version 6.12\n6,2,0,-;Dynamic Preempt: voluntary\n"),
                ],
                preemption,
                Fail,
                "kernel log at boot: Dynamic Preempt: voluntary",
            ),
            (
                "kernel config",
                vec![
                    V_DYNAMIC,
                    ("/proc/sys/kernel/osrelease", "6.12.1\n"),
                    ("/boot/config-6.12.1", "CONFIG_PREEMPT=y\n"),
                ],
                preemption,
                Warn,
                "/boot/config-6.12.1",
            ),
            (
                "mode unknown",
                vec![V_DYNAMIC],
                preemption,
                Warn,
                "current mode unknown (could not read /sys/kernel/debug/sched/preempt",
            ),
            ("static PREEMPT", vec![(KERNEL_VERSION, "#1 SMP PREEMPT Tue")], preemption, Warn, "full preemption"),
            ("no preemption", vec![(KERNEL_VERSION, "#1 SMP Tue")], preemption, Fail, "no kernel preemption"),
            ("no version", vec![], preemption, Warn, "could not read /proc/sys/kernel/version"),
            (
                "throttling off",
                vec![(RT_RUNTIME, "-1\n"), (RT_PERIOD, "1000000\n")],
                throttling,
                Pass,
                "never throttled",
            ),
            ("throttling 95%", vec![(RT_RUNTIME, "950000\n"), (RT_PERIOD, "1000000\n")], throttling, Warn, "(95%)"),
            ("throttling 40%", vec![(RT_RUNTIME, "400000\n"), (RT_PERIOD, "1000000\n")], throttling, Fail, "(40%)"),
            ("throttling no period", vec![(RT_RUNTIME, "950000\n")], throttling, Warn, "sched_rt_period_us unknown"),
            ("throttling garbage", vec![(RT_RUNTIME, "lots\n")], throttling, Warn, "not a number"),
            ("throttling unreadable", vec![], throttling, Warn, "could not read /proc/sys/kernel/sched_rt_runtime_us"),
        ];
        assert_cases(cases);
    }

    #[test]
    fn boot_parameters_parse() {
        assert_eq!(boot_parameter("a preempt=none preempt=full -- preempt=none", "preempt"), Some("full"));
        assert_eq!(boot_parameter("nopreempt=1", "preempt"), None);
    }
}
