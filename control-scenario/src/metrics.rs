//! A scenario's figures: [`control_core::metrics`] on its true arm, its paper band and its metrics window.

use control_core::metrics::{control_figures, ControlFigures, CycleRecord, FiguresAccumulator};

use crate::laws;
use crate::scenario::Scenario;

/// A [`FiguresAccumulator`] for a run of `scenario`, on its arm and its paper band.
pub fn scenario_accumulator<const N: usize>(scenario: &Scenario) -> FiguresAccumulator<N> {
    FiguresAccumulator::new(laws::true_model::<N>(scenario), laws::paper_band::<N>(scenario), scenario.metrics)
}

/// [`control_figures`] of a run of `scenario`, on its arm and its paper band.
pub fn scenario_figures(records: &[CycleRecord], scenario: &Scenario) -> ControlFigures {
    control_core::with_joints!(scenario.n_joints, N => control_figures(
        records,
        &laws::true_model::<N>(scenario),
        &laws::paper_band::<N>(scenario),
        &scenario.metrics,
    ))
}
