//! Every arm the stack runs: the paper's closed form against the generic chain, every joint count from 1 to
//! MAX_JOINTS end to end, the shipped scenarios inside their band, and the refusals before a run.

use control_core::arm::ArmModel;
use control_core::model::Dynamics;
use control_core::MAX_JOINTS;
use control_scenario::feasibility::{self, Infeasible};
use control_scenario::scenario::{Scenario, ScenarioLoadError, SHIPPED_SCENARIOS};
use control_scenario::sim::run_offline;
use control_scenario::urdf::shipped_arm;
use nalgebra::Vector3;

/// Marsaglia's xorshift64, so that the random states are the same on every run.
struct XorShift(u64);

impl XorShift {
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn relative_error(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1.0)
}

#[test]
fn the_closed_form_equals_the_generic_chain_over_10000_random_states() {
    let paper = ArmModel::<3>::paper().expect("3 joints");
    let description = shipped_arm("arm3").expect("shipped").description().expect("loads");
    let chain: ArmModel<3> = ArmModel::Chain(description.chain::<3>().expect("3 joints"));
    let mut rng = XorShift(0x5eed_0a11_2026);
    let mut worst = 0.0f64;
    for _ in 0..10_000 {
        let q = Vector3::from_fn(|_, _| rng.uniform(-std::f64::consts::PI, std::f64::consts::PI));
        let dq = Vector3::from_fn(|_, _| rng.uniform(-3.0, 3.0));
        let pairs: [(Vec<f64>, Vec<f64>); 5] = [
            (paper.mass_matrix(&q).as_slice().to_vec(), chain.mass_matrix(&q).as_slice().to_vec()),
            (paper.gravity_vector(&q).as_slice().to_vec(), chain.gravity_vector(&q).as_slice().to_vec()),
            (paper.bias_torque(&q, &dq).as_slice().to_vec(), chain.bias_torque(&q, &dq).as_slice().to_vec()),
            (paper.tip_position(&q).as_slice().to_vec(), chain.tip_position(&q).as_slice().to_vec()),
            (paper.position_jacobian(&q).as_slice().to_vec(), chain.position_jacobian(&q).as_slice().to_vec()),
        ];
        for (closed, generic) in &pairs {
            for (a, b) in closed.iter().zip(generic) {
                worst = worst.max(relative_error(*a, *b));
            }
        }
    }
    assert!(worst < 1e-9, "the closed form and the chain differ by {worst:e} (relative)");
}

/// A URDF of `n` revolute joints alternating about z and y, each link 0.3 m long and 2 kg, with limits.
fn chain_urdf(n: usize) -> String {
    let mut text = String::from("<robot name=\"chain\">\n<link name=\"base\"/>\n");
    for j in 1..=n {
        let axis = if j % 2 == 1 { "0 0 1" } else { "0 1 0" };
        let parent = if j == 1 { "base".to_string() } else { format!("link{}", j - 1) };
        let z = if j == 1 { 0.1 } else { 0.3 };
        text.push_str(&format!(
            "<link name=\"link{j}\"><inertial><origin xyz=\"0 0 0.15\"/><mass value=\"2.0\"/>\
             <inertia ixx=\"0.02\" iyy=\"0.02\" izz=\"0.005\" ixy=\"0\" ixz=\"0\" iyz=\"0\"/></inertial></link>\n\
             <joint name=\"joint{j}\" type=\"revolute\"><parent link=\"{parent}\"/><child link=\"link{j}\"/>\
             <origin xyz=\"0 0 {z}\"/><axis xyz=\"{axis}\"/><limit lower=\"-2.5\" upper=\"2.5\" velocity=\"2.0\" effort=\"200\"/></joint>\n"
        ));
    }
    text.push_str("</robot>\n");
    text
}

/// A scenario on the `n`-joint chain of [`chain_urdf`] (written under `dir`) tracking joint waypoints.
fn chain_scenario(dir: &std::path::Path, n: usize, extra: &str) -> Result<Scenario, ScenarioLoadError> {
    std::fs::create_dir_all(dir).expect("test directory");
    let urdf = dir.join(format!("chain{n}.urdf"));
    std::fs::write(&urdf, chain_urdf(n)).expect("URDF written");
    let point = |scale: f64| (0..n).map(|j| format!("{}", scale * (0.2 + 0.05 * j as f64))).collect::<Vec<_>>();
    let text = format!(
        "preset = \"tuned\"\n[run]\nduration = 3.0\n[arm]\nurdf = \"{}\"\n\
         [uncertainty]\nfriction_coulomb = 0.01\nfriction_viscous = 0.02\ndisturbance_amplitude = 0.02\n\
         [trajectory]\nkind = \"waypoints\"\nspace = \"joint\"\ntimes = [0.0, 1.5, 3.0]\n\
         points = [[{}], [{}], [{}]]\n{extra}",
        urdf.display(),
        point(0.0).join(", "),
        point(1.0).join(", "),
        point(-0.5).join(", "),
    );
    Scenario::from_toml_str(&text, None)
}

fn test_dir(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("control-core-arms-{}-{name}", std::process::id()))
}

#[test]
fn every_joint_count_from_1_to_max_runs_and_holds_its_band() {
    let dir = test_dir("counts");
    for n in 1..=MAX_JOINTS {
        let scenario = chain_scenario(&dir, n, "").unwrap_or_else(|e| panic!("{n} joints: {e}"));
        assert_eq!(scenario.n_joints, n);
        feasibility::check(&scenario).unwrap_or_else(|e| panic!("{n} joints: {e}"));
        let run = run_offline(&scenario, &control_scenario::sim::default_options(&scenario))
            .unwrap_or_else(|e| panic!("{n} joints: {e}"));
        let figures = &run.figures;
        assert_eq!(figures.cycles, 3000, "{n} joints");
        assert_eq!(figures.rmse.joint.len(), n, "{n} joints: one RMSE per joint");
        assert_eq!(figures.ppf_violations, 0, "{n} joints: band violations {:?}", figures.ppf_violations_per_joint);
        assert_eq!(figures.hold_cycles, 0, "{n} joints");
        // Joints beyond the arm's stay zero in the padded record.
        let last = run.records.last().expect("records");
        assert!(last.state.position.iter().skip(n).all(|v| *v == 0.0), "{n} joints: {:?}", last.state.position);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_shipped_scenarios_hold_their_band() {
    for (name, _) in SHIPPED_SCENARIOS {
        let scenario = Scenario::from_file_or_name(std::path::Path::new(name), None).expect("loads");
        feasibility::check(&scenario).unwrap_or_else(|e| panic!("{name}: {e}"));
        let run = run_offline(&scenario, &control_scenario::sim::default_options(&scenario)).expect("runs");
        let figures = &run.figures;
        assert_eq!(figures.ppf_violations, 0, "{name}: {:?}", figures.ppf_violations_per_joint);
        assert_eq!(figures.hold_cycles, 0, "{name}");
        // The error keeps a margin to the band, and its RMS is a tenth of the band's floor P_inf or less (the
        // Panda's and UR5's joints stick and slip by a few 1e-4 rad under their friction).
        assert!(figures.band_use_peak <= 0.8, "{name}: the error used {:.3} of the band", figures.band_use_peak);
        let floor = scenario.apptmc.ppf.steady_state;
        assert!(
            figures.rmse.joint.iter().all(|e| *e < 0.1 * floor),
            "{name}: joint RMSE {:?} (P_inf {floor})",
            figures.rmse.joint
        );
    }
}

#[test]
fn a_reference_beyond_a_joint_limit_is_refused_naming_the_joint_and_the_time() {
    let dir = test_dir("limits");
    // Joint 2 of the 3-joint chain moves to 3.0 rad at 3 s (1.9 rad/s at most); its URDF range is [-2.5, 2.5].
    let over = "[trajectory]\nkind = \"waypoints\"\nspace = \"joint\"\ntimes = [0.0, 3.0]\n\
                points = [[0.0, 0.0, 0.0], [0.0, 3.0, 0.0]]\n";
    let scenario = chain_scenario(&dir, 3, "").expect("loads");
    let text = scenario
        .to_toml()
        .replace(&scenario.to_toml()[scenario.to_toml().find("[trajectory]").expect("section")..], "")
        + over;
    let scenario = Scenario::from_toml_str(&text, None).expect("loads");
    match feasibility::check(&scenario) {
        Err(Infeasible::Position { joint_idx: 1, value, upper, time, .. }) => {
            assert!(value > upper && upper == 2.5, "{value} {upper}");
            assert!(time > 1.0 && time < 3.0, "{time}");
        }
        other => panic!("expected a position refusal on joint 2, got {other:?}"),
    }
    let message = feasibility::check(&scenario).unwrap_err().to_string();
    assert!(message.contains("joint 2") && message.contains("[-2.5000, 2.5000]"), "{message}");

    // The same move in 0.5 s needs more than the joints' 2 rad/s.
    let fast = over.replace("times = [0.0, 3.0]", "times = [0.0, 0.5]").replace("3.0]]", "2.0]]");
    let text = text.replace(over, &fast);
    let scenario = Scenario::from_toml_str(&text, None).expect("loads");
    match feasibility::check(&scenario) {
        Err(Infeasible::Velocity { joint_idx: 1, value, limit, .. }) => assert!(value > limit && limit == 2.0),
        other => panic!("expected a velocity refusal on joint 2, got {other:?}"),
    }

    // Torque limits below what holding the arm takes: refused on the joint that carries the arm.
    let weak = chain_scenario(&dir, 3, "[limits]\ntorque = [200.0, 1.0, 200.0]\n").expect("loads");
    match feasibility::check(&weak) {
        Err(Infeasible::Torque { joint_idx: 1, limit, .. }) => assert_eq!(limit, 1.0),
        other => panic!("expected a torque refusal on joint 2, got {other:?}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn arm_defaults_come_from_the_urdf() {
    let scenario = Scenario::from_file_or_name(std::path::Path::new("panda"), None).expect("loads");
    let effort = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0];
    assert_eq!(scenario.torque_limit.as_slice(), &effort, "the gate's limits are the URDF's effort limits");
    assert!(scenario.joint_limits.upper.iter().all(|u| u.is_finite()));
    // Kp = w^2 H0_ii(posture): the wrist holds far softer than the shoulder.
    assert!(scenario.hold_stiffness[1] > 50.0 * scenario.hold_stiffness[6], "{}", scenario.hold_stiffness);
}

#[test]
fn bad_arm_and_joint_count_inputs_name_the_key() {
    let cases: [(&str, &[&str]); 4] = [
        (
            "[arm]\nurdf = \"panda\"\n[trajectory]\nkind = \"paper\"\n",
            &["uncertainty.disturbance_amplitude", "3 values", "7 joints"],
        ),
        ("[arm]\nurdf = \"/nonexistent/arm.urdf\"\n", &["arm.urdf", "/nonexistent/arm.urdf"]),
        ("[arm]\ntip = \"tool\"\n", &["arm.tip", "needs arm.urdf"]),
        ("[arm]\nurdf = \"panda\"\ntip = \"no_such_link\"\n", &["arm.urdf", "no_such_link"]),
    ];
    for (text, words) in cases {
        let error = Scenario::from_toml_str(text, None).expect_err(text).to_string();
        for word in words {
            assert!(error.contains(word), "error for {text:?} is {error:?}, which lacks {word:?}");
        }
    }
}

#[test]
fn a_run_until_stopped_needs_a_reference_that_repeats_or_ends() {
    use control_scenario::scenario::UNTIL_STOPPED_CYCLES;
    let paper = Scenario::from_toml_str("[run]\nduration = inf\n", None).expect("loads");
    assert!(paper.until_stopped());
    assert_eq!(paper.cycles, UNTIL_STOPPED_CYCLES);
    let again = Scenario::from_toml_str(&paper.to_toml(), None).expect("its own TOML loads");
    assert!(again.until_stopped(), "inf survives the resolved scenario file");
    assert!(matches!(feasibility::check(&paper), Err(Infeasible::Endless)), "the paper's path drifts for ever");
    assert!(matches!(
        run_offline(&paper, &control_scenario::sim::default_options(&paper)),
        Err(control_scenario::sim::OfflineRunError::UntilStopped)
    ));

    let panda = Scenario::from_file_or_name(std::path::Path::new("panda"), None)
        .expect("loads")
        .with_duration(f64::INFINITY)
        .expect("inf is a duration");
    feasibility::check(&panda).expect("a circle repeats");

    let ends = "[run]\nduration = inf\n[trajectory]\nkind = \"waypoints\"\nspace = \"joint\"\ntimes = [0.0, 2.0]\n\
                points = [[0.2, 0.9, -1.7], [0.4, 1.0, -1.6]]\n";
    let ends = Scenario::from_toml_str(ends, None).expect("loads");
    feasibility::check(&ends).expect("waypoints end and hold their last point");
    let reference = control_scenario::laws::trajectory::<3>(&ends).expect("builds");
    let late = reference.joint_reference(3600.0).expect("defined after the end");
    assert_eq!(late.position.as_slice(), [0.4, 1.0, -1.6], "an hour later it holds the last point");
    assert_eq!(late.velocity.norm(), 0.0);

    for bad in ["-inf", "nan", "0.0"] {
        let error = Scenario::from_toml_str(&format!("[run]\nduration = {bad}\n"), None).expect_err(bad).to_string();
        assert!(error.contains("run.duration"), "{bad}: {error}");
    }
}

#[test]
fn a_payload_loads_the_true_arm_and_not_the_nominal_model() {
    use control_scenario::laws::{nominal_model, true_model};
    let bare = Scenario::from_file_or_name(std::path::Path::new("panda"), None).expect("loads");
    let mut file = bare.file.clone();
    file.uncertainty.payload_mass = Some(1.0);
    file.uncertainty.payload_offset = Some([0.0, 0.0, 0.1]);
    let loaded = Scenario::validate(file).expect("a payload on a URDF arm loads");
    let (ArmModel::Chain(with), ArmModel::Chain(without)) = (true_model::<7>(&loaded), true_model::<7>(&bare)) else {
        panic!("the Panda is a chain");
    };
    assert_eq!(nominal_model::<7>(&loaded), nominal_model::<7>(&bare), "the nominal model does not know the payload");
    let mut rng = XorShift(0x5eed_1234_abcd_0001);
    for _ in 0..100 {
        let q = nalgebra::SVector::<f64, 7>::from_fn(|_, _| rng.uniform(-1.5, 1.5));
        // 1 kg at 0.1 m along the tip frame's z: its potential energy is the whole difference.
        let centre = with.tip_pose(&q).transform_point(&nalgebra::Point3::new(0.0, 0.0, 0.1));
        let expected = -1.0 * with.gravity().dot(&centre.coords);
        let got = with.potential_energy(&q) - without.potential_energy(&q);
        assert!((got - expected).abs() < 1e-9, "{got} != {expected}");
        // And it adds inertia: H_loaded - H is positive semi-definite and not zero.
        let added = with.mass_matrix(&q) - without.mass_matrix(&q);
        let eigen = added.symmetric_eigen().eigenvalues;
        assert!(eigen.iter().all(|v| *v > -1e-12) && eigen.max() > 1e-3, "{eigen}");
    }
}
