//! `supervisor doctor`: whether this machine is ready for the stack's real-time cycle.
//!
//! Each item is one fact about the kernel, the limits, the cores or the machine, with a verdict (PASS, WARN or
//! FAIL), what was found, and a fix (a command or a setting) when it is not PASS. Every file is read through a
//! [`Root`] (`/` on the machine, a folder of fake /proc and /sys files in the tests); a source that cannot be
//! read gives WARN "could not read ...", never a failure. The stack's cores and priorities come from the
//! scenario's `[stack]` section ([`StackTarget`]).
//!
//! The quick checks read files, ask getrlimit and try SCHED_FIFO, mlockall and pinning on a short-lived thread
//! (and undo them). The probe ([`probe`]) then measures timer wake-up lateness on the stack's core at its
//! priority for a few seconds, as `supervisor bench` measures its floor ([`crate::bench`]), and the steal time
//! over it. `supervisor run` prints the quick checks' FAILs at start-up ([`print_startup_fails`]).
//!
//! The thresholds are in `docs/deploy.md`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Read;
use std::path::PathBuf;

use control_core::scenario::Scenario;
use serde::Serialize;
use stack_rt::{RtSetupError, StackSettings, StopSignal, NS_PER_S, NS_PER_US};
use stack_supervisor::setup::StackSection;
use stack_supervisor::stack::StackOptions;
use stack_telemetry::latency::{self, PercentileRank};

use crate::bench::floor::{measure_floor, FloorSpec};
use crate::interruptions::Interruptions;

// ------------------------------------------------------------------------------------------------------------
// Items and verdicts
// ------------------------------------------------------------------------------------------------------------

/// An item's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub enum Verdict {
    #[serde(rename = "PASS")]
    Pass,
    #[serde(rename = "WARN")]
    Warn,
    #[serde(rename = "FAIL")]
    Fail,
}

impl Verdict {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Pass => "PASS",
            Self::Warn => "WARN",
            Self::Fail => "FAIL",
        }
    }
}

/// One checked item.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Item {
    /// A stable name (`preemption`, `rt_throttling`, ...): [`ITEM_NAMES`].
    pub name: &'static str,
    pub verdict: Verdict,
    /// What was found, with its source.
    pub found: String,
    /// What to do about it; `None` for PASS.
    pub fix: Option<String>,
}

impl Item {
    fn pass(name: &'static str, found: impl Into<String>) -> Item {
        Item { name, verdict: Verdict::Pass, found: found.into(), fix: None }
    }

    fn warn(name: &'static str, found: impl Into<String>, fix: impl Into<String>) -> Item {
        Item { name, verdict: Verdict::Warn, found: found.into(), fix: Some(fix.into()) }
    }

    fn fail(name: &'static str, found: impl Into<String>, fix: impl Into<String>) -> Item {
        Item { name, verdict: Verdict::Fail, found: found.into(), fix: Some(fix.into()) }
    }
}

pub const PREEMPTION: &str = "preemption";
pub const RT_THROTTLING: &str = "rt_throttling";
pub const RLIMIT_RTPRIO: &str = "rlimit_rtprio";
pub const RLIMIT_MEMLOCK: &str = "rlimit_memlock";
pub const SCHED_FIFO: &str = "sched_fifo";
pub const MLOCKALL: &str = "mlockall";
pub const PINNING: &str = "pinning";
pub const CPU_GOVERNOR: &str = "cpu_governor";
pub const SMT: &str = "smt";
pub const ISOLATED_CORES: &str = "isolated_cores";
pub const CLOCKSOURCE: &str = "clocksource";
pub const VIRTUALISATION: &str = "virtualisation";
pub const STEAL_TIME: &str = "steal_time";
pub const IRQBALANCE: &str = "irqbalance";
pub const TRANSPARENT_HUGEPAGES: &str = "transparent_hugepages";
pub const TIMER_LATENCY: &str = "timer_latency";
pub const INTERRUPTIONS: &str = "interruptions";

/// Every item, in report order (`timer_latency` and `interruptions` only when the probe runs).
pub const ITEM_NAMES: [&str; 17] = [
    PREEMPTION,
    RT_THROTTLING,
    RLIMIT_RTPRIO,
    RLIMIT_MEMLOCK,
    SCHED_FIFO,
    MLOCKALL,
    PINNING,
    CPU_GOVERNOR,
    SMT,
    ISOLATED_CORES,
    CLOCKSOURCE,
    VIRTUALISATION,
    STEAL_TIME,
    IRQBALANCE,
    TRANSPARENT_HUGEPAGES,
    TIMER_LATENCY,
    INTERRUPTIONS,
];

// ------------------------------------------------------------------------------------------------------------
// Where the checks read
// ------------------------------------------------------------------------------------------------------------

/// Where the checks read /proc, /sys, /dev/kmsg and /boot, and which `systemd-detect-virt` they run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Root {
    /// `/` on the machine; a folder holding `proc/`, `sys/`, ... in the tests.
    pub dir: PathBuf,
    /// `systemd-detect-virt`, where it is installed (`None`: not asked).
    pub detect_virt: Option<PathBuf>,
}

impl Default for Root {
    fn default() -> Root {
        Root::system()
    }
}

impl Root {
    /// This machine: `/`, and `systemd-detect-virt` if it is on the PATH.
    pub fn system() -> Root {
        Root { dir: PathBuf::from("/"), detect_virt: find_on_path("systemd-detect-virt") }
    }

    /// A fake tree under `dir`, with no `systemd-detect-virt`.
    pub fn at(dir: impl Into<PathBuf>) -> Root {
        Root { dir: dir.into(), detect_virt: None }
    }

    /// `path` (absolute, as on the machine) under this root.
    pub fn path(&self, path: &str) -> PathBuf {
        self.dir.join(path.trim_start_matches('/'))
    }

    /// The file's text, or `could not read PATH: REASON`.
    fn read(&self, path: &str) -> Result<String, String> {
        std::fs::read_to_string(self.path(path)).map_err(|e| unreadable(path, &e))
    }

    /// The file's text, trimmed.
    fn read_trimmed(&self, path: &str) -> Result<String, String> {
        self.read(path).map(|text| text.trim().to_owned())
    }

    /// The names in a folder, or `could not read PATH: REASON`.
    fn list(&self, path: &str) -> Result<Vec<String>, String> {
        let entries = std::fs::read_dir(self.path(path)).map_err(|e| unreadable(path, &e))?;
        Ok(entries.filter_map(|entry| entry.ok()?.file_name().into_string().ok()).collect())
    }
}

/// `could not read /proc/x: No such file or directory`.
fn unreadable(path: &str, error: &std::io::Error) -> String {
    let text = error.to_string();
    let reason = text.split(" (os error").next().unwrap_or(&text);
    format!("could not read {path}: {reason}")
}

fn find_on_path(name: &str) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|dir| dir.join(name)).find(|candidate| {
        std::fs::metadata(candidate).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
    })
}

/// The fix of an item whose source could not be read.
const UNREADABLE_FIX: &str = "run on Linux with /proc and /sys mounted and readable by this user";

// ------------------------------------------------------------------------------------------------------------
// What the stack asks of the machine
// ------------------------------------------------------------------------------------------------------------

/// The stack's cores, priorities and deadlines, from the scenario's `[stack]` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StackTarget {
    /// The cores of the cycle (plant, observer, controller, the supervisor's gate), sorted, each once.
    pub cores: Vec<usize>,
    /// The plant's core: the clock's, where the probe runs.
    pub plant_core: usize,
    /// The gate's SCHED_FIFO priority (`stack.realtime_priority`), at which the probe runs as the bench's floor.
    pub realtime_priority: i32,
    /// The highest priority of the stack (the plant's).
    pub top_priority: i32,
    pub lock_memory: bool,
    pub zero_dma_latency: bool,
    pub keep_core_awake: bool,
    /// The control period (ns).
    pub period_ns: u64,
    /// `stack.gate_budget_us`: a wake-up later than this makes the cycle miss its deadline.
    pub gate_budget_us: u64,
    /// The budget of the plant's wake-up lateness at p99 (us), from the default latency budget.
    pub lateness_budget_p99_us: f64,
}

/// The bound on wake-up lateness when the default budget has none (us).
const FALLBACK_LATENESS_BUDGET_US: f64 = 250.0;

impl StackTarget {
    /// The target of a `[stack]` section at control period `dt_s`.
    pub fn new(stack: &StackSettings, dt_s: f64) -> StackTarget {
        let mut cores = vec![stack.cpu_plant, stack.cpu_observer, stack.cpu_controller, stack.cpu_supervisor];
        cores.sort_unstable();
        cores.dedup();
        StackTarget {
            cores,
            plant_core: stack.cpu_plant,
            realtime_priority: stack.realtime_priority,
            top_priority: stack.child_priorities()[0],
            lock_memory: stack.lock_memory,
            zero_dma_latency: stack.zero_dma_latency,
            keep_core_awake: stack.keep_core_awake,
            period_ns: (dt_s * NS_PER_S as f64).round().max(1.0) as u64,
            gate_budget_us: stack.gate_budget_us,
            lateness_budget_p99_us: lateness_budget_p99_us(),
        }
    }

    /// The scenario's target.
    pub fn of(scenario: &Scenario) -> StackTarget {
        StackTarget::new(&scenario.stack(), scenario.dt)
    }

    fn cores_text(&self) -> String {
        list_text(&self.cores)
    }
}

/// The p99 bound of the plant's tick lateness in the budget `supervisor run` and `supervisor bench` hold a run
/// to (the default budget), else its end-to-end p99 bound.
pub fn lateness_budget_p99_us() -> f64 {
    let budget = latency::Budget::default_budget();
    let p99 = |metric: &str| {
        budget.latency.iter().find(|b| b.metric == metric && b.percentile == PercentileRank::At(99.0)).map(|b| b.max_us)
    };
    p99(latency::PLANT_TICK_LATENESS).or_else(|| p99(latency::END_TO_END)).unwrap_or(FALLBACK_LATENESS_BUDGET_US)
}

/// `1`, `0, 1`, `none`.
fn list_text(cores: &[usize]) -> String {
    if cores.is_empty() {
        return "none".into();
    }
    cores.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")
}

/// What the checks share: the stack's target and what the machine is.
#[derive(Debug, Clone, PartialEq)]
pub struct Context {
    pub target: StackTarget,
    pub virt: Virt,
}

impl Context {
    /// The target, and the virtualisation read from `root`.
    pub fn read(root: &Root, target: StackTarget) -> Context {
        Context { virt: detect_virt(root), target }
    }
}

// ------------------------------------------------------------------------------------------------------------
// Kernel preemption
// ------------------------------------------------------------------------------------------------------------

const KERNEL_VERSION: &str = "/proc/sys/kernel/version";
const KERNEL_REALTIME: &str = "/sys/kernel/realtime";
const DEBUGFS_PREEMPT: &str = "/sys/kernel/debug/sched/preempt";
const CMDLINE: &str = "/proc/cmdline";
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
fn boot_parameter<'a>(cmdline: &'a str, name: &str) -> Option<&'a str> {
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

// ------------------------------------------------------------------------------------------------------------
// RT throttling
// ------------------------------------------------------------------------------------------------------------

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

// ------------------------------------------------------------------------------------------------------------
// Limits and capabilities
// ------------------------------------------------------------------------------------------------------------

/// A resource limit; `None` is unlimited.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limit {
    pub soft: Option<u64>,
    pub hard: Option<u64>,
}

/// The two limits the stack depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitKind {
    RtPrio,
    MemLock,
}

/// getrlimit of this process.
pub fn read_limit(kind: LimitKind) -> Result<Limit, String> {
    let mut rlim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    let (resource, name) = match kind {
        LimitKind::RtPrio => (libc::RLIMIT_RTPRIO, "RLIMIT_RTPRIO"),
        LimitKind::MemLock => (libc::RLIMIT_MEMLOCK, "RLIMIT_MEMLOCK"),
    };
    // SAFETY: `rlim` is a valid, writable rlimit.
    if unsafe { libc::getrlimit(resource, &mut rlim) } != 0 {
        return Err(format!("could not read {name}: getrlimit: {}", std::io::Error::last_os_error()));
    }
    // rlim_t is u64 on 64-bit Linux, u32 or u64 elsewhere.
    #[allow(clippy::unnecessary_cast)]
    let value = |v: libc::rlim_t| (v != libc::RLIM_INFINITY).then_some(v as u64);
    Ok(Limit { soft: value(rlim.rlim_cur), hard: value(rlim.rlim_max) })
}

/// CAP_IPC_LOCK: mlockall beyond RLIMIT_MEMLOCK.
pub const CAP_IPC_LOCK: u32 = 14;
/// CAP_SYS_NICE: SCHED_FIFO beyond RLIMIT_RTPRIO.
pub const CAP_SYS_NICE: u32 = 23;

/// This process's effective capabilities (`CapEff` of /proc/self/status).
pub fn read_capabilities(root: &Root) -> Result<u64, String> {
    const STATUS: &str = "/proc/self/status";
    let text = root.read(STATUS)?;
    let hex = text
        .lines()
        .find_map(|line| line.strip_prefix("CapEff:"))
        .ok_or_else(|| format!("could not read CapEff in {STATUS}"))?;
    u64::from_str_radix(hex.trim(), 16).map_err(|_| format!("could not read CapEff in {STATUS}: `{}`", hex.trim()))
}

fn has_capability(caps: &Result<u64, String>, cap: u32) -> Option<bool> {
    caps.as_ref().ok().map(|caps| caps & (1 << cap) != 0)
}

fn limit_text(value: Option<u64>, bytes: bool) -> String {
    match value {
        None => "unlimited".into(),
        Some(v) if bytes => bytes_text(v),
        Some(v) => v.to_string(),
    }
}

/// `8 MiB`, `1.5 GiB`, `64 KiB`, `512 B`.
fn bytes_text(v: u64) -> String {
    const UNITS: [(u64, &str); 3] = [(1 << 30, "GiB"), (1 << 20, "MiB"), (1 << 10, "KiB")];
    match UNITS.iter().find(|(size, _)| v >= *size) {
        Some((size, unit)) => {
            let text = format!("{:.1}", v as f64 / *size as f64);
            format!("{} {unit}", text.strip_suffix(".0").unwrap_or(&text))
        }
        None => format!("{v} B"),
    }
}

/// RLIMIT_RTPRIO: enough for the plant's priority, or CAP_SYS_NICE, passes; otherwise SCHED_FIFO is denied: FAIL.
pub fn check_rlimit_rtprio(limit: &Result<Limit, String>, caps: &Result<u64, String>, target: &StackTarget) -> Item {
    let limit = match limit {
        Ok(limit) => *limit,
        Err(error) => return Item::warn(RLIMIT_RTPRIO, error.clone(), UNREADABLE_FIX),
    };
    let needed = target.top_priority;
    let found = format!(
        "soft {}, hard {}; the stack needs {needed} (the plant's SCHED_FIFO priority)",
        limit_text(limit.soft, false),
        limit_text(limit.hard, false)
    );
    let enough = |v: Option<u64>| v.is_none_or(|v| v >= needed as u64);
    if has_capability(caps, CAP_SYS_NICE) == Some(true) {
        return Item::pass(RLIMIT_RTPRIO, format!("{found}; not needed: the process has CAP_SYS_NICE"));
    }
    if enough(limit.soft) {
        return Item::pass(RLIMIT_RTPRIO, found);
    }
    let caps_note = if caps.is_err() { "; capabilities unknown" } else { "; no CAP_SYS_NICE" };
    let fix = if enough(limit.hard) {
        format!("ulimit -r {needed} in the shell that starts the stack (the hard limit allows it)")
    } else {
        "add `USER - rtprio 99` to /etc/security/limits.d/99-realtime.conf and log in again \
         (systemd unit: LimitRTPRIO=99), or run as root"
            .to_owned()
    };
    Item::fail(RLIMIT_RTPRIO, format!("{found}{caps_note}: SCHED_FIFO {needed} is denied"), fix)
}

/// Below this RLIMIT_MEMLOCK (without CAP_IPC_LOCK) mlockall FAILs; at or above it, a finite limit WARNs.
pub const MEMLOCK_FAIL_BELOW: u64 = 1 << 30;

/// RLIMIT_MEMLOCK: unlimited, or CAP_IPC_LOCK, passes; a finite limit of 1 GiB or more warns (mlockall with
/// MCL_FUTURE fails once the process maps more); less fails.
pub fn check_rlimit_memlock(limit: &Result<Limit, String>, caps: &Result<u64, String>, target: &StackTarget) -> Item {
    let limit = match limit {
        Ok(limit) => *limit,
        Err(error) => return Item::warn(RLIMIT_MEMLOCK, error.clone(), UNREADABLE_FIX),
    };
    let found = format!("soft {}, hard {}", limit_text(limit.soft, true), limit_text(limit.hard, true));
    if !target.lock_memory {
        return Item::pass(RLIMIT_MEMLOCK, format!("{found}; not needed: stack.lock_memory = false"));
    }
    if has_capability(caps, CAP_IPC_LOCK) == Some(true) {
        return Item::pass(RLIMIT_MEMLOCK, format!("{found}; not needed: the process has CAP_IPC_LOCK"));
    }
    let Some(soft) = limit.soft else {
        return Item::pass(RLIMIT_MEMLOCK, found);
    };
    let fix = if limit.hard.is_none() {
        "ulimit -l unlimited in the shell that starts the stack (the hard limit allows it)".to_owned()
    } else {
        "add `USER - memlock unlimited` to /etc/security/limits.d/99-realtime.conf and log in again \
         (systemd unit: LimitMEMLOCK=infinity), or run as root"
            .to_owned()
    };
    let found = format!("{found}: mlockall(MCL_CURRENT|MCL_FUTURE) fails once a process maps more than that");
    if soft < MEMLOCK_FAIL_BELOW {
        Item::fail(RLIMIT_MEMLOCK, found, fix)
    } else {
        Item::warn(RLIMIT_MEMLOCK, found, fix)
    }
}

// ------------------------------------------------------------------------------------------------------------
// What the kernel grants: tried on a short-lived thread
// ------------------------------------------------------------------------------------------------------------

/// What a trial thread was granted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grants {
    /// SCHED_FIFO at the plant's priority.
    pub fifo: Result<i32, RtSetupError>,
    /// mlockall (`None`: not asked, `stack.lock_memory = false`).
    pub memory: Option<Result<(), RtSetupError>>,
    /// Pinning to each of the stack's cores.
    pub pins: Vec<(usize, Result<(), RtSetupError>)>,
    /// The cores this process may run on.
    pub usable_cores: Vec<usize>,
}

/// Tries SCHED_FIFO at the plant's priority, mlockall (when the stack locks its memory) and pinning to each of
/// the stack's cores on a new thread, and undoes them: back to SCHED_OTHER, munlockall; the thread then ends,
/// and its pinning with it.
pub fn try_grants(target: &StackTarget) -> Result<Grants, String> {
    let target = target.clone();
    std::thread::Builder::new()
        .name("doctor-rt".into())
        .spawn(move || {
            let fifo = stack_rt::set_fifo_priority(target.top_priority).map(|()| target.top_priority);
            if fifo.is_ok() {
                let _ = stack_rt::set_normal_scheduling();
            }
            let memory = target.lock_memory.then(|| {
                let locked = stack_rt::lock_memory();
                if locked.is_ok() {
                    // SAFETY: plain syscall; it undoes the mlockall above.
                    unsafe { libc::munlockall() };
                }
                locked
            });
            let pins = target.cores.iter().map(|&core| (core, stack_rt::pin_current_thread(core))).collect();
            Grants { fifo, memory, pins, usable_cores: stack_rt::available_cores() }
        })
        .map_err(|e| format!("could not start the trial thread: {e}"))?
        .join()
        .map_err(|_| "the trial thread panicked".to_owned())
}

const FIFO_FIX: &str = "run as root, or add `USER - rtprio 99` to /etc/security/limits.d/99-realtime.conf \
     (systemd unit: LimitRTPRIO=99); as root under a cgroup with RT group scheduling, give the cgroup RT time \
     (cpu.rt_runtime_us)";

/// SCHED_FIFO at the plant's priority granted: PASS; denied: FAIL.
pub fn check_sched_fifo(grants: &Result<Grants, String>, target: &StackTarget) -> Item {
    let grants = match grants {
        Ok(grants) => grants,
        Err(error) => return Item::warn(SCHED_FIFO, error.clone(), "run supervisor doctor again"),
    };
    let range = format!("the stack runs at {}..={}", target.realtime_priority, target.top_priority);
    match &grants.fifo {
        Ok(priority) => Item::pass(SCHED_FIFO, format!("SCHED_FIFO {priority} granted and undone ({range})")),
        Err(error) => Item::fail(SCHED_FIFO, format!("{error} ({range})"), FIFO_FIX),
    }
}

/// mlockall granted (or not asked for): PASS; denied: FAIL.
pub fn check_mlockall(grants: &Result<Grants, String>) -> Item {
    let grants = match grants {
        Ok(grants) => grants,
        Err(error) => return Item::warn(MLOCKALL, error.clone(), "run supervisor doctor again"),
    };
    match &grants.memory {
        None => Item::pass(MLOCKALL, "not asked for: stack.lock_memory = false"),
        Some(Ok(())) => Item::pass(MLOCKALL, "mlockall(MCL_CURRENT|MCL_FUTURE) granted and undone"),
        Some(Err(error)) => {
            let fix = match error {
                RtSetupError::MemoryLockDenied { errno } if *errno == libc::ENOMEM => {
                    "add `USER - memlock unlimited` to /etc/security/limits.d/99-realtime.conf \
                     (systemd unit: LimitMEMLOCK=infinity), or run as root"
                }
                _ => "run as root, or give the binaries CAP_IPC_LOCK (setcap cap_ipc_lock+ep)",
            };
            Item::fail(MLOCKALL, error.to_string(), fix)
        }
    }
}

/// Pinning to every stack core granted: PASS; any denied: FAIL.
pub fn check_pinning(grants: &Result<Grants, String>, target: &StackTarget) -> Item {
    let grants = match grants {
        Ok(grants) => grants,
        Err(error) => return Item::warn(PINNING, error.clone(), "run supervisor doctor again"),
    };
    let denied: Vec<String> = grants.pins.iter().filter_map(|(_, r)| r.err()).map(|e| e.to_string()).collect();
    if denied.is_empty() {
        return Item::pass(PINNING, format!("core {} granted", target.cores_text()));
    }
    Item::fail(
        PINNING,
        format!("{} (this process may use core {})", denied.join("; "), list_text(&grants.usable_cores)),
        format!(
            "set [stack] cpu_plant, cpu_observer, cpu_controller and cpu_supervisor to usable cores ({}), or \
             widen the process's CPU set (taskset, the cgroup's cpuset.cpus)",
            list_text(&grants.usable_cores)
        ),
    )
}

// ------------------------------------------------------------------------------------------------------------
// Cores: frequency, SMT, isolation
// ------------------------------------------------------------------------------------------------------------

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

// ------------------------------------------------------------------------------------------------------------
// Clock source, virtualisation, steal, irqbalance, huge pages
// ------------------------------------------------------------------------------------------------------------

const CLOCKSOURCE_DIR: &str = "/sys/devices/system/clocksource/clocksource0";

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

/// What the machine runs in.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Virt {
    /// The evidence of a hypervisor (`systemd-detect-virt --vm: kvm`, `cpuinfo flag hypervisor`, ...).
    pub vm: Vec<String>,
    /// The container, if any (`systemd-detect-virt --container`).
    pub container: Option<String>,
    /// Sources that could not be read.
    pub unreadable: Vec<String>,
    /// Whether any source could be read.
    pub read_any: bool,
}

impl Virt {
    pub fn is_vm(&self) -> bool {
        !self.vm.is_empty()
    }
}

/// Names in DMI's vendor or product that mean a virtual machine.
const VM_DMI_NAMES: &[&str] = &[
    "QEMU",
    "KVM",
    "VMware",
    "VirtualBox",
    "innotek",
    "Xen",
    "Virtual Machine",
    "Hyper-V",
    "Parallels",
    "BHYVE",
    "Bochs",
    "OpenStack",
    "Google Compute Engine",
];

/// Reads what the machine runs in: `systemd-detect-virt` (if the root has it), /sys/hypervisor, the cpuinfo
/// `hypervisor` flag and DMI.
pub fn detect_virt(root: &Root) -> Virt {
    let mut virt = Virt::default();
    if let Some(tool) = &root.detect_virt {
        let ask = |flag: &str| {
            let output = std::process::Command::new(tool).arg(flag).stdin(std::process::Stdio::null()).output().ok()?;
            Some(String::from_utf8_lossy(&output.stdout).trim().to_owned())
        };
        if let Some(vm) = ask("--vm") {
            virt.read_any = true;
            if !vm.is_empty() && vm != "none" {
                virt.vm.push(format!("systemd-detect-virt --vm: {vm}"));
            }
        }
        if let Some(container) = ask("--container") {
            virt.container = Some(container).filter(|c| !c.is_empty() && c != "none");
        }
    }
    if let Ok(kind) = root.read_trimmed("/sys/hypervisor/type") {
        virt.read_any = true;
        if !kind.is_empty() {
            virt.vm.push(format!("/sys/hypervisor/type: {kind}"));
        }
    }
    match root.read("/proc/cpuinfo") {
        Ok(text) => {
            virt.read_any = true;
            let flagged = text
                .lines()
                .filter(|l| l.starts_with("flags"))
                .any(|l| l.split(':').nth(1).is_some_and(|f| f.split_whitespace().any(|f| f == "hypervisor")));
            if flagged {
                virt.vm.push("cpuinfo flag hypervisor".into());
            }
        }
        Err(error) => virt.unreadable.push(error),
    }
    let dmi: Vec<String> = ["sys_vendor", "product_name"]
        .iter()
        .filter_map(|f| root.read_trimmed(&format!("/sys/class/dmi/id/{f}")).ok())
        .filter(|v| !v.is_empty())
        .collect();
    if !dmi.is_empty() {
        virt.read_any = true;
        let dmi = dmi.join(" ");
        if VM_DMI_NAMES.iter().any(|name| dmi.contains(name)) {
            virt.vm.push(format!("DMI: {dmi}"));
        }
    }
    virt
}

/// Virtualisation: none passes (a container alone too); a hypervisor warns.
pub fn check_virtualisation(virt: &Virt) -> Item {
    let container = virt.container.as_ref().map(|c| format!("; in a container ({c})")).unwrap_or_default();
    if virt.is_vm() {
        return Item::warn(
            VIRTUALISATION,
            format!(
                "a virtual machine ({}): the host can take the vCPU away at any moment{container}",
                virt.vm.join(", ")
            ),
            "bare metal for a deployment; otherwise dedicated host cores for the vCPUs (pinned, not \
             overcommitted), the vCPU threads at real-time priority on the host",
        );
    }
    if !virt.read_any {
        return Item::warn(VIRTUALISATION, virt.unreadable.join("; "), UNREADABLE_FIX);
    }
    let container = virt
        .container
        .as_ref()
        .map(|c| format!("; in a container ({c}), which puts no hypervisor in the way"))
        .unwrap_or_default();
    Item::pass(VIRTUALISATION, format!("no hypervisor found{container}"))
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

const THP: &str = "/sys/kernel/mm/transparent_hugepage/enabled";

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

// ------------------------------------------------------------------------------------------------------------
// The timer-latency probe
// ------------------------------------------------------------------------------------------------------------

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
pub(crate) fn percentile_us(sorted_ns: &[u64], p: f64) -> f64 {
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

// ------------------------------------------------------------------------------------------------------------
// The report
// ------------------------------------------------------------------------------------------------------------

/// How many items got each verdict.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    pub pass: usize,
    pub warn: usize,
    pub fail: usize,
}

/// Everything the doctor found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// What the stack asks of the machine.
    pub stack: StackTarget,
    pub items: Vec<Item>,
    /// `None` when the probe did not run.
    pub probe: Option<ProbeSummary>,
    /// The spinning probe's gaps and periodic sources; `None` when the probe did not run.
    pub interruptions: Option<Interruptions>,
    pub counts: Counts,
}

impl Report {
    pub fn new(stack: StackTarget, items: Vec<Item>, probe: Option<ProbeSummary>) -> Report {
        let mut counts = Counts::default();
        for item in &items {
            match item.verdict {
                Verdict::Pass => counts.pass += 1,
                Verdict::Warn => counts.warn += 1,
                Verdict::Fail => counts.fail += 1,
            }
        }
        Report { stack, items, probe, interruptions: None, counts }
    }

    pub fn has_fail(&self) -> bool {
        self.counts.fail > 0
    }

    /// `doctor: 9 PASS, 5 WARN, 2 FAIL`.
    pub fn counts_line(&self) -> String {
        format!("doctor: {} PASS, {} WARN, {} FAIL", self.counts.pass, self.counts.warn, self.counts.fail)
    }

    /// One JSON document.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("the report serialises")
    }

    /// The stack's target, the table (item, verdict, found, fix) and the counts line.
    pub fn to_text(&self) -> String {
        let s = &self.stack;
        let mut out = format!(
            "doctor: the stack's cores {} (the plant's {}), SCHED_FIFO {}..={}, period {} us\n",
            s.cores_text(),
            s.plant_core,
            s.realtime_priority,
            s.top_priority,
            s.period_ns / NS_PER_US
        );
        let name_width = self.items.iter().map(|i| i.name.len()).max().unwrap_or(4).max(4);
        let row = |out: &mut String, name: &str, verdict: &str, found: &[String], fix: &[String]| {
            for line in 0..found.len().max(fix.len()).max(1) {
                let (n, v) = if line == 0 { (name, verdict) } else { ("", "") };
                let f = found.get(line).map_or("", String::as_str);
                let x = fix.get(line).map_or("", String::as_str);
                let text = format!("{n:<name_width$}  {v:<7}  {f:<FOUND_WIDTH$}  {x}");
                out.push_str(text.trim_end());
                out.push('\n');
            }
        };
        row(&mut out, "item", "verdict", &["found".to_owned()], &["fix".to_owned()]);
        for item in &self.items {
            let fix = item.fix.as_deref().map(|f| wrap(f, FIX_WIDTH)).unwrap_or_default();
            row(&mut out, item.name, item.verdict.as_str(), &wrap(&item.found, FOUND_WIDTH), &fix);
        }
        if self.probe.is_none() && !self.items.iter().any(|i| i.name == TIMER_LATENCY) {
            out.push_str("no timer_latency item: the probe was given 0 s\n");
        }
        out.push_str(&self.counts_line());
        out.push('\n');
        out
    }
}

/// Width of the table's `found` column.
const FOUND_WIDTH: usize = 60;
/// Width of the table's `fix` column.
const FIX_WIDTH: usize = 56;

/// `text` in lines of at most `width` characters, broken between words (a longer word gets a line of its own).
fn wrap(text: &str, width: usize) -> Vec<String> {
    let mut lines = Vec::new();
    let mut line = String::new();
    for word in text.split_whitespace() {
        if !line.is_empty() && line.chars().count() + 1 + word.chars().count() > width {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(word);
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

/// The checks that need no probe, in report order, with `steal` (measured by the caller) in its place.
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

    /// A fake root in a temp folder, removed when dropped.
    struct Fake {
        dir: PathBuf,
    }

    impl Fake {
        fn new() -> Fake {
            static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
            let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let dir = std::env::temp_dir().join(format!("doctor-root-{}-{n}", std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).expect("temp root");
            Fake { dir }
        }

        fn with(files: &[(&str, &str)]) -> Fake {
            let fake = Fake::new();
            for (path, text) in files {
                let path = fake.root().path(path);
                std::fs::create_dir_all(path.parent().expect("a parent")).expect("folders");
                std::fs::write(&path, text).expect("a fake file");
            }
            fake
        }

        fn root(&self) -> Root {
            Root::at(&self.dir)
        }
    }

    impl Drop for Fake {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }

    /// The default `[stack]`: every process on core 1, priorities 80..=83, 1 ms.
    fn target() -> StackTarget {
        StackTarget::new(&StackSettings::default(), 1e-3)
    }

    const V_DYNAMIC: (&str, &str) = (KERNEL_VERSION, "#1 SMP PREEMPT_DYNAMIC Debian 6.12.1-1");
    const CPUINFO_VM: (&str, &str) = ("/proc/cpuinfo", "processor\t: 0\nflags\t\t: fpu tsc hypervisor lm\n");
    const CPUINFO_METAL: (&str, &str) = ("/proc/cpuinfo", "processor\t: 0\nflags\t\t: fpu tsc lm\n");

    type Check = fn(&Root, &Context) -> Item;
    /// (what, the files of the fake tree, the check, its verdict, a piece of its `found`).
    type FileCase<'a> = (&'a str, Vec<(&'a str, &'a str)>, Check, Verdict, &'a str);
    /// (the limit, the capabilities, the verdict, a piece of `found`).
    type LimitCase<'a> = (Result<Limit, String>, &'a Result<u64, String>, Verdict, &'a str);

    #[test]
    fn each_check_gives_its_verdict_on_fake_trees() {
        use Verdict::{Fail, Pass, Warn};
        let preemption: Check = |root, _| check_preemption(root);
        let throttling: Check = |root, _| check_rt_throttling(root);
        let clocksource: Check = |root, _| check_clocksource(root);
        let virt: Check = |_, ctx| check_virtualisation(&ctx.virt);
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
        // (what, files, check, verdict, a piece of `found`)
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
            ("tsc", vec![(current, "tsc\n")], clocksource, Pass, "tsc"),
            ("kvm-clock", vec![(current, "kvm-clock\n")], clocksource, Warn, "kvm-clock"),
            ("hpet", vec![(current, "hpet\n")], clocksource, Warn, "hpet"),
            ("clocksource unreadable", vec![], clocksource, Warn, "could not read /sys/devices/system/clocksource"),
            ("hypervisor flag", vec![CPUINFO_VM], virt, Warn, "cpuinfo flag hypervisor"),
            ("bare metal", vec![CPUINFO_METAL], virt, Pass, "no hypervisor found"),
            ("DMI", vec![CPUINFO_METAL, ("/sys/class/dmi/id/sys_vendor", "QEMU\n")], virt, Warn, "DMI: QEMU"),
            ("Xen", vec![CPUINFO_METAL, ("/sys/hypervisor/type", "xen\n")], virt, Warn, "/sys/hypervisor/type: xen"),
            ("virtualisation unreadable", vec![], virt, Warn, "could not read /proc/cpuinfo"),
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
        for (what, files, check, verdict, needle) in cases {
            let fake = Fake::with(&files);
            let root = fake.root();
            let item = check(&root, &Context::read(&root, target()));
            assert_eq!(item.verdict, verdict, "{what}: {item:?}");
            assert!(item.found.contains(needle), "{what}: `{}` lacks `{needle}`", item.found);
            assert_eq!(item.fix.is_some(), verdict != Pass, "{what}: a fix exactly when not PASS: {item:?}");
        }
    }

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
    fn limits_pass_when_enough_or_not_needed() {
        use Verdict::{Fail, Pass, Warn};
        let root_caps: Result<u64, String> = Ok(0x1ff_ffff_ffff);
        let no_caps: Result<u64, String> = Ok(0);
        let unknown: Result<u64, String> = Err("could not read /proc/self/status".into());
        let limit = |soft, hard| Ok(Limit { soft, hard });
        let t = target();
        let rtprio: [LimitCase; 6] = [
            (limit(Some(0), Some(0)), &root_caps, Pass, "CAP_SYS_NICE"),
            (limit(Some(99), Some(99)), &no_caps, Pass, "soft 99, hard 99"),
            (limit(None, None), &no_caps, Pass, "soft unlimited"),
            (limit(Some(0), Some(99)), &no_caps, Fail, "SCHED_FIFO 83 is denied"),
            (limit(Some(0), Some(0)), &unknown, Fail, "capabilities unknown"),
            (Err("could not read RLIMIT_RTPRIO: getrlimit: x".into()), &no_caps, Warn, "could not read RLIMIT_RTPRIO"),
        ];
        for (limit, caps, verdict, needle) in rtprio {
            let item = check_rlimit_rtprio(&limit, caps, &t);
            assert_eq!(item.verdict, verdict, "{limit:?} {caps:?}: {item:?}");
            assert!(item.found.contains(needle), "{item:?} lacks {needle:?}");
        }
        let item = check_rlimit_rtprio(&limit(Some(0), Some(99)), &no_caps, &t);
        assert!(item.fix.as_deref().is_some_and(|f| f.starts_with("ulimit -r 83")), "{item:?}");
        const MIB: u64 = 1 << 20;
        let memlock: [LimitCase; 5] = [
            (limit(Some(8 * MIB), Some(8 * MIB)), &root_caps, Pass, "CAP_IPC_LOCK"),
            (limit(None, None), &no_caps, Pass, "soft unlimited, hard unlimited"),
            (limit(Some(8 * MIB), Some(8 * MIB)), &no_caps, Fail, "soft 8 MiB"),
            (limit(Some(4096 * MIB), None), &no_caps, Warn, "soft 4 GiB, hard unlimited"),
            (Err("could not read RLIMIT_MEMLOCK: x".into()), &no_caps, Warn, "could not read"),
        ];
        for (limit, caps, verdict, needle) in memlock {
            let item = check_rlimit_memlock(&limit, caps, &t);
            assert_eq!(item.verdict, verdict, "{limit:?} {caps:?}: {item:?}");
            assert!(item.found.contains(needle), "{item:?} lacks {needle:?}");
        }
        let unlocked = StackTarget { lock_memory: false, ..t };
        assert_eq!(check_rlimit_memlock(&limit(Some(0), Some(0)), &no_caps, &unlocked).verdict, Pass);
        let fake = Fake::with(&[("/proc/self/status", "Name:\tx\nCapEff:\t0000000000800000\n")]);
        assert_eq!(read_capabilities(&fake.root()), Ok(1 << CAP_SYS_NICE));
    }

    #[test]
    fn granted_passes_and_denied_fails() {
        let t = target();
        let granted =
            Ok(Grants { fifo: Ok(83), memory: Some(Ok(())), pins: vec![(1, Ok(()))], usable_cores: vec![0, 1] });
        assert_eq!(check_sched_fifo(&granted, &t).verdict, Verdict::Pass);
        assert_eq!(check_mlockall(&granted).verdict, Verdict::Pass);
        assert_eq!(check_pinning(&granted, &t).verdict, Verdict::Pass);
        let denied = Ok(Grants {
            fifo: Err(RtSetupError::FifoDenied { priority: 83, errno: libc::EPERM }),
            memory: Some(Err(RtSetupError::MemoryLockDenied { errno: libc::ENOMEM })),
            pins: vec![(1, Err(RtSetupError::CoreNotAvailable { core: 1, n_cores: 1 }))],
            usable_cores: vec![0],
        });
        let cases = [
            (check_sched_fifo(&denied, &t), "SCHED_FIFO priority 83 denied", "rtprio"),
            (check_mlockall(&denied), "RLIMIT_MEMLOCK", "memlock unlimited"),
            (check_pinning(&denied, &t), "core 1 is not available", "usable cores (0)"),
        ];
        for (item, found, fix) in cases {
            assert_eq!(item.verdict, Verdict::Fail, "{item:?}");
            assert!(item.found.contains(found), "{item:?} lacks {found:?}");
            assert!(item.fix.as_deref().is_some_and(|f| f.contains(fix)), "{item:?} lacks {fix:?}");
        }
        let unasked = Ok(Grants { memory: None, ..granted.clone().unwrap() });
        assert!(check_mlockall(&unasked).found.contains("not asked for"));
        let failed: Result<Grants, String> = Err("could not start the trial thread: x".into());
        assert_eq!(check_sched_fifo(&failed, &t).verdict, Verdict::Warn);
    }

    #[test]
    fn the_trial_leaves_the_caller_as_it_was() {
        let core = *stack_rt::available_cores().first().expect("a usable core");
        let t = StackTarget { cores: vec![core], plant_core: core, lock_memory: false, ..target() };
        let grants = try_grants(&t).expect("the trial thread runs");
        assert_eq!(grants.pins.len(), 1);
        // SAFETY: plain syscall on the calling thread.
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, libc::SCHED_OTHER);
    }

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
    fn cpu_lists_and_boot_parameters_parse() {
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
        assert_eq!(boot_parameter("a preempt=none preempt=full -- preempt=none", "preempt"), Some("full"));
        assert_eq!(boot_parameter("nopreempt=1", "preempt"), None);
        assert_eq!(isolcpus_parameter("isolcpus=managed_irq,domain,2-3"), Some(Ok(vec![2, 3])));
        assert_eq!(isolcpus_parameter("isolcpus=1,3"), Some(Ok(vec![1, 3])));
    }

    #[test]
    fn the_report_counts_and_prints_a_table_and_json() {
        let items = vec![
            Item::pass(CLOCKSOURCE, "tsc"),
            Item::warn(SMT, "on", "nosmt"),
            Item::fail(PREEMPTION, "none ".repeat(30), "preempt=full"),
        ];
        let report = Report::new(target(), items, None);
        assert_eq!(report.counts, Counts { pass: 1, warn: 1, fail: 1 });
        assert!(report.has_fail());
        let text = report.to_text();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.last(), Some(&"doctor: 1 PASS, 1 WARN, 1 FAIL"));
        assert!(lines[1].starts_with("item ") && lines[1].contains("verdict") && lines[1].ends_with("fix"), "{text}");
        // Columns line up: every row's verdict starts where the header's does.
        let column = lines[1].find("verdict").expect("the verdict column");
        for verdict in ["PASS", "WARN", "FAIL"] {
            let row = lines.iter().find(|l| l[column..].starts_with(verdict)).expect("a row");
            assert!(row.len() <= column + 9 + FOUND_WIDTH + 2 + FIX_WIDTH, "{row}");
        }
        // The long `found` wraps into the column.
        assert!(lines.iter().filter(|l| l.len() > column && l[..column].trim().is_empty()).count() >= 1, "{text}");
        let json: serde_json::Value = serde_json::from_str(&report.to_json()).expect("JSON");
        assert_eq!(json["counts"]["fail"], 1);
        assert_eq!(json["items"][2]["verdict"], "FAIL");
        assert!(json["items"][0]["fix"].is_null());
        assert!(json["probe"].is_null());
        assert_eq!(json["stack"]["cores"], serde_json::json!([1]));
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

    #[test]
    fn sizes_read_plainly() {
        let cases =
            [(8 << 20, "8 MiB"), (4 << 30, "4 GiB"), (3 << 29, "1.5 GiB"), (64 << 10, "64 KiB"), (512, "512 B")];
        for (bytes, text) in cases {
            assert_eq!(bytes_text(bytes), text);
        }
    }

    #[test]
    fn wrapping_breaks_between_words() {
        assert_eq!(wrap("aa bb cc", 5), ["aa bb", "cc"]);
        assert_eq!(wrap("a verylongword b", 4), ["a", "verylongword", "b"]);
        assert!(wrap("", 5).is_empty());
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
