//! The deployment settings of the stack: deadlines, priorities, cores, memory locking. They are the `[stack]`
//! section of a scenario file (the control math reads the other sections); every key and its default is in
//! `config/stack.toml`.

use serde::{Deserialize, Serialize};

/// Every key of `[stack]` with its default.
pub const DEFAULTS_TOML: &str = include_str!("../config/stack.toml");

/// The name of the section in a scenario file.
pub const SECTION: &str = "stack";

/// How far above `realtime_priority` the highest child (the plant) runs.
pub const CHILD_PRIORITY_STEPS: i32 = 3;

/// Highest SCHED_FIFO priority.
const FIFO_PRIORITY_MAX: i32 = 99;

/// The `[stack]` section, validated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StackSettings {
    /// The supervisor publishes u_k or a fallback by t_k + this (us).
    pub gate_budget_us: u64,
    /// The controller waits for Delta_hat_k until t_k + this, then runs on the last one (us).
    pub controller_wait_us: u64,
    /// The plant applies its own fallback if no command k came by t_k + this (us).
    pub watchdog_us: u64,
    /// The plant sleeps until this long before each tick, then spins to the tick (0: sleeps to the tick) (us).
    pub plant_pre_wake_us: u64,
    /// SCHED_FIFO priority of the supervisor's gate; the children run above it in data-flow order.
    pub realtime_priority: i32,
    pub lock_memory: bool,
    /// Hold /dev/cpu_dma_latency at 0 during a run.
    pub zero_dma_latency: bool,
    /// A second of plant time in which more than this share of the ticks was not kept (skipped by the plant's
    /// grid, woken a period late or more, or lost before the gate) counts against the rate (percent).
    pub rate_slip_percent: f64,
    /// This many such seconds in a row end the run: the machine does not hold its rate (0: never).
    pub rate_slip_seconds: u32,
    /// Keep the stack's cores out of idle between cycles (a SCHED_IDLE spinner on each; see [`crate::CoreKeeper`]).
    pub keep_core_awake: bool,
    pub cpu_plant: usize,
    pub cpu_observer: usize,
    pub cpu_controller: usize,
    pub cpu_supervisor: usize,
}

/// A `[stack]` section that cannot be used; the message names the key, the value and the reason, in the words
/// the scenario loader uses for the other sections.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SettingsError {
    #[error("scenario key `{key}`: {message}")]
    Key { key: String, message: String },
    #[error("scenario key `{key}` = {value}: {reason}")]
    Invalid { key: String, value: String, reason: String },
}

fn invalid(key: &str, value: impl std::fmt::Display, reason: impl Into<String>) -> SettingsError {
    SettingsError::Invalid { key: format!("{SECTION}.{key}"), value: value.to_string(), reason: reason.into() }
}

impl Default for StackSettings {
    fn default() -> Self {
        Self::from_section(None, None).expect("the shipped defaults are valid")
    }
}

impl StackSettings {
    /// The defaults overridden by `section` (the `[stack]` table of a scenario, if it has one), checked against
    /// the control period (us) if it is known.
    pub fn from_section(section: Option<&toml::Value>, period_us: Option<u64>) -> Result<Self, SettingsError> {
        let mut table: toml::Table = DEFAULTS_TOML.parse().expect("the shipped defaults parse");
        let mut merged = match table.remove(SECTION) {
            Some(toml::Value::Table(defaults)) => defaults,
            _ => unreachable!("the shipped defaults have a [stack] table"),
        };
        match section {
            None => {}
            Some(toml::Value::Table(overrides)) => merged.extend(overrides.clone()),
            Some(other) => {
                return Err(SettingsError::Key {
                    key: SECTION.into(),
                    message: format!("expected a table, found {}", other.type_str()),
                })
            }
        }
        let settings: Self = serde_path_to_error::deserialize(toml::Value::Table(merged)).map_err(|e| {
            SettingsError::Key { key: format!("{SECTION}.{}", e.path()), message: e.inner().to_string() }
        })?;
        settings.validate(period_us)?;
        Ok(settings)
    }

    /// Where tick 0 of a realtime grid of `period_ns` goes: each cycle's busy part, from the plant's pre-wake to
    /// the gate's budget, kept clear of the kernel's tick ([`crate::GridPlacement`]).
    pub fn grid_placement(&self, period_ns: u64) -> crate::GridPlacement {
        crate::GridPlacement {
            period_ns,
            busy_before_ns: self.plant_pre_wake_us * crate::NS_PER_US,
            busy_after_ns: self.gate_budget_us * crate::NS_PER_US,
        }
    }

    /// Checks the deadlines' order (controller wait < gate budget < watchdog < period), the pre-wake spin and
    /// the priority range.
    pub fn validate(&self, period_us: Option<u64>) -> Result<(), SettingsError> {
        if self.controller_wait_us >= self.gate_budget_us {
            return Err(invalid("controller_wait_us", self.controller_wait_us, "must be below stack.gate_budget_us"));
        }
        if self.gate_budget_us >= self.watchdog_us {
            return Err(invalid("gate_budget_us", self.gate_budget_us, "must be below stack.watchdog_us"));
        }
        if let Some(period_us) = period_us {
            if self.watchdog_us >= period_us {
                return Err(invalid(
                    "watchdog_us",
                    self.watchdog_us,
                    format!("must be below the period run.dt = {period_us} us"),
                ));
            }
            if self.plant_pre_wake_us > period_us / 2 {
                return Err(invalid(
                    "plant_pre_wake_us",
                    self.plant_pre_wake_us,
                    format!(
                        "must be at most half the period run.dt ({} us): the spin would take the core",
                        period_us / 2
                    ),
                ));
            }
        }
        if !(self.rate_slip_percent > 0.0 && self.rate_slip_percent <= 100.0) {
            return Err(invalid("rate_slip_percent", self.rate_slip_percent, "must be in (0, 100]"));
        }
        let top = FIFO_PRIORITY_MAX - CHILD_PRIORITY_STEPS;
        if !(1..=top).contains(&self.realtime_priority) {
            return Err(invalid(
                "realtime_priority",
                self.realtime_priority,
                format!("must be in 1..={top} (the children run up to {CHILD_PRIORITY_STEPS} above it)"),
            ));
        }
        Ok(())
    }

    /// SCHED_FIFO priorities of the plant, the observer and the controller (the supervisor's gate runs at
    /// `realtime_priority`). They follow the data flow, so that on a shared core each process, when it gets the
    /// CPU, finds its input published: the plant notifies all three and blocks; the observer runs first, then the
    /// controller (the estimate is there), then the supervisor (the command is there). No one but the plant arms a
    /// deadline timer in a normal cycle, and the cycle costs four context switches.
    pub fn child_priorities(&self) -> [i32; 3] {
        let base = self.realtime_priority;
        [base + CHILD_PRIORITY_STEPS, base + 2, base + 1]
    }

    /// The section as a TOML value (every key), for a resolved scenario file.
    pub fn to_toml_value(&self) -> toml::Value {
        toml::Value::try_from(self).expect("the settings serialise")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(text: &str) -> Result<StackSettings, SettingsError> {
        let table: toml::Table = text.parse().expect("test TOML parses");
        StackSettings::from_section(table.get(SECTION), Some(1000))
    }

    #[test]
    fn child_priorities_follow_the_data_flow_above_the_gate() {
        let stack = StackSettings::default();
        let [plant, observer, controller] = stack.child_priorities();
        assert!(plant > observer && observer > controller && controller > stack.realtime_priority);
        assert_eq!(plant, stack.realtime_priority + CHILD_PRIORITY_STEPS);
        // The highest base the validation accepts keeps the plant within SCHED_FIFO's range.
        let top = with(&format!("[stack]\nrealtime_priority = {}", 99 - CHILD_PRIORITY_STEPS)).expect("top base");
        assert_eq!(top.child_priorities()[0], 99);
    }

    #[test]
    fn bad_sections_name_the_key_the_value_and_the_reason() {
        let cases: [(&str, &[&str]); 8] = [
            ("[stack]\nwatchdog_us = 1500", &["stack.watchdog_us", "1500", "period"]),
            ("[stack]\nplant_pre_wake_us = 600", &["stack.plant_pre_wake_us", "600", "half the period"]),
            ("[stack]\nrealtime_priority = 97", &["stack.realtime_priority", "97", "1..=96"]),
            ("[stack]\ncontroller_wait_us = 700", &["stack.controller_wait_us", "700", "gate_budget_us"]),
            ("[stack]\nwatchdog_typo = 1", &["key `stack.watchdog_typo`: unknown field `watchdog_typo`"]),
            ("[stack]\ncpu_plant = -1", &["stack.cpu_plant"]),
            ("[stack]\nrate_slip_percent = 0.0", &["stack.rate_slip_percent", "(0, 100]"]),
            ("[stack]\nrate_slip_percent = 150.0", &["stack.rate_slip_percent", "150", "(0, 100]"]),
        ];
        for (text, needles) in cases {
            let message = with(text).expect_err(text).to_string();
            for needle in needles {
                assert!(message.contains(needle), "{text}: `{message}` lacks `{needle}`");
            }
        }
        let message = StackSettings::from_section(Some(&toml::Value::Integer(1)), None).unwrap_err().to_string();
        assert!(message.contains("expected a table"), "{message}");
    }

    #[test]
    fn the_section_round_trips() {
        let settings = with("[stack]\ncpu_plant = 0\nkeep_core_awake = false").expect("loads");
        assert_eq!((settings.cpu_plant, settings.keep_core_awake), (0, false));
        let back = StackSettings::from_section(Some(&settings.to_toml_value()), Some(1000)).expect("reloads");
        assert_eq!(back, settings);
    }
}
