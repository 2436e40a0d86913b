//! `--inject KIND:TARGET@TIME[+DURATION]`: fault injection specs, parsed and validated before anything runs.

use ipc_types::ProcessKind;
use stack_rt::{NS_PER_MS, NS_PER_S, NS_PER_US};

/// What to do to the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultAction {
    /// SIGKILL the child.
    Kill,
    /// SIGSTOP, then SIGCONT after the duration.
    Stall,
    /// The child sends a non-finite value for one cycle.
    Nan,
    /// The child answers that much late for one cycle.
    Late,
}

impl FaultAction {
    pub fn name(self) -> &'static str {
        match self {
            Self::Kill => "kill",
            Self::Stall => "stall",
            Self::Nan => "nan",
            Self::Late => "late",
        }
    }

    /// Kill and stall act on the processes (signals) and need restarts; nan and late are in band, on values
    /// and timing, and run in lockstep too.
    pub fn needs_processes(self) -> bool {
        matches!(self, Self::Kill | Self::Stall)
    }
}

/// The most injections one run takes.
pub const MAX_INJECTIONS: usize = 10_000;

/// One scheduled fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Injection {
    pub action: FaultAction,
    pub target: ProcessKind,
    /// The cycle it happens at.
    pub at_seq: u64,
    /// Stall or lateness (ns); 0 for kill and nan.
    pub duration_ns: u64,
}

/// A duration like `5s`, `50ms`, `700us`, in nanoseconds.
fn parse_duration_ns(text: &str) -> Option<u64> {
    let (number, scale) = if let Some(n) = text.strip_suffix("ms") {
        (n, NS_PER_MS as f64)
    } else if let Some(n) = text.strip_suffix("us") {
        (n, NS_PER_US as f64)
    } else if let Some(n) = text.strip_suffix("ns") {
        (n, 1.0)
    } else if let Some(n) = text.strip_suffix('s') {
        (n, NS_PER_S as f64)
    } else {
        return None;
    };
    let value: f64 = number.parse().ok()?;
    (value.is_finite() && value >= 0.0).then(|| (value * scale).round() as u64)
}

/// Why an `--inject` spec was refused: the spec and what is wrong with it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "--inject {spec:?}: {problem} (expected KIND:TARGET@TIME[+DURATION], e.g. kill:controller@5s or stall:observer@8s+50ms)"
)]
pub struct InjectionError {
    pub spec: String,
    pub problem: InjectionProblem,
}

/// What is wrong with an `--inject` spec.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InjectionProblem {
    #[error("missing ':'")]
    MissingColon,
    #[error("missing '@'")]
    MissingAt,
    #[error("unknown kind {0:?}: one of kill, stall, nan, late (or hostile@TIME+DURATION)")]
    UnknownKind(String),
    #[error("unknown target {0:?}: one of plant, observer, controller")]
    UnknownTarget(String),
    #[error("time {0:?} is not a duration like 5s or 1500ms")]
    BadTime(String),
    #[error("time {at} is outside the run (1 cycle .. {run_s} s)")]
    OutsideRun { at: String, run_s: f64 },
    #[error("duration {0:?} is not like 50ms or 700us")]
    BadDuration(String),
    #[error("the duration must be positive")]
    ZeroDuration,
    #[error("stall and late need +DURATION")]
    NeedsDuration,
    #[error("kill and nan take no duration")]
    TakesNoDuration,
    #[error("late is for the observer or the controller: the plant is the clock (stall it to make its ticks late)")]
    LatePlant,
    #[error("the recorder takes stall only (stall:recorder@TIME+DURATION)")]
    RecorderStallOnly,
    #[error("hostile needs +DURATION, and its window must end before the run does")]
    HostileWindow,
}

/// A stall of the supervisor's recorder thread, `stall:recorder@TIME+DURATION`: the disk that cannot keep up.
/// The recorder stops taking cycles for the duration; the gate loop goes on, and once the ring between them is
/// full (8 192 cycles) the cycles it cannot hand over are counted as `telemetry_overflow` and lost.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecorderStall {
    /// The first cycle the recorder takes after it wakes.
    pub at_seq: u64,
    pub duration_ns: u64,
}

/// `hostile@TIME+DURATION`: forged samples from a process outside the stack into every service of the run
/// (see [`crate::hostile_launch`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HostileWindow {
    /// The cycle the injector starts at.
    pub at_seq: u64,
    pub duration_ns: u64,
}

/// One `--inject` spec of `supervisor run`: a fault of a child, a stall of the recorder, or hostile samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    Child(Injection),
    Recorder(RecorderStall),
    Hostile(HostileWindow),
}

/// Parses one `--inject` spec of `supervisor run` (the children's faults and `stall:recorder@TIME+DURATION`).
pub fn parse_fault(spec: &str, dt: f64, cycles: u64) -> Result<Fault, InjectionError> {
    if let Some(when) = spec.strip_prefix("hostile@") {
        let as_stall = parse_injection(&format!("stall:plant@{when}"), dt, cycles).map_err(|e| InjectionError {
            spec: spec.to_owned(),
            problem: match e.problem {
                InjectionProblem::NeedsDuration => InjectionProblem::HostileWindow,
                other => other,
            },
        })?;
        let end_seq = as_stall.at_seq + (as_stall.duration_ns as f64 / (dt * NS_PER_S as f64)).ceil() as u64;
        if end_seq >= cycles {
            return Err(InjectionError { spec: spec.to_owned(), problem: InjectionProblem::HostileWindow });
        }
        return Ok(Fault::Hostile(HostileWindow { at_seq: as_stall.at_seq, duration_ns: as_stall.duration_ns }));
    }
    let Some((action_text, rest)) = spec.split_once(':') else {
        return parse_injection(spec, dt, cycles).map(Fault::Child);
    };
    let Some(when) = rest.strip_prefix("recorder@") else { return parse_injection(spec, dt, cycles).map(Fault::Child) };
    if action_text != "stall" {
        return Err(InjectionError { spec: spec.to_owned(), problem: InjectionProblem::RecorderStallOnly });
    }
    // The time and the duration are checked as a child's stall's are.
    let as_child = parse_injection(&format!("stall:plant@{when}"), dt, cycles)
        .map_err(|e| InjectionError { spec: spec.to_owned(), problem: e.problem })?;
    Ok(Fault::Recorder(RecorderStall { at_seq: as_child.at_seq, duration_ns: as_child.duration_ns }))
}

impl Injection {
    /// Parses one `--inject` spec for a run of `cycles` cycles of `dt` seconds.
    pub fn parse(spec: &str, dt: f64, cycles: u64) -> Result<Injection, InjectionError> {
        parse_injection(spec, dt, cycles)
    }
}

/// Parses one `--inject` spec for a run of `cycles` cycles of `dt` seconds.
pub fn parse_injection(spec: &str, dt: f64, cycles: u64) -> Result<Injection, InjectionError> {
    let bad = |problem: InjectionProblem| InjectionError { spec: spec.to_owned(), problem };
    let (action_text, rest) = spec.split_once(':').ok_or_else(|| bad(InjectionProblem::MissingColon))?;
    let (target_text, when) = rest.split_once('@').ok_or_else(|| bad(InjectionProblem::MissingAt))?;
    let action = match action_text {
        "kill" => FaultAction::Kill,
        "stall" => FaultAction::Stall,
        "nan" => FaultAction::Nan,
        "late" => FaultAction::Late,
        other => return Err(bad(InjectionProblem::UnknownKind(other.to_owned()))),
    };
    let target = match target_text {
        "plant" => ProcessKind::Plant,
        "observer" => ProcessKind::Observer,
        "controller" => ProcessKind::Controller,
        other => return Err(bad(InjectionProblem::UnknownTarget(other.to_owned()))),
    };
    let (at_text, duration_text) = match when.split_once('+') {
        Some((a, d)) => (a, Some(d)),
        None => (when, None),
    };
    let at_ns = parse_duration_ns(at_text).ok_or_else(|| bad(InjectionProblem::BadTime(at_text.to_owned())))?;
    let at_seq = (at_ns as f64 / (dt * NS_PER_S as f64)).round() as u64;
    if at_seq == 0 || at_seq >= cycles {
        return Err(bad(InjectionProblem::OutsideRun { at: at_text.to_owned(), run_s: cycles as f64 * dt }));
    }
    let duration_ns = match (action, duration_text) {
        (FaultAction::Stall | FaultAction::Late, Some(d)) => {
            let ns = parse_duration_ns(d).ok_or_else(|| bad(InjectionProblem::BadDuration(d.to_owned())))?;
            if ns == 0 {
                return Err(bad(InjectionProblem::ZeroDuration));
            }
            ns
        }
        (FaultAction::Stall | FaultAction::Late, None) => return Err(bad(InjectionProblem::NeedsDuration)),
        (FaultAction::Kill | FaultAction::Nan, Some(_)) => return Err(bad(InjectionProblem::TakesNoDuration)),
        (FaultAction::Kill | FaultAction::Nan, None) => 0,
    };
    if action == FaultAction::Late && target == ProcessKind::Plant {
        return Err(bad(InjectionProblem::LatePlant));
    }
    Ok(Injection { action, target, at_seq, duration_ns })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// Any `--inject` text is a fault or an error that quotes it.
        #[test]
        fn any_spec_parses_or_names_itself(spec in "[a-z:@+.0-9]{0,30}") {
            match parse_fault(&spec, 0.001, 20_000) {
                Ok(_) => {}
                Err(error) => prop_assert!(error.to_string().contains(&format!("{spec:?}")), "{}", error),
            }
        }
    }

    #[test]
    fn the_recorder_takes_a_stall_checked_like_a_childs() {
        let fault = parse_fault("stall:recorder@2s+12s", 0.001, 20_000).expect("a recorder stall");
        assert_eq!(fault, Fault::Recorder(RecorderStall { at_seq: 2000, duration_ns: 12_000_000_000 }));
        let child = parse_fault("kill:controller@5s", 0.001, 20_000).expect("a child's fault");
        assert!(matches!(child, Fault::Child(Injection { action: FaultAction::Kill, .. })));
        for (spec, problem) in [
            ("kill:recorder@2s", InjectionProblem::RecorderStallOnly),
            ("stall:recorder@2s", InjectionProblem::NeedsDuration),
            ("stall:recorder@30s+1s", InjectionProblem::OutsideRun { at: "30s".into(), run_s: 20.0 }),
        ] {
            let error = parse_fault(spec, 0.001, 20_000).expect_err(spec);
            assert_eq!(error, InjectionError { spec: spec.into(), problem }, "{spec}");
        }
        // Elsewhere (offline, value faults) the recorder is no target.
        let error = parse_injection("stall:recorder@2s+1s", 0.001, 20_000).expect_err("offline");
        assert_eq!(error.problem, InjectionProblem::UnknownTarget("recorder".into()));
    }

    #[test]
    fn a_hostile_window_lies_inside_the_run() {
        let fault = parse_fault("hostile@2s+3s", 0.001, 20_000).expect("a hostile window");
        assert_eq!(fault, Fault::Hostile(HostileWindow { at_seq: 2000, duration_ns: 3_000_000_000 }));
        for (spec, problem) in [
            ("hostile@2s", InjectionProblem::HostileWindow),
            ("hostile@19s+2s", InjectionProblem::HostileWindow),
            ("hostile@30s+1s", InjectionProblem::OutsideRun { at: "30s".into(), run_s: 20.0 }),
            ("hostile@2s+0s", InjectionProblem::ZeroDuration),
            ("hostile@x+1s", InjectionProblem::BadTime("x".into())),
        ] {
            let error = parse_fault(spec, 0.001, 20_000).expect_err(spec);
            assert_eq!(error, InjectionError { spec: spec.into(), problem }, "{spec}");
        }
    }

    #[test]
    fn parses_the_four_kinds() {
        let cases = [
            ("kill:controller@5s", FaultAction::Kill, ProcessKind::Controller, 5000, 0),
            ("stall:observer@8s+50ms", FaultAction::Stall, ProcessKind::Observer, 8000, 50_000_000),
            ("nan:controller@12s", FaultAction::Nan, ProcessKind::Controller, 12_000, 0),
            ("late:controller@14s+700us", FaultAction::Late, ProcessKind::Controller, 14_000, 700_000),
            ("kill:plant@1500ms", FaultAction::Kill, ProcessKind::Plant, 1500, 0),
        ];
        for (spec, action, target, at_seq, duration_ns) in cases {
            assert_eq!(
                parse_injection(spec, 0.001, 20_000),
                Ok(Injection { action, target, at_seq, duration_ns }),
                "{spec}"
            );
        }
    }

    #[test]
    fn bad_specs_say_what_is_wrong() {
        let cases = [
            ("kill-controller@5s", "missing ':'"),
            ("boom:controller@5s", "unknown kind"),
            ("kill:supervisor@5s", "unknown target"),
            ("kill:controller@5", "not a duration"),
            ("kill:controller@50s", "outside the run"),
            ("stall:observer@8s", "need +DURATION"),
            ("nan:controller@2s+1ms", "take no duration"),
            ("late:controller@2s+0us", "must be positive"),
        ];
        for (spec, expected) in cases {
            let err = parse_injection(spec, 0.001, 20_000).expect_err(spec).to_string();
            assert!(err.contains(expected) && err.contains(spec), "{spec}: {err}");
        }
    }
}
