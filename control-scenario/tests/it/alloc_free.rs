//! A counting allocator proves that the per-cycle step functions allocate nothing after warm-up.

use control_core::controller::ControlInput;
use control_core::observer::UncertaintyObserver;
use control_core::safety::Candidate;
use control_scenario::laws;
use control_scenario::scenario::{ControllerKind, ObserverKind, Scenario};
use stack_test_support::alloc::{allocations, CountingAllocator};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Runs `cycles` cycles of plant, observer, controller and gate with the library's step functions only.
fn cycle_allocations(controller_kind: ControllerKind, observer_kind: ObserverKind, cycles: u64) -> u64 {
    let scenario = Scenario::preset("tuned").expect("preset").with_laws(controller_kind, observer_kind);
    cycle_allocations_joints::<3>(&scenario, controller_kind, observer_kind, cycles)
}

fn cycle_allocations_joints<const N: usize>(
    scenario: &Scenario,
    controller_kind: ControllerKind,
    observer_kind: ObserverKind,
    cycles: u64,
) -> u64 {
    let scenario = scenario.clone();
    let trajectory = laws::trajectory::<N>(&scenario).expect("reference");
    let initial = laws::initial_state::<N>(&scenario).expect("reachable");
    let mut plant = laws::plant(&scenario, initial);
    let mut observer = laws::observer(&scenario, observer_kind, &initial);
    let mut controller = laws::controller::<N>(&scenario, controller_kind);
    let mut gate = laws::gate::<N>(&scenario);
    let mut checkpoint = [0.0f64; 128];
    let mut previous = None;
    let mut estimate = observer.estimate();
    let mut count_from = None;
    for seq in 0..cycles * 2 {
        if seq == cycles {
            // Warm-up done: count from here.
            count_from = Some(allocations());
        }
        let time = laws::cycle_time(seq, scenario.dt);
        let state = plant.state;
        if let Some((before, applied)) = previous {
            estimate = observer.update(&before, &applied, &state, scenario.dt).expect("finite");
        }
        let reference = trajectory.joint_reference(time).expect("reachable");
        let input = ControlInput { time, state, reference, uncertainty_estimate: estimate, dt: scenario.dt };
        let candidate = controller.step(&input).map_or(Candidate::Missing, |o| Candidate::Arrived(o.torque));
        let decision = gate.decide(&state, &(state.position - reference.position), candidate, seq % 97 == 0);
        let n = controller.save(&mut checkpoint);
        controller.restore(&checkpoint[..n]).expect("restores");
        let n = observer.save(&mut checkpoint);
        observer.restore(&checkpoint[..n]).expect("restores");
        plant.step(&decision.torque, time, scenario.dt).expect("steps");
        previous = Some((state, decision.torque));
    }
    allocations() - count_from.expect("counted")
}

#[test]
fn step_functions_allocate_nothing() {
    for (controller, observer) in [
        (ControllerKind::Apptmc, ObserverKind::Usosmo),
        (ControllerKind::Apptmc, ObserverKind::Tosmo),
        (ControllerKind::Smc, ObserverKind::Usosmo),
        (ControllerKind::Tsmc, ObserverKind::Usosmo),
        (ControllerKind::Ftsmc, ObserverKind::Tosmo),
    ] {
        assert_eq!(cycle_allocations(controller, observer, 2000), 0, "{controller:?} with {observer:?}");
    }
}

#[test]
fn the_counter_counts() {
    let before = allocations();
    let v: Vec<u64> = std::hint::black_box(Vec::with_capacity(16));
    drop(v);
    assert_eq!(allocations() - before, 1);
}

#[test]
fn chain_dynamics_and_kinematics_allocate_nothing() {
    use control_core::model::{Dynamics, SerialChain};
    use control_scenario::urdf::shipped_arm;
    use nalgebra::SVector;
    let chain: SerialChain<7> = match shipped_arm("panda").map(|arm| arm.description().and_then(|d| d.chain())) {
        Some(Ok(chain)) => chain,
        other => panic!("the Panda loads: {other:?}"),
    };
    let mut q = SVector::<f64, 7>::from_column_slice(&[0.1, -0.4, 0.3, -1.8, 0.2, 1.6, 0.5]);
    let dq = SVector::<f64, 7>::from_element(0.3);
    let before = allocations();
    let mut sink = 0.0;
    for _ in 0..200 {
        sink += chain.mass_matrix(&q)[(0, 0)]
            + (chain.coriolis_matrix(&q, &dq) * dq)[1]
            + chain.coriolis_times_velocity(&q, &dq)[2]
            + chain.gravity_vector(&q)[3]
            + chain.inverse_dynamics(&q, &dq, &dq)[4]
            + chain.tip_pose(&q).translation.vector[0]
            + chain.jacobian(&q)[(0, 5)]
            + chain.jacobian_dot_times_velocity(&q, &dq)[0];
        q += dq * 1e-3;
    }
    assert_eq!(allocations() - before, 0);
    assert!(std::hint::black_box(sink).is_finite());
}

#[test]
fn trajectory_references_allocate_nothing() {
    use control_core::kinematics::Arm3Kinematics;
    use control_core::model::ArmParams;
    use control_core::reference::{CartesianPath, Circle, IkTableSettings, JointTrajectory, TrajectorySpec, Waypoints};
    use control_scenario::trajectory::parse_joint_csv;
    use nalgebra::Vector3;

    let arm = Arm3Kinematics::from_params(&ArmParams::paper());
    let settings = IkTableSettings::new(Vector3::new(0.0, 1.0, -1.5), Vector3::zeros());
    let circle = Circle::new(Vector3::new(0.5, 0.0, 0.5), 0.1, Vector3::y(), Vector3::z(), 1.5, 0.0).expect("valid");
    let csv = "t,q1,q2,q3\n0,0,0,0\n0.3,0.1,0.2,0.3\n0.7,0.2,0.1,0.0\n2.0,0.0,0.0,0.1\n";
    let waypoints = Waypoints::new(
        vec![0.0, 0.5, 1.2, 1.9],
        vec![Vector3::zeros(), Vector3::new(0.1, 0.2, 0.3), Vector3::new(0.3, 0.0, -0.2), Vector3::zeros()],
    )
    .expect("valid");
    let specs = [
        TrajectorySpec::Cartesian(CartesianPath::Circle(circle)),
        TrajectorySpec::Paper,
        TrajectorySpec::JointWaypoints(waypoints),
        TrajectorySpec::JointTable(parse_joint_csv::<3>(csv).expect("parses")),
    ];
    for spec in specs {
        let name = format!("{spec:?}").chars().take(40).collect::<String>();
        let trajectory = JointTrajectory::new(spec, &arm, &settings, 2.0).expect("builds");
        let before = allocations();
        let mut sum = 0.0;
        for seq in 0..2000u64 {
            let time = seq as f64 * 1e-3 + 0.5e-3;
            let reference = trajectory.joint_reference(time);
            sum += reference.position[0] + reference.velocity[1] + reference.acceleration[2];
            if let Some(tip) = trajectory.cartesian(time) {
                sum += tip.position[0];
            }
        }
        std::hint::black_box(sum);
        assert_eq!(allocations() - before, 0, "{name}");
    }
}
