//! `supervisor tune`: the observer's time scale and the band an arm needs, found by a search over offline runs
//! (docs/method.md, "Tuning an arm").
//!
//! The USOSMO's gains scale with one time factor s from the paper's (theta1 s, theta2 s^2, alpha s: the
//! observer runs s times faster and tracks an uncertainty that changes s^2 times faster); the TOSMO's Lipschitz
//! constant with s^2. The band scales with b (P_inf and P1 times b, at most P0). Candidates are tried band first,
//! then s, both ascending, and the first that holds is taken: the narrowest band, and in it the slowest
//! observer, whose run keeps the error within [`BAND_USE_LIMIT`] of the band with no hold, on the scenario and on
//! each of its [`Variant`]s.

use std::fmt::Write as _;
use std::path::Path;

use control_core::metrics::ControlFigures;
use control_scenario::scenario::{ArmChoice, ObserverKind, Scenario, ScenarioFile, ScenarioLoadError};
use control_scenario::sim::{run_offline, OfflineOptions, OfflineRunError};

/// The observer's time scales tried, ascending.
pub const OBSERVER_SCALES: [f64; 8] = [1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0];
/// The band's scales tried, ascending.
pub const BAND_SCALES: [f64; 4] = [1.0, 2.0, 4.0, 8.0];
/// The largest share of the band a run that holds may use.
pub const BAND_USE_LIMIT: f64 = 0.8;
/// The robustness variants' friction factor.
pub const FRICTION_MARGIN: f64 = 1.5;
/// The robustness variant's payload, as a share of the arm's mass (arms from a URDF without a payload).
pub const PAYLOAD_SHARE: f64 = 0.1;

/// Why `supervisor tune` failed.
#[derive(Debug, thiserror::Error)]
pub enum TuneError {
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error("{variant} with s = {scale}, b = {band}: {source}")]
    Run {
        variant: &'static str,
        scale: f64,
        band: f64,
        #[source]
        source: OfflineRunError,
    },
    #[error("a run until stopped cannot be tuned: give run.duration")]
    UntilStopped,
}

/// A scenario the tuned gains must also hold on.
pub struct Variant {
    pub name: &'static str,
    pub scenario: Scenario,
}

/// The scenario as given, with [`FRICTION_MARGIN`] times its friction, and (an arm from a URDF without a
/// payload) carrying [`PAYLOAD_SHARE`] of its mass at its tip.
pub fn variants(scenario: &Scenario) -> Result<Vec<Variant>, TuneError> {
    let mut out = vec![Variant { name: "as given", scenario: scenario.clone() }];
    let mut file = scenario.file.clone();
    let u = &mut file.uncertainty;
    for values in [&mut u.friction_coulomb, &mut u.friction_viscous] {
        values.scale(FRICTION_MARGIN);
    }
    if let Some(values) = &mut u.friction_static {
        values.scale(FRICTION_MARGIN);
    }
    out.push(Variant { name: "friction x1.5", scenario: Scenario::validate(file)? });
    if let (ArmChoice::Urdf(description), None) = (&scenario.arm, &scenario.uncertainty.payload) {
        let mass: f64 = description.inertials().iter().map(|inertial| inertial.mass).sum();
        let mut file = scenario.file.clone();
        file.uncertainty.payload_mass = Some(PAYLOAD_SHARE * mass);
        out.push(Variant { name: "payload 0.1 m_arm", scenario: Scenario::validate(file)? });
    }
    Ok(out)
}

/// One candidate's figures on each variant.
pub struct Trial {
    pub observer_scale: f64,
    pub band_scale: f64,
    pub figures: Vec<ControlFigures>,
}

impl Trial {
    pub fn holds(&self) -> bool {
        self.figures.iter().all(|f| f.ppf_violations == 0 && f.hold_cycles == 0 && f.band_use_peak <= BAND_USE_LIMIT)
    }
}

/// What the search found.
pub struct Tuning {
    pub trials: Vec<Trial>,
    pub variant_names: Vec<&'static str>,
    /// The sections that hold, or none if no candidate does.
    pub found: Option<ScenarioFile>,
}

/// `file` with the observer of `observer` scaled by `scale` from the gains of `paper` (the paper preset's file)
/// and the band by `band`.
pub fn candidate(
    file: &ScenarioFile,
    paper: &ScenarioFile,
    observer: ObserverKind,
    scale: f64,
    band: f64,
) -> ScenarioFile {
    let mut out = file.clone();
    match observer {
        ObserverKind::Usosmo => {
            out.usosmo.theta1 = paper.usosmo.theta1 * scale;
            out.usosmo.theta2 = paper.usosmo.theta2 * scale * scale;
            out.usosmo.alpha = paper.usosmo.alpha * scale;
        }
        ObserverKind::Tosmo => out.tosmo.lipschitz = paper.tosmo.lipschitz * scale * scale,
    }
    let ppf = &mut out.ppf;
    ppf.lower_initial = (ppf.lower_initial * band).min(ppf.upper_initial);
    ppf.steady_state = (ppf.steady_state * band).min(ppf.lower_initial);
    out
}

/// Searches the band and the observer's scale for `scenario` (see the module's doc).
pub fn tune(scenario: &Scenario) -> Result<Tuning, TuneError> {
    if scenario.until_stopped() {
        return Err(TuneError::UntilStopped);
    }
    let variants = variants(scenario)?;
    let paper = Scenario::preset("paper")?.file;
    let paper = &paper;
    let variant_names = variants.iter().map(|v| v.name).collect();
    let mut trials = Vec::new();
    for band in BAND_SCALES {
        for scale in OBSERVER_SCALES {
            let runs: Vec<Result<ControlFigures, TuneError>> = std::thread::scope(|scope| {
                let handles: Vec<_> = variants
                    .iter()
                    .map(|variant| {
                        scope.spawn(move || -> Result<ControlFigures, TuneError> {
                            let file = candidate(&variant.scenario.file, paper, scenario.observer, scale, band);
                            let tried = Scenario::validate(file)?;
                            run_offline(&tried, &OfflineOptions { shadow: None, faults: Vec::new() })
                                .map(|run| run.figures)
                                .map_err(|source| TuneError::Run { variant: variant.name, scale, band, source })
                        })
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().expect("a tuning run does not panic")).collect()
            });
            let trial =
                Trial { observer_scale: scale, band_scale: band, figures: runs.into_iter().collect::<Result<_, _>>()? };
            let holds = trial.holds();
            trials.push(trial);
            if holds {
                let found = candidate(&scenario.file, paper, scenario.observer, scale, band);
                return Ok(Tuning { trials, variant_names, found: Some(found) });
            }
        }
    }
    Ok(Tuning { trials, variant_names, found: None })
}

/// The search as a markdown report.
pub fn report(scenario: &Scenario, tuning: &Tuning) -> String {
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# supervisor tune: {} ({} joints), {} with {}\n",
        scenario.arm_name(),
        scenario.n_joints,
        scenario.controller.name(),
        scenario.observer.name()
    );
    let _ = writeln!(
        md,
        "A candidate holds when every variant ({}) has no band violation, no hold and uses at most {:.0} % of the band.\n",
        tuning.variant_names.join(", "),
        BAND_USE_LIMIT * 100.0
    );
    let _ = writeln!(md, "| b (band) | s (observer) | variant | band violations | hold cycles | band use peak | worst joint RMSE (rad) |");
    let _ = writeln!(md, "|---|---|---|---|---|---|---|");
    for trial in &tuning.trials {
        for (name, f) in tuning.variant_names.iter().zip(&trial.figures) {
            let worst = f.rmse.joint.iter().copied().fold(0.0_f64, f64::max);
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {:.3} | {:.2e} |",
                trial.band_scale, trial.observer_scale, name, f.ppf_violations, f.hold_cycles, f.band_use_peak, worst
            );
        }
    }
    match &tuning.found {
        Some(file) => {
            let gains = match scenario.observer {
                ObserverKind::Usosmo => format!(
                    "usosmo theta1 = {}, theta2 = {}, alpha = {}",
                    file.usosmo.theta1, file.usosmo.theta2, file.usosmo.alpha
                ),
                ObserverKind::Tosmo => format!("tosmo lipschitz = {}", file.tosmo.lipschitz),
            };
            let last = tuning.trials.last();
            let _ = writeln!(
                md,
                "\nFound: b = {}, s = {}: {gains}; ppf steady_state = {} rad, lower_initial = {} rad.",
                last.map_or(f64::NAN, |t| t.band_scale),
                last.map_or(f64::NAN, |t| t.observer_scale),
                file.ppf.steady_state,
                file.ppf.lower_initial
            );
        }
        None => {
            let _ = writeln!(md, "\nNo candidate holds: the arm needs more than the observer and the band (docs/method.md, \"Tuning an arm\").");
        }
    }
    md
}

/// `text` (a scenario file) with the band and the tuned observer's section of `found` in place of its own, or
/// added at its end.
pub fn rewrite(text: &str, found: &ScenarioFile, observer: ObserverKind) -> String {
    let ppf = &found.ppf;
    let band = format!(
        "upper_initial = {}\nlower_initial = {}\nsteady_state = {}\ndecay_rate = {}\n",
        ppf.upper_initial, ppf.lower_initial, ppf.steady_state, ppf.decay_rate
    );
    let gains = match observer {
        ObserverKind::Usosmo => format!(
            "theta1 = {}\ntheta2 = {}\nalpha = {}\n",
            found.usosmo.theta1, found.usosmo.theta2, found.usosmo.alpha
        ),
        ObserverKind::Tosmo => format!("lipschitz = {}\n", found.tosmo.lipschitz),
    };
    let mut out = text.to_owned();
    for (name, body) in [("ppf", band), (observer.name(), gains)] {
        out = replace_section(&out, name, &format!("[{name}]  # written by supervisor tune\n{body}"));
    }
    out
}

/// `text` with its table `[name]` (header to the next header) replaced by `block`, or `block` appended.
fn replace_section(text: &str, name: &str, block: &str) -> String {
    let header = format!("[{name}]");
    let is_header = |line: &str| line.trim_start().starts_with('[');
    let lines: Vec<&str> = text.lines().collect();
    let Some(start) = lines.iter().position(|line| line.trim_start().starts_with(&header)) else {
        let mut out = text.trim_end().to_owned();
        out.push_str("\n\n");
        out.push_str(block);
        return out;
    };
    let end = lines[start + 1..].iter().position(|line| is_header(line)).map_or(lines.len(), |at| start + 1 + at);
    let mut out: Vec<String> = lines[..start].iter().map(|l| l.to_string()).collect();
    out.extend(block.lines().map(str::to_owned));
    if end < lines.len() {
        out.push(String::new());
    }
    out.extend(lines[end..].iter().map(|l| l.to_string()));
    let mut joined = out.join("\n");
    joined.push('\n');
    joined
}

/// `supervisor tune`: searches, prints the report, writes the tuned scenario to `out` (and the report beside
/// it as `<out>.tune.md`). Returns whether a candidate holds.
pub fn tune_command(scenario: &Scenario, source_text: &str, out: &Path) -> Result<bool, TuneCommandError> {
    let tuning = tune(scenario)?;
    let report = report(scenario, &tuning);
    print!("{report}");
    let Some(found) = &tuning.found else {
        return Ok(false);
    };
    let text = rewrite(source_text, found, scenario.observer);
    // The file written must load to the scenario found.
    let written = Scenario::from_toml_str_in(&text, None, out.parent().unwrap_or(Path::new(".")))?;
    if written.file.usosmo != found.usosmo || written.file.ppf != found.ppf || written.file.tosmo != found.tosmo {
        return Err(TuneCommandError::Rewrite(out.display().to_string()));
    }
    std::fs::write(out, text).map_err(|source| TuneCommandError::Write { path: out.display().to_string(), source })?;
    let report_path = out.with_extension("tune.md");
    std::fs::write(&report_path, &report)
        .map_err(|source| TuneCommandError::Write { path: report_path.display().to_string(), source })?;
    println!("wrote {} and {}", out.display(), report_path.display());
    Ok(true)
}

/// Why `supervisor tune` could not finish.
#[derive(Debug, thiserror::Error)]
pub enum TuneCommandError {
    #[error(transparent)]
    Tune(#[from] TuneError),
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error("{path}: {source}")]
    Write { path: String, source: std::io::Error },
    #[error("the rewritten scenario for {0} does not load to the tuned values (its sections could not be replaced)")]
    Rewrite(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_urdf_scenarios_carry_what_tune_finds_for_them() {
        for name in ["panda", "ur5"] {
            let scenario = Scenario::from_file_or_name(Path::new(name), None).expect("loads");
            let tuning = tune(&scenario).expect("runs");
            let found = tuning.found.as_ref().unwrap_or_else(|| panic!("{name}: {}", report(&scenario, &tuning)));
            assert_eq!((&found.usosmo, &found.ppf), (&scenario.file.usosmo, &scenario.file.ppf), "{name}");
            // The paper's observer does not hold there: the search had something to find.
            assert!(!tuning.trials[0].holds(), "{name}");
            let text = control_scenario::scenario::shipped_scenario(name).expect("shipped");
            let again = Scenario::from_toml_str(&rewrite(text, found, scenario.observer), None).expect("loads");
            assert_eq!(again.file, scenario.file, "{name}: the rewritten file is the shipped one");
        }
    }

    #[test]
    fn a_section_is_replaced_in_place_and_the_rest_is_kept() {
        let text = "preset = \"tuned\"\n# a comment\n[usosmo]\ntheta1 = 1.0\n\n[trajectory]\nkind = \"circle\"\n";
        let out = replace_section(text, "usosmo", "[usosmo]  # new\ntheta1 = 2.0\n");
        assert_eq!(
            out,
            "preset = \"tuned\"\n# a comment\n[usosmo]  # new\ntheta1 = 2.0\n\n[trajectory]\nkind = \"circle\"\n"
        );
        let appended = replace_section("preset = \"tuned\"\n", "ppf", "[ppf]\nsteady_state = 0.003\n");
        assert_eq!(appended, "preset = \"tuned\"\n\n[ppf]\nsteady_state = 0.003\n");
    }
}
