//! Launching, watching and restarting the child processes, and acting out kill and stall injections.
//!
//! The monitor runs on its own thread at normal priority: it reaps children (waitpid, never in the gate loop),
//! restarts a dead child with a backoff and a cap per time window after cleaning iceoryx2's dead nodes, and
//! sends SIGKILL / SIGSTOP / SIGCONT for the injections when the gate loop's cycle counter reaches them.
//! It shares only atomics with the gate loop.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ipc_types::ProcessKind;
use stack_rt::{cleanup_dead_nodes, monotonic_ns, NS_PER_MS};

use super::inject::{FaultAction, Injection};

/// The three children, indexed 0..3 in this order everywhere.
pub const CHILDREN: [ProcessKind; 3] = [ProcessKind::Plant, ProcessKind::Observer, ProcessKind::Controller];

/// The plant's, the observer's and the controller's index in the per-child arrays.
pub const PLANT_IDX: usize = child_index(ProcessKind::Plant);
pub const OBSERVER_IDX: usize = child_index(ProcessKind::Observer);
pub const CONTROLLER_IDX: usize = child_index(ProcessKind::Controller);

/// Where `kind` is in [`CHILDREN`] and in every per-child array (the supervisor has no slot: 0).
pub const fn child_index(kind: ProcessKind) -> usize {
    match kind {
        ProcessKind::Plant => 0,
        ProcessKind::Observer => 1,
        ProcessKind::Controller => 2,
        ProcessKind::Supervisor => 0,
    }
}

fn binary_name(kind: ProcessKind) -> &'static str {
    match kind {
        ProcessKind::Plant => "plant-proc",
        ProcessKind::Observer => "observer-proc",
        ProcessKind::Controller => "controller-proc",
        ProcessKind::Supervisor => "supervisor",
    }
}

/// Why a child could not be spawned.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    #[error("{binary} not found in {} (build the workspace first: cargo build --release --workspace)", dir.display())]
    NotFound { binary: &'static str, dir: PathBuf },
    #[error("opening the log of {kind}: {source}")]
    OpenLog {
        kind: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("spawning {}: {source}", path.display())]
    Spawn {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Why the folder of the children's binaries could not be found.
#[derive(Debug, thiserror::Error)]
pub enum BinDirError {
    #[error("locating the supervisor's executable: {0}")]
    CurrentExe(#[source] std::io::Error),
    #[error("the supervisor's executable has no folder")]
    NoParent,
}

/// An instance that dies sooner than this after its start counts towards the crash-loop backoff.
const CRASH_LOOP_UPTIME: Duration = Duration::from_millis(250);

/// Why the monitor left a child dead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeftDeadWhy {
    /// It died `policy.max_restarts` times within `policy.restart_window_s`.
    RestartCap = 1,
    /// Restarts are off (`--no-restart`).
    RestartsOff = 2,
    /// Its restart could not be spawned.
    SpawnFailed = 3,
    /// An external process that did not come back within `--external-timeout`.
    ExternalGone = 4,
}

impl LeftDeadWhy {
    pub fn from_code(code: u32) -> Option<Self> {
        [Self::RestartCap, Self::RestartsOff, Self::SpawnFailed, Self::ExternalGone]
            .into_iter()
            .find(|w| *w as u32 == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::RestartCap => "restart cap",
            Self::RestartsOff => "restarts off",
            Self::SpawnFailed => "restart failed",
            Self::ExternalGone => "external gone",
        }
    }
}

impl Shared {
    /// Why `child_idx` was left dead at or after cycle `since`, if it was.
    pub fn left_dead_since(&self, child_idx: usize, since: u64) -> Option<LeftDeadWhy> {
        let seq = self.left_dead_seq[child_idx].load(Ordering::Acquire).checked_sub(1)?;
        (seq >= since).then(|| LeftDeadWhy::from_code(self.left_dead_why[child_idx].load(Ordering::Acquire))).flatten()
    }
}

/// What the monitor and the gate loop share.
#[derive(Debug, Default)]
pub struct Shared {
    /// The gate loop's current seq.
    pub seq: AtomicU64,
    /// The child is known dead (from waitpid) and not yet restarted and ready again.
    pub dead: [AtomicBool; 3],
    /// The child is stopped by a stall injection.
    pub stalled: [AtomicBool; 3],
    /// When the child was last seen to die (CLOCK_MONOTONIC ns).
    pub death_ns: [AtomicU64; 3],
    /// When each injection was acted out (ns), by injection index; 0 until then.
    pub injected_ns: Vec<AtomicU64>,
    /// For kills: when the child that injection killed was spawned again (ns), by injection index.
    pub injection_respawn_ns: Vec<AtomicU64>,
    /// When the last restarted instance was spawned (ns).
    pub respawn_ns: [AtomicU64; 3],
    /// Restarts so far.
    pub restarts: [AtomicU32; 3],
    /// The pid of the running instance; 0 while none runs (not yet spawned, dead, or exited at the end).
    pub pid: [AtomicU32; 3],
    /// When the running instance was spawned (ns).
    pub spawned_ns: [AtomicU64; 3],
    /// A restart is pending: the gate loop hands the child its checkpoint.
    pub restore_pending: [AtomicBool; 3],
    /// The monitor gave up restarting (cap reached or lockstep): the run must end.
    pub gave_up: AtomicBool,
    /// The run is ending: exits are expected.
    pub shutting_down: AtomicBool,
    /// The gate loop has taken the plant's final state.
    pub final_seen: AtomicBool,
    /// Deaths of each external role's process, and the instances adopted after one.
    pub external_deaths: [AtomicU64; 3],
    pub external_comebacks: [AtomicU64; 3],
    /// The pid of an external process found gone and not yet told on stderr (0: none).
    pub untold_external_death: [AtomicU32; 3],
    /// Completed cycles the gate loop could not hand to the recorder (its ring was full).
    pub telemetry_overflow: AtomicU64,
    /// Decision facts the gate loop could not hand to the recorder (its ring of arrivals was full).
    pub arrivals_dropped: AtomicU64,
    /// Nonzero once more than `stack.rate_slip_percent` of the plant's ticks were not kept in each of
    /// `stack.rate_slip_seconds` seconds in a row: the machine does not hold the run's rate, and the gate loop ends the
    /// run. It holds the slipped share of the last of those seconds in parts per million.
    pub rate_not_held_ppm: AtomicU64,
    /// The seq at which the recorder found the rate not held.
    pub rate_not_held_seq: AtomicU64,
    /// A child left dead: 1 + the seq at its last death (0: never), and why ([`LeftDeadWhy`] as a code).
    pub left_dead_seq: [AtomicU64; 3],
    pub left_dead_why: [AtomicU32; 3],
}

impl Shared {
    pub fn new(n_injections: usize) -> Self {
        let zeros = || (0..n_injections).map(|_| AtomicU64::new(0)).collect();
        Self { injected_ns: zeros(), injection_respawn_ns: zeros(), ..Self::default() }
    }

    /// Child `child_idx` was spawned as process `pid` (at its first launch or a restart).
    /// Gives up on a dead child: it stays dead (the arm held, or the controller degraded) for the rest of the run.
    pub fn leave_dead(&self, child_idx: usize, why: LeftDeadWhy) {
        self.left_dead_seq[child_idx].store(self.seq.load(Ordering::Acquire) + 1, Ordering::Release);
        self.left_dead_why[child_idx].store(why as u32, Ordering::Release);
        self.gave_up.store(true, Ordering::Release);
    }

    pub fn note_spawn(&self, child_idx: usize, pid: u32) {
        self.spawned_ns[child_idx].store(monotonic_ns(), Ordering::Release);
        self.pid[child_idx].store(pid, Ordering::Release);
    }

    /// Child `child_idx` has no running instance any more (it died or exited).
    pub fn note_exit(&self, child_idx: usize) {
        self.pid[child_idx].store(0, Ordering::Release);
    }
}

/// How children are launched.
#[derive(Debug, Clone)]
pub struct LaunchPlan {
    pub bin_dir: PathBuf,
    pub log_dir: PathBuf,
    /// Arguments every child gets (run tag, root, run id, scenario, mode, rt requests but the core).
    pub common_args: Vec<String>,
    /// The core of each child, if pinned.
    pub cores: [Option<usize>; 3],
    /// The SCHED_FIFO priority of each child, if requested.
    pub priorities: [Option<i32>; 3],
    /// Restart policy.
    pub restart: bool,
    pub backoff_ms: u64,
    pub max_restarts: u32,
    pub window: Duration,
    /// The roles whose process is started by hand: never spawned, watched by pid (`--external`).
    pub external: [bool; 3],
    /// How long an external process is waited for (`--external-timeout`); an external plant gone longer ends the
    /// run.
    pub external_timeout: Duration,
    /// Where the plant's tick 0 goes against the kernel's tick.
    pub grid: stack_rt::GridPlacement,
}

impl LaunchPlan {
    /// Spawns `kind`; `resume` hands it its checkpoint; `extra` are process-specific arguments.
    pub fn spawn(&self, kind: ProcessKind, resume: bool, extra: &[String]) -> Result<Child, SpawnError> {
        let path = self.bin_dir.join(binary_name(kind));
        if !path.exists() {
            return Err(SpawnError::NotFound { binary: binary_name(kind), dir: self.bin_dir.clone() });
        }
        let log = OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.log_dir.join(format!("{}.log", kind.as_str())))
            .map_err(|source| SpawnError::OpenLog { kind: kind.as_str(), source })?;
        let mut command = Command::new(&path);
        command.args(&self.common_args).args(extra).arg("--parent-pid").arg(std::process::id().to_string());
        if let Some(core) = self.cores[child_index(kind)] {
            command.arg("--core").arg(core.to_string());
        }
        if let Some(priority) = self.priorities[child_index(kind)] {
            command.arg("--fifo-priority").arg(priority.to_string());
        }
        if resume {
            command.arg("--resume");
        }
        command.stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::from(log));
        // A child spawned from a pinned helper thread would inherit its one-core mask and could not pin itself
        // where the scenario says: give it every core back before exec.
        // SAFETY: only sched_setaffinity, which is async-signal-safe, runs between fork and exec.
        unsafe {
            use std::os::unix::process::CommandExt;
            command.pre_exec(|| {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for cpu in 0..libc::CPU_SETSIZE as usize {
                    libc::CPU_SET(cpu, &mut set);
                }
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
                Ok(())
            });
        }
        command.spawn().map_err(|source| SpawnError::Spawn { path, source })
    }
}

/// An external process sees the final state when the gate does and exits on it, and the monitor may find it gone
/// before the gate has marked the state seen: a death this close before it, with no instance since, was the
/// process's end, not a death.
pub const EXTERNAL_END_GRACE_NS: u64 = 100 * NS_PER_MS;

/// An external process is not the supervisor's child: its death is seen by its pid being gone. It is held like a
/// child's and not restarted; the role is vacant until a new instance announces itself. Without a plant there is
/// no cycle: an external plant that stays away longer than `--external-timeout` ends the run.
fn watch_external(child_idx: usize, plan: &LaunchPlan, shared: &Shared) {
    let pid = shared.pid[child_idx].load(Ordering::Acquire);
    let ending = shared.shutting_down.load(Ordering::Acquire) || shared.final_seen.load(Ordering::Acquire);
    if ending {
        return;
    }
    tell_external_death(child_idx, pid, shared);
    if pid == 0 {
        let vacant_ns = monotonic_ns().saturating_sub(shared.death_ns[child_idx].load(Ordering::Acquire));
        let gone = shared.dead[child_idx].load(Ordering::Acquire) && shared.left_dead_since(child_idx, 0).is_none();
        if child_idx == PLANT_IDX && gone && vacant_ns > plan.external_timeout.as_nanos() as u64 {
            eprintln!(
                "external plant: no new instance within {:.1} s (--external-timeout); the run ends",
                plan.external_timeout.as_secs_f64()
            );
            shared.leave_dead(child_idx, LeftDeadWhy::ExternalGone);
        }
        return;
    }
    if super::ports::process_exists(pid) {
        return;
    }
    shared.note_exit(child_idx);
    shared.death_ns[child_idx].store(monotonic_ns(), Ordering::Release);
    shared.dead[child_idx].store(true, Ordering::Release);
    shared.restore_pending[child_idx].store(true, Ordering::Release);
    shared.external_deaths[child_idx].fetch_add(1, Ordering::AcqRel);
    shared.untold_external_death[child_idx].store(pid, Ordering::Release);
}

/// Tells on stderr of the external process of `child_idx` found gone, once that cannot be its end at the final
/// state: [`EXTERNAL_END_GRACE_NS`] after, or as soon as a new instance (`pid_now`) came.
fn tell_external_death(child_idx: usize, pid_now: u32, shared: &Shared) {
    let gone = shared.untold_external_death[child_idx].load(Ordering::Acquire);
    if gone == 0 {
        return;
    }
    let since_ns = monotonic_ns().saturating_sub(shared.death_ns[child_idx].load(Ordering::Acquire));
    if pid_now == 0 && since_ns < EXTERNAL_END_GRACE_NS {
        return;
    }
    shared.untold_external_death[child_idx].store(0, Ordering::Release);
    let kind = CHILDREN[child_idx].as_str();
    eprintln!(
        "external {kind}: pid {gone} is gone; the cycles are held until a new instance, started with the same \
         arguments{}, announces itself",
        if child_idx == PLANT_IDX { " and --resume (it takes its state back from restore/plant)" } else { "" }
    );
}

/// The children the monitor owns.
pub struct Children {
    pub slots: [Option<Child>; 3],
}

impl Children {
    /// The pid of role `child_idx`'s running instance: the supervisor's child, or the external process adopted.
    fn pid_of(&self, child_idx: usize, plan: &LaunchPlan, shared: &Shared) -> Option<u32> {
        if plan.external[child_idx] {
            Some(shared.pid[child_idx].load(Ordering::Acquire)).filter(|pid| *pid != 0)
        } else {
            self.slots[child_idx].as_ref().map(Child::id)
        }
    }
}

fn signal(child: &Child, signal: i32) {
    signal_pid(child.id(), signal);
}

fn signal_pid(pid: u32, signal: i32) {
    // SAFETY: kill with the pid of a child or of the external process adopted, and a valid signal number.
    unsafe {
        libc::kill(pid as libc::pid_t, signal);
    }
}

/// The monitor thread's loop. Returns the children when the run ends, so the caller can stop and reap them.
pub fn monitor(
    mut children: Children,
    plan: LaunchPlan,
    shared: Arc<Shared>,
    injections: Vec<Injection>,
    config: iceoryx2::config::Config,
    helper_core: Option<usize>,
) -> Children {
    // On the helper core, at normal priority, like the other helper threads: on the chain's core its system calls
    // would hold up the chain's wake-ups on a kernel without preemption. Children spawned from here get every
    // core back before exec (`LaunchPlan::spawn`), so they can still pin themselves.
    if let Some(core) = helper_core {
        let _ = stack_rt::pin_current_thread(core);
    }
    let _ = stack_rt::set_normal_scheduling();
    let mut done = vec![false; injections.len()];
    let mut resume_at: [Option<(u64, ProcessKind)>; 3] = [None; 3];
    let mut restart_log: [Vec<Instant>; 3] = Default::default();
    // Crash-loop backoff: it doubles for each instance that died within CRASH_LOOP_UPTIME of its start.
    let mut spawned_at: [Instant; 3] = [Instant::now(); 3];
    let mut quick_deaths = [0u32; 3];
    let mut last_kill: [Option<usize>; 3] = [None; 3];
    let mut continue_at: Vec<(u64, usize)> = Vec::new();
    while !shared.shutting_down.load(Ordering::Acquire) {
        let seq = shared.seq.load(Ordering::Acquire);
        let now = monotonic_ns();
        for (idx, injection) in injections.iter().enumerate() {
            if done[idx] || seq < injection.at_seq {
                continue;
            }
            let child_idx = child_index(injection.target);
            match injection.action {
                FaultAction::Kill => {
                    // A child that is down (or not yet ready again) is killed once it is back.
                    if shared.dead[child_idx].load(Ordering::Acquire) {
                        continue;
                    }
                    if let Some(pid) = children.pid_of(child_idx, &plan, &shared) {
                        shared.injected_ns[idx].store(monotonic_ns(), Ordering::Release);
                        signal_pid(pid, libc::SIGKILL);
                        last_kill[child_idx] = Some(idx);
                        done[idx] = true;
                    }
                }
                FaultAction::Stall => {
                    if let Some(pid) = children.pid_of(child_idx, &plan, &shared) {
                        shared.injected_ns[idx].store(monotonic_ns(), Ordering::Release);
                        shared.stalled[child_idx].store(true, Ordering::Release);
                        signal_pid(pid, libc::SIGSTOP);
                        continue_at.push((monotonic_ns() + injection.duration_ns, child_idx));
                    }
                    done[idx] = true;
                }
                // Nan and Late travel in-band on the fault topic.
                FaultAction::Nan | FaultAction::Late => done[idx] = true,
            }
        }
        continue_at.retain(|&(at, child_idx)| {
            if now < at {
                return true;
            }
            if let Some(pid) = children.pid_of(child_idx, &plan, &shared) {
                signal_pid(pid, libc::SIGCONT);
            }
            shared.stalled[child_idx].store(false, Ordering::Release);
            false
        });
        for (child_idx, kind) in CHILDREN.iter().enumerate() {
            if plan.external[child_idx] {
                watch_external(child_idx, &plan, &shared);
                continue;
            }
            let (exited, clean) = match children.slots[child_idx].as_mut().map(Child::try_wait) {
                Some(Ok(Some(status))) => (true, status.success()),
                Some(Err(_)) => (true, false),
                _ => (false, false),
            };
            if exited && clean {
                // A child that ends cleanly has seen the plant's final state: the run is ending.
                children.slots[child_idx] = None;
                shared.note_exit(child_idx);
                continue;
            }
            if exited && !shared.shutting_down.load(Ordering::Acquire) {
                children.slots[child_idx] = None;
                shared.note_exit(child_idx);
                shared.death_ns[child_idx].store(monotonic_ns(), Ordering::Release);
                shared.dead[child_idx].store(true, Ordering::Release);
                let window_start = Instant::now().checked_sub(plan.window);
                restart_log[child_idx].retain(|t| window_start.is_none_or(|w| *t >= w));
                if !plan.restart || restart_log[child_idx].len() as u32 >= plan.max_restarts {
                    let why = if plan.restart { LeftDeadWhy::RestartCap } else { LeftDeadWhy::RestartsOff };
                    shared.leave_dead(child_idx, why);
                    continue;
                }
                if spawned_at[child_idx].elapsed() < CRASH_LOOP_UPTIME {
                    quick_deaths[child_idx] += 1;
                } else {
                    quick_deaths[child_idx] = 0;
                }
                let backoff = plan.backoff_ms << quick_deaths[child_idx].min(6);
                resume_at[child_idx] = Some((monotonic_ns() + backoff * NS_PER_MS, *kind));
                shared.restore_pending[child_idx].store(true, Ordering::Release);
            }
        }
        for child_idx in 0..3 {
            let Some((at, kind)) = resume_at[child_idx] else { continue };
            if monotonic_ns() < at {
                continue;
            }
            // The dead node's ports must go before a new one with the same limits can be created.
            let _ = cleanup_dead_nodes(&config);
            match plan.spawn(kind, true, &[]) {
                Ok(child) => {
                    shared.note_spawn(child_idx, child.id());
                    children.slots[child_idx] = Some(child);
                    spawned_at[child_idx] = Instant::now();
                    let now = monotonic_ns();
                    if let Some(idx) = last_kill[child_idx].take() {
                        shared.injection_respawn_ns[idx].store(now, Ordering::Release);
                    }
                    shared.respawn_ns[child_idx].store(now, Ordering::Release);
                    shared.restarts[child_idx].fetch_add(1, Ordering::AcqRel);
                    restart_log[child_idx].push(Instant::now());
                }
                Err(_) => shared.leave_dead(child_idx, LeftDeadWhy::SpawnFailed),
            }
            resume_at[child_idx] = None;
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    for &(_, child_idx) in &continue_at {
        if let Some(child) = &children.slots[child_idx] {
            signal(child, libc::SIGCONT);
        }
    }
    children
}

/// Stops every child: SIGINT (SIGTERM means "the supervisor died" to a child), up to `grace` to exit, then
/// SIGKILL; reaps all. Returns their exit descriptions.
pub fn stop_all(children: &mut Children, grace: Duration) -> Vec<String> {
    for child in children.slots.iter().flatten() {
        signal(child, libc::SIGCONT);
        signal(child, libc::SIGINT);
    }
    let until = Instant::now() + grace;
    let mut out = Vec::new();
    for (child_idx, slot) in children.slots.iter_mut().enumerate() {
        let Some(child) = slot.as_mut() else { continue };
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break Some(status),
                Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(2)),
                _ => break None,
            }
        };
        let status = match status {
            Some(status) => status,
            None => {
                let _ = child.kill();
                match child.wait() {
                    Ok(status) => status,
                    Err(e) => {
                        out.push(format!("{}: could not be reaped: {e}", CHILDREN[child_idx].as_str()));
                        continue;
                    }
                }
            }
        };
        if !status.success() {
            out.push(format!("{}: {status}", CHILDREN[child_idx].as_str()));
        }
        *slot = None;
    }
    out
}

/// The folder of the running executable (where the children's binaries are built beside it).
pub fn default_bin_dir() -> Result<PathBuf, BinDirError> {
    let exe = std::env::current_exe().map_err(BinDirError::CurrentExe)?;
    exe.parent().map(Path::to_path_buf).ok_or(BinDirError::NoParent)
}
