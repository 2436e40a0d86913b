//! The cycle's stages on the paper's scenario: snapshots round trip and refuse corrupt values, failed steps.

use control_core::cycle::{
    corrupt, Continuity, ControllerSnapshot, ObserveStage, ObserverSnapshot, PlantSnapshot, SnapshotError,
    SnapshotLayout,
};
use control_core::metrics::{FLAG_CONTROLLER_ERROR, FLAG_DEGRADED};
use control_core::observer::CheckpointRestoreError;
use control_core::safety::CommandSource;
use control_scenario::laws;
use control_scenario::scenario::Scenario;
use nalgebra::SVector;

/// Values after the law's in an observer snapshot of 3 joints: has-previous (1), its seq (1), x (2 N), estimate (N).
const OBSERVER_TAIL_3: usize = 2 + 3 * 3;
/// Values in a plant snapshot of 3 joints: x (2 N), applied torque (N), uncertainty (N), source code (1), command
/// in time (1).
const PLANT_LEN_3: usize = 4 * 3 + 2;

fn scenario() -> Scenario {
    Scenario::preset("paper").expect("paper loads")
}

fn round_trip<T: SnapshotLayout + PartialEq + std::fmt::Debug>(snapshot: &T) -> Vec<f64> {
    let mut values = [0.0; 64];
    let n = snapshot.encode(&mut values);
    let back = T::decode(&values[..n]).expect("decodes");
    assert_eq!(&back, snapshot);
    values[..n].to_vec()
}

#[test]
fn snapshots_round_trip_and_refuse_corrupt_values() {
    let s = scenario();
    let initial = laws::initial_state::<3>(&s).expect("initial state");
    let mut observe = ObserveStage::new(laws::observer(&s, s.observer, &initial));
    observe.observe(0, &initial, &SVector::<f64, 3>::zeros(), s.dt);
    observe.observe(1, &initial, &SVector::<f64, 3>::new(1.0, 2.0, 3.0), s.dt);
    let values = round_trip(&observe.snapshot());
    let mut control = laws::control_stage::<3>(&s).expect("reference");
    control.control(0, &initial, CommandSource::HoldStartup, Some(SVector::<f64, 3>::new(0.1, 0.2, 0.3)));
    let control_values = round_trip(&control.snapshot());
    // An APPTMC phase code that is none of the three is refused, not read as running.
    for code in [3.0, 0.5, -1.0] {
        let mut bad = control_values.clone();
        bad[0] = code;
        let snapshot = ControllerSnapshot::<3>::decode(&bad).expect("the stage's layout is intact");
        let mut restored = laws::control_stage::<3>(&s).expect("reference");
        assert!(
            matches!(
                restored.restore(&snapshot),
                Err(SnapshotError::Law(CheckpointRestoreError::BadCode { index: 0, .. }))
            ),
            "phase code {code}"
        );
    }
    let plant = PlantSnapshot {
        state: initial,
        applied: SVector::<f64, 3>::new(1.0, -2.0, 3.0),
        uncertainty: SVector::<f64, 3>::zeros(),
        source: CommandSource::RepeatLast,
        command_in_time: true,
    };
    let plant_values = round_trip(&plant);

    let mut nan = values.clone();
    nan[3] = f64::NAN;
    assert_eq!(ObserverSnapshot::<3>::decode(&nan), Err(SnapshotError::NonFinite { index: 3 }));
    let mut flag = values.clone();
    let flag_at = flag.len() - OBSERVER_TAIL_3;
    flag[flag_at] = 0.5;
    assert!(
        matches!(ObserverSnapshot::<3>::decode(&flag), Err(SnapshotError::BadValue { index, .. }) if index == flag_at)
    );
    let mut source = plant_values.clone();
    source[12] = 7.0;
    assert!(matches!(PlantSnapshot::<3>::decode(&source), Err(SnapshotError::BadValue { index: 12, .. })));
    let mut applied_flag = plant_values.clone();
    applied_flag[13] = 2.0;
    assert!(matches!(PlantSnapshot::<3>::decode(&applied_flag), Err(SnapshotError::BadValue { index: 13, .. })));
    assert_eq!(
        PlantSnapshot::<3>::decode(&plant_values[..12]),
        Err(SnapshotError::Length { expected: PLANT_LEN_3, found: 12 })
    );
    // An observer's law state is no controller's: the law refuses the length.
    let mut restored = ObserveStage::new(laws::observer(&s, s.observer, &initial));
    let foreign = ObserverSnapshot { law_len: 2, ..observe.snapshot() };
    assert!(matches!(restored.restore(&foreign), Err(SnapshotError::Law(_))));
}

#[test]
fn a_failed_step_gives_a_nan_torque_and_a_failed_update_keeps_the_estimate() {
    let s = scenario();
    let initial = laws::initial_state::<3>(&s).expect("initial state");
    let mut control = laws::control_stage::<3>(&s).expect("reference");
    let mut broken = initial;
    corrupt(&mut broken.position);
    let out = control.control(0, &broken, CommandSource::HoldStartup, Some(SVector::<f64, 3>::zeros()));
    assert!(out.torque.iter().all(|v| v.is_nan()));
    assert_eq!(out.flags & FLAG_CONTROLLER_ERROR, FLAG_CONTROLLER_ERROR);
    let out = control.control(1, &initial, CommandSource::HoldInvalid, Some(SVector::<f64, 3>::repeat(f64::NAN)));
    assert!(out.torque.iter().all(|v| v.is_finite()));
    assert_eq!(out.flags & FLAG_DEGRADED, FLAG_DEGRADED);

    let mut observe = ObserveStage::new(laws::observer(&s, s.observer, &initial));
    assert_eq!(observe.observe(0, &initial, &SVector::<f64, 3>::zeros(), s.dt).continuity, Continuity::Initial);
    let before = observe.estimate();
    let kept = observe.observe(1, &initial, &SVector::<f64, 3>::repeat(f64::NAN), s.dt);
    assert_eq!((kept.estimate, kept.continuity), (before, Continuity::Advanced));
    // A non-finite x_k is not advanced from: the next cycle is a gap.
    observe.observe(2, &broken, &SVector::<f64, 3>::zeros(), s.dt);
    assert_eq!(observe.observe(3, &initial, &SVector::<f64, 3>::zeros(), s.dt).continuity, Continuity::Gap);
}
