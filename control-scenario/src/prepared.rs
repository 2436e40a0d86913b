//! The reference a run's processes track, built once at start-up: the scenario's trajectory with its commands
//! ([`crate::commands::trajectory`]) and x_0 on it.

use control_core::state::JointState;
use control_core::trajectory::{Reference, ReferenceError};

use crate::commands;
use crate::laws;
use crate::scenario::Scenario;

/// A scenario's reference and its x_0, built once before a program picks its `N` ([`control_core::with_joints!`]).
/// A tabulated reference takes tens of ms to build: a process that checks the scenario first and runs on it
/// afterwards builds it once with this, and starts (and restarts) that much sooner.
pub struct PreparedReference {
    n_joints: usize,
    prepared: Box<dyn std::any::Any + Send>,
}

/// What [`PreparedReference`] holds for one `N`.
struct Prepared<const N: usize> {
    reference: Reference<N>,
    initial: JointState<N>,
}

impl PreparedReference {
    /// Builds the reference of `scenario`, with its commands, and evaluates x_0 on it.
    pub fn new(scenario: &Scenario) -> Result<Self, ReferenceError> {
        control_core::with_joints!(scenario.n_joints, N => {
            let reference = commands::trajectory::<N>(scenario)?;
            let initial = laws::initial_state_on(scenario, &reference)?;
            Ok(Self { n_joints: N, prepared: Box::new(Prepared { reference, initial }) })
        })
    }

    /// The reference, for the scenario's `N`. Cloning it shares the table.
    pub fn reference<const N: usize>(&self) -> Reference<N> {
        self.for_n::<N>().reference.clone()
    }

    /// The scenario's x_0 on that reference.
    pub fn initial<const N: usize>(&self) -> JointState<N> {
        self.for_n::<N>().initial
    }

    fn for_n<const N: usize>(&self) -> &Prepared<N> {
        assert_eq!(self.n_joints, N, "the program's N is the scenario's n_joints");
        self.prepared.downcast_ref::<Prepared<N>>().expect("built for this N")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_prepared_reference_is_the_scenarios_reference_and_gives_its_x0() {
        for name in ["paper", "fig12", "panda"] {
            let scenario = match crate::scenario::shipped_scenario(name) {
                Some(text) => Scenario::from_toml_str(text, None),
                None => Scenario::preset(name),
            }
            .expect("scenario loads");
            let prepared = PreparedReference::new(&scenario).expect("prepared");
            control_core::with_joints!(scenario.n_joints, N => {
                assert_eq!(prepared.reference::<N>(), commands::trajectory::<N>(&scenario).expect("built"), "{name}");
                assert_eq!(prepared.initial::<N>(), laws::initial_state::<N>(&scenario).expect("x_0"), "{name}");
            });
        }
    }

    #[test]
    #[should_panic(expected = "the program's N is the scenario's n_joints")]
    fn a_prepared_reference_refuses_another_joint_count() {
        let prepared = PreparedReference::new(&Scenario::preset("paper").expect("paper loads")).expect("prepared");
        let _ = prepared.reference::<7>();
    }
}
