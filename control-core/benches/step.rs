//! One step of each controller, each observer, the plant, the gate and the reference (criterion), per shipped
//! arm. Target: each under 2 us on the 2-core VM at 7 joints. `cargo bench -p control-core --bench step`

use std::hint::black_box;

use control_core::controller::ControlInput;
use control_core::laws::{self, AnyController, AnyObserver};
use control_core::observer::UncertaintyObserver;
use control_core::safety::Candidate;
use control_core::scenario::{ControllerKind, ObserverKind, Scenario};
use control_core::state::JointState;
use control_core::unpad;
use criterion::{criterion_group, criterion_main, Criterion};

/// A state from one second into a tuned APPTMC run, so every step works on realistic values.
fn warmed_state<const N: usize>(scenario: &Scenario) -> (JointState<N>, nalgebra::SVector<f64, N>) {
    let options = control_core::sim::OfflineOptions { shadow: None, faults: Vec::new() };
    let short = scenario.with_duration(1.0).expect("valid duration");
    let run = control_core::sim::run_offline(&short, &options).expect("runs");
    let last = run.records.last().expect("records");
    (JointState { position: unpad(&last.state.position), velocity: unpad(&last.state.velocity) }, unpad(&last.torque))
}

fn benches(c: &mut Criterion) {
    let scenario = Scenario::preset("tuned").expect("preset");
    bench_arm::<3>(c, &scenario, "arm3");
}

fn bench_arm<const N: usize>(c: &mut Criterion, scenario: &Scenario, arm: &str) {
    let (state, torque) = warmed_state::<N>(scenario);
    let trajectory = laws::trajectory::<N>(scenario).expect("reference");
    let time = 1.0;
    let reference = trajectory.joint_reference(time).expect("reachable");
    let estimate = nalgebra::SVector::<f64, N>::from_fn(|i, _| 0.5 * (i + 1) as f64);
    let c = &mut c.benchmark_group(format!("{arm}-{N}"));

    c.bench_function("reference/joint_reference", |b| b.iter(|| trajectory.joint_reference(black_box(time))));

    for kind in ControllerKind::ALL {
        let mut controller = AnyController::<N>::new(scenario, kind);
        let input = ControlInput { time, state, reference, uncertainty_estimate: estimate, dt: scenario.dt };
        controller.step(&input).expect("first step");
        c.bench_function(&format!("controller/{}", kind.name()), |b| b.iter(|| controller.step(black_box(&input))));
    }

    for kind in [ObserverKind::Usosmo, ObserverKind::Tosmo] {
        let mut observer = AnyObserver::new(scenario, kind, &state);
        c.bench_function(&format!("observer/{}", kind.name()), |b| {
            b.iter(|| observer.update(black_box(&state), black_box(&torque), black_box(&state), scenario.dt))
        });
    }

    let mut plant = laws::plant(scenario, state);
    c.bench_function("plant/euler_step", |b| {
        b.iter(|| {
            plant.state = state;
            plant.step(black_box(&torque), time, scenario.dt)
        })
    });

    let mut gate = laws::gate::<N>(scenario);
    let error = state.position - reference.position;
    c.bench_function("gate/decide", |b| {
        b.iter(|| gate.decide(&state, &error, black_box(Candidate::Arrived(torque)), false))
    });
}

criterion_group!(step, benches);
criterion_main!(step);
