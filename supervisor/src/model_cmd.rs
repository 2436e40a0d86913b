//! `supervisor model`: an arm's H(q), g(q), C(q, q') q', tip pose and Jacobian at one state, from a shipped arm
//! (arm3, ur5, panda) or a URDF file, as a table or as JSON.

use std::path::Path;

use control_scenario::{shipped_arm, ArmDescription, ModelReport, ModelReportError, UrdfLoadError};

/// The command line of `supervisor model`.
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// A shipped arm (arm3, ur5, panda) or the path of a URDF file.
    #[arg(long, value_name = "FILE|NAME")]
    urdf: String,
    /// The chain's base link (default: the shipped arm's, or the URDF's root link).
    #[arg(long, value_name = "LINK")]
    base: Option<String>,
    /// The chain's tip link (default: the shipped arm's, or the one leaf below the base).
    #[arg(long, value_name = "LINK")]
    tip: Option<String>,
    /// Joint positions, comma-separated (rad or m), one per joint.
    #[arg(long, value_name = "Q1,Q2,...", value_delimiter = ',', allow_hyphen_values = true, required = true)]
    q: Vec<f64>,
    /// Joint velocities, comma-separated (rad/s or m/s); default: zero.
    #[arg(long, value_name = "DQ1,DQ2,...", value_delimiter = ',', allow_hyphen_values = true)]
    dq: Vec<f64>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

/// Why `supervisor model` failed.
#[derive(Debug, thiserror::Error)]
pub enum ModelCommandError {
    #[error("--urdf {urdf}: {source}")]
    Load { urdf: String, source: UrdfLoadError },
    #[error("--urdf {urdf}: {source}")]
    Report { urdf: String, source: ModelReportError },
    #[error("cannot write JSON: {0}")]
    Json(#[from] serde_json::Error),
}

/// Runs `supervisor model` and prints its output.
pub fn model_command(args: &ModelArgs) -> Result<(), ModelCommandError> {
    let load = |source| ModelCommandError::Load { urdf: args.urdf.clone(), source };
    let (base, tip) = (args.base.as_deref(), args.tip.as_deref());
    let arm = match shipped_arm(&args.urdf) {
        Some(shipped) if !Path::new(&args.urdf).exists() => ArmDescription::from_urdf_str(
            shipped.urdf,
            Some(base.unwrap_or(shipped.base_link)),
            Some(tip.unwrap_or(shipped.tip_link)),
        ),
        _ => ArmDescription::from_urdf_file(&args.urdf, base, tip),
    }
    .map_err(load)?;
    let velocity = if args.dq.is_empty() { vec![0.0; arm.dof()] } else { args.dq.clone() };
    let report = ModelReport::compute(&arm, &args.q, &velocity)
        .map_err(|source| ModelCommandError::Report { urdf: args.urdf.clone(), source })?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", table(&arm, &args.q, &velocity, &report));
    }
    Ok(())
}

/// The report as aligned text.
fn table(arm: &ArmDescription, position: &[f64], velocity: &[f64], report: &ModelReport) -> String {
    let number = |v: f64| format!("{v:>12.6}");
    let line = |label: &str, values: &mut dyn Iterator<Item = f64>| {
        let cells: String = values.map(number).collect::<Vec<_>>().join(" ");
        format!("  {label:<14}{cells}\n")
    };
    let mut out = format!("arm {} -> {}, {} joints\n", arm.base_link(), arm.tip_link(), arm.dof());
    let name_width = report.joints.iter().map(String::len).max().unwrap_or(0).max(5);
    out += &format!("  {:<name_width$} {:>12} {:>12} {:>12} {:>12}\n", "joint", "q", "dq", "gravity", "coriolis");
    for (joint_idx, name) in report.joints.iter().enumerate() {
        out += &format!(
            "  {name:<name_width$} {} {} {} {}\n",
            number(position[joint_idx]),
            number(velocity[joint_idx]),
            number(report.gravity[joint_idx]),
            number(report.coriolis[joint_idx])
        );
    }
    out += "mass matrix H(q)\n";
    for row in &report.mass_matrix {
        out += &line("", &mut row.iter().copied());
    }
    out += "tip pose (base frame)\n";
    out += &line("position", &mut report.tip_position.iter().copied());
    for (row_idx, row) in report.tip_rotation.iter().enumerate() {
        out += &line(if row_idx == 0 { "rotation" } else { "" }, &mut row.iter().copied());
    }
    out += "jacobian (rows vx vy vz wx wy wz)\n";
    for (row, label) in report.jacobian.iter().zip(["vx", "vy", "vz", "wx", "wy", "wz"]) {
        out += &line(label, &mut row.iter().copied());
    }
    out
}
