//! One step of each controller, each observer, the plant, the gate and the reference, and the model functions
//! the steps call (H, C p' + g, g), per shipped arm: the paper's arm (3 joints, closed form), the UR5 (6) and the
//! Panda (7) from their URDFs (criterion). Target: each step under 2 us on the 2-core VM at 7 joints.
//! `cargo bench -p control-core --bench step` (a filter such as `panda-7/` selects one arm).

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use control_core::arm::ArmModel;
use control_core::controller::ControlInput;
use control_core::model::{Dynamics, SerialChain};
use control_core::observer::UncertaintyObserver;
use control_core::safety::Candidate;
use control_core::state::JointState;
use control_core::unpad;
use control_scenario::laws;
use control_scenario::scenario::{ControllerKind, FrictionModel, ObserverKind, Scenario};
use control_scenario::urdf::shipped_arm;
use criterion::{criterion_group, criterion_main, Criterion};

/// A state from one second into a tuned APPTMC run, so every step works on realistic values.
fn warmed_state<const N: usize>(scenario: &Scenario) -> (JointState<N>, nalgebra::SVector<f64, N>) {
    let options = control_scenario::sim::OfflineOptions { shadow: None, faults: Vec::new() };
    let short = scenario.with_duration(1.0).expect("valid duration");
    let run = control_scenario::sim::run_offline(&short, &options).expect("runs");
    let last = run.records.last().expect("records");
    (JointState { position: unpad(&last.state.position), velocity: unpad(&last.state.velocity) }, unpad(&last.torque))
}

fn benches(c: &mut Criterion) {
    let paper = Scenario::preset("tuned").expect("preset");
    bench_arm::<3>(c, &paper, "arm3");
    // The shipped scenarios: each arm on its circle.
    let ur5 = Scenario::from_file_or_name(Path::new("ur5"), None).expect("the UR5 scenario loads");
    bench_arm::<6>(c, &ur5, "ur5");
    let panda = Scenario::from_file_or_name(Path::new("panda"), None).expect("the Panda scenario loads");
    bench_arm::<7>(c, &panda, "panda");
}

fn bench_arm<const N: usize>(c: &mut Criterion, scenario: &Scenario, arm: &str) {
    let (state, torque) = warmed_state::<N>(scenario);
    let trajectory = laws::trajectory::<N>(scenario).expect("reference");
    let time = 1.0;
    let reference = trajectory.joint_reference(time).expect("reachable");
    let estimate = nalgebra::SVector::<f64, N>::from_fn(|i, _| 0.5 * (i + 1) as f64);
    let c = &mut c.benchmark_group(format!("{arm}-{N}"));
    c.sample_size(50).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(1));

    // The model functions on the nominal model, which is what the laws call.
    let model = laws::nominal_model::<N>(scenario);
    let (position, velocity) = (state.position, state.velocity);
    c.bench_function("model/mass_matrix", |b| b.iter(|| model.mass_matrix(black_box(&position))));
    c.bench_function("model/bias_torque", |b| b.iter(|| model.bias_torque(black_box(&position), black_box(&velocity))));
    c.bench_function("model/gravity_vector", |b| b.iter(|| model.gravity_vector(black_box(&position))));
    if let ArmModel::Paper(_) = model {
        // The same arm as a chain from its URDF: the generic algorithms at 3 joints.
        let chain: SerialChain<N> = shipped_arm("arm3")
            .and_then(|arm| arm.description().ok())
            .and_then(|description| description.chain::<N>().ok())
            .expect("the shipped arm3 is a 3-joint chain");
        c.bench_function("chain/mass_matrix", |b| b.iter(|| chain.mass_matrix(black_box(&position))));
        c.bench_function("chain/bias_torque", |b| {
            b.iter(|| chain.bias_torque(black_box(&position), black_box(&velocity)))
        });
        c.bench_function("chain/gravity_vector", |b| b.iter(|| chain.gravity_vector(black_box(&position))));
    }

    c.bench_function("reference/joint_reference", |b| b.iter(|| trajectory.joint_reference(black_box(time))));
    // Building the reference before the run: the inverse-kinematics table of a tip path on an arm from a URDF.
    c.bench_function("reference/build", |b| b.iter(|| laws::trajectory::<N>(black_box(scenario))));

    for kind in ControllerKind::WITH_REFERENCE {
        let mut controller = laws::controller::<N>(scenario, kind);
        let input = ControlInput { time, state, reference, uncertainty_estimate: estimate, dt: scenario.dt };
        controller.step(&input).expect("first step");
        c.bench_function(&format!("controller/{}", kind.name()), |b| b.iter(|| controller.step(black_box(&input))));
    }

    for kind in [ObserverKind::Usosmo, ObserverKind::Tosmo] {
        let mut observer = laws::observer(scenario, kind, &state);
        c.bench_function(&format!("observer/{}", kind.name()), |b| {
            b.iter(|| observer.update(black_box(&state), black_box(&torque), black_box(&state), scenario.dt))
        });
    }

    // The scenario's friction model: Table 3's sign on the paper's arm, stiction as a constraint on the URDF arms.
    let mut plant = laws::plant(scenario, state);
    c.bench_function("plant/step", |b| {
        b.iter(|| {
            plant.state = state;
            plant.step(black_box(&torque), time, scenario.dt)
        })
    });
    if scenario.uncertainty.friction_model == FrictionModel::Stick {
        // Every joint at rest under gravity compensation: the friction bound holds them all.
        let rest = control_core::state::JointState { position: state.position, velocity: nalgebra::SVector::zeros() };
        let holding = laws::true_model::<N>(scenario).bias_torque(&rest.position, &rest.velocity);
        c.bench_function("plant/step_at_rest", |b| {
            b.iter(|| {
                plant.state = rest;
                plant.step(black_box(&holding), time, scenario.dt)
            })
        });
    }

    let mut gate = laws::gate::<N>(scenario);
    let error = state.position - reference.position;
    c.bench_function("gate/decide", |b| {
        b.iter(|| gate.decide(&state, &error, black_box(Candidate::Arrived(torque)), false))
    });
}

criterion_group!(step, benches);
criterion_main!(step);
