//! The harness: where the binaries are, temporary run folders, running `supervisor` as a subprocess with a
//! timeout (and never leaving it behind), and reading what a run wrote (summary.json, telemetry.csv, logs/).

use std::collections::HashMap;
use std::ffi::OsStr;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The stacks compete for the machine's two cores: one stack test runs at a time (the two-stacks test runs its
/// two stacks while holding it).
static STACK_LOCK: Mutex<()> = Mutex::new(());

/// Takes the stack lock (a test that failed while holding it does not stop the others).
pub fn stack_lock() -> MutexGuard<'static, ()> {
    STACK_LOCK.lock().unwrap_or_else(PoisonError::into_inner)
}

/// The children a stack run launches; `supervisor run` finds them beside its own executable.
const CHILD_BINARIES: [&str; 3] = ["plant-proc", "observer-proc", "controller-proc"];

/// The `supervisor` binary under test, after checking that the children's binaries are beside it.
pub fn supervisor_bin() -> PathBuf {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_supervisor"));
    let dir = bin.parent().expect("the supervisor binary has a folder");
    for child in CHILD_BINARIES {
        assert!(
            dir.join(child).is_file(),
            "{child} is missing from {}: the stack tests launch the real child processes; run \
             `cargo build --release --workspace` first (and the tests with `cargo test --release`)",
            dir.display()
        );
    }
    bin
}

/// A unique folder under the system's temp dir, removed when the test passes and kept (and named) when it fails.
pub struct TempDir {
    path: PathBuf,
}

impl TempDir {
    pub fn new(label: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
        let path = std::env::temp_dir().join(format!(
            "supervisor-it-{label}-{}-{}-{nanos:08x}",
            std::process::id(),
            COUNTER.fetch_add(1, Ordering::Relaxed)
        ));
        std::fs::create_dir_all(&path).unwrap_or_else(|e| panic!("creating {}: {e}", path.display()));
        Self { path }
    }

    pub fn join(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept the failed test's folder {}", self.path.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// A fixture file of this test binary.
pub fn fixture(name: &str) -> PathBuf {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/it/fixtures").join(name);
    assert!(path.is_file(), "fixture {} is missing", path.display());
    path
}

/// A `supervisor` process started by a test. Dropping it kills its whole process group (the supervisor and
/// its children), so a failing test leaves nothing running.
pub struct Running {
    child: Option<Child>,
    pid: u32,
    label: String,
    stdout_path: PathBuf,
    stderr_path: PathBuf,
    started: Instant,
    timeout: Duration,
}

/// How a `supervisor` process ended.
pub struct Finished {
    pub label: String,
    pub pid: u32,
    pub status: ExitStatus,
    pub stdout: String,
    pub stderr: String,
}

impl Finished {
    /// Panics with everything the process said unless it exited with status 0.
    pub fn assert_success(&self) {
        assert!(
            self.status.success(),
            "{}: supervisor exited with {}\n--- stdout\n{}\n--- stderr\n{}",
            self.label,
            self.status,
            self.stdout,
            self.stderr
        );
    }
}

/// Starts `supervisor ARGS` in its own process group, its output going to files in `tmp`.
pub fn spawn_supervisor<I, S>(tmp: &TempDir, label: &str, args: I, timeout: Duration) -> Running
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    use std::os::unix::process::CommandExt;
    let stdout_path = tmp.join(&format!("{label}.stdout"));
    let stderr_path = tmp.join(&format!("{label}.stderr"));
    let stdout = File::create(&stdout_path).expect("creating the stdout file");
    let stderr = File::create(&stderr_path).expect("creating the stderr file");
    let child = Command::new(supervisor_bin())
        .args(args)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(stderr)
        .process_group(0)
        .spawn()
        .unwrap_or_else(|e| panic!("{label}: starting supervisor: {e}"));
    let pid = child.id();
    Running {
        child: Some(child),
        pid,
        label: label.to_string(),
        stdout_path,
        stderr_path,
        started: Instant::now(),
        timeout,
    }
}

impl Running {
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// Sends `signal` to the supervisor only (not its children).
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
                        "{}: supervisor still running after {:?}; killed it\n--- stdout\n{}\n--- stderr\n{}",
                        self.label,
                        self.timeout,
                        read_lossy(&self.stdout_path),
                        read_lossy(&self.stderr_path)
                    );
                }
                Err(e) => panic!("{}: waiting for supervisor: {e}", self.label),
            }
        };
        Finished {
            label: self.label.clone(),
            pid: self.pid,
            status,
            stdout: read_lossy(&self.stdout_path),
            stderr: read_lossy(&self.stderr_path),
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

/// SIGKILL to the process group a test started (the supervisor's pid is its group id).
fn kill_group(pgid: u32) {
    // SAFETY: kill with the negated id of a process group this test created.
    unsafe {
        libc::kill(-(pgid as libc::pid_t), libc::SIGKILL);
    }
}

fn read_lossy(path: &Path) -> String {
    std::fs::read(path).map(|b| String::from_utf8_lossy(&b).into_owned()).unwrap_or_default()
}

/// Runs `supervisor ARGS` to its end.
pub fn run_supervisor<I, S>(tmp: &TempDir, label: &str, args: I, timeout: Duration) -> Finished
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    spawn_supervisor(tmp, label, args, timeout).finish()
}

/// What a run wrote to its folder.
pub struct RunOutput {
    pub dir: PathBuf,
    pub summary: Value,
    pub telemetry: Telemetry,
}

impl RunOutput {
    pub fn read(dir: &Path) -> Self {
        let text = std::fs::read_to_string(dir.join("summary.json"))
            .unwrap_or_else(|e| panic!("reading {}/summary.json: {e}", dir.display()));
        let summary = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}/summary.json: {e}", dir.display()));
        Self { dir: dir.to_path_buf(), summary, telemetry: Telemetry::read(&dir.join("telemetry.csv")) }
    }

    /// A counter of summary.json (a dotted path like `restarts.plant`).
    pub fn count(&self, key: &str) -> u64 {
        self.value(key).as_u64().unwrap_or_else(|| panic!("summary.json: {key} is not a count: {}", self.value(key)))
    }

    pub fn text(&self, key: &str) -> &str {
        self.value(key).as_str().unwrap_or_else(|| panic!("summary.json: {key} is not a string"))
    }

    pub fn value(&self, key: &str) -> &Value {
        key.split('.').fold(&self.summary, |v, part| {
            v.get(part).unwrap_or_else(|| panic!("summary.json has no {key} (missing {part:?})"))
        })
    }

    /// `[section] key` of the resolved scenario.toml the run wrote beside its outputs, as written there.
    pub fn scenario_value(&self, section: &str, key: &str) -> String {
        let text = std::fs::read_to_string(self.dir.join("scenario.toml")).expect("the run's scenario.toml");
        let header = format!("[{section}]");
        let mut in_section = false;
        for line in text.lines().map(str::trim) {
            if line.starts_with('[') {
                in_section = line.starts_with(&header);
                continue;
            }
            let Some((name, value)) = line.split_once('=') else { continue };
            if in_section && name.trim() == key {
                return value.split('#').next().unwrap_or("").trim().to_string();
            }
        }
        panic!("the run's scenario.toml has no {section}.{key}");
    }

    /// misses.csv: (seq, cause, site) of every missed cycle.
    pub fn misses(&self) -> Vec<(u64, String, String)> {
        let path = self.dir.join("misses.csv");
        let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("seq,t,cause,site,evidence_us,tick_lateness_us"), "misses.csv header");
        lines
            .map(|line| {
                let fields: Vec<&str> = line.split(',').collect();
                let seq = fields[0].parse().unwrap_or_else(|e| panic!("misses.csv: seq {:?}: {e}", fields[0]));
                (seq, fields[2].to_string(), fields[3].to_string())
            })
            .collect()
    }

    /// The fault entries of summary.json.
    pub fn faults(&self) -> &[Value] {
        self.value("faults").as_array().map(Vec::as_slice).unwrap_or_else(|| panic!("summary.json: faults"))
    }
}

/// telemetry.csv: one row per cycle, read as text (the floats are written in Rust's shortest round-trip form,
/// so equal strings are equal bits).
pub struct Telemetry {
    columns: HashMap<String, usize>,
    rows: Vec<Vec<String>>,
}

/// The command sources a telemetry row can name.
pub const CONTROLLER: &str = "controller";
pub const HOLDS: [&str; 4] = ["hold_deadline", "hold_invalid", "hold_latched", "plant_watchdog"];
/// FLAG_DEGRADED of the record: the controller ran on a stale estimate.
pub const FLAG_DEGRADED: u32 = 2;
/// The state and velocity columns the trajectory hash covers.

impl Telemetry {
    pub fn read(path: &Path) -> Self {
        let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
        let mut lines = text.lines();
        let header = lines.next().unwrap_or_else(|| panic!("{} is empty", path.display()));
        let columns = header.split(',').enumerate().map(|(i, c)| (c.to_string(), i)).collect();
        let rows = lines.map(|l| l.split(',').map(str::to_owned).collect()).collect();
        Self { columns, rows }
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    fn column(&self, name: &str) -> usize {
        *self.columns.get(name).unwrap_or_else(|| panic!("telemetry.csv has no column {name}"))
    }

    pub fn get(&self, row: usize, name: &str) -> &str {
        let column = self.column(name);
        self.rows[row].get(column).map_or("", String::as_str)
    }

    pub fn seq(&self, row: usize) -> u64 {
        self.get(row, "seq").parse().unwrap_or_else(|e| panic!("row {row}: seq: {e}"))
    }

    pub fn source(&self, row: usize) -> &str {
        self.get(row, "source")
    }

    pub fn gate_source(&self, row: usize) -> &str {
        self.get(row, "gate_source")
    }

    pub fn flags(&self, row: usize) -> u32 {
        self.get(row, "flags").parse().unwrap_or_else(|e| panic!("row {row}: flags: {e}"))
    }

    pub fn number(&self, row: usize, name: &str) -> f64 {
        self.get(row, name).parse().unwrap_or_else(|e| panic!("row {row}: {name} = {:?}: {e}", self.get(row, name)))
    }

    /// The row of cycle `seq` (rows are seq-continuous in every run the tests accept).
    pub fn row_of(&self, seq: u64) -> usize {
        let row = seq as usize;
        assert!(row < self.len() && self.seq(row) == seq, "telemetry.csv has no row for seq {seq} at {row}");
        row
    }

    /// The hold torque was applied (by the gate or the plant's watchdog).
    pub fn is_hold(&self, row: usize) -> bool {
        HOLDS.contains(&self.source(row))
    }

    /// The controller's torque applied, the gate agreeing, on a fresh estimate: the offline run's cycle.
    pub fn is_nominal(&self, row: usize) -> bool {
        self.source(row) == CONTROLLER && self.gate_source(row) == CONTROLLER && self.flags(row) & FLAG_DEGRADED == 0
    }

    /// Seq runs 0..N-1 without a gap or repeat.
    pub fn assert_seq_continuous(&self, label: &str) {
        for row in 0..self.len() {
            assert_eq!(self.seq(row), row as u64, "{label}: telemetry.csv seq is not continuous at row {row}");
        }
    }

    /// Every applied torque is finite.
    /// The joint columns `{prefix}1..{prefix}N` of the file, for its arm's N joints.
    pub fn joint_columns(&self, prefix: &str) -> Vec<String> {
        (1..).map(|j| format!("{prefix}{j}")).take_while(|name| self.columns.contains_key(name)).collect()
    }

    pub fn assert_applied_torque_finite(&self, label: &str) {
        let names = self.joint_columns("tau");
        assert!(!names.is_empty(), "{label}: telemetry.csv has no torque columns");
        for row in 0..self.len() {
            for name in &names {
                let tau = self.number(row, name);
                assert!(tau.is_finite(), "{label}: seq {}: applied {name} = {tau}", self.seq(row));
            }
        }
    }
}

/// What of a run's iceoryx2 state is left: /dev/shm entries named `ax-<pid>-...` and the root folder
/// /dev/shm/iox2-ax-<pid>-..., where `pid` is the supervisor's (the run tag starts with it).
pub fn run_residue(supervisor_pid: u32) -> Vec<String> {
    let tag = format!("ax-{supervisor_pid}-");
    let root = format!("{}{tag}", stack_rt::ipc::RUN_ROOT_PREFIX);
    let mut left = Vec::new();
    for (dir, prefix) in [("/dev/shm", tag.as_str()), (stack_rt::ipc::RUN_ROOT_PARENT, root.as_str())] {
        if let Ok(entries) = std::fs::read_dir(dir) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                if name.starts_with(prefix) {
                    left.push(format!("{dir}/{name}"));
                }
            }
        }
    }
    left
}

/// Waits up to `within` for the run's residue to go; returns what is left.
pub fn residue_after(supervisor_pid: u32, within: Duration) -> Vec<String> {
    let until = Instant::now() + within;
    loop {
        let left = run_residue(supervisor_pid);
        if left.is_empty() || Instant::now() >= until {
            return left;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn assert_no_residue(label: &str, supervisor_pid: u32) {
    let left = run_residue(supervisor_pid);
    assert!(left.is_empty(), "{label}: the run left {} entries behind: {left:?}", left.len());
}

/// Live processes (not zombies) launched with `--run-tag ax-<supervisor_pid>-...`: the run's children.
pub fn run_children(supervisor_pid: u32) -> Vec<(u32, String)> {
    let tag = format!("ax-{supervisor_pid}-");
    let mut found = Vec::new();
    let Ok(entries) = std::fs::read_dir("/proc") else { return found };
    for entry in entries.flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else { continue };
        let args: Vec<&[u8]> = cmdline.split(|b| *b == 0).collect();
        let tagged = args.windows(2).any(|w| w[0] == b"--run-tag" && w[1].starts_with(tag.as_bytes()));
        if tagged && is_alive(pid) {
            let name = args.first().map(|a| String::from_utf8_lossy(a).into_owned()).unwrap_or_default();
            found.push((pid, name));
        }
    }
    found
}

/// Whether `pid` exists and is not a zombie.
pub fn is_alive(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { return false };
    // The state follows the parenthesised command name, which may itself hold spaces or parentheses.
    let state = stat.rfind(')').and_then(|i| stat[i + 1..].split_whitespace().next());
    !matches!(state, Some("Z") | Some("X") | None)
}

/// A stack run that went to its end: its exit, its outputs, checked for the invariants every run keeps.
pub struct StackRun {
    pub finished: Finished,
    pub out: RunOutput,
}

impl std::ops::Deref for StackRun {
    type Target = RunOutput;
    fn deref(&self) -> &RunOutput {
        &self.out
    }
}

/// The arguments of `supervisor run --out DIR --duration S --mode MODE` plus `extra`.
pub fn run_args(out: &Path, mode: &str, duration_s: f64, extra: &[String]) -> Vec<String> {
    let mut args = vec![
        "run".to_string(),
        "--out".into(),
        out.display().to_string(),
        "--mode".into(),
        mode.into(),
        "--duration".into(),
        duration_s.to_string(),
    ];
    args.extend(extra.iter().cloned());
    args
}

/// A generous bound for a run of `duration_s` of plant time.
pub fn timeout_for(duration_s: f64) -> Duration {
    Duration::from_secs_f64(30.0 + 6.0 * duration_s)
}

/// Runs a stack to its end and checks what every finished run must show: exit 0, every cycle recorded with a
/// continuous seq, no non-finite torque applied, and nothing left in /dev/shm.
pub fn run_stack(tmp: &TempDir, label: &str, mode: &str, duration_s: f64, extra: &[String]) -> StackRun {
    let out = tmp.join(label);
    let finished = run_supervisor(tmp, label, run_args(&out, mode, duration_s, extra), timeout_for(duration_s));
    finished.assert_success();
    let run = StackRun { out: RunOutput::read(&out), finished };
    run.assert_complete(duration_s);
    run
}

impl StackRun {
    /// Every cycle of the run is in the record, seq-continuous, and no non-finite torque reached the arm; the
    /// run left nothing behind.
    pub fn assert_complete(&self, duration_s: f64) {
        let label = &self.finished.label;
        let expected = (duration_s * 1000.0).round() as u64;
        assert_eq!(self.count("records"), expected, "{label}: records");
        assert_eq!(self.count("cycles"), expected, "{label}: cycles");
        assert_eq!(self.count("lost_cycles"), 0, "{label}: lost_cycles");
        assert_eq!(self.count("non_finite_applied"), 0, "{label}: non_finite_applied");
        assert_eq!(self.count("bad_torque_published"), 0, "{label}: bad_torque_published");
        assert_eq!(self.telemetry.len() as u64, expected, "{label}: telemetry.csv rows");
        self.telemetry.assert_seq_continuous(label);
        self.telemetry.assert_applied_torque_finite(label);
        assert_no_residue(label, self.finished.pid);
        let children = run_children(self.finished.pid);
        assert!(children.is_empty(), "{label}: children still running after the supervisor exited: {children:?}");
    }
}

/// The single-process reference run of the same scenario.
pub fn offline(tmp: &TempDir, label: &str, duration_s: f64, extra: &[String]) -> RunOutput {
    let out = tmp.join(label);
    let mut args = vec![
        "offline".to_string(),
        "--out".into(),
        out.display().to_string(),
        "--duration".into(),
        duration_s.to_string(),
    ];
    args.extend(extra.iter().cloned());
    run_supervisor(tmp, label, args, timeout_for(duration_s)).assert_success();
    RunOutput::read(&out)
}

/// Marsaglia's xorshift64: enough randomness to pick fault times, and replayable from its seed.
pub struct XorShift(u64);

impl XorShift {
    pub fn new(seed: u64) -> Self {
        Self(seed.max(1))
    }

    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }

    /// Uniform in lo..=hi.
    pub fn between(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next_u64() % (hi - lo + 1)
    }
}

/// The seed of a randomized test: APPTMC_TEST_SEED if set (to replay a failure), else from the clock. Printed.
pub fn test_seed(test: &str) -> u64 {
    let seed = match std::env::var("APPTMC_TEST_SEED") {
        Ok(text) => text.parse().unwrap_or_else(|e| panic!("APPTMC_TEST_SEED={text}: {e}")),
        Err(_) => std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64),
    };
    eprintln!("{test}: seed {seed} (APPTMC_TEST_SEED={seed} replays it)");
    seed
}

/// A tmux server of its own (`-L`), killed when dropped, so that a failing test leaves no session behind.
pub struct Tmux {
    socket: String,
}

impl Tmux {
    pub fn start() -> Self {
        let installed = Command::new("tmux").arg("-V").output().is_ok_and(|o| o.status.success());
        assert!(
            installed,
            "tmux is not installed: the tests drive the monitor's terminal UI in tmux; .ci/run installs it \
             (apt-get install -y tmux)"
        );
        static SERVERS: AtomicU64 = AtomicU64::new(0);
        Self { socket: format!("monitor-it-{}-{}", std::process::id(), SERVERS.fetch_add(1, Ordering::Relaxed)) }
    }

    pub fn command(&self, args: &[&str]) -> std::process::Output {
        Command::new("tmux")
            .args(["-L", &self.socket, "-f", "/dev/null"])
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("tmux {args:?}: {e}"))
    }

    pub fn has_session(&self, name: &str) -> bool {
        self.command(&["has-session", "-t", name]).status.success()
    }

    pub fn capture(&self, name: &str) -> String {
        String::from_utf8_lossy(&self.command(&["capture-pane", "-p", "-t", name]).stdout).into_owned()
    }

    /// Sends `q` to the session's program and waits up to 5 s for it (and so the session) to end.
    pub fn quit_with_q(&self, name: &str) {
        let sent = self.command(&["send-keys", "-t", name, "q"]);
        assert!(sent.status.success(), "tmux send-keys: {}", String::from_utf8_lossy(&sent.stderr));
        let until = Instant::now() + Duration::from_secs(5);
        while self.has_session(name) {
            assert!(Instant::now() < until, "the monitor did not quit on q:\n{}", self.capture(name));
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.command(&["kill-server"]);
    }
}
