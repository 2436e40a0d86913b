//! `supervisor bench --rates`: the highest control rate this machine holds. The scenario runs in realtime at each
//! rate in turn (1, 2, 4 and 8 kHz by default), its `[stack]` deadlines scaled with the period, and the ceiling is
//! the highest rate at which it, and every rate below it, kept the plant's grid (no verdict that the rate is not
//! held), lost no cycle and had no deadline miss put down to the stack.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::{json, Value};

/// The rates tried when none are given (Hz).
pub const DEFAULT_RATES: [u32; 4] = [1000, 2000, 4000, 8000];

/// What `--rates` is asked for.
#[derive(Debug, Clone)]
pub struct RatesOptions {
    /// The resolved scenario, as TOML (its rate is the base the deadlines are scaled from).
    pub scenario_toml: String,
    pub rates_hz: Vec<u32>,
    pub duration_s: f64,
    pub out_dir: PathBuf,
}

/// Why the rate benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum RatesError {
    #[error("--rates {0}: a rate must be between 100 and 20000 Hz")]
    Rate(u32),
    #[error("the scenario: {0}")]
    Scenario(String),
    #[error("this executable: {0}")]
    CurrentExe(#[source] std::io::Error),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the run at {rate_hz} Hz could not start or write its summary: {message}; see {}", log.display())]
    Run { rate_hz: u32, message: String, log: PathBuf },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RatesError + '_ {
    move |source| RatesError::Io { path: path.to_path_buf(), source }
}

/// The scenario at `rate_hz`: `run.dt` set, and the `[stack]` deadlines scaled from the scenario's own rate.
pub fn scenario_at(scenario_toml: &str, rate_hz: u32) -> Result<String, RatesError> {
    let mut table: toml::Table =
        scenario_toml.parse().map_err(|e: toml::de::Error| RatesError::Scenario(e.to_string()))?;
    let dt = 1.0 / f64::from(rate_hz);
    let run = table.entry("run").or_insert_with(|| toml::Value::Table(toml::Table::new()));
    let run = run.as_table_mut().ok_or_else(|| RatesError::Scenario("[run] is not a table".into()))?;
    let base_dt = run.get("dt").and_then(toml::Value::as_float).unwrap_or(0.001);
    run.insert("dt".into(), toml::Value::Float(dt));
    let scale = dt / base_dt;
    let stack = table.entry("stack").or_insert_with(|| toml::Value::Table(toml::Table::new()));
    let stack = stack.as_table_mut().ok_or_else(|| RatesError::Scenario("[stack] is not a table".into()))?;
    let defaults = stack_rt::settings::StackSettings::default();
    let scaled = [
        ("gate_budget_us", defaults.gate_budget_us),
        ("controller_wait_us", defaults.controller_wait_us),
        ("watchdog_us", defaults.watchdog_us),
        ("plant_pre_wake_us", defaults.plant_pre_wake_us),
    ];
    for (key, default) in scaled {
        let base = stack.get(key).and_then(toml::Value::as_integer).map_or(default, |v| v.max(0) as u64);
        stack.insert(key.into(), toml::Value::Integer((base as f64 * scale).floor() as i64));
    }
    Ok(toml::to_string(&table).unwrap_or_default())
}

/// One rate's outcome, from its run's summary.json.
#[derive(Debug, Clone, PartialEq)]
pub struct RateOutcome {
    pub rate_hz: u32,
    pub records: u64,
    pub cycles_expected: u64,
    pub lost_cycles: u64,
    pub misses: u64,
    pub misses_stack: u64,
    /// The verdict that the machine does not hold the rate, when the run was ended for it.
    pub not_held: Option<String>,
    pub end_to_end_p99_us: Option<f64>,
    pub tick_lateness_p99_us: Option<f64>,
}

impl RateOutcome {
    /// Held: the grid kept, every cycle recorded, no miss the stack caused.
    pub fn held(&self) -> bool {
        self.not_held.is_none() && self.lost_cycles == 0 && self.misses_stack == 0
    }

    fn of(rate_hz: u32, summary: &Value) -> Self {
        let count = |key: &str| summary.get(key).and_then(Value::as_u64).unwrap_or(0);
        let p99 = |name: &str| {
            let p = &summary["latency_us"][name];
            p["p99"].as_f64().filter(|_| p["count"].as_u64().is_some_and(|n| n > 0))
        };
        let not_held = summary.get("rate_not_held").filter(|v| !v.is_null()).map(|v| {
            format!(
                "{:.1} % of the ticks not kept in each of {} s in a row",
                v["slipped_share"].as_f64().unwrap_or(f64::NAN) * 100.0,
                v["seconds"].as_u64().unwrap_or(0)
            )
        });
        Self {
            rate_hz,
            records: count("records"),
            cycles_expected: count("cycles_expected"),
            lost_cycles: count("lost_cycles"),
            misses: count("deadline_misses"),
            misses_stack: count("deadline_misses_stack"),
            not_held,
            end_to_end_p99_us: p99("end_to_end"),
            tick_lateness_p99_us: p99("plant_tick_lateness"),
        }
    }
}

/// The highest rate held with every rate below it held too.
pub fn ceiling(outcomes: &[RateOutcome]) -> Option<u32> {
    let mut sorted: Vec<&RateOutcome> = outcomes.iter().collect();
    sorted.sort_by_key(|o| o.rate_hz);
    sorted.iter().take_while(|o| o.held()).last().map(|o| o.rate_hz)
}

/// Runs the scenario at each rate, in ascending order, and prints and writes (rates.json) the table and the ceiling.
pub fn rates(options: &RatesOptions) -> Result<Vec<RateOutcome>, RatesError> {
    let exe = std::env::current_exe().map_err(RatesError::CurrentExe)?;
    let mut rates = options.rates_hz.clone();
    rates.sort_unstable();
    rates.dedup();
    if let Some(bad) = rates.iter().find(|r| !(100..=20_000).contains(*r)) {
        return Err(RatesError::Rate(*bad));
    }
    let mut outcomes = Vec::new();
    for rate_hz in rates {
        let dir = options.out_dir.join(format!("rate-{rate_hz}"));
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let scenario_path = options.out_dir.join(format!("scenario-{rate_hz}.toml"));
        std::fs::write(&scenario_path, scenario_at(&options.scenario_toml, rate_hz)?).map_err(io(&scenario_path))?;
        let log = options.out_dir.join(format!("rate-{rate_hz}.log"));
        let log_file = std::fs::File::create(&log).map_err(io(&log))?;
        let err_file = log_file.try_clone().map_err(io(&log))?;
        let status = Command::new(&exe)
            .args(["run", "--scenario"])
            .arg(&scenario_path)
            .args(["--duration", &options.duration_s.to_string(), "--out"])
            .arg(&dir)
            .stdin(Stdio::null())
            .stdout(log_file)
            .stderr(err_file)
            .status()
            .map_err(io(&exe))?;
        let summary: Value = std::fs::read_to_string(dir.join("summary.json"))
            .ok()
            .and_then(|text| serde_json::from_str(&text).ok())
            .ok_or_else(|| RatesError::Run { rate_hz, message: format!("exit {status}"), log: log.clone() })?;
        let outcome = RateOutcome::of(rate_hz, &summary);
        println!("{}", row(&outcome));
        outcomes.push(outcome);
    }
    let ceiling = ceiling(&outcomes);
    match ceiling {
        Some(hz) => println!("ceiling: {hz} Hz (the highest rate held, with every rate below it)"),
        None => println!("ceiling: none of the rates tried was held"),
    }
    let path = options.out_dir.join("rates.json");
    let value = json!({
        "duration_s": options.duration_s,
        "ceiling_hz": ceiling,
        "rates": outcomes.iter().map(|o| json!({
            "rate_hz": o.rate_hz,
            "held": o.held(),
            "records": o.records,
            "cycles_expected": o.cycles_expected,
            "lost_cycles": o.lost_cycles,
            "deadline_misses": o.misses,
            "deadline_misses_stack": o.misses_stack,
            "rate_not_held": o.not_held,
            "end_to_end_p99_us": o.end_to_end_p99_us,
            "plant_tick_lateness_p99_us": o.tick_lateness_p99_us,
        })).collect::<Vec<_>>(),
    });
    std::fs::write(&path, serde_json::to_string_pretty(&value).unwrap_or_default() + "\n").map_err(io(&path))?;
    println!("wrote {}", options.out_dir.display());
    Ok(outcomes)
}

/// The header of [`row`].
pub fn header() -> String {
    format!(
        "{:>7} {:>6} {:>16} {:>6} {:>14} {:>10} {:>12}  {}",
        "rate Hz", "held", "recorded", "lost", "misses (stack)", "e2e p99", "tick p99", "why not held"
    )
}

fn row(o: &RateOutcome) -> String {
    let us = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1} us"));
    let why = match (&o.not_held, o.lost_cycles, o.misses_stack) {
        (Some(why), _, _) => why.clone(),
        (None, 0, 0) => String::new(),
        (None, lost, stack) => format!("{lost} cycles lost, {stack} misses put down to the stack"),
    };
    format!(
        "{:>7} {:>6} {:>16} {:>6} {:>14} {:>10} {:>12}  {why}",
        o.rate_hz,
        if o.held() { "yes" } else { "no" },
        format!("{}/{}", o.records, o.cycles_expected),
        o.lost_cycles,
        format!("{} ({})", o.misses, o.misses_stack),
        us(o.end_to_end_p99_us),
        us(o.tick_lateness_p99_us)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deadlines_scale_with_the_period_and_the_ceiling_needs_every_rate_below() {
        let text = scenario_at("[run]\ndt = 0.001\n[stack]\nwatchdog_us = 800\n", 4000).expect("scaled");
        let table: toml::Table = text.parse().expect("toml");
        assert_eq!(table["run"]["dt"].as_float(), Some(0.00025));
        assert_eq!(table["stack"]["watchdog_us"].as_integer(), Some(200));
        let defaults = stack_rt::settings::StackSettings::default();
        assert_eq!(table["stack"]["gate_budget_us"].as_integer(), Some((defaults.gate_budget_us / 4) as i64));
        let held = |rate_hz, misses_stack| RateOutcome {
            rate_hz,
            records: 1,
            cycles_expected: 1,
            lost_cycles: 0,
            misses: misses_stack,
            misses_stack,
            not_held: None,
            end_to_end_p99_us: None,
            tick_lateness_p99_us: None,
        };
        assert_eq!(ceiling(&[held(1000, 0), held(2000, 0), held(4000, 3), held(8000, 0)]), Some(2000));
        assert_eq!(ceiling(&[held(1000, 1), held(2000, 0)]), None);
        let mut slipped = held(4000, 0);
        slipped.not_held = Some("65 %".into());
        assert_eq!(ceiling(&[held(2000, 0), slipped]), Some(2000));
    }
}
