//! Commands to a running reference as a script: which request takes effect at which cycle. The same file is
//! what a commanded run records (`commands.csv`), so a run can be given again its own commands.
//!
//! ```text
//! # cycle,id,request,duration_s,values
//! 2000,1,move,1.5,0.3 -0.2 0.5
//! 4500,2,move_tip,,0.5 0.1 0.6
//! 6000,3,stop,,
//! ```
//! - `move`: to the joint goal `values` (one angle per joint, rad), at rest, in `duration_s` (empty: as fast as
//!   `[motion]`'s limits allow);
//! - `move_tip`: to the tip position `values` (x y z in the base frame, m), the joint goal found by inverse
//!   kinematics from the reference's position at the command's cycle;
//! - `stop`: to rest as fast as the limits allow, holding where the arm stops.
//!
//! Lines are in the order of their cycles, each id once; `#` starts a comment. Each command is planned from the
//! reference at its cycle and checked over its whole motion as the scenario's reference is; one that fails is
//! refused whole, and the motion in effect goes on.

use std::path::Path;

use control_core::reference::ik::{solve_tip_position, IkSettings};
use control_core::reference::motion::Motion;
use control_core::sim::Commander;
use control_core::state::JointReference;
use control_motion::{Limits, Planner, Target};
use nalgebra::{SVector, Vector3};

use crate::feasibility;
use crate::laws;
use crate::scenario::Scenario;

/// What a command asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    Move { goal: Vec<f64>, duration: Option<f64> },
    MoveTip { tip: [f64; 3], duration: Option<f64> },
    Stop,
}

impl Request {
    /// The name the script uses.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Move { .. } => "move",
            Self::MoveTip { .. } => "move_tip",
            Self::Stop => "stop",
        }
    }
}

/// One line of a script: `request` takes effect at `cycle`.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptedCommand {
    pub cycle: u64,
    pub id: u64,
    pub request: Request,
}

/// A script line that cannot be read. Every variant names its line (1-based).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScriptError {
    #[error("{path}: {reason}")]
    Read { path: String, reason: String },
    #[error("line {line}: {reason}")]
    Line { line: usize, reason: String },
}

fn line_error(line: usize, reason: impl Into<String>) -> ScriptError {
    ScriptError::Line { line, reason: reason.into() }
}

/// Reads a script for an arm of `n_joints` joints.
pub fn load_script(path: &Path, n_joints: usize) -> Result<Vec<ScriptedCommand>, ScriptError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ScriptError::Read { path: path.display().to_string(), reason: e.to_string() })?;
    parse_script(&text, n_joints)
}

/// Parses a script (see the module's documentation) for an arm of `n_joints` joints.
pub fn parse_script(text: &str, n_joints: usize) -> Result<Vec<ScriptedCommand>, ScriptError> {
    let mut commands: Vec<ScriptedCommand> = Vec::new();
    for (index, raw) in text.lines().enumerate() {
        let line = index + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let fields: Vec<&str> = content.split(',').map(str::trim).collect();
        if fields.len() != 5 {
            return Err(line_error(
                line,
                format!("{} fields, expected 5: cycle,id,request,duration_s,values", fields.len()),
            ));
        }
        let cycle: u64 =
            fields[0].parse().map_err(|_| line_error(line, format!("cycle `{}` is not a cycle number", fields[0])))?;
        let id: u64 = fields[1].parse().map_err(|_| line_error(line, format!("id `{}` is not a number", fields[1])))?;
        let duration = match fields[3] {
            "" => None,
            text => match text.parse::<f64>() {
                Ok(d) if d.is_finite() && d > 0.0 => Some(d),
                _ => return Err(line_error(line, format!("duration_s `{text}` is not a positive number of seconds"))),
            },
        };
        let values = fields[4]
            .split_whitespace()
            .map(|v| {
                v.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| line_error(line, format!("value `{v}` is not a finite number")))
            })
            .collect::<Result<Vec<f64>, _>>()?;
        let request = match fields[2] {
            "move" if values.len() == n_joints => Request::Move { goal: values, duration },
            "move" => {
                return Err(line_error(
                    line,
                    format!("move has {} values, the arm has {n_joints} joints", values.len()),
                ))
            }
            "move_tip" if values.len() == 3 => Request::MoveTip { tip: [values[0], values[1], values[2]], duration },
            "move_tip" => {
                return Err(line_error(line, format!("move_tip has {} values, a tip position has 3", values.len())))
            }
            "stop" if values.is_empty() && duration.is_none() => Request::Stop,
            "stop" => return Err(line_error(line, "stop takes no duration and no values")),
            other => return Err(line_error(line, format!("unknown request `{other}` (move, move_tip, stop)"))),
        };
        if let Some(previous) = commands.last() {
            if cycle < previous.cycle {
                return Err(line_error(
                    line,
                    format!("cycle {cycle} is before the previous command's {}", previous.cycle),
                ));
            }
        }
        if commands.iter().any(|c| c.id == id) {
            return Err(line_error(line, format!("id {id} is used twice")));
        }
        commands.push(ScriptedCommand { cycle, id, request });
    }
    Ok(commands)
}

/// What became of a command.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Its motion runs from `cycle` and reaches its end at `end_cycle`.
    Accepted {
        end_cycle: u64,
    },
    Refused {
        reason: String,
    },
}

/// A command and what became of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub command: ScriptedCommand,
    pub verdict: Verdict,
}

/// A run's `commands.csv`: a command script (the accepted commands, so that the file given back to a run gives the same
/// run), with each refused command as a comment line saying why.
pub fn script_text(outcomes: &[Outcome]) -> String {
    let mut text = String::from("# cycle,id,request,duration_s,values\n");
    for Outcome { command, verdict } in outcomes {
        let (duration, values) = match &command.request {
            Request::Move { goal, duration } => (*duration, goal.clone()),
            Request::MoveTip { tip, duration } => (*duration, tip.to_vec()),
            Request::Stop => (None, Vec::new()),
        };
        let duration = duration.map_or(String::new(), |d| format!("{d:?}"));
        let values: Vec<String> = values.iter().map(|v| format!("{v:?}")).collect();
        let line =
            format!("{},{},{},{duration},{}", command.cycle, command.id, command.request.name(), values.join(" "));
        match verdict {
            Verdict::Accepted { end_cycle } => {
                text.push_str(&format!("{line}  # accepted, ends at cycle {end_cycle}\n"))
            }
            Verdict::Refused { reason } => text.push_str(&format!("# refused: {line}: {reason}\n")),
        }
    }
    text
}

impl Outcome {
    /// One line for the terminal: the command, and accepted or refused with why.
    pub fn describe(&self) -> String {
        let command = &self.command;
        let head = format!("command {} ({} at cycle {})", command.id, command.request.name(), command.cycle);
        match &self.verdict {
            Verdict::Accepted { end_cycle } => format!("{head}: accepted, its motion ends at cycle {end_cycle}"),
            Verdict::Refused { reason } => format!("{head}: refused: {reason}"),
        }
    }
}

/// The limits of `[motion]` for an arm of N joints.
pub fn motion_limits<const N: usize>(scenario: &Scenario) -> Limits<N> {
    Limits {
        velocity: laws::joints::<N>(&scenario.motion.velocity),
        acceleration: laws::joints::<N>(&scenario.motion.acceleration),
        jerk: laws::joints::<N>(&scenario.motion.jerk),
    }
}

/// Turns a script into motions as the run reaches each command's cycle: planned from the reference there,
/// checked, and accepted or refused.
pub struct ScriptCommander<'a, const N: usize> {
    scenario: &'a Scenario,
    script: Vec<ScriptedCommand>,
    next: usize,
    planner: Planner<N>,
    outcomes: Vec<Outcome>,
}

impl<'a, const N: usize> ScriptCommander<'a, N> {
    pub fn new(scenario: &'a Scenario, script: Vec<ScriptedCommand>) -> Self {
        let planner = Planner::new(motion_limits::<N>(scenario), scenario.dt, scenario.motion.longest)
            .expect("[motion]'s limits are checked positive when the scenario loads");
        ScriptCommander { scenario, script, next: 0, planner, outcomes: Vec::new() }
    }

    /// Every command the run reached, in order, with its verdict.
    pub fn outcomes(&self) -> &[Outcome] {
        &self.outcomes
    }

    /// The motion of `command` from `current`, checked; or why not.
    fn plan(&mut self, command: &ScriptedCommand, current: &JointReference<N>) -> Result<Motion<N>, String> {
        let target = match &command.request {
            Request::Move { goal, duration } => {
                Target::Goal { position: SVector::from_column_slice(goal), duration: *duration }
            }
            Request::MoveTip { tip, duration } => {
                let model = laws::nominal_model::<N>(self.scenario);
                let position = solve_tip_position(
                    &model,
                    &Vector3::from(*tip),
                    &current.position,
                    &current.position,
                    &IkSettings::default(),
                )
                .map_err(|e| format!("the tip position {tip:?} m: {e}"))?;
                Target::Goal { position, duration: *duration }
            }
            Request::Stop => Target::Stop,
        };
        let motion = self.planner.plan(current, &target, command.cycle).map_err(|e| e.to_string())?;
        feasibility::check_motion(self.scenario, &motion)
            .map_err(|e| e.to_string().replacen("the reference", "the motion", 1))?;
        Ok(motion)
    }
}

impl<const N: usize> Commander<N> for ScriptCommander<'_, N> {
    fn motion_at(&mut self, seq: u64, current: &JointReference<N>) -> Option<Motion<N>> {
        let mut accepted = None;
        while let Some(command) = self.script.get(self.next).filter(|c| c.cycle <= seq).cloned() {
            self.next += 1;
            let verdict = match self.plan(&command, current) {
                Ok(motion) => {
                    let end_cycle = motion.end_seq();
                    accepted = Some(motion);
                    Verdict::Accepted { end_cycle }
                }
                Err(reason) => Verdict::Refused { reason },
            };
            self.outcomes.push(Outcome { command, verdict });
        }
        accepted
    }
}
