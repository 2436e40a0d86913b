//! What the stack asks of the machine (its cores, priorities and deadlines) and what the checks share.

use control_scenario::scenario::Scenario;
use serde::Serialize;
use stack_rt::{StackSettings, NS_PER_S};
use stack_supervisor::setup::StackSection;
use stack_telemetry::latency::{self, PercentileRank};

use crate::root::Root;
use crate::virt::{detect_virt, Virt};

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

    pub(crate) fn cores_text(&self) -> String {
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
pub(crate) fn list_text(cores: &[usize]) -> String {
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

#[cfg(test)]
pub(crate) mod testing {
    use super::{Context, StackTarget};
    use crate::item::{Item, Verdict};
    use crate::root::testing::Fake;
    use crate::root::Root;
    use stack_rt::StackSettings;

    /// The default `[stack]`: every process on core 1, priorities 80..=83, 1 ms.
    pub(crate) fn target() -> StackTarget {
        StackTarget::new(&StackSettings::default(), 1e-3)
    }

    pub(crate) type Check = fn(&Root, &Context) -> Item;
    /// (what, the files of the fake tree, the check, its verdict, a piece of its `found`).
    pub(crate) type FileCase<'a> = (&'a str, Vec<(&'a str, &'a str)>, Check, Verdict, &'a str);

    /// Runs each check on its fake tree: its verdict, a piece of its `found`, and a fix exactly when not PASS.
    pub(crate) fn assert_cases(cases: Vec<FileCase>) {
        for (what, files, check, verdict, needle) in cases {
            let fake = Fake::with(&files);
            let root = fake.root();
            let item = check(&root, &Context::read(&root, target()));
            assert_eq!(item.verdict, verdict, "{what}: {item:?}");
            assert!(item.found.contains(needle), "{what}: `{}` lacks `{needle}`", item.found);
            assert_eq!(item.fix.is_some(), verdict != Verdict::Pass, "{what}: a fix exactly when not PASS: {item:?}");
        }
    }
}
