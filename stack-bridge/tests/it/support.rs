//! The harness: a fake run that publishes statuses on iceoryx2, the bridge's processes (killed if a test fails),
//! free loopback ports.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use ipc_types::{Header, StatusSample};
use stack_rt::{create_node, Isolation, Outlet};
use stack_telemetry::live::{JointStatus, LiveStatus, LIVE_STATUS_VERSION};
pub use stack_test_support::process::Piped;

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
        spawn_bridge("bridge", &args)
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

/// A `stack-bridge` process: its stdout read line by line, its stderr collected, killed when dropped.
pub type Proc = Piped;

/// Starts `stack-bridge ARGS`.
pub fn spawn_bridge(label: &str, args: &[String]) -> Proc {
    Piped::spawn(&bridge_bin(), label, args)
}

/// `stack-bridge subscribe --endpoint E ... extra`.
pub fn subscriber(endpoint: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["subscribe".to_string(), "--endpoint".into(), endpoint.into()];
    args.extend(extra.iter().map(|a| a.to_string()));
    spawn_bridge("subscriber", &args)
}

/// One line of a subscriber's stdout as JSON.
pub fn json(line: &str) -> serde_json::Value {
    serde_json::from_str(line).unwrap_or_else(|e| panic!("not a JSON line: {e}: {line}"))
}
