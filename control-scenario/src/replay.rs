//! The replay runner of a scenario ([`control_core::replay::Replayer`] on the scenario's set-up).

use control_core::replay::{ReplayError, Replayer};

use crate::laws;
use crate::scenario::Scenario;

/// The chain of `scenario` at cycle 0, as the stack starts it. `digest` is the checkpoint digest the processes
/// report when they resume.
pub fn replayer<const N: usize>(scenario: &Scenario, digest: fn(&[f64]) -> u64) -> Result<Replayer<N>, ReplayError> {
    let reference = crate::commands::trajectory::<N>(scenario)?;
    let setup = laws::setup_on(scenario, reference).map_err(|source| ReplayError::Reference { time: 0.0, source })?;
    Ok(Replayer::new(&setup, digest))
}
