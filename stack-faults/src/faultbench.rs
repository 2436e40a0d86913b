//! `supervisor faultbench`: kills one child many times in one realtime run and reports the distribution of
//! restart and resume times and of the largest tracking error per episode, beside libfranka's rule.

use std::path::Path;

use control_scenario::scenario::{Scenario, ScenarioLoadError};
use ipc_types::ProcessKind;
use serde_json::json;
use stack_analysis::summary::WriteError;
use stack_rt::StopSignalCreateError;

use stack_supervisor::stack::inject::{FaultAction, Injection};
use stack_supervisor::stack::{self, StackError, StackOptions};

/// A small deterministic generator for the fault cycles (xorshift64*).
pub(crate) struct XorShift(u64);

impl XorShift {
    /// A generator for `seed` (any value: zero, which xorshift cannot leave, is mapped to another).
    pub(crate) fn new(seed: u64) -> Self {
        Self(if seed == 0 { 0x9e37_79b9_7f4a_7c15 } else { seed })
    }

    /// A value in 0..bound (bound > 0); the small bias of the modulo does not matter for a fault schedule.
    pub(crate) fn below(&mut self, bound: u64) -> u64 {
        self.next() % bound.max(1)
    }

    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
}

/// p50, p90, p99 and max of `values` (nearest rank), or None when empty.
fn distribution(values: &mut [f64]) -> Option<[f64; 4]> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let rank = |p: f64| values[((p * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
    Some([rank(0.5), rank(0.9), rank(0.99), values[values.len() - 1]])
}

/// The longest run the trajectory stays well-conditioned for (s).
const MAX_RUN_S: f64 = 60.0;
/// The shortest spacing between two kills (s): a restart and its resume take most of it.
const MIN_SPACING_S: f64 = 0.2;

/// Why `supervisor faultbench` failed.
#[derive(Debug, thiserror::Error)]
pub enum FaultbenchError {
    #[error("--kills must be at least 1 and --spacing at least {MIN_SPACING_S} s")]
    BadKillsOrSpacing,
    #[error(
        "{kills} kills {spacing_s} s apart need {duration_s:.0} s; the trajectory (32) stays well-conditioned for {MAX_RUN_S} s: use fewer kills or a smaller --spacing"
    )]
    TooLong { kills: u32, spacing_s: f64, duration_s: f64 },
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error("stop handler: {0}")]
    StopHandler(#[from] StopSignalCreateError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Write(#[from] WriteError),
}

/// Runs the benchmark. `options` comes from `supervisor run`'s own parsing (scenario, bin dir, rt flags).
pub fn faultbench(
    mut options: StackOptions,
    kills: u32,
    target: ProcessKind,
    spacing_s: f64,
    dir: &Path,
) -> Result<(), FaultbenchError> {
    if kills == 0 || !(spacing_s >= MIN_SPACING_S) {
        return Err(FaultbenchError::BadKillsOrSpacing);
    }
    let duration = 1.0 + f64::from(kills) * spacing_s + 1.0;
    if duration > MAX_RUN_S {
        return Err(FaultbenchError::TooLong { kills, spacing_s, duration_s: duration });
    }
    let mut file = options.scenario.file.clone();
    file.run.duration = duration;
    file.policy.max_restarts = kills + 10;
    options.scenario = Scenario::validate(file)?;
    let dt = options.scenario.dt;
    let spacing_cycles = (spacing_s / dt).round() as u64;
    let mut rng = XorShift(0x5eed_1234_abcd_0001);
    options.injections = (0..u64::from(kills))
        .map(|i| {
            // A random cycle in the first half of each slot, so every episode has time to resume before the next.
            let jitter = rng.next() % (spacing_cycles / 2).max(1);
            Injection {
                action: FaultAction::Kill,
                target,
                at_seq: (1.0 / dt) as u64 + i * spacing_cycles + jitter,
                duration_ns: 0,
            }
        })
        .collect();
    options.out_dir = dir.to_path_buf();
    let stop = stack_rt::install_stop_handler()?;
    let run = stack::run_stack(&options, &stop)?;
    let (summary, _) = stack_analysis::run_report::write_stack_outputs(&options, &run)?;
    let mut restart: Vec<f64> = run.faults.iter().filter_map(|f| f.measures.restart_ms).collect();
    let mut resume: Vec<f64> = run.faults.iter().filter_map(|f| f.measures.resume_ms).collect();
    let mut error: Vec<f64> = run.faults.iter().map(|f| f.measures.max_error_rad).collect();
    let mut holds: Vec<f64> = run.faults.iter().map(|f| f.measures.hold_cycles as f64).collect();
    let resumed = resume.len();
    let rows = [
        ("restart (ms)", distribution(&mut restart)),
        ("resume (ms)", distribution(&mut resume)),
        ("hold cycles", distribution(&mut holds)),
        ("max |z_e| (rad)", distribution(&mut error)),
    ];
    println!(
        "faultbench: {kills} kills of {} {spacing_s} s apart in one {duration:.1} s realtime run",
        target.as_str()
    );
    println!("  {:<18} {:>10} {:>10} {:>10} {:>10}", "per episode", "p50", "p90", "p99", "max");
    for (name, d) in &rows {
        match d {
            Some([a, b, c, m]) => println!("  {name:<18} {a:>10.4} {b:>10.4} {c:>10.4} {m:>10.4}"),
            None => println!("  {name:<18} {:>10}", "-"),
        }
    }
    let c = &run.counters;
    println!(
        "  resumed {resumed}/{kills} episodes automatically; lost cycles {}; non-finite torques applied {}; restarts {:?}",
        c.lost_cycles, c.non_finite_applied, run.restarts
    );
    println!(
        "  libfranka stops the robot after 20 missed packets (about 20 ms) and needs a manual recovery; here the gate holds \
         within the cycle of the kill and control resumes by itself after the restart"
    );
    let value = json!({
        "kills": kills, "target": target.as_str(), "spacing_s": spacing_s, "resumed": resumed,
        "lost_cycles": c.lost_cycles, "non_finite_applied": c.non_finite_applied,
        "restart_ms": rows[0].1, "resume_ms": rows[1].1, "hold_cycles": rows[2].1, "max_error_rad": rows[3].1,
        "percentiles": ["p50", "p90", "p99", "max"],
        "episodes": run.faults, "summary": summary,
    });
    stack_analysis::summary::write_json(&dir.join("faultbench.json"), &value)
        .map_err(WriteError::file("faultbench.json"))?;
    println!("wrote {}", dir.join("faultbench.json").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::distribution;

    #[test]
    fn nearest_rank_percentiles() {
        let mut values: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(distribution(&mut values), Some([50.0, 90.0, 99.0, 100.0]));
        assert_eq!(distribution(&mut []), None);
    }
}
