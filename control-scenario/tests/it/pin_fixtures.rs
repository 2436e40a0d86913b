//! The chains of the shipped arms against Pinocchio 4.1 (fixtures written by `tools/pin_fixtures.py` from the same
//! URDF files), and their energy identities.

use std::path::Path;

use control_core::model::{Dynamics, SerialChain};
use control_scenario::urdf::{shipped_arm, ArmDescription};
use nalgebra::{DMatrix, SMatrix, SVector};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    pinocchio_version: String,
    base: String,
    tip: String,
    joints: Vec<String>,
    states: Vec<State>,
}

#[derive(Deserialize)]
struct State {
    q: Vec<f64>,
    dq: Vec<f64>,
    ddq: Vec<f64>,
    mass_matrix: Vec<Vec<f64>>,
    gravity: Vec<f64>,
    coriolis: Vec<f64>,
    rnea: Vec<f64>,
    tip_position: Vec<f64>,
    tip_rotation: Vec<Vec<f64>>,
    jacobian: Vec<Vec<f64>>,
    jdot_dq: Vec<f64>,
}

/// The fixture of one arm.
fn load_fixture(arm: &str) -> Fixture {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/pin_{arm}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("parsing {}: {e}", path.display()))
}

fn matrix(rows: &[Vec<f64>]) -> DMatrix<f64> {
    DMatrix::from_fn(rows.len(), rows[0].len(), |r, c| rows[r][c])
}

fn column(values: &[f64]) -> DMatrix<f64> {
    DMatrix::from_column_slice(values.len(), 1, values)
}

/// |ours - reference| <= 1e-9 max(1, |reference|), Frobenius norms.
fn check_close(what: &str, arm: &str, state_idx: usize, ours: DMatrix<f64>, reference: DMatrix<f64>) {
    assert_eq!(ours.shape(), reference.shape(), "{arm} state {state_idx}: {what} has the wrong shape");
    let error = (&ours - &reference).norm();
    let bound = 1e-9 * reference.norm().max(1.0);
    assert!(error <= bound, "{arm} state {state_idx}: {what} differs from Pinocchio by {error:e} (bound {bound:e})");
}

fn dynamic<const R: usize, const C: usize>(m: SMatrix<f64, R, C>) -> DMatrix<f64> {
    DMatrix::from_column_slice(R, C, m.as_slice())
}

fn check_arm<const N: usize>(arm: &str) {
    let fixture = load_fixture(arm);
    assert!(fixture.pinocchio_version.starts_with("4."), "fixtures from Pinocchio {}", fixture.pinocchio_version);
    let shipped = shipped_arm(arm).unwrap_or_else(|| panic!("{arm} is shipped"));
    assert_eq!((shipped.base_link, shipped.tip_link), (fixture.base.as_str(), fixture.tip.as_str()));
    let description = shipped.description().unwrap_or_else(|e| panic!("{arm} loads: {e}"));
    assert_eq!(description.dof(), N);
    assert_eq!(description.joint_names(), fixture.joints.as_slice());
    let chain: SerialChain<N> = description.chain().unwrap_or_else(|e| panic!("{arm} as a {N}-joint chain: {e}"));
    assert_eq!(fixture.states.len(), 20);
    for (idx, state) in fixture.states.iter().enumerate() {
        let q = SVector::<f64, N>::from_column_slice(&state.q);
        let dq = SVector::<f64, N>::from_column_slice(&state.dq);
        let ddq = SVector::<f64, N>::from_column_slice(&state.ddq);
        for (joint_idx, limits) in description.limits().iter().enumerate() {
            assert!((limits.position_lower..=limits.position_upper).contains(&q[joint_idx]));
        }
        check_close("mass matrix", arm, idx, dynamic(chain.mass_matrix(&q)), matrix(&state.mass_matrix));
        check_close("gravity", arm, idx, dynamic(chain.gravity_vector(&q)), column(&state.gravity));
        check_close(
            "C q' (Christoffel)",
            arm,
            idx,
            dynamic(chain.coriolis_matrix(&q, &dq) * dq),
            column(&state.coriolis),
        );
        check_close(
            "C q' (Newton-Euler)",
            arm,
            idx,
            dynamic(chain.coriolis_times_velocity(&q, &dq)),
            column(&state.coriolis),
        );
        check_close("rnea torque", arm, idx, dynamic(chain.inverse_dynamics(&q, &dq, &ddq)), column(&state.rnea));
        let pose = chain.tip_pose(&q);
        check_close("tip position", arm, idx, dynamic(pose.translation.vector), column(&state.tip_position));
        let rotation = *pose.rotation.to_rotation_matrix().matrix();
        check_close("tip rotation", arm, idx, dynamic(rotation), matrix(&state.tip_rotation));
        check_close("jacobian", arm, idx, dynamic(chain.jacobian(&q)), matrix(&state.jacobian));
        check_close("J' q'", arm, idx, dynamic(chain.jacobian_dot_times_velocity(&q, &dq)), column(&state.jdot_dq));
    }
}

#[test]
fn arm3_matches_pinocchio() {
    check_arm::<3>("arm3");
}

#[test]
fn ur5_matches_pinocchio() {
    check_arm::<6>("ur5");
}

#[test]
fn panda_matches_pinocchio() {
    check_arm::<7>("panda");
}

/// Power identity d/dt (T + V) = q' . tau for tau = RNEA(q, q', q''), with H' along q' by central differences; and
/// g = dV/dq. Both hold for the Christoffel C (q'^T (H' - 2C) q' = 0), which the first checks through RNEA.
fn check_energy<const N: usize>(arm: &str) {
    let chain: SerialChain<N> = shipped_arm(arm)
        .map(|a| a.description().and_then(|d| d.chain()))
        .unwrap_or_else(|| panic!("{arm} is shipped"))
        .unwrap_or_else(|e| panic!("{arm} loads: {e}"));
    let step = 1e-6;
    for state in &load_fixture(arm).states {
        let q = SVector::<f64, N>::from_column_slice(&state.q);
        let dq = SVector::<f64, N>::from_column_slice(&state.dq);
        let ddq = SVector::<f64, N>::from_column_slice(&state.ddq);
        let h = chain.mass_matrix(&q);
        let h_dot = (chain.mass_matrix(&(q + dq * step)) - chain.mass_matrix(&(q - dq * step))) / (2.0 * step);
        let g = chain.gravity_vector(&q);
        let energy_rate = dq.dot(&(h * ddq)) + 0.5 * dq.dot(&(h_dot * dq)) + g.dot(&dq);
        let power = dq.dot(&chain.inverse_dynamics(&q, &dq, &ddq));
        let scale = power.abs().max(energy_rate.abs()).max(1.0);
        assert!((energy_rate - power).abs() < 1e-7 * scale, "{arm}: d(T+V)/dt = {energy_rate}, q'.tau = {power}");
        let n = h_dot - chain.coriolis_matrix(&q, &dq) * 2.0;
        assert!((n + n.transpose()).amax() < 1e-7 * h.amax().max(1.0), "{arm}: H' - 2C is not skew");
        for joint_idx in 0..N {
            let mut dq_i = SVector::<f64, N>::zeros();
            dq_i[joint_idx] = step;
            let slope = (chain.potential_energy(&(q + dq_i)) - chain.potential_energy(&(q - dq_i))) / (2.0 * step);
            assert!((slope - g[joint_idx]).abs() < 1e-6 * g.amax().max(1.0), "{arm}: dV/dq{joint_idx} = {slope}");
        }
    }
}

#[test]
fn shipped_arms_conserve_energy() {
    check_energy::<3>("arm3");
    check_energy::<6>("ur5");
    check_energy::<7>("panda");
}

#[test]
fn shipped_arms_have_their_dof_and_payload() {
    for arm in control_scenario::urdf::SHIPPED_ARMS {
        let description = arm.description().unwrap_or_else(|e| panic!("{} loads: {e}", arm.name));
        assert_eq!(description.dof(), arm.dof, "{}", arm.name);
        assert_eq!((description.base_link(), description.tip_link()), (arm.base_link, arm.tip_link));
    }
    // The Panda's last body is link 7 with the hand and both fingers: 0.735522 + 0.73 + 2 x 0.015 kg.
    let panda = ArmDescription::from_urdf_str(control_scenario::urdf::PANDA_URDF, None, Some("panda_link8"))
        .unwrap_or_else(|e| panic!("panda loads: {e}"));
    let last = panda.inertials()[6].mass;
    assert!((last - (0.735522 + 0.73 + 0.03)).abs() < 1e-12, "payload mass {last}");
}
