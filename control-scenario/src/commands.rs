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
//!
//! A scenario carries its commands (`[[commands]]`, what `--commands FILE` adds), so every process of a run,
//! its offline run and its replay plan the same motions at start-up ([`trajectory`]).

use std::sync::Arc;

use control_core::reference::ik::{solve_tip_position, IkSettings};
use control_core::reference::motion::Motion;
use control_core::reference::Timeline;
use control_core::state::JointReference;
use control_core::trajectory::{Reference, ReferenceError};
use control_motion::{Limits, Planner, Target};
use nalgebra::{SVector, Vector3};

pub use crate::scenario::script::{load_script, parse_script, Request, ScriptError, ScriptedCommand};

use crate::feasibility;
use crate::laws;
use crate::scenario::Scenario;

/// What became of a command.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Its motion runs from the command's cycle and would reach its end at `end_cycle`; `ending` says whether it
    /// did.
    Accepted {
        end_cycle: u64,
        ending: Ending,
    },
    Refused {
        reason: String,
    },
}

/// How an accepted command's motion ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// It reached its end, at rest.
    Finished,
    /// Command `by` took over at cycle `at`, before its end.
    Preempted { by: u64, at: u64 },
    /// The run ended first.
    RunEnded,
}

impl Ending {
    fn describe(&self, end_cycle: u64) -> String {
        match self {
            Self::Finished => format!("finished at cycle {end_cycle}"),
            Self::Preempted { by, at } => format!("preempted by command {by} at cycle {at}"),
            Self::RunEnded => format!("still moving when the run ended (its end: cycle {end_cycle})"),
        }
    }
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
        let (duration, values) = command.request.fields();
        let duration = duration.map_or(String::new(), |d| format!("{d:?}"));
        let values: Vec<String> = values.iter().map(|v| format!("{v:?}")).collect();
        let line =
            format!("{},{},{},{duration},{}", command.cycle, command.id, command.request.name(), values.join(" "));
        match verdict {
            Verdict::Accepted { end_cycle, ending } => {
                text.push_str(&format!("{line}  # accepted, {}\n", ending.describe(*end_cycle)))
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
            Verdict::Accepted { end_cycle, ending } => format!("{head}: accepted, {}", ending.describe(*end_cycle)),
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

/// The commands of `scenario` planned over its reference `base`, in order, each from the reference at its cycle
/// (`base`'s, or the motion in effect there): the timeline of the accepted ones, and what became of each. Every
/// process of a run plans this at start-up from the same scenario and gets the same timeline.
pub fn plan<const N: usize>(scenario: &Scenario, base: &Reference<N>) -> (Timeline<N>, Vec<Outcome>) {
    let mut planner = Planner::new(motion_limits::<N>(scenario), scenario.dt, scenario.motion.longest)
        .expect("[motion]'s limits are checked positive when the scenario loads");
    let mut timeline = Timeline::new();
    let mut outcomes = Vec::with_capacity(scenario.commands.len());
    for command in &scenario.commands {
        let current = timeline.reference(command.cycle, |k| base.joint_reference(laws::cycle_time(k, scenario.dt)));
        let verdict = match current
            .map_err(|e| format!("the reference at its cycle: {e}"))
            .and_then(|current| plan_one(scenario, &mut planner, command, &current))
        {
            Ok(motion) => {
                let end_cycle = motion.end_seq();
                timeline.push(motion).expect("commands come in the order of their cycles");
                let ending = if end_cycle >= scenario.cycles { Ending::RunEnded } else { Ending::Finished };
                Verdict::Accepted { end_cycle, ending }
            }
            Err(reason) => Verdict::Refused { reason },
        };
        if let Verdict::Accepted { .. } = verdict {
            // The motion in effect until now ends here if it had not reached its end.
            let running =
                outcomes.iter_mut().rev().find(|o: &&mut Outcome| matches!(o.verdict, Verdict::Accepted { .. }));
            if let Some(Outcome { verdict: Verdict::Accepted { end_cycle, ending }, .. }) = running {
                if command.cycle < *end_cycle {
                    *ending = Ending::Preempted { by: command.id, at: command.cycle };
                }
            }
        }
        outcomes.push(Outcome { command: command.clone(), verdict });
    }
    (timeline, outcomes)
}

/// What became of each of the scenario's commands ([`plan`] on its trajectory).
pub fn outcomes(scenario: &Scenario) -> Result<Vec<Outcome>, ReferenceError> {
    control_core::with_joints!(scenario.n_joints, N => {
        let base = laws::trajectory::<N>(scenario)?;
        Ok(plan::<N>(scenario, &base).1)
    })
}

/// The reference a run tracks: the scenario's trajectory ([`laws::trajectory`]) with the motions of its
/// accepted commands over it, each from its cycle on. Without commands, the trajectory itself.
pub fn trajectory<const N: usize>(scenario: &Scenario) -> Result<Reference<N>, ReferenceError> {
    let base = laws::trajectory::<N>(scenario)?;
    if scenario.commands.is_empty() {
        return Ok(base);
    }
    let (timeline, _) = plan::<N>(scenario, &base);
    Ok(Reference::Commanded { base: Box::new(base), timeline: Arc::new(timeline), dt: scenario.dt })
}

/// The motion of `command` from `current`, checked; or why not.
fn plan_one<const N: usize>(
    scenario: &Scenario,
    planner: &mut Planner<N>,
    command: &ScriptedCommand,
    current: &JointReference<N>,
) -> Result<Motion<N>, String> {
    if command.cycle >= scenario.cycles {
        return Err(format!("cycle {} is after the run's last cycle {}", command.cycle, scenario.cycles - 1));
    }
    let target = match &command.request {
        Request::Move { goal, duration } => {
            Target::Goal { position: SVector::from_column_slice(goal), duration: *duration }
        }
        Request::MoveTip { tip, duration } => {
            let model = laws::nominal_model::<N>(scenario);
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
    let motion = planner.plan(current, &target, command.cycle).map_err(|e| e.to_string())?;
    feasibility::check_motion(scenario, &motion)
        .map_err(|e| e.to_string().replacen("the reference", "the motion", 1))?;
    Ok(motion)
}
