//! An item of the doctor's report: its verdict, what was found and its fix, and the items' names.

use serde::Serialize;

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
    pub(crate) fn pass(name: &'static str, found: impl Into<String>) -> Item {
        Item { name, verdict: Verdict::Pass, found: found.into(), fix: None }
    }

    pub(crate) fn warn(name: &'static str, found: impl Into<String>, fix: impl Into<String>) -> Item {
        Item { name, verdict: Verdict::Warn, found: found.into(), fix: Some(fix.into()) }
    }

    pub(crate) fn fail(name: &'static str, found: impl Into<String>, fix: impl Into<String>) -> Item {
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
