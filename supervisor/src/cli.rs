//! The command line shared by every subcommand: which scenario, which laws, where to write.

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use control_core::scenario::{ControllerKind, ObserverKind, Scenario, ScenarioLoadError};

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
}

impl From<ControllerArg> for ControllerKind {
    fn from(value: ControllerArg) -> Self {
        match value {
            ControllerArg::Apptmc => Self::Apptmc,
            ControllerArg::Smc => Self::Smc,
            ControllerArg::Tsmc => Self::Tsmc,
            ControllerArg::Ftsmc => Self::Ftsmc,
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
    /// A scenario TOML file (its `preset` key names the base; every other key overrides it).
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
    /// Run length in seconds (overrides the scenario's run.duration).
    // A negative value is taken as the value (and rejected with its reason), not as an unknown flag.
    #[arg(long, value_name = "S", allow_negative_numbers = true)]
    pub duration: Option<f64>,
}

impl ScenarioArgs {
    /// Loads and validates the scenario with the command line's overrides.
    pub fn load(&self) -> Result<Scenario, ScenarioLoadError> {
        let preset = self.preset.map(PresetArg::name);
        let mut scenario = match &self.scenario {
            Some(path) => Scenario::from_file(path, preset)?,
            None => Scenario::preset(preset.unwrap_or("paper"))?,
        };
        if let Some(duration) = self.duration {
            scenario = scenario.with_duration(duration).map_err(|e| match e {
                ScenarioLoadError::Invalid { value, reason, .. } => {
                    ScenarioLoadError::Invalid { key: "--duration".into(), value, reason }
                }
                other => other,
            })?;
        }
        let controller = self.controller.map_or(scenario.controller, Into::into);
        let observer = self.observer.map_or(scenario.observer, Into::into);
        Ok(scenario.with_laws(controller, observer))
    }
}

/// The output folder: the given one, or `runs/<what>-<UTC time>`.
pub fn output_dir(out: &Option<PathBuf>, what: &str) -> std::io::Result<PathBuf> {
    let dir = match out {
        Some(dir) => dir.clone(),
        None => {
            let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
            let (days, rem) = (secs / 86_400, secs % 86_400);
            let (y, m, d) = civil_from_days(days as i64);
            PathBuf::from(format!(
                "runs/{what}-{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
                rem / 3600,
                rem / 60 % 60,
                rem % 60
            ))
        }
    };
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
pub(crate) fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

#[cfg(test)]
mod tests {
    use super::civil_from_days;

    #[test]
    fn civil_dates() {
        for (days, expected) in [(0, (1970, 1, 1)), (19_723, (2024, 1, 1)), (20_800, (2026, 12, 13))] {
            assert_eq!(civil_from_days(days), expected);
        }
    }
}
