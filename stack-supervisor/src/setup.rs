//! What every command does before it runs: load the scenario with the command line's overrides, and name and
//! create the output folder.

use std::path::{Path, PathBuf};

use control_scenario::scenario::{ControllerKind, ObserverKind, Scenario, ScenarioLoadError};
use stack_rt::settings::{self, SettingsError, StackSettings};
use time::format_description::BorrowedFormatItem;
use time::macros::format_description;
use time::OffsetDateTime;

use crate::remote::RemoteSettings;

/// Which scenario and laws a run uses: a file or a preset, and the overrides of the command line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScenarioChoice {
    /// A scenario TOML file (its `preset` key names the base; every other key overrides it).
    pub scenario: Option<PathBuf>,
    /// The base preset (overrides the file's `preset` key); `paper` when neither names one.
    pub preset: Option<&'static str>,
    /// The control law (overrides the scenario's `run.controller`).
    pub controller: Option<ControllerKind>,
    /// The observer (overrides the scenario's `run.observer`).
    pub observer: Option<ObserverKind>,
    /// Run length in seconds (overrides the scenario's `run.duration`).
    pub duration: Option<f64>,
}

impl ScenarioChoice {
    /// Loads and validates the scenario with the overrides (the deployment sections `[stack]` and `[remote]`
    /// too), and checks that its reference can be tracked over the whole run ([`control_scenario::feasibility`]). A bad
    /// duration is reported as `--duration`.
    pub fn load(&self) -> Result<Scenario, ScenarioLoadError> {
        let mut scenario = match &self.scenario {
            Some(path) => Scenario::from_file_or_name(path, self.preset)?,
            None => Scenario::preset(self.preset.unwrap_or("paper"))?,
        };
        if let Some(duration) = self.duration {
            scenario = scenario.with_duration(duration).map_err(|e| match e {
                ScenarioLoadError::Invalid { value, reason, .. } => {
                    ScenarioLoadError::Invalid { key: "--duration".into(), value, reason }
                }
                other => other,
            })?;
        }
        let controller = self.controller.unwrap_or(scenario.controller);
        let observer = self.observer.unwrap_or(scenario.observer);
        let mut scenario = scenario.with_laws(controller, observer);
        let period_us = scenario.period_us();
        let stack = StackSettings::from_section(scenario.deployment.get(settings::SECTION), Some(period_us))
            .map_err(deployment_error)?;
        scenario.set_stack(&stack);
        RemoteSettings::of(&scenario).map_err(deployment_error)?;
        control_scenario::feasibility::check(&scenario)?;
        Ok(scenario)
    }
}

/// A deployment section's error in the words of the scenario loader.
fn deployment_error(error: SettingsError) -> ScenarioLoadError {
    match error {
        SettingsError::Key { key, message } => ScenarioLoadError::Key { key, message },
        SettingsError::Invalid { key, value, reason } => ScenarioLoadError::Invalid { key, value, reason },
    }
}

/// The scenario file's `[stack]` section: the deployment settings, which `stack-rt` reads and checks.
pub trait StackSection {
    /// The section with every key. A scenario loaded by [`ScenarioChoice::load`] has a valid one.
    fn stack(&self) -> StackSettings;

    /// Replaces the section (the resolved file the children load carries it).
    fn set_stack(&mut self, stack: &StackSettings);
}

impl StackSection for Scenario {
    fn stack(&self) -> StackSettings {
        StackSettings::from_section(self.deployment.get(settings::SECTION), None)
            .expect("the [stack] section was checked when the scenario was loaded")
    }

    fn set_stack(&mut self, stack: &StackSettings) {
        self.deployment.insert(settings::SECTION.to_owned(), stack.to_toml_value());
    }
}

/// Why the output folder could not be made.
#[derive(Debug, thiserror::Error)]
#[error("creating the output folder {}: {source}", path.display())]
pub struct OutputDirError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

/// `20261213-050102`: a run folder's time stamp.
const RUN_DIR_STAMP: &[BorrowedFormatItem<'static>] = format_description!("[year][month][day]-[hour][minute][second]");
/// `2026-12-13T05:01:02Z`.
const ISO_UTC: &[BorrowedFormatItem<'static>] = format_description!("[year]-[month]-[day]T[hour]:[minute]:[second]Z");

/// The output folder, created: the given one, or `runs/<what>-<UTC time>`.
pub fn output_dir(out: Option<&Path>, what: &str) -> Result<PathBuf, OutputDirError> {
    let dir = match out {
        Some(dir) => dir.to_path_buf(),
        None => PathBuf::from(format!("runs/{what}-{}", format_utc(OffsetDateTime::now_utc(), RUN_DIR_STAMP))),
    };
    std::fs::create_dir_all(&dir).map_err(|source| OutputDirError { path: dir.clone(), source })?;
    Ok(dir)
}

/// Seconds since the Unix epoch as `2026-12-13T05:01:02Z`.
pub fn utc_text(unix_secs: u64) -> String {
    let at = i64::try_from(unix_secs)
        .ok()
        .and_then(|secs| OffsetDateTime::from_unix_timestamp(secs).ok())
        .unwrap_or(OffsetDateTime::UNIX_EPOCH);
    format_utc(at, ISO_UTC)
}

/// The wall clock as `2026-12-13T05:01:02Z`.
pub fn utc_now_text() -> String {
    format_utc(OffsetDateTime::now_utc(), ISO_UTC)
}

fn format_utc(at: OffsetDateTime, format: &[BorrowedFormatItem<'_>]) -> String {
    // Every component of these descriptions exists in an OffsetDateTime, so formatting cannot fail.
    at.format(format).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_utc_times() {
        assert_eq!(utc_text(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_text(19_723 * 86_400), "2024-01-01T00:00:00Z");
        assert_eq!(utc_text(20_800 * 86_400 + 3_723), "2026-12-13T01:02:03Z");
        let at = OffsetDateTime::from_unix_timestamp(20_800 * 86_400 + 3_723).expect("in range");
        assert_eq!(format_utc(at, RUN_DIR_STAMP), "20261213-010203");
    }
}
