//! `supervisor bench --rates`: the highest control rate this machine holds. The scenario runs in realtime at each
//! rate in turn (1, 2, 4 and 8 kHz by default), its `[stack]` deadlines scaled with the period, and the ceiling is
//! the highest rate at which it, and every rate below it, kept the plant's grid (no verdict that the rate is not
//! held), lost no cycle and had no deadline miss put down to the stack.
//!
//! Before the stack at each rate runs the chain's floor there: a relay of the stack's shape with no work in it
//! (this process and three peers on the stack's cores at its priorities, one iceoryx2 hand-over each, paced at the
//! rate). The relay's first three hops are the stack's plant-to-gate hand-overs; how often they alone overrun the
//! gate's budget tells what the machine allows at that rate before any of the stack's code runs.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::{json, Value};
use stack_rt::settings::StackSettings;
use stack_rt::{CoreKeeper, RtRequest, StopSignal, NS_PER_S, NS_PER_US};

use crate::pingpong::{run_pingpong, PeerLauncher, PingPongMode, PingPongSpec, RoundTrip, Until};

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
    #[error("the chain's floor: {0}")]
    Floor(#[from] crate::pingpong::PingPongError),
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
    /// The chain's floor at this rate, when it ran.
    pub floor: Option<Floor>,
}

/// The chain's floor at one rate: the relay's round trips, timed from the initiator's send (a plant on time).
#[derive(Debug, Clone, PartialEq)]
pub struct Floor {
    pub round_trips: u64,
    pub lost: u64,
    /// Round trips whose first three hops (the stack's plant to gate) took longer than the gate's budget.
    pub over_budget: u64,
    /// Round trips whose whole ring (the stack's plant back to the plant) took longer than the plant's watchdog.
    pub over_watchdog: u64,
    /// The first three hops: p50, p99, p99.99 and the largest (us).
    pub three_hops_us: [f64; 4],
}

impl Floor {
    /// The floor of round trips `trips` against the gate's budget and the plant's watchdog (ns).
    pub fn of(trips: &[RoundTrip], lost: u64, gate_budget_ns: u64, watchdog_ns: u64) -> Floor {
        let mut three_hops: Vec<u64> = trips.iter().map(|t| t.last_sent_ns.saturating_sub(t.sent_ns)).collect();
        three_hops.sort_unstable();
        let three_hops_us = if three_hops.is_empty() {
            [f64::NAN; 4]
        } else {
            [50.0, 99.0, 99.99, 100.0].map(|p| stack_doctor::percentile_us(&three_hops, p))
        };
        Floor {
            round_trips: trips.len() as u64,
            lost,
            over_budget: three_hops.iter().filter(|&&ns| ns > gate_budget_ns).count() as u64,
            over_watchdog: trips.iter().filter(|t| t.round_trip_ns > watchdog_ns).count() as u64,
            three_hops_us,
        }
    }
}

/// Runs the chain's floor for `duration_s` at the rate of `scenario_toml` (already scaled): this thread as the
/// plant, three peers as observer, controller and gate, each on its core at its priority as `[stack]` sets them.
fn chain_floor(
    scenario_toml: &str,
    duration_s: f64,
    launcher: &PeerLauncher,
    stop: &StopSignal,
) -> Result<Floor, RatesError> {
    let table: toml::Table = scenario_toml.parse().map_err(|e: toml::de::Error| RatesError::Scenario(e.to_string()))?;
    let dt = table.get("run").and_then(|run| run.get("dt")).and_then(toml::Value::as_float).unwrap_or(0.001);
    let period_ns = (dt * NS_PER_S as f64).round() as u64;
    let stack = StackSettings::from_section(table.get(stack_rt::settings::SECTION), None)
        .map_err(|e| RatesError::Scenario(e.to_string()))?;
    let end = |core: usize, above: i32| RtRequest {
        core: Some(core),
        fifo_priority: Some(stack.realtime_priority + above),
        lock_memory: stack.lock_memory,
    };
    let spec = PingPongSpec {
        mode: PingPongMode::Event,
        until: Until::Duration((duration_s * NS_PER_S as f64).round() as u64),
        period_ns,
        initiator: end(stack.cpu_plant, 3),
        peers: vec![end(stack.cpu_observer, 2), end(stack.cpu_controller, 1), end(stack.cpu_supervisor, 0)],
        warmup: crate::pingpong::WARMUP_ROUND_TRIPS,
        // Its ticks where the stack at this rate has them against the kernel's tick.
        placement: Some(stack.grid_placement(period_ns)),
    };
    let cores = [stack.cpu_plant, stack.cpu_observer, stack.cpu_controller, stack.cpu_supervisor];
    // As the stack runs: its cores kept out of idle, if it keeps them.
    let (keeper, keeper_errors) = CoreKeeper::start(if stack.keep_core_awake { &cores } else { &[] });
    for error in &keeper_errors {
        eprintln!("bench: warning: the chain's floor: {error}");
    }
    let mut trips = Vec::with_capacity((duration_s / dt) as usize + 16);
    let mut sink = |trip: RoundTrip| {
        if trips.len() < trips.capacity() {
            trips.push(trip);
        }
    };
    let run = run_pingpong(&spec, launcher, stop, &mut sink);
    drop(keeper);
    let run = run?;
    Ok(Floor::of(&trips, run.lost, stack.gate_budget_us * NS_PER_US, stack.watchdog_us * NS_PER_US))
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
            floor: None,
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
    let total = rates.len();
    let launcher = PeerLauncher::this_executable()?;
    // A Ctrl-C in the terminal reaches the stack's runs too (they stop on their own). Here it ends the relay with
    // its services removed, and the benchmark with the table of the rates measured so far.
    let stop = stack_rt::install_stop_handler().map_err(crate::pingpong::PingPongError::StopHandler)?;
    let mut outcomes = Vec::new();
    for rate_hz in rates {
        if stop.is_stop_requested() {
            break;
        }
        let dir = options.out_dir.join(format!("rate-{rate_hz}"));
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let scenario_path = options.out_dir.join(format!("scenario-{rate_hz}.toml"));
        let scaled = scenario_at(&options.scenario_toml, rate_hz)?;
        std::fs::write(&scenario_path, &scaled).map_err(io(&scenario_path))?;
        let floor = match chain_floor(&scaled, options.duration_s, &launcher, &stop) {
            Ok(floor) => floor,
            Err(_) if stop.is_stop_requested() => break,
            Err(error) => return Err(error),
        };
        std::thread::sleep(std::time::Duration::from_millis(500));
        if stop.is_stop_requested() {
            break;
        }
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
        if stop.is_stop_requested() {
            // The run was cut short: not a measurement of the rate.
            break;
        }
        let summary: Value = std::fs::read_to_string(dir.join("summary.json"))
            .ok()
            .and_then(|text| serde_json::from_str(&text).ok())
            .ok_or_else(|| RatesError::Run { rate_hz, message: format!("exit {status}"), log: log.clone() })?;
        let outcome = RateOutcome { floor: Some(floor), ..RateOutcome::of(rate_hz, &summary) };
        println!("{}", row(&outcome));
        outcomes.push(outcome);
    }
    let stopped = stop.is_stop_requested();
    if stopped {
        println!("stopped: {} of {total} rates measured", outcomes.len());
    }
    let ceiling = ceiling(&outcomes);
    match ceiling {
        Some(hz) => println!("ceiling: {hz} Hz (the highest rate held, with every rate below it)"),
        None => println!("ceiling: none of the rates tried was held"),
    }
    if let Some(line) = floor_verdict(&outcomes) {
        println!("{line}");
    }
    let path = options.out_dir.join("rates.json");
    let value = json!({
        "duration_s": options.duration_s,
        "stopped": stopped,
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
            "chain_floor": o.floor.as_ref().map(|f| json!({
                "round_trips": f.round_trips,
                "lost": f.lost,
                "three_hops_over_gate_budget": f.over_budget,
                "ring_over_watchdog": f.over_watchdog,
                "three_hops_us": {
                    "p50": f.three_hops_us[0],
                    "p99": f.three_hops_us[1],
                    "p99.99": f.three_hops_us[2],
                    "max": f.three_hops_us[3],
                },
            })),
        })).collect::<Vec<_>>(),
    });
    std::fs::write(&path, serde_json::to_string_pretty(&value).unwrap_or_default() + "\n").map_err(io(&path))?;
    println!("wrote {}", options.out_dir.display());
    Ok(outcomes)
}

/// What the chain's floor says of the lowest rate not held, if it ran there: whether the machine's own hand-overs
/// overran the budget too.
pub fn floor_verdict(outcomes: &[RateOutcome]) -> Option<String> {
    let first = outcomes.iter().filter(|o| !o.held()).min_by_key(|o| o.rate_hz)?;
    let floor = first.floor.as_ref()?;
    Some(if floor.over_budget > 0 {
        format!(
            "floor: at {} Hz the chain with no work in it overran the gate's budget too ({} of {} round trips): \
             this machine's hand-overs alone do not hold that rate every time",
            first.rate_hz, floor.over_budget, floor.round_trips
        )
    } else {
        format!(
            "floor: at {} Hz the chain with no work in it kept the gate's budget in all {} round trips \
             (three hops p99.99 {:.1} us): the hand-overs alone fit, the stack's work with them did not",
            first.rate_hz, floor.round_trips, floor.three_hops_us[2]
        )
    })
}

/// The header of [`row`].
pub fn header() -> String {
    format!(
        "{:>7} {:>6} {:>16} {:>6} {:>14} {:>10} {:>12} {:>18}  {}",
        "rate Hz",
        "held",
        "recorded",
        "lost",
        "misses (stack)",
        "e2e p99",
        "tick p99",
        "floor over budget",
        "why not held"
    )
}

fn row(o: &RateOutcome) -> String {
    let us = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1} us"));
    let why = match (&o.not_held, o.lost_cycles, o.misses_stack) {
        (Some(why), _, _) => why.clone(),
        (None, 0, 0) => String::new(),
        (None, lost, stack) => format!("{lost} cycles lost, {stack} misses put down to the stack"),
    };
    let floor = o.floor.as_ref().map_or("-".into(), |f| format!("{}/{}", f.over_budget, f.round_trips));
    format!(
        "{:>7} {:>6} {:>16} {:>6} {:>14} {:>10} {:>12} {:>18}  {why}",
        o.rate_hz,
        if o.held() { "yes" } else { "no" },
        format!("{}/{}", o.records, o.cycles_expected),
        o.lost_cycles,
        format!("{} ({})", o.misses, o.misses_stack),
        us(o.end_to_end_p99_us),
        us(o.tick_lateness_p99_us),
        floor
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run at `rate_hz` that recorded its one cycle, with `misses_stack` misses, all the stack's.
    fn outcome(rate_hz: u32, misses_stack: u64, floor: Option<&Floor>) -> RateOutcome {
        RateOutcome {
            rate_hz,
            records: 1,
            cycles_expected: 1,
            lost_cycles: 0,
            misses: misses_stack,
            misses_stack,
            not_held: None,
            end_to_end_p99_us: None,
            tick_lateness_p99_us: None,
            floor: floor.cloned(),
        }
    }

    #[test]
    fn deadlines_scale_with_the_period_and_the_ceiling_needs_every_rate_below() {
        let text = scenario_at("[run]\ndt = 0.001\n[stack]\nwatchdog_us = 800\n", 4000).expect("scaled");
        let table: toml::Table = text.parse().expect("toml");
        assert_eq!(table["run"]["dt"].as_float(), Some(0.00025));
        assert_eq!(table["stack"]["watchdog_us"].as_integer(), Some(200));
        let defaults = stack_rt::settings::StackSettings::default();
        assert_eq!(table["stack"]["gate_budget_us"].as_integer(), Some((defaults.gate_budget_us / 4) as i64));
        let held = |rate_hz, misses_stack| outcome(rate_hz, misses_stack, None);
        assert_eq!(ceiling(&[held(1000, 0), held(2000, 0), held(4000, 3), held(8000, 0)]), Some(2000));
        assert_eq!(ceiling(&[held(1000, 1), held(2000, 0)]), None);
        let mut slipped = held(4000, 0);
        slipped.not_held = Some("65 %".into());
        assert_eq!(ceiling(&[held(2000, 0), slipped]), Some(2000));
    }

    #[test]
    fn the_floor_counts_the_hops_over_the_budget_and_the_rings_over_the_watchdog() {
        // Three hops of 40, 149, 151 and 300 us; rings 10 us longer.
        let trips: Vec<RoundTrip> = [40u64, 149, 151, 300]
            .iter()
            .enumerate()
            .map(|(idx, &hops_us)| {
                let sent_ns = 1_000_000 * (idx as u64 + 1);
                RoundTrip {
                    tick_ns: sent_ns,
                    sent_ns,
                    round_trip_ns: (hops_us + 10) * NS_PER_US,
                    last_sent_ns: sent_ns + hops_us * NS_PER_US,
                }
            })
            .collect();
        let floor = Floor::of(&trips, 2, 150 * NS_PER_US, 225 * NS_PER_US);
        assert_eq!((floor.round_trips, floor.lost, floor.over_budget, floor.over_watchdog), (4, 2, 2, 1));
        assert_eq!(floor.three_hops_us, [149.0, 300.0, 300.0, 300.0]);
        let clean = Floor { over_budget: 0, ..floor.clone() };
        let outcomes = [outcome(1000, 0, Some(&clean)), outcome(4000, 1, Some(&floor)), outcome(8000, 9, Some(&clean))];
        let verdict = floor_verdict(&outcomes).expect("a rate not held, with its floor");
        assert!(verdict.contains("at 4000 Hz") && verdict.contains("2 of 4") && verdict.contains("alone"), "{verdict}");
        let outcomes = [outcome(1000, 0, Some(&clean)), outcome(4000, 1, Some(&clean))];
        let verdict = floor_verdict(&outcomes).expect("a rate not held, with its floor");
        assert!(verdict.contains("kept the gate's budget") && verdict.contains("stack's work"), "{verdict}");
        assert_eq!(floor_verdict(&outcomes[..1]), None, "every rate held");
        let none = Floor::of(&[], 0, 150 * NS_PER_US, 225 * NS_PER_US);
        assert_eq!((none.round_trips, none.over_budget), (0, 0));
        assert!(none.three_hops_us.iter().all(|us| us.is_nan()));
    }
}
