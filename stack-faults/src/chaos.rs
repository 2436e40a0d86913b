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

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use control_core::metrics::CycleRecord;
use control_core::replay::{decided, Decisions};
use control_core::safety::CommandSource;
use control_core::MAX_JOINTS;
use control_scenario::scenario::{FrictionModel, Scenario, ScenarioLoadError};
use ipc_types::ProcessKind;
use serde::Serialize;
use serde_json::{json, Value};
use stack_analysis::summary::WriteError;
use stack_rt::{StopSignalCreateError, NS_PER_MS, NS_PER_US};
use stack_supervisor::stack::inject::{FaultAction, Injection, MAX_INJECTIONS};
use stack_supervisor::stack::{self, CycleWatch, EpisodeMeasures, FaultEpisode, StackError, StackOptions, Watch};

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
    #[serde(flatten)]
    pub measures: EpisodeMeasures,
    /// `resumed`, `no effect` (the fault changed no cycle: nothing to cover or resume), `not reached` (the run
    /// was stopped before its cycle), or why it was not resumed by policy (`left dead: restart cap`).
    pub outcome: String,
    pub violations: Vec<Violation>,
}

/// One hostile window, checked: its cycles against the per-cycle invariants (their violations also count against
/// the fault episode they fall in), and its injector against its own report.
#[derive(Debug, Clone, Serialize)]
pub struct HostileCheck {
    /// 1-based, as the injector's report `hostile-K.json` is numbered.
    pub window: usize,
    pub at_s: f64,
    pub duration_s: f64,
    /// Cycles of the window checked, and the per-cycle invariants broken in them.
    pub cycles: u64,
    pub cycle_violations: usize,
    /// Forged samples its injector sent, from its report.
    pub sent: Option<u64>,
    /// The window's own violations: no report, or an injector that stopped before its window ended.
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
    pub hostile: Vec<HostileCheck>,
}

impl ChaosReport {
    pub fn passed(&self) -> bool {
        self.violations == 0
    }
}

/// One cycle as the invariants read it.
#[derive(Debug, Clone, Copy)]
struct Cycle {
    seq: u64,
    position: [f64; MAX_JOINTS],
    velocity: [f64; MAX_JOINTS],
    /// What the drive applied over the cycle.
    torque: [f64; MAX_JOINTS],
    source: CommandSource,
    /// What the gate decided (none if the gate never decided, e.g. the last cycle of a stopped run).
    gate_source: Option<CommandSource>,
    flags: u32,
    decisions: Decisions,
}

impl Cycle {
    fn of(record: &CycleRecord, gate_source: Option<CommandSource>, decisions: &Decisions) -> Self {
        let array = |v: &control_core::Joints| std::array::from_fn(|j| v[j]);
        Self {
            seq: record.seq,
            position: array(&record.state.position),
            velocity: array(&record.state.velocity),
            torque: array(&record.torque),
            source: record.source,
            gate_source,
            flags: record.flags,
            decisions: *decisions,
        }
    }
}

fn name(source: Option<CommandSource>) -> &'static str {
    source.map_or("no decision", CommandSource::name)
}

/// The per-cycle invariants of one cycle; each broken one is pushed to `out`. `previous` is the cycle recorded
/// before it. A cycle not `completed` (the last of a stopped run, or one whose next record was lost) has no report of
/// what the drive applied in it.
fn check_cycle(
    cycle: &Cycle,
    previous: Option<&Cycle>,
    limit: &[f64],
    (dt, friction): (f64, FrictionModel),
    completed: bool,
    out: &mut Vec<Violation>,
) {
    let seq = cycle.seq;
    let mut broken = |invariant: &'static str, what: String| out.push(Violation { seq: Some(seq), invariant, what });
    let source = cycle.source;
    let gate = cycle.gate_source;
    for (joint, (&tau, &bound)) in cycle.torque.iter().zip(limit).enumerate() {
        if !tau.is_finite() || tau.abs() > bound {
            broken("torque", format!("tau{} = {tau} applied ({}); limit {bound} N m", joint + 1, source.name()));
        }
    }
    let has = |bit: u32| cycle.decisions.has(bit);
    let command_missing = !has(decided::CONTROLLER_STEPPED) || !has(decided::COMMAND_ON_TIME);
    let gate_fell_back = gate.is_some_and(CommandSource::is_fallback);
    if command_missing && (!gate_fell_back || source == CommandSource::Controller) {
        broken(
            "cover",
            format!(
                "u_k did not reach the gate in time, yet the gate's {} and the drive's {}",
                name(gate),
                source.name()
            ),
        );
    }
    if completed
        && !has(decided::PLANT_COMMAND_IN_TIME)
        && !matches!(source, CommandSource::RepeatLast | CommandSource::PlantWatchdog)
    {
        broken("cover", format!("the drive had no command in time but applied {}", source.name()));
    }
    if has(decided::NAN_CONTROLLER) && !command_missing && gate != Some(CommandSource::HoldInvalid) {
        broken("cover", format!("a NaN torque reached the gate, which gave {}, not hold_invalid", name(gate)));
    }
    if has(decided::NAN_PLANT) && (gate == Some(CommandSource::Controller) || source == CommandSource::Controller) {
        broken("cover", format!("a NaN state, yet the gate's {} and the drive's {}", name(gate), source.name()));
    }
    let degraded = cycle.flags & control_core::metrics::FLAG_DEGRADED != 0;
    if has(decided::NAN_OBSERVER) && gate == Some(CommandSource::Controller) && !degraded {
        broken("cover", "a NaN estimate, and the controller's command was not flagged degraded".into());
    }
    if let Some(before) = previous.filter(|b| b.seq + 1 == seq) {
        for joint in 0..limit.len() {
            let (now, from) = (cycle.position[joint], before.position[joint]);
            // The plant's step: explicit Euler with Table 3's friction, semi-implicit (the new velocity) with
            // friction that sticks.
            let rate = match friction {
                FrictionModel::Sign => before.velocity[joint],
                FrictionModel::Stick => cycle.velocity[joint],
            };
            let step = from + rate * dt;
            if from.is_finite() && now.is_finite() && now != step {
                broken(
                    "continuity",
                    format!("p{} = {now} is not the Euler step {step} from cycle {}", joint + 1, before.seq),
                );
            }
        }
    }
}

/// Where the watch writes what it finds as the run goes on.
pub type WatchLog = Box<dyn FnMut(&str) + Send>;

/// The chaos invariants, checked while the run goes on: each cycle as soon as its decisions are final, each
/// episode as soon as it ended and its cycles are checked. What it finds is written to its log at once (every
/// violation, up to [`WATCH_SHOWN`], and one line per episode); [`ChaosWatch::finish`] adds the run's own
/// invariants and builds the report.
pub struct ChaosWatch {
    injections: Vec<Injection>,
    plan: ChaosPlan,
    dt: f64,
    /// Which step the plant takes (see `check_cycle`'s continuity).
    friction: FrictionModel,
    limit: Vec<f64>,
    /// The newest cycle, checked when the next one comes (or at the end): whether the drive's report of it is
    /// complete depends on whether the run went on.
    held: Option<Cycle>,
    /// The cycle before `held`.
    previous: Option<Cycle>,
    /// The injections begun by the cycles checked so far.
    cursor: usize,
    /// A restored observer's deadline for fresh estimates: (restored at, due).
    fresh_due: Option<(u64, u64)>,
    cycles: u64,
    missing: u64,
    /// The seq after the newest cycle checked.
    expected: u64,
    /// Per-cycle violations before the first fault.
    before_faults: Vec<Violation>,
    /// Each episode's violations, its measures once it ended (with the seq it ended in), and whether it was told.
    violations: Vec<Vec<Violation>>,
    measured: Vec<Option<(FaultEpisode, u64)>>,
    checked: Vec<Option<EpisodeCheck>>,
    /// The hostile windows as cycle ranges, their checks so far, and how many were told.
    hostile_windows: Vec<std::ops::Range<u64>>,
    hostile: Vec<HostileCheck>,
    hostile_told: usize,
    /// Episodes told, in order.
    told: usize,
    shown: usize,
    found: Vec<Violation>,
    log: WatchLog,
}

/// Violations written to the log as they are found; the rest are counted, and all are in chaos.json.
pub const WATCH_SHOWN: usize = 20;

impl ChaosWatch {
    pub fn new(
        scenario: &Scenario,
        injections: &[Injection],
        hostile: &[stack::inject::HostileWindow],
        plan: &ChaosPlan,
        log: WatchLog,
    ) -> Self {
        let dt = scenario.dt;
        let cycles_of = |ns: u64| (ns as f64 / 1e9 / dt).round() as u64;
        let hostile_windows: Vec<std::ops::Range<u64>> =
            hostile.iter().map(|w| w.at_seq..w.at_seq + cycles_of(w.duration_ns)).collect();
        let hostile = hostile
            .iter()
            .enumerate()
            .map(|(k, w)| HostileCheck {
                window: k + 1,
                at_s: w.at_seq as f64 * dt,
                duration_s: w.duration_ns as f64 / 1e9,
                cycles: 0,
                cycle_violations: 0,
                sent: None,
                violations: Vec::new(),
            })
            .collect();
        Self {
            hostile_windows,
            hostile,
            hostile_told: 0,
            injections: injections.to_vec(),
            plan: plan.clone(),
            dt: scenario.dt,
            friction: scenario.uncertainty.friction_model,
            limit: scenario.torque_limit.iter().copied().collect(),
            held: None,
            previous: None,
            cursor: 0,
            fresh_due: None,
            cycles: 0,
            missing: 0,
            expected: 0,
            before_faults: Vec::new(),
            violations: vec![Vec::new(); injections.len()],
            measured: vec![None; injections.len()],
            checked: vec![None; injections.len()],
            told: 0,
            shown: 0,
            found: Vec::new(),
            log,
        }
    }

    fn label(&self, index: usize) -> String {
        let i = &self.injections[index];
        format!("episode {index} ({}:{} at {:.3} s)", i.action.name(), i.target.as_str(), i.at_seq as f64 * self.dt)
    }

    /// Files the violations just found under the episode their cycle falls in, and writes them to the log.
    fn file(&mut self, episode: Option<usize>) {
        for violation in std::mem::take(&mut self.found) {
            if self.shown < WATCH_SHOWN {
                let place = episode.map_or("run".to_owned(), |index| self.label(index));
                let at = violation.seq.map_or(String::new(), |s| format!(" cycle {s}:"));
                (self.log)(&format!("chaos: VIOLATION {place} {}:{at} {}", violation.invariant, violation.what));
            } else if self.shown == WATCH_SHOWN {
                (self.log)("chaos: further violations are counted in chaos.json");
            }
            self.shown += 1;
            match episode {
                // An episode already told takes what its later cycles break into its check.
                Some(index) if index < self.told => {
                    if let Some(check) = self.checked[index].as_mut() {
                        check.violations.push(violation);
                    }
                }
                Some(index) => self.violations[index].push(violation),
                None => self.before_faults.push(violation),
            }
        }
    }

    /// Checks `cycle` now that the next one came (`completed`) or the run ended.
    fn check(&mut self, cycle: Cycle, completed: bool) {
        let seq = cycle.seq;
        if seq > self.expected {
            self.missing += seq - self.expected;
        }
        self.expected = seq + 1;
        self.cycles += 1;
        while self.injections.get(self.cursor).is_some_and(|i| i.at_seq <= seq) {
            self.cursor += 1;
        }
        let episode = self.cursor.checked_sub(1);
        let mut found = std::mem::take(&mut self.found);
        check_cycle(&cycle, self.previous.as_ref(), &self.limit, (self.dt, self.friction), completed, &mut found);
        // The observer's estimates fresh again after its restore.
        if cycle.decisions.restores[1].is_some() {
            self.fresh_due = Some((seq, seq + FRESH_WITHIN_CYCLES));
        }
        if let Some((restored_at, due)) = self.fresh_due {
            if cycle.gate_source == Some(CommandSource::Controller)
                && cycle.flags & control_core::metrics::FLAG_DEGRADED == 0
            {
                self.fresh_due = None;
            } else if seq >= due {
                found.push(Violation {
                    seq: Some(seq),
                    invariant: "fresh",
                    what: format!(
                        "no fresh estimate within {FRESH_WITHIN_CYCLES} cycles of the observer's restore at {restored_at}"
                    ),
                });
                self.fresh_due = None;
            }
        }
        for (window, range) in self.hostile.iter_mut().zip(&self.hostile_windows) {
            if range.contains(&seq) {
                window.cycles += 1;
                window.cycle_violations += found.len();
            }
        }
        self.found = found;
        self.file(episode);
        self.previous = Some(cycle);
        self.tell_ready(false);
    }

    /// Judges and tells, in order, every episode that ended and whose cycles are all checked, and every hostile
    /// window whose cycles are.
    fn tell_ready(&mut self, run_ended: bool) {
        while self.hostile_told < self.hostile.len()
            && (run_ended || self.expected >= self.hostile_windows[self.hostile_told].end)
        {
            let w = &self.hostile[self.hostile_told];
            let line = format!(
                "chaos: hostile window {} ({:.3} s + {:.3} s): {} cycles, {} per-cycle violations in them: {}",
                w.window,
                w.at_s,
                w.duration_s,
                w.cycles,
                w.cycle_violations,
                if w.cycle_violations == 0 { "ok" } else { "broken" }
            );
            (self.log)(&line);
            self.hostile_told += 1;
        }
        while self.told < self.injections.len() {
            let index = self.told;
            if !run_ended {
                // Told once it ended and its cycles up to its end are checked (a violation in a later cycle before
                // the next injection still counts against it, and is written when found).
                let Some((_, end_seq)) = &self.measured[index] else { break };
                if self.expected <= *end_seq {
                    break;
                }
            }
            let check = self.judge(index);
            let resume = check.measures.resume_ms.map_or(String::new(), |ms| format!(" in {ms:.1} ms"));
            let verdict = if check.violations.is_empty() {
                "ok".to_owned()
            } else {
                format!("{} violations", check.violations.len())
            };
            let line = format!(
                "chaos: {}: {}{resume}, largest error {:.2e} rad: {verdict}",
                self.label(index),
                check.outcome,
                check.measures.max_error_rad
            );
            (self.log)(&line);
            self.checked[index] = Some(check);
            self.told += 1;
        }
    }

    /// The episode's own invariants (error, resume) on its measures, with its cycles' violations.
    fn judge(&mut self, index: usize) -> EpisodeCheck {
        let injection = self.injections[index];
        let plan = &self.plan;
        let fault = match &self.measured[index] {
            Some((fault, _)) => fault.clone(),
            // Never measured: the recorder did not get to it.
            None => FaultEpisode::unmeasured(
                injection.action.name(),
                injection.target.as_str(),
                injection.at_seq as f64 * self.dt,
            ),
        };
        let mut violations = std::mem::take(&mut self.violations[index]);
        let reached = injection.at_seq < self.expected;
        let max_error_rad = fault.measures.max_error_rad;
        if reached && !(max_error_rad <= plan.max_error_rad) {
            violations.push(Violation {
                seq: None,
                invariant: "error",
                what: format!("largest error {max_error_rad:.4e} rad > {} rad", plan.max_error_rad),
            });
        }
        let is_kill = injection.action == FaultAction::Kill;
        let outcome = match (fault.measures.resume_ms, fault.not_resumed.clone()) {
            // A run stopped early (SIGINT) never reached its last faults: nothing to check.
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
            (None, None) if is_kill || fault.measures.detect_us.is_some() => {
                violations.push(Violation {
                    seq: None,
                    invariant: "resume",
                    what: "control did not resume, and no policy says why".into(),
                });
                "not resumed".to_owned()
            }
            (None, None) => "no effect".to_owned(),
        };
        for violation in violations.iter().filter(|v| v.seq.is_none()) {
            if self.shown < WATCH_SHOWN {
                let line =
                    format!("chaos: VIOLATION {} {}: {}", self.label(index), violation.invariant, violation.what);
                (self.log)(&line);
            }
            self.shown += 1;
        }
        EpisodeCheck {
            index,
            kind: injection.action.name(),
            target: injection.target.as_str(),
            at_s: injection.at_seq as f64 * self.dt,
            at_seq: injection.at_seq,
            duration_ms: injection.duration_ns as f64 / 1e6,
            measures: fault.measures,
            outcome,
            violations,
        }
    }

    /// Ends the watch after the run: checks the last cycle (`stopped`: the run was stopped, so what the drive
    /// applied in its last cycle is not known), tells the episodes left, and adds the run's invariants from its
    /// summary (`dir/summary.json`) and the hostile injectors' reports.
    pub fn finish(&mut self, dir: &Path, stopped: bool) -> Result<ChaosReport, ChaosError> {
        if let Some(last) = self.held.take() {
            self.check(last, !stopped);
        }
        self.tell_ready(true);
        let summary_path = dir.join("summary.json");
        let summary: Value = std::fs::read_to_string(&summary_path)
            .map_err(|e| e.to_string())
            .and_then(|text| serde_json::from_str(&text).map_err(|e| e.to_string()))
            .map_err(|e| ChaosError::Summary(format!("{}: {e}", summary_path.display())))?;
        let mut run_violations = Vec::new();
        let mut broken =
            |invariant: &'static str, what: String| run_violations.push(Violation { seq: None, invariant, what });
        let count = |key: &str| summary[key].as_u64().unwrap_or(0);
        let lost = count("lost_cycles").max(self.missing);
        if lost > 0 {
            broken("lost", format!("{lost} cycles not recorded"));
        }
        let non_finite = count("non_finite_applied");
        if non_finite > 0 {
            broken("torque", format!("the plant reports {non_finite} non-finite torques applied"));
        }
        let published = count("bad_torque_published");
        if published > 0 {
            broken("torque", format!("the gate published {published} torques non-finite or over the limit"));
        }
        // Nothing the stack's own processes send is ever malformed or ahead of the clock: such a drop is a forgery
        // that got past the origin check, or a sender that broke the wire's rules.
        for key in ["dropped_malformed", "dropped_future"] {
            let dropped = count(key);
            if dropped > 0 {
                broken("wire", format!("{key} = {dropped}"));
            }
        }
        for window in &mut self.hostile {
            check_hostile_window(dir, window);
        }
        if !self.hostile.is_empty() && count("dropped_foreign") == 0 {
            run_violations.push(Violation {
                seq: None,
                invariant: "hostile",
                what: "no forged sample was dropped as foreign".into(),
            });
        }
        if let Some(verdict) = summary.get("rate_not_held").filter(|v| !v.is_null()) {
            run_violations.push(Violation {
                seq: None,
                invariant: "rate",
                what: format!("the run was ended: {verdict}"),
            });
        }
        run_violations.append(&mut self.before_faults);
        let episodes: Vec<EpisodeCheck> = self.checked.iter_mut().filter_map(Option::take).collect();
        let hostile = std::mem::take(&mut self.hostile);
        let violations = run_violations.len()
            + episodes.iter().map(|e| e.violations.len()).sum::<usize>()
            + hostile.iter().map(|h| h.violations.len()).sum::<usize>();
        Ok(ChaosReport {
            run_dir: dir.to_path_buf(),
            faults: self.injections.len(),
            cycles: self.cycles,
            lost_records: lost,
            violations,
            run_violations,
            table: table(&episodes),
            episodes,
            hostile,
        })
    }
}

impl CycleWatch for ChaosWatch {
    fn cycle(&mut self, record: &CycleRecord, gate_source: Option<CommandSource>, decisions: &Decisions) {
        let cycle = Cycle::of(record, gate_source, decisions);
        let seq = cycle.seq;
        if let Some(before) = self.held.replace(cycle) {
            // The drive's report of a cycle comes with the next state: lost with the next record, it is unknown.
            self.check(before, seq == before.seq + 1);
        }
    }

    fn episode_ended(&mut self, index: usize, episode: &FaultEpisode, end_seq: u64) {
        if let Some(slot) = self.measured.get_mut(index).filter(|slot| slot.is_none()) {
            *slot = Some((episode.clone(), end_seq));
            self.tell_ready(false);
        }
    }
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
            let mut resumes: Vec<f64> = of.iter().filter_map(|e| e.measures.resume_ms).collect();
            resumes.sort_by(f64::total_cmp);
            let cover_broken = |e: &&&EpisodeCheck| {
                e.violations.iter().any(|v| ["cover", "torque", "continuity"].contains(&v.invariant))
            };
            rows.push(KindRow {
                kind,
                target,
                count: of.len(),
                detected: of.iter().filter(|e| e.measures.detect_us.is_some()).count(),
                covered: of.len() - of.iter().filter(cover_broken).count(),
                resumed: resumes.len(),
                resume_p50_ms: (!resumes.is_empty()).then(|| resumes[(resumes.len() - 1) / 2]),
                resume_max_ms: resumes.last().copied(),
                max_error_rad: of.iter().map(|e| e.measures.max_error_rad).fold(0.0, f64::max),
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
    if !report.hostile.is_empty() {
        let sent: u64 = report.hostile.iter().filter_map(|h| h.sent).sum();
        let broken: usize = report.hostile.iter().map(|h| h.cycle_violations).sum();
        println!(
            "  hostile: {} windows, {sent} forged samples sent, {broken} per-cycle violations in their cycles",
            report.hostile.len()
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
        .chain(report.hostile.iter().flat_map(|h| {
            h.violations.iter().map(move |v| (format!("hostile window {} (at {:.3} s)", h.window, h.at_s), v))
        }))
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
    stack_analysis::summary::write_json(&dir.join("chaos.json"), &value).map_err(WriteError::file("chaos.json"))?;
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
                opt(e.measures.detect_us),
                opt(e.measures.hold_us),
                opt(e.measures.restart_ms),
                opt(e.measures.resume_ms),
                e.measures.hold_cycles,
                e.measures.max_error_rad,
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
    // A live status line on the terminal is cleared first; it is redrawn below the line at its next update.
    let live_line = options.live_line;
    let log: WatchLog = Box::new(move |line: &str| {
        if live_line {
            eprint!("\r\x1b[2K");
        }
        println!("{line}");
    });
    let watch = Arc::new(Mutex::new(ChaosWatch::new(&options.scenario, &injections, &options.hostile, plan, log)));
    options.watch = Some(Watch(watch.clone()));
    let stop = stack_rt::install_stop_handler()?;
    let run = stack::run_stack(&options, &stop)?;
    let (_summary, verdict) = stack_analysis::run_report::write_stack_outputs(&options, &run)?;
    stack_analysis::run_report::print_report(&options, &run, &verdict, &options.out_dir);
    let report = watch
        .lock()
        .map_err(|_| ChaosError::Summary("the watch panicked".into()))?
        .finish(&options.out_dir, run.stopped)?;
    write_report(dir, &report, plan)?;
    print_report(&report, plan);
    println!("wrote {} (chaos.json, chaos-episodes.csv, run/)", dir.display());
    Ok(report)
}

/// A hostile window's injector ran its whole window (one that lost the run proves nothing), as its report says.
fn check_hostile_window(dir: &Path, window: &mut HostileCheck) {
    let path = dir.join(format!("hostile-{}.json", window.window));
    let violation = |what: String| Violation { seq: None, invariant: "hostile", what };
    match crate::hostile::read_report(&path) {
        Some(report) => {
            window.sent = Some(report.total);
            if report.stopped_early {
                window
                    .violations
                    .push(violation(format!("{}: the injector stopped before its window ended", path.display())));
            }
        }
        None => window.violations.push(violation(format!("{}: no injector report", path.display()))),
    }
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

    /// A cycle of a one-joint arm: seq, p, p', torque applied, the drive's and the gate's sources, flags.
    fn row(seq: u64, p: f64, dp: f64, tau: f64, source: &str, gate: &str, flags: u32, decisions: Decisions) -> Cycle {
        let code = |name: &str| *CommandSource::ALL.iter().find(|s| s.name() == name).expect(name);
        let one = |v: f64| std::array::from_fn(|j| if j == 0 { v } else { 0.0 });
        Cycle {
            seq,
            position: one(p),
            velocity: one(dp),
            torque: one(tau),
            source: code(source),
            gate_source: Some(code(gate)),
            flags,
            decisions,
        }
    }

    fn names(cycle: &Cycle, previous: Option<&Cycle>) -> Vec<&'static str> {
        let mut out = Vec::new();
        check_cycle(cycle, previous, &[10.0], (0.001, FrictionModel::Sign), true, &mut out);
        out.iter().map(|v| v.invariant).collect()
    }

    /// Each per-cycle invariant fails on the cycle that breaks it, and only on that one.
    #[test]
    fn each_cycle_invariant_catches_what_breaks_it() {
        let nominal = Decisions::NOMINAL;
        let with = |clear: u32, set: u32| Decisions { bits: (decided::NOMINAL & !clear) | set, restores: [None; 3] };
        let controller = |seq, p, tau, decisions| row(seq, p, 2.0, tau, "controller", "controller", 0, decisions);
        // 1 + 1000 x 0.001 is 2 exactly in floating point.
        let before = row(4, 1.0, 1000.0, 0.0, "controller", "controller", 0, nominal);
        let good = controller(5, 2.0, 3.0, nominal);
        assert!(names(&good, Some(&before)).is_empty());
        // Torque: non-finite, or over the limit.
        assert_eq!(names(&controller(5, 1.0, f64::NAN, nominal), None), ["torque"]);
        assert_eq!(names(&controller(5, 1.0, -10.5, nominal), None), ["torque"]);
        // Cover: a late command applied; the same covered by the repeat is fine.
        let late = with(decided::COMMAND_ON_TIME, 0);
        assert_eq!(names(&controller(5, 2.0, 3.0, late), None), ["cover"]);
        assert!(names(&row(5, 1.0, 2.0, 3.0, "repeat_last", "repeat_last", 0, late), None).is_empty());
        // A NaN torque must be held on as invalid.
        let nan = with(0, decided::NAN_CONTROLLER);
        assert_eq!(names(&row(5, 1.0, 2.0, 0.0, "hold_deadline", "hold_deadline", 0, nan), None), ["cover"]);
        assert!(names(&row(5, 1.0, 2.0, 0.0, "hold_invalid", "hold_invalid", 0, nan), None).is_empty());
        // A NaN estimate used as fresh.
        let nan_estimate = with(0, decided::NAN_OBSERVER);
        assert_eq!(names(&controller(5, 2.0, 3.0, nan_estimate), None), ["cover"]);
        let degraded = control_core::metrics::FLAG_DEGRADED;
        assert!(names(&row(5, 1.0, 2.0, 3.0, "controller", "controller", degraded, nan_estimate), None).is_empty());
        // A drive without its command must fall back itself.
        let drive = with(decided::PLANT_COMMAND_IN_TIME, 0);
        assert_eq!(names(&controller(5, 2.0, 3.0, drive), None), ["cover"]);
        // Continuity: p5 = p4 + dt dp4 exactly; a jump fails, a gap in the seqs is not compared.
        assert_eq!(names(&controller(5, 2.0000001, 3.0, nominal), Some(&before)), ["continuity"]);
        // With friction that sticks the step takes the new velocity: 1 + 0.001 x 1000 from the cycle itself.
        let mut out = Vec::new();
        let stick = row(5, 2.0, 1000.0, 3.0, "controller", "controller", 0, nominal);
        let slow = row(4, 1.0, 2.0, 0.0, "controller", "controller", 0, nominal);
        check_cycle(&stick, Some(&slow), &[10.0], (0.001, FrictionModel::Stick), true, &mut out);
        assert!(out.is_empty(), "{:?}", out.iter().map(|v| v.invariant).collect::<Vec<_>>());
        check_cycle(&stick, Some(&slow), &[10.0], (0.001, FrictionModel::Sign), true, &mut out);
        assert_eq!(out.iter().map(|v| v.invariant).collect::<Vec<_>>(), ["continuity"]);
        assert!(names(&controller(7, 1.5, 3.0, nominal), Some(&before)).is_empty());
    }

    fn record(seq: u64, source: CommandSource, tau: f64) -> CycleRecord {
        let mut record = CycleRecord::zeroed(seq, seq as f64 * 0.001, source);
        record.torque[0] = tau;
        record
    }

    fn episode(resume_ms: Option<f64>, max_error_rad: f64) -> FaultEpisode {
        FaultEpisode {
            measures: EpisodeMeasures {
                detect_us: Some(500.0),
                hold_us: Some(600.0),
                restart_ms: Some(50.0),
                resume_ms,
                hold_cycles: 3,
                max_error_rad,
            },
            ..FaultEpisode::unmeasured("kill", "controller", 1.0)
        }
    }

    /// The watch writes a violation when the cycle that breaks it is checked, and an episode's verdict as soon as
    /// it ended and its cycles are checked: during the run, not after it.
    #[test]
    fn the_watch_tells_violations_and_episodes_as_they_happen() {
        let lines = Arc::new(Mutex::new(Vec::<String>::new()));
        let sink = Arc::clone(&lines);
        let log: WatchLog = Box::new(move |line: &str| sink.lock().unwrap().push(line.to_owned()));
        let scenario = Scenario::preset("paper").expect("the paper's");
        let kill =
            |at_seq| Injection { action: FaultAction::Kill, target: ProcessKind::Controller, at_seq, duration_ns: 0 };
        let hostile = [stack::inject::HostileWindow { at_seq: 5, duration_ns: 10_000_000 }];
        let mut watch = ChaosWatch::new(&scenario, &[kill(10), kill(30)], &hostile, &plan(), log);
        let limit = scenario.torque_limit[0];
        let taken = |lines: &Arc<Mutex<Vec<String>>>| lines.lock().unwrap().len();
        for seq in 0..20u64 {
            let (source, tau) =
                if seq == 12 { (CommandSource::Controller, 2.0 * limit) } else { (CommandSource::Controller, 0.0) };
            watch.cycle(&record(seq, source, tau), Some(source), &Decisions::NOMINAL);
        }
        // Cycle 12's torque broke the limit: written when cycle 13 came, before the run ends. The hostile window
        // over cycles 5-14 is told once they are checked, with that violation in it.
        let written = lines.lock().unwrap().clone();
        assert_eq!(written.len(), 2, "{written:?}");
        assert!(
            written[0].contains("VIOLATION episode 0")
                && written[0].contains("torque:")
                && written[0].contains("cycle 12"),
            "{written:?}"
        );
        assert_eq!(
            written[1],
            "chaos: hostile window 1 (0.005 s + 0.010 s): 10 cycles, 1 per-cycle violations in them: broken"
        );
        // The first episode ended at cycle 15 and was resumed in 40 ms: told at once.
        watch.episode_ended(0, &episode(Some(40.0), 0.01), 15);
        assert_eq!(taken(&lines), 3);
        assert!(lines.lock().unwrap()[2].contains("episode 0 (kill:controller at 0.010 s): resumed in 40.0 ms"));
        // The second ends at cycle 35, unresumed and over the error bound, and is told only once cycle 35 is checked.
        watch.episode_ended(1, &episode(None, 0.5), 35);
        for seq in 20..36u64 {
            watch.cycle(
                &record(seq, CommandSource::Controller, 0.0),
                Some(CommandSource::Controller),
                &Decisions::NOMINAL,
            );
        }
        assert_eq!(taken(&lines), 3, "cycle 35 is held until the next one comes");
        watch.cycle(&record(36, CommandSource::Controller, 0.0), Some(CommandSource::Controller), &Decisions::NOMINAL);
        let written = lines.lock().unwrap().clone();
        assert!(written[3..].iter().any(|l| l.contains("episode 1") && l.contains("error:")), "{written:?}");
        assert!(written[3..].iter().any(|l| l.contains("episode 1") && l.contains("resume:")), "{written:?}");
        assert!(written.last().unwrap().contains("episode 1 (kill:controller at 0.030 s): not resumed"), "{written:?}");
        assert_eq!(watch.checked[0].as_ref().map(|c| c.violations.len()), Some(1));
        assert_eq!(watch.checked[1].as_ref().map(|c| c.violations.len()), Some(2));
    }
}
