//! `supervisor replay RUN_DIR`: re-executes a recorded stack run in one process and checks it against its record.
//!
//! The run folder holds the resolved scenario, `telemetry.csv` (or its parts), `summary.json` and
//! `decisions.csv` ([`crate::stack::decisions`]). The replay recomputes every law through
//! [`control_core::replay::Replayer`], imposes the recorded decisions, and compares each cycle's record field by
//! field with the telemetry (values are written in Rust's shortest round-trip form, so equal text is equal bits),
//! then the control figures of the whole run with `summary.json`.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use control_core::metrics::{ControlFigures, CycleRecord};
use control_core::replay::{ReplayError, ReplayStates};
use control_core::with_joints;
use control_scenario::metrics::scenario_accumulator;
use control_scenario::scenario::Scenario;
use serde_json::{json, Value};

use stack_telemetry::decisions::{read_decisions, DecisionsReadError, RunDecisions};
use stack_telemetry::record::StackCounters;
use stack_telemetry::sink::csv::{telemetry_header, write_record_row, TIMING_HEADER};

use crate::summary::{figures_json, write_json};

/// What to replay and where to write.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub run_dir: PathBuf,
    /// Stop after this cycle and write every stage's state.
    pub until: Option<u64>,
    /// Where the replay writes its telemetry, summary and (with `until`) the states; default `RUN_DIR/replay`.
    pub out_dir: Option<PathBuf>,
}

/// Where a replay first differs from the record.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    /// The cycle, or `None` for a figure of the whole run.
    pub seq: Option<u64>,
    pub field: String,
    pub recorded: String,
    pub replayed: String,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.seq {
            Some(seq) => {
                write!(f, "cycle {seq}, {}: recorded {}, replayed {}", self.field, self.recorded, self.replayed)
            }
            None => write!(f, "summary.json {}: recorded {}, replayed {}", self.field, self.recorded, self.replayed),
        }
    }
}

/// How a replay ended.
#[derive(Debug, Clone)]
pub struct ReplayOutcome {
    pub cycles: u64,
    /// Cycles whose decisions were not the nominal ones.
    pub decided_cycles: usize,
    pub restores: usize,
    /// The recorded run's trajectory hash (and, when identical, the replay's).
    pub recorded_sha256: String,
    pub replayed_sha256: Option<String>,
    pub divergence: Option<Divergence>,
    /// Stopped at `until`: the file with every stage's state.
    pub states_file: Option<PathBuf>,
    pub out_dir: PathBuf,
    pub seconds: f64,
}

impl ReplayOutcome {
    pub fn identical(&self) -> bool {
        self.divergence.is_none()
    }

    pub fn cycles_per_second(&self) -> f64 {
        self.cycles as f64 / self.seconds.max(1e-9)
    }
}

/// Why a replay could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ReplayRunError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error(transparent)]
    Decisions(#[from] DecisionsReadError),
    #[error("{0}")]
    Run(String),
    #[error("the replay could not go on: {0}")]
    Replay(#[from] ReplayError),
}

fn file_error(path: &Path, message: impl std::fmt::Display) -> ReplayRunError {
    ReplayRunError::File { path: path.to_path_buf(), message: message.to_string() }
}

/// The telemetry files of a run, in order: `telemetry.csv`, or its numbered parts.
fn telemetry_parts(dir: &Path) -> Result<Vec<PathBuf>, ReplayRunError> {
    let single = dir.join("telemetry.csv");
    if single.exists() {
        return Ok(vec![single]);
    }
    let entries = std::fs::read_dir(dir).map_err(|e| file_error(dir, e))?;
    let mut parts: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("telemetry-") && n.ends_with(".csv"))
        })
        .collect();
    parts.sort();
    if parts.is_empty() {
        return Err(file_error(dir, "no telemetry.csv (nor telemetry-NNNN.csv parts): not a stack run folder"));
    }
    Ok(parts)
}

/// The rows of a run's telemetry, across its parts.
/// The rows of a run's telemetry, across its rotated parts, each part's header checked.
pub struct TelemetryRows {
    parts: std::vec::IntoIter<PathBuf>,
    current: Option<(PathBuf, std::io::Lines<BufReader<std::fs::File>>)>,
    header: String,
    line_number: usize,
}

impl TelemetryRows {
    /// Opens the telemetry of the run in `dir`, whose record header (see [`telemetry_header`]) is `header`.
    pub fn open(dir: &Path, header: String) -> Result<Self, ReplayRunError> {
        let parts = telemetry_parts(dir)?;
        Ok(Self { parts: parts.into_iter(), current: None, header, line_number: 0 })
    }

    /// The next row, its file and line number.
    pub fn next_row(&mut self) -> Result<Option<(String, PathBuf, usize)>, ReplayRunError> {
        loop {
            if let Some((path, lines)) = self.current.as_mut() {
                match lines.next() {
                    Some(Ok(line)) => {
                        self.line_number += 1;
                        return Ok(Some((line, path.clone(), self.line_number)));
                    }
                    Some(Err(e)) => return Err(file_error(path, e)),
                    None => self.current = None,
                }
            }
            let Some(path) = self.parts.next() else { return Ok(None) };
            let file = std::fs::File::open(&path).map_err(|e| file_error(&path, e))?;
            let mut lines = BufReader::new(file).lines();
            let header = lines.next().transpose().map_err(|e| file_error(&path, e))?.unwrap_or_default();
            if !header.starts_with(&self.header) {
                return Err(file_error(&path, "its header is not this build's telemetry header for the run's arm"));
            }
            self.line_number = 1;
            self.current = Some((path, lines));
        }
    }
}

/// Replays the run in `options.run_dir`.
pub fn replay(options: &ReplayOptions) -> Result<ReplayOutcome, ReplayRunError> {
    let dir = &options.run_dir;
    if !dir.is_dir() {
        return Err(file_error(dir, "not a folder"));
    }
    let scenario_path = dir.join("scenario.toml");
    let scenario = Scenario::from_file(&scenario_path, None).map_err(|e| file_error(&scenario_path, e))?;
    let summary_path = dir.join("summary.json");
    let summary: Value = std::fs::read_to_string(&summary_path)
        .map_err(|e| file_error(&summary_path, e))
        .and_then(|text| serde_json::from_str(&text).map_err(|e| file_error(&summary_path, e)))?;
    if summary.get("mode").and_then(Value::as_str).is_none() {
        return Err(file_error(&summary_path, "not a stack run's summary (no \"mode\")"));
    }
    let decisions = read_decisions(dir)?;
    let out_dir = options.out_dir.clone().unwrap_or_else(|| dir.join("replay"));
    std::fs::create_dir_all(&out_dir).map_err(|e| file_error(&out_dir, e))?;
    with_joints!(scenario.n_joints, N => replay_joints::<N>(&scenario, &summary, &decisions, options, out_dir))
}

fn replay_joints<const N: usize>(
    scenario: &Scenario,
    summary: &Value,
    decisions: &RunDecisions,
    options: &ReplayOptions,
    out_dir: PathBuf,
) -> Result<ReplayOutcome, ReplayRunError> {
    let started = Instant::now();
    let n = N;
    let record_header = telemetry_header(n);
    let columns: Vec<String> = format!("{record_header}{TIMING_HEADER}").split(',').map(str::to_owned).collect();
    let record_columns = record_header.split(',').count();
    let mut rows = TelemetryRows::open(&options.run_dir, record_header.clone())?;
    let stopped = summary.get("stopped").and_then(Value::as_bool).unwrap_or(false);
    let recorded_sha256 = summary.get("trajectory_sha256").and_then(Value::as_str).unwrap_or("").to_owned();

    let mut replayer = control_scenario::replay::replayer::<N>(scenario, ipc_types::Checkpoint::digest)?;
    let mut figures = scenario_accumulator::<N>(scenario);
    let mut counters = StackCounters::default();
    let telemetry_path = out_dir.join("telemetry.csv");
    let mut telemetry = std::fs::File::create(&telemetry_path)
        .map(std::io::BufWriter::new)
        .map_err(|e| file_error(&telemetry_path, e))?;
    writeln!(telemetry, "{record_header},gate_source").map_err(|e| file_error(&telemetry_path, e))?;

    let mut outcome = ReplayOutcome {
        cycles: 0,
        decided_cycles: decisions.by_seq.len(),
        restores: decisions.by_seq.values().map(|d| d.restores.iter().flatten().count()).sum(),
        recorded_sha256,
        replayed_sha256: None,
        divergence: None,
        states_file: None,
        out_dir: out_dir.clone(),
        seconds: 0.0,
    };
    let mut row = String::new();
    let mut bytes = Vec::with_capacity(4096);
    let mut next = rows.next_row()?;
    let mut expected_seq = 0u64;
    while let Some((line, path, line_number)) = next.take() {
        next = rows.next_row()?;
        let seq_text = line.split(',').next().unwrap_or("");
        let seq: u64 = seq_text
            .parse()
            .map_err(|_| file_error(&path, format!("line {line_number}: seq {seq_text:?} is not a cycle number")))?;
        if seq != expected_seq {
            return Err(ReplayRunError::Run(format!(
                "{}: cycle {expected_seq} is missing (the next row is cycle {seq}); a run with lost records cannot \
                 be replayed past them",
                path.display()
            )));
        }
        if decisions.incomplete_from.is_some_and(|from| seq >= from) {
            return Err(ReplayRunError::Run(format!(
                "decisions.csv is incomplete from cycle {seq} (marked lost: samples came too late or too many at \
                 once to be placed); {seq} cycles replayed before it"
            )));
        }
        expected_seq += 1;
        let completed = !(stopped && next.is_none());
        let cycle = replayer.step(seq, &decisions.of(seq), completed)?;
        bytes.clear();
        // Writing into a Vec cannot fail.
        let _ = write_record_row(&mut bytes, &cycle.record, n);
        row.clear();
        row.push_str(std::str::from_utf8(&bytes).unwrap_or(""));
        row.push(',');
        row.push_str(cycle.gate_source.name());
        let _ = writeln!(telemetry, "{row}");
        outcome.cycles += 1;
        figures.push(&cycle.record);
        counters.count_record(&cycle.record);
        if outcome.divergence.is_none() {
            let recorded = line.split(',');
            let replayed = row.split(',');
            // The record's columns, then the gate's own source (the first timing column).
            for (index, (a, b)) in recorded.zip(replayed).enumerate().take(record_columns + 1) {
                if a != b {
                    outcome.divergence = Some(Divergence {
                        seq: Some(seq),
                        field: columns.get(index).cloned().unwrap_or_else(|| format!("column {}", index + 1)),
                        recorded: a.to_owned(),
                        replayed: b.to_owned(),
                    });
                    break;
                }
            }
        }
        if outcome.divergence.is_some() {
            break;
        }
        if options.until == Some(seq) {
            let path = out_dir.join(format!("state-{seq}.json"));
            write_json(&path, &states_json(seq, &replayer.states(), Some(&cycle.record)))
                .map_err(|e| file_error(&path, e))?;
            outcome.states_file = Some(path);
            break;
        }
    }
    telemetry.flush().map_err(|e| file_error(&telemetry_path, e))?;
    if outcome.cycles == 0 {
        return Err(ReplayRunError::Run("the telemetry has no cycles".into()));
    }
    if let Some(until) = options.until.filter(|_| outcome.states_file.is_none() && outcome.divergence.is_none()) {
        return Err(ReplayRunError::Run(format!(
            "--until {until}: the run has only cycles 0 to {}",
            outcome.cycles - 1
        )));
    }
    let figures = figures.finish();
    let replayed = replay_summary(scenario, &figures, &counters, outcome.cycles);
    let summary_path = out_dir.join("summary.json");
    write_json(&summary_path, &replayed).map_err(|e| file_error(&summary_path, e))?;
    if outcome.divergence.is_none() && outcome.states_file.is_none() {
        outcome.divergence = compare_summaries(summary, &replayed);
        outcome.replayed_sha256 = Some(figures.trajectory_sha256.clone());
    }
    outcome.seconds = started.elapsed().as_secs_f64();
    Ok(outcome)
}

/// The replay's figures, under the keys summary.json gives them.
fn replay_summary(scenario: &Scenario, figures: &ControlFigures, counters: &StackCounters, cycles: u64) -> Value {
    let mut value = figures_json(scenario, figures);
    if let Some(map) = value.as_object_mut() {
        for (key, count) in [
            ("hold_deadline", counters.hold_deadline),
            ("hold_invalid", counters.hold_invalid),
            ("hold_latched", counters.hold_latched),
            ("hold_plant_watchdog", counters.hold_plant_watchdog),
            ("repeat_last", counters.repeat_last),
            ("degraded_cycles", counters.degraded_cycles),
        ] {
            map.insert(key.into(), json!(count));
        }
        map.insert("records".into(), json!(cycles));
    }
    value
}

/// The first figure that differs between the recorded summary and the replay's, in key order.
fn compare_summaries(recorded: &Value, replayed: &Value) -> Option<Divergence> {
    let (Some(recorded), Some(replayed)) = (recorded.as_object(), replayed.as_object()) else { return None };
    let mut keys: Vec<&String> = replayed.keys().filter(|k| recorded.contains_key(*k)).collect();
    keys.sort();
    keys.into_iter().find(|k| recorded[*k] != replayed[*k]).map(|key| Divergence {
        seq: None,
        field: key.clone(),
        recorded: recorded[key].to_string(),
        replayed: replayed[key].to_string(),
    })
}

fn states_json<const N: usize>(seq: u64, states: &ReplayStates<N>, record: Option<&CycleRecord>) -> Value {
    let plant = &states.plant;
    let observer = &states.observer;
    let controller = &states.controller;
    json!({
        "after_cycle": seq,
        "plant": {
            "position": plant.state.position.as_slice(),
            "velocity": plant.state.velocity.as_slice(),
            "applied_torque": plant.applied.as_slice(),
            "applied_source": plant.source.name(),
            "true_uncertainty": plant.uncertainty.as_slice(),
            "command_in_time": plant.command_in_time,
        },
        "observer": {
            "law": &observer.law[..observer.law_len],
            "previous_seq": observer.previous.map(|(s, _)| s),
            "previous_position": observer.previous.map(|(_, x)| x.position.as_slice().to_vec()),
            "previous_velocity": observer.previous.map(|(_, x)| x.velocity.as_slice().to_vec()),
            "estimate": observer.estimate.as_slice(),
        },
        "controller": {
            "law": &controller.law[..controller.law_len],
            "estimate": controller.estimate.as_slice(),
            "estimate_seq": controller.estimate_seq,
        },
        "gate": states.gate,
        "record": record.map(|r| json!({
            "seq": r.seq,
            "t": r.time,
            "source": r.source.name(),
            "torque": &r.torque.as_slice()[..N],
            "position_error": &r.position_error().as_slice()[..N],
        })),
    })
}
