//! The paper's arm in closed form against its URDF (`assets/arm3.urdf`) as a generic chain: the same dynamics
//! and the same tool frame; and its parameters round trip through TOML.

use control_core::kinematics::Arm3Kinematics;
use control_core::model::{Arm3, ArmParams, Dynamics, SerialChain};
use control_scenario::urdf::{chain_from_urdf_str, ARM3_URDF};
use nalgebra::{Matrix3, Vector3};

/// Random-but-fixed joint positions (rad) and velocities (rad/s), including q_d(0) of trajectory (32).
const STATES: [([f64; 3], [f64; 3]); 6] = [
    ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    ([0.2311, 1.1698, -1.1606], [0.1, -0.05, 0.08]),
    ([0.3, -0.7, 1.2], [1.5, -2.0, 0.7]),
    ([-2.1, 2.4, -0.35], [-0.4, 0.9, 3.1]),
    ([1.0, 0.5, -2.8], [2.2, 1.3, -1.7]),
    ([3.0, -1.9, 0.05], [-3.0, 0.2, 0.6]),
];

const CONFIGURATIONS: [[f64; 3]; 6] = [
    [0.0, 0.0, 0.0],
    [0.2311, 1.1698, -1.1606],
    [0.3, -0.7, 1.2],
    [-2.1, 2.4, -0.35],
    [1.0, 0.5, -2.8],
    [3.0, -1.9, 0.05],
];

fn state(case: &([f64; 3], [f64; 3])) -> (Vector3<f64>, Vector3<f64>) {
    (Vector3::from(case.0), Vector3::from(case.1))
}

fn arm() -> Arm3 {
    Arm3::new(ArmParams::paper())
}

fn kinematics() -> Arm3Kinematics {
    Arm3Kinematics::from(&ArmParams::paper())
}

fn urdf_chain() -> SerialChain<3> {
    match chain_from_urdf_str::<3>(ARM3_URDF) {
        Ok(chain) => chain,
        Err(e) => panic!("the shipped URDF must load: {e}"),
    }
}

/// Largest absolute entry of a matrix.
fn max_abs(m: &Matrix3<f64>) -> f64 {
    m.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()))
}

#[test]
fn closed_form_matches_urdf_chain() {
    let arm = arm();
    let chain = urdf_chain();
    for case in &STATES {
        let (q, dq) = state(case);
        let h_err = max_abs(&(arm.mass_matrix(&q) - chain.mass_matrix(&q)));
        let g_err = (arm.gravity_vector(&q) - chain.gravity_vector(&q)).amax();
        // The chain's bias minus its gravity is C(q, q') q' computed exactly by Newton-Euler.
        let coriolis_torque = chain.bias_vector(&q, &dq) - chain.gravity_vector(&q);
        let c_err = (arm.coriolis_matrix(&q, &dq) * dq - coriolis_torque).amax();
        assert!(h_err < 1e-10, "H differs by {h_err} at {q:?}");
        assert!(g_err < 1e-10, "g differs by {g_err} at {q:?}");
        assert!(c_err < 1e-10, "C q' differs by {c_err} at {q:?}");
    }
}

#[test]
fn inverse_dynamics_matches_newton_euler() {
    let arm = arm();
    let chain = urdf_chain();
    let accelerations = [[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [-0.5, 4.0, -1.5]];
    for (case, ddq) in STATES.iter().zip(accelerations.iter().cycle()) {
        let (q, dq) = state(case);
        let ddq = Vector3::from(*ddq);
        let tau = arm.inverse_dynamics(&q, &dq, &ddq);
        let expected = arm.mass_matrix(&q) * ddq + arm.coriolis_matrix(&q, &dq) * dq + arm.gravity_vector(&q);
        assert!((tau - expected).amax() < 1e-12);
        let rnea_err = (tau - chain.inverse_dynamics(&q, &dq, &ddq)).amax();
        assert!(rnea_err < 1e-10, "tau differs from RNEA by {rnea_err} at {q:?}");
    }
}

#[test]
fn forward_kinematics_matches_urdf_frames() {
    let chain = match chain_from_urdf_str::<3>(ARM3_URDF) {
        Ok(chain) => chain,
        Err(e) => panic!("the shipped URDF must load: {e}"),
    };
    let kinematics = kinematics();
    for q in CONFIGURATIONS {
        let q = Vector3::from(q);
        // The tool sits at l3 along link 3's x axis.
        let tool = chain.link_poses(&q)[2] * nalgebra::Point3::new(kinematics.l3, 0.0, 0.0);
        assert!((tool.coords - kinematics.forward_kinematics(&q)).amax() < 1e-14, "at {q:?}");
    }
}

#[test]
fn params_round_trip_through_toml_and_reject_unknown_keys() {
    let params = ArmParams::paper();
    let text = match toml::to_string(&params) {
        Ok(text) => text,
        Err(e) => panic!("serialize: {e}"),
    };
    let back: ArmParams = match toml::from_str(&text) {
        Ok(back) => back,
        Err(e) => panic!("deserialize: {e}"),
    };
    assert_eq!(back, params);
    let with_typo = format!("{text}\nlink_length = [1.0, 1.0, 1.0]\n");
    assert!(toml::from_str::<ArmParams>(&with_typo).is_err());
}
