//! Two processes: the test binary re-runs itself as a child (the `child_entry` test, which does
//! nothing unless `STACK_RT_IT_CHILD` names a role).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};

use ipc_types::{Header, PlantState};
use stack_rt::{
    cleanup_dead_nodes, create_listener, create_node, install_stop_handler, monotonic_ns, node_census, Inlet,
    Isolation, Outlet, SeqGate, Waiter, Woken, NS_PER_MS, NS_PER_S,
};

use crate::support;

const CHILD_ROLE: &str = "STACK_RT_IT_CHILD";
const CHILD_TAG: &str = "STACK_RT_IT_TAG";
const CHILD_ROOT: &str = "STACK_RT_IT_ROOT";
const CHILD_FIRST_SEQ: &str = "STACK_RT_IT_FIRST_SEQ";
const RUN_ID: u64 = 77;

/// Entry point of the child processes. As an ordinary test it returns at once.
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(CHILD_ROLE) else { return };
    let tag = std::env::var(CHILD_TAG).unwrap();
    let root = std::env::var(CHILD_ROOT).unwrap();
    let isolation = Isolation::new(&tag).unwrap().with_root_path(Path::new(&root)).unwrap();
    match role.as_str() {
        "publisher" => child_publisher(&isolation),
        "wait-for-signal" => child_wait_for_signal(&isolation),
        other => panic!("unknown child role {other}"),
    }
}

fn say(line: &str) {
    let mut stdout = std::io::stdout().lock();
    writeln!(stdout, "{line}").unwrap();
    stdout.flush().unwrap();
}

/// A plant-like loop: publishes a state on an absolute 1 ms grid until SIGTERM.
fn child_publisher(isolation: &Isolation) {
    let stop = install_stop_handler().unwrap();
    let first_seq: u64 = std::env::var(CHILD_FIRST_SEQ).map_or(0, |s| s.parse().unwrap());
    let node = create_node(&isolation.config(), "child-publisher").unwrap();
    let outlet = Outlet::create(&node, &isolation.service_names().state()).unwrap();
    let mut waiter = Waiter::new(&stop).unwrap();
    say("READY");
    let start = monotonic_ns();
    for k in 0.. {
        let tick = start + k * NS_PER_MS;
        match waiter.wait_until(tick).unwrap() {
            Woken::Deadline => {}
            Woken::Stop => break,
            Woken::Event(_) => unreachable!("no listener attached"),
        }
        let state = PlantState {
            header: Header::new(RUN_ID, first_seq + k, tick),
            tick_lateness_ns: monotonic_ns() - tick,
            n_joints: 1,
            ..PlantState::default()
        };
        outlet.publish(&state).unwrap();
    }
    say(&format!("STOPPED {}", stop.stop_signal_number().unwrap_or(0)));
}

/// Holds a node, a subscriber and a listener, and waits without a deadline until SIGTERM.
fn child_wait_for_signal(isolation: &Isolation) {
    let stop = install_stop_handler().unwrap();
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "child-waiter").unwrap();
    let _inlet = Inlet::create(&node, &names.state(), SeqGate::new(RUN_ID)).unwrap();
    let mut waiter = Waiter::new(&stop).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();
    say("READY");
    assert_eq!(waiter.wait().unwrap(), Woken::Stop);
    say(&format!("STOPPED {}", stop.stop_signal_number().unwrap_or(0)));
}

struct ChildProcess {
    child: Child,
    stdout: BufReader<ChildStdout>,
}

impl ChildProcess {
    fn spawn(role: &str, isolation: &Isolation, extra_env: &[(&str, String)]) -> Self {
        let mut command = Command::new(std::env::current_exe().unwrap());
        command
            .args(["--exact", "process::child_entry", "--nocapture", "--test-threads=1", "-q"])
            .env(CHILD_ROLE, role)
            .env(CHILD_TAG, isolation.run_tag())
            .env(CHILD_ROOT, isolation.root_path())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        for (key, value) in extra_env {
            command.env(key, value);
        }
        let mut child = command.spawn().unwrap();
        let stdout = BufReader::new(child.stdout.take().unwrap());
        let mut process = Self { child, stdout };
        process.expect_line("READY");
        process
    }

    /// Reads stdout until a line starting with `prefix`; returns it.
    fn expect_line(&mut self, prefix: &str) -> String {
        let mut line = String::new();
        loop {
            line.clear();
            let n = self.stdout.read_line(&mut line).unwrap();
            assert!(n > 0, "child exited before printing {prefix:?}");
            if line.starts_with(prefix) {
                return line.trim_end().to_owned();
            }
        }
    }

    fn signal(&self, signal: i32) {
        // SAFETY: plain syscall on our own child's pid.
        assert_eq!(unsafe { libc::kill(self.child.id() as i32, signal) }, 0);
    }

    /// Waits for the child to exit (at most `timeout`); returns its status and stderr.
    fn wait(mut self, timeout: Duration) -> (std::process::ExitStatus, String) {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                let mut stderr = String::new();
                self.child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
                return (status, stderr);
            }
            if start.elapsed() > timeout {
                let _ = self.child.kill();
                panic!("child did not exit within {timeout:?}");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Receives `n` samples through `waiter`; returns their headers' seqs and hop latencies.
fn receive_n(inlet: &mut Inlet<PlantState>, waiter: &mut Waiter, n: usize) -> (Vec<u64>, Vec<u64>) {
    let (mut seqs, mut hops) = (Vec::new(), Vec::new());
    while seqs.len() < n {
        match waiter.wait_until(monotonic_ns() + 5 * NS_PER_S).unwrap() {
            Woken::Event(_) => {
                while let Some(received) = inlet.receive().unwrap() {
                    seqs.push(received.value.header.seq);
                    hops.push(received.recv_ns - received.value.header.sent_ns);
                }
            }
            other => panic!("waiting for samples: {other:?} after {seqs:?}"),
        }
    }
    (seqs, hops)
}

#[test]
fn child_process_publishes_to_this_process_and_stops_on_sigterm() {
    let isolation = support::isolation("twoproc");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "parent").unwrap();
    let mut inlet = Inlet::create(&node, &names.state(), SeqGate::new(RUN_ID)).unwrap();
    let mut waiter = Waiter::new(&stack_rt::StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    let mut child = ChildProcess::spawn("publisher", &isolation, &[]);
    let (seqs, hops) = receive_n(&mut inlet, &mut waiter, 200);
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "seqs increase");
    eprintln!(
        "{} (missed {})",
        support::summary_us("cross-process publish -> receive at 1 kHz, SCHED_OTHER", hops),
        inlet.gate().counts().missed
    );

    child.signal(libc::SIGTERM);
    assert_eq!(child.expect_line("STOPPED"), format!("STOPPED {}", libc::SIGTERM));
    let (status, stderr) = child.wait(Duration::from_secs(10));
    assert!(status.success(), "{stderr}");
    assert_eq!(node_census(&isolation.config()).unwrap().dead, 0, "the child left no dead node");

    drop((waiter, inlet, node));
    support::assert_clean(&isolation);
}

#[test]
fn sigterm_stops_a_child_blocked_in_an_infinite_wait() {
    let isolation = support::isolation("sigterm");
    let mut child = ChildProcess::spawn("wait-for-signal", &isolation, &[]);
    child.signal(libc::SIGTERM);
    assert_eq!(child.expect_line("STOPPED"), format!("STOPPED {}", libc::SIGTERM));
    let (status, stderr) = child.wait(Duration::from_secs(10));
    assert!(status.success(), "{stderr}");
    // iceoryx2 logs at its default level (Info) in the child: with the in-code config it has
    // nothing to say, in particular not "No config file was loaded".
    assert_eq!(stderr, "", "the child wrote to stderr");
    support::assert_clean(&isolation);
}

/// A SIGKILLed publisher leaves a dead node; `cleanup_dead_nodes` removes it, and a restarted
/// publisher reaches the subscriber that stayed up, without the subscriber doing anything.
#[test]
fn sigkilled_publisher_is_cleaned_up_and_restarted() {
    let isolation = support::isolation("sigkill");
    let names = isolation.service_names();
    let node = create_node(&isolation.config(), "survivor").unwrap();
    let mut inlet = Inlet::create(&node, &names.state(), SeqGate::new(RUN_ID)).unwrap();
    let mut waiter = Waiter::new(&stack_rt::StopSignal::new().unwrap()).unwrap();
    waiter.attach(create_listener(&node, &names.state().event).unwrap()).unwrap();

    let first = ChildProcess::spawn("publisher", &isolation, &[]);
    let first_pid = first.child.id();
    receive_n(&mut inlet, &mut waiter, 20);
    first.signal(libc::SIGKILL);
    assert!(!first.wait(Duration::from_secs(10)).0.success());
    // Drain what the dead publisher delivered before it died.
    while inlet.receive().unwrap().is_some() {}

    let census = node_census(&isolation.config()).unwrap();
    assert_eq!((census.alive, census.dead), (1, 1));
    let start = monotonic_ns();
    let cleanup = cleanup_dead_nodes(&isolation.config()).unwrap();
    let cleanup_ns = monotonic_ns() - start;
    assert_eq!((cleanup.found, cleanup.removed, cleanup.failed), (1, 1, 0));
    assert_eq!(cleanup.last_dead_pid, Some(first_pid));
    assert_eq!(node_census(&isolation.config()).unwrap().dead, 0);
    eprintln!("cleanup_dead_nodes of one dead publisher took {:.2} ms", cleanup_ns as f64 / 1e6);

    let mut second = ChildProcess::spawn("publisher", &isolation, &[(CHILD_FIRST_SEQ, "100000".into())]);
    let (seqs, _) = receive_n(&mut inlet, &mut waiter, 20);
    assert!(seqs.iter().all(|&seq| seq >= 100_000), "only the restarted publisher's samples: {seqs:?}");
    second.signal(libc::SIGTERM);
    second.expect_line("STOPPED");
    let (status, stderr) = second.wait(Duration::from_secs(10));
    assert!(status.success(), "{stderr}");

    drop((waiter, inlet, node));
    support::assert_clean(&isolation);
}
