//! Setting up a stack run: its isolation and output folders, the children's command lines, spawning them in
//! order with the ready handshake, then the gate loop on this thread, and tearing everything down.

use std::path::PathBuf;
use std::process::ExitStatus;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use ipc_types::ProcessKind;
use stack_rt::child::Mode;
use stack_rt::{
    apply_rt, create_node, monotonic_ns, set_ipc_log_level, CoreKeeper, Isolation, IsolationCreateError, LogLevel,
    NodeCreateError, RtRequest, StopSignal, NS_PER_MS, NS_PER_S,
};

use super::bridge::{BridgeError, BridgePlan};
use super::children::{self, Children, LaunchPlan, SpawnError};
use super::gate_loop::{gate_loop, GateLoopError, Prepared};
use super::ports::{CheckpointStore, Ports, PortsError};
use super::run::StackRun;
use super::shared::{child_index, Shared, CHILDREN, PLANT_IDX};
use super::status::{unix_ms, StatusPlan, StatusThread};
use super::StackOptions;
use crate::setup::StackSection;
use stack_telemetry::live::{LiveBoard, LiveEntry, LiveStatus, LIVE_STATUS_VERSION};

/// Why a stack run could not be set up, launched, or run to its end.
#[derive(Debug, thiserror::Error)]
pub enum StackError {
    #[error(transparent)]
    Settings(#[from] stack_rt::SettingsError),
    #[error("isolation: {0}")]
    Isolation(#[from] IsolationCreateError),
    #[error("{}: {source}", path.display())]
    OutDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing scenario.toml: {0}")]
    WriteScenario(#[source] std::io::Error),
    #[error("creating {}: {source}", path.display())]
    CreateLogDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("iceoryx2 node: {0}")]
    Node(#[from] NodeCreateError),
    #[error(transparent)]
    Ports(#[from] PortsError),
    #[error(transparent)]
    Spawn(#[from] SpawnError),
    #[error("{} exited during start-up ({status}); see {}", kind.as_str(), log.display())]
    ExitedDuringStartup { kind: ProcessKind, status: ExitStatus, log: PathBuf },
    #[error("stopped during start-up")]
    StoppedDuringStartup,
    #[error("{:?} not ready within {READY_TIMEOUT_S} s", which.iter().map(|k| k.as_str()).collect::<Vec<_>>())]
    NotReady { which: Vec<ProcessKind> },
    #[error(
        "external {}: no process announced itself within {timeout_s} s (start it with the arguments printed above; \
         --external-timeout waits longer)",
        kind.as_str()
    )]
    ExternalNotReady { kind: ProcessKind, timeout_s: f64 },
    #[error("starting the warden thread: {0}")]
    WardenThread(#[source] std::io::Error),
    #[error("the warden thread panicked")]
    WardenPanicked,
    #[error(transparent)]
    GateLoop(#[from] GateLoopError),
    #[error(transparent)]
    Bridge(#[from] BridgeError),
}

/// How long a child may take from its spawn to its ready announcement.
const READY_TIMEOUT_S: u64 = 10;

/// Opens /dev/cpu_dma_latency and writes 0 (the PM QoS request lasts while the file stays open).
fn hold_zero_dma_latency() -> std::io::Result<std::fs::File> {
    use std::io::Write;
    let mut file = std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency")?;
    file.write_all(&0i32.to_ne_bytes())?;
    Ok(file)
}

/// A fresh run id: never 0, different per run.
fn new_run_id() -> u64 {
    let mixed = monotonic_ns() ^ (u64::from(std::process::id()) << 40) ^ 0x9e37_79b9_7f4a_7c15;
    mixed.max(1)
}

/// Runs the stack as `options` says.
pub fn run_stack(options: &StackOptions, stop: &StopSignal) -> Result<StackRun, StackError> {
    let scenario = &options.scenario;
    // A scenario that did not come through `ScenarioChoice::load` gets its [stack] section checked here.
    let period_us = scenario.period_us();
    stack_rt::StackSettings::from_section(scenario.deployment.get(stack_rt::settings::SECTION), Some(period_us))?;
    let started = std::time::Instant::now();
    let started_unix_ms = unix_ms();
    let run_id = new_run_id();
    let isolation = Isolation::unique("ax")?;
    let root = stack_rt::run_root(isolation.run_tag());
    let isolation = isolation.in_run_root()?;
    let config = isolation.config();
    let names = isolation.service_names();
    let out_dir = std::fs::canonicalize(&options.out_dir)
        .map_err(|source| StackError::OutDir { path: options.out_dir.clone(), source })?;
    let scenario_path = out_dir.join("scenario.toml");
    std::fs::write(&scenario_path, scenario.to_toml()).map_err(StackError::WriteScenario)?;
    let log_dir = out_dir.join("logs");
    // Each run starts its children's logs afresh (restarts of a run append to them).
    let _ = std::fs::remove_dir_all(&log_dir);
    std::fs::create_dir_all(&log_dir).map_err(|source| StackError::CreateLogDir { path: log_dir.clone(), source })?;

    set_ipc_log_level(LogLevel::Warn);
    // Like cyclictest: while the file is open with 0 written, idle CPUs stay out of deep sleep states, which on
    // this VM cuts the wake-up of an idle core from ~100 us to ~20 us. Where it is denied the run goes on.
    let mut dma_warning = None;
    let stack = scenario.stack();
    let _dma_latency = if options.realtime_setup && stack.zero_dma_latency {
        match hold_zero_dma_latency() {
            Ok(file) => Some(file),
            Err(e) => {
                dma_warning = Some(format!("supervisor: /dev/cpu_dma_latency: {e}; idle CPUs may wake slowly"));
                None
            }
        }
    } else {
        None
    };
    // The stack's cores kept out of idle between cycles (realtime, pinned): a halted vCPU comes back cold.
    let keep = options.pin && options.mode == Mode::Realtime && stack.keep_core_awake;
    let (keeper, keeper_errors) = if keep {
        CoreKeeper::start(&[stack.cpu_plant, stack.cpu_observer, stack.cpu_controller, stack.cpu_supervisor])
    } else {
        CoreKeeper::start(&[])
    };
    let result = (|| {
        let node = create_node(&config, "supervisor")?;
        let grid_period_ns = (options.mode == Mode::Realtime).then(|| scenario.period_ns());
        let mut ports = Ports::create(&node, &names, run_id, grid_period_ns, options.external, stop)?;
        let run = RunIdentity { run_id, started_unix_ms, out_dir: &out_dir };
        let outcome = drive(options, stop, &config, &isolation, &run, &scenario_path, &log_dir, &mut ports);
        drop(ports);
        drop(node);
        outcome
    })();
    // Whatever happened, no shared memory of this run stays behind.
    let _ = stack_rt::cleanup_dead_nodes(&config);
    let residue = stack_rt::remove_run_residue(&config);
    let _ = std::fs::remove_dir_all(&root);
    let mut run = result?;
    run.rt_warnings.extend(dma_warning);
    run.rt_warnings.extend(keeper_errors.iter().map(|e| format!("supervisor: {e}")));
    run.kept_cores = keeper.kept_cores().to_vec();
    drop(keeper);
    if let Err(e) = residue {
        run.child_exits.push(format!("iceoryx2 residue not removed: {e}"));
    }
    run.wall_time_s = started.elapsed().as_secs_f64();
    run.prefix = isolation.file_prefix();
    Ok(run)
}

/// What identifies a run beside its isolation.
struct RunIdentity<'a> {
    run_id: u64,
    started_unix_ms: u64,
    /// The run folder, canonical.
    out_dir: &'a std::path::Path,
}

/// The live status of a run before its first cycle: what the run is (the recorder adds its figures, the status
/// thread the children and the state).
fn initial_status(options: &StackOptions, isolation: &Isolation, out_dir: &std::path::Path) -> LiveStatus {
    let scenario = &options.scenario;
    LiveStatus {
        version: LIVE_STATUS_VERSION,
        run_tag: isolation.run_tag().to_string(),
        pid: std::process::id(),
        out_dir: out_dir.display().to_string(),
        state: "starting".into(),
        mode: options.mode.name().into(),
        arm: scenario.arm_name().to_string(),
        controller: scenario.controller.name().into(),
        observer: scenario.observer.name().into(),
        joint_names: scenario.joint_names(),
        duration_s: (!scenario.until_stopped()).then_some(scenario.duration),
        ..LiveStatus::default()
    }
}

/// How the children are launched, and the core of the supervisor's helper threads (when pinned).
fn launch_plan(
    options: &StackOptions,
    isolation: &Isolation,
    run_id: u64,
    scenario_path: &std::path::Path,
    log_dir: &std::path::Path,
) -> (LaunchPlan, Option<usize>) {
    let scenario = &options.scenario;
    let stack = scenario.stack();
    let mut common_args = vec![
        "--run-tag".to_string(),
        isolation.run_tag().to_string(),
        "--root".into(),
        isolation.root_path().display().to_string(),
        "--run-id".into(),
        run_id.to_string(),
        "--scenario".into(),
        scenario_path.display().to_string(),
        "--mode".into(),
        options.mode.name().into(),
    ];
    if options.realtime_setup && stack.lock_memory {
        common_args.push("--lock-memory".into());
    }
    let pin = options.pin;
    // The supervisor's helper threads (warden, recorder, status) run at normal priority on a core the loop does not use.
    let helper_core = pin.then(|| {
        let cores = stack_rt::available_cores();
        cores.iter().copied().find(|c| *c != stack.cpu_supervisor).unwrap_or(stack.cpu_supervisor)
    });
    let plan = LaunchPlan {
        bin_dir: options.bin_dir.clone(),
        log_dir: log_dir.to_path_buf(),
        common_args,
        cores: if pin {
            [Some(stack.cpu_plant), Some(stack.cpu_observer), Some(stack.cpu_controller)]
        } else {
            [None; 3]
        },
        priorities: if options.realtime_setup { stack.child_priorities().map(Some) } else { [None; 3] },
        restart: options.restart && options.mode == Mode::Realtime,
        backoff_ms: scenario.file.policy.restart_backoff_ms,
        max_restarts: scenario.file.policy.max_restarts,
        window: Duration::from_secs_f64(scenario.file.policy.restart_window_s),
        external: options.external,
        external_timeout: options.external_timeout,
        grid: stack.grid_placement(scenario.period_ns()),
    };
    (plan, helper_core)
}

/// The status thread, publishing the live board.
#[allow(clippy::too_many_arguments)]
fn start_status(
    options: &StackOptions,
    config: &iceoryx2::config::Config,
    isolation: &Isolation,
    run: &RunIdentity,
    helper_core: Option<usize>,
    board: &Arc<LiveBoard>,
    shared: &Arc<Shared>,
    stop: &StopSignal,
) -> std::io::Result<StatusThread> {
    StatusThread::start(
        StatusPlan {
            config: config.clone(),
            topic: isolation.service_names().status(),
            entry: LiveEntry {
                run_tag: isolation.run_tag().to_string(),
                root: isolation.root_path().display().to_string(),
                run_id: run.run_id,
                pid: std::process::id(),
                out_dir: run.out_dir.display().to_string(),
                started_unix_ms: run.started_unix_ms,
            },
            out_dir: run.out_dir.to_path_buf(),
            helper_core,
            live_line: options.live_line,
            dt: options.scenario.dt,
            // The supervisor's node (the ports); the status thread has one of its own.
            own_nodes: 1,
        },
        Arc::clone(board),
        Arc::clone(shared),
        stop.clone(),
    )
}

/// The warnings in the children's logs, added to the run's (each once, sorted).
fn add_child_warnings(run: &mut StackRun, log_dir: &std::path::Path) {
    for kind in CHILDREN {
        let log = log_dir.join(format!("{}.log", kind.as_str()));
        if let Ok(text) = std::fs::read_to_string(&log) {
            run.rt_warnings.extend(text.lines().filter(|l| l.contains("warning")).map(str::to_owned));
        }
    }
    run.rt_warnings.sort();
    run.rt_warnings.dedup();
}

#[allow(clippy::too_many_arguments)]
fn drive(
    options: &StackOptions,
    stop: &StopSignal,
    config: &iceoryx2::config::Config,
    isolation: &Isolation,
    run: &RunIdentity,
    scenario_path: &std::path::Path,
    log_dir: &std::path::Path,
    ports: &mut Ports,
) -> Result<StackRun, StackError> {
    let scenario = &options.scenario;
    let stack = scenario.stack();
    let run_id = run.run_id;
    let pin = options.pin;
    let (plan, helper_core) = launch_plan(options, isolation, run_id, scenario_path, log_dir);
    // The Zenoh bridge, if the run asks for one: checked before anything starts, run beside the stack (bridge.rs).
    let bridge = BridgePlan::new(options, isolation, run_id, log_dir, helper_core)?;
    let mut store = CheckpointStore::new(options.external);
    let mut slots: [Option<std::process::Child>; 3] = [None, None, None];
    // Built before the chain starts: the first tick must not wait for it.
    let prepared = Prepared::new(options).map_err(StackError::GateLoop)?;
    let shared = Arc::new(Shared::new(options.injections.len()));
    let launched = launch(&plan, options.external_timeout, ports, &mut store, &mut slots, &shared, stop);
    if let Err(error) = launched {
        let mut children = Children { slots };
        children::stop_all(&mut children, Duration::from_millis(500));
        return Err(error);
    }
    let warden = {
        let shared = Arc::clone(&shared);
        let injections = options.injections.clone();
        let config = config.clone();
        let plan = plan.clone();
        let children = Children { slots };
        std::thread::Builder::new()
            .name("warden".into())
            .spawn(move || children::warden(children, plan, shared, injections, config, helper_core))
            .map_err(StackError::WardenThread)?
    };
    let hostile = start_hostile(options, isolation, run_id, run.out_dir, log_dir, &shared)?;
    let board = Arc::new(LiveBoard::new(initial_status(options, isolation, run.out_dir)));
    let mut rt_warnings = Vec::new();
    let status = start_status(options, config, isolation, run, helper_core, &board, &shared, stop);
    // Without the status thread the run goes on; only its live view is missing.
    let status = status
        .map_err(|e| rt_warnings.push(format!("supervisor: live status: starting its thread: {e}; no live status")))
        .ok();
    // The bridge forwards the status topic, which the status thread has created by now.
    let bridge = bridge.map(BridgePlan::start);
    // The gate loop runs on this thread: pinned and at SCHED_FIFO where permitted.
    if options.realtime_setup {
        let report = apply_rt(&RtRequest {
            core: pin.then_some(stack.cpu_supervisor),
            fifo_priority: Some(stack.realtime_priority),
            lock_memory: stack.lock_memory,
        });
        rt_warnings.extend(report.denials().map(|d| format!("supervisor: {d}; running without it")));
    }
    let looped = gate_loop(prepared, options, ports, &mut store, &shared, run_id, helper_core, &board);
    shared.shutting_down.store(true, Ordering::Release);
    let mut children = warden.join().map_err(|_| StackError::WardenPanicked)?;
    let _ = stack_rt::set_normal_scheduling();
    let exits = children::stop_all(&mut children, Duration::from_secs(2));
    for child_idx in 0..CHILDREN.len() {
        shared.note_exit(child_idx);
    }
    let hostile_lines = hostile.map(|thread| thread.join().unwrap_or_default()).unwrap_or_default();
    // Its last status says `finished`, with the children stopped.
    rt_warnings.extend(status.map(StatusThread::finish).unwrap_or_default());
    let mut run = looped?;
    run.child_exits.extend(exits);
    run.child_exits.extend(hostile_lines);
    run.rt_warnings.extend(rt_warnings);
    add_child_warnings(&mut run, log_dir);
    run.restarts = [0, 1, 2].map(|i| shared.restarts[i].load(Ordering::Acquire));
    run.child_exits.extend(bridge.into_iter().flat_map(|bridge| bridge.stop()));
    Ok(run)
}

/// Starts the thread that launches the run's hostile injectors at their cycles and, once the run is over, waits
/// for their reports (`hostile-K.json` in the run folder); it returns a line about each. `None` without windows.
fn start_hostile(
    options: &StackOptions,
    isolation: &Isolation,
    run_id: u64,
    out_dir: &std::path::Path,
    log_dir: &std::path::Path,
    shared: &Arc<Shared>,
) -> Result<Option<std::thread::JoinHandle<Vec<String>>>, StackError> {
    if options.hostile.is_empty() {
        return Ok(None);
    }
    let mut windows = options.hostile.clone();
    windows.sort_by_key(|w| w.at_seq);
    let in_bin_dir = options.bin_dir.join("supervisor");
    let exe = if in_bin_dir.exists() { Ok(in_bin_dir) } else { std::env::current_exe() };
    let (tag, root) = (isolation.run_tag().to_string(), isolation.root_path());
    let (out_dir, log_dir, shared) = (out_dir.to_path_buf(), log_dir.to_path_buf(), Arc::clone(shared));
    let thread = std::thread::Builder::new().name("hostile".into()).spawn(move || {
        let mut lines = Vec::new();
        let mut launched = Vec::new();
        for (k, window) in windows.iter().enumerate() {
            while shared.seq.load(Ordering::Acquire) < window.at_seq {
                if shared.shutting_down.load(Ordering::Acquire) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            if shared.shutting_down.load(Ordering::Acquire) {
                lines.push(format!("hostile window {} not reached: the run ended first", k + 1));
                continue;
            }
            let args = crate::hostile_launch::HostileArgs {
                run_tag: tag.clone(),
                root: root.clone(),
                run_id,
                duration_ns: window.duration_ns,
                out: out_dir.join(format!("hostile-{}.json", k + 1)),
            };
            let log = std::fs::OpenOptions::new().create(true).append(true).open(log_dir.join("hostile.log"));
            let spawned = match (&exe, log) {
                (Ok(exe), Ok(log)) => crate::hostile_launch::spawn_detached(exe, &args, log),
                (Err(e), _) => Err(std::io::Error::new(e.kind(), e.to_string())),
                (_, Err(e)) => Err(e),
            };
            match spawned {
                Ok(()) => launched.push((args.out, monotonic_ns() + window.duration_ns + HOSTILE_REPORT_GRACE_NS)),
                Err(e) => lines.push(format!("hostile window {}: the injector did not start: {e}", k + 1)),
            }
        }
        let mut ended_at = None;
        for (path, until) in launched {
            let report = loop {
                if let Some(report) = crate::hostile_launch::read_report(&path) {
                    break Some(report);
                }
                // A run that ended before the window did: the injector notices within 2 s.
                if shared.shutting_down.load(Ordering::Acquire) {
                    ended_at.get_or_insert(monotonic_ns());
                }
                let ended_long_ago = ended_at.is_some_and(|at| monotonic_ns() > at + HOSTILE_REPORT_GRACE_NS);
                if monotonic_ns() > until || ended_long_ago {
                    break None;
                }
                std::thread::sleep(Duration::from_millis(10));
            };
            lines.push(match report {
                Some(r) => format!(
                    "hostile injector (pid {}): {} forged samples sent, flood at {:.0}/s, {} send errors; {}",
                    r.pid,
                    r.total,
                    r.flood_rate,
                    r.send_errors,
                    path.display()
                ),
                None => format!("hostile injector: no report at {}", path.display()),
            });
        }
        lines
    });
    thread.map(Some).map_err(StackError::WardenThread)
}

/// How long after its window ends an injector's report is awaited.
const HOSTILE_REPORT_GRACE_NS: u64 = 3 * NS_PER_S;

/// Spawns observer and controller (or waits for the external ones), waits until they are ready, then the plant
/// (which starts the clock).
fn launch(
    plan: &LaunchPlan,
    external_timeout: Duration,
    ports: &mut Ports,
    store: &mut CheckpointStore,
    slots: &mut [Option<std::process::Child>; 3],
    shared: &Shared,
    stop: &StopSignal,
) -> Result<(), StackError> {
    let wait_ready = |ports: &mut Ports,
                      store: &mut CheckpointStore,
                      slots: &mut [Option<std::process::Child>; 3],
                      which: &[ProcessKind]| {
        let until = monotonic_ns() + READY_TIMEOUT_S * NS_PER_S;
        loop {
            store.drain(ports);
            if which.iter().all(|k| store.ready[child_index(*k)]) {
                return Ok(());
            }
            for kind in which {
                if let Some(child) = slots[child_index(*kind)].as_mut() {
                    if let Ok(Some(status)) = child.try_wait() {
                        let log = plan.log_dir.join(format!("{}.log", kind.as_str()));
                        return Err(StackError::ExitedDuringStartup { kind: *kind, status, log });
                    }
                }
            }
            if stop.is_stop_requested() {
                return Err(StackError::StoppedDuringStartup);
            }
            if monotonic_ns() > until {
                return Err(StackError::NotReady { which: which.to_vec() });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    for kind in [ProcessKind::Observer, ProcessKind::Controller] {
        if plan.external[child_index(kind)] {
            continue;
        }
        let child = plan.spawn(kind, false, &[])?;
        shared.note_spawn(child_index(kind), child.id());
        slots[child_index(kind)] = Some(child);
    }
    for kind in [ProcessKind::Observer, ProcessKind::Controller] {
        if plan.external[child_index(kind)] {
            wait_external(kind, plan, external_timeout, ports, store, stop)?;
        }
    }
    wait_ready(ports, store, slots, &[ProcessKind::Observer, ProcessKind::Controller])?;
    // Tick 0 ahead by more than the plant's start-up and the gate loop's set-up take on this VM (with 30 ms the
    // gate was at times 8 ms late for tick 0 and the plant's watchdog held the first cycles).
    // Placed against the kernel's periodic tick (on whole milliseconds of CLOCK_MONOTONIC), which runs on a core
    // kept awake: a tick that lands in the plant's pre-wake or in the chain costs it 10-40 us. The whole
    // milliseconds fall midway between the gate's deadline and the next pre-wake (at 1 kHz: t_k + 725 us).
    if plan.external[PLANT_IDX] {
        // An external plant starts its own clock: tick 0 comes 20 ms after its start-up began, placed the same way.
        wait_external(ProcessKind::Plant, plan, external_timeout, ports, store, stop)?;
        return wait_ready(ports, store, slots, &[ProcessKind::Plant]);
    }
    let start_ns = plan.grid.first_tick_ns(monotonic_ns() + START_LEAD_MS * NS_PER_MS);
    let plant = plan.spawn(ProcessKind::Plant, false, &["--start-ns".to_string(), start_ns.to_string()])?;
    shared.note_spawn(PLANT_IDX, plant.id());
    slots[PLANT_IDX] = Some(plant);
    wait_ready(ports, store, slots, &[ProcessKind::Plant])
}

/// How far ahead of the plant's spawn its tick 0 lies.
const START_LEAD_MS: u64 = 150;

/// Prints how to start the external process of role `kind`, and waits until one announces itself.
fn wait_external(
    kind: ProcessKind,
    plan: &LaunchPlan,
    timeout: Duration,
    ports: &mut Ports,
    store: &mut CheckpointStore,
    stop: &StopSignal,
) -> Result<(), StackError> {
    use std::io::Write;
    println!(
        "external {}: connect with {} --supervisor-pid {}",
        kind.as_str(),
        plan.common_args.join(" "),
        std::process::id()
    );
    let _ = std::io::stdout().flush();
    let until = std::time::Instant::now() + timeout;
    loop {
        store.drain(ports);
        if store.ready[child_index(kind)] {
            println!("external {}: pid {} announced itself", kind.as_str(), store.adopted[child_index(kind)]);
            return Ok(());
        }
        if stop.is_stop_requested() {
            return Err(StackError::StoppedDuringStartup);
        }
        if std::time::Instant::now() > until {
            return Err(StackError::ExternalNotReady { kind, timeout_s: timeout.as_secs_f64() });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}
