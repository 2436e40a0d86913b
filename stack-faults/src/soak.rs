//! `supervisor bench --soak 30m`: one long realtime run of a periodic trajectory, until stopped (`--duration inf`)
//! and stopped with SIGINT after the soak's length, with the resident memory of the supervisor and of each child
//! sampled from /proc every few seconds. Reports each process's RSS over time and its growth from the end of the
//! first minute (once the record's buffers have filled) to the end, how long the run took to exit after SIGINT,
//! and whether it recorded every cycle it ticked.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::json;

/// The processes of a stack run, by their role (the bridge only with `--zenoh`).
const ROLES: [&str; 5] = ["supervisor", "plant-proc", "observer-proc", "controller-proc", "stack-bridge"];

/// Growth of the resident set between minute 1 and the end that the soak accepts (KiB).
pub const GROWTH_TARGET_KIB: u64 = 8 * 1024;

/// What the soak is asked for.
#[derive(Debug, Clone)]
pub struct SoakOptions {
    pub duration_s: f64,
    /// The scenario `supervisor run` gets (a periodic trajectory; default: the shipped `panda`).
    pub scenario: String,
    pub out_dir: PathBuf,
    /// Seconds between samples.
    pub every_s: f64,
    /// Extra arguments of `supervisor run` (e.g. `--zenoh ENDPOINT`).
    pub run_args: Vec<String>,
}

/// Why the soak could not run or report.
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    #[error("--soak {0}: give a duration of at least 2m, like 30m, 1h or 600s")]
    Duration(String),
    #[error("starting `supervisor run`: {0}")]
    Spawn(#[source] std::io::Error),
    #[error("this executable: {0}")]
    CurrentExe(#[source] std::io::Error),
    #[error("writing {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the run exited with {status}; see {}", log.display())]
    RunFailed { status: std::process::ExitStatus, log: PathBuf },
    #[error("the run ended by itself after {after_s:.0} s, before the soak stopped it; see {}", log.display())]
    EndedEarly { after_s: f64, log: PathBuf },
    #[error("reading the run's summary {}: {reason}", path.display())]
    Summary { path: PathBuf, reason: String },
}

/// Parses `30m`, `1h`, `600s`.
pub fn parse_soak_duration(text: &str) -> Result<f64, SoakError> {
    let error = || SoakError::Duration(text.to_owned());
    let (number, factor) = if let Some(n) = text.strip_suffix('h') {
        (n, 3600.0)
    } else if let Some(n) = text.strip_suffix('m') {
        (n, 60.0)
    } else if let Some(n) = text.strip_suffix('s') {
        (n, 1.0)
    } else {
        return Err(error());
    };
    let seconds = number.parse::<f64>().map_err(|_| error())? * factor;
    if !(seconds.is_finite() && seconds >= 120.0) {
        return Err(error());
    }
    Ok(seconds)
}

/// The resident set of `pid` (KiB), from /proc/<pid>/status.
fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The direct children of `pid` with their executable's file name: those of every thread (the supervisor
/// spawns the children from its main thread, restarts them from its warden thread and runs the bridge from a
/// thread of its own, and /proc lists a child under the thread that forked it).
fn children_of(pid: u32) -> Vec<(u32, String)> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return Vec::new() };
    tasks
        .flatten()
        .filter_map(|task| std::fs::read_to_string(task.path().join("children")).ok())
        .flat_map(|text| text.split_whitespace().filter_map(|c| c.parse::<u32>().ok()).collect::<Vec<_>>())
        .map(|child| {
            let name = std::fs::read_link(format!("/proc/{child}/exe"))
                .ok()
                .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
                .unwrap_or_default();
            (child, name)
        })
        .collect()
}

/// One sample: seconds since the run's start, and per role (pid, RSS in KiB) if the process was there.
struct Sample {
    t_s: f64,
    rss: [Option<(u32, u64)>; 5],
}

/// Runs the soak and prints its table; returns whether every process stayed under the growth target.
pub fn soak(options: &SoakOptions) -> Result<bool, SoakError> {
    let exe = std::env::current_exe().map_err(SoakError::CurrentExe)?;
    let run_dir = options.out_dir.join("run");
    let log = options.out_dir.join("run.log");
    let log_file = std::fs::File::create(&log).map_err(|source| SoakError::Write { path: log.clone(), source })?;
    let err_file = log_file.try_clone().map_err(|source| SoakError::Write { path: log.clone(), source })?;
    let mut child = Command::new(exe)
        .args(["run", "--scenario", &options.scenario, "--duration", "inf", "--out"])
        .arg(&run_dir)
        .args(&options.run_args)
        .stdin(Stdio::null())
        .stdout(log_file)
        .stderr(err_file)
        .spawn()
        .map_err(SoakError::Spawn)?;
    let started = Instant::now();
    let pid = child.id();
    let mut samples = Vec::new();
    let mut stopped_at: Option<Instant> = None;
    let mut next_sample = started;
    let status = loop {
        if let Ok(Some(status)) = child.try_wait() {
            break status;
        }
        if stopped_at.is_none() && started.elapsed().as_secs_f64() >= options.duration_s {
            // SAFETY: kill with the pid of the child this function spawned and has not reaped.
            unsafe {
                libc::kill(pid as libc::pid_t, libc::SIGINT);
            }
            stopped_at = Some(Instant::now());
        }
        // After SIGINT the exit is polled closely, to time the shutdown.
        if stopped_at.is_some() || Instant::now() < next_sample {
            std::thread::sleep(Duration::from_millis(5));
            continue;
        }
        next_sample += Duration::from_secs_f64(options.every_s);
        let mut rss = [None; 5];
        rss[0] = rss_kib(pid).map(|kib| (pid, kib));
        for (child_pid, name) in children_of(pid) {
            if let Some(role) = ROLES.iter().position(|r| *r == name) {
                rss[role] = rss_kib(child_pid).map(|kib| (child_pid, kib));
            }
        }
        samples.push(Sample { t_s: started.elapsed().as_secs_f64(), rss });
    };
    let Some(stopped_at) = stopped_at else {
        return Err(SoakError::EndedEarly { after_s: started.elapsed().as_secs_f64(), log });
    };
    let shutdown_s = stopped_at.elapsed().as_secs_f64();
    if !status.success() {
        return Err(SoakError::RunFailed { status, log });
    }
    let record = RecordCheck::read(&run_dir.join("summary.json"))?;
    write_samples(&options.out_dir.join("rss.csv"), &samples)?;
    let (lines, pass, report) = table(&samples, options.duration_s);
    for line in &lines {
        println!("{line}");
    }
    println!("shutdown: {:.3} s from SIGINT to the supervisor's exit", shutdown_s);
    println!(
        "record: {} of {} cycles ticked recorded ({} lost, {} telemetry overflow), {} deadline misses: {}",
        record.records,
        record.cycles_expected,
        record.lost_cycles,
        record.telemetry_overflow,
        record.deadline_misses,
        if record.complete() { "every cycle" } else { "INCOMPLETE" }
    );
    let pass = pass && record.complete();
    let summary = json!({
        "duration_s": options.duration_s,
        "scenario": options.scenario,
        "growth_target_kib": GROWTH_TARGET_KIB,
        "pass": pass,
        "processes": report,
        "shutdown_s": shutdown_s,
        "records": record.records,
        "cycles_expected": record.cycles_expected,
        "lost_cycles": record.lost_cycles,
        "telemetry_overflow": record.telemetry_overflow,
        "deadline_misses": record.deadline_misses,
        "run_dir": run_dir.display().to_string(),
    });
    let path = options.out_dir.join("soak.json");
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    std::fs::write(&path, text + "\n").map_err(|source| SoakError::Write { path: path.clone(), source })?;
    println!("wrote {} (rss.csv, soak.json, run/, run.log)", options.out_dir.display());
    Ok(pass)
}

/// What the run's summary says of its record.
struct RecordCheck {
    records: u64,
    cycles_expected: u64,
    lost_cycles: u64,
    telemetry_overflow: u64,
    deadline_misses: u64,
}

impl RecordCheck {
    fn read(path: &Path) -> Result<Self, SoakError> {
        let error = |reason: String| SoakError::Summary { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| error(e.to_string()))?;
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| error(e.to_string()))?;
        let count = |key: &str| value[key].as_u64().ok_or_else(|| error(format!("no count `{key}`")));
        Ok(Self {
            records: count("records")?,
            cycles_expected: count("cycles_expected")?,
            lost_cycles: count("lost_cycles")?,
            telemetry_overflow: count("telemetry_overflow")?,
            deadline_misses: count("deadline_misses")?,
        })
    }

    /// Every cycle ticked is in the record: a deadline miss is a recorded (held) cycle, not a lost one.
    fn complete(&self) -> bool {
        self.records == self.cycles_expected && self.lost_cycles == 0 && self.telemetry_overflow == 0
    }
}

fn write_samples(path: &Path, samples: &[Sample]) -> Result<(), SoakError> {
    let write = || -> std::io::Result<()> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(out, "t_s,process,pid,rss_kib")?;
        for sample in samples {
            for (role, entry) in ROLES.iter().zip(sample.rss) {
                if let Some((pid, kib)) = entry {
                    writeln!(out, "{:.1},{role},{pid},{kib}", sample.t_s)?;
                }
            }
        }
        out.flush()
    };
    write().map_err(|source| SoakError::Write { path: path.to_path_buf(), source })
}

/// The RSS of each process at the marks of the run, and its growth from minute 1 to the end.
fn table(samples: &[Sample], duration_s: f64) -> (Vec<String>, bool, serde_json::Value) {
    let marks: Vec<f64> = std::iter::once(60.0)
        .chain((1..=6).map(|i| duration_s * f64::from(i) / 6.0))
        .filter(|m| *m <= duration_s)
        .collect();
    // The last sample at or before a mark, of the process that was there then.
    let at = |role: usize, t: f64| samples.iter().rev().find(|s| s.t_s <= t + 1e-6).and_then(|s| s.rss[role]);
    let mut lines = vec![format!(
        "RSS (MiB)        {}   growth from 1 min",
        marks.iter().map(|m| format!("{:>8}", format!("{:.0} s", m))).collect::<String>()
    )];
    let mut pass = true;
    let mut report = serde_json::Map::new();
    for (role, name) in ROLES.iter().enumerate() {
        let values: Vec<Option<(u32, u64)>> = marks.iter().map(|m| at(role, *m)).collect();
        let first = values.first().copied().flatten();
        let last = samples.iter().rev().find_map(|s| s.rss[role]);
        let restarted = first.zip(last).is_some_and(|(a, b)| a.0 != b.0);
        let growth = first.zip(last).map(|(a, b)| b.1 as i64 - a.1 as i64);
        let optional = *name == "stack-bridge" && first.is_none() && last.is_none();
        if optional {
            continue;
        }
        let ok = growth.is_some_and(|g| g < GROWTH_TARGET_KIB as i64);
        pass &= ok;
        let cells: String = values
            .iter()
            .map(|v| format!("{:>8}", v.map_or("-".into(), |(_, kib)| format!("{:.1}", kib as f64 / 1024.0))))
            .collect();
        lines.push(format!(
            "  {name:<15}{cells}   {}{}",
            growth.map_or("-".into(), |g| format!("{:+.2} MiB", g as f64 / 1024.0)),
            if restarted { " (restarted: another pid at the end)" } else { "" }
        ));
        report.insert(
            (*name).to_owned(),
            json!({
                "rss_kib_at": marks.iter().zip(&values).map(|(m, v)| json!({"t_s": m, "rss_kib": v.map(|x| x.1)})).collect::<Vec<_>>(),
                "growth_kib": growth,
                "restarted": restarted,
                "pass": ok,
            }),
        );
    }
    lines.push(format!(
        "memory: {} (every process grew less than {} MiB from minute 1 to the end)",
        if pass { "PASS" } else { "FAIL" },
        GROWTH_TARGET_KIB / 1024
    ));
    (lines, pass, serde_json::Value::Object(report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn soak_durations_parse_and_short_or_bad_ones_are_refused() {
        assert_eq!(parse_soak_duration("30m").ok(), Some(1800.0));
        assert_eq!(parse_soak_duration("1h").ok(), Some(3600.0));
        assert_eq!(parse_soak_duration("600s").ok(), Some(600.0));
        for bad in ["", "30", "1m", "xm", "-5m", "infh"] {
            assert!(parse_soak_duration(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_table_measures_growth_from_minute_one_to_the_end() {
        let samples: Vec<Sample> = (0..=40)
            .map(|i| {
                let t_s = f64::from(i) * 5.0;
                // The supervisor grows by 100 KiB per sample; the plant stays flat.
                Sample { t_s, rss: [Some((1, 1000 + 100 * i as u64)), Some((2, 5000)), None, None, None] }
            })
            .collect();
        let (lines, pass, report) = table(&samples, 200.0);
        assert!(!pass, "an absent process fails: {lines:?}");
        assert_eq!(report["supervisor"]["growth_kib"], json!(2800), "{lines:?}");
        assert_eq!(report["plant-proc"]["growth_kib"], json!(0));
        assert_eq!(report["plant-proc"]["pass"], json!(true));
    }

    #[test]
    fn children_are_found_under_every_thread_of_their_parent() {
        // A child forked by a second thread of this process is listed under that thread only.
        let child = std::thread::spawn(|| Command::new("sleep").arg("5").spawn().expect("sleep")).join().unwrap();
        let mut child = child;
        let found = children_of(std::process::id()).into_iter().any(|(pid, name)| pid == child.id() && name == "sleep");
        let _ = child.kill();
        let _ = child.wait();
        assert!(found, "the child of a second thread was not found");
    }

    #[test]
    fn the_record_is_complete_only_with_every_cycle_ticked_and_none_lost() {
        let dir = std::env::temp_dir().join(format!("soak-record-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("summary.json");
        let write = |records: u64, lost: u64, overflow: u64| {
            let summary = json!({"records": records, "cycles_expected": 1000, "lost_cycles": lost,
                "telemetry_overflow": overflow, "deadline_misses": 7});
            std::fs::write(&path, summary.to_string()).unwrap();
            RecordCheck::read(&path).expect("a summary with every count")
        };
        assert!(write(1000, 0, 0).complete(), "misses are recorded cycles");
        assert!(!write(999, 0, 0).complete());
        assert!(!write(1000, 1, 0).complete());
        assert!(!write(1000, 0, 1).complete());
        std::fs::write(&path, "{}").unwrap();
        let error = RecordCheck::read(&path).err().expect("no counts").to_string();
        assert!(error.contains("no count `records`"), "{error}");
        let _ = std::fs::remove_dir_all(dir);
    }
}
