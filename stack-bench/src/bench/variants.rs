//! `supervisor bench --variants`: the stack and the floor under scheduling variants. SCHED_FIFO (with mlockall,
//! the stack's `realtime_setup`) against SCHED_OTHER; pinned against unpinned; and, pinned, all four processes
//! on one core against two cores (plant and supervisor on the stack's core, observer and controller on another).
//! One row per variant; the figures decide the recommended configuration, the bench only reports them.

use std::path::Path;

use control_scenario::scenario::Scenario;
use hdrhistogram::Histogram;
use serde::Serialize;
use stack_rt::StackSettings;
use stack_rt::{StopSignal, NS_PER_MS};
use stack_supervisor::setup::StackSection;

use super::machine::Contention;
use super::{BenchError, IntervalLog, Meter};
use stack_doctor::floor::{self, FloorSpec};
use stack_telemetry::latency::{self, HistogramSource, Percentiles};

/// Where the four processes run in a pinned variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoreLayout {
    /// All four on this core.
    OneCore(usize),
    /// Plant and supervisor on the first core, observer and controller on the second.
    TwoCores { plant_supervisor: usize, observer_controller: usize },
}

impl CoreLayout {
    /// The scenario with this layout in its [stack] section.
    pub fn apply(self, scenario: &Scenario) -> Result<Scenario, BenchError> {
        let mut scenario = scenario.clone();
        let mut s = scenario.stack();
        match self {
            CoreLayout::OneCore(core) => {
                (s.cpu_plant, s.cpu_observer, s.cpu_controller, s.cpu_supervisor) = (core, core, core, core);
            }
            CoreLayout::TwoCores { plant_supervisor, observer_controller } => {
                (s.cpu_plant, s.cpu_supervisor) = (plant_supervisor, plant_supervisor);
                (s.cpu_observer, s.cpu_controller) = (observer_controller, observer_controller);
            }
        }
        scenario.set_stack(&s);
        Ok(scenario)
    }

    pub fn describe(self) -> String {
        match self {
            CoreLayout::OneCore(core) => format!("all on core {core}"),
            CoreLayout::TwoCores { plant_supervisor, observer_controller } => format!(
                "plant+supervisor on core {plant_supervisor}, observer+controller on core {observer_controller}"
            ),
        }
    }
}

/// One configuration of the stack.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StackVariant {
    pub name: String,
    /// Folder name under `variants/`.
    pub slug: String,
    /// SCHED_FIFO and mlockall (`realtime_setup`), or SCHED_OTHER.
    pub fifo: bool,
    /// `None`: unpinned.
    pub layout: Option<CoreLayout>,
    /// `stack.keep_core_awake` for this variant (only a pinned stack keeps its cores).
    pub keep_awake: bool,
}

/// One configuration of the floor thread.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FloorVariant {
    pub name: String,
    pub tag: String,
    pub fifo: bool,
    pub pinned: bool,
    /// See [`FloorSpec::pre_wake_ns`].
    pub pre_wake_ns: Option<u64>,
    /// See [`FloorSpec::keep_awake`].
    pub keep_awake: bool,
}

/// How a pinned variant treats its core between wake-ups, for its name.
fn idle_name(keep_awake: bool) -> &'static str {
    if keep_awake {
        "core kept awake"
    } else {
        "core left idle"
    }
}

fn sched_name(fifo: bool) -> &'static str {
    if fifo {
        "FIFO"
    } else {
        "OTHER"
    }
}

/// The stack's variants on this machine: FIFO and OTHER, each pinned on one core, pinned on two cores (when a
/// second core is usable) and unpinned. The notes say what could not be run.
pub fn stack_variants(stack: &StackSettings, usable_cores: &[usize]) -> (Vec<StackVariant>, Vec<String>) {
    let home = stack.cpu_plant;
    let other = usable_cores.iter().copied().find(|&c| c != home);
    let mut notes = Vec::new();
    if other.is_none() {
        notes.push(format!("only core {home} is usable: the two-core variants are left out"));
    }
    let keep = stack.keep_core_awake;
    let mut variants = Vec::new();
    for fifo in [true, false] {
        let sched = sched_name(fifo);
        let lower = sched.to_lowercase();
        variants.push(StackVariant {
            name: format!("{sched}, pinned, 1 core"),
            slug: format!("{lower}-pinned-1core"),
            fifo,
            layout: Some(CoreLayout::OneCore(home)),
            keep_awake: keep,
        });
        if fifo {
            // The configuration's one difference that matters most on this VM, measured both ways.
            variants.push(StackVariant {
                name: format!("{sched}, pinned, 1 core, {}", idle_name(!keep)),
                slug: format!("{lower}-pinned-1core-{}", if keep { "idle" } else { "awake" }),
                fifo,
                layout: Some(CoreLayout::OneCore(home)),
                keep_awake: !keep,
            });
        }
        if let Some(other) = other {
            variants.push(StackVariant {
                name: format!("{sched}, pinned, 2 cores"),
                slug: format!("{lower}-pinned-2cores"),
                fifo,
                layout: Some(CoreLayout::TwoCores { plant_supervisor: home, observer_controller: other }),
                keep_awake: keep,
            });
        }
        variants.push(StackVariant {
            name: format!("{sched}, unpinned"),
            slug: format!("{lower}-unpinned"),
            fifo,
            layout: None,
            keep_awake: false,
        });
    }
    (variants, notes)
}

/// The floor's variants: FIFO and OTHER, pinned to the stack's core (kept awake as `keep_awake` says) and
/// unpinned; FIFO pinned with its core treated the other way; and FIFO pinned, sleeping to `pre_wake_ns` before
/// each tick and spinning to it, as the plant does (`stack.plant_pre_wake_us`; left out at 0).
pub fn floor_variants(pre_wake_ns: u64, keep_awake: bool) -> Vec<FloorVariant> {
    let mut out = Vec::new();
    for fifo in [true, false] {
        for pinned in [true, false] {
            let sched = sched_name(fifo);
            let placement = if pinned { "pinned" } else { "unpinned" };
            out.push(FloorVariant {
                name: format!("{sched}, {placement}"),
                tag: format!("floor_{}_{placement}", sched.to_lowercase()),
                fifo,
                pinned,
                pre_wake_ns: None,
                keep_awake: keep_awake && pinned,
            });
        }
    }
    out.insert(
        1,
        FloorVariant {
            name: format!("FIFO, pinned, {}", idle_name(!keep_awake)),
            tag: format!("floor_fifo_pinned_{}", if keep_awake { "idle" } else { "awake" }),
            fifo: true,
            pinned: true,
            pre_wake_ns: None,
            keep_awake: !keep_awake,
        },
    );
    if pre_wake_ns > 0 {
        out.insert(
            1,
            FloorVariant {
                name: format!("FIFO, pinned, pre-wake spin {} us", pre_wake_ns / stack_rt::NS_PER_US),
                tag: "floor_fifo_pinned_prewoken".into(),
                fifo: true,
                pinned: true,
                pre_wake_ns: Some(pre_wake_ns),
                keep_awake,
            },
        );
    }
    out
}

/// One row of the variant table (`variants` in bench.json). Latencies in us.
#[derive(Debug, Clone, Serialize)]
pub struct VariantRow {
    pub name: String,
    /// `stack` or `floor`.
    pub kind: &'static str,
    /// `fifo` or `other`.
    pub scheduling: &'static str,
    pub pinned: bool,
    pub cores: Option<String>,
    /// The plant's tick lateness (stack) or the floor thread's lateness (floor).
    pub tick_lateness_us: Option<Percentiles>,
    pub end_to_end_us: Option<Percentiles>,
    pub deadline_misses: Option<u64>,
    pub deadline_misses_stack: Option<u64>,
    pub lost_cycles: Option<u64>,
    /// Floor: grid ticks skipped by wake-ups more than a period late.
    pub skipped_periods: Option<u64>,
    pub warnings: Vec<String>,
    pub error: Option<String>,
    /// What else the machine did meanwhile.
    pub contention: Option<Contention>,
    #[serde(skip)]
    pub lateness_histogram: Option<Histogram<u64>>,
    #[serde(skip)]
    pub end_to_end_histogram: Option<Histogram<u64>>,
}

impl VariantRow {
    fn new(name: String, kind: &'static str, fifo: bool, pinned: bool, cores: Option<String>) -> VariantRow {
        VariantRow {
            name,
            kind,
            scheduling: if fifo { "fifo" } else { "other" },
            pinned,
            cores,
            tick_lateness_us: None,
            end_to_end_us: None,
            deadline_misses: None,
            deadline_misses_stack: None,
            lost_cycles: None,
            skipped_periods: None,
            warnings: Vec::new(),
            error: None,
            contention: None,
            lateness_histogram: None,
            end_to_end_histogram: None,
        }
    }
}

/// What the variants need of the bench.
pub struct VariantContext<'a> {
    pub scenario: &'a Scenario,
    pub usable_cores: &'a [usize],
    pub duration_ns: u64,
    pub out_dir: &'a Path,
    pub bin_dir: &'a Path,
    pub stop: &'a StopSignal,
}

/// Runs every floor variant, then every stack variant, one after another. Writes `variants/floor.hlog` and
/// each stack variant's `variants/<slug>/latency.hlog`. A variant that fails is reported in its row.
pub fn run_variants(ctx: &VariantContext<'_>, notes: &mut Vec<String>) -> Result<Vec<VariantRow>, BenchError> {
    let stack = ctx.scenario.stack();
    let dir = ctx.out_dir.join("variants");
    std::fs::create_dir_all(&dir).map_err(|source| BenchError::CreateDir { path: dir.clone(), source })?;
    let floors = floor_variants(stack.plant_pre_wake_us * stack_rt::NS_PER_US, stack.keep_core_awake);
    let (stacks, stack_notes) = stack_variants(&stack, ctx.usable_cores);
    notes.extend(stack_notes);
    let total = floors.len() + stacks.len();
    let mut rows = Vec::with_capacity(total);

    let tags: Vec<&str> = floors.iter().map(|v| v.tag.as_str()).collect();
    let mut log = IntervalLog::create(&dir.join("floor.hlog"), &tags)?;
    for (index, variant) in floors.iter().enumerate() {
        if ctx.stop.is_stop_requested() {
            return Err(BenchError::Stopped);
        }
        let core = variant.pinned.then_some(stack.cpu_plant);
        eprintln!("bench: variant {}/{total}: floor, {} ({} s)", index + 1, variant.name, ctx.duration_ns as f64 / 1e9);
        let spec = FloorSpec {
            core,
            fifo_priority: variant.fifo.then_some(stack.realtime_priority),
            lock_memory: variant.fifo && stack.lock_memory,
            zero_dma_latency: variant.fifo && stack.zero_dma_latency,
            keep_awake: variant.keep_awake,
            duration_ns: ctx.duration_ns,
            period_ns: NS_PER_MS,
            pre_wake_ns: variant.pre_wake_ns,
        };
        let mut row = VariantRow::new(
            format!("floor: {}", variant.name),
            "floor",
            variant.fifo,
            variant.pinned,
            core.map(|c| format!("core {c}")),
        );
        let started_ns = stack_rt::monotonic_ns();
        let meter = Meter::start();
        let result = floor::measure_floor(&spec, ctx.stop);
        row.contention = meter.stop();
        match result {
            Ok(run) => {
                let id = log.set.id(&variant.tag).ok_or_else(|| BenchError::MissingHistogram(variant.tag.clone()))?;
                log.close_at(started_ns);
                for &(at_ns, lateness_ns) in &run.samples {
                    log.record(id, at_ns, lateness_ns);
                }
                log.close_at(stack_rt::monotonic_ns());
                let histogram = log.set.total(id).cloned();
                row.tick_lateness_us = histogram.as_ref().map(Percentiles::from_histogram);
                row.lateness_histogram = histogram;
                row.skipped_periods = Some(run.skipped_periods);
                row.warnings.extend(run.rt.denials().map(|d| d.to_string()));
                row.warnings.extend(run.dma_latency_error);
            }
            Err(e) => row.error = Some(e.to_string()),
        }
        rows.push(row);
        super::settle();
    }
    log.finish()?;

    for (index, variant) in stacks.iter().enumerate() {
        if ctx.stop.is_stop_requested() {
            return Err(BenchError::Stopped);
        }
        eprintln!(
            "bench: variant {}/{total}: stack, {} ({} s)",
            floors.len() + index + 1,
            variant.name,
            ctx.duration_ns as f64 / 1e9
        );
        let mut row = VariantRow::new(
            format!("stack: {}", variant.name),
            "stack",
            variant.fifo,
            variant.layout.is_some(),
            variant.layout.map(CoreLayout::describe),
        );
        let scenario = match variant.layout {
            Some(layout) => layout.apply(ctx.scenario),
            None => Ok(ctx.scenario.clone()),
        }
        .map(|mut scenario| {
            let mut stack = scenario.stack();
            stack.keep_core_awake = variant.keep_awake;
            scenario.set_stack(&stack);
            scenario
        });
        let meter = Meter::start();
        let outcome = scenario.and_then(|scenario| {
            super::run_stack_once(
                &scenario,
                &dir.join(&variant.slug),
                ctx.bin_dir,
                variant.fifo,
                variant.layout.is_some(),
                ctx.stop,
            )
        });
        row.contention = meter.stop();
        match outcome {
            Ok(run) => {
                let lateness = run.latency.histogram(latency::PLANT_TICK_LATENESS).cloned();
                let e2e = run.latency.histogram(latency::END_TO_END).cloned();
                row.tick_lateness_us = lateness.as_ref().map(Percentiles::from_histogram);
                row.end_to_end_us = e2e.as_ref().map(Percentiles::from_histogram);
                row.lateness_histogram = lateness;
                row.end_to_end_histogram = e2e;
                row.deadline_misses = Some(run.counters.deadline_misses);
                row.deadline_misses_stack = Some(run.counters.deadline_misses_stack);
                row.lost_cycles = Some(run.counters.lost_cycles);
                row.warnings.extend(run.rt_warnings.iter().cloned());
                row.warnings.extend(run.child_exits.iter().cloned());
            }
            Err(e) => row.error = Some(e.to_string()),
        }
        rows.push(row);
        super::settle();
    }
    Ok(rows)
}

/// The variant table, one line per variant.
pub fn format_variant_table(rows: &[VariantRow]) -> String {
    let mut out = String::new();
    out.push_str(&format!(
        "{:<42} {:>8} {:>8} | {:>8} {:>8} {:>8} {:>8} | {:>7} {:>7} | {:>6} | {:>6}\n",
        "variants (us)",
        "late p50",
        "late p99",
        "e2e p50",
        "e2e p99",
        "p99.9",
        "max",
        "misses",
        "(stack)",
        "lost",
        "other"
    ));
    let us = |p: Option<&Percentiles>, f: fn(&Percentiles) -> f64| {
        p.filter(|p| p.count > 0).map_or("-".to_string(), |p| format!("{:.1}", f(p)))
    };
    let count = |c: Option<u64>| c.map_or("-".to_string(), |c| c.to_string());
    for row in rows {
        if let Some(error) = &row.error {
            out.push_str(&format!("  {:<40} failed: {error}\n", row.name));
            continue;
        }
        let lateness = row.tick_lateness_us.as_ref();
        let e2e = row.end_to_end_us.as_ref();
        let lost = match (row.lost_cycles, row.skipped_periods) {
            (Some(lost), _) => lost.to_string(),
            (None, Some(skipped)) => format!("{skipped}*"),
            (None, None) => "-".into(),
        };
        out.push_str(&format!(
            "  {:<40} {:>8} {:>8} | {:>8} {:>8} {:>8} {:>8} | {:>7} {:>7} | {:>6} | {:>6}\n",
            row.name,
            us(lateness, |p| p.p50),
            us(lateness, |p| p.p99),
            us(e2e, |p| p.p50),
            us(e2e, |p| p.p99),
            us(e2e, |p| p.p99_9),
            us(e2e, |p| p.max),
            count(row.deadline_misses),
            count(row.deadline_misses_stack),
            lost,
            row.contention.map_or("-".to_string(), |c| format!("{:.0}%", 100.0 * c.other_share())),
        ));
    }
    out.push_str(
        "  (late: the plant's tick lateness, or the floor thread's; lost*: for floor rows, grid periods skipped by \
         wake-ups over 1 ms late; other: CPU of other processes meanwhile, in % of one core)\n",
    );
    out
}

/// Which stack variant had the lowest end-to-end p99.9 and which the lowest plant tick lateness p99 in this run.
pub fn best_variants(rows: &[VariantRow]) -> Vec<String> {
    let stacks: Vec<&VariantRow> = rows.iter().filter(|r| r.kind == "stack" && r.error.is_none()).collect();
    let best = |f: fn(&VariantRow) -> Option<f64>| {
        stacks
            .iter()
            .filter_map(|r| f(r).map(|v| (r, v)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(r, v)| (r.name.clone(), v))
    };
    let mut out = Vec::new();
    if let Some((name, v)) = best(|r| r.end_to_end_us.filter(|p| p.count > 0).map(|p| p.p99_9)) {
        out.push(format!("lowest end-to-end p99.9 in this run: {name} ({v:.1} us)"));
    }
    if let Some((name, v)) = best(|r| r.tick_lateness_us.filter(|p| p.count > 0).map(|p| p.p99)) {
        out.push(format!("lowest plant tick lateness p99 in this run: {name} ({v:.1} us)"));
    }
    if let Some((name, v)) = best(|r| r.deadline_misses.map(|m| m as f64)) {
        out.push(format!("fewest deadline misses in this run: {name} ({v})"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_stack() -> StackSettings {
        StackSettings::default()
    }

    #[test]
    fn two_cores_give_seven_stack_variants() {
        let (variants, notes) = stack_variants(&paper_stack(), &[0, 1]);
        let names: Vec<&str> = variants.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "FIFO, pinned, 1 core",
                "FIFO, pinned, 1 core, core left idle",
                "FIFO, pinned, 2 cores",
                "FIFO, unpinned",
                "OTHER, pinned, 1 core",
                "OTHER, pinned, 2 cores",
                "OTHER, unpinned"
            ]
        );
        assert!(notes.is_empty());
        assert_eq!(variants[2].layout, Some(CoreLayout::TwoCores { plant_supervisor: 1, observer_controller: 0 }));
        let slugs: std::collections::BTreeSet<&str> = variants.iter().map(|v| v.slug.as_str()).collect();
        assert_eq!(slugs.len(), 7);
        // The paper scenario keeps its core awake; the contrast leaves it idle; unpinned keeps nothing.
        let kept: Vec<bool> = variants.iter().map(|v| v.keep_awake).collect();
        assert_eq!(kept, [true, false, true, false, true, true, false]);
    }

    #[test]
    fn one_core_leaves_out_the_two_core_variants() {
        let (variants, notes) = stack_variants(&paper_stack(), &[1]);
        assert_eq!(variants.len(), 5);
        assert!(variants.iter().all(|v| !matches!(v.layout, Some(CoreLayout::TwoCores { .. }))));
        assert_eq!(notes.len(), 1);
    }

    #[test]
    fn layouts_rewrite_the_stack_section() {
        let paper = Scenario::preset("paper").expect("paper loads");
        let two = CoreLayout::TwoCores { plant_supervisor: 1, observer_controller: 0 }.apply(&paper).expect("valid");
        let s = two.stack();
        assert_eq!((s.cpu_plant, s.cpu_observer, s.cpu_controller, s.cpu_supervisor), (1, 0, 0, 1));
        let one = CoreLayout::OneCore(0).apply(&paper).expect("valid");
        let s = one.stack();
        assert_eq!((s.cpu_plant, s.cpu_observer, s.cpu_controller, s.cpu_supervisor), (0, 0, 0, 0));
        // Nothing else changes.
        assert_eq!(two.file.run, paper.file.run);
    }

    #[test]
    fn floor_variants_have_unique_valid_tags() {
        let variants = floor_variants(150 * stack_rt::NS_PER_US, true);
        assert_eq!(variants.len(), 6);
        let tags: Vec<&str> = variants.iter().map(|v| v.tag.as_str()).collect();
        assert_eq!(
            tags,
            [
                "floor_fifo_pinned",
                "floor_fifo_pinned_prewoken",
                "floor_fifo_pinned_idle",
                "floor_fifo_unpinned",
                "floor_other_pinned",
                "floor_other_unpinned"
            ]
        );
        assert_eq!(variants[1].pre_wake_ns, Some(150 * stack_rt::NS_PER_US));
        let kept: Vec<bool> = variants.iter().map(|v| v.keep_awake).collect();
        assert_eq!(kept, [true, true, false, false, true, false]);
        assert_eq!(floor_variants(0, true).len(), 5, "no pre-wake variant without a pre-wake");
        assert_eq!(floor_variants(0, false)[1].tag, "floor_fifo_pinned_awake");
        assert!(stack_telemetry::latency::LatencySet::new(&tags, 0, std::time::SystemTime::now()).is_ok());
    }

    #[test]
    fn best_variants_pick_the_lowest_figures() {
        let p =
            |p99: f64, p99_9: f64| Percentiles { p50: 1.0, p90: 1.0, p99, p99_9, p99_99: p99_9, max: p99_9, count: 10 };
        let mut a = VariantRow::new("stack: a".into(), "stack", true, true, None);
        a.end_to_end_us = Some(p(50.0, 300.0));
        a.tick_lateness_us = Some(p(80.0, 90.0));
        a.deadline_misses = Some(2);
        let mut b = VariantRow::new("stack: b".into(), "stack", true, false, None);
        b.end_to_end_us = Some(p(40.0, 200.0));
        b.tick_lateness_us = Some(p(95.0, 99.0));
        b.deadline_misses = Some(3);
        let mut floor = VariantRow::new("floor: c".into(), "floor", true, true, None);
        floor.tick_lateness_us = Some(p(1.0, 1.0));
        let lines = best_variants(&[a, b, floor]);
        assert_eq!(
            lines,
            [
                "lowest end-to-end p99.9 in this run: stack: b (200.0 us)",
                "lowest plant tick lateness p99 in this run: stack: a (80.0 us)",
                "fewest deadline misses in this run: stack: a (2)"
            ]
        );
    }
}
