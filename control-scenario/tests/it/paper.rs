//! Section 4 of the paper reproduced offline: band, ranking, observer, determinism.

use control_scenario::scenario::{ControllerKind, ObserverKind, Scenario};
use control_scenario::sim::{run_offline, OfflineOptions, OfflineRun};

fn run(preset: &str, controller: ControllerKind) -> OfflineRun {
    let scenario = Scenario::preset(preset).expect("preset loads").with_laws(controller, ObserverKind::Usosmo);
    run_offline(&scenario, &control_scenario::sim::default_options(&scenario)).expect("the run completes")
}

#[test]
fn apptmc_keeps_every_joint_inside_the_prescribed_band_on_both_presets() {
    for preset in ["paper", "tuned"] {
        let r = run(preset, ControllerKind::Apptmc);
        assert_eq!(r.figures.cycles, 20_000);
        assert_eq!(
            r.figures.ppf_violations, 0,
            "{preset}: violations per joint {:?}",
            r.figures.ppf_violations_per_joint
        );
        assert_eq!(r.figures.hold_cycles, 0, "{preset}");
        assert_eq!(r.figures.rearm_cycles, 0, "{preset}");
    }
}

/// The digest of the paper preset's 20 s run (x86_64 Linux, IEEE 754 binary64): the plant of Table 3 under
/// explicit Euler and the laws in their fixed order of operations. A change to any of them changes it.
const PAPER_TRAJECTORY_SHA256: &str = "3766c6465440537d1fb7556e3d7dcd0c2522e8292e1a512368e87fcd677c37a1";

#[test]
fn the_paper_preset_gives_its_known_trajectory_digest() {
    let r = run("paper", ControllerKind::Apptmc);
    assert_eq!(r.figures.trajectory_sha256, PAPER_TRAJECTORY_SHA256);
}

#[test]
fn tuned_apptmc_tracks_to_the_order_of_table_5() {
    let r = run("tuned", ControllerKind::Apptmc);
    for (joint_idx, rmse) in r.figures.rmse.joint.iter().enumerate() {
        assert!(*rmse <= 1e-6, "joint {joint_idx} RMSE {rmse:e} rad");
    }
}

#[test]
fn tuned_ranking_apptmc_ftsmc_tsmc_smc() {
    let mean = |c| {
        let r = run("tuned", c);
        r.figures.rmse.joint.iter().sum::<f64>() / 3.0
    };
    let (a, f, t, s) = (
        mean(ControllerKind::Apptmc),
        mean(ControllerKind::Ftsmc),
        mean(ControllerKind::Tsmc),
        mean(ControllerKind::Smc),
    );
    assert!(a < f && f <= t && t < s, "APPTMC {a:e} FTSMC {f:e} TSMC {t:e} SMC {s:e}");
}

#[test]
fn usosmo_converges_quickly_and_before_the_tosmo() {
    let r = run("tuned", ControllerKind::Apptmc);
    let usosmo = r.figures.observer.convergence_s.expect("USOSMO converges");
    let tosmo = r.figures.observer.shadow_convergence_s.expect("TOSMO converges");
    assert!(usosmo < 0.5, "USOSMO converged at {usosmo} s");
    assert!(usosmo < tosmo, "USOSMO {usosmo} s, TOSMO {tosmo} s");
}

#[test]
fn two_runs_give_the_same_trajectory_hash() {
    let a = run("paper", ControllerKind::Apptmc);
    let b = run("paper", ControllerKind::Apptmc);
    assert_eq!(a.figures.trajectory_sha256, b.figures.trajectory_sha256);
    assert_eq!(a.figures.trajectory_sha256.len(), 64);
    let other = run("tuned", ControllerKind::Apptmc);
    assert_ne!(a.figures.trajectory_sha256, other.figures.trajectory_sha256);
}

#[test]
fn apptmc_torque_is_smoother_than_every_baseline() {
    let ours = run("tuned", ControllerKind::Apptmc).figures.chattering.mean;
    for baseline in [ControllerKind::Smc, ControllerKind::Tsmc, ControllerKind::Ftsmc] {
        let theirs = run("tuned", baseline).figures.chattering.mean;
        for joint_idx in 0..3 {
            assert!(ours[joint_idx] < theirs[joint_idx], "{baseline:?} joint {joint_idx}: {ours:?} vs {theirs:?}");
        }
    }
}

#[test]
fn a_non_finite_state_is_left_out_of_the_rmse_and_counted() {
    let scenario = Scenario::preset("tuned").expect("preset loads");
    let r = run("tuned", ControllerKind::Apptmc);
    assert_eq!(r.figures.rmse.non_finite, 0, "a clean run has no non-finite record");
    let bad_idx = 10_000;
    assert!(r.records[bad_idx].time > scenario.metrics.rmse_from, "the record is inside the RMSE window");
    let mut corrupt = r.records.clone();
    corrupt[bad_idx].state.position[0] = f64::NAN;
    let mut without = r.records.clone();
    without.remove(bad_idx);

    let figures = control_scenario::metrics::scenario_figures(&corrupt, &scenario);
    let reference = control_scenario::metrics::scenario_figures(&without, &scenario);
    assert_eq!(figures.rmse.non_finite, 1);
    assert!(figures
        .rmse
        .joint
        .iter()
        .chain([figures.rmse.x, figures.rmse.y, figures.rmse.z].iter())
        .all(|v| v.is_finite()));
    assert_eq!(figures.rmse.joint, reference.rmse.joint, "the RMSE is that of the other records");
    assert_eq!(
        [figures.rmse.x, figures.rmse.y, figures.rmse.z],
        [reference.rmse.x, reference.rmse.y, reference.rmse.z]
    );
    assert!(figures.max_error_after.iter().all(|v| v.is_finite()), "the largest error ignores the NaN");
}

#[test]
fn the_computed_torque_pd_places_the_error_dynamics_it_is_given_on_an_exact_model() {
    // No model error, no friction, no disturbance: e'' + 2 w e' + w^2 e = 0 from e(0) = e0, e'(0) = 0, under the
    // plant's explicit Euler steps; the reference's own curvature adds O(dt^2) per step, a few 1e-6 rad in all.
    let text = "[run]\ncontroller = \"ctpd\"\nduration = 1.0\n[arm]\nmodel_error = 0.0\n\
                [uncertainty]\nfriction_coulomb = 0.0\nfriction_viscous = 0.0\ndisturbance_amplitude = 0.0\n";
    let scenario = Scenario::from_toml_str(text, Some("paper")).expect("loads");
    let run = run_offline(&scenario, &OfflineOptions { shadow: None, faults: Vec::new() }).expect("runs");
    let w = scenario.computed_torque.natural_frequency;
    let (kp, kd, dt) = (w * w, 2.0 * scenario.computed_torque.damping_ratio * w, scenario.dt);
    let (mut e, mut e_dot) = (0.005, 0.0);
    for (k, r) in run.records.iter().enumerate().take(301) {
        if k % 50 == 0 && k > 0 {
            for joint_idx in 0..3 {
                let got = r.state.position[joint_idx] - r.reference.position[joint_idx];
                assert!(
                    (got - e).abs() < 0.01 * e.abs() + 5e-6,
                    "cycle {k}, joint {joint_idx}: e {got:e}, expected {e:e}"
                );
            }
        }
        (e, e_dot) = (e + dt * e_dot, e_dot + dt * (-kp * e - kd * e_dot));
    }
}
