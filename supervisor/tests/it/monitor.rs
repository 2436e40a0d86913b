//! `supervisor monitor` against real stacks: the status it prints once, the terminal UI driven in tmux, and bad
//! input; and the live line of `supervisor run` on a terminal (tmux too). Attaching a monitor must leave the run as it would be without one: every cycle recorded, nothing left
//! behind.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use serde_json::Value;
use stack_telemetry::live::{registry_dir, LiveStatus};

use crate::support::{
    run_args, run_supervisor, spawn_supervisor, stack_lock, supervisor_bin, timeout_for, GroupGuard, RunOutput,
    StackRun, TempDir, Tmux,
};

/// `supervisor monitor DIR --once --json`, once; the parsed status if it answered with exit status 0.
fn once_json(tmp: &TempDir, dir: &Path) -> Option<Value> {
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let label = format!("monitor-{}", CALLS.fetch_add(1, Ordering::Relaxed));
    let args =
        ["monitor".as_ref(), dir.as_os_str(), "--once".as_ref(), "--json".as_ref(), "--timeout".as_ref(), "2".as_ref()];
    let finished = run_supervisor(tmp, &label, args, Duration::from_secs(20));
    if !finished.status.success() {
        return None;
    }
    let status: Value = serde_json::from_str(&finished.stdout)
        .unwrap_or_else(|e| panic!("monitor --once --json printed no JSON ({e}):\n{}", finished.stdout));
    Some(status)
}

/// Polls `monitor DIR --once --json` until the stack reports state `running` (or fails after `within`).
fn wait_until_running(tmp: &TempDir, dir: &Path, within: Duration) -> Value {
    let until = Instant::now() + within;
    loop {
        if let Some(status) = once_json(tmp, dir).filter(|s| s["state"] == "running") {
            return status;
        }
        assert!(
            Instant::now() < until,
            "monitor {} --once --json did not show a running stack within {within:?}",
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The registry entry of run `run_tag`.
fn registry_entry(run_tag: &str) -> PathBuf {
    registry_dir().join(format!("{run_tag}.json"))
}

fn assert_clean_run_end(run: &StackRun, run_tag: &str, duration_s: f64) {
    let label = &run.finished.label;
    run.assert_complete(duration_s);
    assert!(
        !registry_entry(run_tag).exists(),
        "{label}: the registry entry {} outlived the run",
        registry_entry(run_tag).display()
    );
    let bytes = std::fs::read(run.dir.join("status.json")).unwrap_or_else(|e| panic!("{label}: status.json: {e}"));
    let last = LiveStatus::from_json(&bytes).unwrap_or_else(|e| panic!("{label}: status.json: {e}"));
    assert_eq!(last.state, "finished", "{label}: the last status.json");
    assert_eq!(last.run_tag, run_tag, "{label}: status.json's run tag");
    // stdout was not a terminal: no live line, so no carriage return or escape code on stderr.
    let stderr = &run.finished.stderr;
    assert!(!stderr.contains('\r') && !stderr.contains('\x1b'), "{label}: live-line codes on stderr:\n{stderr:?}");
}

#[test]
fn monitor_once_prints_the_running_stacks_status_as_json() {
    let _stack = stack_lock();
    let tmp = TempDir::new("monitor-once");
    let out = tmp.join("run");
    let duration_s = 6.0;
    let running = spawn_supervisor(&tmp, "run", run_args(&out, "realtime", duration_s, &[]), timeout_for(duration_s));
    let pid = running.pid();
    let _group = GroupGuard(pid);
    let first = wait_until_running(&tmp, &out, Duration::from_secs(15));
    assert_eq!(first["version"], 1, "{first:#}");
    let run_tag = first["run_tag"].as_str().expect("run_tag").to_string();
    // Each run's iceoryx2 files are named by its tag, which starts with the supervisor's pid.
    assert!(run_tag.starts_with(&format!("ax-{pid}-")), "run tag {run_tag} is not the run's (supervisor pid {pid})");
    assert_eq!(first["pid"], pid, "{first:#}");
    let out_dir = std::fs::canonicalize(&out).expect("the run folder");
    assert_eq!(first["out_dir"].as_str().map(PathBuf::from), Some(out_dir), "{first:#}");
    assert!(registry_entry(&run_tag).is_file(), "the running stack has no registry entry");
    let children = first["children"].as_array().expect("children");
    let names: Vec<_> = children.iter().map(|c| c["name"].as_str().unwrap_or("")).collect();
    assert_eq!(names, ["plant", "observer", "controller"], "{first:#}");
    for child in children {
        assert!(child["pid"].as_u64().is_some_and(|p| p > 0), "{child}");
        assert_eq!(child["state"], "running", "{child}");
    }
    std::thread::sleep(Duration::from_millis(500));
    let second = once_json(&tmp, &out).expect("the second monitor --once --json");
    let seq = |s: &Value| s["seq"].as_u64().expect("seq");
    assert!(seq(&second) > seq(&first), "seq did not advance: {} then {}", seq(&first), seq(&second));

    let finished = running.finish();
    finished.assert_success();
    let run = StackRun { out: RunOutput::read(&out), finished };
    assert_clean_run_end(&run, &run_tag, duration_s);
}

#[test]
fn the_terminal_ui_shows_the_stack_and_quits_on_q_leaving_the_run_unaffected() {
    let tmux = Tmux::start();
    let _stack = stack_lock();
    let tmp = TempDir::new("monitor-tui");
    let out = tmp.join("run");
    let duration_s = 8.0;
    let running = spawn_supervisor(&tmp, "run", run_args(&out, "realtime", duration_s, &[]), timeout_for(duration_s));
    let _group = GroupGuard(running.pid());
    let status = wait_until_running(&tmp, &out, Duration::from_secs(15));
    let run_tag = status["run_tag"].as_str().expect("run_tag").to_string();

    let session = "monitor";
    let stderr = tmp.join("tui.stderr");
    let shell = format!("'{}' monitor '{}' 2>'{}'", supervisor_bin().display(), out.display(), stderr.display());
    let started = tmux.command(&["new-session", "-d", "-s", session, "-x", "160", "-y", "50", &shell]);
    assert!(started.status.success(), "tmux new-session: {}", String::from_utf8_lossy(&started.stderr));
    let until = Instant::now() + Duration::from_secs(10);
    let screen = loop {
        let screen = tmux.capture(session);
        let children_shown = ["plant", "observer", "controller"]
            .iter()
            .all(|name| screen.lines().any(|l| l.contains(name) && l.contains("running")));
        if screen.contains(&format!("run {run_tag}")) && screen.contains("state running") && children_shown {
            break screen;
        }
        assert!(
            Instant::now() < until && tmux.has_session(session),
            "the monitor's screen did not show the run and its children within 10 s:\n{screen}\n--- stderr\n{}",
            std::fs::read_to_string(&stderr).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(screen.contains("controller apptmc") && screen.contains("mode realtime"), "{screen}");

    tmux.quit_with_q(session);
    let monitor_errors = std::fs::read_to_string(&stderr).unwrap_or_default();
    assert!(monitor_errors.trim().is_empty(), "the monitor said:\n{monitor_errors}");

    // The stack went on to its end, every cycle recorded, as without a monitor.
    let finished = running.finish();
    finished.assert_success();
    let run = StackRun { out: RunOutput::read(&out), finished };
    assert_clean_run_end(&run, &run_tag, duration_s);
}

#[test]
fn a_run_on_a_terminal_shows_its_live_line() {
    let tmux = Tmux::start();
    let _stack = stack_lock();
    let tmp = TempDir::new("live-line");
    let out = tmp.join("run");
    let duration_s = 5.0;
    let args = run_args(&out, "realtime", duration_s, &[]).iter().map(|a| format!("'{a}'")).collect::<Vec<_>>();
    let exit = tmp.join("exit");
    // The run's stdout and stderr are the pane; the shell keeps the pane open after the run for the last look.
    let shell = format!("'{}' {}; echo $? >'{}'; sleep 60", supervisor_bin().display(), args.join(" "), exit.display());
    let session = "live-line";
    let started = tmux.command(&["new-session", "-d", "-s", session, "-x", "160", "-y", "50", &shell]);
    assert!(started.status.success(), "tmux new-session: {}", String::from_utf8_lossy(&started.stderr));
    let until = Instant::now() + timeout_for(duration_s);
    let mut lines_seen = Vec::new();
    while !exit.exists() {
        let screen = tmux.capture(session);
        let live: Vec<&str> = screen.lines().filter(|l| l.contains(" / 5.0 s | e2e p99 (1 s) ")).collect();
        // Redrawn in place: never more than one on screen.
        assert!(live.len() <= 1, "the live line was not redrawn in place:\n{screen}");
        lines_seen.extend(live.iter().map(|l| l.trim().to_string()));
        assert!(Instant::now() < until, "the run did not end:\n{screen}");
        std::thread::sleep(Duration::from_millis(200));
    }
    let code = std::fs::read_to_string(&exit).unwrap_or_default();
    assert_eq!(code.trim(), "0", "the run's exit status\n{}", tmux.capture(session));
    assert!(!lines_seen.is_empty(), "no live line while the run went on:\n{}", tmux.capture(session));
    assert!(
        lines_seen.iter().all(|l| l.contains("| misses ") && l.contains("| holds ")),
        "a live line without misses or holds: {lines_seen:?}"
    );
    let elapsed = |l: &str| l.split(" / ").next().and_then(|e| e.trim().parse::<f64>().ok());
    let first = lines_seen.first().and_then(|l| elapsed(l));
    let last = lines_seen.last().and_then(|l| elapsed(l));
    assert!(first < last, "the elapsed time did not advance: {lines_seen:?}");
    let screen = tmux.capture(session);
    // Cleared before the report, which takes its place.
    assert!(!screen.contains(" | e2e p99 (1 s) "), "the live line was left on screen:\n{screen}");
    assert!(screen.contains("stack run: realtime mode"), "no report after the run:\n{screen}");
}

#[test]
fn monitor_without_a_matching_stack_fails_naming_what_it_looked_for() {
    let tmp = TempDir::new("monitor-bad");
    // (arguments after `supervisor`, a substring stderr must hold).
    let cases: [(&[&str], &str); 4] = [
        (&["monitor", "no-such-run"], "no running stack matches no-such-run"),
        (&["monitor", "no-such-run", "--once", "--json"], "no running stack matches no-such-run"),
        (&["monitor", "/no/such/folder", "--once"], "no running stack matches /no/such/folder"),
        (&["monitor", "--once", "--timeout", "0"], "--timeout 0"),
    ];
    for (idx, (args, expected)) in cases.into_iter().enumerate() {
        let finished = run_supervisor(&tmp, &format!("bad-{idx}"), args, Duration::from_secs(20));
        assert_eq!(finished.status.code(), Some(2), "{args:?}: exit status\n{}", finished.stderr);
        assert!(finished.stderr.contains(expected), "{args:?}: stderr does not say {expected:?}:\n{}", finished.stderr);
        assert!(finished.stdout.is_empty(), "{args:?}: printed {:?}", finished.stdout);
    }
}
