//! `supervisor offline` and `supervisor compare`: the library composed in one process.

use std::path::{Path, PathBuf};

use control_scenario::commands;
#[cfg(feature = "plots")]
use control_scenario::laws;
use control_scenario::scenario::{ControllerKind, ObserverKind, Scenario, ScenarioLoadError};
use control_scenario::sim::{
    run_offline, FaultedStage, NanFault, OfflineOptions, OfflineRun, OfflineRunError, ShadowObserver,
};
use ipc_types::ProcessKind;
use nalgebra::DVector;
use serde_json::json;

use stack_supervisor::stack::{FaultAction, Injection};

#[cfg(feature = "plots")]
use crate::plots::{self, RunSeries};
use crate::summary::{self, figures_json, WriteError};

/// Why an offline run or the comparison failed.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    #[error(transparent)]
    Run(#[from] OfflineRunError),
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error("{preset}/{controller}: {source}")]
    Controller {
        preset: &'static str,
        controller: &'static str,
        #[source]
        source: OfflineRunError,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error("--inject {action}:{target}: an offline run has no processes to kill or stall (it takes nan and late)")]
    ProcessFault { action: &'static str, target: ProcessKind },
}

/// The value faults of `injections` as the offline run injects them: `nan` corrupts the target stage's output
/// in its cycle, as the stack's in-band fault does; `late` changes no value. Kill and stall are refused.
pub fn value_faults(injections: &[Injection]) -> Result<Vec<NanFault>, OfflineError> {
    let mut faults = Vec::new();
    for injection in injections {
        match injection.action {
            FaultAction::Nan => {
                let stage = match injection.target {
                    ProcessKind::Plant => FaultedStage::Plant,
                    ProcessKind::Observer => FaultedStage::Observer,
                    ProcessKind::Controller | ProcessKind::Supervisor => FaultedStage::Controller,
                };
                faults.push(NanFault { stage, at_seq: injection.at_seq });
            }
            FaultAction::Late => {}
            FaultAction::Kill | FaultAction::Stall => {
                return Err(OfflineError::ProcessFault { action: injection.action.name(), target: injection.target })
            }
        }
    }
    Ok(faults)
}

/// With commands in the scenario: prints what becomes of each and writes them to `dir/commands.csv` (the
/// accepted ones as a script, the refused ones as comments with the reason). Without, nothing.
pub fn report_commands(scenario: &Scenario, dir: &Path) -> Result<(), OfflineError> {
    if scenario.commands.is_empty() {
        return Ok(());
    }
    let outcomes = commands::outcomes(scenario).map_err(OfflineRunError::from)?;
    for outcome in &outcomes {
        println!("{}", outcome.describe());
    }
    std::fs::write(dir.join(COMMANDS_CSV), commands::script_text(&outcomes)).map_err(WriteError::file(COMMANDS_CSV))?;
    Ok(())
}

/// `supervisor offline`: one run, its telemetry, summary and figures, and its commands if it has any.
pub fn offline(scenario: &Scenario, faults: &[NanFault], dir: &Path) -> Result<(), OfflineError> {
    report_commands(scenario, dir)?;
    let started = std::time::Instant::now();
    let options = OfflineOptions { faults: faults.to_vec(), ..control_scenario::sim::default_options(scenario) };
    let run = run_offline(scenario, &options)?;
    let elapsed = started.elapsed();
    std::fs::write(dir.join("scenario.toml"), scenario.to_toml()).map_err(WriteError::file("scenario.toml"))?;
    summary::write_telemetry(&dir.join("telemetry.csv"), &run.records, scenario.n_joints)
        .map_err(WriteError::file("telemetry.csv"))?;
    let mut summary = figures_json(scenario, &run.figures);
    if let Some(map) = summary.as_object_mut() {
        map.insert("mode".into(), json!("offline"));
        map.insert("wall_time_s".into(), json!(elapsed.as_secs_f64()));
    }
    summary::write_json(&dir.join("summary.json"), &summary).map_err(WriteError::file("summary.json"))?;
    #[cfg(feature = "plots")]
    let figures = plots::write_run_figures(
        dir,
        &RunSeries { label: scenario.controller.name(), records: &run.records },
        scenario.observer.name(),
        Some(scenario.observer.other().name()),
        &laws::ArmView::of(scenario),
    )
    .map_err(WriteError::plot("figures"))?
    .len();
    #[cfg(not(feature = "plots"))]
    let figures = {
        println!("{}", crate::FIGURES_NOT_BUILT_IN);
        0
    };
    print!(
        "{}",
        summary::control_report(scenario.controller, scenario.preset_name(), &run.figures, scenario.is_paper_setup())
    );
    println!("  {} cycles in {:.1} ms of wall time", run.figures.cycles, elapsed.as_secs_f64() * 1e3);
    let commands = if scenario.commands.is_empty() { "" } else { ", commands.csv" };
    println!("wrote {} (telemetry.csv, summary.json, scenario.toml{commands}, {} figures)", dir.display(), figures);
    Ok(())
}

/// The file of a run's commands.
pub const COMMANDS_CSV: &str = "commands.csv";

/// Initial observer errors of the observer comparison: Delta_hat(0) - 0 on every joint (rad/s^2).
pub const OBSERVER_INITIAL_ERRORS: [f64; 3] = [1.0, 6.0, 100.0];

/// One row of the observer comparison.
pub struct ObserverCase {
    pub kind: ObserverKind,
    pub initial_error: f64,
    pub convergence_s: Option<f64>,
    /// (t, max over joints |Delta_hat - Delta|), decimated.
    pub error_curve: Vec<(f64, f64)>,
}

/// Runs APPTMC with its USOSMO and, in the shadow, the observer under test started `initial_error` away.
fn observer_case(scenario: &Scenario, kind: ObserverKind, initial_error: f64) -> Result<ObserverCase, OfflineError> {
    let options = OfflineOptions {
        shadow: Some(ShadowObserver {
            kind,
            velocity_error: DVector::zeros(scenario.n_joints),
            estimate: DVector::repeat(scenario.n_joints, initial_error),
        }),
        faults: Vec::new(),
    };
    let run = run_offline(&scenario.with_laws(ControllerKind::Apptmc, ObserverKind::Usosmo), &options)?;
    let error_curve =
        run.records.iter().step_by(10).map(|r| (r.time, (r.shadow_estimate - r.uncertainty).amax())).collect();
    Ok(ObserverCase { kind, initial_error, convergence_s: run.figures.observer.shadow_convergence_s, error_curve })
}

/// `base` with the sliding-surface gains of `preset` (the only keys the two presets differ in).
fn with_surface_of(base: &Scenario, preset: &str) -> Result<Scenario, OfflineError> {
    let mut file = base.file.clone();
    file.preset = preset.into();
    file.surface = Scenario::preset(preset)?.file.surface.clone();
    Ok(Scenario::validate(file)?)
}

/// The four controllers on `scenario`: a table of their figures (beside Table 5 when the scenario is the paper's
/// set-up), the ranking by mean joint RMSE, and the comparison figures in `figures_dir`. Returns the figures as
/// JSON and whether the paper's ranking holds.
fn controller_block(
    md: &mut String,
    title: &str,
    scenario: &Scenario,
    preset: &'static str,
    figures_dir: &Path,
) -> Result<(serde_json::Map<String, serde_json::Value>, bool), OfflineError> {
    let mut runs: Vec<(ControllerKind, OfflineRun)> = Vec::new();
    for controller in ControllerKind::ALL {
        let s = scenario.with_laws(controller, ObserverKind::Usosmo);
        let run = run_offline(&s, &OfflineOptions { shadow: None, faults: Vec::new() })
            .map_err(|source| OfflineError::Controller { preset, controller: controller.name(), source })?;
        runs.push((controller, run));
    }
    let names = summary::rmse_names(scenario.n_joints);
    md.push_str(&format!(
        "{title}\n\n| controller | {} | band violations | chattering mean (N m) | max |z_e| after 2 s (rad) |\n|---|{}---|---|---|\n",
        names.join(" | "),
        "---|".repeat(names.len())
    ));
    let mut rows = serde_json::Map::new();
    for (controller, run) in &runs {
        let f = &run.figures;
        md.push_str(&format!("| {} (this run) |", controller.name().to_uppercase()));
        for v in summary::rmse_row(f) {
            md.push_str(&format!(" {} |", summary::sci(v)));
        }
        md.push_str(&format!(
            " {} | {} | {} |\n",
            f.ppf_violations,
            f.chattering.mean.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(", "),
            f.max_error_after.iter().map(|v| summary::sci(*v)).collect::<Vec<_>>().join(", ")
        ));
        if let (true, Some(table)) = (scenario.is_paper_setup(), summary::table5(*controller)) {
            md.push_str(&format!("| {} (paper) |", controller.name().to_uppercase()));
            for v in table {
                md.push_str(&format!(" {} |", summary::sci(v)));
            }
            md.push_str(" | | |\n");
        }
        rows.insert(controller.name().into(), figures_json(&scenario.with_laws(*controller, ObserverKind::Usosmo), f));
    }
    // The paper's ranking, per joint RMSE: APPTMC < FTSMC <= TSMC < SMC.
    let joint_mean = |c: ControllerKind| {
        runs.iter()
            .find(|(k, _)| *k == c)
            .map_or(f64::NAN, |(_, r)| r.figures.rmse.joint.iter().sum::<f64>() / r.figures.rmse.joint.len() as f64)
    };
    let (a, f, t, s) = (
        joint_mean(ControllerKind::Apptmc),
        joint_mean(ControllerKind::Ftsmc),
        joint_mean(ControllerKind::Tsmc),
        joint_mean(ControllerKind::Smc),
    );
    let holds = a < f && f <= t && t < s;
    md.push_str(&format!(
        "\nRanking by mean joint RMSE: APPTMC {} < FTSMC {} <= TSMC {} < SMC {}: **{}**\n\n",
        summary::sci(a),
        summary::sci(f),
        summary::sci(t),
        summary::sci(s),
        if holds { "holds" } else { "does not hold" }
    ));
    std::fs::create_dir_all(figures_dir).map_err(WriteError::file(figures_dir.display().to_string()))?;
    #[cfg(feature = "plots")]
    {
        let series: Vec<RunSeries> =
            runs.iter().map(|(k, r)| RunSeries { label: k.name(), records: &r.records }).collect();
        plots::write_comparison_figures(figures_dir, &series, &laws::ArmView::of(scenario))
            .map_err(WriteError::plot("comparison figures"))?;
    }
    #[cfg(not(feature = "plots"))]
    {
        let _ = (&runs, scenario);
        println!("{}", crate::FIGURES_NOT_BUILT_IN);
    }
    rows.insert("ranking_holds".into(), json!(holds));
    Ok((rows, holds))
}

/// `supervisor compare`: the four controllers on both presets beside Table 5, and the observer comparison.
pub fn compare(base: &Scenario, dir: &Path) -> Result<(), OfflineError> {
    let mut md = String::from("# Controller comparison (Table 5, Figure 12) and observer comparison\n\n");
    let mut presets_json = serde_json::Map::new();
    let mut ranking_ok = true;
    for preset in ["paper", "tuned"] {
        let scenario = with_surface_of(base, preset)?;
        let title = format!(
            "## Preset `{preset}` (sigma0 = {}, sigma1 = {})",
            scenario.apptmc.surface.sigma0, scenario.apptmc.surface.sigma1
        );
        let (rows, holds) = controller_block(&mut md, &title, &scenario, preset, &dir.join(preset))?;
        ranking_ok &= holds;
        presets_json.insert(preset.into(), serde_json::Value::Object(rows));
    }
    // Figure 12: the same four laws on the paper's arm tracking a second trajectory.
    let mut figure12_json = serde_json::Map::new();
    let figure12 = Scenario::from_file_or_name(Path::new("fig12"), None)?;
    for preset in ["paper", "tuned"] {
        let scenario = with_surface_of(&figure12, preset)?;
        let title = format!("## Figure 12: the second trajectory (a lemniscate), preset `{preset}`");
        let (rows, _) = controller_block(&mut md, &title, &scenario, preset, &dir.join("fig12").join(preset))?;
        figure12_json.insert(preset.into(), serde_json::Value::Object(rows));
    }
    // Observer comparison on the tuned preset's closed loop.
    let tuned = Scenario::preset("tuned")?;
    md.push_str("## Observer comparison: convergence time from three initial errors\n\n");
    md.push_str(&format!(
        "Delta_hat(0) = e0 on every joint; converged once max |Delta_hat - Delta| stays under {} rad/s^2. Closed loop: APPTMC with USOSMO (tuned preset); the observer under test runs in the shadow on the same signals.\n\n| e0 (rad/s^2) | USOSMO (s) | TOSMO (s) |\n|---|---|---|\n",
        tuned.metrics.observer_threshold
    ));
    let mut cases = Vec::new();
    let mut observer_json = Vec::new();
    for e0 in OBSERVER_INITIAL_ERRORS {
        let u = observer_case(&tuned, ObserverKind::Usosmo, e0)?;
        let t = observer_case(&tuned, ObserverKind::Tosmo, e0)?;
        let fmt = |c: &ObserverCase| c.convergence_s.map_or("never".to_string(), |v| format!("{v:.3}"));
        md.push_str(&format!("| {e0} | {} | {} |\n", fmt(&u), fmt(&t)));
        observer_json.push(json!({"initial_error": e0, "usosmo_convergence_s": u.convergence_s, "tosmo_convergence_s": t.convergence_s}));
        cases.push(u);
        cases.push(t);
    }
    let curves: Vec<(String, Vec<(f64, f64)>)> = cases
        .iter()
        .map(|c| (format!("{} e0={}", c.kind.name().to_uppercase(), c.initial_error), c.error_curve.clone()))
        .collect();
    #[cfg(feature = "plots")]
    plots::write_observer_convergence(dir, &curves).map_err(WriteError::plot("observer convergence"))?;
    #[cfg(not(feature = "plots"))]
    {
        let _ = &curves;
        println!("{}", crate::FIGURES_NOT_BUILT_IN);
    }
    let value = json!({
        "presets": presets_json,
        "figure12": figure12_json,
        "observer": observer_json,
        "ranking_holds": ranking_ok,
    });
    summary::write_json(&dir.join("compare.json"), &value).map_err(WriteError::file("compare.json"))?;
    std::fs::write(dir.join("compare.md"), &md).map_err(WriteError::file("compare.md"))?;
    print!("{md}");
    println!(
        "wrote {}",
        [dir.join("compare.json"), dir.join("compare.md")].map(|p: PathBuf| p.display().to_string()).join(", ")
    );
    Ok(())
}
