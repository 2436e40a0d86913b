//! `supervisor initial`: what a plant of another engine needs from a scenario before it runs: x_0 (the reference
//! at t = 0 plus the scenario's initial error), the joints, the chain with its URDF, and the true arm's
//! friction, disturbance and payload.

use control_scenario::prepared::PreparedReference;
use control_scenario::scenario::{ArmChoice, FrictionModel, Scenario};
use control_scenario::urdf::shipped_arm;
use serde::Serialize;

/// Where the shipped arms' URDF files are in the source tree (the binary also carries their text).
const ASSET_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../control-scenario/assets");

/// What `supervisor initial --json` prints.
#[derive(Debug, Serialize)]
pub struct InitialReport {
    /// The arm's joint names, base to tip.
    pub joints: Vec<String>,
    /// x_0: positions (rad or m) and velocities (rad/s or m/s).
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    /// The URDF file: the scenario's own, or a shipped arm's in the source tree (null when that tree is not
    /// beside the binary). The paper's arm in closed form is the shipped `arm3`.
    pub urdf: Option<String>,
    /// The URDF's text, as the stack loaded it.
    pub urdf_xml: String,
    pub base: String,
    pub tip: String,
    /// The cycle (s).
    pub dt: f64,
    /// N m (or N), per joint.
    pub torque_limit: Vec<f64>,
    pub friction: FrictionReport,
    pub disturbance: DisturbanceReport,
    pub payload: Option<PayloadReport>,
}

/// The true arm's joint friction (see docs/method.md, "Friction").
#[derive(Debug, Serialize)]
pub struct FrictionReport {
    /// `sign` or `stick`.
    pub model: FrictionModel,
    /// N m.
    pub coulomb: Vec<f64>,
    /// The breakaway torque (N m).
    #[serde(rename = "static")]
    pub breakaway: Vec<f64>,
    /// N m s/rad.
    pub viscous: Vec<f64>,
    /// rad/s.
    pub stribeck_velocity: Vec<f64>,
}

/// tau_d(t) = amplitude sin(frequency t), which the arm receives as tau - tau_d.
#[derive(Debug, Serialize)]
pub struct DisturbanceReport {
    /// N m.
    pub amplitude: Vec<f64>,
    /// rad/s.
    pub frequency: f64,
}

/// A solid sphere the true arm carries on its tip link.
#[derive(Debug, Serialize)]
pub struct PayloadReport {
    /// kg.
    pub mass: f64,
    /// Its centre in the tip link's frame (m).
    pub offset: [f64; 3],
    /// Principal moments about its centre, tip link axes (kg m^2).
    pub inertia: [f64; 3],
}

/// Why `supervisor initial` failed.
#[derive(Debug, thiserror::Error)]
pub enum InitialCommandError {
    #[error("the scenario's reference: {0}")]
    Reference(#[from] control_core::trajectory::ReferenceError),
    #[error("arm.urdf = {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("cannot write JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// The report of `scenario`.
pub fn initial_report(scenario: &Scenario) -> Result<InitialReport, InitialCommandError> {
    let prepared = PreparedReference::new(scenario)?;
    let (position, velocity) = control_core::with_joints!(scenario.n_joints, N => {
        let initial = prepared.initial::<N>();
        (initial.position.as_slice().to_vec(), initial.velocity.as_slice().to_vec())
    });
    let name = scenario.file.arm.urdf.clone().unwrap_or_else(|| "arm3".to_owned());
    let (urdf, urdf_xml) = match shipped_arm(&name) {
        Some(shipped) if !std::path::Path::new(&name).exists() => {
            let file = std::path::Path::new(ASSET_DIR).join(format!("{}.urdf", shipped.name));
            (file.canonicalize().ok().map(|f| f.display().to_string()), shipped.urdf.to_owned())
        }
        _ => {
            let text = std::fs::read_to_string(&name)
                .map_err(|source| InitialCommandError::Read { path: name.clone(), source })?;
            let absolute = std::path::absolute(&name).map(|p| p.display().to_string()).unwrap_or(name.clone());
            (Some(absolute), text)
        }
    };
    let (base, tip) = match &scenario.arm {
        ArmChoice::Urdf(description) => (description.base_link().to_owned(), description.tip_link().to_owned()),
        ArmChoice::Paper => {
            let arm3 = shipped_arm("arm3").expect("arm3 is shipped");
            (arm3.base_link.to_owned(), arm3.tip_link.to_owned())
        }
    };
    let u = &scenario.uncertainty;
    let list = |values: &[f64]| values.to_vec();
    Ok(InitialReport {
        joints: scenario.joint_names(),
        position,
        velocity,
        urdf,
        urdf_xml,
        base,
        tip,
        dt: scenario.dt,
        torque_limit: list(scenario.torque_limit.as_slice()),
        friction: FrictionReport {
            model: u.friction_model,
            coulomb: list(u.friction_coulomb.as_slice()),
            breakaway: list(u.friction_static.as_slice()),
            viscous: list(u.friction_viscous.as_slice()),
            stribeck_velocity: list(u.stribeck_velocity.as_slice()),
        },
        disturbance: DisturbanceReport {
            amplitude: list(u.disturbance_amplitude.as_slice()),
            frequency: u.disturbance_frequency,
        },
        payload: u.payload.map(|payload| PayloadReport {
            mass: payload.mass,
            offset: payload.offset,
            inertia: payload.inertia_diagonal(),
        }),
    })
}

/// Runs `supervisor initial` and prints its output.
pub fn initial_command(scenario: &Scenario, json: bool) -> Result<(), InitialCommandError> {
    let report = initial_report(scenario)?;
    if json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!("arm {} -> {}, {} joints ({})", report.base, report.tip, report.joints.len(), scenario.arm_name());
    for (joint_idx, name) in report.joints.iter().enumerate() {
        println!("  {name:<20} q0 {:>12.6}  dq0 {:>12.6}", report.position[joint_idx], report.velocity[joint_idx]);
    }
    Ok(())
}
