//! `supervisor unit`: a systemd service unit that runs the stack on a scenario until it is stopped, printed for
//! `/etc/systemd/system/` (docs/deploy.md).

use std::path::{Path, PathBuf};

use stack_supervisor::setup::{ScenarioChoice, StackSection};

/// The command line of `supervisor unit`.
#[derive(Debug, clap::Args)]
pub struct UnitArgs {
    /// The scenario the service runs: a TOML file (its absolute path goes into the unit) or a shipped one
    /// (default: panda, as `supervisor run`).
    #[arg(long, value_name = "FILE")]
    scenario: Option<PathBuf>,
    /// The user the service runs as (default: root, whose capabilities grant SCHED_FIFO and mlockall whatever
    /// the limits). The unit raises RLIMIT_RTPRIO and RLIMIT_MEMLOCK for any user.
    #[arg(long, value_name = "USER")]
    user: Option<String>,
    /// The folder the runs go to: the service's working directory, where each start makes runs/run-<time>.
    #[arg(long, value_name = "DIR", default_value = "/var/lib/robot-stack")]
    dir: PathBuf,
    /// Where supervisor, plant-proc, observer-proc and controller-proc are installed (default: beside this
    /// executable).
    #[arg(long, value_name = "DIR")]
    bin_dir: Option<PathBuf>,
}

/// Why no unit was printed.
#[derive(Debug, thiserror::Error)]
pub enum UnitCommandError {
    #[error(transparent)]
    Scenario(#[from] control_scenario::scenario::ScenarioLoadError),
    #[error(transparent)]
    BinDir(#[from] stack_supervisor::stack::children::BinDirError),
    #[error("--scenario {}: {source}", path.display())]
    ScenarioPath { path: PathBuf, source: std::io::Error },
    #[error("--bin-dir {}: {what}", path.display())]
    Binaries { path: PathBuf, what: String },
    #[error("--user {0:?}: no such user on this machine")]
    User(String),
    #[error("--dir {}: an absolute path without spaces is needed in a unit", .0.display())]
    Dir(PathBuf),
}

/// Prints the unit for `args`.
pub fn unit_command(args: &UnitArgs) -> Result<(), UnitCommandError> {
    let scenario_arg = match &args.scenario {
        // A file goes in by its absolute path: the service does not start in the folder the unit was made in.
        Some(path) if path.exists() => std::fs::canonicalize(path)
            .map_err(|source| UnitCommandError::ScenarioPath { path: path.clone(), source })?,
        Some(name) => name.clone(),
        None => PathBuf::from("panda"),
    };
    let scenario = ScenarioChoice { scenario: Some(scenario_arg.clone()), ..Default::default() }.load()?;
    let bin_dir = match &args.bin_dir {
        Some(dir) => dir.clone(),
        None => stack_supervisor::stack::default_bin_dir()?,
    };
    let bin_dir = std::fs::canonicalize(&bin_dir)
        .map_err(|e| UnitCommandError::Binaries { path: bin_dir.clone(), what: e.to_string() })?;
    for binary in ["supervisor", "plant-proc", "observer-proc", "controller-proc"] {
        if !bin_dir.join(binary).is_file() {
            return Err(UnitCommandError::Binaries { path: bin_dir, what: format!("no {binary} there") });
        }
    }
    if let Some(user) = &args.user {
        if !user_exists(user) {
            return Err(UnitCommandError::User(user.clone()));
        }
    }
    if !args.dir.is_absolute() || args.dir.to_string_lossy().contains(char::is_whitespace) {
        return Err(UnitCommandError::Dir(args.dir.clone()));
    }
    let stack = scenario.stack();
    let top_priority = stack.child_priorities().into_iter().chain([stack.realtime_priority]).max().unwrap_or(99);
    let cores = online_cores();
    print!(
        "{}",
        unit_text(&UnitPlan {
            bin_dir: &bin_dir,
            scenario: &scenario_arg,
            user: args.user.as_deref(),
            dir: &args.dir,
            top_priority,
            cores: &cores,
            stack_cores: [stack.cpu_plant, stack.cpu_observer, stack.cpu_controller, stack.cpu_supervisor],
        })
    );
    Ok(())
}

/// What goes into a unit.
struct UnitPlan<'a> {
    bin_dir: &'a Path,
    scenario: &'a Path,
    user: Option<&'a str>,
    dir: &'a Path,
    top_priority: i32,
    /// The machine's online cores.
    cores: &'a [usize],
    stack_cores: [usize; 4],
}

/// The unit file's text.
fn unit_text(plan: &UnitPlan) -> String {
    let supervisor = plan.bin_dir.join("supervisor");
    let cores: Vec<String> = plan.cores.iter().map(usize::to_string).collect();
    let mut stack_cores = plan.stack_cores.to_vec();
    stack_cores.sort_unstable();
    stack_cores.dedup();
    let stack_cores: Vec<String> = stack_cores.iter().map(usize::to_string).collect();
    let mut text = String::new();
    let mut line = |s: &str| {
        text.push_str(s);
        text.push('\n');
    };
    line("# The robot control stack, run until stopped. Made by `supervisor unit`; see docs/deploy.md.");
    line("[Unit]");
    line(&format!("Description=robot control stack: supervisor run --scenario {}", plan.scenario.display()));
    line("After=local-fs.target");
    line("");
    line("[Service]");
    line("Type=simple");
    if let Some(user) = plan.user {
        line(&format!("User={user}"));
    }
    line(&format!("WorkingDirectory={}", plan.dir.display()));
    if let Ok(relative) = plan.dir.strip_prefix("/var/lib") {
        // systemd makes the folder (owned by the service's user) before the start.
        line(&format!("StateDirectory={}", relative.display()));
    }
    line(&format!("ExecStart={} run --scenario {} --duration inf", supervisor.display(), plan.scenario.display()));
    line("# SIGINT ends a run as Ctrl-C does: the last cycle is recorded, summary.json and the figures written.");
    line("KillSignal=SIGINT");
    line("TimeoutStopSec=30");
    line("Restart=on-failure");
    line("RestartSec=5");
    line(&format!(
        "# The stack pins its processes itself (cores {} of the scenario's [stack]); the set holds every core, so",
        stack_cores.join(" ")
    ));
    line("# that an isolated one (isolcpus) can be pinned to and the helper threads have one of their own.");
    line(&format!("CPUAffinity={}", cores.join(" ")));
    line("# SCHED_FIFO up to the plant's priority, and mlockall of every page.");
    line(&format!("LimitRTPRIO={}", plan.top_priority));
    line("LimitMEMLOCK=infinity");
    line("StandardOutput=journal");
    line("StandardError=journal");
    line("");
    line("[Install]");
    line("WantedBy=multi-user.target");
    text
}

/// Whether the user exists (the password database, as systemd will look it up).
fn user_exists(user: &str) -> bool {
    let Ok(name) = std::ffi::CString::new(user) else { return false };
    // SAFETY: getpwnam with a NUL-terminated name; only the returned pointer's nullness is read.
    !unsafe { libc::getpwnam(name.as_ptr()) }.is_null()
}

/// The machine's online cores (0.. the number the kernel reports).
fn online_cores() -> Vec<usize> {
    let n = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    stack_rt::available_cores().into_iter().chain(0..n).collect::<std::collections::BTreeSet<_>>().into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unit_names_the_binaries_the_limits_and_the_clean_stop() {
        let plan = UnitPlan {
            bin_dir: Path::new("/opt/robot-stack/bin"),
            scenario: Path::new("/etc/robot-stack/arm.toml"),
            user: Some("robot"),
            dir: Path::new("/var/lib/robot-stack"),
            top_priority: 83,
            cores: &[0, 1, 2, 3],
            stack_cores: [1, 1, 1, 1],
        };
        let text = unit_text(&plan);
        for expected in [
            "ExecStart=/opt/robot-stack/bin/supervisor run --scenario /etc/robot-stack/arm.toml --duration inf\n",
            "User=robot\n",
            "WorkingDirectory=/var/lib/robot-stack\n",
            "StateDirectory=robot-stack\n",
            "KillSignal=SIGINT\n",
            "CPUAffinity=0 1 2 3\n",
            "LimitRTPRIO=83\n",
            "LimitMEMLOCK=infinity\n",
            "Restart=on-failure\n",
            "WantedBy=multi-user.target\n",
        ] {
            assert!(text.contains(expected), "{expected:?} missing from\n{text}");
        }
        let elsewhere = unit_text(&UnitPlan { user: None, dir: Path::new("/srv/runs"), ..plan });
        assert!(!elsewhere.contains("User=") && !elsewhere.contains("StateDirectory="), "{elsewhere}");
    }
}
