//! The replay runner on the paper's scenario: nominal decisions replay the offline run; imposed ones change it.

use control_core::replay::{decided, Decisions, ReplayError, Restartable, Resume};
use control_core::safety::CommandSource;
use control_scenario::replay::replayer;
use control_scenario::scenario::Scenario;
use control_scenario::sim::{run_offline, OfflineOptions};

fn digest(values: &[f64]) -> u64 {
    values.iter().fold(0u64, |hash, v| hash.rotate_left(7) ^ v.to_bits())
}

fn scenario() -> Scenario {
    Scenario::preset("paper").expect("paper").with_duration(0.5).expect("duration")
}

#[test]
fn nominal_decisions_replay_the_offline_run() {
    let s = scenario();
    let offline = run_offline(&s, &OfflineOptions { shadow: None, faults: Vec::new() }).expect("offline");
    let mut replayer = replayer::<3>(&s, digest).expect("replayer");
    for expected in &offline.records {
        let cycle = replayer.step(expected.seq, &Decisions::NOMINAL, true).expect("step");
        let r = cycle.record;
        assert_eq!((r.state, r.torque, r.source), (expected.state, expected.torque, expected.source), "{}", r.seq);
        assert_eq!((r.estimate, r.band_high, r.flags), (expected.estimate, expected.band_high, expected.flags));
    }
}

/// A command that missed the gate gives the gate's fallback, and a drive without its command its own; a
/// restore from a seq the replay holds with another digest is refused, naming both.
#[test]
fn imposed_decisions_change_the_cycle_and_a_foreign_checkpoint_is_refused() {
    let s = scenario();
    let mut replayer = replayer::<3>(&s, digest).expect("replayer");
    for seq in 0..300 {
        replayer.step(seq, &Decisions::NOMINAL, true).expect("step");
    }
    let late = Decisions { bits: decided::NOMINAL & !decided::COMMAND_ON_TIME, restores: [None; 3] };
    let cycle = replayer.step(300, &late, true).expect("step");
    assert_eq!((cycle.gate_source, cycle.record.source), (CommandSource::RepeatLast, CommandSource::RepeatLast));
    assert!(cycle.record.band_high[0].is_nan(), "no command at the gate: no band in the record");
    let fallback = Decisions { bits: decided::NOMINAL & !decided::PLANT_COMMAND_IN_TIME, restores: [None; 3] };
    let cycle = replayer.step(301, &fallback, true).expect("step");
    assert_eq!((cycle.gate_source, cycle.record.source), (CommandSource::Controller, CommandSource::RepeatLast));

    let mut resumed = Decisions::NOMINAL;
    resumed.restores[Restartable::Controller as usize] = Some(Resume { seq: 301, digest: 42 });
    match replayer.step(302, &resumed, true) {
        Err(ReplayError::SnapshotDiffers { seq: 302, process: "controller", from: 301, recorded: 42, .. }) => {}
        other => panic!("{other:?}"),
    }
    // The replay keeps the last few snapshots only: cycle 7's is gone.
    resumed.restores[Restartable::Controller as usize] = Some(Resume { seq: 7, digest: 42 });
    assert!(matches!(replayer.step(302, &resumed, true), Err(ReplayError::NoSnapshot { from: 7, .. })));
    let without_estimate = Decisions { bits: decided::NOMINAL & !decided::OBSERVER_STEPPED, restores: [None; 3] };
    assert_eq!(replayer.step(303, &without_estimate, true), Err(ReplayError::NoEstimate { seq: 303 }));
}
