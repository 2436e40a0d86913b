//! `supervisor chaos`: random faults of every kind on every child during one realtime run, seeded and
//! reproducible, and every fault episode checked against the stack's safety invariants.
//!
//! The invariants, checked cycle by cycle from the run's record (`telemetry.csv`, `decisions.csv`) and episode
//! by episode from its fault measures (`summary.json`):
//! - **torque**: every applied torque is finite and within the scenario's limit on each joint;
//! - **cover**: a cycle whose command did not reach the gate in time, or was a NaN, or was computed on a NaN
//!   state, is covered in that same cycle (the last command repeated or the hold; the controller's torque
//!   never); a drive without its command falls back itself; a NaN estimate is never used (the controller runs
//!   degraded on the last one);
//! - **continuity**: the plant's position is its Euler step from the cycle before, in every cycle (a restarted
//!   plant resumes exactly where the old one stopped);
//! - **fresh**: a restarted observer's estimates are fresh again (DEGRADED cleared) within 100 cycles;
//! - **error**: the largest position error of an episode stays under `--max-error`;
//! - **resume**: control resumes (the controller in charge, on a fresh estimate) within `--resume-bound` of a
//!   fault that disturbed it, unless a stated policy forbids it (the restart cap left the process dead, which
//!   the episode names);
//! - and for the run: no lost record, no non-finite torque reported by the plant, none non-finite or over the
//!   limit published by the gate (its own count, independent of the plant's report), the rate held.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use control_core::replay::{decided, Decisions};
use control_core::scenario::{Scenario, ScenarioLoadError};
use ipc_types::ProcessKind;
use serde::Serialize;
use serde_json::{json, Value};
use stack_rt::{StopSignalCreateError, NS_PER_MS, NS_PER_US};
use stack_supervisor::replay::{ReplayRunError, TelemetryRows};
use stack_supervisor::report::{telemetry_header, WriteError};
use stack_supervisor::stack::decisions::{read_decisions, DecisionsReadError, RunDecisions};
use stack_supervisor::stack::inject::{FaultAction, Injection, MAX_INJECTIONS};
use stack_supervisor::stack::{self, StackError, StackOptions};

use crate::faultbench::XorShift;

/// Seconds before the first fault: the observer has converged and the stack has settled.
pub const WARM_UP_S: f64 = 2.0;
/// Seconds after the last fault, for its episode to resume before the run ends.
pub const COOL_DOWN_S: f64 = 2.0;
/// The shortest time between two faults (s): each slot holds one, in its first half.
pub const MIN_SLOT_S: f64 = 0.5;
/// Cycles after an observer's restore within which its estimates must be fresh again.
pub const FRESH_WITHIN_CYCLES: u64 = 100;

/// What `supervisor chaos` is asked for.
#[derive(Debug, Clone)]
pub struct ChaosPlan {
    pub duration_s: f64,
    /// Faults per minute.
    pub rate_per_min: f64,
    pub seed: u64,
    pub targets: Vec<ProcessKind>,
    pub kinds: Vec<FaultAction>,
    /// The bound on an episode's largest position error (rad).
    pub max_error_rad: f64,
    /// The bound on the time from a fault to control resumed (ms).
    pub resume_bound_ms: f64,
    /// Windows of forged samples from a process outside the stack (`--inject hostile`), spread evenly over the
    /// run, [`HOSTILE_WINDOW_S`] each.
    pub hostile_windows: u32,
}

/// The length of each hostile window of a chaos run.
pub const HOSTILE_WINDOW_S: f64 = 3.0;

/// Why `supervisor chaos` could not run (a violation is not an error: it is in the report).
#[derive(Debug, thiserror::Error)]
pub enum ChaosError {
    #[error("--duration {0}: a chaos run needs at least {min} s (a {WARM_UP_S} s warm-up, faults, a {COOL_DOWN_S} s cool-down) and a finite length", min = WARM_UP_S + COOL_DOWN_S + MIN_SLOT_S)]
    Duration(f64),
    #[error("--rate {0}: give faults per minute, like 17 or 17/min, above 0 and at most {max}", max = 60.0 / MIN_SLOT_S)]
    Rate(String),
    #[error("{count} faults would be scheduled; a run takes at most {MAX_INJECTIONS}: lower --rate or --duration")]
    TooMany { count: usize },
    #[error("--targets {0:?}: a comma-separated list of plant, observer, controller")]
    Targets(String),
    #[error("--kinds {0:?}: a comma-separated list of kill, stall, nan, late")]
    Kinds(String),
    #[error(
        "--kinds late with --targets plant only: the plant is the clock and takes no late; add a target or a kind"
    )]
    NothingToInject,
    #[error("--max-error {0}: a bound in rad above 0")]
    MaxError(f64),
    #[error("--resume-bound {0}: a bound in ms above 0")]
    ResumeBound(f64),
    #[error("--hostile {windows}: {windows} windows of {HOSTILE_WINDOW_S} s do not fit a run of {duration_s} s between its warm-up and cool-down")]
    Hostile { windows: u32, duration_s: f64 },
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error("stop handler: {0}")]
    StopHandler(#[from] StopSignalCreateError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("checking the run: {0}")]
    Telemetry(#[from] ReplayRunError),
    #[error("checking the run: {0}")]
    Decisions(#[from] DecisionsReadError),
    #[error("checking the run: {0}")]
    Summary(String),
}

/// Parses `17`, `17/min` or `1/s` as faults per minute.
pub fn parse_rate(text: &str) -> Result<f64, ChaosError> {
    let error = || ChaosError::Rate(text.to_owned());
    let (number, per_min) = if let Some(n) = text.strip_suffix("/min") {
        (n, 1.0)
    } else if let Some(n) = text.strip_suffix("/s") {
        (n, 60.0)
    } else {
        (text, 1.0)
    };
    let value: f64 = number.trim().parse().map_err(|_| error())?;
    let rate = value * per_min;
    (rate.is_finite() && rate > 0.0 && rate <= 60.0 / MIN_SLOT_S).then_some(rate).ok_or_else(error)
}

/// Parses `--targets plant,observer,controller`.
pub fn parse_targets(text: &str) -> Result<Vec<ProcessKind>, ChaosError> {
    let targets: Option<Vec<ProcessKind>> = text
        .split(',')
        .map(|name| match name.trim() {
            "plant" => Some(ProcessKind::Plant),
            "observer" => Some(ProcessKind::Observer),
            "controller" => Some(ProcessKind::Controller),
            _ => None,
        })
        .collect();
    targets.filter(|t| !t.is_empty()).ok_or_else(|| ChaosError::Targets(text.to_owned()))
}

/// Parses `--kinds kill,stall,nan,late`.
pub fn parse_kinds(text: &str) -> Result<Vec<FaultAction>, ChaosError> {
    let kinds: Option<Vec<FaultAction>> = text
        .split(',')
        .map(|name| match name.trim() {
            "kill" => Some(FaultAction::Kill),
            "stall" => Some(FaultAction::Stall),
            "nan" => Some(FaultAction::Nan),
            "late" => Some(FaultAction::Late),
            _ => None,
        })
        .collect();
    kinds.filter(|k| !k.is_empty()).ok_or_else(|| ChaosError::Kinds(text.to_owned()))
}

impl ChaosPlan {
    fn check(&self) -> Result<(), ChaosError> {
        if !(self.duration_s.is_finite() && self.duration_s >= WARM_UP_S + COOL_DOWN_S + MIN_SLOT_S) {
            return Err(ChaosError::Duration(self.duration_s));
        }
        if !(self.max_error_rad > 0.0 && self.max_error_rad.is_finite()) {
            return Err(ChaosError::MaxError(self.max_error_rad));
        }
        if !(self.resume_bound_ms > 0.0 && self.resume_bound_ms.is_finite()) {
            return Err(ChaosError::ResumeBound(self.resume_bound_ms));
        }
        if self.pairs().is_empty() {
            return Err(ChaosError::NothingToInject);
        }
        Ok(())
    }

    /// Every (kind, target) the plan may draw: the plant takes no `late` (it is the clock).
    fn pairs(&self) -> Vec<(FaultAction, ProcessKind)> {
        let mut pairs = Vec::new();
        for &kind in &self.kinds {
            for &target in &self.targets {
                if !(kind == FaultAction::Late && target == ProcessKind::Plant) && !pairs.contains(&(kind, target)) {
                    pairs.push((kind, target));
                }
            }
        }
        pairs
    }

    /// The faults of the run, by their cycle: one per slot of 60 / rate seconds, at a random cycle of the slot's
    /// first half (so that each episode has the second half to resume in), its kind and target drawn evenly
    /// from [`Self::pairs`], its duration drawn for its kind. The same seed gives the same schedule.
    /// The hostile windows, evenly spread between the warm-up and the cool-down.
    pub fn hostile(&self, dt: f64) -> Result<Vec<stack::inject::HostileWindow>, ChaosError> {
        let n = self.hostile_windows;
        let span = self.duration_s - WARM_UP_S - COOL_DOWN_S;
        if n == 0 {
            return Ok(Vec::new());
        }
        let spacing = span / f64::from(n);
        if !(spacing >= HOSTILE_WINDOW_S) {
            return Err(ChaosError::Hostile { windows: n, duration_s: self.duration_s });
        }
        Ok((0..n)
            .map(|i| stack::inject::HostileWindow {
                at_seq: ((WARM_UP_S + f64::from(i) * spacing) / dt).round() as u64,
                duration_ns: (HOSTILE_WINDOW_S * 1e9) as u64,
            })
            .collect())
    }

    pub fn schedule(&self, dt: f64) -> Result<Vec<Injection>, ChaosError> {
        self.check()?;
        let pairs = self.pairs();
        let mut rng = XorShift::new(self.seed);
        let slot_s = 60.0 / self.rate_per_min;
        let last_s = self.duration_s - COOL_DOWN_S;
        let slots = ((last_s - WARM_UP_S) / slot_s).floor().max(1.0) as usize;
        if slots > MAX_INJECTIONS {
            return Err(ChaosError::TooMany { count: slots });
        }
        let slot_cycles = (slot_s / dt).round() as u64;
        let mut injections = Vec::with_capacity(slots);
        for slot in 0..slots as u64 {
            let start = (WARM_UP_S / dt).round() as u64 + slot * slot_cycles;
            let at_seq = start + rng.below((slot_cycles / 2).max(1));
            let (action, target) = pairs[rng.below(pairs.len() as u64) as usize];
            let between = |rng: &mut XorShift, low_ns: u64, high_ns: u64| low_ns + rng.below(high_ns - low_ns + 1);
            let duration_ns = match (action, target) {
                (FaultAction::Kill | FaultAction::Nan, _) => 0,
                // A plant stall slips its grid by its length: at most 4 % of a second, under the rate rule's 5 %.
                (FaultAction::Stall, ProcessKind::Plant) => between(&mut rng, 5 * NS_PER_MS, 40 * NS_PER_MS),
                (FaultAction::Stall, _) => between(&mut rng, 5 * NS_PER_MS, 150 * NS_PER_MS),
                // Past the controller's wait (observer) or the gate's budget (controller), by up to 3 ms.
                (FaultAction::Late, ProcessKind::Observer) => between(&mut rng, 500 * NS_PER_US, 3 * NS_PER_MS),
                (FaultAction::Late, _) => between(&mut rng, 800 * NS_PER_US, 3 * NS_PER_MS),
            };
            injections.push(Injection { action, target, at_seq, duration_ns });
        }
        Ok(injections)
    }
}

/// One broken invariant: where, which, and what was seen.
#[derive(Debug, Clone, Serialize)]
pub struct Violation {
    /// The cycle, when the invariant is one of a cycle.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seq: Option<u64>,
    pub invariant: &'static str,
    pub what: String,
}

/// One fault's episode, measured and checked.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeCheck {
    pub index: usize,
    pub kind: &'static str,
    pub target: &'static str,
    pub at_s: f64,
    pub at_seq: u64,
    /// Stall or lateness (ms); 0 for kill and nan.
    pub duration_ms: f64,
    pub detect_us: Option<f64>,
    pub hold_us: Option<f64>,
    pub restart_ms: Option<f64>,
    pub resume_ms: Option<f64>,
    pub hold_cycles: u64,
    pub max_error_rad: f64,
    /// `resumed`, `no effect` (the fault changed no cycle: nothing to cover or resume), `not reached` (the run
    /// was stopped before its cycle), or why it was not resumed by policy (`left dead: restart cap`).
    pub outcome: String,
    pub violations: Vec<Violation>,
}

/// One row of the table by kind and target.
#[derive(Debug, Clone, Serialize)]
pub struct KindRow {
    pub kind: &'static str,
    pub target: &'static str,
    pub count: usize,
    pub detected: usize,
    /// Episodes with no broken cover, torque or continuity invariant.
    pub covered: usize,
    pub resumed: usize,
    pub resume_p50_ms: Option<f64>,
    pub resume_max_ms: Option<f64>,
    pub max_error_rad: f64,
    pub violations: usize,
}

/// What a chaos run found.
#[derive(Debug, Clone, Serialize)]
pub struct ChaosReport {
    pub run_dir: PathBuf,
    pub faults: usize,
    pub cycles: u64,
    pub lost_records: u64,
    pub violations: usize,
    /// Invariants broken outside any episode (before the first fault) and by the run as a whole.
    pub run_violations: Vec<Violation>,
    pub table: Vec<KindRow>,
    pub episodes: Vec<EpisodeCheck>,
}

impl ChaosReport {
    pub fn passed(&self) -> bool {
        self.violations == 0
    }
}

/// The columns of telemetry.csv the checks read.
struct Columns {
    seq: usize,
    p: Vec<usize>,
    dp: Vec<usize>,
    tau: Vec<usize>,
    source: usize,
    flags: usize,
    gate_source: usize,
}

impl Columns {
    fn of(header: &str, n: usize) -> Result<Self, ChaosError> {
        let names: Vec<&str> = header.split(',').collect();
        let at = |name: &str| {
            names
                .iter()
                .position(|c| *c == name)
                .ok_or_else(|| ChaosError::Summary(format!("telemetry.csv has no column {name:?}")))
        };
        let joints = |stem: &str| (1..=n).map(|j| at(&format!("{stem}{j}"))).collect::<Result<Vec<_>, _>>();
        Ok(Self {
            seq: at("seq")?,
            p: joints("p")?,
            dp: joints("dp")?,
            tau: joints("tau")?,
            source: at("source")?,
            flags: at("flags")?,
            gate_source: at("gate_source")?,
        })
    }
}

fn is_fallback(source: &str) -> bool {
    source == "repeat_last" || source.starts_with("hold") || source == "plant_watchdog"
}

/// Reads a number the recorder wrote (`NaN`, `inf` included).
fn number(text: &str) -> f64 {
    text.parse().unwrap_or(f64::NAN)
}

/// The per-cycle invariants of one row against its decisions; each broken one is pushed to `out`. A cycle not
/// `completed` (the last of a stopped run) has no report of what the drive applied in it.
#[allow(clippy::too_many_arguments)]
fn check_cycle(
    seq: u64,
    fields: &[&str],
    columns: &Columns,
    decisions: &Decisions,
    limit: &[f64],
    previous: Option<&(u64, Vec<f64>, Vec<f64>)>,
    dt: f64,
    completed: bool,
    out: &mut Vec<Violation>,
) {
    let mut broken = |invariant: &'static str, what: String| out.push(Violation { seq: Some(seq), invariant, what });
    let source = fields[columns.source];
    let gate_source = fields[columns.gate_source];
    let flags: u32 = fields[columns.flags].parse().unwrap_or(0);
    for (joint, (&column, &bound)) in columns.tau.iter().zip(limit).enumerate() {
        let tau = number(fields[column]);
        if !tau.is_finite() || tau.abs() > bound {
            broken("torque", format!("tau{} = {} applied ({source}); limit {bound} N m", joint + 1, fields[column]));
        }
    }
    let has = |bit: u32| decisions.has(bit);
    let command_missing = !has(decided::CONTROLLER_STEPPED) || !has(decided::COMMAND_ON_TIME);
    if command_missing && (!is_fallback(gate_source) || source == "controller") {
        broken(
            "cover",
            format!("u_k did not reach the gate in time, yet the gate's {gate_source} and the drive's {source}"),
        );
    }
    if completed && !has(decided::PLANT_COMMAND_IN_TIME) && !["repeat_last", "plant_watchdog"].contains(&source) {
        broken("cover", format!("the drive had no command in time but applied {source}"));
    }
    if has(decided::NAN_CONTROLLER) && !command_missing && gate_source != "hold_invalid" {
        broken("cover", format!("a NaN torque reached the gate, which gave {gate_source}, not hold_invalid"));
    }
    if has(decided::NAN_PLANT) && (gate_source == "controller" || source == "controller") {
        broken("cover", format!("a NaN state, yet the gate's {gate_source} and the drive's {source}"));
    }
    let degraded = flags & control_core::metrics::FLAG_DEGRADED != 0;
    if has(decided::NAN_OBSERVER) && gate_source == "controller" && !degraded {
        broken("cover", "a NaN estimate, and the controller's command was not flagged degraded".into());
    }
    if let Some((before_seq, p, dp)) = previous.filter(|(s, _, _)| *s + 1 == seq) {
        for (joint, &column) in columns.p.iter().enumerate() {
            let now = number(fields[column]);
            let step = p[joint] + dp[joint] * dt;
            if p[joint].is_finite() && now.is_finite() && now != step {
                broken(
                    "continuity",
                    format!("p{} = {now} is not the Euler step {step} from cycle {before_seq}", joint + 1),
                );
            }
        }
    }
}

/// Checks the run in `dir` (what `supervisor run` wrote with `injections`, in that order) against the
/// invariants of this module.
pub fn check_run(
    dir: &Path,
    scenario: &Scenario,
    injections: &[Injection],
    plan: &ChaosPlan,
) -> Result<ChaosReport, ChaosError> {
    let n = scenario.n_joints;
    let dt = scenario.dt;
    let summary_path = dir.join("summary.json");
    let summary: Value = std::fs::read_to_string(&summary_path)
        .map_err(|e| e.to_string())
        .and_then(|text| serde_json::from_str(&text).map_err(|e| e.to_string()))
        .map_err(|e| ChaosError::Summary(format!("{}: {e}", summary_path.display())))?;
    let faults = summary["faults"].as_array().cloned().unwrap_or_default();
    if faults.len() != injections.len() {
        return Err(ChaosError::Summary(format!(
            "{} lists {} fault episodes for {} injections",
            summary_path.display(),
            faults.len(),
            injections.len()
        )));
    }
    let decisions: RunDecisions = read_decisions(dir)?;
    let header = telemetry_header(n);
    let mut rows = TelemetryRows::open(dir, header.clone())?;
    let header_line = format!("{header}{}", stack_supervisor::stack::recorder::TIMING_HEADER);
    let columns = Columns::of(&header_line, n)?;
    let limit: Vec<f64> = scenario.torque_limit.iter().copied().collect();

    // Per-cycle violations, by the episode they fall in (None: before the first fault).
    let mut by_episode: BTreeMap<Option<usize>, Vec<Violation>> = BTreeMap::new();
    let mut run_violations = Vec::new();
    let mut previous: Option<(u64, Vec<f64>, Vec<f64>)> = None;
    let mut cursor = 0usize;
    let mut cycles = 0u64;
    let mut missing = 0u64;
    let mut expected = 0u64;
    let mut fresh_due: Option<(u64, u64)> = None;
    let mut found = Vec::new();
    // The last cycle of a stopped run has no next state: what the drive applied in it is not known.
    let stopped = summary["stopped"].as_bool().unwrap_or(false);
    let mut next = rows.next_row()?;
    while let Some((line, path, line_number)) = next.take() {
        next = rows.next_row()?;
        let completed = !(stopped && next.is_none());
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() < columns.gate_source + 1 {
            return Err(ChaosError::Summary(format!("{}: line {line_number} is short", path.display())));
        }
        let seq: u64 = fields[columns.seq]
            .parse()
            .map_err(|_| ChaosError::Summary(format!("{}: line {line_number}: bad seq", path.display())))?;
        if seq > expected {
            missing += seq - expected;
        }
        expected = seq + 1;
        cycles += 1;
        while injections.get(cursor).is_some_and(|i| i.at_seq <= seq) {
            cursor += 1;
        }
        let episode = cursor.checked_sub(1);
        let cycle_decisions = decisions.of(seq);
        found.clear();
        check_cycle(seq, &fields, &columns, &cycle_decisions, &limit, previous.as_ref(), dt, completed, &mut found);
        // The observer's estimates fresh again after its restore.
        if cycle_decisions.restores[1].is_some() {
            fresh_due = Some((seq, seq + FRESH_WITHIN_CYCLES));
        }
        if let Some((restored_at, due)) = fresh_due {
            let flags: u32 = fields[columns.flags].parse().unwrap_or(0);
            if fields[columns.gate_source] == "controller" && flags & control_core::metrics::FLAG_DEGRADED == 0 {
                fresh_due = None;
            } else if seq >= due {
                found.push(Violation {
                    seq: Some(seq),
                    invariant: "fresh",
                    what: format!(
                        "no fresh estimate within {FRESH_WITHIN_CYCLES} cycles of the observer's restore at {restored_at}"
                    ),
                });
                fresh_due = None;
            }
        }
        if !found.is_empty() {
            by_episode.entry(episode).or_default().append(&mut found);
        }
        let entry = previous.get_or_insert_with(|| (seq, vec![0.0; n], vec![0.0; n]));
        entry.0 = seq;
        for joint in 0..n {
            entry.1[joint] = number(fields[columns.p[joint]]);
            entry.2[joint] = number(fields[columns.dp[joint]]);
        }
    }
    let lost = summary["lost_cycles"].as_u64().unwrap_or(0).max(missing);
    if lost > 0 {
        run_violations.push(Violation { seq: None, invariant: "lost", what: format!("{lost} cycles not recorded") });
    }
    let non_finite = summary["non_finite_applied"].as_u64().unwrap_or(0);
    if non_finite > 0 {
        run_violations.push(Violation {
            seq: None,
            invariant: "torque",
            what: format!("the plant reports {non_finite} non-finite torques applied"),
        });
    }
    let published = summary["bad_torque_published"].as_u64().unwrap_or(0);
    if published > 0 {
        run_violations.push(Violation {
            seq: None,
            invariant: "torque",
            what: format!("the gate published {published} torques non-finite or over the limit"),
        });
    }
    // Nothing the stack's own processes send is ever malformed or ahead of the clock: such a drop is a forgery
    // that got past the origin check, or a sender that broke the wire's rules.
    for key in ["dropped_malformed", "dropped_future"] {
        let dropped = summary[key].as_u64().unwrap_or(0);
        if dropped > 0 {
            run_violations.push(Violation { seq: None, invariant: "wire", what: format!("{key} = {dropped}") });
        }
    }
    run_violations.extend(check_hostile(dir, plan.hostile_windows, &summary));
    if let Some(verdict) = summary.get("rate_not_held").filter(|v| !v.is_null()) {
        run_violations.push(Violation { seq: None, invariant: "rate", what: format!("the run was ended: {verdict}") });
    }
    run_violations.extend(by_episode.remove(&None).unwrap_or_default());

    let episodes: Vec<EpisodeCheck> = injections
        .iter()
        .zip(&faults)
        .enumerate()
        .map(|(index, (injection, fault))| {
            let mut violations = by_episode.remove(&Some(index)).unwrap_or_default();
            let get = |key: &str| fault.get(key).and_then(Value::as_f64);
            let resume_ms = get("resume_ms");
            let detect_us = get("detect_us");
            let max_error_rad = get("max_error_rad").unwrap_or(f64::NAN);
            let not_resumed = fault.get("not_resumed").and_then(Value::as_str).map(str::to_owned);
            if injection.at_seq < expected && !(max_error_rad <= plan.max_error_rad) {
                violations.push(Violation {
                    seq: None,
                    invariant: "error",
                    what: format!("largest error {max_error_rad:.4e} rad > {} rad", plan.max_error_rad),
                });
            }
            let is_kill = injection.action == FaultAction::Kill;
            // A run stopped early (SIGINT) never reached its last faults: nothing to check.
            let reached = injection.at_seq < expected;
            let outcome = match (resume_ms, not_resumed) {
                _ if !reached => "not reached".to_owned(),
                (Some(ms), _) => {
                    if ms > plan.resume_bound_ms {
                        violations.push(Violation {
                            seq: None,
                            invariant: "resume",
                            what: format!("control resumed {ms:.1} ms after the fault > {} ms", plan.resume_bound_ms),
                        });
                    }
                    "resumed".to_owned()
                }
                (None, Some(policy)) => policy,
                // A kill always disturbs control: it must come back.
                (None, None) if is_kill || detect_us.is_some() => {
                    violations.push(Violation {
                        seq: None,
                        invariant: "resume",
                        what: "control did not resume, and no policy says why".into(),
                    });
                    "not resumed".to_owned()
                }
                (None, None) => "no effect".to_owned(),
            };
            EpisodeCheck {
                index,
                kind: injection.action.name(),
                target: injection.target.as_str(),
                at_s: injection.at_seq as f64 * dt,
                at_seq: injection.at_seq,
                duration_ms: injection.duration_ns as f64 / 1e6,
                detect_us,
                hold_us: get("hold_us"),
                restart_ms: get("restart_ms"),
                resume_ms,
                hold_cycles: fault["hold_cycles"].as_u64().unwrap_or(0),
                max_error_rad,
                outcome,
                violations,
            }
        })
        .collect();
    let violations = run_violations.len() + episodes.iter().map(|e| e.violations.len()).sum::<usize>();
    Ok(ChaosReport {
        run_dir: dir.to_path_buf(),
        faults: injections.len(),
        cycles,
        lost_records: lost,
        violations,
        run_violations,
        table: table(&episodes),
        episodes,
    })
}

/// The episodes by kind and target, in a fixed order.
fn table(episodes: &[EpisodeCheck]) -> Vec<KindRow> {
    let mut rows = Vec::new();
    for kind in ["kill", "stall", "nan", "late"] {
        for target in ["plant", "observer", "controller"] {
            let of: Vec<&EpisodeCheck> = episodes.iter().filter(|e| e.kind == kind && e.target == target).collect();
            if of.is_empty() {
                continue;
            }
            let mut resumes: Vec<f64> = of.iter().filter_map(|e| e.resume_ms).collect();
            resumes.sort_by(f64::total_cmp);
            let cover_broken = |e: &&&EpisodeCheck| {
                e.violations.iter().any(|v| ["cover", "torque", "continuity"].contains(&v.invariant))
            };
            rows.push(KindRow {
                kind,
                target,
                count: of.len(),
                detected: of.iter().filter(|e| e.detect_us.is_some()).count(),
                covered: of.len() - of.iter().filter(cover_broken).count(),
                resumed: resumes.len(),
                resume_p50_ms: (!resumes.is_empty()).then(|| resumes[(resumes.len() - 1) / 2]),
                resume_max_ms: resumes.last().copied(),
                max_error_rad: of.iter().map(|e| e.max_error_rad).fold(0.0, f64::max),
                violations: of.iter().map(|e| e.violations.len()).sum(),
            });
        }
    }
    rows
}

/// Prints the table by kind and target, and every violation.
pub fn print_report(report: &ChaosReport, plan: &ChaosPlan) {
    println!(
        "chaos: {} faults in {:.0} s ({} /min, seed {}), {} cycles checked, {} lost",
        report.faults, plan.duration_s, plan.rate_per_min, plan.seed, report.cycles, report.lost_records
    );
    println!(
        "  {:<6} {:<10} {:>6} {:>7} {:>7} {:>7} {:>12} {:>12} {:>12} {:>10}",
        "kind", "target", "count", "detect", "cover", "resume", "resume p50", "resume max", "max |e|", "violations"
    );
    let ms = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.1} ms"));
    for row in &report.table {
        println!(
            "  {:<6} {:<10} {:>6} {:>7} {:>7} {:>7} {:>12} {:>12} {:>12.3e} {:>10}",
            row.kind,
            row.target,
            row.count,
            row.detected,
            row.covered,
            row.resumed,
            ms(row.resume_p50_ms),
            ms(row.resume_max_ms),
            row.max_error_rad,
            row.violations
        );
    }
    let policies: Vec<&EpisodeCheck> = report.episodes.iter().filter(|e| e.outcome.starts_with("left dead")).collect();
    for e in &policies {
        println!("  episode {} ({}:{} at {:.3} s): not resumed, {}", e.index, e.kind, e.target, e.at_s, e.outcome);
    }
    let shown = 20;
    let all: Vec<(String, &Violation)> = report
        .run_violations
        .iter()
        .map(|v| ("run".to_owned(), v))
        .chain(report.episodes.iter().flat_map(|e| {
            e.violations
                .iter()
                .map(move |v| (format!("episode {} ({}:{} at {:.3} s)", e.index, e.kind, e.target, e.at_s), v))
        }))
        .collect();
    for (place, v) in all.iter().take(shown) {
        let at = v.seq.map_or(String::new(), |s| format!(" cycle {s}:"));
        println!("  VIOLATION {place} {}:{at} {}", v.invariant, v.what);
    }
    if all.len() > shown {
        println!("  ... and {} more (chaos.json)", all.len() - shown);
    }
    println!(
        "chaos: {} ({} violations; bounds: largest error {} rad, resume {} ms)",
        if report.passed() { "PASS" } else { "FAIL" },
        report.violations,
        plan.max_error_rad,
        plan.resume_bound_ms
    );
}

/// Writes chaos.json and chaos-episodes.csv into `dir`.
pub fn write_report(dir: &Path, report: &ChaosReport, plan: &ChaosPlan) -> Result<(), WriteError> {
    let value = json!({
        "passed": report.passed(),
        "seed": plan.seed,
        "duration_s": plan.duration_s,
        "rate_per_min": plan.rate_per_min,
        "kinds": plan.kinds.iter().map(|k| k.name()).collect::<Vec<_>>(),
        "targets": plan.targets.iter().map(|t| t.as_str()).collect::<Vec<_>>(),
        "bounds": { "max_error_rad": plan.max_error_rad, "resume_ms": plan.resume_bound_ms,
                    "fresh_within_cycles": FRESH_WITHIN_CYCLES },
        "report": report,
    });
    stack_supervisor::report::write_json(&dir.join("chaos.json"), &value).map_err(WriteError::file("chaos.json"))?;
    let path = dir.join("chaos-episodes.csv");
    let write = || -> std::io::Result<()> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(&path)?);
        writeln!(
            out,
            "index,kind,target,at_s,duration_ms,detect_us,hold_us,restart_ms,resume_ms,hold_cycles,max_error_rad,outcome,violations"
        )?;
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
        for e in &report.episodes {
            let violations: Vec<String> = e.violations.iter().map(|v| v.invariant.to_owned()).collect();
            writeln!(
                out,
                "{},{},{},{},{},{},{},{},{},{},{},{},{}",
                e.index,
                e.kind,
                e.target,
                e.at_s,
                e.duration_ms,
                opt(e.detect_us),
                opt(e.hold_us),
                opt(e.restart_ms),
                opt(e.resume_ms),
                e.hold_cycles,
                e.max_error_rad,
                e.outcome,
                violations.join(" ")
            )?;
        }
        out.flush()
    };
    write().map_err(WriteError::file("chaos-episodes.csv"))
}

/// Runs the chaos: the scenario of `options` for the plan's duration with the plan's faults, then the checks.
/// The run goes to `dir/run`, the report to `dir`.
pub fn chaos(mut options: StackOptions, plan: &ChaosPlan, dir: &Path) -> Result<ChaosReport, ChaosError> {
    let mut file = options.scenario.file.clone();
    file.run.duration = plan.duration_s;
    let deployment = options.scenario.deployment.clone();
    let mut scenario = Scenario::validate(file)?;
    scenario.deployment = deployment;
    let injections = plan.schedule(scenario.dt)?;
    options.scenario = scenario;
    options.injections = injections.clone();
    options.hostile = plan.hostile(options.scenario.dt)?;
    options.out_dir = dir.join("run");
    std::fs::create_dir_all(&options.out_dir)
        .map_err(|e| ChaosError::Summary(format!("{}: {e}", options.out_dir.display())))?;
    let by_kind = |kind: FaultAction| injections.iter().filter(|i| i.action == kind).count();
    println!(
        "chaos: {} faults over {:.0} s (kill {}, stall {}, nan {}, late {}) on {}, seed {}; the run: {}",
        injections.len(),
        plan.duration_s,
        by_kind(FaultAction::Kill),
        by_kind(FaultAction::Stall),
        by_kind(FaultAction::Nan),
        by_kind(FaultAction::Late),
        plan.targets.iter().map(|t| t.as_str()).collect::<Vec<_>>().join(","),
        plan.seed,
        options.out_dir.display()
    );
    let stop = stack_rt::install_stop_handler()?;
    let run = stack::run_stack(&options, &stop)?;
    let (_summary, verdict) = stack::report::write_stack_outputs(&options, &run)?;
    stack::report::print_report(&options, &run, &verdict, &options.out_dir);
    let report = check_run(&options.out_dir, &options.scenario, &injections, plan)?;
    write_report(dir, &report, plan)?;
    print_report(&report, plan);
    println!("wrote {} (chaos.json, chaos-episodes.csv, run/)", dir.display());
    Ok(report)
}

/// Each hostile window ran its whole length (an injector that lost the run proves nothing), and its samples
/// were dropped as foreign.
fn check_hostile(dir: &Path, windows: u32, summary: &serde_json::Value) -> Vec<Violation> {
    let mut violations = Vec::new();
    let violation = |what: String| Violation { seq: None, invariant: "hostile", what };
    for k in 1..=windows {
        let path = dir.join(format!("hostile-{k}.json"));
        match stack_supervisor::hostile::read_report(&path) {
            Some(report) if report.stopped_early => {
                violations.push(violation(format!("{}: the injector stopped before its window ended", path.display())))
            }
            Some(_) => {}
            None => violations.push(violation(format!("{}: no injector report", path.display()))),
        }
    }
    if windows > 0 && summary["dropped_foreign"].as_u64().unwrap_or(0) == 0 {
        violations.push(violation("no forged sample was dropped as foreign".into()));
    }
    violations
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> ChaosPlan {
        ChaosPlan {
            hostile_windows: 0,
            duration_s: 60.0,
            rate_per_min: 17.0,
            seed: 7,
            targets: vec![ProcessKind::Plant, ProcessKind::Observer, ProcessKind::Controller],
            kinds: vec![FaultAction::Kill, FaultAction::Stall, FaultAction::Nan, FaultAction::Late],
            max_error_rad: 0.05,
            resume_bound_ms: 2000.0,
        }
    }

    #[test]
    fn hostile_windows_are_spread_between_warm_up_and_cool_down() {
        let windows = ChaosPlan { hostile_windows: 2, ..plan() }.hostile(0.001).expect("fits");
        assert_eq!(windows.iter().map(|w| w.at_seq).collect::<Vec<_>>(), [2_000, 30_000]);
        assert!(windows.iter().all(|w| w.duration_ns == 3_000_000_000));
        assert!(plan().hostile(0.001).unwrap().is_empty());
        let crowded = ChaosPlan { hostile_windows: 19, ..plan() };
        assert!(matches!(crowded.hostile(0.001), Err(ChaosError::Hostile { windows: 19, .. })));
    }

    #[test]
    fn the_schedule_is_the_seeds_and_keeps_its_slots() {
        let a = plan().schedule(0.001).expect("schedules");
        assert_eq!(a, plan().schedule(0.001).expect("schedules"), "the same seed, the same faults");
        let other = ChaosPlan { seed: 8, ..plan() };
        assert_ne!(a, other.schedule(0.001).expect("schedules"), "another seed, other faults");
        // 17 per minute over the 56 s between warm-up and cool-down: one per 3.53 s slot.
        assert_eq!(a.len(), 15);
        let slot = (60.0 / 17.0 / 0.001_f64).round() as u64;
        for (k, injection) in a.iter().enumerate() {
            let start = 2000 + k as u64 * slot;
            assert!((start..start + slot / 2).contains(&injection.at_seq), "{k}: {injection:?}");
            assert!(
                !(injection.action == FaultAction::Late && injection.target == ProcessKind::Plant),
                "{injection:?}"
            );
            match injection.action {
                FaultAction::Kill | FaultAction::Nan => assert_eq!(injection.duration_ns, 0),
                FaultAction::Stall => assert!((5 * NS_PER_MS..=150 * NS_PER_MS).contains(&injection.duration_ns)),
                FaultAction::Late => assert!((500 * NS_PER_US..=3 * NS_PER_MS).contains(&injection.duration_ns)),
            }
        }
        // Over many slots every (kind, target) pair the plan allows comes up.
        let long = ChaosPlan { duration_s: 3600.0, ..plan() }.schedule(0.001).expect("schedules");
        assert_eq!(long.len(), 1018, "floor(3596 s / (60 / 17) s)");
        for (kind, target) in plan().pairs() {
            let count = long.iter().filter(|i| i.action == kind && i.target == target).count();
            assert!(count > 1018 / 11 / 2, "{kind:?} {target:?}: {count}");
        }
        assert_eq!(plan().pairs().len(), 11);
    }

    #[test]
    fn bad_plans_are_refused_with_the_flag_named() {
        assert!(matches!(ChaosPlan { duration_s: 3.0, ..plan() }.schedule(0.001), Err(ChaosError::Duration(_))));
        assert!(matches!(
            ChaosPlan { duration_s: f64::INFINITY, ..plan() }.schedule(0.001),
            Err(ChaosError::Duration(_))
        ));
        assert!(matches!(
            ChaosPlan { targets: vec![ProcessKind::Plant], kinds: vec![FaultAction::Late], ..plan() }.schedule(0.001),
            Err(ChaosError::NothingToInject)
        ));
        assert!(matches!(
            ChaosPlan { duration_s: 1e6, rate_per_min: 120.0, ..plan() }.schedule(0.001),
            Err(ChaosError::TooMany { .. })
        ));
        assert_eq!(parse_rate("17").unwrap(), 17.0);
        assert_eq!(parse_rate("17/min").unwrap(), 17.0);
        assert_eq!(parse_rate("1/s").unwrap(), 60.0);
        for bad in ["0", "-3", "fast", "1000/min", "NaN"] {
            let message = parse_rate(bad).unwrap_err().to_string();
            assert!(message.contains("--rate") && message.contains(bad), "{message}");
        }
        assert_eq!(parse_targets("plant,controller").unwrap(), vec![ProcessKind::Plant, ProcessKind::Controller]);
        assert!(parse_targets("plant,arm").unwrap_err().to_string().contains("plant,arm"));
        assert_eq!(parse_kinds("kill,late").unwrap(), vec![FaultAction::Kill, FaultAction::Late]);
        assert!(parse_kinds("kill,,nan").is_err());
    }

    fn columns() -> (Columns, Vec<String>) {
        let header = "seq,p1,dp1,tau1,source,flags,gate_source";
        (Columns::of(header, 1).expect("columns"), header.split(',').map(str::to_owned).collect())
    }

    fn cycle(fields: &[&str], decisions: Decisions, previous: Option<&(u64, Vec<f64>, Vec<f64>)>) -> Vec<Violation> {
        let (columns, _) = columns();
        let mut out = Vec::new();
        check_cycle(fields[0].parse().unwrap(), fields, &columns, &decisions, &[10.0], previous, 0.001, true, &mut out);
        out
    }

    /// Each per-cycle invariant fails on the record that breaks it, and only on that one.
    #[test]
    fn each_cycle_invariant_catches_what_breaks_it() {
        let nominal = Decisions::NOMINAL;
        let with = |clear: u32, set: u32| Decisions { bits: (decided::NOMINAL & !clear) | set, restores: [None; 3] };
        // 1 + 1000 x 0.001 is 2 exactly in floating point.
        let before = (4, vec![1.0], vec![1000.0]);
        let good = ["5", "2", "2.0", "3.0", "controller", "0", "controller"];
        assert!(cycle(&good, nominal, Some(&before)).is_empty());
        // Torque: non-finite, or over the limit.
        let names = |v: &[Violation]| v.iter().map(|v| v.invariant).collect::<Vec<_>>();
        assert_eq!(
            names(&cycle(&["5", "1.002", "2.0", "NaN", "controller", "0", "controller"], nominal, None)),
            ["torque"]
        );
        assert_eq!(
            names(&cycle(&["5", "1.002", "2.0", "-10.5", "controller", "0", "controller"], nominal, None)),
            ["torque"]
        );
        // Cover: a late command applied; the same covered by the repeat is fine.
        let late = with(decided::COMMAND_ON_TIME, 0);
        assert_eq!(names(&cycle(&good, late, None)), ["cover"]);
        assert!(cycle(&["5", "1.002", "2.0", "3.0", "repeat_last", "0", "repeat_last"], late, None).is_empty());
        // A NaN torque must be held on as invalid.
        let nan = with(0, decided::NAN_CONTROLLER);
        assert_eq!(names(&cycle(&["5", "1", "2", "0", "hold_deadline", "0", "hold_deadline"], nan, None)), ["cover"]);
        assert!(cycle(&["5", "1", "2", "0", "hold_invalid", "0", "hold_invalid"], nan, None).is_empty());
        // A NaN estimate used as fresh.
        let nan_estimate = with(0, decided::NAN_OBSERVER);
        assert_eq!(names(&cycle(&good, nan_estimate, None)), ["cover"]);
        let degraded = control_core::metrics::FLAG_DEGRADED.to_string();
        assert!(
            cycle(&["5", "1.002", "2.0", "3.0", "controller", &degraded, "controller"], nan_estimate, None).is_empty()
        );
        // A drive without its command must fall back itself.
        let drive = with(decided::PLANT_COMMAND_IN_TIME, 0);
        assert_eq!(names(&cycle(&good, drive, None)), ["cover"]);
        // Continuity: p5 = p4 + dt dp4 exactly; a jump fails, a gap in the seqs is not compared.
        assert_eq!(
            names(&cycle(&["5", "2.0000001", "2.0", "3.0", "controller", "0", "controller"], nominal, Some(&before))),
            ["continuity"]
        );
        assert!(cycle(&["7", "1.5", "2.0", "3.0", "controller", "0", "controller"], nominal, Some(&before)).is_empty());
    }
}
