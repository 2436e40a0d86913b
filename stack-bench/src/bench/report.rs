//! What `supervisor bench` prints and writes: the one percentile table, the targets, the variant table, the
//! notes, `bench.json` and the percentile plots.

use hdrhistogram::Histogram;
use serde_json::json;
use stack_rt::RtReport;
use stack_supervisor::setup::StackSection;

use super::machine::{load_average_text, Contention, Machine};
use super::{
    cyclictest, targets, variants, CyclictestOutcome, Measured, Plan, BUSY_POLL_ROUND_TRIP, EVENT_ROUND_TRIP,
    FLOOR_CYCLICTEST, FLOOR_PRE_WAKE, FLOOR_THREAD, HOPS,
};
use crate::pingpong::{PingPongError, PingPongRun, PingPongSpec};
use stack_analysis::summary::WriteError;
use stack_telemetry::latency::{self, HistogramSource, Percentiles};

/// Other processes' CPU (or steal) above this share of one core during a measurement make it "perturbed" (the
/// kernel's own interrupt work for the stack is 2 to 4 % here).
const PERTURBED_SHARE: f64 = 0.1;

/// Histograms of a plot, with their legend labels.
type Series = Vec<(String, Histogram<u64>)>;

/// When and where the bench ran.
pub(super) struct Context<'a> {
    pub plan: &'a Plan,
    pub machine: &'a Machine,
    pub started_utc: String,
    pub finished_utc: String,
    pub load_start: Option<[f64; 3]>,
    pub load_end: Option<[f64; 3]>,
}

/// One row of the table: measured, or why not.
pub(super) struct Row {
    pub label: String,
    /// Its key in bench.json's `latency_us`.
    pub key: String,
    pub measured: Result<Histogram<u64>, String>,
}

fn stack_key(name: &str) -> String {
    format!("stack_{name}")
}

/// The table's rows, in print order.
fn rows(m: &Measured) -> Vec<Row> {
    let bench = |name: &str| m.log.set.histogram(name).cloned().ok_or_else(|| format!("{name} missing"));
    let mut rows =
        vec![Row { label: "floor (thread)".into(), key: FLOOR_THREAD.into(), measured: bench(FLOOR_THREAD) }];
    rows.push(Row {
        label: "floor (thread, pre-wake spin)".into(),
        key: FLOOR_PRE_WAKE.into(),
        measured: bench(FLOOR_PRE_WAKE).and_then(|h| {
            if h.is_empty() {
                Err("not measured: stack.plant_pre_wake_us = 0".into())
            } else {
                Ok(h)
            }
        }),
    });
    rows.push(Row {
        label: "floor (cyclictest)".into(),
        key: FLOOR_CYCLICTEST.into(),
        measured: match &m.cyclictest {
            CyclictestOutcome::NotInstalled => Err("not installed (Debian: apt-get install rt-tests)".into()),
            CyclictestOutcome::Failed { error, .. } => Err(format!("failed: {error}")),
            CyclictestOutcome::Ran { .. } => bench(FLOOR_CYCLICTEST),
        },
    });
    for (label, key, run) in [
        ("iceoryx2 event round trip", EVENT_ROUND_TRIP, &m.event),
        ("iceoryx2 busy-poll round trip", BUSY_POLL_ROUND_TRIP, &m.busy),
    ] {
        let measured = match run {
            Ok(_) => bench(key),
            Err(e) => Err(format!("failed: {e}")),
        };
        rows.push(Row { label: label.into(), key: key.into(), measured });
    }
    let stack_rows =
        [(latency::PLANT_TICK_LATENESS, "stack plant tick lateness"), (latency::END_TO_END, "stack end-to-end")];
    for (name, label) in stack_rows.iter().chain(HOPS) {
        let measured = match &m.stack {
            Ok(run) => run.latency.histogram(name).cloned().ok_or_else(|| format!("{name} missing")),
            Err(e) => Err(format!("failed: {e}")),
        };
        rows.push(Row { label: (*label).into(), key: stack_key(name), measured });
    }
    rows
}

/// The one percentile table.
pub(super) fn format_table(rows: &[Row]) -> String {
    let mut out = format!(
        "{:<36} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "latency (us)", "p50", "p90", "p99", "p99.9", "p99.99", "max", "count"
    );
    for row in rows {
        match &row.measured {
            Ok(h) if !h.is_empty() => {
                let p = Percentiles::from_histogram(h);
                out.push_str(&format!(
                    "  {:<34} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9}\n",
                    row.label, p.p50, p.p90, p.p99, p.p99_9, p.p99_99, p.max, p.count
                ));
            }
            Ok(_) => out.push_str(&format!("  {:<34} (no samples)\n", row.label)),
            Err(why) => out.push_str(&format!("  {:<34} {why}\n", row.label)),
        }
    }
    out
}

/// `pinning granted (core 1)`, `sched_fifo denied: ...`, `mlockall not asked`.
fn rt_steps(report: &RtReport) -> Vec<(&'static str, String)> {
    let step = |r: Option<Result<String, stack_rt::RtSetupError>>| match r {
        None => "not asked".to_string(),
        Some(Ok(v)) => format!("granted ({v})"),
        Some(Err(e)) => format!("denied: {e}"),
    };
    vec![
        ("pinning", step(report.pinned.map(|r| r.map(|c| format!("core {c}"))))),
        ("sched_fifo", step(report.fifo.map(|r| r.map(|p| format!("priority {p}"))))),
        ("mlockall", step(report.memory_locked.map(|r| r.map(|()| "MCL_CURRENT|MCL_FUTURE".to_string())))),
    ]
}

fn rt_json(report: &RtReport) -> serde_json::Value {
    rt_steps(report).into_iter().map(|(k, v)| (k.to_string(), json!(v))).collect::<serde_json::Map<_, _>>().into()
}

/// Prints the report and writes bench.json and the plots.
pub(super) fn report(ctx: &Context<'_>, m: &Measured, notes: &mut Vec<String>) -> Result<(), WriteError> {
    let plan = ctx.plan;
    let rows = rows(m);
    let percentiles = |key: &str| -> Percentiles {
        rows.iter()
            .find(|r| r.key == key)
            .and_then(|r| r.measured.as_ref().ok())
            .map_or_else(|| Percentiles::from_histogram(&super::empty_histogram()), Percentiles::from_histogram)
    };
    let cyclictest_percentiles =
        matches!(m.cyclictest, CyclictestOutcome::Ran { .. }).then(|| percentiles(FLOOR_CYCLICTEST));
    let pre_wake_percentiles = Some(percentiles(FLOOR_PRE_WAKE)).filter(|p| p.count > 0);
    let (floor, lateness, e2e, round_trip) = (
        percentiles(FLOOR_THREAD),
        percentiles(&stack_key(latency::PLANT_TICK_LATENESS)),
        percentiles(&stack_key(latency::END_TO_END)),
        percentiles(EVENT_ROUND_TRIP),
    );
    let all_targets = targets::targets(&targets::TargetInputs {
        floor_thread: &floor,
        floor_cyclictest: cyclictest_percentiles.as_ref(),
        floor_pre_wake: pre_wake_percentiles.as_ref(),
        plant_tick_lateness: &lateness,
        end_to_end: &e2e,
        event_round_trip: &round_trip,
    });
    for (what, run) in [("event ping-pong", &m.event), ("busy-poll ping-pong", &m.busy)] {
        if let Ok(run) = run {
            notes.extend(run.initiator_rt.denials().map(|d| format!("{what} initiator: {d}")));
            notes.extend(run.peer_stderr.lines().filter(|l| !l.trim().is_empty()).map(|l| format!("{what} peer: {l}")));
            notes.extend(run.notes.iter().map(|n| format!("{what}: {n}")));
            if run.lost > 0 {
                notes.push(format!("{what}: {} pongs did not come back within 1 s", run.lost));
            }
        }
    }
    let perturbed = |c: &Contention| c.other_share() > PERTURBED_SHARE || c.steal_share() > PERTURBED_SHARE;
    let variant_contention = m.variants.iter().flatten().filter_map(|r| r.contention.map(|c| (r.name.as_str(), c)));
    for (what, c) in m.contention.iter().filter_map(|(what, c)| c.map(|c| (*what, c))).chain(variant_contention) {
        if perturbed(&c) {
            notes.push(format!(
                "during {what} other processes used {:.0}% of a core and the hypervisor stole {:.0}%: perturbed",
                100.0 * c.other_share(),
                100.0 * c.steal_share()
            ));
        }
    }
    if let Ok(run) = &m.stack {
        notes.extend(run.rt_warnings.iter().map(|w| format!("stack: {w}")));
        notes.extend(run.child_exits.iter().map(|w| format!("stack: {w}")));
    }

    print!("{}", format_table(&rows));
    if let Ok(run) = &m.stack {
        let c = &run.counters;
        println!(
            "stack: {} cycles recorded of {}, lost {}, deadline misses {} (late plant wake-up {}, vCPU away {}, stack {}), holds {}",
            run.records,
            plan.scenario.cycles,
            c.lost_cycles,
            c.deadline_misses,
            c.deadline_misses_plant_wakeup,
            c.deadline_misses_vcpu_away,
            c.deadline_misses_stack,
            c.hold_cycles
        );
    }
    println!(
        "floor (thread): {} wake-ups, {} grid periods skipped; {}",
        m.floor.samples.len(),
        m.floor.skipped_periods,
        rt_steps(&m.floor.rt).iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
    );
    let shares: Vec<String> = m
        .contention
        .iter()
        .map(|(what, c)| match c {
            Some(c) => format!("{what} {:.0}%/{:.0}%", 100.0 * c.other_share(), 100.0 * c.steal_share()),
            None => format!("{what} ?"),
        })
        .collect();
    println!("other processes' CPU / steal meanwhile, in % of one core: {}", shares.join(", "));
    println!("targets (reported, not the exit code):");
    for target in &all_targets {
        println!("  {target}");
    }
    if let Some(variant_rows) = &m.variants {
        print!("{}", variants::format_variant_table(variant_rows));
        for line in variants::best_variants(variant_rows) {
            println!("  {line}");
        }
    }
    for note in notes.iter() {
        println!("  note: {note}");
    }
    println!("load average at the end: {} ({})", load_average_text(ctx.load_end), ctx.finished_utc);

    let summary = bench_json(ctx, m, &rows, &all_targets, notes);
    stack_analysis::summary::write_json(&plan.out_dir.join("bench.json"), &summary)
        .map_err(WriteError::file("bench.json"))?;
    let mut written: Vec<String> = ["bench.json", "bench.hlog", "stack/"].map(String::from).to_vec();
    written.extend(write_plots(plan, m, &rows));
    if m.variants.is_some() {
        written.push("variants/".into());
    }
    println!("wrote {} ({})", plan.out_dir.display(), written.join(", "));
    Ok(())
}

fn pingpong_json(spec: &PingPongSpec, run: &Result<PingPongRun, PingPongError>) -> serde_json::Value {
    match run {
        Ok(run) => json!({
            "mode": run.mode.name(),
            "round_trips": run.round_trips,
            "lost": run.lost,
            "stale": run.stale,
            "measured_s": run.measured_ns as f64 / 1e9,
            "initiator_core": spec.initiator.core,
            "peer_core": spec.peers.first().and_then(|peer| peer.core),
            "sched_fifo_priority": spec.initiator.fifo_priority,
            "initiator_rt": rt_json(&run.initiator_rt),
            "peer_exit": run.peer_exit,
            "peer_warnings": run.peer_stderr.lines().collect::<Vec<_>>(),
        }),
        Err(e) => json!({ "mode": spec.mode.name(), "error": e.to_string() }),
    }
}

fn cyclictest_json(outcome: &CyclictestOutcome) -> serde_json::Value {
    match outcome {
        CyclictestOutcome::NotInstalled => {
            json!({ "installed": false, "note": "not installed (Debian: apt-get install rt-tests)" })
        }
        CyclictestOutcome::Failed { version, command, error } => {
            json!({ "installed": true, "version": version, "command": command, "error": error.to_string() })
        }
        CyclictestOutcome::Ran { version, run } => json!({
            "installed": true,
            "version": version,
            "command": run.command,
            "samples": run.thread.sample_count(),
            "overflows": run.thread.overflows,
            "histogram_range_us": cyclictest::HISTOGRAM_RANGE_US,
            "reported_min_us": run.thread.min_us,
            "reported_avg_us": run.thread.avg_us,
            "reported_max_us": run.thread.max_us,
            "conversion": "each 1 us bucket recorded at its midpoint; of the overflows one at the reported max, \
                           the rest at the end of the range",
        }),
    }
}

/// bench.json: every percentile in us, the targets, the machine, what each measurement got.
fn bench_json(
    ctx: &Context<'_>,
    m: &Measured,
    rows: &[Row],
    all_targets: &[targets::Target],
    notes: &[String],
) -> serde_json::Value {
    let (plan, machine) = (ctx.plan, ctx.machine);
    let stack = plan.scenario.stack();
    let latency_us: serde_json::Map<String, serde_json::Value> = rows
        .iter()
        .map(|r| {
            let value = match &r.measured {
                Ok(h) => serde_json::to_value(Percentiles::from_histogram(h)).unwrap_or_default(),
                Err(why) => json!({ "missing": why }),
            };
            (r.key.clone(), value)
        })
        .collect();
    let stack_json = match &m.stack {
        Ok(run) => json!({
            "scenario": plan.scenario.preset_name(),
            "cores": {
                "plant": stack.cpu_plant,
                "observer": stack.cpu_observer,
                "controller": stack.cpu_controller,
                "supervisor": stack.cpu_supervisor,
            },
            "sched_fifo_priority": stack.realtime_priority,
            "lock_memory": stack.lock_memory,
            "zero_dma_latency": stack.zero_dma_latency,
            "keep_core_awake": stack.keep_core_awake,
            "records": run.records,
            "cycles": plan.scenario.cycles,
            "counters": serde_json::to_value(run.counters).unwrap_or_default(),
            "restarts": {"plant": run.restarts[0], "observer": run.restarts[1], "controller": run.restarts[2]},
            "rt_warnings": run.rt_warnings,
            "child_exits": run.child_exits,
            "wall_time_s": run.wall_time_s,
        }),
        Err(e) => json!({ "error": e.to_string() }),
    };
    let floor = &m.floor;
    json!({
        "started_utc": ctx.started_utc,
        "finished_utc": ctx.finished_utc,
        "duration_s": plan.duration_s,
        "rounds": plan.rounds,
        "load_average_start": ctx.load_start,
        "load_average_end": ctx.load_end,
        "machine": {
            "nproc": machine.nproc,
            "usable_cores": machine.usable_cores,
            "kernel": machine.kernel,
            "kernel_version": machine.kernel_version,
            "cpu_model": machine.cpu_model,
            "clocksource": machine.clocksource,
            "sched_rt_runtime_us": machine.sched_rt_runtime_us,
            "sched_rt_period_us": machine.sched_rt_period_us,
            "fifo_granted": floor.rt.fifo.is_some_and(|r| r.is_ok()),
            "mlock_granted": floor.rt.memory_locked.is_some_and(|r| r.is_ok()),
            "pinning_granted": floor.rt.pinned.is_some_and(|r| r.is_ok()),
            "floor_thread_rt": rt_json(&floor.rt),
            "cyclictest": cyclictest_json(&m.cyclictest),
        },
        "latency_us": latency_us,
        "targets": all_targets,
        "floor_thread": {
            "core": m.floor_spec.core,
            "sched_fifo_priority": m.floor_spec.fifo_priority,
            "lock_memory": m.floor_spec.lock_memory,
            "zero_dma_latency": m.floor_spec.zero_dma_latency,
            "keep_awake": m.floor_spec.keep_awake,
            "wake_ups": floor.samples.len(),
            "skipped_periods": floor.skipped_periods,
        },
        "pingpong": {
            "event": pingpong_json(&m.event_spec, &m.event),
            "busy_poll": pingpong_json(&m.busy_spec, &m.busy),
        },
        "stack": stack_json,
        "variants": m.variants.as_ref().map(|rows| serde_json::to_value(rows).unwrap_or_default()),
        "contention": m.contention.iter().map(|(what, c)| json!({ "measurement": what, "during": c })).collect::<Vec<_>>(),
        "notes": notes,
    })
}

/// Writes the percentile plots; returns the files written (a plot that fails is noted on stdout).
fn write_plots(plan: &Plan, m: &Measured, rows: &[Row]) -> Vec<String> {
    let series = |keys: &[&str]| -> Series {
        keys.iter()
            .filter_map(|key| rows.iter().find(|r| r.key == *key))
            .filter_map(|r| r.measured.as_ref().ok().filter(|h| !h.is_empty()).map(|h| (r.label.clone(), h.clone())))
            .collect()
    };
    let lateness = stack_key(latency::PLANT_TICK_LATENESS);
    let e2e = stack_key(latency::END_TO_END);
    let hop_keys: Vec<String> = HOPS.iter().map(|(name, _)| stack_key(name)).collect();
    let mut hops_and_e2e: Vec<&str> = hop_keys.iter().map(String::as_str).collect();
    hops_and_e2e.push(&e2e);
    let mut plots: Vec<(&str, &str, Series)> = vec![
        (
            "bench_percentiles.svg",
            "latency percentiles: floor, raw iceoryx2 and the stack",
            series(&[FLOOR_THREAD, FLOOR_CYCLICTEST, EVENT_ROUND_TRIP, BUSY_POLL_ROUND_TRIP, &lateness, &e2e]),
        ),
        (
            "floor_vs_stack.svg",
            "wake-up lateness on the 1 kHz grid: the floor and the stack's plant",
            series(&[FLOOR_THREAD, FLOOR_PRE_WAKE, FLOOR_CYCLICTEST, &lateness]),
        ),
        ("stack_hops.svg", "the stack's hops and end-to-end", series(&hops_and_e2e)),
    ];
    if let Some(variant_rows) = &m.variants {
        let pick = |kind: &str, end_to_end: bool| -> Series {
            variant_rows
                .iter()
                .filter(|r| r.kind == kind)
                .filter_map(|r| {
                    let h = if end_to_end { r.end_to_end_histogram.as_ref() } else { r.lateness_histogram.as_ref() };
                    h.filter(|h| !h.is_empty()).map(|h| (r.name.clone(), h.clone()))
                })
                .collect()
        };
        plots.push(("variants_end_to_end.svg", "end-to-end under scheduling variants", pick("stack", true)));
        plots.push((
            "variants_tick_lateness.svg",
            "plant tick lateness under scheduling variants",
            pick("stack", false),
        ));
        plots.push(("variants_floor.svg", "floor thread lateness under scheduling variants", pick("floor", false)));
    }
    let mut written = Vec::new();
    for (file, title, series) in &plots {
        if series.is_empty() {
            continue;
        }
        match stack_analysis::plots::write_percentile_plot(&plan.out_dir.join(file), title, series) {
            Ok(()) => written.push((*file).to_string()),
            Err(e) => println!("  note: {file}: {e}"),
        }
    }
    written
}

#[cfg(test)]
mod tests {
    use super::*;

    fn histogram_of(values_ns: &[u64]) -> Histogram<u64> {
        let mut h = super::super::empty_histogram();
        for &v in values_ns {
            h.record(v).expect("in range");
        }
        h
    }

    #[test]
    fn the_table_has_a_line_per_row_and_says_why_one_is_missing() {
        let rows = [
            Row {
                label: "floor (thread)".into(),
                key: FLOOR_THREAD.into(),
                measured: Ok(histogram_of(&[10_000, 20_000])),
            },
            Row {
                label: "floor (cyclictest)".into(),
                key: FLOOR_CYCLICTEST.into(),
                measured: Err("not installed".into()),
            },
            Row { label: "stack end-to-end".into(), key: "e".into(), measured: Ok(super::super::empty_histogram()) },
        ];
        let table = format_table(&rows);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 4);
        assert!(lines[0].starts_with("latency (us)") && lines[0].ends_with("count"));
        assert!(lines[1].contains("floor (thread)") && lines[1].trim_end().ends_with(" 2"), "{}", lines[1]);
        assert!(lines[1].contains("10.0") && lines[1].contains("20.0"), "{}", lines[1]);
        assert!(lines[2].ends_with("not installed"));
        assert!(lines[3].ends_with("(no samples)"));
    }

    #[test]
    fn rt_steps_say_what_was_granted_denied_or_not_asked() {
        let report = RtReport {
            pinned: Some(Ok(1)),
            fifo: Some(Err(stack_rt::RtSetupError::FifoDenied { priority: 80, errno: libc::EPERM })),
            memory_locked: None,
        };
        let steps = rt_steps(&report);
        assert_eq!(steps[0], ("pinning", "granted (core 1)".to_string()));
        assert!(steps[1].1.starts_with("denied: SCHED_FIFO priority 80 denied"), "{}", steps[1].1);
        assert_eq!(steps[2], ("mlockall", "not asked".to_string()));
    }
}
