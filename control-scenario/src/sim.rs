//! The offline run of a scenario ([`control_core::sim`] on the scenario's [`control_core::setup::Setup`]).

pub use control_core::sim::{FaultedStage, NanFault, OfflineOptions, OfflineRun, OfflineRunError, ShadowObserver};

use crate::laws;
use crate::scenario::Scenario;

/// Runs the scenario for its `cycles` (see [`control_core::sim::run_offline`]).
pub fn run_offline(scenario: &Scenario, options: &OfflineOptions) -> Result<OfflineRun, OfflineRunError> {
    if scenario.until_stopped() {
        return Err(OfflineRunError::UntilStopped);
    }
    control_core::with_joints!(scenario.n_joints, N => {
        let reference = crate::commands::trajectory::<N>(scenario)?;
        let setup = laws::setup_on(scenario, reference)
            .map_err(|source| OfflineRunError::Reference { time: 0.0, source })?;
        control_core::sim::run_offline(&setup, options)
    })
}

/// Options with the other observer in the shadow, with the scenario's initial errors, and no faults.
pub fn default_options(scenario: &Scenario) -> OfflineOptions {
    OfflineOptions {
        shadow: Some(ShadowObserver {
            kind: scenario.observer.other(),
            velocity_error: scenario.observer_velocity_error.clone(),
            estimate: scenario.observer_estimate.clone(),
        }),
        faults: Vec::new(),
    }
}
