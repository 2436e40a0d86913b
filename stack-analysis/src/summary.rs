//! What every kind of run writes: the offline `telemetry.csv`, `summary.json`, and the printed tables.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use control_core::metrics::{ControlFigures, CycleRecord};
use control_scenario::scenario::{ControllerKind, Scenario};
use serde_json::json;

#[cfg(feature = "plots")]
use crate::plots::PlotError;
use stack_telemetry::sink::csv::{telemetry_header, write_record_row};

/// Why an output of a run could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("writing {file}: {source}")]
    File {
        file: String,
        #[source]
        source: std::io::Error,
    },
    #[cfg(feature = "plots")]
    #[error("writing {what}: {source}")]
    Plot {
        what: &'static str,
        #[source]
        source: PlotError,
    },
}

impl WriteError {
    /// An error of writing `file` (named as the user sees it).
    pub fn file(file: impl Into<String>) -> impl FnOnce(std::io::Error) -> Self {
        let file = file.into();
        move |source| Self::File { file, source }
    }

    /// An error of drawing `what`.
    #[cfg(feature = "plots")]
    pub fn plot(what: &'static str) -> impl FnOnce(PlotError) -> Self {
        move |source| Self::Plot { what, source }
    }
}

/// Table 5 of the paper: E_x, E_y, E_z (m), E_1, E_2, E_3 (rad); none for the computed-torque PD.
pub fn table5(controller: ControllerKind) -> Option<[f64; 6]> {
    match controller {
        ControllerKind::Smc => Some([1.1565e-4, 8.4785e-5, 2.1955e-4, 6.6134e-5, 1.4889e-4, 3.3847e-4]),
        ControllerKind::Tsmc => Some([1.4363e-5, 2.4533e-5, 5.8271e-5, 2.5713e-5, 4.6512e-5, 5.1967e-5]),
        ControllerKind::Ftsmc => Some([1.3054e-5, 2.2247e-5, 5.2373e-5, 2.3968e-5, 3.9330e-5, 5.0069e-5]),
        ControllerKind::Apptmc => Some([1.2158e-7, 2.9631e-7, 2.2370e-7, 3.4814e-7, 2.3686e-7, 1.9566e-7]),
        ControllerKind::Ctpd => None,
    }
}

/// The RMSE figures of a run in Table 5's order: E_x, E_y, E_z, then one per joint.
pub fn rmse_row(figures: &ControlFigures) -> Vec<f64> {
    let r = &figures.rmse;
    [r.x, r.y, r.z].into_iter().chain(r.joint.iter().copied()).collect()
}

/// Writes `telemetry.csv` of an offline run ([`telemetry_header`], then one [`write_record_row`] per record).
pub fn write_telemetry(path: &Path, records: &[CycleRecord], n_joints: usize) -> std::io::Result<()> {
    let mut out = BufWriter::new(File::create(path)?);
    writeln!(out, "{}", telemetry_header(n_joints))?;
    for r in records {
        write_record_row(&mut out, r, n_joints)?;
        writeln!(out)?;
    }
    out.flush()
}

/// Formats a number in scientific notation with 4 significant digits, as Table 5 does.
pub fn sci(value: f64) -> String {
    if value.is_finite() {
        format!("{value:.4e}")
    } else {
        format!("{value}")
    }
}

/// The names of [`rmse_row`]'s figures with their units.
pub fn rmse_names(n_joints: usize) -> Vec<String> {
    ["E_x (m)", "E_y (m)", "E_z (m)"]
        .into_iter()
        .map(str::to_owned)
        .chain((1..=n_joints).map(|j| format!("E_{j} (rad)")))
        .collect()
}

/// The control figures as printed lines, beside Table 5 when the run is the paper's set-up (`paper`).
pub fn control_report(controller: ControllerKind, preset: &str, figures: &ControlFigures, paper: bool) -> String {
    let ours = rmse_row(figures);
    let mut s = String::new();
    s.push_str(&format!(
        "control figures ({} on preset `{}`, RMSE over t >= 2 s, Eq. 33)\n",
        controller.name(),
        preset
    ));
    let names = rmse_names(figures.rmse.joint.len());
    if let (true, Some(table)) = (paper, table5(controller)) {
        s.push_str(&format!("  {:<8} {:>12} {:>12} {:>8}\n", "measure", "this run", "Table 5", "ratio"));
        for (name, (a, b)) in names.iter().zip(ours.iter().zip(table)) {
            s.push_str(&format!("  {:<10} {:>12} {:>12} {:>8.2}\n", name, sci(*a), sci(b), a / b));
        }
    } else {
        s.push_str(&format!("  {:<8} {:>12}\n", "measure", "this run"));
        for (name, a) in names.iter().zip(&ours) {
            s.push_str(&format!("  {:<10} {:>12}\n", name, sci(*a)));
        }
    }
    if figures.rmse.non_finite > 0 {
        s.push_str(&format!(
            "  RMSE without {} records whose position was not finite (a corrupt state)\n",
            figures.rmse.non_finite
        ));
    }
    s.push_str(&format!(
        "  band (14) violations: {} cycles {:?} per joint; re-armed {} cycles; held {} cycles\n",
        figures.ppf_violations, figures.ppf_violations_per_joint, figures.rearm_cycles, figures.hold_cycles
    ));
    s.push_str(&format!(
        "  observer convergence: {} (shadow: {}); chattering mean |dtau| {:?} N m\n",
        figures.observer.convergence_s.map_or("never".into(), |t| format!("{t:.3} s")),
        figures.observer.shadow_convergence_s.map_or("none".into(), |t| format!("{t:.3} s")),
        figures.chattering.mean.iter().map(|v| (v * 1e4).round() / 1e4).collect::<Vec<_>>(),
    ));
    s.push_str(&format!("  trajectory_sha256 {}\n", figures.trajectory_sha256));
    s
}

/// Writes pretty JSON.
pub fn write_json(path: &Path, value: &serde_json::Value) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(value).map_err(std::io::Error::other)?;
    std::fs::write(path, text + "\n")
}

/// The summary.json object of an offline-style run's control figures.
pub fn figures_json(scenario: &Scenario, figures: &ControlFigures) -> serde_json::Value {
    let mut value = serde_json::to_value(figures).unwrap_or_default();
    if let Some(map) = value.as_object_mut() {
        map.insert("preset".into(), json!(scenario.preset_name()));
        map.insert("controller".into(), json!(scenario.controller.name()));
        map.insert("n_joints".into(), json!(scenario.n_joints));
        if let (true, Some(paper)) = (scenario.is_paper_setup(), table5(scenario.controller)) {
            map.insert(
                "paper_table5".into(),
                json!({"x": paper[0], "y": paper[1], "z": paper[2], "joint": [paper[3], paper[4], paper[5]]}),
            );
        }
        if let Some(observer) = map.get_mut("observer").and_then(|o| o.as_object_mut()) {
            observer.insert("kind".into(), json!(scenario.observer.name()));
            observer.insert("shadow_kind".into(), json!(scenario.observer.other().name()));
        }
    }
    value
}
