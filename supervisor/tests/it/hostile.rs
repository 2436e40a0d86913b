//! `--inject hostile@TIME+DURATION`: a process outside the stack publishes forged samples of every kind, and a
//! flood, into every service of a running stack, while the observer is killed and restores. The stack keeps its
//! cycle, drops and counts the forgeries at every receiver, applies no forged torque, and restores the real
//! checkpoint (the replay checks its digest).

use crate::replay::assert_replays_identically;
use crate::support::{run_stack, stack_lock, TempDir};

/// What the injector sends, by forgery (its `Forgery::name`s).
const FORGERIES: [&str; 15] = [
    "other_run",
    "stale",
    "duplicate",
    "next_seq",
    "jump_ahead",
    "max_seq",
    "joint_count",
    "bad_code",
    "nan",
    "infinite",
    "huge",
    "all_zero",
    "corrupt_checkpoint",
    "truncated_checkpoint",
    "flood",
];

/// `(topic, foreign)` of each `dropped samples` line of a child's log.
fn foreign_drops(log: &str) -> Vec<(String, u64)> {
    log.lines()
        .filter_map(|line| {
            let (head, counts) = line.split_once(": dropped samples: ")?;
            let topic = head.split(": ").nth(1)?.to_string();
            let foreign = counts.strip_prefix("foreign ")?.split(' ').next()?.parse().ok()?;
            Some((topic, foreign))
        })
        .collect()
}

#[test]
fn forged_samples_from_outside_are_dropped_and_change_nothing() {
    let _stack = stack_lock();
    let tmp = TempDir::new("hostile");
    let extra = ["--inject", "hostile@1s+3s", "--inject", "kill:observer@2s"].map(String::from);
    let run = run_stack(&tmp, "hostile", "realtime", 6.0, &extra);

    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.dir.join("hostile-1.json")).expect("the injector's report"))
            .expect("hostile-1.json");
    for forgery in FORGERIES {
        let sent: u64 = report["sent"][forgery].as_object().map_or(0, |t| t.values().filter_map(|v| v.as_u64()).sum());
        assert!(sent > 0, "the injector sent no {forgery} sample: {report}");
    }
    for topic in
        ["state", "estimate", "command", "actuator", "fault", "trust", "checkpoint/observer", "restore/observer"]
    {
        assert!(report["sent"]["next_seq"][topic].as_u64().is_some_and(|n| n > 0), "no forgery on {topic}");
    }
    assert!(report["total"].as_u64().is_some_and(|n| n > 5_000), "{report}");
    assert_eq!(report["stopped_early"], serde_json::Value::Bool(false), "the injector lost the run: {report}");
    assert!(report["last_real_seq"].as_u64().is_some_and(|seq| seq >= 3_900), "{report}");

    // The supervisor's receivers dropped them for their origin, before looking at them: nothing reached the
    // gate's checks, and no receiver was blinded by a forged seq.
    assert!(run.count("dropped_foreign") > 1_000, "dropped_foreign {}", run.count("dropped_foreign"));
    for key in ["dropped_malformed", "dropped_future", "dropped_other_run", "invalid_commands", "hold_invalid"] {
        assert_eq!(run.count(key), 0, "{key}");
    }
    // So did every child, on each of its topics; the restarted observer on its restore topic too. The trust topic
    // is the supervisor's alone: a forged trust sample, naming the injector, would have every forgery taken.
    for (child, topics) in [
        ("plant", &["actuator topic", "fault topic", "trust topic"][..]),
        ("observer", &["state topic", "fault topic", "restore topic", "trust topic"][..]),
        ("controller", &["state topic", "estimate topic", "fault topic", "trust topic"][..]),
    ] {
        let log = std::fs::read_to_string(run.dir.join(format!("logs/{child}.log"))).expect("child log");
        let drops = foreign_drops(&log);
        for topic in topics {
            assert!(
                drops.iter().any(|(t, n)| t == topic && *n > 0),
                "{child} reports no foreign sample dropped on its {topic}:\n{log}"
            );
        }
    }
    // No forged NaN took effect, and the observer restored a checkpoint of its own.
    let decisions = std::fs::read_to_string(run.dir.join("decisions.csv")).expect("decisions.csv");
    assert!(!decisions.contains(",nan:"), "a forged NaN took effect:\n{decisions}");
    assert!(decisions.contains("restore:observer@"), "the observer did not restore:\n{decisions}");
    // The replay recomputes every cycle and checks the digest of the restored checkpoint: had a forged sample
    // been used anywhere, or a forged checkpoint restored, it would diverge.
    assert_replays_identically(&tmp, "hostile", &run);
}

#[test]
fn the_drop_lines_parse() {
    let log = "observer-proc: restore topic: dropped samples: foreign 3 | malformed 0 | other run 0 | stale 0 | \
               duplicate 3 | future 0\nsomething else\n";
    assert_eq!(foreign_drops(log), vec![("restore topic".to_string(), 3)]);
}
