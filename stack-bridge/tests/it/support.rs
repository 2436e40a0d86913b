//! The harness: a fake run that publishes statuses on iceoryx2, the bridge's processes (killed if a test fails),
//! free loopback ports.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ipc_types::{Header, StatusSample};
use stack_rt::{create_node, Isolation, Outlet};
use stack_telemetry::live::{JointStatus, LiveStatus, LIVE_STATUS_VERSION};

/// The bridge under test.
pub fn bridge_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_stack-bridge"))
}

/// A loopback port nothing listens on (the OS's pick; free when this returns).
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("binding a loopback port");
    listener.local_addr().expect("its address").port()
}

/// What the fake run publishes: the status of cycle `seq` of a three-joint arm.
pub fn status(run_tag: &str, seq: u64, state: &str, pid: u32) -> LiveStatus {
    let joint =
        |j: f64| JointStatus { position: 0.1 * j, velocity: 0.01 * seq as f64, torque: -j, ..Default::default() };
    LiveStatus {
        version: LIVE_STATUS_VERSION,
        run_tag: run_tag.into(),
        pid,
        host: "test-host".into(),
        state: state.into(),
        mode: "realtime".into(),
        joint_names: vec!["shoulder".into(), "elbow".into(), "wrist".into()],
        joints: vec![joint(1.0), joint(2.0), joint(3.0)],
        seq,
        elapsed_s: seq as f64 * 1e-3,
        updated_unix_ms: 1_700_000_000_000 + seq,
        ..Default::default()
    }
}

/// A run of its own (unique iceoryx2 prefix, root under /dev/shm) on which a thread publishes a status every 50 ms,
/// naming `supervisor_pid` as its supervisor's (0: none):
/// `running` until [`FakeRun::finish`], then `finished`. Between two of its statuses it sends one of another
/// run id, which the bridge must drop. Dropping it stops the thread and removes everything of the run.
pub struct FakeRun {
    pub run_tag: String,
    pub root: PathBuf,
    pub run_id: u64,
    finish: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    isolation: Isolation,
}

/// The run_tag field of the statuses of the other run.
pub const OTHER_RUN_TAG: &str = "other-run";

impl FakeRun {
    pub fn start(supervisor_pid: u32) -> Self {
        let isolation = Isolation::unique("br").expect("isolation");
        let root = stack_rt::run_root(isolation.run_tag());
        let isolation = isolation.in_run_root().expect("root");
        let run_id = 42;
        let finish = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (isolation, finish, stop) = (isolation.clone(), finish.clone(), stop.clone());
            std::thread::spawn(move || {
                let node = create_node(&isolation.config(), "fake-run").expect("node");
                let outlet =
                    Outlet::<StatusSample>::create(&node, &isolation.service_names().status()).expect("outlet");
                let mut sample = StatusSample::default();
                let mut seq = 1000;
                while !stop.load(Ordering::Acquire) {
                    let state = if finish.load(Ordering::Acquire) { "finished" } else { "running" };
                    let document = status(isolation.run_tag(), seq, state, supervisor_pid);
                    sample.set_json(&serde_json::to_vec(&document).expect("json")).expect("fits");
                    sample.header = Header::new(run_id, seq, 0);
                    outlet.publish(&sample).expect("publish");
                    let intruder = status(OTHER_RUN_TAG, seq, "running", 0);
                    sample.set_json(&serde_json::to_vec(&intruder).expect("json")).expect("fits");
                    sample.header = Header::new(run_id + 1, seq, 0);
                    outlet.publish(&sample).expect("publish");
                    seq += 1;
                    std::thread::sleep(Duration::from_millis(50));
                }
            })
        };
        Self { run_tag: isolation.run_tag().to_string(), root, run_id, finish, stop, thread: Some(thread), isolation }
    }

    /// From now on the statuses say `finished`.
    pub fn finish(&self) {
        self.finish.store(true, Ordering::Release);
    }

    /// `stack-bridge publish` on this run.
    pub fn bridge(&self, endpoint: &str, extra: &[&str]) -> Proc {
        let mut args = vec![
            "publish".to_string(),
            "--run-tag".into(),
            self.run_tag.clone(),
            "--root".into(),
            self.root.display().to_string(),
            "--run-id".into(),
            self.run_id.to_string(),
            "--endpoint".into(),
            endpoint.into(),
        ];
        args.extend(extra.iter().map(|a| a.to_string()));
        Proc::spawn("bridge", &args)
    }
}

impl Drop for FakeRun {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        let panicked = self.thread.take().map(JoinHandle::join).is_some_and(|r| r.is_err());
        let config = self.isolation.config();
        let _ = stack_rt::cleanup_dead_nodes(&config);
        let residue = stack_rt::remove_run_residue(&config);
        let _ = std::fs::remove_dir_all(&self.root);
        if !std::thread::panicking() {
            assert!(!panicked, "the fake run's thread panicked");
            residue.expect("the run left no iceoryx2 residue");
        }
    }
}

/// A `stack-bridge` process: its stderr collected, killed when dropped.
pub struct Proc {
    pub label: String,
    child: Child,
    stdout: Option<BufReader<ChildStdout>>,
    stderr: Arc<Mutex<String>>,
}

impl Proc {
    pub fn spawn(label: &str, args: &[String]) -> Self {
        let mut child = Command::new(bridge_bin())
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("{label}: starting stack-bridge: {e}"));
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
            if let Some(status) = self.child.try_wait().expect("waiting for stack-bridge") {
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

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

/// `stack-bridge subscribe --endpoint E ... extra`.
pub fn subscriber(endpoint: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["subscribe".to_string(), "--endpoint".into(), endpoint.into()];
    args.extend(extra.iter().map(|a| a.to_string()));
    Proc::spawn("subscriber", &args)
}

/// One line of a subscriber's stdout as JSON.
pub fn json(line: &str) -> serde_json::Value {
    serde_json::from_str(line).unwrap_or_else(|e| panic!("not a JSON line: {e}: {line}"))
}
