//! Input from outside (a scenario file, a URDF, a checkpoint handed back to a restarted process) never panics the
//! loaders: whatever the bytes, the answer is a value or an error. Property tests over arbitrary and mutated input.

use control_core::cycle::{ControllerSnapshot, ObserveStage, ObserverSnapshot, PlantSnapshot, SnapshotLayout};
use control_scenario::laws;
use control_scenario::scenario::Scenario;
use control_scenario::urdf::ArmDescription;
use proptest::prelude::*;

/// Values a checkpoint may carry: ordinary numbers, and the ones that break code (NaN, infinities, huge, -0).
fn checkpoint_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -1e3f64..1e3,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e300),
        1 => Just(-0.0),
        1 => (0u32..4).prop_map(f64::from),
    ]
}

/// A shipped scenario's text with one line replaced, removed or duplicated.
fn mutated_scenario() -> impl Strategy<Value = String> {
    let text = include_str!("../../scenarios/paper.toml");
    let lines: Vec<String> = text.lines().map(str::to_owned).collect();
    let n = lines.len();
    (0..n, 0usize..4, "[ -~]{0,40}").prop_map(move |(at, how, junk)| {
        let mut lines = lines.clone();
        match how {
            0 => lines[at] = junk,
            1 => {
                lines.remove(at);
            }
            2 => lines.insert(at, lines[at].clone()),
            _ => lines[at] = format!("{} {junk}", lines[at]),
        }
        lines.join("\n")
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn scenario_text_never_panics_the_loader(text in "[ -~\n]{0,200}") {
        let _ = Scenario::from_toml_str(&text, None);
    }

    #[test]
    fn a_mutated_scenario_loads_or_names_its_problem(text in mutated_scenario()) {
        if let Err(error) = Scenario::from_toml_str(&text, None) {
            prop_assert!(!error.to_string().is_empty());
        }
    }

    #[test]
    fn urdf_text_never_panics_the_loader(text in "[ -~\n]{0,300}") {
        let _ = ArmDescription::from_urdf_str(&text, None, None);
    }

    #[test]
    fn a_truncated_urdf_never_panics_the_loader(cut in 0usize..6000) {
        let text = control_scenario::urdf::shipped_urdf("panda").expect("shipped");
        let cut = cut.min(text.len());
        let text = text.get(..cut).unwrap_or(text);
        let _ = ArmDescription::from_urdf_str(text, None, None);
    }

    /// A checkpoint of any values either restores a stage or is refused; a restored controller still steps.
    #[test]
    fn any_checkpoint_values_restore_or_are_refused(values in prop::collection::vec(checkpoint_value(), 0..64)) {
        let scenario = Scenario::preset("paper").expect("paper");
        let initial = laws::initial_state::<3>(&scenario).expect("initial state");
        if let Ok(snapshot) = ControllerSnapshot::<3>::decode(&values) {
            let mut stage = laws::control_stage::<3>(&scenario).expect("reference");
            if stage.restore(&snapshot).is_ok() {
                let estimate = Some(nalgebra::SVector::<f64, 3>::zeros());
                let out = stage.control(1, &initial, control_core::safety::CommandSource::Controller, estimate);
                // A restored state may make the law fail (a NaN torque, flagged: the gate holds on it), never panic.
                let failed = out.flags & control_core::metrics::FLAG_CONTROLLER_ERROR != 0;
                prop_assert!(out.torque.iter().all(|v| v.is_finite()) || failed, "{out:?}");
            }
        }
        if let Ok(snapshot) = ObserverSnapshot::<3>::decode(&values) {
            let mut stage = ObserveStage::new(laws::observer(&scenario, scenario.observer, &initial));
            let _ = stage.restore(&snapshot);
        }
        if let Ok(snapshot) = PlantSnapshot::<3>::decode(&values) {
            prop_assert!(snapshot.state.is_finite());
        }
    }
}
