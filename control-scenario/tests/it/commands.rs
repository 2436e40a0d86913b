//! A commanded offline run: a scenario that starts with `kind = "hold"`, a script of moves (one preempting
//! another mid-motion, one infeasible), a tip goal and a stop; the reference never jumps, the band holds, the
//! refused command changes nothing, and the run's own commands.csv gives the same run again.

use control_scenario::commands::{outcomes, parse_script, script_text, Ending, Outcome, Verdict};
use control_scenario::scenario::{shipped_scenario, Scenario};
use control_scenario::sim::{default_options, run_offline, OfflineRun};

const PANDA_READY: &str = "[0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]";

/// The shipped Panda scenario with its circle replaced by a hold at the ready pose, for `duration` seconds.
fn panda_hold(duration: f64) -> Scenario {
    let text = shipped_scenario("panda").expect("the Panda ships");
    let start = text.find("[trajectory]").expect("the Panda's scenario has a trajectory");
    let end = text[start + 1..].find("\n[").map_or(text.len(), |i| start + 2 + i);
    let text = format!("{}[trajectory]\nkind = \"hold\"\nposition = {PANDA_READY}\n\n{}", &text[..start], &text[end..])
        .replace("duration = 20.0", &format!("duration = {duration}"));
    Scenario::from_toml_str(&text, None).unwrap_or_else(|e| panic!("{e}\n{text}"))
}

const SCRIPT: &str = "\
# cycle,id,request,duration_s,values
500,1,move,,0.5 -0.3 0.2 -2.0 0.3 1.8 0.5
1100,2,move,2.5,-0.4 -0.5 -0.2 -2.2 -0.2 1.4 1.0
1500,3,move,,3.5 0 0 -2 0 1.5 0.7
4200,4,move_tip,,0.45 0.1 0.5
6500,5,stop,,
";

/// The scenario with `script`'s commands, run offline, and what became of each command.
fn run(scenario: &Scenario, script: &str) -> (OfflineRun, Vec<Outcome>) {
    let scenario = scenario.with_commands(parse_script(script, scenario.n_joints).expect("the script parses"));
    let run = run_offline(&scenario, &default_options(&scenario)).expect("the run completes");
    (run, outcomes(&scenario).expect("the reference builds"))
}

/// The paper's arm held at a posture, then moved, preempted, sent out of reach (refused) and stopped.
fn paper_hold(duration: f64) -> Scenario {
    let text = format!("preset = \"paper\"\n[run]\nduration = {duration}\n[trajectory]\nkind = \"hold\"\nposition = [0.2, 0.6, -0.9]\n");
    Scenario::from_toml_str(&text, None).expect("the paper's arm held")
}

const PAPER_SCRIPT: &str = "\
500,1,move,,0.6 0.9 -1.3
1100,2,move,2.5,-0.2 0.4 -0.6
1500,3,move_tip,,5.0 5.0 5.0
4200,4,move_tip,,0.6 0.2 0.6
6500,5,stop,,
";

/// The run's reference never jumps: every cycle's change in acceleration within jerk x dt, on every joint,
/// across every switch; held before the first command and at rest at the end.
fn assert_smooth_reference(scenario: &Scenario, run: &OfflineRun, first_command: usize) {
    let jerk = &scenario.motion.jerk;
    for pair in run.records.windows(2) {
        for j in 0..scenario.n_joints {
            let step = (pair[1].reference.acceleration[j] - pair[0].reference.acceleration[j]).abs();
            assert!(
                step <= jerk[j] * scenario.dt * (1.0 + 1e-6) + 1e-12,
                "cycle {}: joint {j}'s reference acceleration steps by {step}",
                pair[1].seq
            );
        }
    }
    let held = run.records[0].reference.position;
    assert_eq!(run.records[first_command - 1].reference.position, held, "held until the first command");
    let last = run.records.last().expect("records");
    let n = scenario.n_joints;
    assert!(last.reference.velocity.iter().take(n).all(|v| *v == 0.0), "{:?}", last.reference.velocity);
    assert!(run.records.iter().any(|r| r.reference.velocity[0].abs() > 0.1), "the arm moved");
}

fn verdicts(outcomes: &[Outcome]) -> Vec<(u64, bool)> {
    outcomes.iter().map(|o| (o.command.id, matches!(o.verdict, Verdict::Accepted { .. }))).collect()
}

fn refusal(outcome: &Outcome) -> &str {
    match &outcome.verdict {
        Verdict::Refused { reason } => reason,
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_papers_arm_from_hold_moves_is_preempted_refuses_an_unreachable_goal_and_stops_inside_its_band() {
    let scenario = paper_hold(8.0);
    let (run, outcomes) = run(&scenario, PAPER_SCRIPT);
    assert_eq!(verdicts(&outcomes), [(1, true), (2, true), (3, false), (4, true), (5, true)], "{outcomes:#?}");
    assert!(refusal(&outcomes[2]).starts_with("the tip position [5.0, 5.0, 5.0] m:"), "{}", refusal(&outcomes[2]));
    match outcomes[0].verdict {
        Verdict::Accepted { end_cycle, ending } => {
            assert!(end_cycle > 1100, "the first move was still going: {end_cycle}");
            assert_eq!(ending, Ending::Preempted { by: 2, at: 1100 });
        }
        _ => unreachable!(),
    }
    assert!(matches!(outcomes[1].verdict, Verdict::Accepted { ending: Ending::Finished, .. }), "{outcomes:#?}");
    assert_smooth_reference(&scenario, &run, 500);
    assert_eq!(run.figures.ppf_violations, 0, "the band (14) held through every motion");
}

#[test]
fn the_panda_from_hold_moves_is_preempted_refuses_a_goal_past_its_joint_limit_and_stops() {
    let scenario = panda_hold(8.0);
    let (run, outcomes) = run(&scenario, SCRIPT);
    assert_eq!(verdicts(&outcomes), [(1, true), (2, true), (3, false), (4, true), (5, true)], "{outcomes:#?}");
    let reason = refusal(&outcomes[2]);
    assert!(
        reason.starts_with("the motion puts joint 1 at") && reason.contains("outside its limits [-2.8973, 2.8973]"),
        "{reason}"
    );
    assert_smooth_reference(&scenario, &run, 500);
    eprintln!("Panda: band (14) violations {} cycles", run.figures.ppf_violations);
}

#[test]
fn a_refused_command_changes_nothing_and_a_runs_commands_csv_gives_the_same_run() {
    let scenario = panda_hold(6.0);
    let (first, outcomes) = run(&scenario, SCRIPT);
    let without_refused: String =
        SCRIPT.lines().filter(|l| !l.starts_with("1500,3")).map(|l| format!("{l}\n")).collect();
    let (second, _) = run(&scenario, &without_refused);
    assert_eq!(
        first.figures.trajectory_sha256, second.figures.trajectory_sha256,
        "the refused command changed the run"
    );
    let recorded = script_text(&outcomes);
    assert!(recorded.contains("# refused: 1500,3,move"), "{recorded}");
    let (again, _) = run(&scenario, &recorded);
    assert_eq!(first.figures.trajectory_sha256, again.figures.trajectory_sha256, "{recorded}");
    let (uncommanded, none) = run(&scenario, "");
    assert!(none.is_empty());
    assert_ne!(first.figures.trajectory_sha256, uncommanded.figures.trajectory_sha256, "the commands moved the arm");
}

#[test]
fn bad_script_lines_are_refused_naming_the_line() {
    let cases = [
        ("10,1,move,,0 0 0", "line 1: move has 3 values, the arm has 7 joints"),
        ("10,1,fly,,0", "line 1: unknown request `fly` (move, move_tip, stop)"),
        ("# header\nx,1,stop,,", "line 2: cycle `x` is not a cycle number"),
        ("10,1,move_tip,-1,0 0 0", "line 1: duration_s `-1` is not a positive number of seconds"),
        ("10,1,move_tip,,0 nan 0", "line 1: value `NaN` is not a finite number"),
        ("10,1,move_tip,,0 x 0", "line 1: value `x` is not a finite number"),
        ("10,1,stop,,\n5,2,stop,,", "line 2: cycle 5 is before the previous command's 10"),
        ("10,1,stop,,\n20,1,stop,,", "line 2: id 1 is used twice"),
        ("10,1,stop,2.0,", "line 1: stop takes no duration and no values"),
        ("10,1,stop", "line 1: 3 fields, expected 5: cycle,id,request,duration_s,values"),
    ];
    for (text, expected) in cases {
        assert_eq!(parse_script(text, 7).expect_err(text).to_string(), expected, "{text}");
    }
}

#[test]
fn motion_limits_default_from_the_joints_and_bad_ones_name_the_key() {
    let paper = paper_hold(1.0);
    assert_eq!(paper.motion.velocity.as_slice(), [1.0, 1.0, 1.0], "no joint velocity limit: 1 rad/s");
    assert_eq!(paper.motion.acceleration.as_slice(), [2.0, 2.0, 2.0]);
    assert_eq!(paper.motion.jerk.as_slice(), [20.0, 20.0, 20.0]);
    assert_eq!(paper.motion.longest, 60.0);
    let panda = panda_hold(1.0);
    assert_eq!(panda.motion.velocity, panda.joint_limits.velocity, "the URDF's velocity limits");
    let with = |motion: &str| {
        let text = format!(
            "preset = \"paper\"\n[trajectory]\nkind = \"hold\"\nposition = [0.2, 0.6, -0.9]\n[motion]\n{motion}\n"
        );
        Scenario::from_toml_str(&text, None).map(|s| s.motion).map_err(|e| e.to_string())
    };
    let given = with("max_velocity = [0.5, 0.6, 0.7]\nmax_jerk = 9.0\nlongest = 5.0").expect("valid");
    assert_eq!(given.velocity.as_slice(), [0.5, 0.6, 0.7]);
    assert_eq!(given.acceleration.as_slice(), [1.0, 1.2, 1.4]);
    assert_eq!((given.jerk.as_slice(), given.longest), ([9.0, 9.0, 9.0].as_slice(), 5.0));
    for (motion, expected) in [
        ("max_jerk = -1.0", "motion.max_jerk"),
        ("max_velocity = [1.0, 1.0]", "motion.max_velocity"),
        ("longest = 0.0", "motion.longest"),
        ("max_speed = 1.0", "unknown field `max_speed`"),
    ] {
        let err = with(motion).expect_err(motion);
        assert!(err.contains(expected), "{motion}: {err}");
    }
    let text = shipped_scenario("panda").unwrap().to_owned() + "\n[motion]\nmax_velocity = 3.0\n";
    let err = Scenario::from_toml_str(&text, None).expect_err("over the joint's limit").to_string();
    assert!(
        err.contains("motion.max_velocity[0]") && err.contains("must not exceed the joint's velocity limit 2.175"),
        "{err}"
    );
}

#[test]
fn a_scenarios_commands_are_written_with_it_and_load_back_to_the_same_run() {
    let scenario = paper_hold(4.0).with_commands(parse_script(PAPER_SCRIPT, 3).unwrap());
    let text = scenario.to_toml();
    assert!(text.contains("[[commands]]") && text.contains("request = \"move_tip\""), "{text}");
    let again = Scenario::from_toml_str(&text, None).expect("the written scenario loads");
    assert_eq!(again.commands, scenario.commands);
    let sha = |s: &Scenario| run_offline(s, &default_options(s)).expect("runs").figures.trajectory_sha256;
    assert_eq!(sha(&again), sha(&scenario));
    let bad = format!("{text}\n[[commands]]\ncycle = 10\nid = 9\nrequest = \"stop\"\n");
    let err = Scenario::from_toml_str(&bad, None).expect_err("a command before the previous one").to_string();
    assert!(err.contains("commands[5]") && err.contains("cycle 10 is before the previous command's 6500"), "{err}");
}
