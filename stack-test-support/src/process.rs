//! Child processes a test starts, which never outlive it: [`Running`] (its own process group, output to files,
//! a timeout) and [`Piped`] (stdout read line by line, stderr collected).

use std::ffi::OsStr;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use crate::shm::run_children;
use crate::temp::TempDir;

/// A process started by a test in its own process group. Dropping it kills the whole group (the process and
/// its children), so a failing test leaves nothing running.
pub struct Running {
    child: Option<Child>,
    pid: u32,
    program: String,
    label: String,
    stdout_path: PathBuf,
    stderr_path: PathBuf,
    started: Instant,
    timeout: Duration,
}

/// How a [`Running`] process ended.
pub struct Finished {
    pub label: String,
    pub pid: u32,
    pub status: ExitStatus,
    pub stdout: String,
    pub stderr: String,
    program: String,
}

impl Finished {
    /// Panics with everything the process said unless it exited with status 0.
    pub fn assert_success(&self) {
        assert!(
            self.status.success(),
            "{}: {} exited with {}\n--- stdout\n{}\n--- stderr\n{}",
            self.label,
            self.program,
            self.status,
            self.stdout,
            self.stderr
        );
    }
}

impl Running {
    /// Starts `program ARGS` in its own process group, its stdout and stderr going to `{label}.stdout` and
    /// `{label}.stderr` in `tmp`; [`Running::finish`] fails the test past `timeout`.
    pub fn spawn<I, S>(program: &Path, tmp: &TempDir, label: &str, args: I, timeout: Duration) -> Self
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        use std::os::unix::process::CommandExt;
        let name = program.file_name().map_or_else(|| program.display().to_string(), |n| n.to_string_lossy().into());
        let stdout_path = tmp.join(&format!("{label}.stdout"));
        let stderr_path = tmp.join(&format!("{label}.stderr"));
        let stdout = File::create(&stdout_path).expect("creating the stdout file");
        let stderr = File::create(&stderr_path).expect("creating the stderr file");
        let child = Command::new(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(stdout)
            .stderr(stderr)
            .process_group(0)
            .spawn()
            .unwrap_or_else(|e| panic!("{label}: starting {name}: {e}"));
        let pid = child.id();
        Self {
            child: Some(child),
            pid,
            program: name,
            label: label.to_string(),
            stdout_path,
            stderr_path,
            started: Instant::now(),
            timeout,
        }
    }

    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends `signal` to the process only (not its children).
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill with the pid of a child this test owns and has not reaped.
        unsafe {
            libc::kill(self.pid as libc::pid_t, signal);
        }
    }

    /// What the process has written to its stdout so far.
    pub fn stdout_so_far(&self) -> String {
        read_lossy(&self.stdout_path)
    }

    /// Whether the process has not exited yet.
    pub fn is_running(&mut self) -> bool {
        self.child.as_mut().is_some_and(|child| matches!(child.try_wait(), Ok(None)))
    }

    /// Waits for the exit; past the timeout, kills the process group and fails the test.
    pub fn finish(mut self) -> Finished {
        let mut child = self.child.take().expect("not finished twice");
        let status = loop {
            match child.try_wait() {
                Ok(Some(status)) => break status,
                Ok(None) if self.started.elapsed() < self.timeout => std::thread::sleep(Duration::from_millis(10)),
                Ok(None) => {
                    kill_group(self.pid);
                    let _ = child.wait();
                    panic!(
                        "{}: {} still running after {:?}; killed it\n--- stdout\n{}\n--- stderr\n{}",
                        self.label,
                        self.program,
                        self.timeout,
                        read_lossy(&self.stdout_path),
                        read_lossy(&self.stderr_path)
                    );
                }
                Err(e) => panic!("{}: waiting for {}: {e}", self.label, self.program),
            }
        };
        Finished {
            label: self.label.clone(),
            pid: self.pid,
            status,
            stdout: read_lossy(&self.stdout_path),
            stderr: read_lossy(&self.stderr_path),
            program: self.program.clone(),
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            if let Ok(None) = child.try_wait() {
                kill_group(self.pid);
            }
            let _ = child.wait();
        }
    }
}

/// Kills, when dropped, whatever of a run's process group is still alive: a test that fails while the children
/// of a killed supervisor are still up leaves nothing running.
pub struct GroupGuard(pub u32);

impl Drop for GroupGuard {
    fn drop(&mut self) {
        if !run_children(self.0).is_empty() {
            kill_group(self.0);
        }
    }
}

/// SIGKILL to a process group the test started (its leader's pid is its id).
pub fn kill_group(pgid: u32) {
    // SAFETY: kill with the negated id of a process group this test created.
    unsafe {
        libc::kill(-(pgid as libc::pid_t), libc::SIGKILL);
    }
}

fn read_lossy(path: &Path) -> String {
    std::fs::read(path).map(|b| String::from_utf8_lossy(&b).into_owned()).unwrap_or_default()
}

/// A process whose stdout the test reads line by line and whose stderr is collected; killed when dropped.
pub struct Piped {
    pub label: String,
    child: Child,
    stdout: Option<BufReader<ChildStdout>>,
    stderr: Arc<Mutex<String>>,
}

impl Piped {
    pub fn spawn<S: AsRef<OsStr>>(program: &Path, label: &str, args: &[S]) -> Self {
        let mut child = Command::new(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{label}: starting {}: {e}", program.display()));
        let stderr = Arc::new(Mutex::new(String::new()));
        if let Some(pipe) = child.stderr.take() {
            let stderr = Arc::clone(&stderr);
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    let mut text = stderr.lock().unwrap_or_else(PoisonError::into_inner);
                    text.push_str(&line);
                    text.push('\n');
                }
            });
        }
        let stdout = child.stdout.take().map(BufReader::new);
        Self { label: label.into(), child, stdout, stderr }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn stderr(&self) -> String {
        self.stderr.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }

    /// The next line on stdout (blocks; the process's own timeout or its death ends it).
    pub fn line(&mut self) -> Option<String> {
        let mut line = String::new();
        match self.stdout.as_mut()?.read_line(&mut line) {
            Ok(0) | Err(_) => None,
            Ok(_) => Some(line.trim_end().to_string()),
        }
    }

    /// The exit within `within`, or `None` if it still runs then.
    pub fn exit_within(&mut self, within: Duration) -> Option<ExitStatus> {
        let until = Instant::now() + within;
        loop {
            if let Some(status) = self.child.try_wait().expect("waiting for the process") {
                // Let the stderr thread catch up with the last lines.
                std::thread::sleep(Duration::from_millis(50));
                return Some(status);
            }
            if Instant::now() >= until {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the exit, failing the test with everything it said if it does not come within `within`.
    pub fn finish(&mut self, within: Duration) -> ExitStatus {
        self.exit_within(within)
            .unwrap_or_else(|| panic!("{}: still running after {within:?}\n--- stderr\n{}", self.label, self.stderr()))
    }

    pub fn signal(&self, signal: i32) {
        // SAFETY: kill with the pid of a child this test owns and has not reaped.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, signal);
        }
    }

    /// CPU time the process has used so far (user + system), from /proc.
    pub fn cpu_time(&self) -> Duration {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.pid())).expect("reading /proc/PID/stat");
        let fields: Vec<&str> = stat[stat.rfind(')').expect("comm") + 2..].split_whitespace().collect();
        // Fields 14 and 15 of stat(5) (utime, stime), counted from the state at field 3.
        let ticks: u64 = fields[11].parse::<u64>().expect("utime") + fields[12].parse::<u64>().expect("stime");
        // SAFETY: sysconf has no preconditions.
        let per_second = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
        Duration::from_millis(ticks * 1000 / per_second)
    }
}

impl Drop for Piped {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}
