//! A fault survived: runs the real multi-process stack (`supervisor run`) in realtime for 3 s, kills the
//! controller process at 1 s, and reads what the run wrote (summary.json, telemetry.csv) to show what the
//! supervisor did about it: the gate held the arm from the cycle of the kill on, the controller was restarted
//! from its checkpoint, control resumed, and no cycle was lost.
//!
//! Needs the stack's binaries beside this example's: `cargo build --release --workspace`, then
//! `cargo run --release -p examples --example injected_fault [-- --out DIR]` (with `--out` the run folder is
//! kept; otherwise a temporary one is used, and removed if the checks pass).
//!
//! Exits 1 if the arm was not held in the cycle of the kill, control did not resume, or any cycle was lost.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

const INJECTION: &str = "kill:controller@1s";
const DURATION_S: &str = "3";
/// The paper preset's cycle: 1 kHz.
const PERIOD_MS: f64 = 1.0;
/// The sources in telemetry.csv that mean the hold torque (of the gate, or of the plant's own watchdog).
const HOLDS: [&str; 4] = ["hold_deadline", "hold_invalid", "hold_latched", "plant_watchdog"];
/// The scenario: the paper preset, except for the policy's answer to a command that misses its deadline. The
/// preset repeats the last command then (a drive's zero-order hold of one lost packet) until the supervisor has
/// seen the process die and latches the hold, so the cycle of a kill may get the last command again. Here it
/// gets the hold torque at once.
const SCENARIO: &str = "preset = \"paper\"\n[policy]\nrepeat_last_on_miss = false\n";
/// Far more than a 3 s run takes; past it the supervisor is killed.
const TIMEOUT: Duration = Duration::from_secs(120);

/// The `supervisor` binary: target/<profile>/supervisor, two levels above target/<profile>/examples/<this>.
fn supervisor_binary() -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("finding this executable: {e}"))?;
    let dir = exe.parent().and_then(Path::parent).ok_or("this executable has no target/<profile> folder")?;
    // `supervisor run` launches the three children from its own folder.
    for name in ["supervisor", "plant-proc", "observer-proc", "controller-proc"] {
        if !dir.join(name).is_file() {
            return Err(format!(
                "{} is not built: run `cargo build --release --workspace` first",
                dir.join(name).display()
            ));
        }
    }
    Ok(dir.join("supervisor"))
}

/// Runs the stack; its output goes to `log` (it prints a table of latencies that is not the point here).
fn run_supervisor(folder: &Path) -> Result<(), String> {
    let (scenario, log) = (folder.join("scenario.toml"), folder.join("supervisor.log"));
    std::fs::write(&scenario, SCENARIO).map_err(|e| format!("writing {}: {e}", scenario.display()))?;
    let log_file = File::create(&log).map_err(|e| format!("creating {}: {e}", log.display()))?;
    let mut child = Command::new(supervisor_binary()?)
        .args(["run", "--mode", "realtime", "--duration", DURATION_S, "--inject", INJECTION])
        .arg("--scenario")
        .arg(&scenario)
        .arg("--out")
        .arg(folder.join("run"))
        .stdin(Stdio::null())
        .stdout(log_file.try_clone().map_err(|e| e.to_string())?)
        .stderr(log_file)
        .spawn()
        .map_err(|e| format!("starting supervisor: {e}"))?;
    let started = Instant::now();
    let status = loop {
        match child.try_wait().map_err(|e| format!("waiting for supervisor: {e}"))? {
            Some(status) => break status,
            // The children die with the supervisor (they ask the kernel for that).
            None if started.elapsed() > TIMEOUT => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!("supervisor still running after {TIMEOUT:?}; killed it (see {})", log.display()));
            }
            None => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    println!("supervisor run (pid {}): {status}", child.id());
    if !status.success() {
        return Err(format!("supervisor exited with {status}; see {}", log.display()));
    }
    Ok(())
}

/// The command source the arm got in each cycle from `first_seq` on, from the run's telemetry.csv (one row per
/// cycle; `source` is what the plant applied).
fn sources_from(telemetry: &str, first_seq: u64) -> Result<Vec<(u64, String)>, String> {
    let mut lines = telemetry.lines();
    let header: Vec<&str> = lines.next().ok_or("telemetry.csv is empty")?.split(',').collect();
    let column = |name: &str| header.iter().position(|c| *c == name).ok_or(format!("telemetry.csv has no {name}"));
    let (seq_at, source_at) = (column("seq")?, column("source")?);
    let mut sources = Vec::new();
    for line in lines {
        let fields: Vec<&str> = line.split(',').collect();
        let seq: u64 = fields.get(seq_at).and_then(|f| f.parse().ok()).ok_or(format!("bad row {line:?}"))?;
        if seq >= first_seq {
            sources.push((seq, fields.get(source_at).unwrap_or(&"").to_string()));
        }
    }
    Ok(sources)
}

/// Prints the fault episode of summary.json and checks it against the per-cycle record; returns what went
/// wrong, if anything.
fn report(summary: &Value, telemetry: &str) -> Result<Vec<String>, String> {
    let fault = summary["faults"].get(0).ok_or("summary.json lists no fault")?;
    let number = |key: &str| fault[key].as_f64();
    let shown = |key: &str, unit: &str| number(key).map_or("never".to_string(), |v| format!("{v:.1} {unit}"));
    let lost_cycles = summary["lost_cycles"].as_u64().ok_or("summary.json has no lost_cycles")?;
    let at_s = number("at_s").ok_or("the fault has no at_s")?;
    println!("fault {}:{} at {at_s} s", fault["kind"].as_str().unwrap_or("?"), fault["target"].as_str().unwrap_or("?"));
    println!(
        "  detected             {} after the kill (the first cycle without the controller's torque)",
        shown("detect_us", "us")
    );
    println!("  hold torque applied  {} after the kill", shown("hold_us", "us"));
    println!("  controller restarted {} after the kill", shown("restart_ms", "ms"));
    println!("  control resumed      {} after the kill", shown("resume_ms", "ms"));
    println!("  held cycles          {}", fault["hold_cycles"]);
    println!("  largest error        {:.3e} rad (kill to resume)", number("max_error_rad").unwrap_or(f64::NAN));
    println!("  lost cycles          {lost_cycles}");
    println!("  restarts             {}", summary["restarts"]["controller"]);

    // The kill lands in cycle k = at_s / dt (the supervisor kills once that cycle has begun). The cycle of the
    // kill is the first from k on without the controller's torque: no command can come from a dead process.
    // Held in it means that this very cycle already got the hold torque.
    let sources = sources_from(telemetry, (at_s * 1e3 / PERIOD_MS).round() as u64)?;
    let shown_cycles: Vec<String> = sources.iter().take(4).map(|(seq, source)| format!("{seq} {source}")).collect();
    println!("  cycles from the kill {}", shown_cycles.join(", "));
    let first_missed = sources.iter().find(|(_, source)| source != "controller");
    let held = first_missed.is_some_and(|(_, source)| HOLDS.contains(&source.as_str()));
    println!("held in the cycle of the kill: {}", if held { "yes" } else { "no" });
    let mut failures = Vec::new();
    if !held {
        failures.push(format!("the cycle of the kill got {first_missed:?}, not the hold torque"));
    }
    if lost_cycles != 0 {
        failures.push(format!("{lost_cycles} cycles were lost"));
    }
    if number("resume_ms").is_none() {
        failures.push("control never resumed".to_string());
    }
    Ok(failures)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let kept = match args.as_slice() {
        [] => None,
        [flag, dir] if flag == "--out" => Some(PathBuf::from(dir)),
        _ => {
            eprintln!("injected_fault: bad arguments {args:?}\nusage: injected_fault [--out DIR]");
            std::process::exit(2);
        }
    };
    // Without --out: a fresh folder of its own, so that parallel runs never share one.
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.subsec_nanos());
    let folder = kept
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("injected-fault-{}-{nanos:x}", std::process::id())));
    let result = std::fs::create_dir_all(&folder)
        .map_err(|e| format!("creating {}: {e}", folder.display()))
        .and_then(|()| run_supervisor(&folder))
        .and_then(|()| {
            let read = |name: &str| {
                let path = folder.join("run").join(name);
                std::fs::read_to_string(&path).map_err(|e| format!("reading {}: {e}", path.display()))
            };
            let summary: Value =
                serde_json::from_str(&read("summary.json")?).map_err(|e| format!("summary.json: {e}"))?;
            report(&summary, &read("telemetry.csv")?)
        });
    let failures = result.unwrap_or_else(|message| vec![message]);
    if !failures.is_empty() {
        eprintln!("injected_fault: {}; the run's folder is {}", failures.join("; "), folder.display());
        std::process::exit(1);
    }
    if kept.is_none() {
        let _ = std::fs::remove_dir_all(&folder);
    }
}
