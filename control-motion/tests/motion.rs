//! Motions: where they start and end, their limits, preemption without a jump, stated durations, refusals,
//! determinism, and the timeline of a commanded run.

use control_core::state::JointReference;
use control_motion::{at_rest, Limits, Motion, PlanError, Planner, Target, Timeline};
use nalgebra::{vector, SVector};

const DT: f64 = 0.001;

fn limits() -> Limits<3> {
    Limits { velocity: vector![1.0, 0.8, 1.2], acceleration: vector![4.0, 3.0, 5.0], jerk: vector![40.0, 30.0, 50.0] }
}

fn planner() -> Planner<3> {
    Planner::new(limits(), DT, 60.0).expect("limits are positive")
}

/// Every sample within the velocity and acceleration limits, and every cycle's change in acceleration within
/// jerk x dt (relative slack for rounding only).
fn assert_within_limits<const N: usize>(samples: &[JointReference<N>], limits: &Limits<N>) {
    let slack = 1.0 + 1e-9;
    for (i, s) in samples.iter().enumerate() {
        for j in 0..N {
            assert!(s.velocity[j].abs() <= limits.velocity[j] * slack, "sample {i} joint {j}: v {}", s.velocity[j]);
            assert!(
                s.acceleration[j].abs() <= limits.acceleration[j] * slack,
                "sample {i} joint {j}: a {}",
                s.acceleration[j]
            );
        }
    }
    assert_jerk_within(samples, limits);
}

fn assert_jerk_within<const N: usize>(samples: &[JointReference<N>], limits: &Limits<N>) {
    for (i, pair) in samples.windows(2).enumerate() {
        for j in 0..N {
            let step = (pair[1].acceleration[j] - pair[0].acceleration[j]).abs();
            assert!(
                step <= limits.jerk[j] * DT * (1.0 + 1e-6) + 1e-12,
                "cycles {i}-{}: joint {j}'s acceleration steps by {step} > jerk x dt {}",
                i + 1,
                limits.jerk[j] * DT
            );
        }
    }
}

fn goal(position: SVector<f64, 3>) -> Target<3> {
    Target::Goal { position, duration: None }
}

#[test]
fn a_goal_from_rest_starts_where_the_reference_is_and_ends_at_rest_on_the_goal() {
    let from = at_rest(vector![0.1, -0.2, 0.3]);
    let target = vector![0.9, 0.4, -0.5];
    let motion = planner().plan(&from, &goal(target), 1000).unwrap();
    assert_eq!(motion.start_seq(), 1000);
    assert_eq!(motion.at(1000), from, "the first cycle is the state it was planned from");
    let end = motion.at(motion.end_seq());
    assert!((end.position - target).norm() < 1e-9, "{end:?}");
    assert!(end.velocity.norm() < 1e-9 && end.acceleration.norm() < 1e-9, "{end:?}");
    assert_eq!(motion.at(motion.end_seq() + 5000), at_rest(motion.end().position), "it holds its end");
    assert_within_limits(motion.samples(), &limits());
    // Joint 1 moves 0.8 rad at 1 rad/s at most: at least 0.8 s; the limits make it last less than 2 s.
    assert!((0.8..2.0).contains(&motion.duration()), "{}", motion.duration());
    assert_eq!(motion.end_seq() - motion.start_seq(), (motion.duration() / DT).ceil() as u64);
}

#[test]
fn a_new_goal_mid_motion_goes_on_without_a_jump() {
    let mut planner = planner();
    let first = planner.plan(&at_rest(vector![0.0, 0.0, 0.0]), &goal(vector![1.0, 0.8, -0.9]), 0).unwrap();
    let switch = first.end_seq() / 2;
    let state = first.at(switch);
    assert!(state.velocity.norm() > 0.1, "the switch comes while the arm moves: {state:?}");
    let second = planner.plan(&state, &goal(vector![-0.5, 0.2, 0.4]), switch).unwrap();
    assert_eq!(second.at(switch), state, "the new motion starts on the running one's state");
    let mut timeline = Timeline::new();
    timeline.push(first.clone()).unwrap();
    timeline.push(second.clone()).unwrap();
    let spliced: Vec<JointReference<3>> =
        (0..=second.end_seq()).map(|k| timeline.reference(k, |_| Err::<_, ()>(())).unwrap()).collect();
    assert_eq!(spliced[switch as usize - 1], first.at(switch - 1));
    assert_eq!(spliced[switch as usize + 1], second.at(switch + 1));
    assert_within_limits(&spliced, &limits());
    // Position and velocity change across the switch as their derivatives say (no step).
    for k in [switch - 1, switch] {
        let (a, b) = (&spliced[k as usize], &spliced[k as usize + 1]);
        assert!((b.position - a.position - a.velocity * DT).norm() < 1e-5, "position steps at cycle {k}");
        assert!((b.velocity - a.velocity - a.acceleration * DT).norm() < 1e-3, "velocity steps at cycle {k}");
    }
}

#[test]
fn a_stop_brings_a_moving_reference_to_rest_within_the_limits() {
    let mut planner = planner();
    let run = planner.plan(&at_rest(vector![0.0, 0.0, 0.0]), &goal(vector![2.0, -1.5, 2.0]), 0).unwrap();
    let at = run.end_seq() / 3;
    let moving = run.at(at);
    let stop = planner.plan(&moving, &Target::Stop, at).unwrap();
    assert_eq!(stop.at(at), moving);
    let end = stop.end();
    assert_eq!(end.velocity, SVector::<f64, 3>::zeros());
    let last = stop.samples().last().unwrap();
    assert!(last.velocity.norm() < 1e-9 && last.acceleration.norm() < 1e-9, "{last:?}");
    assert!(stop.duration() < run.duration(), "braking is shorter than the rest of the motion");
    assert_within_limits(stop.samples(), &limits());
}

#[test]
fn a_stated_duration_is_met_to_a_tenth_of_a_cycle_and_a_shorter_one_is_refused() {
    let mut planner = planner();
    let from = at_rest(vector![0.0, 0.0, 0.0]);
    let position = vector![0.5, 0.5, 0.5];
    let fastest = planner.plan(&from, &goal(position), 0).unwrap().duration();
    let slow = planner.plan(&from, &Target::Goal { position, duration: Some(3.0) }, 0).unwrap();
    assert!((slow.duration() - 3.0).abs() <= 0.1 * DT, "{}", slow.duration());
    assert!((slow.end().position - position).norm() < 1e-9);
    assert_within_limits(slow.samples(), &limits());
    match planner.plan(&from, &Target::Goal { position, duration: Some(fastest / 2.0) }, 0) {
        Err(PlanError::TooShort { requested, shortest }) => {
            assert_eq!(requested, fastest / 2.0);
            assert!((shortest - fastest).abs() < 1e-12);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn bad_requests_are_refused_with_what_is_wrong() {
    let mut planner = planner();
    let mut from = at_rest(vector![0.0, 0.0, 0.0]);
    let nan_goal = Target::Goal { position: vector![0.0, f64::NAN, 0.0], duration: None };
    assert!(matches!(
        planner.plan(&from, &nan_goal, 0),
        Err(PlanError::NotFinite { what: "goal position", joint: 2, .. })
    ));
    let negative = Target::Goal { position: vector![0.1, 0.0, 0.0], duration: Some(-1.0) };
    assert!(matches!(planner.plan(&from, &negative, 0), Err(PlanError::Duration { requested }) if requested == -1.0));
    from.velocity[2] = f64::INFINITY;
    let err = planner.plan(&from, &goal(vector![0.1, 0.0, 0.0]), 0).unwrap_err();
    assert_eq!(err.to_string(), "joint 3: the velocity inf is not finite");
    let far = planner.plan(&at_rest(vector![0.0, 0.0, 0.0]), &goal(vector![100.0, 0.0, 0.0]), 0).unwrap_err();
    assert!(matches!(far, PlanError::TooLong { longest, .. } if longest == 60.0), "{far:?}");
    let mut zero = limits();
    zero.jerk[1] = 0.0;
    let err = Planner::new(zero, DT, 60.0).err().expect("a zero jerk limit is refused");
    assert_eq!(err.to_string(), "joint 2: the jerk limit 0 is not a positive finite number");
}

#[test]
fn the_same_request_from_the_same_state_gives_the_same_table_bit_for_bit() {
    let from = JointReference {
        position: vector![0.2, 0.1, -0.3],
        velocity: vector![0.3, -0.2, 0.1],
        acceleration: vector![1.0, 0.5, -0.5],
    };
    let target = Target::Goal { position: vector![-0.4, 0.6, 0.2], duration: Some(2.5) };
    let a = planner().plan(&from, &target, 42).unwrap();
    let mut other = planner();
    let _ = other.plan(&at_rest(vector![1.0, 1.0, 1.0]), &Target::Stop, 0).unwrap(); // a planner with a past
    let b = other.plan(&from, &target, 42).unwrap();
    let bits = |m: &Motion<3>| -> Vec<u64> {
        m.samples()
            .iter()
            .flat_map(|s| {
                s.position.iter().chain(&s.velocity).chain(&s.acceleration).map(|v| v.to_bits()).collect::<Vec<_>>()
            })
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
}

#[test]
fn a_timeline_follows_its_base_until_the_first_motion_then_each_motion_from_its_cycle() {
    let mut planner = planner();
    let base = |k: u64| Ok::<_, ()>(at_rest(vector![k as f64 * 1e-4, 0.0, 0.0]));
    let mut timeline = Timeline::new();
    assert_eq!(timeline.reference(7, base).unwrap(), base(7).unwrap());
    let first = planner.plan(&base(100).unwrap(), &goal(vector![0.5, 0.0, 0.0]), 100).unwrap();
    timeline.push(first.clone()).unwrap();
    assert_eq!(timeline.reference(99, base).unwrap(), base(99).unwrap(), "before its cycle, the base");
    assert_eq!(timeline.reference(100, base).unwrap(), base(100).unwrap(), "its first cycle is the base's state");
    assert_eq!(timeline.reference(150, base).unwrap(), first.at(150));
    let replacement = planner.plan(&first.at(200), &Target::Stop, 200).unwrap();
    let same_cycle = planner.plan(&first.at(200), &goal(vector![0.0, 0.0, 0.0]), 200).unwrap();
    timeline.push(replacement).unwrap();
    timeline.push(same_cycle.clone()).unwrap();
    assert_eq!(timeline.motions().len(), 2, "a motion at the same cycle replaces the one before");
    assert_eq!(timeline.reference(300, base).unwrap(), same_cycle.at(300));
    let err = timeline.push(planner.plan(&first.at(150), &Target::Stop, 150).unwrap()).unwrap_err();
    assert_eq!(err.to_string(), "a motion from cycle 150 cannot follow one from cycle 200");
    assert_eq!(timeline.reference(same_cycle.end_seq() + 10, base).unwrap(), same_cycle.end());
}
