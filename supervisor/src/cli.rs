//! The command-line arguments shared by the subcommands: which scenario, which laws.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use control_scenario::scenario::{ControllerKind, ObserverKind, Scenario, ScenarioLoadError};
use stack_supervisor::setup::ScenarioChoice;

/// The longest timer-latency probe `supervisor doctor` takes (s).
pub const MAX_PROBE_SECONDS: f64 = 3600.0;

/// `--probe-seconds`: a number of seconds in 0..=3600 (0 skips the probe).
pub fn probe_seconds(text: &str) -> Result<f64, String> {
    let seconds: f64 = text.trim().parse().map_err(|_| format!("`{text}` is not a number of seconds"))?;
    if !(seconds.is_finite() && (0.0..=MAX_PROBE_SECONDS).contains(&seconds)) {
        return Err(format!("must be between 0 and {MAX_PROBE_SECONDS} s (0 skips the probe)"));
    }
    Ok(seconds)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum PresetArg {
    Paper,
    Tuned,
}

impl PresetArg {
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Tuned => "tuned",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ControllerArg {
    Apptmc,
    Smc,
    Tsmc,
    Ftsmc,
    /// The computed-torque PD (a reference outside the paper).
    Ctpd,
}

impl From<ControllerArg> for ControllerKind {
    fn from(value: ControllerArg) -> Self {
        match value {
            ControllerArg::Apptmc => Self::Apptmc,
            ControllerArg::Smc => Self::Smc,
            ControllerArg::Tsmc => Self::Tsmc,
            ControllerArg::Ftsmc => Self::Ftsmc,
            ControllerArg::Ctpd => Self::Ctpd,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ObserverArg {
    Usosmo,
    Tosmo,
}

impl From<ObserverArg> for ObserverKind {
    fn from(value: ObserverArg) -> Self {
        match value {
            ObserverArg::Usosmo => Self::Usosmo,
            ObserverArg::Tosmo => Self::Tosmo,
        }
    }
}

/// Which scenario and laws a run uses.
#[derive(Debug, Clone, Args)]
pub struct ScenarioArgs {
    /// A scenario TOML file (its `preset` key names the base; every other key overrides it), or the name of a
    /// shipped one: panda, ur5, fig12.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// The base preset (overrides the file's `preset` key). Default: paper.
    #[arg(long, value_enum)]
    pub preset: Option<PresetArg>,
    /// The control law (overrides the scenario's run.controller).
    #[arg(long, value_enum)]
    pub controller: Option<ControllerArg>,
    /// The observer (overrides the scenario's run.observer).
    #[arg(long, value_enum)]
    pub observer: Option<ObserverArg>,
    /// Run length in seconds (overrides the scenario's run.duration); `inf` runs until SIGINT or SIGTERM.
    // A negative value is taken as the value (and rejected with its reason), not as an unknown flag.
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub duration: Option<f64>,
}

impl ScenarioArgs {
    /// The choice these arguments make.
    pub fn choice(&self) -> ScenarioChoice {
        ScenarioChoice {
            scenario: self.scenario.clone(),
            preset: self.preset.map(PresetArg::name),
            controller: self.controller.map(Into::into),
            observer: self.observer.map(Into::into),
            duration: self.duration,
        }
    }

    /// Loads and validates the scenario with the command line's overrides.
    pub fn load(&self) -> Result<Scenario, ScenarioLoadError> {
        self.choice().load()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probe_seconds_are_checked() {
        for (text, expected) in [("5", 5.0), ("0", 0.0), ("0.5", 0.5), ("3600", 3600.0)] {
            assert_eq!(probe_seconds(text), Ok(expected), "{text}");
        }
        for (text, reason) in [
            ("-1", "between 0 and 3600"),
            ("3601", "between 0 and 3600"),
            ("nan", "between 0 and 3600"),
            ("inf", "between 0 and 3600"),
            ("abc", "`abc` is not a number of seconds"),
        ] {
            let error = probe_seconds(text).expect_err(text);
            assert!(error.contains(reason), "{text}: {error}");
        }
    }
}
