//! `supervisor`: the stack's one user-facing command line. The work is done by the `stack-supervisor`,
//! `stack-doctor`, `stack-faults` and `stack-bench` libraries; this binary parses the command line and prints what
//! failed.
//!
//! - `offline`: the library composed in one process (the reference run).
//! - `compare`: the four controllers on both presets beside Table 5, and the observer comparison.
//! - `run`: the multi-process stack (plant, observer, controller as child processes, the gate here).
//! - `model`: an arm's dynamics and tip kinematics at one state, from a shipped arm or a URDF file.
//! - `monitor`: the live status of a running stack, as a terminal UI or printed once.
//! - `doctor`: whether this machine is ready for the real-time cycle, item by item.
//! - `unit`: a systemd service unit that runs the stack until stopped.

mod cli;
mod initial_cmd;
mod model_cmd;
mod monitor;
mod unit_cmd;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use control_scenario::scenario::{Scenario, ScenarioLoadError};
use stack_analysis::offline;
use stack_analysis::offline::OfflineError;
use stack_analysis::summary::WriteError;
#[cfg(feature = "bench")]
use stack_bench::bench;
#[cfg(feature = "bench")]
use stack_bench::bench::{BenchError, PingPongError};
use stack_faults::faultbench;
use stack_faults::faultbench::FaultbenchError;
use stack_rt::StopSignalCreateError;
use stack_supervisor::remote::{RemoteSettings, ZenohEndpoint};
use stack_supervisor::setup::OutputDirError;
use stack_supervisor::stack::children::BinDirError;
use stack_supervisor::stack::inject::InjectionError;
use stack_supervisor::stack::StackError;
use stack_supervisor::{clean, setup, stack};
use stack_telemetry::latency;
use stack_telemetry::latency::BudgetLoadError;

#[derive(Debug, Parser)]
#[command(name = "supervisor", version, about = "APPTMC real-time control stack: run, compare and supervise")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Runs the scenario in one process and writes telemetry.csv, summary.json and the paper's figures.
    Offline {
        #[command(flatten)]
        scenario: cli::ScenarioArgs,
        /// Output folder (default: runs/offline-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Value faults, repeatable, as `run` takes them: nan:controller@12s, nan:observer@2s, nan:plant@3s
        /// (a NaN in that stage's output for one cycle); late:... is accepted and changes no value.
        #[arg(long, value_name = "SPEC")]
        inject: Vec<String>,
        /// A command script: which request (move, move_tip, stop) takes effect at which cycle, as a run's
        /// commands.csv records them (docs/commands.md).
        #[arg(long, value_name = "FILE")]
        commands: Option<PathBuf>,
    },
    /// Runs the multi-process stack: launches plant-proc, observer-proc and controller-proc, gates every cycle,
    /// records it, and reports the control figures, latency percentiles and the budget verdict.
    Run {
        #[command(flatten)]
        scenario: cli::ScenarioArgs,
        /// realtime: the plant ticks on an absolute 1 ms grid and deadlines apply; lockstep: no clock, deterministic.
        #[arg(long, value_enum, default_value = "realtime")]
        mode: stack_rt::child::Mode,
        /// Output folder (default: runs/run-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Latency budget (TOML); default: the embedded one (end-to-end p99 < 250 us, p99.9 < 500 us, ...).
        #[arg(long, value_name = "FILE")]
        budget: Option<PathBuf>,
        /// Fault injection, repeatable: kill:controller@5s, stall:observer@8s+50ms, nan:controller@12s,
        /// late:controller@14s+700us (targets: plant, observer, controller), and stall:recorder@5s+10s (the
        /// supervisor's recorder stops for that long, as behind a disk that cannot keep up).
        #[arg(long, value_name = "SPEC")]
        inject: Vec<String>,
        /// Where plant-proc, observer-proc and controller-proc are (default: beside this executable).
        #[arg(long, value_name = "DIR")]
        bin_dir: Option<PathBuf>,
        /// Do not ask for SCHED_FIFO and mlockall.
        #[arg(long)]
        no_rt: bool,
        /// Do not pin the processes to the scenario's cores.
        #[arg(long)]
        no_pin: bool,
        /// Do not restart dead children (the run ends with the arm held).
        #[arg(long)]
        no_restart: bool,
        /// Exit with status 1 when the budget (latency, counters and control health) fails.
        #[arg(long)]
        fail_on_budget: bool,
        /// Start a new part of telemetry.csv and telemetry.mcap every so much plant time or every so many bytes:
        /// 1h, 30m, 512MiB, 1GiB (parts are numbered telemetry-0000.csv, ...).
        #[arg(long, value_name = "SPEC")]
        rotate: Option<String>,
        /// Publish the live status over Zenoh: stack-bridge listens on this endpoint, tcp/HOST:PORT (or connects
        /// to it if the scenario's [remote] section says listen = false). Overrides remote.zenoh.
        #[arg(long, value_name = "ENDPOINT")]
        zenoh: Option<ZenohEndpoint>,
        /// Do not launch this role's process: print how to connect and wait for a process started by hand (in
        /// any language; docs/protocol.md), then gate it like the supervisor's own. It is not restarted: its
        /// death is detected and held, and control resumes when a new instance announces itself. Repeatable:
        /// plant, observer, controller.
        #[arg(long, value_enum, value_name = "ROLE")]
        external: Vec<FaultTarget>,
        /// How long to wait for each external process to announce itself before the run starts (s).
        #[arg(long, value_name = "SECONDS", default_value_t = 30.0, value_parser = positive_seconds)]
        external_timeout: f64,
        /// A command script (move, move_tip, stop at stated cycles; docs/commands.md): every process plans its
        /// motions at start-up; commands.csv in the run folder says what became of each.
        #[arg(long, value_name = "FILE")]
        commands: Option<PathBuf>,
    },
    /// Watches a running stack: a terminal UI of its live status (children, latency, misses, holds, joints),
    /// or with --once one status printed as text or JSON. Attaching changes nothing in the stack's timing.
    Monitor {
        #[command(flatten)]
        args: monitor::MonitorArgs,
    },
    /// Measures the machine's latency floor (a 1 kHz SCHED_FIFO thread, cyclictest), raw iceoryx2 round trips
    /// and the stack side by side, and prints one percentile table with the stack / floor ratios.
    #[cfg(feature = "bench")]
    Bench {
        #[command(flatten)]
        args: bench::BenchArgs,
    },
    /// The far end of `bench`'s iceoryx2 ping-pong (started by `bench`).
    #[cfg(feature = "bench")]
    #[command(hide = true)]
    BenchPeer {
        #[command(flatten)]
        args: bench::PeerArgs,
    },
    /// Kills one child many times in one realtime run and reports restart and resume times and the largest
    /// tracking error per episode.
    Faultbench {
        #[command(flatten)]
        scenario: cli::ScenarioArgs,
        /// How many kills.
        #[arg(long, default_value_t = 100)]
        kills: u32,
        /// Which child to kill.
        #[arg(long, value_enum, default_value = "controller")]
        target: FaultTarget,
        /// Seconds between kills.
        #[arg(long, default_value_t = 0.5)]
        spacing: f64,
        /// Output folder (default: runs/faultbench-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Where the children's binaries are (default: beside this executable).
        #[arg(long, value_name = "DIR")]
        bin_dir: Option<PathBuf>,
    },
    /// Random faults of every kind on every child during one realtime run (seeded: the same seed, the same
    /// faults), every episode checked against the safety invariants; writes chaos.json and chaos-episodes.csv,
    /// and exits with status 1 on any violation.
    Chaos {
        /// A scenario TOML file or a shipped one (default: panda, whose circle is periodic: a run of any length).
        #[arg(long, value_name = "FILE")]
        scenario: Option<PathBuf>,
        /// Run length (s).
        #[arg(long, default_value_t = 600.0)]
        duration: f64,
        /// Faults per minute: 17, 17/min, 1/s.
        #[arg(long, default_value = "17")]
        rate: String,
        /// The seed of the schedule.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The children faults hit: plant, observer, controller.
        #[arg(long, default_value = "plant,observer,controller")]
        targets: String,
        /// The kinds of fault: kill, stall, nan, late.
        #[arg(long, default_value = "kill,stall,nan,late")]
        kinds: String,
        /// The bound on an episode's largest position error (rad).
        #[arg(long, default_value_t = 0.05)]
        max_error: f64,
        /// The bound on the time from a fault to control resumed (ms).
        #[arg(long, default_value_t = 2000.0)]
        resume_bound: f64,
        /// Windows of 3 s of forged samples from a process outside the stack, spread over the run.
        #[arg(long, default_value_t = 0)]
        hostile: u32,
        /// Output folder (default: runs/chaos-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Where the children's binaries are (default: beside this executable).
        #[arg(long, value_name = "DIR")]
        bin_dir: Option<PathBuf>,
    },
    /// Checks whether this machine is ready for the stack's real-time cycle: PASS, WARN or FAIL per item, with a fix.
    ///
    /// The items: the kernel's preemption model, RT throttling, RLIMIT_RTPRIO and RLIMIT_MEMLOCK, SCHED_FIFO,
    /// mlockall and pinning as actually granted, the cores' frequency governor, SMT and isolation, the clock
    /// source, virtualisation and steal time, irqbalance, transparent huge pages, and a timer-latency probe on the
    /// stack's core at its priority. Each gets PASS, WARN or FAIL, what was found, and a fix when it is not PASS
    /// (docs/deploy.md).
    #[command(
        after_help = "Exit status: 0 unless an item is FAIL, 1 if one is; 2 if the doctor could not run (a bad scenario file)."
    )]
    Doctor {
        /// A scenario TOML file or a shipped one (default: the paper's); its [stack] section gives the cores,
        /// priorities and deadlines the checks hold the machine to.
        #[arg(long, value_name = "FILE")]
        scenario: Option<PathBuf>,
        /// Print one JSON document (items with name, verdict, found and fix; the probe's figures; the counts).
        #[arg(long)]
        json: bool,
        /// Seconds of the timer-latency probe, 0 to 3600 (0 skips it).
        // A negative value is taken as the value (and rejected with its reason), not as an unknown flag.
        #[arg(long, value_name = "S", default_value = "5", allow_negative_numbers = true, value_parser = cli::probe_seconds)]
        probe_seconds: f64,
    },
    /// Prints an arm's mass matrix, gravity and Coriolis torques, tip pose and Jacobian at one state.
    Model {
        #[command(flatten)]
        args: model_cmd::ModelArgs,
    },
    /// Prints a scenario's initial state x_0 (the reference at t = 0 plus its initial error), its joints, its
    /// arm's URDF and the true arm's friction, disturbance and payload: what a plant of another engine needs
    /// before it runs (examples/mujoco).
    Initial {
        #[command(flatten)]
        scenario: cli::ScenarioArgs,
        /// Print one JSON document: joints, position, velocity, urdf (its file), urdf_xml (its text), base, tip,
        /// dt, torque_limit, friction, disturbance and payload.
        #[arg(long)]
        json: bool,
    },
    /// Searches the observer's time scale and the band that hold a scenario's arm (offline, on the scenario,
    /// 1.5 times its friction and a payload), prints the report and writes the tuned scenario (docs/method.md,
    /// "Tuning an arm"). Exits with 1 when no candidate holds.
    Tune {
        /// The scenario TOML file to tune, or the name of a shipped one.
        #[arg(long, value_name = "FILE")]
        scenario: PathBuf,
        /// Where to write the tuned scenario (the input's text with its [ppf] and its observer's section replaced);
        /// the report goes beside it as <out>.tune.md. May be the input file.
        #[arg(long, value_name = "FILE")]
        out: PathBuf,
    },
    /// Prints a systemd service unit that runs the stack on a scenario until it is stopped (ExecStart, the
    /// cores, RLIMIT_RTPRIO and RLIMIT_MEMLOCK, restart on failure, SIGINT for a clean stop, the runs' folder),
    /// for /etc/systemd/system/ (docs/deploy.md).
    Unit {
        #[command(flatten)]
        args: unit_cmd::UnitArgs,
    },
    /// Re-executes a recorded stack run in one process (the laws recomputed, the recorded decisions imposed) and
    /// checks every cycle and figure against its record: prints `identical` and the trajectory hash, or the first
    /// cycle and field where it diverges (exit status 1).
    Replay {
        /// The run's folder (what `supervisor run` wrote).
        #[arg(value_name = "RUN_DIR")]
        run_dir: PathBuf,
        /// Stop after this cycle and write every stage's state (state-SEQ.json) for a post-mortem.
        #[arg(long, value_name = "SEQ")]
        until: Option<u64>,
        /// Where the replay writes its telemetry, summary and states (default: RUN_DIR/replay).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
    /// Removes the shared memory and root folders of runs whose supervisor was killed (SIGKILL), through
    /// iceoryx2's own cleanup.
    Clean,
    /// The hostile-sample injector that `--inject hostile@TIME+DURATION` starts: publishes forged samples into a
    /// running stack's services and writes what it sent to a JSON file.
    #[command(hide = true)]
    Hostile {
        #[arg(long)]
        run_tag: String,
        #[arg(long)]
        root: PathBuf,
        #[arg(long)]
        run_id: u64,
        #[arg(long)]
        duration_ms: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Compares APPTMC, SMC, TSMC and FTSMC on both presets (Table 5) and USOSMO against TOSMO.
    Compare {
        /// A scenario whose non-gain settings (initial error, uncertainty, ...) the comparison uses.
        #[arg(long, value_name = "FILE")]
        scenario: Option<PathBuf>,
        /// Output folder (default: runs/compare-<time>).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
}

/// Why a command failed; printed as `supervisor: <message>` with exit status 2.
#[derive(Debug, thiserror::Error)]
enum CommandError {
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error(transparent)]
    OutputDir(#[from] OutputDirError),
    #[error(transparent)]
    BinDir(#[from] BinDirError),
    #[error(transparent)]
    Budget(#[from] BudgetLoadError),
    #[error(transparent)]
    Injection(#[from] InjectionError),
    #[error(transparent)]
    Rotation(#[from] stack_telemetry::stream::rotate::RotationParseError),
    #[error("--inject: at most {} injections per run", stack::MAX_INJECTIONS)]
    TooManyInjections,
    #[error("--inject {0}: kill and stall need --mode realtime (lockstep has no deadlines and no restarts; it takes nan and late)")]
    InjectionInLockstep(String),
    #[error("{0}")]
    Commands(String),
    #[error("--inject hostile: needs --mode realtime (the injector forges samples against a running stack's clock)")]
    HostileInLockstep,
    #[error("stop handler: {0}")]
    StopHandler(#[from] StopSignalCreateError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Offline(#[from] OfflineError),
    #[cfg(feature = "bench")]
    #[error(transparent)]
    Bench(#[from] BenchError),
    #[cfg(feature = "bench")]
    #[error(transparent)]
    BenchPeer(#[from] PingPongError),
    #[error(transparent)]
    Faultbench(#[from] FaultbenchError),
    #[error(transparent)]
    Chaos(#[from] stack_faults::chaos::ChaosError),
    #[error(transparent)]
    Model(#[from] model_cmd::ModelCommandError),
    #[error(transparent)]
    Initial(#[from] initial_cmd::InitialCommandError),
    #[error(transparent)]
    Tune(#[from] stack_analysis::tune::TuneCommandError),
    #[error("--scenario {path}: {source}")]
    ScenarioRead { path: String, source: std::io::Error },
    #[error(transparent)]
    Unit(#[from] unit_cmd::UnitCommandError),
    #[error(transparent)]
    Monitor(#[from] monitor::MonitorError),
    #[error(transparent)]
    Replay(#[from] stack_analysis::replay::ReplayRunError),
    #[error("hostile injector: {0}")]
    Hostile(String),
}

/// A number of seconds above 0 (a command-line value).
fn positive_seconds(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(value) if value.is_finite() && value > 0.0 => Ok(value),
        _ => Err(format!("{text:?} is not a number of seconds above 0")),
    }
}

fn main() -> ExitCode {
    match run(Cli::parse().command) {
        Ok(code) => code,
        Err(error) => {
            eprintln!("supervisor: {error}");
            ExitCode::from(2)
        }
    }
}

/// Runs one subcommand.
fn run(command: Command) -> Result<ExitCode, CommandError> {
    match command {
        Command::Faultbench { scenario, kills, target, spacing, out, bin_dir } => {
            let out_dir = setup::output_dir(out.as_deref(), "faultbench")?;
            let options = fault_run_options(scenario.load()?, &out_dir, bin_dir, false)?;
            faultbench::faultbench(options, kills, target.into(), spacing, &out_dir)?;
        }
        Command::Chaos {
            scenario,
            duration,
            rate,
            seed,
            targets,
            kinds,
            max_error,
            resume_bound,
            hostile,
            out,
            bin_dir,
        } => {
            use stack_faults::chaos;
            let plan = chaos::ChaosPlan {
                duration_s: duration,
                rate_per_min: chaos::parse_rate(&rate)?,
                seed,
                targets: chaos::parse_targets(&targets)?,
                kinds: chaos::parse_kinds(&kinds)?,
                max_error_rad: max_error,
                resume_bound_ms: resume_bound,
                hostile_windows: hostile,
            };
            let choice = stack_supervisor::setup::ScenarioChoice {
                scenario: Some(scenario.unwrap_or_else(|| PathBuf::from("panda"))),
                preset: None,
                controller: None,
                observer: None,
                duration: Some(duration),
            };
            let scenario = choice.load()?;
            // The schedule is checked before anything is launched.
            plan.schedule(scenario.dt)?;
            plan.hostile(scenario.dt)?;
            let out_dir = setup::output_dir(out.as_deref(), "chaos")?;
            let options = fault_run_options(scenario, &out_dir, bin_dir, std::io::stdout().is_terminal())?;
            let report = chaos::chaos(options, &plan, &out_dir)?;
            return Ok(if report.passed() { ExitCode::SUCCESS } else { ExitCode::FAILURE });
        }
        Command::Hostile { run_tag, root, run_id, duration_ms, out } => {
            use stack_faults::hostile;
            let stop = stack_rt::install_stop_handler().map_err(|e| CommandError::Hostile(e.to_string()))?;
            let args =
                hostile::HostileArgs { run_tag, root, run_id, duration_ns: duration_ms * stack_rt::NS_PER_MS, out };
            let report = hostile::run_hostile(&args, &stop).map_err(|e| CommandError::Hostile(e.to_string()))?;
            println!("hostile: {} forged samples sent, flood at {:.0}/s", report.total, report.flood_rate);
        }
        Command::Clean => {
            let lines = clean::clean();
            if lines.is_empty() {
                println!("nothing to clean");
            }
            for line in lines {
                println!("{line}");
            }
        }
        run @ Command::Run { .. } => return run_command(run),
        Command::Offline { scenario, out, inject, commands } => {
            let scenario = with_script(scenario.load()?, commands.as_deref())?;
            let injections = inject
                .iter()
                .map(|spec| stack::Injection::parse(spec, scenario.dt, scenario.cycles))
                .collect::<Result<Vec<_>, _>>()?;
            let faults = offline::value_faults(&injections)?;
            let dir = setup::output_dir(out.as_deref(), "offline")?;
            offline::offline(&scenario, &faults, &dir)?;
        }
        Command::Replay { run_dir, until, out } => {
            let options = stack_analysis::replay::ReplayOptions { run_dir, until, out_dir: out };
            return Ok(replay_command(&options)?);
        }
        #[cfg(feature = "bench")]
        Command::Bench { args } => bench::bench_command(&args)?,
        Command::Model { args } => model_cmd::model_command(&args)?,
        Command::Initial { scenario, json } => initial_cmd::initial_command(&scenario.load()?, json)?,
        Command::Tune { scenario, out } => {
            let text = match scenario.to_str().and_then(control_scenario::scenario::shipped_scenario) {
                Some(text) if !scenario.exists() => text.to_owned(),
                _ => std::fs::read_to_string(&scenario)
                    .map_err(|source| CommandError::ScenarioRead { path: scenario.display().to_string(), source })?,
            };
            let loaded = Scenario::from_file_or_name(&scenario, None)?;
            if !stack_analysis::tune::tune_command(&loaded, &text, &out)? {
                return Ok(ExitCode::FAILURE);
            }
        }
        Command::Unit { args } => unit_cmd::unit_command(&args)?,
        Command::Doctor { scenario, json, probe_seconds } => return doctor_command(scenario, json, probe_seconds),
        Command::Monitor { args } => monitor::monitor_command(&args)?,
        #[cfg(feature = "bench")]
        Command::BenchPeer { args } => bench::peer_command(&args)?,
        Command::Compare { scenario, out } => {
            let args = cli::ScenarioArgs { scenario, preset: None, controller: None, observer: None, duration: None };
            let scenario = args.load()?;
            let dir = setup::output_dir(out.as_deref(), "compare")?;
            offline::compare(&scenario, &dir)?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The options of a realtime run with restarts, real-time set-up and pinning, for the fault benchmarks (which
/// add their own injections).
fn fault_run_options(
    scenario: control_scenario::scenario::Scenario,
    out_dir: &std::path::Path,
    bin_dir: Option<PathBuf>,
    live_line: bool,
) -> Result<stack::StackOptions, CommandError> {
    let bin_dir = match bin_dir {
        Some(dir) => dir,
        None => stack::default_bin_dir()?,
    };
    let options = stack::StackOptions::new(scenario, stack_rt::child::Mode::Realtime, out_dir.to_path_buf(), bin_dir);
    Ok(stack::StackOptions { live_line, ..options })
}

/// `supervisor run`.
fn run_command(command: Command) -> Result<ExitCode, CommandError> {
    let Command::Run {
        scenario,
        mode,
        out,
        budget,
        inject,
        bin_dir,
        no_rt,
        no_pin,
        no_restart,
        fail_on_budget,
        rotate,
        zenoh,
        external,
        external_timeout,
        commands,
    } = command
    else {
        unreachable!("run_command is called with `supervisor run` only");
    };
    let rotation = rotate.as_deref().map(stack_telemetry::stream::rotate::Rotation::parse).transpose()?;
    let mut scenario = with_script(scenario.load()?, commands.as_deref())?;
    if !scenario.commands.is_empty() && external.iter().any(|role| matches!(role, FaultTarget::Controller)) {
        return Err(CommandError::Commands(
            "--commands with --external controller: an external controller computes its own reference from the \
             scenario and takes no commands"
                .into(),
        ));
    }
    if let Some(endpoint) = zenoh {
        RemoteSettings::override_endpoint(&mut scenario, endpoint);
    }
    let budget = match &budget {
        Some(path) => latency::Budget::from_path(path)?,
        None => latency::Budget::default_budget(),
    };
    let faults = inject
        .iter()
        .map(|spec| stack::inject::parse_fault(spec, scenario.dt, scenario.cycles))
        .collect::<Result<Vec<_>, _>>()?;
    let (mut injections, mut recorder_stalls, mut hostile) = (Vec::new(), Vec::new(), Vec::new());
    for fault in faults {
        match fault {
            stack::inject::Fault::Child(injection) => injections.push(injection),
            stack::inject::Fault::Recorder(stall) => recorder_stalls.push(stall),
            stack::inject::Fault::Hostile(window) => hostile.push(window),
        }
    }
    if !hostile.is_empty() && mode == stack_rt::child::Mode::Lockstep {
        return Err(CommandError::HostileInLockstep);
    }
    if injections.len() + recorder_stalls.len() + hostile.len() > stack::MAX_INJECTIONS {
        return Err(CommandError::TooManyInjections);
    }
    if let Some(process_fault) = injections.iter().find(|i| i.action.needs_processes()) {
        if mode == stack_rt::child::Mode::Lockstep {
            return Err(CommandError::InjectionInLockstep(format!(
                "{}:{}",
                process_fault.action.name(),
                process_fault.target
            )));
        }
    }
    let mut external_roles = [false; 3];
    for role in external {
        let kind = ipc_types::ProcessKind::from(role);
        external_roles[stack::shared::child_index(kind)] = true;
    }
    let bin_dir = match bin_dir {
        Some(dir) => dir,
        None => stack::default_bin_dir()?,
    };
    let out_dir = setup::output_dir(out.as_deref(), "run")?;
    let options = stack::StackOptions {
        scenario,
        mode,
        out_dir: out_dir.clone(),
        budget,
        injections,
        recorder_stalls,
        hostile,
        bin_dir,
        realtime_setup: !no_rt,
        restart: !no_restart,
        pin: !no_pin,
        rotation,
        // Redrawn on stderr; only for a person watching (stdout a terminal), never into a log or a pipe.
        live_line: std::io::stdout().is_terminal(),
        watch: None,
        external: external_roles,
        external_timeout: std::time::Duration::from_secs_f64(external_timeout),
    };
    stack_doctor::print_startup_fails(&options);
    offline::report_commands(&options.scenario, &out_dir)?;
    let stop = stack_rt::install_stop_handler()?;
    let run = stack::run_stack(&options, &stop)?;
    let (_summary, verdict) = stack_analysis::run_report::write_stack_outputs(&options, &run)?;
    stack_analysis::run_report::print_report(&options, &run, &verdict, &out_dir);
    // A run ended because the machine did not hold its rate did not run as asked, whatever the budget says.
    let failed = run.rate_not_held.is_some() || (fail_on_budget && !verdict.pass);
    Ok(if failed { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

/// `scenario` with the commands of the script at `path`, if one is given.
fn with_script(scenario: Scenario, path: Option<&std::path::Path>) -> Result<Scenario, CommandError> {
    let Some(path) = path else { return Ok(scenario) };
    let script = control_scenario::commands::load_script(path, scenario.n_joints)
        .map_err(|e| CommandError::Commands(format!("--commands {}: {e}", path.display())))?;
    Ok(scenario.with_commands(script))
}

/// `supervisor doctor`: the table (or JSON) on stdout; exit status 1 when an item is FAIL.
fn doctor_command(scenario: Option<PathBuf>, json: bool, probe_seconds: f64) -> Result<ExitCode, CommandError> {
    let scenario = setup::ScenarioChoice { scenario, ..Default::default() }.load()?;
    let stop = stack_rt::install_stop_handler()?;
    let report = stack_doctor::doctor(&stack_doctor::Root::system(), &scenario, probe_seconds, &stop);
    if json {
        println!("{}", report.to_json());
    } else {
        print!("{}", report.to_text());
    }
    Ok(if report.has_fail() { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

/// `supervisor replay`: exit status 0 when identical (or stopped at `--until` with no divergence before), 1 when
/// the replay diverges.
fn replay_command(options: &stack_analysis::replay::ReplayOptions) -> Result<ExitCode, CommandError> {
    let outcome = stack_analysis::replay::replay(options)?;
    println!(
        "replay of {}: {} cycles ({} decided otherwise than nominal, {} restores), {:.0} cycles/s",
        options.run_dir.display(),
        outcome.cycles,
        outcome.decided_cycles,
        outcome.restores,
        outcome.cycles_per_second()
    );
    if let Some(divergence) = &outcome.divergence {
        println!("diverged at {divergence}");
        println!("the replay's own record is in {}", outcome.out_dir.display());
        return Ok(ExitCode::FAILURE);
    }
    if let Some(path) = &outcome.states_file {
        println!(
            "stopped after cycle {} with no divergence; every stage's state: {}",
            outcome.cycles - 1,
            path.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    let sha = outcome.replayed_sha256.as_deref().unwrap_or("");
    println!("identical  trajectory_sha256 {sha}");
    Ok(ExitCode::SUCCESS)
}

/// A child process: one to kill in `faultbench`, or one of `run --external`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum FaultTarget {
    Plant,
    Observer,
    Controller,
}

impl From<FaultTarget> for ipc_types::ProcessKind {
    fn from(value: FaultTarget) -> Self {
        match value {
            FaultTarget::Plant => Self::Plant,
            FaultTarget::Observer => Self::Observer,
            FaultTarget::Controller => Self::Controller,
        }
    }
}
