//! The hostile-sample injector as the supervisor sees it (`--inject hostile@TIME+DURATION`): the arguments it is
//! started with, how it is started (detached, as `supervisor hostile ...`, so that it is no child of the
//! supervisor), and the JSON report it leaves in the run folder. The injector itself, the forging of samples, is
//! not here: it runs in the process started, and this crate knows only its command line and its report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stack_rt::NS_PER_MS;

/// What the injector sent, written to its JSON file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HostileReport {
    pub format: u32,
    pub pid: u32,
    /// Samples sent, by forgery name, then by topic.
    pub sent: BTreeMap<String, BTreeMap<String, u64>>,
    /// Samples sent in all.
    pub total: u64,
    /// The flood's rate as achieved, samples a second.
    pub flood_rate: f64,
    /// The highest real seq the injector saw.
    pub last_real_seq: Option<u64>,
    /// Publishing failures (a full loan pool, a topic that went away), counted, not fatal.
    pub send_errors: u64,
    /// It stopped before its window ended: the run had stopped sending states.
    pub stopped_early: bool,
}

/// Where and for how long to attack.
#[derive(Debug, Clone)]
pub struct HostileArgs {
    pub run_tag: String,
    pub root: PathBuf,
    pub run_id: u64,
    pub duration_ns: u64,
    pub out: PathBuf,
}

/// Starts the injector of `args` from `exe` (`exe hostile ...`), detached: it forks once more and the middle
/// process exits, so the injector is no child of the caller (the stack's receivers trust the supervisor's children).
/// Its stdout and stderr go to `log`.
pub fn spawn_detached(exe: &Path, args: &HostileArgs, log: std::fs::File) -> std::io::Result<()> {
    use std::os::unix::process::CommandExt;
    let mut command = std::process::Command::new(exe);
    command
        .arg("hostile")
        .args(["--run-tag", &args.run_tag])
        .arg("--root")
        .arg(&args.root)
        .args(["--run-id", &args.run_id.to_string()])
        .args(["--duration-ms", &(args.duration_ns / NS_PER_MS).to_string()])
        .arg("--out")
        .arg(&args.out)
        .stdin(std::process::Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    // SAFETY: between fork and exec the child calls only fork, setsid and _exit, which are async-signal-safe.
    unsafe {
        command.pre_exec(|| match libc::fork() {
            -1 => Err(std::io::Error::last_os_error()),
            0 => {
                libc::setsid();
                Ok(())
            }
            _ => libc::_exit(0),
        });
    }
    command.spawn()?.wait().map(|_| ())
}

/// Reads an injector's report, once it is complete.
pub fn read_report(path: &Path) -> Option<HostileReport> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}
