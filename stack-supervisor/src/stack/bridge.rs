//! The run's Zenoh bridge: `stack-bridge publish`, launched when the scenario's `[remote]` section (or
//! `supervisor run --zenoh`) names an endpoint. It reads the run's status topic and forwards each status over
//! Zenoh ([`crate::remote`], docs/remote.md).
//!
//! Nothing here touches the gate loop. A thread of its own, at normal priority, spawns the bridge once the stack
//! runs (normal priority, on the helper core or unpinned), writes its pid to `logs/bridge.pid` and its stderr to
//! `logs/bridge.log`, restarts it with a backoff at most [`MAX_RESTARTS`] times if it dies, and stops it at the
//! end of the run (SIGTERM, then SIGKILL after [`STOP_GRACE`]). Each death goes into the run's `child_exits`.
//! The bridge subscribes to the status topic only, never to a topic of the cycle.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use stack_rt::{Isolation, SettingsError};

use super::StackOptions;
use crate::remote::RemoteSettings;

/// The bridge's executable, found beside the children's.
pub const BRIDGE_BINARY: &str = "stack-bridge";

/// Restarts of a bridge that died, per run.
pub const MAX_RESTARTS: u32 = 3;

/// The wait before the first restart; it doubles for each further one.
const FIRST_BACKOFF: Duration = Duration::from_millis(500);

/// How long the bridge has to exit after SIGTERM before it is killed.
pub const STOP_GRACE: Duration = Duration::from_secs(1);

/// How often the bridge's thread checks on it.
const WATCH_PERIOD: Duration = Duration::from_millis(50);

/// Why the bridge the scenario asks for cannot be launched; checked before anything of the run starts.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error(
        "{BRIDGE_BINARY} not found in {} (the run asks for the Zenoh bridge; build the workspace first: cargo build \
         --release --workspace)",
        dir.display()
    )]
    NotFound { dir: PathBuf },
}

/// How the bridge of a run is launched.
#[derive(Debug, Clone)]
pub struct BridgePlan {
    path: PathBuf,
    args: Vec<String>,
    log: PathBuf,
    pid_file: PathBuf,
    /// The core it may run on (the helper core when the run is pinned); none: every core.
    core: Option<usize>,
}

impl BridgePlan {
    /// The plan for the bridge `options`' scenario asks for, or none when it asks for none. `core` is the
    /// supervisor's helper core when the run is pinned.
    pub fn new(
        options: &StackOptions,
        isolation: &Isolation,
        run_id: u64,
        log_dir: &Path,
        core: Option<usize>,
    ) -> Result<Option<Self>, BridgeError> {
        let remote = RemoteSettings::of(&options.scenario)?;
        let Some(endpoint) = remote.zenoh else { return Ok(None) };
        let path = options.bin_dir.join(BRIDGE_BINARY);
        if !path.is_file() {
            return Err(BridgeError::NotFound { dir: options.bin_dir.clone() });
        }
        let args = vec![
            "publish".to_string(),
            "--run-tag".into(),
            isolation.run_tag().into(),
            "--root".into(),
            isolation.root_path().display().to_string(),
            "--run-id".into(),
            run_id.to_string(),
            "--endpoint".into(),
            endpoint.to_string(),
            if remote.listen { "--listen" } else { "--connect" }.into(),
            "--parent-pid".into(),
            std::process::id().to_string(),
        ];
        Ok(Some(Self { path, args, log: log_dir.join("bridge.log"), pid_file: log_dir.join("bridge.pid"), core }))
    }

    /// Starts the bridge's thread, which spawns the bridge and keeps it running until [`Bridge::stop`].
    pub fn start(self) -> Bridge {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let stop = Arc::clone(&stop);
            std::thread::Builder::new().name("bridge".into()).spawn(move || watch(&self, &stop))
        };
        match thread {
            Ok(thread) => Bridge { stop, thread: Some(thread), notes: Vec::new() },
            Err(e) => Bridge { stop, thread: None, notes: vec![format!("bridge: not started: its thread: {e}")] },
        }
    }

    fn spawn(&self) -> Result<Child, String> {
        let log = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .map_err(|e| format!("opening {}: {e}", self.log.display()))?;
        let mut command = Command::new(&self.path);
        command.args(&self.args).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::from(log));
        let core = self.core;
        // The bridge runs at normal priority, on the helper core or on any core, whatever thread spawned it.
        // SAFETY: only sched_setaffinity and sched_setscheduler, which are async-signal-safe, run between fork and
        // exec.
        unsafe {
            use std::os::unix::process::CommandExt;
            command.pre_exec(move || {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                match core {
                    Some(core) => libc::CPU_SET(core, &mut set),
                    None => (0..libc::CPU_SETSIZE as usize).for_each(|cpu| libc::CPU_SET(cpu, &mut set)),
                }
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
                let param = libc::sched_param { sched_priority: 0 };
                libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
                Ok(())
            });
        }
        let child = command.spawn().map_err(|e| format!("spawning {}: {e}", self.path.display()))?;
        self.write_pid(child.id());
        Ok(child)
    }

    /// `logs/bridge.pid`: the running bridge's pid, replaced at once (written aside, then renamed).
    fn write_pid(&self, pid: u32) {
        let aside = self.pid_file.with_extension("pid.tmp");
        if std::fs::write(&aside, format!("{pid}\n")).is_ok() {
            let _ = std::fs::rename(&aside, &self.pid_file);
        }
    }
}

/// The running bridge (through its thread). Dropping it stops the bridge too.
#[derive(Debug)]
pub struct Bridge {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Vec<String>>>,
    notes: Vec<String>,
}

impl Bridge {
    /// Stops the bridge (SIGTERM, SIGKILL after [`STOP_GRACE`]) and returns what happened to it during the run,
    /// one line per event, for the run's `child_exits`.
    pub fn stop(mut self) -> Vec<String> {
        self.finish()
    }

    fn finish(&mut self) -> Vec<String> {
        self.stop.store(true, Ordering::Release);
        let mut notes = std::mem::take(&mut self.notes);
        if let Some(thread) = self.thread.take() {
            match thread.join() {
                Ok(lines) => notes.extend(lines),
                Err(_) => notes.push("bridge: its thread panicked".into()),
            }
        }
        notes
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        self.finish();
    }
}

/// The bridge's thread: keeps the bridge running until `stop`, then stops it. Returns its notes.
fn watch(plan: &BridgePlan, stop: &AtomicBool) -> Vec<String> {
    // Threads inherit their creator's policy: this one must not compete with the gate.
    let _ = stack_rt::set_normal_scheduling();
    let mut notes = Vec::new();
    let mut restarts = 0u32;
    let mut running: Option<(Child, Instant)> = None;
    let mut spawn_at = Some(Instant::now());
    while !stop.load(Ordering::Acquire) {
        if spawn_at.is_some_and(|at| Instant::now() >= at) {
            spawn_at = None;
            match plan.spawn() {
                Ok(child) => running = Some((child, Instant::now())),
                Err(e) => {
                    let what = format!("bridge: {e}");
                    spawn_at = schedule_restart(&mut notes, &mut restarts, what);
                }
            }
        }
        if let Some((child, since)) = running.as_mut() {
            let exited = match child.try_wait() {
                Ok(None) => None,
                Ok(Some(status)) => Some((status.success(), status.to_string())),
                Err(e) => Some((false, format!("waiting for it failed: {e}"))),
            };
            if let Some((clean, how)) = exited {
                let uptime = since.elapsed().as_secs_f64();
                running = None;
                // A clean exit is the bridge's own end: it saw the run finish or the supervisor go.
                if !clean {
                    let what = format!("bridge: {how} after {uptime:.1} s");
                    spawn_at = schedule_restart(&mut notes, &mut restarts, what);
                }
            }
        }
        std::thread::sleep(WATCH_PERIOD);
    }
    if let Some((child, _)) = running {
        notes.extend(terminate(child));
    }
    let _ = std::fs::remove_file(&plan.pid_file);
    notes
}

/// Notes a death (`what`) and when the bridge comes back, or that it does not.
fn schedule_restart(notes: &mut Vec<String>, restarts: &mut u32, what: String) -> Option<Instant> {
    if *restarts >= MAX_RESTARTS {
        notes.push(format!("{what}; not restarted ({MAX_RESTARTS} restarts used)"));
        return None;
    }
    let backoff = FIRST_BACKOFF * (1 << *restarts);
    *restarts += 1;
    notes.push(format!("{what}; restarting in {} ms (restart {restarts} of {MAX_RESTARTS})", backoff.as_millis()));
    Some(Instant::now() + backoff)
}

/// SIGTERM, up to [`STOP_GRACE`] to exit, then SIGKILL; reaps it. A note if it had to be killed or failed.
fn terminate(mut child: Child) -> Option<String> {
    // SAFETY: kill with the pid of a child this thread owns and has not reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let until = Instant::now() + STOP_GRACE;
    loop {
        match child.try_wait() {
            Ok(Some(status)) if status.success() => return None,
            Ok(Some(status)) => return Some(format!("bridge: {status} when stopped")),
            Ok(None) if Instant::now() < until => std::thread::sleep(Duration::from_millis(10)),
            _ => break,
        }
    }
    let _ = child.kill();
    let _ = child.wait();
    Some(format!("bridge: still running {} s after SIGTERM; killed", STOP_GRACE.as_secs()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn restarts_back_off_and_stop_at_the_cap() {
        let mut notes = Vec::new();
        let mut restarts = 0;
        let before = Instant::now();
        let waits: Vec<Option<Duration>> = (0..=MAX_RESTARTS)
            .map(|_| schedule_restart(&mut notes, &mut restarts, "bridge: died".into()).map(|at| at - before))
            .collect();
        assert!(waits[..MAX_RESTARTS as usize].iter().all(Option::is_some), "{waits:?}");
        assert!(waits.windows(2).take(MAX_RESTARTS as usize - 1).all(|w| w[1] > w[0]), "backs off: {waits:?}");
        assert_eq!(waits[MAX_RESTARTS as usize], None, "no restart past the cap");
        assert_eq!(notes.len(), MAX_RESTARTS as usize + 1);
        assert!(notes[0].ends_with("restarting in 500 ms (restart 1 of 3)"), "{}", notes[0]);
        assert!(notes[MAX_RESTARTS as usize].ends_with("not restarted (3 restarts used)"), "{notes:?}");
    }
}
