//! A scripted session of commands (docs/commands.md) on the paper's arm started at rest: the offline run, the
//! lockstep stack and a realtime run's replay all follow the same commanded reference.

use std::path::PathBuf;

use crate::replay::assert_replays_identically;
use crate::support::{offline, run_stack, run_supervisor, stack_lock, timeout_for, TempDir};

const HOLD: &str = "preset = \"paper\"\n[trajectory]\nkind = \"hold\"\nposition = [0.2, 0.6, -0.9]\n";

const SCRIPT: &str = "\
# cycle,id,request,duration_s,values
300,1,move,,0.6 0.9 -1.3
900,2,move,2.5,-0.2 0.4 -0.6
1200,3,move_tip,,5.0 5.0 5.0
2600,4,stop,,
";

/// The scenario and script files in `tmp`, and the arguments that name them.
fn files(tmp: &TempDir) -> Vec<String> {
    let (scenario, script) = (tmp.join("hold.toml"), tmp.join("session.csv"));
    std::fs::write(&scenario, HOLD).expect("writes the scenario");
    std::fs::write(&script, SCRIPT).expect("writes the script");
    let path = |p: PathBuf| p.display().to_string();
    vec!["--scenario".into(), path(scenario), "--commands".into(), path(script)]
}

#[test]
fn a_command_script_gives_the_same_run_offline_in_lockstep_and_in_a_realtime_runs_replay() {
    let _stack = stack_lock();
    let tmp = TempDir::new("commands");
    let args = files(&tmp);
    let reference = offline(&tmp, "offline", 3.0, &args);
    let recorded = std::fs::read_to_string(reference.dir.join("commands.csv")).expect("offline writes commands.csv");
    assert!(recorded.contains("# refused: 1200,3,move_tip"), "{recorded}");
    assert!(recorded.contains("\n900,2,move,2.5,"), "{recorded}");
    let lockstep = run_stack(&tmp, "lockstep", "lockstep", 3.0, &args);
    assert_eq!(
        lockstep.text("trajectory_sha256"),
        reference.text("trajectory_sha256"),
        "the lockstep stack and the offline run follow different references"
    );
    assert_eq!(lockstep.count("hold_cycles"), 0);
    let also = std::fs::read_to_string(lockstep.dir.join("commands.csv")).expect("run writes commands.csv");
    assert_eq!(also, recorded, "the run and the offline run say the same of each command");
    let uncommanded = offline(&tmp, "uncommanded", 3.0, &args[..2].to_vec());
    assert_ne!(
        uncommanded.text("trajectory_sha256"),
        reference.text("trajectory_sha256"),
        "the commands moved the arm"
    );
    let realtime = run_stack(&tmp, "realtime", "realtime", 3.0, &args);
    assert_replays_identically(&tmp, "realtime", &realtime.out);
}

#[test]
fn a_bad_script_or_commands_for_an_external_controller_are_refused_before_the_run() {
    let tmp = TempDir::new("commands-refused");
    let mut args = files(&tmp);
    std::fs::write(tmp.join("session.csv"), "300,1,move,,0.6 0.9\n").expect("writes");
    let mut offline_args = vec!["offline".to_string(), "--out".into(), tmp.join("out").display().to_string()];
    offline_args.extend(args.iter().cloned());
    let finished = run_supervisor(&tmp, "bad-script", &offline_args, timeout_for(1.0));
    assert_eq!(finished.status.code(), Some(2), "{}", finished.stderr);
    assert!(
        finished.stderr.contains("session.csv: line 1: move has 2 values, the arm has 3 joints"),
        "{}",
        finished.stderr
    );
    std::fs::write(tmp.join("session.csv"), SCRIPT).expect("writes");
    args.extend(["--external".into(), "controller".into()]);
    let mut run_args = vec!["run".to_string(), "--mode".into(), "lockstep".into(), "--duration".into(), "1".into()];
    run_args.extend(args);
    let finished = run_supervisor(&tmp, "external", &run_args, timeout_for(1.0));
    assert_eq!(finished.status.code(), Some(2), "{}", finished.stderr);
    assert!(finished.stderr.contains("an external controller computes its own reference"), "{}", finished.stderr);
}
