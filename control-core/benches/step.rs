//! One step of each controller, each observer, the plant, the gate and the reference (criterion).
//! Target: each under 2 us on the 2-core VM. `cargo bench -p control-core --bench step`

use std::hint::black_box;

use control_core::controller::ControlInput;
use control_core::laws::{self, AnyController, AnyObserver};
use control_core::observer::UncertaintyObserver;
use control_core::safety::{Candidate, Gate};
use control_core::scenario::{ControllerKind, ObserverKind, Scenario};
use control_core::state::JointState;
use criterion::{criterion_group, criterion_main, Criterion};

/// A state from one second into a tuned APPTMC run, so every step works on realistic values.
fn warmed_state(scenario: &Scenario) -> (JointState<3>, nalgebra::Vector3<f64>) {
    let options = control_core::sim::OfflineOptions { shadow: None, faults: Vec::new() };
    let short = scenario.with_duration(1.0).expect("valid duration");
    let run = control_core::sim::run_offline(&short, &options).expect("runs");
    let last = run.records.last().expect("records");
    (last.state, last.torque)
}

fn benches(c: &mut Criterion) {
    let scenario = Scenario::preset("tuned").expect("preset");
    let (state, torque) = warmed_state(&scenario);
    let trajectory = laws::trajectory();
    let time = 1.0;
    let reference = trajectory.joint_reference(time).expect("reachable");
    let estimate = nalgebra::Vector3::new(0.5, 1.0, 6.0);

    c.bench_function("reference/joint_reference", |b| b.iter(|| trajectory.joint_reference(black_box(time))));

    for kind in ControllerKind::ALL {
        let mut controller = AnyController::new(&scenario, kind);
        let input = ControlInput { time, state, reference, uncertainty_estimate: estimate, dt: scenario.dt };
        controller.step(&input).expect("first step");
        c.bench_function(&format!("controller/{}", kind.name()), |b| b.iter(|| controller.step(black_box(&input))));
    }

    for kind in [ObserverKind::Usosmo, ObserverKind::Tosmo] {
        let mut observer = AnyObserver::new(&scenario, kind, &state);
        c.bench_function(&format!("observer/{}", kind.name()), |b| {
            b.iter(|| observer.update(black_box(&state), black_box(&torque), black_box(&state), scenario.dt))
        });
    }

    let mut plant = laws::plant(&scenario, state);
    c.bench_function("plant/euler_step", |b| {
        b.iter(|| {
            plant.state = state;
            plant.step(black_box(&torque), time, scenario.dt)
        })
    });

    let mut gate = Gate::new(laws::hold_law(&scenario), scenario.torque_limit, scenario.policy);
    let error = state.position - reference.position;
    c.bench_function("gate/decide", |b| {
        b.iter(|| gate.decide(&state, &error, black_box(Candidate::Arrived(torque)), false))
    });
}

criterion_group!(step, benches);
criterion_main!(step);
