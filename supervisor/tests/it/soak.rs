//! The soak: 50 random kills across the three children in one realtime run. Slow (about a minute): runs when
//! APPTMC_SLOW_TESTS=1, as `.ci/run` sets it.

use crate::support::{fixture, run_stack, stack_lock, test_seed, TempDir, XorShift, CONTROLLER};

const KILLS: usize = 50;
const DURATION_S: f64 = 40.0;

fn slow_tests_enabled() -> bool {
    std::env::var("APPTMC_SLOW_TESTS").is_ok_and(|v| v == "1")
}

#[test]
fn a_soak_of_fifty_random_kills_across_the_children_passes() {
    if !slow_tests_enabled() {
        eprintln!("soak: skipped (set APPTMC_SLOW_TESTS=1 to run it)");
        return;
    }
    let mut rng = XorShift::new(test_seed("soak"));
    let children = ["plant", "observer", "controller"];
    // A kill every 0.6-0.8 s from 1 s on, each at a random cycle and on a random child: the last lands near
    // 36 s, leaving the last seconds to show that control is back.
    let mut at_ms = 1000;
    let mut injections = Vec::new();
    let mut per_child = [0u32; 3];
    for _ in 0..KILLS {
        let child = rng.between(0, 2) as usize;
        per_child[child] += 1;
        injections.extend(["--inject".to_string(), format!("kill:{}@{at_ms}ms", children[child])]);
        at_ms += rng.between(600, 800);
    }
    eprintln!("soak: kills per child (plant, observer, controller) = {per_child:?}, the last at {at_ms} ms");
    let mut args = vec!["--scenario".to_string(), fixture("soak.toml").display().to_string()];
    args.extend(injections);
    let _stack = stack_lock();
    let tmp = TempDir::new("soak");
    // Exit 0, every cycle recorded with a continuous seq, no non-finite torque, nothing left behind.
    let run = run_stack(&tmp, "soak", "realtime", DURATION_S, &args);
    let restarts: Vec<u64> = children.iter().map(|c| run.count(&format!("restarts.{c}"))).collect();
    assert_eq!(restarts.iter().sum::<u64>(), KILLS as u64, "restarts (plant, observer, controller) = {restarts:?}");
    for (idx, child) in children.iter().enumerate() {
        assert_eq!(restarts[idx], u64::from(per_child[idx]), "restarts of the {child}");
    }
    let faults = run.faults();
    assert_eq!(faults.len(), KILLS, "fault entries");
    for fault in faults {
        assert!(fault["restart_ms"].as_f64().is_some(), "a kill without a restart: {fault}");
    }
    // The last second is under control: the controller in charge, no latched hold.
    let t = &run.telemetry;
    let last_second = t.len() - 1000..t.len();
    let controlled = last_second.clone().filter(|&row| t.source(row) == CONTROLLER).count();
    let latched = last_second.clone().filter(|&row| t.gate_source(row) == "hold_latched").count();
    assert!(controlled >= 900, "only {controlled} of the last 1000 cycles under the controller");
    assert_eq!(latched, 0, "latched holds in the last second");
}
