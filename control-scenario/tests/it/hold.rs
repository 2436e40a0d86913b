//! The hold torque keeps the arm still under the full model error, friction and disturbance.

use control_core::metrics::CycleRecord;
use control_core::safety::Candidate;
use control_core::state::JointState;
use control_core::unpad;
use control_scenario::laws;
use control_scenario::scenario::Scenario;
use control_scenario::sim::{run_offline, OfflineOptions};

/// The drift the hold law is specified to stay within over 5 s (rad, any joint).
pub const HOLD_DRIFT_BOUND: f64 = 0.02;

/// Holds from a state taken mid-trajectory (moving at the reference speed) for 5 s; returns the largest
/// |p - p_hold| on any joint after the first 0.5 s (the arm first brakes from its speed) and over the whole hold.
fn hold_drift(preset: &str, from_s: f64) -> (f64, f64) {
    let scenario = Scenario::preset(preset).expect("preset");
    let lead_in = run_offline(
        &scenario.with_duration(from_s).expect("duration"),
        &OfflineOptions { shadow: None, faults: Vec::new() },
    )
    .expect("runs");
    hold_drift_joints::<3>(&scenario, from_s, lead_in.records.last().expect("records"))
}

fn hold_drift_joints<const N: usize>(scenario: &Scenario, from_s: f64, last: &CycleRecord) -> (f64, f64) {
    let start = JointState::<N> { position: unpad(&last.state.position), velocity: unpad(&last.state.velocity) };
    let mut plant = laws::plant(scenario, start);
    let mut gate = laws::gate::<N>(scenario);
    let dt = scenario.dt;
    let (mut settled, mut overall) = (0.0f64, 0.0f64);
    let first = (from_s / dt).round() as u64;
    let mut latched = None;
    for k in 0..5000u64 {
        let time = (first + k) as f64 * dt;
        let state = plant.state;
        let decision = gate.decide(&state, &nalgebra::SVector::zeros(), Candidate::Missing, false);
        let hold_position = *latched.get_or_insert(state.position);
        plant.step(&decision.torque, time, dt).expect("steps");
        let drift = (plant.state.position - hold_position).amax();
        overall = overall.max(drift);
        if k >= 500 {
            settled = settled.max(drift);
        }
        assert!(decision.source.is_hold());
    }
    (settled, overall)
}

#[test]
fn hold_keeps_the_arm_within_the_stated_drift_for_5_s() {
    for (preset, from_s) in [("paper", 3.0), ("tuned", 7.5), ("tuned", 14.0)] {
        let (settled, overall) = hold_drift(preset, from_s);
        eprintln!("{preset} from {from_s} s: drift {overall:e} rad (after braking {settled:e})");
        assert!(overall < HOLD_DRIFT_BOUND, "{preset} from {from_s} s: drift {overall} rad (after braking {settled})");
    }
}
