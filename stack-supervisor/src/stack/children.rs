//! Launching, watching and restarting the child processes, and acting out kill and stall injections.
//!
//! The warden runs on its own thread at normal priority: it reaps children (waitpid, never in the gate loop),
//! restarts a dead child with a backoff and a cap per time window after cleaning iceoryx2's dead nodes, and
//! sends SIGKILL / SIGSTOP / SIGCONT for the injections when the gate loop's cycle counter reaches them.
//! It shares only atomics with the gate loop.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ipc_types::ProcessKind;
use stack_rt::{cleanup_dead_nodes, monotonic_ns, NS_PER_MS};

use super::inject::{FaultAction, Injection};
use super::shared::{child_index, LeftDeadWhy, Shared, CHILDREN, PLANT_IDX};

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

/// Whether process `pid` is alive (it may be another user's). A zombie is not: a process killed outside the
/// supervisor's tree stays one until its own parent reaps it, and signal 0 still reaches it.
pub(super) fn process_exists(pid: u32) -> bool {
    // SAFETY: kill with signal 0 sends nothing; it only checks that the process exists.
    let answered = unsafe { libc::kill(pid as libc::pid_t, 0) } == 0;
    let exists = answered || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM);
    exists && !is_zombie(pid)
}

/// Whether `/proc/PID/stat` gives the process's state as zombie (`Z`) or dead (`X`).
pub(super) fn is_zombie(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return false };
    // The command name is in parentheses and may hold anything: the state is the field after the last ')'.
    let state = stat.rsplit_once(')').and_then(|(_, rest)| rest.split_whitespace().next());
    matches!(state, Some("Z" | "X"))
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

/// An external process sees the final state when the gate does and exits on it, and the warden may find it gone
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
    if process_exists(pid) {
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

/// The children the warden owns.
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

/// The warden thread's loop: acts out kills and stalls, reaps and restarts children, until the run ends. Returns
/// the children, so the caller can stop and reap them.
pub fn warden(
    children: Children,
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
    let mut warden = Warden::new(children, plan, shared, injections, config);
    while !warden.shared.shutting_down.load(Ordering::Acquire) {
        warden.act_out_injections();
        warden.end_stalls();
        warden.reap();
        warden.respawn_due();
        std::thread::sleep(Duration::from_micros(500));
    }
    warden.finish()
}

/// The warden's state: the children, the injections acted out, the restarts due and their history.
struct Warden {
    children: Children,
    plan: LaunchPlan,
    shared: Arc<Shared>,
    injections: Vec<Injection>,
    config: iceoryx2::config::Config,
    done: Vec<bool>,
    resume_at: [Option<(u64, ProcessKind)>; 3],
    restart_log: [Vec<Instant>; 3],
    /// Crash-loop backoff: it doubles for each instance that died within CRASH_LOOP_UPTIME of its start.
    spawned_at: [Instant; 3],
    quick_deaths: [u32; 3],
    last_kill: [Option<usize>; 3],
    continue_at: Vec<(u64, usize)>,
}

impl Warden {
    fn new(
        children: Children,
        plan: LaunchPlan,
        shared: Arc<Shared>,
        injections: Vec<Injection>,
        config: iceoryx2::config::Config,
    ) -> Self {
        Self {
            done: vec![false; injections.len()],
            children,
            plan,
            shared,
            injections,
            config,
            resume_at: [None; 3],
            restart_log: Default::default(),
            spawned_at: [Instant::now(); 3],
            quick_deaths: [0; 3],
            last_kill: [None; 3],
            continue_at: Vec::new(),
        }
    }

    /// Sends the kills and stalls whose cycle the gate loop has reached.
    fn act_out_injections(&mut self) {
        let shared = &self.shared;
        let seq = shared.seq.load(Ordering::Acquire);
        for (idx, injection) in self.injections.iter().enumerate() {
            if self.done[idx] || seq < injection.at_seq {
                continue;
            }
            let child_idx = child_index(injection.target);
            match injection.action {
                FaultAction::Kill => {
                    // A child that is down (or not yet ready again) is killed once it is back.
                    if shared.dead[child_idx].load(Ordering::Acquire) {
                        continue;
                    }
                    if let Some(pid) = self.children.pid_of(child_idx, &self.plan, shared) {
                        shared.injected_ns[idx].store(monotonic_ns(), Ordering::Release);
                        signal_pid(pid, libc::SIGKILL);
                        self.last_kill[child_idx] = Some(idx);
                        self.done[idx] = true;
                    }
                }
                FaultAction::Stall => {
                    if let Some(pid) = self.children.pid_of(child_idx, &self.plan, shared) {
                        shared.injected_ns[idx].store(monotonic_ns(), Ordering::Release);
                        shared.stalled[child_idx].store(true, Ordering::Release);
                        signal_pid(pid, libc::SIGSTOP);
                        self.continue_at.push((monotonic_ns() + injection.duration_ns, child_idx));
                    }
                    self.done[idx] = true;
                }
                // Nan and Late travel in-band on the fault topic.
                FaultAction::Nan | FaultAction::Late => self.done[idx] = true,
            }
        }
    }

    /// Continues the stalled children whose stall is over.
    fn end_stalls(&mut self) {
        let now = monotonic_ns();
        let (children, plan, shared) = (&self.children, &self.plan, &self.shared);
        self.continue_at.retain(|&(at, child_idx)| {
            if now < at {
                return true;
            }
            if let Some(pid) = children.pid_of(child_idx, plan, shared) {
                signal_pid(pid, libc::SIGCONT);
            }
            shared.stalled[child_idx].store(false, Ordering::Release);
            false
        });
    }

    /// Reaps the children that exited: a clean exit is the run's end, a death is restarted after a backoff, or
    /// left dead by the policy.
    fn reap(&mut self) {
        let shared = &self.shared;
        for (child_idx, kind) in CHILDREN.iter().enumerate() {
            if self.plan.external[child_idx] {
                watch_external(child_idx, &self.plan, shared);
                continue;
            }
            let (exited, clean) = match self.children.slots[child_idx].as_mut().map(Child::try_wait) {
                Some(Ok(Some(status))) => (true, status.success()),
                Some(Err(_)) => (true, false),
                _ => (false, false),
            };
            if exited && clean {
                // A child that ends cleanly has seen the plant's final state: the run is ending.
                self.children.slots[child_idx] = None;
                shared.note_exit(child_idx);
                continue;
            }
            if exited && !shared.shutting_down.load(Ordering::Acquire) {
                self.children.slots[child_idx] = None;
                shared.note_exit(child_idx);
                shared.death_ns[child_idx].store(monotonic_ns(), Ordering::Release);
                shared.dead[child_idx].store(true, Ordering::Release);
                let window_start = Instant::now().checked_sub(self.plan.window);
                self.restart_log[child_idx].retain(|t| window_start.is_none_or(|w| *t >= w));
                if !self.plan.restart || self.restart_log[child_idx].len() as u32 >= self.plan.max_restarts {
                    let why = if self.plan.restart { LeftDeadWhy::RestartCap } else { LeftDeadWhy::RestartsOff };
                    shared.leave_dead(child_idx, why);
                    continue;
                }
                if self.spawned_at[child_idx].elapsed() < CRASH_LOOP_UPTIME {
                    self.quick_deaths[child_idx] += 1;
                } else {
                    self.quick_deaths[child_idx] = 0;
                }
                let backoff = self.plan.backoff_ms << self.quick_deaths[child_idx].min(6);
                self.resume_at[child_idx] = Some((monotonic_ns() + backoff * NS_PER_MS, *kind));
                shared.restore_pending[child_idx].store(true, Ordering::Release);
            }
        }
    }

    /// Spawns the children whose backoff is over.
    fn respawn_due(&mut self) {
        let shared = &self.shared;
        for child_idx in 0..3 {
            let Some((at, kind)) = self.resume_at[child_idx] else { continue };
            if monotonic_ns() < at {
                continue;
            }
            // The dead node's ports must go before a new one with the same limits can be created.
            let _ = cleanup_dead_nodes(&self.config);
            match self.plan.spawn(kind, true, &[]) {
                Ok(child) => {
                    shared.note_spawn(child_idx, child.id());
                    self.children.slots[child_idx] = Some(child);
                    self.spawned_at[child_idx] = Instant::now();
                    let now = monotonic_ns();
                    if let Some(idx) = self.last_kill[child_idx].take() {
                        shared.injection_respawn_ns[idx].store(now, Ordering::Release);
                    }
                    shared.respawn_ns[child_idx].store(now, Ordering::Release);
                    shared.restarts[child_idx].fetch_add(1, Ordering::AcqRel);
                    self.restart_log[child_idx].push(Instant::now());
                }
                Err(_) => shared.leave_dead(child_idx, LeftDeadWhy::SpawnFailed),
            }
            self.resume_at[child_idx] = None;
        }
    }

    /// Continues any child still stalled, and hands the children back.
    fn finish(self) -> Children {
        for &(_, child_idx) in &self.continue_at {
            if let Some(child) = &self.children.slots[child_idx] {
                signal(child, libc::SIGCONT);
            }
        }
        self.children
    }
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
