//! The supervisor's side of a stack run: ports, launch, the per-cycle gate loop and the record.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use rtrb::{Consumer, RingBuffer};

use control_core::laws::{self, AnyObserver};
use control_core::metrics::{CycleRecord, FLAG_DEGRADED, FLAG_REARMED};
use control_core::observer::UncertaintyObserver;
use control_core::safety::{Candidate, CommandSource, Gate};
use control_core::state::JointState;
use ipc_types::{
    command_flags, state_flags, ActuatorCommand, Checkpoint, ControlCommand, Estimate, FaultCommand, FaultKind, Header,
    PlantState, ProcessKind,
};
use nalgebra::Vector3;
use stack_rt::child::{self, Mode, CHECKPOINT_READY, CHECKPOINT_STATE};
use stack_rt::{
    apply_rt, create_listener, create_node, monotonic_ns, set_ipc_log_level, CoreKeeper, Inlet, Isolation, LogLevel,
    Outlet, RtRequest, SeqGate, StopSignal, Waiter, Woken, NS_PER_MS, NS_PER_US,
};

use super::children::{self, child_index, Children, LaunchPlan, Shared, CHILDREN};
use super::inject::{FaultAction, Injection};
use super::misses::{self, CycleWindows, Miss, MissCounts};
use super::StackOptions;
use crate::latency::{self, HistId, LatencySet};

/// Per-cycle timings the stack adds to the offline record (CLOCK_MONOTONIC ns; 0 when unknown).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CycleTiming {
    pub tick_ns: u64,
    pub lateness_ns: u64,
    pub state_sent_ns: u64,
    pub supervisor_state_recv_ns: u64,
    pub observer_state_recv_ns: u64,
    pub estimate_sent_ns: u64,
    pub observer_compute_ns: u64,
    pub controller_state_recv_ns: u64,
    pub controller_estimate_recv_ns: u64,
    pub command_sent_ns: u64,
    pub controller_compute_ns: u64,
    pub supervisor_command_recv_ns: u64,
    pub actuator_sent_ns: u64,
    pub plant_command_recv_ns: u64,
    /// What the gate decided (the plant may still have held on its own: see the record's source).
    pub gate_source: Option<CommandSource>,
    pub command_flags: u32,
    pub estimate_flags: u32,
}

/// Counters of a stack run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StackCounters {
    /// Cycles whose record is missing (seq gaps in the state stream, or never completed).
    pub lost_cycles: u64,
    /// Cycles whose u_k missed the gate's deadline (held or repeated), plus plant watchdog holds.
    pub deadline_misses: u64,
    /// Of those, the ones explained by none of the causes below (see [`misses`](super::misses)).
    pub deadline_misses_stack: u64,
    /// Of those, the ones whose plant tick woke so late that the chain could not make the deadline.
    pub deadline_misses_plant_wakeup: u64,
    /// Of those, the ones in which a process of the chain that had its input and was the highest-priority
    /// runnable one did not run for [`VM_STALL_NS`](super::misses::VM_STALL_NS) or more: the vCPU was away (on
    /// this VM a busy loop sees gaps of up to ~650 us that the guest does not account as steal).
    pub deadline_misses_vcpu_away: u64,
    /// Of those, the ones while an injected fault was in effect.
    pub deadline_misses_injected: u64,
    pub hold_cycles: u64,
    pub hold_deadline: u64,
    pub hold_invalid: u64,
    pub hold_latched: u64,
    pub hold_plant_watchdog: u64,
    /// Cycles whose u_k missed the deadline and the previous command was applied again.
    pub repeat_last: u64,
    /// Cycles the controller ran on a stale estimate.
    pub degraded_cycles: u64,
    /// Commands that arrived after their cycle was closed.
    pub late_commands: u64,
    /// Samples dropped by the supervisor's inlets: another run's, stale, duplicate.
    pub dropped_other_run: u64,
    pub dropped_stale: u64,
    pub dropped_duplicate: u64,
    /// Commands rejected as non-finite or over the limits.
    pub invalid_commands: u64,
    /// Non-finite torques the plant applied (must be 0).
    pub non_finite_applied: u64,
    /// States the supervisor never received (seq gaps in its state stream).
    pub state_gaps: u64,
    /// Completed cycles the recorder could not take (its ring was full); they count as lost.
    pub telemetry_overflow: u64,
}

/// One fault episode's measures.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FaultEpisode {
    pub kind: String,
    pub target: String,
    pub at_s: f64,
    /// Injection -> first cycle the gate held (us).
    pub detect_us: Option<f64>,
    /// Injection -> the hold torque published (us).
    pub hold_us: Option<f64>,
    /// Injection -> the restarted process spawned (ms), for kills.
    pub restart_ms: Option<f64>,
    /// Injection -> control resumed: the controller's torque applied again (ms).
    pub resume_ms: Option<f64>,
    pub hold_cycles: u64,
    /// Largest |z_e| on any joint from the injection to resume (rad).
    pub max_error_rad: f64,
    /// The cycles (indices in the record) in which the fault was in effect: injection to resume.
    #[serde(skip)]
    pub cycles: std::ops::Range<usize>,
}

/// Everything a stack run produced.
pub struct StackRun {
    pub records: Vec<CycleRecord>,
    pub timings: Vec<CycleTiming>,
    pub latency: LatencySet,
    pub counters: StackCounters,
    pub faults: Vec<FaultEpisode>,
    /// Every missed cycle and what it is put down to.
    pub misses: Vec<Miss>,
    pub restarts: [u32; 3],
    pub rt_warnings: Vec<String>,
    /// The cores a [`CoreKeeper`] kept awake during the run (`stack.keep_core_awake`; realtime and pinned only).
    pub kept_cores: Vec<usize>,
    pub child_exits: Vec<String>,
    pub wall_time_s: f64,
    pub prefix: String,
}

impl StackCounters {
    /// Adds the counters of another run (a measurement taken in slices).
    pub fn add(&mut self, other: &StackCounters) {
        // Destructured so that a new counter cannot be left out here.
        let StackCounters {
            lost_cycles: _,
            deadline_misses: _,
            deadline_misses_stack: _,
            deadline_misses_plant_wakeup: _,
            deadline_misses_vcpu_away: _,
            deadline_misses_injected: _,
            hold_cycles: _,
            hold_deadline: _,
            hold_invalid: _,
            hold_latched: _,
            hold_plant_watchdog: _,
            repeat_last: _,
            degraded_cycles: _,
            late_commands: _,
            dropped_other_run: _,
            dropped_stale: _,
            dropped_duplicate: _,
            invalid_commands: _,
            non_finite_applied: _,
            state_gaps: _,
            telemetry_overflow: _,
        } = other;
        self.lost_cycles += other.lost_cycles;
        self.deadline_misses += other.deadline_misses;
        self.deadline_misses_stack += other.deadline_misses_stack;
        self.deadline_misses_plant_wakeup += other.deadline_misses_plant_wakeup;
        self.deadline_misses_vcpu_away += other.deadline_misses_vcpu_away;
        self.deadline_misses_injected += other.deadline_misses_injected;
        self.hold_cycles += other.hold_cycles;
        self.hold_deadline += other.hold_deadline;
        self.hold_invalid += other.hold_invalid;
        self.hold_latched += other.hold_latched;
        self.hold_plant_watchdog += other.hold_plant_watchdog;
        self.repeat_last += other.repeat_last;
        self.degraded_cycles += other.degraded_cycles;
        self.late_commands += other.late_commands;
        self.dropped_other_run += other.dropped_other_run;
        self.dropped_stale += other.dropped_stale;
        self.dropped_duplicate += other.dropped_duplicate;
        self.invalid_commands += other.invalid_commands;
        self.non_finite_applied += other.non_finite_applied;
        self.state_gaps += other.state_gaps;
        self.telemetry_overflow += other.telemetry_overflow;
    }
}

impl StackRun {
    /// Appends a later run of the same measurement: records, timings and faults follow on; the latency totals
    /// and the counters add up (intervals and budget are per run).
    pub fn absorb(&mut self, later: StackRun) {
        // The later run's misses point into its own record, which goes after this one's.
        let offset = self.records.len();
        self.misses.extend(later.misses.iter().map(|m| Miss { cycle_idx: m.cycle_idx + offset, ..*m }));
        self.records.extend(later.records);
        self.timings.extend(later.timings);
        self.latency.add_totals(&later.latency);
        self.counters.add(&later.counters);
        self.faults.extend(later.faults);
        for (mine, theirs) in self.restarts.iter_mut().zip(later.restarts) {
            *mine += theirs;
        }
        self.rt_warnings
            .extend(later.rt_warnings.into_iter().filter(|w| !self.rt_warnings.contains(w)).collect::<Vec<_>>());
        self.child_exits.extend(later.child_exits);
        for core in later.kept_cores {
            if !self.kept_cores.contains(&core) {
                self.kept_cores.push(core);
            }
        }
        self.wall_time_s += later.wall_time_s;
    }
}

/// The supervisor's ports.
struct Ports {
    state: Inlet<PlantState>,
    estimate: Inlet<Estimate>,
    command: Inlet<ControlCommand>,
    actuator: Outlet<ActuatorCommand>,
    fault: Outlet<FaultCommand>,
    checkpoints: [Inlet<Checkpoint>; 3],
    restores: [Outlet<Checkpoint>; 3],
    waiter: Waiter,
}

fn port_err(what: &str) -> impl Fn(stack_rt::PortCreateError) -> String + '_ {
    move |e| format!("{what}: {e}")
}

impl Ports {
    fn create(
        node: &stack_rt::IpcNode,
        names: &ipc_types::ServiceNames,
        run_id: u64,
        stop: &StopSignal,
    ) -> Result<Self, String> {
        let gate = || SeqGate::new(run_id);
        let checkpoint =
            |kind| Inlet::create(node, &names.checkpoint(kind), gate()).map_err(port_err("checkpoint topic"));
        let restore = |kind| Outlet::create(node, &names.restore(kind)).map_err(port_err("restore topic"));
        let mut waiter = Waiter::new(stop).map_err(|e| format!("waiter: {e:?}"))?;
        for event in [names.state().event, names.command().event] {
            let listener = create_listener(node, &event).map_err(port_err("event"))?;
            waiter.attach(listener).map_err(|e| format!("waiter: {e:?}"))?;
        }
        Ok(Self {
            state: Inlet::create(node, &names.state(), gate()).map_err(port_err("state topic"))?,
            estimate: Inlet::create(node, &names.estimate(), gate()).map_err(port_err("estimate topic"))?,
            command: Inlet::create(node, &names.command(), gate()).map_err(port_err("command topic"))?,
            actuator: Outlet::create(node, &names.actuator()).map_err(port_err("actuator topic"))?,
            fault: Outlet::create(node, &names.fault()).map_err(port_err("fault topic"))?,
            checkpoints: [
                checkpoint(ProcessKind::Plant)?,
                checkpoint(ProcessKind::Observer)?,
                checkpoint(ProcessKind::Controller)?,
            ],
            restores: [
                restore(ProcessKind::Plant)?,
                restore(ProcessKind::Observer)?,
                restore(ProcessKind::Controller)?,
            ],
            waiter,
        })
    }
}

/// The newest checkpoint of each child and whether it announced itself ready.
struct CheckpointStore {
    latest: [Option<Checkpoint>; 3],
    ready: [bool; 3],
    /// A restart of this child is being tended.
    restoring: [bool; 3],
}

impl CheckpointStore {
    fn drain(&mut self, ports: &mut Ports) {
        for child_idx in 0..3 {
            while let Ok(Some(received)) = ports.checkpoints[child_idx].receive() {
                // Any sample of an instance says it is up: its ready announcement can be overtaken by its first
                // state checkpoint when the supervisor drains late.
                match received.value.kind {
                    CHECKPOINT_READY => self.ready[child_idx] = true,
                    CHECKPOINT_STATE => {
                        self.ready[child_idx] = true;
                        self.latest[child_idx] = Some(received.value);
                    }
                    _ => {}
                }
            }
        }
    }
}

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
pub fn run_stack(options: &StackOptions, stop: &StopSignal) -> Result<StackRun, String> {
    let scenario = &options.scenario;
    let started = std::time::Instant::now();
    let run_id = new_run_id();
    let isolation = Isolation::unique("ax").map_err(|e| format!("isolation: {e}"))?;
    let root = std::path::PathBuf::from(format!("/tmp/iox2-{}", isolation.run_tag()));
    let isolation = isolation.with_root_path(&root).map_err(|e| format!("isolation: {e}"))?;
    let config = isolation.config();
    let names = isolation.service_names();
    let out_dir = std::fs::canonicalize(&options.out_dir).map_err(|e| format!("{}: {e}", options.out_dir.display()))?;
    let scenario_path = out_dir.join("scenario.toml");
    std::fs::write(&scenario_path, scenario.to_toml()).map_err(|e| format!("writing scenario.toml: {e}"))?;
    let log_dir = out_dir.join("logs");
    // Each run starts its children's logs afresh (restarts of a run append to them).
    let _ = std::fs::remove_dir_all(&log_dir);
    std::fs::create_dir_all(&log_dir).map_err(|e| format!("creating {}: {e}", log_dir.display()))?;

    set_ipc_log_level(LogLevel::Warn);
    // Like cyclictest: while the file is open with 0 written, idle CPUs stay out of deep sleep states, which on
    // this VM cuts the wake-up of an idle core from ~100 us to ~20 us. Where it is denied the run goes on.
    let mut dma_warning = None;
    let _dma_latency = if options.realtime_setup && scenario.file.stack.zero_dma_latency {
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
    let stack = &scenario.file.stack;
    let keep = options.pin && options.mode == Mode::Realtime && stack.keep_core_awake;
    let (keeper, keeper_errors) = if keep {
        CoreKeeper::start(&[stack.cpu_plant, stack.cpu_observer, stack.cpu_controller, stack.cpu_supervisor])
    } else {
        CoreKeeper::start(&[])
    };
    let result = (|| {
        let node = create_node(&config, "supervisor").map_err(|e| format!("iceoryx2 node: {e}"))?;
        let mut ports = Ports::create(&node, &names, run_id, stop)?;
        let outcome = drive(options, stop, &config, &isolation, run_id, &scenario_path, &log_dir, &mut ports);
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

/// Completes cycle k-1's record with what the plant reports in x_k it applied over k-1, and, if u_(k-1) missed the
/// deadline but has come since (`late`), with that command's stamps: they tell where the time went.
fn complete_cycle(
    mut done: Pending,
    sample: &PlantState,
    late: Option<(ControlCommand, u64)>,
    counters: &mut StackCounters,
) -> Pending {
    if done.timing.command_sent_ns == 0 {
        if let Some((c, _)) = late.filter(|(c, _)| c.header.seq == done.record.seq) {
            done.timing.controller_state_recv_ns = c.state_recv_ns;
            done.timing.controller_estimate_recv_ns = c.estimate_recv_ns;
            done.timing.command_sent_ns = c.header.sent_ns;
            done.timing.controller_compute_ns = c.compute_ns;
        }
    }
    if done.record.seq + 1 == sample.header.seq {
        let applied = Vector3::from(sample.applied_torque);
        done.record.torque = applied;
        done.record.uncertainty = Vector3::from(sample.true_uncertainty);
        done.record.source = sample.applied_source().map_or(CommandSource::PlantWatchdog, child::source_from_wire);
        if !applied.iter().all(|v| v.is_finite()) {
            counters.non_finite_applied += 1;
        }
        if sample.command_seq == done.record.seq && sample.command_recv_ns != 0 {
            done.timing.plant_command_recv_ns = sample.command_recv_ns;
        }
    }
    done
}

/// Moves every queued command into `ring` (by seq) unless it is for a cycle before `current_seq`: those are
/// late, counted, and the newest of them is returned (its stamps complete its cycle's record).
fn drain_commands(
    inlet: &mut Inlet<ControlCommand>,
    ring: &mut [Option<(ControlCommand, u64)>; 8],
    current_seq: u64,
    counters: &mut StackCounters,
) -> Result<Option<(ControlCommand, u64)>, String> {
    let mut late = None;
    while let Some(r) = inlet.receive().map_err(|e| format!("command topic: {e}"))? {
        if r.value.header.seq >= current_seq {
            ring[(r.value.header.seq % 8) as usize] = Some((r.value, r.recv_ns));
        } else {
            counters.late_commands += 1;
            late = Some((r.value, r.recv_ns));
        }
    }
    Ok(late)
}

/// Hands a finished cycle to the recorder thread. Realtime never waits for it: a full ring drops the cycle
/// (counted as `telemetry_overflow`). Lockstep has no deadline and must record every cycle: it waits for room,
/// as a chain that outruns the recorder (over 30,000 cycles/s) would otherwise fill the ring.
fn hand_to_recorder(ring: &mut rtrb::Producer<Pending>, done: Pending, realtime: bool) -> bool {
    let mut item = done;
    loop {
        match ring.push(item) {
            Ok(()) => return true,
            Err(rtrb::PushError::Full(back)) if !realtime && !ring.is_abandoned() => {
                item = back;
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(_) => return false,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn drive(
    options: &StackOptions,
    stop: &StopSignal,
    config: &iceoryx2::config::Config,
    isolation: &Isolation,
    run_id: u64,
    scenario_path: &std::path::Path,
    log_dir: &std::path::Path,
    ports: &mut Ports,
) -> Result<StackRun, String> {
    let scenario = &options.scenario;
    let stack = &scenario.file.stack;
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
    if options.realtime_setup {
        if stack.lock_memory {
            common_args.push("--lock-memory".into());
        }
    }
    let pin = options.pin;
    // The supervisor's helper threads (monitor, recorder) run at normal priority on a core the loop does not use.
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
    };
    let mut store = CheckpointStore { latest: [None; 3], ready: [false; 3], restoring: [false; 3] };
    let mut slots: [Option<std::process::Child>; 3] = [None, None, None];
    let launched = launch(&plan, ports, &mut store, &mut slots, stop);
    let shared = Arc::new(Shared::new(options.injections.len()));
    if let Err(message) = launched {
        let mut children = Children { slots };
        children::stop_all(&mut children, Duration::from_millis(500));
        return Err(message);
    }
    let monitor = {
        let shared = Arc::clone(&shared);
        let injections = options.injections.clone();
        let config = config.clone();
        let plan = plan.clone();
        let children = Children { slots };
        std::thread::Builder::new()
            .name("monitor".into())
            .spawn(move || children::monitor(children, plan, shared, injections, config))
            .map_err(|e| format!("starting the monitor thread: {e}"))?
    };
    // The gate loop runs on this thread: pinned and at SCHED_FIFO where permitted.
    let mut rt_warnings = Vec::new();
    if options.realtime_setup {
        let report = apply_rt(&RtRequest {
            core: pin.then_some(stack.cpu_supervisor),
            fifo_priority: Some(stack.realtime_priority),
            lock_memory: stack.lock_memory,
        });
        rt_warnings.extend(report.denials().map(|d| format!("supervisor: {d}; running without it")));
    }
    let looped = gate_loop(options, ports, &mut store, &shared, run_id, helper_core);
    shared.shutting_down.store(true, Ordering::Release);
    let mut children = monitor.join().map_err(|_| "the monitor thread panicked".to_string())?;
    let _ = stack_rt::set_normal_scheduling();
    let exits = children::stop_all(&mut children, Duration::from_secs(2));
    let mut run = looped?;
    run.child_exits.extend(exits);
    run.rt_warnings.extend(rt_warnings);
    for kind in CHILDREN {
        let log = log_dir.join(format!("{}.log", kind.as_str()));
        if let Ok(text) = std::fs::read_to_string(&log) {
            run.rt_warnings.extend(text.lines().filter(|l| l.contains("warning")).map(str::to_owned));
        }
    }
    run.rt_warnings.sort();
    run.rt_warnings.dedup();
    run.restarts = [0, 1, 2].map(|i| shared.restarts[i].load(Ordering::Acquire));
    Ok(run)
}

/// Spawns observer and controller, waits until they are ready, then the plant (which starts the clock).
fn launch(
    plan: &LaunchPlan,
    ports: &mut Ports,
    store: &mut CheckpointStore,
    slots: &mut [Option<std::process::Child>; 3],
    stop: &StopSignal,
) -> Result<(), String> {
    let wait_ready = |ports: &mut Ports,
                      store: &mut CheckpointStore,
                      slots: &mut [Option<std::process::Child>; 3],
                      which: &[ProcessKind]| {
        let until = monotonic_ns() + 10 * 1_000 * NS_PER_MS;
        loop {
            store.drain(ports);
            if which.iter().all(|k| store.ready[child_index(*k)]) {
                return Ok(());
            }
            for kind in which {
                if let Some(child) = slots[child_index(*kind)].as_mut() {
                    if let Ok(Some(status)) = child.try_wait() {
                        return Err(format!(
                            "{} exited during start-up ({status}); see {}",
                            kind.as_str(),
                            plan.log_dir.join(format!("{}.log", kind.as_str())).display()
                        ));
                    }
                }
            }
            if stop.is_stop_requested() {
                return Err("stopped during start-up".to_string());
            }
            if monotonic_ns() > until {
                return Err(format!(
                    "{:?} not ready within 10 s",
                    which.iter().map(|k| k.as_str()).collect::<Vec<_>>()
                ));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    for kind in [ProcessKind::Observer, ProcessKind::Controller] {
        slots[child_index(kind)] = Some(plan.spawn(kind, false, &[])?);
    }
    wait_ready(ports, store, slots, &[ProcessKind::Observer, ProcessKind::Controller])?;
    // Tick 0 ahead by more than the plant's start-up and the gate loop's set-up take on this VM (with 30 ms the
    // gate was at times 8 ms late for tick 0 and the plant's watchdog held the first cycles).
    // On a half millisecond: the kernel's periodic tick (250 Hz, on whole milliseconds of CLOCK_MONOTONIC here)
    // runs on a core kept awake, and a tick that lands in the plant's pre-wake or in the chain costs it ~20 us (the
    // bench's floor thread on whole milliseconds met it every fourth wake-up). The cycle's busy part, t_k - 150 us
    // to t_k + 50 us, stays 300 us clear of it.
    let start_ns = (monotonic_ns() / NS_PER_MS + START_LEAD_MS) * NS_PER_MS + NS_PER_MS / 2;
    slots[0] = Some(plan.spawn(ProcessKind::Plant, false, &["--start-ns".to_string(), start_ns.to_string()])?);
    wait_ready(ports, store, slots, &[ProcessKind::Plant])
}

/// How far ahead of the plant's spawn its tick 0 lies.
const START_LEAD_MS: u64 = 150;

/// The record under construction for cycle k (completed when state k+1 reports what was applied).
struct Pending {
    record: CycleRecord,
    timing: CycleTiming,
}

/// Histogram ids of the stack's measures.
struct Hists {
    lateness: HistId,
    state_to_observer: HistId,
    state_to_controller: HistId,
    estimate_to_controller: HistId,
    command_to_supervisor: HistId,
    actuator_to_plant: HistId,
    end_to_end: HistId,
    compute_observer: HistId,
    compute_controller: HistId,
    compute_supervisor: HistId,
    decision_after_tick: HistId,
}

impl Hists {
    fn new(set: &LatencySet) -> Result<Self, String> {
        let id = |name: &str| set.id(name).ok_or_else(|| format!("histogram {name} missing"));
        Ok(Self {
            lateness: id(latency::PLANT_TICK_LATENESS)?,
            state_to_observer: id(latency::HOP_STATE_TO_OBSERVER)?,
            state_to_controller: id(latency::HOP_STATE_TO_CONTROLLER)?,
            estimate_to_controller: id(latency::HOP_ESTIMATE_TO_CONTROLLER)?,
            command_to_supervisor: id(latency::HOP_COMMAND_TO_SUPERVISOR)?,
            actuator_to_plant: id(latency::HOP_ACTUATOR_TO_PLANT)?,
            end_to_end: id(latency::END_TO_END)?,
            compute_observer: id(latency::COMPUTE_OBSERVER)?,
            compute_controller: id(latency::COMPUTE_CONTROLLER)?,
            compute_supervisor: id(latency::COMPUTE_SUPERVISOR)?,
            decision_after_tick: id(latency::GATE_DECISION_AFTER_TICK)?,
        })
    }
}

fn nan3() -> Vector3<f64> {
    Vector3::repeat(f64::NAN)
}

/// The per-cycle loop. Every allocation happens before it (records and timings are preallocated).
fn gate_loop(
    options: &StackOptions,
    ports: &mut Ports,
    store: &mut CheckpointStore,
    shared: &Shared,
    run_id: u64,
    helper_core: Option<usize>,
) -> Result<StackRun, String> {
    let scenario = &options.scenario;
    let realtime = options.mode == Mode::Realtime;
    let cycles = scenario.cycles as usize;
    let dt = scenario.dt;
    let gate_budget_ns = scenario.file.stack.gate_budget_us * NS_PER_US;
    let trajectory = laws::trajectory();
    let initial = laws::initial_state(scenario).map_err(|e| format!("initial state: {e}"))?;
    let mut gate = Gate::new(laws::hold_law(scenario), scenario.torque_limit, scenario.policy);
    let mut shadow = AnyObserver::new(scenario, scenario.observer.other(), &initial);
    let mut shadow_previous: Option<(u64, JointState<3>)> = None;
    // Completed cycles go to the recorder thread through a wait-free ring: no allocation, no I/O and no
    // histogram work on this thread.
    let (mut to_recorder, from_gate) = RingBuffer::<Pending>::new(RECORDER_RING);
    let recorder = {
        let hlog_path = options.out_dir.join(latency::HLOG_FILE_NAME);
        let capacity = cycles + 1;
        std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || record_cycles(from_gate, capacity, &hlog_path, helper_core))
            .map_err(|e| format!("starting the recorder thread: {e}"))?
    };
    let mut ring_overflow = 0u64;
    let mut counters = StackCounters::default();
    let mut pending: Option<Pending> = None;
    let mut fault_sent = [false; MAX_INJECTIONS];
    let mut estimates: [Option<(Estimate, u64)>; 8] = [None; 8];
    // Commands by seq: one can come before the gate reaches its cycle (the gate runs last, and after a slow
    // cycle it is one state behind the controller).
    let mut commands: [Option<(ControlCommand, u64)>; 8] = [None; 8];
    let mut expected_seq = 0u64;
    let mut last_state_ns = monotonic_ns();
    let silence_limit_ns = if realtime { 3_000 * NS_PER_MS } else { 30_000 * NS_PER_MS };
    let mut finished = false;
    let mut state_wait_deadline = 0u64;
    let mut next_reference = None;

    while !finished {
        // 1. The next plant state (the only unbounded wait; it still wakes every few ms to tend restarts).
        let received = loop {
            if let Some(r) = ports.state.receive().map_err(|e| format!("state topic: {e}"))? {
                break Some(r);
            }
            // Each cycle does this after its publish; here for as long as no state comes.
            store.drain(ports);
            tend_restarts(ports, store, shared);
            if ports.state.take_warmup() {
                // The chain's warm-up (ipc_types::WARMUP_RUN_ID): use the inlets once, answer the plant; a decision
                // on a copy of the gate brings its code back into the caches before tick 0.
                let mut warm = gate;
                let _ = trajectory.joint_reference(0.0);
                let _ = warm.decide(&initial, &Vector3::zeros(), Candidate::Arrived(Vector3::zeros()), false);
                drain_commands(&mut ports.command, &mut commands, expected_seq, &mut counters)?;
                while let Some(r) = ports.estimate.receive().map_err(|e| format!("estimate topic: {e}"))? {
                    estimates[(r.value.header.seq % 8) as usize] = Some((r.value, r.recv_ns));
                }
                let template = ActuatorCommand {
                    header: Header::warmup(),
                    torque: [0.0; 3],
                    source: ipc_types::CommandSource::HoldStartup.code(),
                };
                ports.actuator.publish_warmup(&template).map_err(|e| format!("warm-up actuator: {e}"))?;
            }
            if shared.gave_up.load(Ordering::Acquire) {
                return Err(if realtime {
                    "a child died more often than policy.max_restarts allows; the run ends with the arm held".into()
                } else {
                    "a child died in lockstep mode (no restarts there); see the logs folder".into()
                });
            }
            let now = monotonic_ns();
            if now.saturating_sub(last_state_ns) > silence_limit_ns && !shared.dead[0].load(Ordering::Acquire) {
                return Err(format!("no plant state for {} ms", silence_limit_ns / NS_PER_MS));
            }
            // A coarse deadline, moved only when less than 1 ms away: moving the timer every cycle costs time.
            if state_wait_deadline < now + NS_PER_MS {
                state_wait_deadline = now + 5 * NS_PER_MS;
            }
            match ports.waiter.wait_until(state_wait_deadline).map_err(|e| format!("wait: {e:?}"))? {
                Woken::Stop => break None,
                Woken::Event(_) | Woken::Deadline => {}
            }
        };
        let Some(received) = received else { break };
        let sample = received.value;
        last_state_ns = received.recv_ns;
        let seq = sample.header.seq;
        shared.seq.store(seq, Ordering::Release);
        if seq > expected_seq {
            counters.state_gaps += seq - expected_seq;
        }
        expected_seq = seq + 1;
        if sample.flags & state_flags::FINAL != 0 || seq >= scenario.cycles {
            if let Some(done) = pending.take() {
                let late = drain_commands(&mut ports.command, &mut commands, seq, &mut counters)?;
                let done = complete_cycle(done, &sample, late, &mut counters);
                if !hand_to_recorder(&mut to_recorder, done, realtime) {
                    ring_overflow += 1;
                }
            }
            finished = true;
            continue;
        }
        let state = child::joint_state(&sample);
        let time = laws::cycle_time(seq, dt);
        let tick_ns = sample.header.cycle_start_ns;
        // The reference of cycle k was computed after cycle k-1's publish (it depends on k alone).
        let reference = match next_reference.take() {
            Some((reference_seq, reference)) if reference_seq == seq => reference,
            _ => trajectory.joint_reference(time).map_err(|e| format!("reference at {time} s: {e}"))?,
        };

        // 2. The gate: u_k if it arrives by the deadline, is finite and within limits; hold otherwise.
        let deadline = if realtime { tick_ns + gate_budget_ns } else { u64::MAX };
        let mut command: Option<(ControlCommand, u64)>;
        // A command for cycle k-1 that came after its deadline: its stamps complete k-1's record.
        let mut late = None;
        loop {
            late = drain_commands(&mut ports.command, &mut commands, seq, &mut counters)?.or(late);
            command = commands[(seq % 8) as usize].take().filter(|(c, _)| c.header.seq == seq);
            if command.is_some() {
                break;
            }
            let woken = if realtime {
                ports.waiter.wait_until(deadline)
            } else {
                // Lockstep waits for u_k, but still notices a dead child or a stop.
                if shared.gave_up.load(Ordering::Acquire) {
                    return Err("a child died in lockstep mode (no restarts there); see the logs folder".into());
                }
                ports.waiter.wait_until(monotonic_ns() + 5 * NS_PER_MS)
            };
            match woken.map_err(|e| format!("wait: {e:?}"))? {
                Woken::Stop => {
                    finished = true;
                    break;
                }
                Woken::Deadline if realtime => break,
                Woken::Deadline | Woken::Event(_) => {}
            }
        }
        // In-band faults go out shortly before their cycle, so that a child restarted in the meantime gets them.
        for (idx, injection) in options.injections.iter().enumerate() {
            let kind = match injection.action {
                FaultAction::Nan => FaultKind::Nan,
                FaultAction::Late => FaultKind::Late,
                FaultAction::Kill | FaultAction::Stall => continue,
            };
            if fault_sent[idx] || seq + FAULT_LEAD_CYCLES < injection.at_seq {
                continue;
            }
            fault_sent[idx] = true;
            let command = FaultCommand {
                header: Header::new(run_id, idx as u64, tick_ns),
                target: injection.target.code(),
                kind: kind.code(),
                at_seq: injection.at_seq,
                late_us: injection.duration_ns / NS_PER_US,
            };
            let _ = ports.fault.publish(&command);
        }
        let controller_dead = shared.dead[2].load(Ordering::Acquire) || shared.stalled[2].load(Ordering::Acquire);
        let candidate = match &command {
            Some((c, _)) => Candidate::Arrived(Vector3::from(c.torque)),
            None => Candidate::Missing,
        };
        let position_error = state.position - reference.position;
        let decision = gate.decide(&state, &position_error, candidate, controller_dead);
        if decision.rejection.is_some() {
            counters.invalid_commands += 1;
        }
        let actuator = ActuatorCommand {
            header: Header::new(run_id, seq, tick_ns),
            torque: decision.torque.into(),
            source: child::source_to_wire(decision.source).code(),
        };
        let actuator_sent_ns =
            ports.actuator.publish(&actuator).map_err(|e| format!("publishing actuator {seq}: {e}"))?;

        // 3. Off the critical part of the cycle: cycle k-1's record, checkpoints, restarts, bookkeeping.
        if let Some(done) = pending.take() {
            let done = complete_cycle(done, &sample, late, &mut counters);
            if !hand_to_recorder(&mut to_recorder, done, realtime) {
                ring_overflow += 1;
            }
        }
        store.drain(ports);
        tend_restarts(ports, store, shared);
        next_reference = trajectory.joint_reference(laws::cycle_time(seq + 1, dt)).ok().map(|r| (seq + 1, r));
        while let Some(r) = ports.estimate.receive().map_err(|e| format!("estimate topic: {e}"))? {
            estimates[(r.value.header.seq % 8) as usize] = Some((r.value, r.recv_ns));
        }
        let estimate = estimates[(seq % 8) as usize].filter(|(e, _)| e.header.seq == seq);
        match shadow_previous {
            Some((previous_seq, before)) if previous_seq + 1 == seq => {
                let _ = shadow.update(&before, &Vector3::from(sample.applied_torque), &state, dt);
            }
            _ => {}
        }
        shadow_previous = Some((seq, state));
        let (band_high, band_low, command_bits) = command.as_ref().map_or((nan3(), nan3(), 0), |(c, _)| {
            (Vector3::from(c.upper_bound), Vector3::from(c.lower_bound), c.flags)
        });
        let mut flags = 0;
        if command_bits & command_flags::ENVELOPE_REARMED != 0 {
            flags |= FLAG_REARMED;
        }
        if command_bits & command_flags::DEGRADED != 0 {
            flags |= FLAG_DEGRADED;
            counters.degraded_cycles += 1;
        }
        let timing = CycleTiming {
            tick_ns,
            lateness_ns: sample.tick_lateness_ns,
            state_sent_ns: sample.header.sent_ns,
            supervisor_state_recv_ns: received.recv_ns,
            observer_state_recv_ns: estimate.map_or(0, |(e, _)| e.state_recv_ns),
            estimate_sent_ns: estimate.map_or(0, |(e, _)| e.header.sent_ns),
            observer_compute_ns: estimate.map_or(0, |(e, _)| e.compute_ns),
            controller_state_recv_ns: command.as_ref().map_or(0, |(c, _)| c.state_recv_ns),
            controller_estimate_recv_ns: command.as_ref().map_or(0, |(c, _)| c.estimate_recv_ns),
            command_sent_ns: command.as_ref().map_or(0, |(c, _)| c.header.sent_ns),
            controller_compute_ns: command.as_ref().map_or(0, |(c, _)| c.compute_ns),
            supervisor_command_recv_ns: command.as_ref().map_or(0, |(_, r)| *r),
            actuator_sent_ns,
            plant_command_recv_ns: 0,
            gate_source: Some(decision.source),
            command_flags: command_bits,
            estimate_flags: estimate.map_or(0, |(e, _)| e.flags),
        };
        let record = CycleRecord {
            seq,
            time,
            state,
            reference,
            band_high,
            band_low,
            uncertainty: nan3(),
            estimate: estimate.map_or(nan3(), |(e, _)| Vector3::from(e.delta_hat)),
            shadow_estimate: shadow.estimate(),
            torque: decision.torque,
            source: decision.source,
            surface: nan3(),
            flags,
        };
        pending = Some(Pending { record, timing });
    }
    if let Some(done) = pending.take() {
        if !hand_to_recorder(&mut to_recorder, done, realtime) {
            ring_overflow += 1;
        }
    }
    drop(to_recorder);
    let recorded = recorder.join().map_err(|_| "the recorder thread panicked".to_string())??;
    let (records, timings, latency) = (recorded.records, recorded.timings, recorded.latency);
    let c = recorded.counters;
    counters.hold_cycles = c.hold_cycles;
    counters.hold_deadline = c.hold_deadline;
    counters.hold_invalid = c.hold_invalid;
    counters.hold_latched = c.hold_latched;
    counters.hold_plant_watchdog = c.hold_plant_watchdog;
    counters.repeat_last = c.repeat_last;
    counters.telemetry_overflow = ring_overflow;
    // Cycles never received, never completed, or lost on the way to the recorder.
    counters.lost_cycles = scenario.cycles.saturating_sub(records.len() as u64);
    let counts = [ports.state.gate().counts(), ports.estimate.gate().counts(), ports.command.gate().counts()];
    counters.dropped_other_run = counts.iter().map(|c| c.other_run).sum();
    counters.dropped_stale = counts.iter().map(|c| c.stale).sum();
    counters.dropped_duplicate = counts.iter().map(|c| c.duplicate).sum();
    let faults = fault_episodes(&options.injections, &records, &timings, shared, dt);
    let applied: Vec<CommandSource> = records.iter().map(|r| r.source).collect();
    let injected: Vec<_> = faults.iter().map(|f| f.cycles.clone()).collect();
    let misses = misses::classify(&timings, &applied, &injected, &CycleWindows::of(scenario));
    let by_cause = MissCounts::of(&misses);
    counters.deadline_misses = misses.len() as u64;
    counters.deadline_misses_plant_wakeup = by_cause.plant_wakeup;
    counters.deadline_misses_injected = by_cause.injected;
    counters.deadline_misses_vcpu_away = by_cause.vcpu_away;
    counters.deadline_misses_stack = by_cause.stack;
    Ok(StackRun {
        records,
        timings,
        latency,
        counters,
        faults,
        misses,
        restarts: [0; 3],
        rt_warnings: Vec::new(),
        kept_cores: Vec::new(),
        child_exits: Vec::new(),
        wall_time_s: 0.0,
        prefix: String::new(),
    })
}

/// How many cycles ahead of its cycle an in-band fault is sent.
const FAULT_LEAD_CYCLES: u64 = 20;
/// The most injections one run takes.
pub const MAX_INJECTIONS: usize = 256;

/// Completed cycles the ring between the gate loop and the recorder holds (several seconds at 1 kHz).
const RECORDER_RING: usize = 8192;

/// What the recorder thread built.
struct Recorded {
    records: Vec<CycleRecord>,
    timings: Vec<CycleTiming>,
    latency: LatencySet,
    counters: StackCounters,
}

/// The recorder thread: takes completed cycles off the ring, keeps the record, feeds the histograms and writes
/// the interval log once a second of plant time. Runs at normal priority.
fn record_cycles(
    mut from_gate: Consumer<Pending>,
    capacity: usize,
    hlog_path: &std::path::Path,
    helper_core: Option<usize>,
) -> Result<Recorded, String> {
    // Move to the helper core first, while still at the gate thread's SCHED_FIFO priority: demoted to normal
    // priority on the gate's core, this thread would not run again while the real-time chain keeps that core
    // busy (lockstep does, for the whole run), and the ring would overflow.
    if let Some(core) = helper_core {
        let _ = stack_rt::pin_current_thread(core);
    }
    let _ = stack_rt::set_normal_scheduling();
    let mut hlog = std::fs::File::create(hlog_path).map_err(|e| format!("creating {}: {e}", hlog_path.display()))?;
    let mut latency = LatencySet::new(latency::STACK_HISTOGRAMS, monotonic_ns(), SystemTime::now())
        .map_err(|e| format!("histograms: {e}"))?;
    let hists = Hists::new(&latency)?;
    let mut records = Vec::with_capacity(capacity);
    let mut timings = Vec::with_capacity(capacity);
    let mut counters = StackCounters::default();
    let mut interval_start_ns = 0u64;
    loop {
        match from_gate.pop() {
            Ok(mut done) => {
                let tick_ns = done.timing.tick_ns;
                if interval_start_ns == 0 {
                    interval_start_ns = tick_ns;
                }
                if tick_ns.saturating_sub(interval_start_ns) >= 1_000 * NS_PER_MS {
                    interval_start_ns = tick_ns;
                    if latency.tick_interval(tick_ns).is_ok() {
                        let _ = latency.drain_log(&mut hlog);
                    }
                }
                finish_cycle(&mut done, &mut counters, &mut latency, &hists);
                records.push(done.record);
                timings.push(done.timing);
            }
            Err(_) if from_gate.is_abandoned() => break,
            Err(_) => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    let _ = latency.tick_interval(monotonic_ns());
    latency.drain_log(&mut hlog).map_err(|e| format!("writing {}: {e}", hlog_path.display()))?;
    Ok(Recorded { records, timings, latency, counters })
}

/// Hands a restarting child its checkpoint, and marks it alive again once its new instance is ready.
fn tend_restarts(ports: &mut Ports, store: &mut CheckpointStore, shared: &Shared) {
    for child_idx in 0..3 {
        if !shared.restore_pending[child_idx].load(Ordering::Acquire) {
            store.restoring[child_idx] = false;
            continue;
        }
        if !store.restoring[child_idx] {
            // First sight of this restart: the old instance's ready flag no longer counts, and the new instance's
            // samples start again from its ready announcement (seq 0), so the checkpoint gate starts afresh.
            store.restoring[child_idx] = true;
            store.ready[child_idx] = false;
            let run_id = ports.checkpoints[child_idx].gate().run_id();
            *ports.checkpoints[child_idx].gate_mut() = SeqGate::new(run_id);
        }
        if let Some(checkpoint) = store.latest[child_idx] {
            let _ = ports.restores[child_idx].publish(&checkpoint);
        }
        let _ = ports.restores[child_idx].update_connections();
        let respawned =
            shared.respawn_ns[child_idx].load(Ordering::Acquire) > shared.death_ns[child_idx].load(Ordering::Acquire);
        if respawned && store.ready[child_idx] {
            shared.restore_pending[child_idx].store(false, Ordering::Release);
            shared.dead[child_idx].store(false, Ordering::Release);
            store.restoring[child_idx] = false;
        }
    }
}

/// Counts the cycle's holds and feeds its latencies to the histograms (misses are classified after the run).
fn finish_cycle(done: &mut Pending, counters: &mut StackCounters, latency: &mut LatencySet, h: &Hists) {
    let t = &done.timing;
    let source = done.record.source;
    if source.is_hold() {
        counters.hold_cycles += 1;
    }
    match source {
        CommandSource::HoldDeadline => counters.hold_deadline += 1,
        CommandSource::HoldInvalid => counters.hold_invalid += 1,
        CommandSource::HoldLatched => counters.hold_latched += 1,
        CommandSource::PlantWatchdog => counters.hold_plant_watchdog += 1,
        CommandSource::RepeatLast => counters.repeat_last += 1,
        CommandSource::Controller => {}
    }
    let mut hop = |id: HistId, from: u64, to: u64| {
        if from != 0 && to != 0 {
            latency.record_elapsed(id, from, to);
        }
    };
    hop(h.state_to_observer, t.state_sent_ns, t.observer_state_recv_ns);
    hop(h.state_to_controller, t.state_sent_ns, t.controller_state_recv_ns);
    hop(h.estimate_to_controller, t.estimate_sent_ns, t.controller_estimate_recv_ns);
    hop(h.command_to_supervisor, t.command_sent_ns, t.supervisor_command_recv_ns);
    hop(h.actuator_to_plant, t.actuator_sent_ns, t.plant_command_recv_ns);
    hop(h.end_to_end, t.state_sent_ns, t.plant_command_recv_ns);
    hop(h.compute_supervisor, t.supervisor_command_recv_ns.max(t.supervisor_state_recv_ns), t.actuator_sent_ns);
    hop(h.decision_after_tick, t.tick_ns, t.actuator_sent_ns);
    latency.record(h.lateness, t.lateness_ns);
    if t.observer_compute_ns != 0 {
        latency.record(h.compute_observer, t.observer_compute_ns);
    }
    if t.controller_compute_ns != 0 {
        latency.record(h.compute_controller, t.controller_compute_ns);
    }
}

/// Measures each injected fault from the record: detection, hold, restart, resume and the largest error.
///
/// A cycle is affected by a fault on the controller or the plant when it was held; by a fault on the observer when
/// the controller ran degraded (the design keeps control going on the last estimate) or it was held.
fn fault_episodes(
    injections: &[Injection],
    records: &[CycleRecord],
    timings: &[CycleTiming],
    shared: &Shared,
    dt: f64,
) -> Vec<FaultEpisode> {
    injections
        .iter()
        .enumerate()
        .map(|(idx, injection)| {
            let start = records.iter().position(|r| r.seq >= injection.at_seq).unwrap_or(records.len());
            let next_at = injections.iter().skip(idx + 1).map(|i| i.at_seq).min().unwrap_or(u64::MAX);
            let stop = records.iter().position(|r| r.seq >= next_at).unwrap_or(records.len());
            let injected_ns = match injection.action {
                FaultAction::Kill | FaultAction::Stall => shared.injected_ns[idx].load(Ordering::Acquire),
                FaultAction::Nan | FaultAction::Late => timings.get(start).map_or(0, |t| t.tick_ns),
            };
            // An in-band fault shows in its own cycle or not at all.
            let stop = match injection.action {
                FaultAction::Nan | FaultAction::Late => stop.min(start + 2),
                FaultAction::Kill | FaultAction::Stall => stop,
            };
            let since = |ns: u64| (ns > injected_ns && injected_ns != 0).then(|| (ns - injected_ns) as f64);
            let affected = |i: usize| {
                let r = &records[i];
                r.source.is_fallback() || (injection.target == ProcessKind::Observer && r.flags & FLAG_DEGRADED != 0)
            };
            let healthy =
                |i: usize| records[i].source == CommandSource::Controller && records[i].flags & FLAG_DEGRADED == 0;
            // Cycles that began before the injection cannot show its effect (a stall may hit mid-cycle).
            let first = (start..stop).find(|&i| affected(i) && timings[i].tick_ns + 1_000_000 >= injected_ns);
            let first_hold =
                (start..stop).find(|&i| records[i].source.is_hold() && timings[i].tick_ns + 1_000_000 >= injected_ns);
            let respawn_ns = shared.injection_respawn_ns[idx].load(Ordering::Acquire);
            let resume = match (injection.action, injection.target) {
                // A resumed plant: the first cycle it ticks after its restart with the controller in charge.
                (FaultAction::Kill, ProcessKind::Plant) => {
                    (start..stop).find(|&i| timings[i].tick_ns > respawn_ns && respawn_ns > injected_ns && healthy(i))
                }
                _ => first.and_then(|f| (f..stop).find(|&i| healthy(i))),
            };
            // Detected when the gate first decided differently because of the fault (hold, or degraded control).
            let detect_ns = first.map(|i| timings[i].actuator_sent_ns);
            let end = resume.unwrap_or(stop);
            // The plant being dead, nothing is gated: the arm (simulated) stands still until the plant is back.
            let first_hold = first_hold.filter(|&i| i <= end && injection.target != ProcessKind::Plant);
            let max_error =
                records[start.min(end)..end].iter().map(|r| r.position_error().amax()).fold(0.0f64, f64::max);
            FaultEpisode {
                kind: injection.action.name().into(),
                target: injection.target.as_str().into(),
                at_s: injection.at_seq as f64 * dt,
                detect_us: detect_ns.and_then(since).map(|v| v / 1e3),
                // The hold reached the plant (or, if the gate's command did not, the plant held on its own).
                hold_us: first_hold
                    .and_then(|i| {
                        let t = &timings[i];
                        since(if t.plant_command_recv_ns != 0 { t.plant_command_recv_ns } else { t.actuator_sent_ns })
                    })
                    .map(|v| v / 1e3),
                restart_ms: (injection.action == FaultAction::Kill)
                    .then(|| since(respawn_ns))
                    .flatten()
                    .map(|v| v / 1e6),
                resume_ms: resume.and_then(|i| since(timings[i].actuator_sent_ns)).map(|v| v / 1e6),
                hold_cycles: (start..end).filter(|&i| records[i].source.is_hold()).count() as u64,
                max_error_rad: max_error,
                cycles: start.min(end)..end,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn command(run_id: u64, seq: u64) -> ControlCommand {
        ControlCommand {
            header: Header::new(run_id, seq, seq * NS_PER_MS),
            torque: [0.0; 3],
            flags: 0,
            estimate_seq: seq,
            state_recv_ns: seq * NS_PER_MS + 10_000,
            estimate_recv_ns: seq * NS_PER_MS + 20_000,
            compute_ns: 5_000,
            upper_bound: [0.0; 3],
            lower_bound: [0.0; 3],
        }
    }

    /// A command that comes before the gate reaches its cycle waits for it; one for a closed cycle is late,
    /// counted, and handed back for its record. (Dropping the early one made every slow cycle two misses.)
    #[test]
    fn commands_ahead_of_the_gate_are_kept_and_late_ones_counted() {
        let isolation = Isolation::unique("gt").expect("isolation");
        let root = std::path::PathBuf::from(format!("/tmp/iox2-{}", isolation.run_tag()));
        let isolation = isolation.with_root_path(&root).expect("root");
        let config = isolation.config();
        let names = isolation.service_names();
        let run_id = 7;
        {
            let node = create_node(&config, "gate-test").expect("node");
            let outlet = Outlet::<ControlCommand>::create(&node, &names.command()).expect("outlet");
            let mut inlet =
                Inlet::<ControlCommand>::create(&node, &names.command(), SeqGate::new(run_id)).expect("inlet");
            let mut ring: [Option<(ControlCommand, u64)>; 8] = [None; 8];
            let mut counters = StackCounters::default();
            for seq in [3, 4, 5, 6] {
                outlet.publish(&command(run_id, seq)).expect("publish");
            }
            // The gate is at cycle 5: 3 and 4 are late (4 comes back), 5 and 6 wait in the ring.
            let late = drain_commands(&mut inlet, &mut ring, 5, &mut counters).expect("drain");
            assert_eq!(late.map(|(c, _)| c.header.seq), Some(4));
            assert_eq!(counters.late_commands, 2);
            assert_eq!(ring[5].map(|(c, _)| c.header.seq), Some(5));
            assert_eq!(ring[6].map(|(c, _)| c.header.seq), Some(6));
            assert!(drain_commands(&mut inlet, &mut ring, 6, &mut counters).expect("drain").is_none());
            assert_eq!(counters.late_commands, 2);
        }
        let _ = stack_rt::cleanup_dead_nodes(&config);
        stack_rt::remove_run_residue(&config).expect("no residue");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn counters_of_two_runs_add_up() {
        let one =
            StackCounters { deadline_misses: 3, deadline_misses_vcpu_away: 1, late_commands: 2, ..Default::default() };
        let mut sum = StackCounters { deadline_misses: 4, telemetry_overflow: 5, ..Default::default() };
        sum.add(&one);
        assert_eq!(
            (sum.deadline_misses, sum.deadline_misses_vcpu_away, sum.late_commands, sum.telemetry_overflow),
            (7, 1, 2, 5)
        );
    }
}
