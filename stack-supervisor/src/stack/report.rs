//! What `supervisor run` writes and prints: telemetry with the stack's timing columns, summary.json with the
//! control figures, latency percentiles, counters, faults and the budget verdict, and the figures.

use std::io::Write;
use std::path::Path;

use control_core::laws;
use serde_json::json;

use super::children::{CONTROLLER_IDX, OBSERVER_IDX, PLANT_IDX};
use super::misses::{Miss, MissCounts, StallSite};
use super::record::{CycleTiming, StackRun};
use super::StackOptions;
use crate::latency::{self, BudgetVerdict, HistogramSource};
use crate::plots::{self, RunSeries};
use crate::report::{self, figures_json, ExtraColumns, WriteError};

struct TimingColumns<'a> {
    timings: &'a [CycleTiming],
    /// The miss of each cycle, if it missed.
    misses: Vec<Option<Miss>>,
}

impl ExtraColumns for TimingColumns<'_> {
    fn header(&self) -> &str {
        ",gate_source,tick_lateness_us,observer_recv_us,estimate_sent_us,controller_recv_us,command_sent_us,\
         supervisor_recv_us,actuator_sent_us,plant_recv_us,observer_compute_us,controller_compute_us,command_flags,estimate_flags,\
         miss_cause,miss_site"
    }

    fn write_row(&self, index: usize, out: &mut dyn Write) -> std::io::Result<()> {
        let t = &self.timings[index];
        let miss = self.misses.get(index).copied().flatten();
        // Stamps relative to the cycle's tick, in microseconds; empty when unknown.
        let rel =
            |ns: u64| if ns == 0 { String::new() } else { format!("{:.1}", (ns as f64 - t.tick_ns as f64) / 1e3) };
        write!(
            out,
            ",{},{:.1},{},{},{},{},{},{},{},{:.2},{:.2},{},{},{},{}",
            t.gate_source.map_or("", |s| s.name()),
            t.lateness_ns as f64 / 1e3,
            rel(t.observer_state_recv_ns),
            rel(t.estimate_sent_ns),
            rel(t.controller_state_recv_ns),
            rel(t.command_sent_ns),
            rel(t.supervisor_command_recv_ns),
            rel(t.actuator_sent_ns),
            rel(t.plant_command_recv_ns),
            t.observer_compute_ns as f64 / 1e3,
            t.controller_compute_ns as f64 / 1e3,
            t.command_flags,
            t.estimate_flags,
            miss.map_or("", |m| m.cause.as_str()),
            miss.and_then(|m| m.site).map_or("", |s| s.as_str()),
        )
    }
}

/// The counters the budget can name.
pub fn budget_counters(run: &StackRun) -> std::collections::BTreeMap<String, u64> {
    let c = &run.counters;
    [
        (latency::DEADLINE_MISSES_STACK, c.deadline_misses_stack),
        (latency::LOST_CYCLES, c.lost_cycles),
        ("deadline_misses", c.deadline_misses),
        ("deadline_misses_plant_wakeup", c.deadline_misses_plant_wakeup),
        ("deadline_misses_vcpu_away", c.deadline_misses_vcpu_away),
        ("deadline_misses_injected", c.deadline_misses_injected),
        ("hold_cycles", c.hold_cycles),
        ("non_finite_applied", c.non_finite_applied),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// Writes telemetry.csv, summary.json and the figures; returns the summary and the verdict.
pub fn write_stack_outputs(
    options: &StackOptions,
    run: &StackRun,
) -> Result<(serde_json::Value, BudgetVerdict), WriteError> {
    let dir = &options.out_dir;
    let scenario = &options.scenario;
    let mut per_cycle = vec![None; run.timings.len()];
    for miss in &run.misses {
        if let Some(slot) = per_cycle.get_mut(miss.cycle_idx) {
            *slot = Some(*miss);
        }
    }
    let columns = TimingColumns { timings: &run.timings, misses: per_cycle };
    report::write_telemetry(&dir.join("telemetry.csv"), &run.records, scenario.n_joints, Some(&columns))
        .map_err(WriteError::file("telemetry.csv"))?;
    write_misses(&dir.join(MISSES_FILE_NAME), run).map_err(WriteError::file(MISSES_FILE_NAME))?;
    let figures = control_core::metrics::scenario_figures(&run.records, scenario);
    let verdict = options.budget.evaluate(&run.latency, &budget_counters(run));
    let mut summary = figures_json(scenario, &figures);
    let latency_us: serde_json::Map<String, serde_json::Value> =
        run.latency.summary().into_iter().map(|(k, v)| (k, serde_json::to_value(v).unwrap_or_default())).collect();
    if let Some(map) = summary.as_object_mut() {
        map.insert("mode".into(), json!(options.mode.name()));
        map.insert("latency_us".into(), serde_json::Value::Object(latency_us));
        let counters = serde_json::to_value(run.counters).unwrap_or_default();
        if let Some(c) = counters.as_object() {
            for (k, v) in c {
                map.insert(k.clone(), v.clone());
            }
        }
        // The record's count of holds (the same definition as offline), beside the stack's counters.
        let sites = MissCounts::of(&run.misses).by_site;
        let sites: serde_json::Map<String, serde_json::Value> =
            StallSite::ALL.iter().map(|site| (site.as_str().to_string(), json!(sites[*site as usize]))).collect();
        map.insert("deadline_miss_stall_sites".into(), serde_json::Value::Object(sites));
        map.insert("budget".into(), serde_json::to_value(&verdict).unwrap_or_default());
        map.insert("faults".into(), serde_json::to_value(&run.faults).unwrap_or_default());
        map.insert(
            "restarts".into(),
            json!({
                "plant": run.restarts[PLANT_IDX],
                "observer": run.restarts[OBSERVER_IDX],
                "controller": run.restarts[CONTROLLER_IDX]
            }),
        );
        map.insert("rt_warnings".into(), json!(run.rt_warnings));
        map.insert("kept_cores".into(), json!(run.kept_cores));
        map.insert("child_exits".into(), json!(run.child_exits));
        map.insert("wall_time_s".into(), json!(run.wall_time_s));
        map.insert("records".into(), json!(run.records.len()));
    }
    report::write_json(&dir.join("summary.json"), &summary).map_err(WriteError::file("summary.json"))?;
    plots::write_run_figures(
        dir,
        &RunSeries { label: scenario.controller.name(), records: &run.records },
        scenario.observer.name(),
        Some(scenario.observer.other().name()),
        &laws::ArmView::of(scenario),
    )
    .map_err(WriteError::plot("figures"))?;
    let series: Vec<(String, hdrhistogram::Histogram<u64>)> = [
        latency::END_TO_END,
        latency::PLANT_TICK_LATENESS,
        latency::HOP_STATE_TO_OBSERVER,
        latency::HOP_COMMAND_TO_SUPERVISOR,
        latency::HOP_ACTUATOR_TO_PLANT,
    ]
    .iter()
    .filter_map(|name| run.latency.histogram(name).filter(|h| !h.is_empty()).map(|h| (name.to_string(), h.clone())))
    .collect();
    if !series.is_empty() {
        plots::write_percentile_plot(
            &dir.join("latency_percentiles.svg"),
            &format!("latency percentiles ({} mode)", options.mode.name()),
            &series,
        )
        .map_err(WriteError::plot("the percentile plot"))?;
    }
    Ok((summary, verdict))
}

/// The run folder's list of missed cycles.
pub const MISSES_FILE_NAME: &str = "misses.csv";

/// One line per missed cycle: when, what it is put down to, where the vCPU was away and the evidence.
fn write_misses(path: &Path, run: &StackRun) -> std::io::Result<()> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(out, "seq,t,cause,site,evidence_us,tick_lateness_us")?;
    for miss in &run.misses {
        let record = &run.records[miss.cycle_idx];
        writeln!(
            out,
            "{},{:.3},{},{},{:.1},{:.1}",
            record.seq,
            record.time,
            miss.cause.as_str(),
            miss.site.map_or("", |s| s.as_str()),
            miss.evidence_ns as f64 / 1e3,
            run.timings[miss.cycle_idx].lateness_ns as f64 / 1e3,
        )?;
    }
    out.flush()
}

/// "vCPU away 11: state_to_observer 3, gate_step 1, ...": the stalls by site, the most frequent first.
fn stall_sites_line(misses: &[Miss]) -> String {
    let counts = MissCounts::of(misses);
    let mut sites: Vec<(u64, StallSite)> =
        StallSite::ALL.iter().map(|s| (counts.by_site[*s as usize], *s)).filter(|(n, _)| *n > 0).collect();
    sites.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    let listed: Vec<String> = sites.iter().map(|(n, s)| format!("{} {n}", s.as_str())).collect();
    if listed.is_empty() {
        format!("vCPU away {}", counts.vcpu_away)
    } else {
        format!("vCPU away {}: {}", counts.vcpu_away, listed.join(", "))
    }
}

/// The printed report of a stack run.
pub fn print_report(
    options: &StackOptions,
    run: &StackRun,
    summary: &serde_json::Value,
    verdict: &BudgetVerdict,
    dir: &Path,
) {
    let scenario = &options.scenario;
    let figures = control_core::metrics::scenario_figures(&run.records, scenario);
    println!(
        "stack run: {} mode, {} cycles recorded of {}, {:.2} s wall time",
        options.mode.name(),
        run.records.len(),
        scenario.cycles,
        run.wall_time_s
    );
    for warning in &run.rt_warnings {
        println!("  warning: {warning}");
    }
    print!(
        "{}",
        report::control_report(scenario.controller, scenario.preset_name(), &figures, scenario.is_paper_setup())
    );
    println!(
        "latency (us)          {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8}",
        "p50", "p90", "p99", "p99.9", "p99.99", "max", "count"
    );
    for (name, p) in run.latency.summary() {
        if p.count == 0 {
            continue;
        }
        println!(
            "  {:<26} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>8}",
            name, p.p50, p.p90, p.p99, p.p99_9, p.p99_99, p.max, p.count
        );
    }
    let c = &run.counters;
    println!(
        "cycles: lost {} | deadline misses {} (late plant wake-up {}, {}, injected {}, stack {}) | repeated last command {} | holds {} (deadline {}, invalid {}, latched {}, plant watchdog {}) | degraded {}",
        c.lost_cycles, c.deadline_misses, c.deadline_misses_plant_wakeup, stall_sites_line(&run.misses), c.deadline_misses_injected, c.deadline_misses_stack, c.repeat_last, c.hold_cycles, c.hold_deadline, c.hold_invalid, c.hold_latched, c.hold_plant_watchdog, c.degraded_cycles
    );
    println!(
        "dropped samples: other run {} | stale {} | duplicate {} | invalid commands {} | late commands {} | restarts plant {} observer {} controller {}",
        c.dropped_other_run, c.dropped_stale, c.dropped_duplicate, c.invalid_commands, c.late_commands, run.restarts[PLANT_IDX], run.restarts[OBSERVER_IDX], run.restarts[CONTROLLER_IDX]
    );
    for f in &run.faults {
        let ms = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.1} {unit}"));
        println!(
            "fault {}:{}@{}s: detect {} | hold {} | restart {} | resume {} | {} hold cycles | max error {:.2e} rad",
            f.kind,
            f.target,
            f.at_s,
            ms(f.detect_us, "us"),
            ms(f.hold_us, "us"),
            ms(f.restart_ms, "ms"),
            ms(f.resume_ms, "ms"),
            f.hold_cycles,
            f.max_error_rad
        );
    }
    println!("budget: {}", if verdict.pass { "PASS" } else { "FAIL" });
    for line in verdict.to_string().lines() {
        println!("  {line}");
    }
    for exit in &run.child_exits {
        println!("  note: {exit}");
    }
    let _ = summary;
    println!("wrote {} (telemetry.csv, summary.json, {MISSES_FILE_NAME}, latency.hlog, figures, logs/)", dir.display());
}
