//! Command scripts: which request takes effect at which cycle, as a file (`cycle,id,request,duration_s,values`,
//! see `crate::commands`) and as the `[[commands]]` of a scenario, which is how a run's processes and its
//! replay all get the same commands.

use std::path::Path;

use super::file::CommandEntry;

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

    /// Its duration (s) and values, as a script line or a `[[commands]]` entry writes them.
    pub fn fields(&self) -> (Option<f64>, Vec<f64>) {
        match self {
            Self::Move { goal, duration } => (*duration, goal.clone()),
            Self::MoveTip { tip, duration } => (*duration, tip.to_vec()),
            Self::Stop => (None, Vec::new()),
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

/// Parses a script (see `crate::commands`) for an arm of `n_joints` joints.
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
            let found = fields.len();
            return Err(line_error(line, format!("{found} fields, expected 5: cycle,id,request,duration_s,values")));
        }
        let cycle: u64 =
            fields[0].parse().map_err(|_| line_error(line, format!("cycle `{}` is not a cycle number", fields[0])))?;
        let id: u64 = fields[1].parse().map_err(|_| line_error(line, format!("id `{}` is not a number", fields[1])))?;
        let duration =
            match fields[3] {
                "" => None,
                text => Some(text.parse::<f64>().map_err(|_| {
                    line_error(line, format!("duration_s `{text}` is not a positive number of seconds"))
                })?),
            };
        let values = fields[4]
            .split_whitespace()
            .map(|v| v.parse::<f64>().map_err(|_| line_error(line, format!("value `{v}` is not a finite number"))))
            .collect::<Result<Vec<f64>, _>>()?;
        let command = command(cycle, id, fields[2], duration, values, n_joints, commands.last(), &commands)
            .map_err(|reason| line_error(line, reason))?;
        commands.push(command);
    }
    Ok(commands)
}

/// The commands of a scenario's `[[commands]]`, checked as a script's lines are; an error names the entry
/// (`commands[2]`, 0-based).
pub(super) fn from_entries(entries: &[CommandEntry], n_joints: usize) -> Result<Vec<ScriptedCommand>, (usize, String)> {
    let mut commands: Vec<ScriptedCommand> = Vec::new();
    for (index, e) in entries.iter().enumerate() {
        let command =
            command(e.cycle, e.id, &e.request, e.duration_s, e.values.clone(), n_joints, commands.last(), &commands)
                .map_err(|reason| (index, reason))?;
        commands.push(command);
    }
    Ok(commands)
}

/// The entries of a scenario's `[[commands]]` for `commands`.
pub(super) fn entries(commands: &[ScriptedCommand]) -> Vec<CommandEntry> {
    commands
        .iter()
        .map(|c| {
            let (duration_s, values) = c.request.fields();
            CommandEntry { cycle: c.cycle, id: c.id, request: c.request.name().to_owned(), duration_s, values }
        })
        .collect()
}

/// One command checked: its values for its request, its duration, its cycle after the previous command's, its
/// id unused before.
#[allow(clippy::too_many_arguments)]
fn command(
    cycle: u64,
    id: u64,
    request: &str,
    duration: Option<f64>,
    values: Vec<f64>,
    n_joints: usize,
    previous: Option<&ScriptedCommand>,
    before: &[ScriptedCommand],
) -> Result<ScriptedCommand, String> {
    if let Some(d) = duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        return Err(format!("duration_s `{d}` is not a positive number of seconds"));
    }
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return Err(format!("value `{v}` is not a finite number"));
    }
    let request = match request {
        "move" if values.len() == n_joints => Request::Move { goal: values, duration },
        "move" => return Err(format!("move has {} values, the arm has {n_joints} joints", values.len())),
        "move_tip" if values.len() == 3 => Request::MoveTip { tip: [values[0], values[1], values[2]], duration },
        "move_tip" => return Err(format!("move_tip has {} values, a tip position has 3", values.len())),
        "stop" if values.is_empty() && duration.is_none() => Request::Stop,
        "stop" => return Err("stop takes no duration and no values".to_owned()),
        other => return Err(format!("unknown request `{other}` (move, move_tip, stop)")),
    };
    if let Some(previous) = previous {
        if cycle < previous.cycle {
            return Err(format!("cycle {cycle} is before the previous command's {}", previous.cycle));
        }
    }
    if before.iter().any(|c| c.id == id) {
        return Err(format!("id {id} is used twice"));
    }
    Ok(ScriptedCommand { cycle, id, request })
}
