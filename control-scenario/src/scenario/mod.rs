//! Scenario files: TOML with serde (`deny_unknown_fields`), presets, and validation into domain types.
//!
//! A scenario names a preset (`paper` or `tuned`) and overrides any key of it. The file is merged over the
//! preset ([`load`]), deserialised strictly ([`file`]), then validated section by section ([`arm`], [`run`],
//! [`gains`], [`uncertainty`], [`limits`]); a bad file fails naming the key, the value and the reason.

use std::path::Path;

use control_core::controller::{ApptmcParams, BaselineParams, ComputedTorqueParams};
use control_core::metrics::MetricsWindow;
use control_core::observer::{TosmoParams, UsosmoParams};
use control_core::safety::PolicyParams;
use nalgebra::DVector;
use serde::Serialize;

use crate::trajectory::{TrajectorySection, TrajectorySectionError};
use crate::urdf::{ArmDescription, UrdfLoadError};

mod arm;
mod check;
mod file;
mod gains;
mod limits;
mod load;
mod run;
pub(crate) mod script;
mod uncertainty;

pub use control_core::laws::{ControllerKind, ObserverKind};
pub use control_core::plant::FrictionModel;
pub use control_core::setup::UNTIL_STOPPED_CYCLES;
pub use file::*;
pub use uncertainty::DEFAULT_STRIBECK_VELOCITY;

use load::{merge, parse_table, path_of, preset_table, resolve_paths};

/// The embedded paper scenario: every key, Table 4's gains.
pub const PAPER_TOML: &str = include_str!("../../scenarios/paper.toml");
/// The `tuned` overlay (sigma0 and sigma1 swapped).
pub const TUNED_TOML: &str = include_str!("../../scenarios/tuned.toml");

/// Scenario files shipped with the stack, found by name (`--scenario panda`): the Panda and the UR5 on a
/// circle, and the paper's arm on the second trajectory of its Figure 12.
pub const SHIPPED_SCENARIOS: [(&str, &str); 3] = [
    ("panda", include_str!("../../scenarios/panda.toml")),
    ("ur5", include_str!("../../scenarios/ur5.toml")),
    ("fig12", include_str!("../../scenarios/fig12.toml")),
];

/// The text of the shipped scenario `name`.
pub fn shipped_scenario(name: &str) -> Option<&'static str> {
    SHIPPED_SCENARIOS.iter().find(|(n, _)| *n == name).map(|(_, text)| *text)
}

/// Sections of a scenario file that belong to the deployment, not to the control math: kept as they are
/// ([`Scenario::deployment`]) for the crate that reads them (`[stack]`: `stack-rt`'s settings; `[remote]`: the
/// Zenoh bridge, read by `stack-supervisor`).
pub const DEPLOYMENT_SECTIONS: &[&str] = &["stack", "remote"];

/// A scenario could not be loaded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScenarioLoadError {
    #[error("cannot read scenario file {path}: {message}")]
    Io { path: String, message: String },
    #[error("scenario is not valid TOML: {message}")]
    Syntax { message: String },
    #[error("scenario key `{key}`: {message}")]
    Key { key: String, message: String },
    #[error("scenario key `preset`: unknown preset `{name}` (expected `paper` or `tuned`)")]
    UnknownPreset { name: String },
    #[error("scenario key `{key}` = {value}: {reason}")]
    Invalid { key: String, value: String, reason: String },
    #[error("scenario key `arm.urdf` = \"{urdf}\": {source}")]
    Urdf { urdf: String, source: UrdfLoadError },
    #[error(transparent)]
    Trajectory(#[from] TrajectorySectionError),
    #[error("scenario cannot be run: {0}")]
    Infeasible(#[from] crate::feasibility::infeasible::Infeasible),
}

/// Natural frequency of the default hold law of an arm from a URDF (rad/s): Kp = w^2 H_ii, Kd = 2 w H_ii, so
/// that each joint alone holds like a critically damped 5 Hz spring.
pub const HOLD_BANDWIDTH: f64 = 2.0 * std::f64::consts::PI * 5.0;

/// The arm a scenario runs on.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmChoice {
    /// The paper's 3-DOF arm in closed form (Table 2).
    Paper,
    /// A serial chain from a URDF.
    Urdf(ArmDescription),
}

// ---- The validated scenario ----

/// A validated scenario: every value checked, in the domain types the laws take.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// The resolved file (preset merged with overrides); `to_toml` writes it back.
    pub file: ScenarioFile,
    /// The sections of [`DEPLOYMENT_SECTIONS`] as the file had them: this crate does not read them, `to_toml`
    /// writes them back.
    pub deployment: toml::Table,
    /// The arm.
    pub arm: ArmChoice,
    /// The reference the run tracks (validated; built for the arm's N by [`crate::laws::trajectory`]).
    pub trajectory: TrajectorySection,
    /// The posture inverse kinematics starts from and pulls toward (rad or m per joint).
    pub posture: DVector<f64>,
    /// Seconds; infinite for a run until stopped.
    pub duration: f64,
    pub dt: f64,
    /// Number of cycles: round(duration / dt), or [`UNTIL_STOPPED_CYCLES`].
    pub cycles: u64,
    pub controller: ControllerKind,
    pub observer: ObserverKind,
    /// 1 - model_error: the nominal model is this times the true one.
    pub nominal_scale: f64,
    /// The arm's number of joints: the length of every per-joint value below.
    pub n_joints: usize,
    pub initial_position_error: DVector<f64>,
    pub initial_velocity_error: DVector<f64>,
    pub uncertainty: UncertaintyValues,
    pub apptmc: ApptmcParams,
    pub usosmo: UsosmoParams,
    pub tosmo: TosmoParams,
    pub observer_velocity_error: DVector<f64>,
    pub observer_estimate: DVector<f64>,
    pub baseline: BaselineParams,
    pub computed_torque: ComputedTorqueParams,
    pub torque_limit: DVector<f64>,
    /// The arm's joint position and velocity limits (from its URDF; unbounded for the paper's arm).
    pub joint_limits: JointLimits,
    /// `[motion]`: the limits of commanded motions.
    pub motion: MotionLimits,
    /// `[[commands]]`: the commands of a scripted session, checked.
    pub commands: Vec<script::ScriptedCommand>,
    /// The reference must keep |det J| at or above this (m^3): see [`crate::feasibility`].
    pub min_manipulability: f64,
    /// Kp and Kd of the hold law (N m / rad, N m s / rad).
    pub hold_stiffness: DVector<f64>,
    pub hold_damping: DVector<f64>,
    pub policy: PolicyParams,
    pub metrics: MetricsWindow,
}

/// Friction and disturbance of Table 3, per joint ([`control_core::plant::PlantUncertainty`] for the arm's N).
#[derive(Debug, Clone, PartialEq)]
pub struct UncertaintyValues {
    pub friction_model: FrictionModel,
    pub friction_coulomb: DVector<f64>,
    pub friction_viscous: DVector<f64>,
    /// At or above `friction_coulomb`, joint by joint.
    pub friction_static: DVector<f64>,
    pub stribeck_velocity: DVector<f64>,
    pub disturbance_amplitude: DVector<f64>,
    /// rad/s.
    pub disturbance_frequency: f64,
    /// The payload the true arm carries at its tip, unknown to the nominal model.
    pub payload: Option<Payload>,
}

/// A solid sphere of radius [`PAYLOAD_RADIUS`] fixed to the tip link.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Payload {
    /// kg.
    pub mass: f64,
    /// Its centre in the tip link's frame (m).
    pub offset: [f64; 3],
}

/// The payload's radius (m): its inertia about its centre is 2/5 m r^2 on each axis.
pub const PAYLOAD_RADIUS: f64 = 0.05;

impl Payload {
    /// Its principal moments of inertia about its centre (kg m^2).
    pub fn inertia_diagonal(&self) -> [f64; 3] {
        [0.4 * self.mass * PAYLOAD_RADIUS * PAYLOAD_RADIUS; 3]
    }
}

/// The limits of commanded motions, per joint, and the longest a motion may last (s).
#[derive(Debug, Clone, PartialEq)]
pub struct MotionLimits {
    /// rad/s.
    pub velocity: DVector<f64>,
    /// rad/s^2.
    pub acceleration: DVector<f64>,
    /// rad/s^3.
    pub jerk: DVector<f64>,
    pub longest: f64,
}

/// `motion.max_velocity` of a joint with no velocity limit of its own (rad/s).
pub const DEFAULT_MOTION_VELOCITY: f64 = 1.0;
/// `motion.max_acceleration` by default: this many times max_velocity (1/s): full speed in half a second.
pub const MOTION_ACCELERATION_PER_VELOCITY: f64 = 2.0;
/// `motion.max_jerk` by default: this many times max_acceleration (1/s): full acceleration in 0.1 s.
pub const MOTION_JERK_PER_ACCELERATION: f64 = 10.0;
/// `motion.longest` by default (s): a motion's table is at most this long over dt samples.
pub const DEFAULT_LONGEST_MOTION: f64 = 60.0;

/// Joint position and velocity limits, per joint (rad or m, rad/s or m/s); infinite where there is none.
#[derive(Debug, Clone, PartialEq)]
pub struct JointLimits {
    pub lower: DVector<f64>,
    pub upper: DVector<f64>,
    pub velocity: DVector<f64>,
}

impl JointLimits {
    /// No limits on `n_joints` joints.
    pub fn unbounded(n_joints: usize) -> Self {
        Self {
            lower: DVector::repeat(n_joints, f64::NEG_INFINITY),
            upper: DVector::repeat(n_joints, f64::INFINITY),
            velocity: DVector::repeat(n_joints, f64::INFINITY),
        }
    }
}

impl Scenario {
    /// The control period `dt` in whole nanoseconds, the grid the realtime processes keep.
    pub fn period_ns(&self) -> u64 {
        (self.dt * 1e9).round() as u64
    }

    /// The control period `dt` in whole microseconds, the unit of the `[stack]` deadlines.
    pub fn period_us(&self) -> u64 {
        (self.dt * 1e6).round() as u64
    }

    /// The named preset as it is.
    pub fn preset(name: &str) -> Result<Self, ScenarioLoadError> {
        Self::from_toml_str("", Some(name))
    }

    /// Loads a scenario text: its `preset` key (or `preset_override`, or `paper`) is the base, the text overrides it.
    pub fn from_toml_str(text: &str, preset_override: Option<&str>) -> Result<Self, ScenarioLoadError> {
        Self::from_toml_str_in(text, preset_override, Path::new("."))
    }

    /// As [`Scenario::from_toml_str`], with relative paths in the text (`arm.urdf`, `trajectory.file`) resolved
    /// against `base_dir`; the resolved scenario carries them absolute, so that [`Scenario::to_toml`] written
    /// anywhere loads back to the same scenario.
    pub fn from_toml_str_in(
        text: &str,
        preset_override: Option<&str>,
        base_dir: &Path,
    ) -> Result<Self, ScenarioLoadError> {
        let mut overlay = parse_table(text)?;
        resolve_paths(&mut overlay, base_dir);
        let named = match overlay.get("preset") {
            Some(toml::Value::String(name)) => Some(name.clone()),
            Some(other) => {
                return Err(ScenarioLoadError::Key {
                    key: "preset".into(),
                    message: format!("expected a string, found {other}"),
                })
            }
            None => None,
        };
        let preset = preset_override.map(str::to_owned).or(named).unwrap_or_else(|| "paper".to_owned());
        let mut table = preset_table(&preset)?;
        overlay.insert("preset".into(), toml::Value::String(preset));
        // Another arm than the preset's: the per-joint keys that come from the arm are derived from it unless the
        // text gives them.
        if path_of(&overlay, &["arm", "urdf"]).is_some() {
            for (section, key) in [("limits", "torque"), ("hold", "stiffness"), ("hold", "damping")] {
                if path_of(&overlay, &[section, key]).is_none() {
                    if let Some(toml::Value::Table(t)) = table.get_mut(section) {
                        t.remove(key);
                    }
                }
            }
        }
        // A trajectory is replaced as a whole: the keys of one kind mean nothing to another.
        if overlay.contains_key("trajectory") {
            table.remove("trajectory");
        }
        merge(&mut table, overlay);
        let mut deployment = toml::Table::new();
        for name in DEPLOYMENT_SECTIONS {
            if let Some(section) = table.remove(*name) {
                deployment.insert((*name).to_owned(), section);
            }
        }
        let file: ScenarioFile = serde_path_to_error::deserialize(toml::Value::Table(table))
            .map_err(|e| ScenarioLoadError::Key { key: e.path().to_string(), message: e.inner().to_string() })?;
        Ok(Self { deployment, ..Self::validate(file)? })
    }

    /// Loads a scenario by file or, when no such file exists, by the name of a shipped scenario
    /// ([`SHIPPED_SCENARIOS`]).
    pub fn from_file_or_name(path: &Path, preset_override: Option<&str>) -> Result<Self, ScenarioLoadError> {
        match path.to_str().and_then(shipped_scenario) {
            Some(text) if !path.exists() => Self::from_toml_str(text, preset_override),
            _ => Self::from_file(path, preset_override),
        }
    }

    /// Loads a scenario file (see `from_toml_str`); relative paths in it are relative to its directory.
    pub fn from_file(path: &Path, preset_override: Option<&str>) -> Result<Self, ScenarioLoadError> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            let shipped: Vec<&str> = SHIPPED_SCENARIOS.iter().map(|(name, _)| *name).collect();
            ScenarioLoadError::Io {
                path: path.display().to_string(),
                message: format!("{e} (nor is it a shipped scenario: {})", shipped.join(", ")),
            }
        })?;
        let base_dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        Self::from_toml_str_in(&text, preset_override, base_dir)
    }

    /// The resolved scenario as TOML (every key), which loads back to the same scenario.
    pub fn to_toml(&self) -> String {
        let mut table = toml::Table::try_from(&self.file).expect("a scenario serialises");
        table.extend(self.deployment.clone());
        toml::to_string(&table).expect("a table serialises")
    }

    /// Checks every value, section by section, and builds the domain types.
    pub fn validate(file: ScenarioFile) -> Result<Self, ScenarioLoadError> {
        let f = &file;
        let arm = arm::arm(&f.arm)?;
        let n_joints = arm.n_joints;
        control_core::with_joints!(n_joints, N => f.trajectory.validate::<N>(Path::new(".")).map(|_| ()))?;
        let run = run::run(&f.run)?;
        let model_error = arm::model_error(&f.arm)?;
        let ppf = gains::ppf(&f.ppf)?;
        let initial_position_error = gains::initial_position_error(&f.initial, n_joints, &ppf)?;
        let apptmc = gains::apptmc(f, ppf)?;
        let (usosmo, tosmo) = gains::observers(f)?;
        let baseline = gains::baseline(&f.baseline)?;
        let uncertainty = uncertainty::uncertainty(&f.uncertainty, &arm.arm, n_joints)?;
        let metrics = run::metrics(&f.metrics)?;
        let policy = limits::policy(&f.policy)?;
        let initial_velocity_error =
            check::check_joints("initial.velocity_error", &f.initial.velocity_error, n_joints, check::any, "")?;
        let (observer_velocity_error, observer_estimate) = gains::observer_initial(&f.observer_initial, n_joints)?;
        let computed_torque = gains::computed_torque(&f.computed_torque)?;
        let torque_limit = limits::torque_limit(&f.limits, &arm.arm, n_joints)?;
        let min_manipulability = limits::min_manipulability(&f.limits)?;
        let nominal_scale = 1.0 - model_error;
        let (hold_stiffness, hold_damping) = limits::hold(&f.hold, &arm.arm, &arm.posture, nominal_scale)?;
        let motion = limits::motion(&f.motion, &arm.joint_limits)?;
        let commands = script::from_entries(&f.commands, n_joints).map_err(|(index, reason)| {
            check::invalid(&format!("commands[{index}]"), &f.commands[index].request, &reason)
        })?;
        Ok(Self {
            duration: run.duration,
            dt: run.dt,
            cycles: run.cycles,
            n_joints,
            arm: arm.arm,
            trajectory: f.trajectory.clone(),
            posture: arm.posture,
            controller: f.run.controller,
            observer: f.run.observer,
            nominal_scale,
            initial_position_error,
            initial_velocity_error,
            uncertainty,
            apptmc,
            usosmo,
            tosmo,
            observer_velocity_error,
            observer_estimate,
            baseline,
            computed_torque,
            torque_limit,
            joint_limits: arm.joint_limits,
            motion,
            commands,
            min_manipulability,
            hold_stiffness,
            hold_damping,
            policy,
            metrics,
            file,
            deployment: toml::Table::new(),
        })
    }

    /// Whether this is the paper's set-up: its arm and its trajectory (32), whose figures Table 5 compares.
    pub fn is_paper_setup(&self) -> bool {
        self.arm == ArmChoice::Paper && matches!(self.trajectory, TrajectorySection::Paper {})
    }

    /// The arm's name as the file gives it (`paper` for the closed form).
    /// The arm's joint names: the URDF's, or `joint1..jointN` for the paper's arm.
    pub fn joint_names(&self) -> Vec<String> {
        match &self.arm {
            ArmChoice::Urdf(description) => description.joint_names().to_vec(),
            ArmChoice::Paper => (1..=self.n_joints).map(|j| format!("joint{j}")).collect(),
        }
    }

    pub fn arm_name(&self) -> &str {
        self.file.arm.urdf.as_deref().unwrap_or("paper")
    }

    /// The preset's name.
    pub fn preset_name(&self) -> &str {
        &self.file.preset
    }

    /// This scenario with `commands` as its `[[commands]]`, in place of any it had.
    pub fn with_commands(&self, commands: Vec<script::ScriptedCommand>) -> Self {
        let mut out = self.clone();
        out.file.commands = script::entries(&commands);
        out.commands = commands;
        out
    }

    /// A copy with another controller and observer (the file is updated too).
    pub fn with_laws(&self, controller: ControllerKind, observer: ObserverKind) -> Self {
        let mut out = self.clone();
        out.controller = controller;
        out.observer = observer;
        out.file.run.controller = controller;
        out.file.run.observer = observer;
        out
    }

    /// Whether the run goes on until it is stopped (`run.duration = inf`).
    pub fn until_stopped(&self) -> bool {
        self.duration.is_infinite()
    }

    /// A copy with another duration (the file is updated too).
    pub fn with_duration(&self, duration: f64) -> Result<Self, ScenarioLoadError> {
        let mut file = self.file.clone();
        file.run.duration = duration;
        Ok(Self { deployment: self.deployment.clone(), ..Self::validate(file)? })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_load_and_differ_only_in_the_surface() {
        let paper = Scenario::preset("paper").expect("paper loads");
        let tuned = Scenario::preset("tuned").expect("tuned loads");
        assert_eq!(paper.cycles, 20_000);
        assert_eq!((paper.apptmc.surface.sigma0, paper.apptmc.surface.sigma1), (50.0, 10.0));
        assert_eq!((tuned.apptmc.surface.sigma0, tuned.apptmc.surface.sigma1), (10.0, 50.0));
        assert_eq!(paper.apptmc.super_twisting, tuned.apptmc.super_twisting);
    }

    #[test]
    fn the_period_is_dt_in_whole_nano_and_microseconds() {
        let paper = Scenario::preset("paper").expect("paper loads");
        assert_eq!((paper.period_ns(), paper.period_us()), (1_000_000, 1_000));
        // 1/8000 s is not exact in binary: the period rounds to the nearest unit, it does not truncate.
        let fast = Scenario::from_toml_str("[run]\ndt = 0.000125\n", None).expect("loads");
        assert_eq!((fast.period_ns(), fast.period_us()), (125_000, 125));
        let odd = Scenario::from_toml_str("[run]\ndt = 0.0003333\n", None).expect("loads");
        assert_eq!((odd.period_ns(), odd.period_us()), (333_300, 333));
    }

    #[test]
    fn resolved_toml_loads_back_to_the_same_scenario() {
        let text = "preset = \"tuned\"\n[run]\nduration = 3.0\ncontroller = \"ftsmc\"\n";
        let a = Scenario::from_toml_str(text, None).expect("loads");
        let b = Scenario::from_toml_str(&a.to_toml(), None).expect("round trip");
        assert_eq!(a, b);
        assert_eq!(b.controller, ControllerKind::Ftsmc);
        assert_eq!(b.cycles, 3000);
    }

    /// Each bad input and the words its error must carry.
    fn check_error(text: &str, expected: &[&str]) {
        let err = Scenario::from_toml_str(text, None).expect_err(text).to_string();
        for word in expected {
            assert!(err.contains(word), "error for {text:?} is {err:?}, which lacks {word:?}");
        }
    }

    #[test]
    fn bad_files_name_the_key_the_value_and_the_reason() {
        check_error("[ppf]\nupper_initial = -1.0", &["ppf.upper_initial", "-1", "positive"]);
        check_error("[uncertainty]\nfriction_model = \"slip\"", &["friction_model", "slip"]);
        check_error(
            "[uncertainty]\nfriction_static = 0.2",
            &["uncertainty.friction_static", "friction_model = \"stick\""],
        );
        check_error(
            "[uncertainty]\nfriction_model = \"stick\"\nfriction_static = [0.2, 0.05, 0.2]",
            &["uncertainty.friction_static[1]", "0.05", "friction_coulomb[1] = 0.1"],
        );
        check_error(
            "[uncertainty]\nfriction_model = \"stick\"\nstribeck_velocity = 0.0",
            &["uncertainty.stribeck_velocity", "positive"],
        );
        check_error("[uncertainty]\npayload_mass = 1.0", &["uncertainty.payload_mass", "URDF"]);
        check_error("[uncertainty]\npayload_offset = [0.0, 0.0, 0.1]", &["uncertainty.payload_offset", "payload_mass"]);
        check_error("[computed_torque]\nnatural_frequency = 0.0", &["computed_torque.natural_frequency", "positive"]);
        check_error("[surface]\nsigma2 = 3.0", &["surface", "unknown field", "sigma2"]);
        check_error("[run]\ncontroller = \"pid\"", &["run.controller", "pid"]);
        check_error("[initial]\nposition_error = [0.005, 0.03, 0.005]", &["initial.position_error[1]", "0.03", "P0"]);
        check_error("[initial]\nposition_error = [0.0, 0.005, 0.005]", &["initial.position_error[0]", "0 < |z_e(0)|"]);
        check_error("preset = \"fast\"", &["preset", "fast"]);
        check_error("[run]\ndt = nan", &["run.dt", "finite"]);
        check_error("[run\n", &["TOML"]);
        check_error("[limits]\ntorque = [1.0, 2.0]", &["limits.torque"]);
        check_error("[super_twisting]\nrearm_fill = 1.5", &["super_twisting.rearm_fill", "1.5", "(0, 1)"]);
    }
}
