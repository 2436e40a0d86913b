//! A bad command line or scenario file fails before anything is launched, with a non-zero exit and a message
//! that names the problem.

use std::time::Duration;

use serde_json::Value;

use crate::support::{assert_no_residue, fixture, run_supervisor, stack_lock, TempDir};

/// What a case passes: plain arguments, or a fixture scenario file.
enum Arg {
    Text(&'static str),
    Fixture(&'static str),
}
use Arg::{Fixture, Text};

#[test]
fn bad_command_lines_and_scenarios_fail_naming_the_problem() {
    // (arguments after `supervisor`, a substring stderr must hold). `--out` is added to each.
    let cases: Vec<(Vec<Arg>, &str)> = vec![
        (vec![Text("run"), Text("--inject"), Text("kill-controller@1s")], "missing ':'"),
        (vec![Text("run"), Text("--inject"), Text("boom:controller@1s")], "unknown kind \"boom\""),
        (vec![Text("run"), Text("--inject"), Text("kill:supervisor@1s")], "unknown target \"supervisor\""),
        (vec![Text("run"), Text("--inject"), Text("kill:controller@1")], "\"1\" is not a duration"),
        (
            vec![Text("run"), Text("--duration"), Text("1"), Text("--inject"), Text("kill:controller@99s")],
            "outside the run",
        ),
        (vec![Text("run"), Text("--inject"), Text("kill:controller@0s")], "outside the run"),
        (vec![Text("run"), Text("--inject"), Text("stall:observer@1s")], "stall and late need +DURATION"),
        (vec![Text("run"), Text("--inject"), Text("stall:observer@1s+soon")], "duration \"soon\""),
        (vec![Text("run"), Text("--inject"), Text("nan:controller@1s+2ms")], "kill and nan take no duration"),
        (vec![Text("run"), Text("--inject"), Text("late:controller@1s+0us")], "the duration must be positive"),
        (vec![Text("run"), Text("--inject"), Text("late:plant@1s+200us")], "the plant is the clock"),
        (
            vec![Text("run"), Text("--duration"), Text("190")],
            "scenario cannot be run: the reference comes too close to a singularity at t = 84.6",
        ),
        (
            vec![Text("offline"), Text("--duration"), Text("190")],
            "scenario cannot be run: the reference comes too close to a singularity",
        ),
        (
            vec![Text("run"), Text("--mode"), Text("lockstep"), Text("--inject"), Text("kill:controller@1s")],
            "kill and stall need --mode realtime",
        ),
        (vec![Text("run"), Text("--scenario"), Fixture("unknown_key.toml")], "run.durration"),
        (vec![Text("run"), Text("--scenario"), Fixture("unknown_section.toml")], "unknown field `gains`"),
        (
            vec![Text("run"), Text("--scenario"), Fixture("negative_duration.toml")],
            "`run.duration` = -3: must be positive",
        ),
        (vec![Text("run"), Text("--scenario"), Fixture("wrong_type.toml")], "policy.max_restarts"),
        (vec![Text("run"), Text("--scenario"), Fixture("band_inverted.toml")], "ppf.upper_initial"),
        (vec![Text("run"), Text("--scenario"), Fixture("unknown_preset.toml")], "unknown preset `fancy`"),
        (vec![Text("run"), Text("--scenario"), Text("/nonexistent/scenario.toml")], "/nonexistent/scenario.toml"),
        (vec![Text("run"), Text("--duration"), Text("-1")], "`--duration` = -1: must be positive"),
        (vec![Text("run"), Text("--duration"), Text("0")], "`--duration` = 0: must be positive"),
        (vec![Text("run"), Text("--duration"), Text("nan")], "must be a finite number"),
        (vec![Text("run"), Text("--duration"), Text("soon")], "invalid value 'soon' for '--duration"),
        (vec![Text("run"), Text("--mode"), Text("fast")], "invalid value 'fast' for '--mode"),
        (vec![Text("run"), Text("--preset"), Text("fancy")], "invalid value 'fancy' for '--preset"),
        (vec![Text("run"), Text("--controller"), Text("pid")], "invalid value 'pid' for '--controller"),
        (vec![Text("run"), Text("--observer"), Text("kalman")], "invalid value 'kalman' for '--observer"),
        (vec![Text("offline"), Text("--duration"), Text("-1")], "`--duration` = -1: must be positive"),
        (vec![Text("run"), Text("--scenario"), Fixture("pre_wake_too_long.toml")], "`stack.plant_pre_wake_us` = 600"),
        (vec![Text("bench"), Text("--rounds"), Text("0")], "0 is not in 1..=100"),
        (vec![Text("chaos"), Text("--rate"), Text("fast")], "--rate fast: give faults per minute"),
        (vec![Text("chaos"), Text("--rate"), Text("1000/min")], "--rate 1000/min"),
        (vec![Text("chaos"), Text("--duration"), Text("3")], "--duration 3: a chaos run needs at least"),
        (vec![Text("chaos"), Text("--targets"), Text("plant,arm")], "--targets \"plant,arm\""),
        (vec![Text("chaos"), Text("--kinds"), Text("kill,boom")], "--kinds \"kill,boom\""),
        (
            vec![Text("chaos"), Text("--kinds"), Text("late"), Text("--targets"), Text("plant")],
            "the plant is the clock and takes no late",
        ),
        (vec![Text("chaos"), Text("--max-error"), Text("0")], "--max-error 0"),
        (
            vec![Text("chaos"), Text("--duration"), Text("10"), Text("--hostile"), Text("3")],
            "--hostile 3: 3 windows of 3 s do not fit a run of 10 s",
        ),
        (vec![Text("run"), Text("--inject"), Text("hostile@2s")], "hostile needs +DURATION"),
        (
            vec![Text("run"), Text("--mode"), Text("lockstep"), Text("--inject"), Text("hostile@2s+1s")],
            "--inject hostile: needs --mode realtime",
        ),
        (vec![Text("bench"), Text("--duration"), Text("2"), Text("--rounds"), Text("4")], "slice would be under 1 s"),
    ];
    let tmp = TempDir::new("command-line");
    for (idx, (args, expected)) in cases.into_iter().enumerate() {
        let out = tmp.join(&format!("out-{idx}"));
        let mut argv: Vec<String> = args
            .iter()
            .map(|a| match a {
                Text(text) => text.to_string(),
                Fixture(name) => fixture(name).display().to_string(),
            })
            .collect();
        argv.extend(["--out".to_string(), out.display().to_string()]);
        let shown = argv.join(" ");
        let finished = run_supervisor(&tmp, &format!("case-{idx}"), &argv, Duration::from_secs(30));
        assert!(!finished.status.success(), "supervisor {shown}: exited 0\n{}", finished.stdout);
        assert!(
            finished.stderr.contains(expected),
            "supervisor {shown}: stderr does not name the problem ({expected:?}):\n{}",
            finished.stderr
        );
        assert!(!out.join("telemetry.csv").exists(), "supervisor {shown}: a run was written");
        assert_no_residue(&shown, finished.pid);
    }
}

/// The items `supervisor doctor` checks, in the order it reports them.
const DOCTOR_ITEMS: [&str; 17] = [
    "preemption",
    "rt_throttling",
    "rlimit_rtprio",
    "rlimit_memlock",
    "sched_fifo",
    "mlockall",
    "pinning",
    "cpu_governor",
    "smt",
    "isolated_cores",
    "clocksource",
    "virtualisation",
    "steal_time",
    "irqbalance",
    "transparent_hugepages",
    "timer_latency",
    "interruptions",
];

#[test]
fn doctor_reports_every_item_and_exits_1_exactly_when_one_fails() {
    // The probe runs at SCHED_FIFO on the stack's core: not beside a stack.
    let _stack = stack_lock();
    let tmp = TempDir::new("doctor");
    let finished =
        run_supervisor(&tmp, "doctor-json", ["doctor", "--json", "--probe-seconds", "1"], Duration::from_secs(60));
    let report: Value = serde_json::from_str(&finished.stdout).unwrap_or_else(|e| {
        panic!("doctor --json: not one JSON document ({e}):\n{}\n{}", finished.stdout, finished.stderr)
    });
    let items = report["items"].as_array().expect("items");
    let names: Vec<&str> = items.iter().map(|item| item["name"].as_str().expect("an item's name")).collect();
    assert_eq!(names, DOCTOR_ITEMS, "the items, in order");
    let mut counts = [0u64; 3];
    for item in items {
        let verdict = item["verdict"].as_str().unwrap_or("");
        let index = ["PASS", "WARN", "FAIL"].iter().position(|v| *v == verdict);
        let index = index.unwrap_or_else(|| panic!("{}: verdict {verdict:?}", item["name"]));
        counts[index] += 1;
        assert!(item["found"].as_str().is_some_and(|f| !f.is_empty()), "{item}: no `found`");
        assert_eq!(item["fix"].is_null(), verdict == "PASS", "{item}: a fix exactly when not PASS");
    }
    let reported = ["pass", "warn", "fail"].map(|key| report["counts"][key].as_u64().expect("a count"));
    assert_eq!(reported, counts, "the counts");
    assert_eq!(reported.iter().sum::<u64>(), items.len() as u64);
    let probe = &report["probe"];
    let wakeups = probe["wakeups"].as_u64().expect("the probe's wake-ups");
    assert!(wakeups > 0, "{probe}");
    let [p50, p99, max] = ["p50_us", "p99_us", "max_us"].map(|key| probe[key].as_f64().expect("a percentile"));
    assert!(p50 <= p99 && p99 <= max, "{probe}");
    let interruptions = &report["interruptions"];
    let gaps = interruptions["gaps"].as_u64().expect("the interruptions probe's gaps");
    let other = interruptions["other_gaps"].as_u64().expect("its gaps of no periodic source");
    let periodic = interruptions["periodic"].as_array().expect("its periodic sources");
    let in_sources: u64 = periodic.iter().map(|s| s["count"].as_u64().expect("a source's count")).sum();
    assert_eq!(in_sources + other, gaps, "every gap in one source or among the others: {interruptions}");
    let expected = if counts[2] > 0 { 1 } else { 0 };
    assert_eq!(finished.status.code(), Some(expected), "{} FAIL items\n{}", counts[2], finished.stderr);

    // The table, without the probe: the same items but the probe's, and the counts as the last line.
    let finished = run_supervisor(&tmp, "doctor-text", ["doctor", "--probe-seconds", "0"], Duration::from_secs(30));
    let lines: Vec<&str> = finished.stdout.lines().collect();
    let rows: Vec<&str> =
        lines.iter().filter_map(|l| l.split_whitespace().next()).filter(|w| DOCTOR_ITEMS.contains(w)).collect();
    assert_eq!(rows, DOCTOR_ITEMS[..15], "the table's items\n{}", finished.stdout);
    let last = lines.last().copied().unwrap_or("");
    let numbers: Vec<u64> = last
        .strip_prefix("doctor: ")
        .unwrap_or_else(|| panic!("last line {last:?}"))
        .split(", ")
        .map(|part| part.split(' ').next().and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("{last:?}")))
        .collect();
    assert!(last.ends_with(" FAIL") && last.contains(" PASS, ") && last.contains(" WARN, "), "{last:?}");
    assert_eq!(numbers.iter().sum::<u64>(), 15, "{last:?}");
    assert_eq!(finished.status.code(), Some(if numbers[2] > 0 { 1 } else { 0 }), "{}", finished.stdout);
}

#[test]
fn doctor_refuses_a_bad_probe_duration_and_documents_its_exit_status() {
    let tmp = TempDir::new("doctor-flags");
    let cases: [(&[&str], &str); 3] = [
        (
            &["doctor", "--probe-seconds", "-1"],
            "invalid value '-1' for '--probe-seconds <S>': must be between 0 and 3600",
        ),
        (&["doctor", "--probe-seconds", "abc"], "invalid value 'abc' for '--probe-seconds <S>': `abc` is not a number"),
        (&["doctor", "--probe-seconds", "7200"], "must be between 0 and 3600 s"),
    ];
    for (idx, (args, expected)) in cases.into_iter().enumerate() {
        let finished = run_supervisor(&tmp, &format!("doctor-bad-{idx}"), args, Duration::from_secs(30));
        assert_eq!(finished.status.code(), Some(2), "{args:?}: exit status\n{}", finished.stderr);
        assert!(finished.stderr.contains(expected), "{args:?}: stderr does not say {expected:?}:\n{}", finished.stderr);
        assert!(finished.stdout.is_empty(), "{args:?}: printed a report:\n{}", finished.stdout);
    }
    let help = run_supervisor(&tmp, "doctor-help", ["doctor", "--help"], Duration::from_secs(30));
    help.assert_success();
    assert!(help.stdout.contains("Exit status: 0 unless an item is FAIL, 1 if one is"), "{}", help.stdout);
}

/// `supervisor unit` prints a service unit that runs the stack until stopped, stops it with SIGINT and lets it
/// use SCHED_FIFO and mlockall; systemd accepts it where systemd-analyze exists. A user that does not exist, or
/// a relative folder, is refused by name.
#[test]
fn the_service_unit_names_the_stack_and_verifies() {
    let tmp = TempDir::new("unit");
    let args = ["unit", "--scenario", "panda", "--user", "root", "--dir", "/var/lib/robot-stack-test"];
    let finished = run_supervisor(&tmp, "unit", args, Duration::from_secs(20));
    finished.assert_success();
    let unit = &finished.stdout;
    let supervisor = crate::support::supervisor_bin();
    let supervisor = std::fs::canonicalize(&supervisor).unwrap_or(supervisor);
    for expected in [
        format!("ExecStart={} run --scenario panda --duration inf\n", supervisor.display()),
        "KillSignal=SIGINT\n".into(),
        "LimitRTPRIO=83\n".into(),
        "LimitMEMLOCK=infinity\n".into(),
        "User=root\n".into(),
        "WorkingDirectory=/var/lib/robot-stack-test\n".into(),
        "StateDirectory=robot-stack-test\n".into(),
        "CPUAffinity=".into(),
        "Restart=on-failure\n".into(),
    ] {
        assert!(unit.contains(&expected), "{expected:?} missing from the unit:\n{unit}");
    }
    let path = tmp.join("robot-stack.service");
    std::fs::write(&path, unit).expect("writing the unit");
    if std::process::Command::new("systemd-analyze").arg("--version").output().is_ok_and(|o| o.status.success()) {
        let verify = std::process::Command::new("systemd-analyze").arg("verify").arg(&path).output().expect("verify");
        let said = String::from_utf8_lossy(&verify.stderr);
        assert!(verify.status.success(), "systemd-analyze verify refused the unit: {said}\n{unit}");
        assert!(!said.contains("robot-stack.service:"), "systemd-analyze verify found fault with the unit: {said}");
    }
    for (args, expected) in [
        (vec!["unit", "--user", "no-such-user-here"], "--user \"no-such-user-here\": no such user"),
        (vec!["unit", "--dir", "runs"], "--dir runs: an absolute path"),
        (vec!["unit", "--scenario", "no-such-scenario"], "no-such-scenario"),
    ] {
        let finished = run_supervisor(&tmp, "unit-bad", &args, Duration::from_secs(20));
        assert!(!finished.status.success(), "{args:?}");
        assert!(finished.stderr.contains(expected), "{args:?}: {}", finished.stderr);
    }
}
