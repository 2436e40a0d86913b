//! What `supervisor run` writes and prints: telemetry with the stack's timing columns, summary.json with the
//! control figures, latency percentiles, counters, faults and the budget verdict, and the figures.

use std::path::Path;

#[cfg(feature = "plots")]
use control_scenario::laws;
use serde_json::json;

use stack_supervisor::stack::shared::{CONTROLLER_IDX, OBSERVER_IDX, PLANT_IDX};
use stack_supervisor::stack::{StackOptions, StackRun};
use stack_telemetry::decisions::DECISIONS_FILE_NAME;
use stack_telemetry::latency::budget::{budget_counters, control_values, BudgetLine, BudgetUnit};
#[cfg(feature = "plots")]
use stack_telemetry::latency::HistogramSource;
use stack_telemetry::latency::{self, BudgetVerdict};
use stack_telemetry::record::{MissCounts, StallSite};
use stack_telemetry::sink::csv::MISSES_FILE_NAME;

#[cfg(feature = "plots")]
use crate::plots::{self, RunSeries};
use crate::summary::{self, figures_json, WriteError};

/// The verdict of a finished run against `budget`.
pub fn run_verdict(budget: &latency::Budget, run: &StackRun) -> BudgetVerdict {
    let max_error = run.figures.max_error_after.iter().copied().fold(0.0f64, f64::max);
    let max_error = if run.figures.max_error_after.iter().any(|v| v.is_nan()) { f64::NAN } else { max_error };
    let mut verdict = budget.evaluate(
        &run.latency,
        &budget_counters(&run.counters),
        &control_values(run.records, run.counters.hold_latched, run.figures.ppf_violations, max_error),
    );
    if let Some(rate) = &run.rate_not_held {
        // Not a bound a budget can loosen: the run did not run at its rate.
        verdict.lines.push(BudgetLine {
            description: format!("plant ticks skipped ({} s in a row)", rate.seconds),
            measured: rate.slipped_share,
            bound: rate.share_bound,
            pass: false,
            unit: BudgetUnit::Fraction,
            informational: false,
            note: None,
        });
        verdict.pass = false;
    }
    verdict
}

/// Writes telemetry.csv, summary.json and the figures; returns the summary and the verdict.
pub fn write_stack_outputs(
    options: &StackOptions,
    run: &StackRun,
) -> Result<(serde_json::Value, BudgetVerdict), WriteError> {
    let dir = &options.out_dir;
    let scenario = &options.scenario;
    let figures = &run.figures;
    let verdict = run_verdict(&options.budget, run);
    let mut summary = figures_json(scenario, figures);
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
        let sites = run.miss_counts.by_site;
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
        map.insert("records".into(), json!(run.records));
        map.insert("cycles_expected".into(), json!(run.cycles_expected));
        map.insert("stopped".into(), json!(run.stopped));
        map.insert("rate_not_held".into(), serde_json::to_value(run.rate_not_held).unwrap_or_default());
        map.insert("left_dead".into(), serde_json::to_value(&run.left_dead).unwrap_or_default());
        map.insert("external".into(), serde_json::to_value(&run.external).unwrap_or_default());
        map.insert("duration_s".into(), json!((!scenario.until_stopped()).then_some(scenario.duration)));
        map.insert("plot_stride".into(), json!(run.plot_stride));
    }
    summary::write_json(&dir.join("summary.json"), &summary).map_err(WriteError::file("summary.json"))?;
    if run.plot.is_empty() {
        return Ok((summary, verdict));
    }
    write_run_figures(options, run)?;
    Ok((summary, verdict))
}

/// The run's figures and latency percentile plot.
#[cfg(feature = "plots")]
fn write_run_figures(options: &StackOptions, run: &StackRun) -> Result<(), WriteError> {
    let dir = &options.out_dir;
    let scenario = &options.scenario;
    plots::write_run_figures(
        dir,
        &RunSeries { label: scenario.controller.name(), records: &run.plot },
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
    Ok(())
}

/// Without the `plots` feature: a note that the figures were not drawn.
#[cfg(not(feature = "plots"))]
fn write_run_figures(_options: &StackOptions, _run: &StackRun) -> Result<(), WriteError> {
    println!("{}", crate::FIGURES_NOT_BUILT_IN);
    Ok(())
}

/// "vCPU away 11: state_to_observer 3, gate_step 1, ...": the stalls by site, the most frequent first.
fn stall_sites_line(counts: &MissCounts) -> String {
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
pub fn print_report(options: &StackOptions, run: &StackRun, verdict: &BudgetVerdict, dir: &Path) {
    let scenario = &options.scenario;
    let figures = &run.figures;
    println!(
        "stack run: {} mode, {} cycles recorded of {}{}, {:.2} s wall time",
        options.mode.name(),
        run.records,
        run.cycles_expected,
        if run.stopped { " (stopped)" } else { "" },
        run.wall_time_s
    );
    for warning in &run.rt_warnings {
        println!("  warning: {warning}");
    }
    print!(
        "{}",
        summary::control_report(scenario.controller, scenario.preset_name(), figures, scenario.is_paper_setup())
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
        "cycles: lost {} (telemetry overflow {}) | deadline misses {} (late plant wake-up {}, {}, injected {}, stack {}) | repeated last command {} | holds {} (deadline {}, invalid {}, latched {}, plant watchdog {}) | degraded {}",
        c.lost_cycles, c.telemetry_overflow, c.deadline_misses, c.deadline_misses_plant_wakeup, stall_sites_line(&run.miss_counts), c.deadline_misses_injected, c.deadline_misses_stack, c.repeat_last, c.hold_cycles, c.hold_deadline, c.hold_invalid, c.hold_latched, c.hold_plant_watchdog, c.degraded_cycles
    );
    println!(
        "dropped samples: other run {} | stale {} | duplicate {} | future {} | foreign {} | malformed {} | invalid commands {} | late commands {} | restarts plant {} observer {} controller {}",
        c.dropped_other_run, c.dropped_stale, c.dropped_duplicate, c.dropped_future, c.dropped_foreign, c.dropped_malformed, c.invalid_commands, c.late_commands, run.restarts[PLANT_IDX], run.restarts[OBSERVER_IDX], run.restarts[CONTROLLER_IDX]
    );
    for e in &run.external {
        println!(
            "external {} (pid {}, started by hand): {} deaths, {} new instances adopted after one",
            e.process, e.last_pid, e.deaths, e.comebacks
        );
    }
    for f in &run.faults {
        let ms = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.1} {unit}"));
        println!(
            "fault {}:{}@{}s: detect {} | hold {} | restart {} | resume {} | {} hold cycles | max error {:.2e} rad",
            f.kind,
            f.target,
            // k dt, printed as the spec gave it (1.4, not 1.4000000000000001).
            (f.at_s * 1e6).round() / 1e6,
            ms(f.measures.detect_us, "us"),
            ms(f.measures.hold_us, "us"),
            ms(f.measures.restart_ms, "ms"),
            f.not_resumed.as_ref().map_or_else(|| ms(f.measures.resume_ms, "ms"), |why| format!("never ({why})")),
            f.measures.hold_cycles,
            f.measures.max_error_rad
        );
    }
    for dead in &run.left_dead {
        println!("left dead: the {} from t = {:.3} s: {}", dead.process, dead.at_s, dead.reason);
    }
    if let Some(rate) = &run.rate_not_held {
        println!("rate: FAIL {rate}");
    }
    println!("budget: {}", if verdict.pass { "PASS" } else { "FAIL" });
    for line in verdict.to_string().lines() {
        println!("  {line}");
    }
    for exit in &run.child_exits {
        println!("  note: {exit}");
    }
    // Only what this build writes: telemetry.mcap and the figures are cargo features.
    let mcap = if dir.join("telemetry.mcap").exists() { "telemetry.mcap, " } else { "" };
    let figures = if cfg!(feature = "plots") { "figures, " } else { "" };
    println!(
        "wrote {} (telemetry.csv, {mcap}summary.json, status.json, {MISSES_FILE_NAME}, {DECISIONS_FILE_NAME}, latency.hlog, {figures}logs/)",
        dir.display()
    );
}
