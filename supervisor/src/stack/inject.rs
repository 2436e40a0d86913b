//! `--inject KIND:TARGET@TIME[+DURATION]`: fault injection specs, parsed and validated before anything runs.

use ipc_types::ProcessKind;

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
}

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
        (n, 1e6)
    } else if let Some(n) = text.strip_suffix("us") {
        (n, 1e3)
    } else if let Some(n) = text.strip_suffix("ns") {
        (n, 1.0)
    } else if let Some(n) = text.strip_suffix('s') {
        (n, 1e9)
    } else {
        return None;
    };
    let value: f64 = number.parse().ok()?;
    (value.is_finite() && value >= 0.0).then(|| (value * scale).round() as u64)
}

/// Parses one `--inject` spec for a run of `cycles` cycles of `dt` seconds.
pub fn parse_injection(spec: &str, dt: f64, cycles: u64) -> Result<Injection, String> {
    let bad = |reason: &str| {
        format!("--inject {spec:?}: {reason} (expected KIND:TARGET@TIME[+DURATION], e.g. kill:controller@5s or stall:observer@8s+50ms)")
    };
    let (action_text, rest) = spec.split_once(':').ok_or_else(|| bad("missing ':'"))?;
    let (target_text, when) = rest.split_once('@').ok_or_else(|| bad("missing '@'"))?;
    let action = match action_text {
        "kill" => FaultAction::Kill,
        "stall" => FaultAction::Stall,
        "nan" => FaultAction::Nan,
        "late" => FaultAction::Late,
        other => return Err(bad(&format!("unknown kind {other:?}: one of kill, stall, nan, late"))),
    };
    let target = match target_text {
        "plant" => ProcessKind::Plant,
        "observer" => ProcessKind::Observer,
        "controller" => ProcessKind::Controller,
        other => return Err(bad(&format!("unknown target {other:?}: one of plant, observer, controller"))),
    };
    let (at_text, duration_text) = match when.split_once('+') {
        Some((a, d)) => (a, Some(d)),
        None => (when, None),
    };
    let at_ns = parse_duration_ns(at_text)
        .ok_or_else(|| bad(&format!("time {at_text:?} is not a duration like 5s or 1500ms")))?;
    let at_seq = (at_ns as f64 / (dt * 1e9)).round() as u64;
    if at_seq == 0 || at_seq >= cycles {
        return Err(bad(&format!("time {at_text} is outside the run (1 cycle .. {} s)", cycles as f64 * dt)));
    }
    let duration_ns = match (action, duration_text) {
        (FaultAction::Stall | FaultAction::Late, Some(d)) => {
            let ns = parse_duration_ns(d).ok_or_else(|| bad(&format!("duration {d:?} is not like 50ms or 700us")))?;
            if ns == 0 {
                return Err(bad("the duration must be positive"));
            }
            ns
        }
        (FaultAction::Stall | FaultAction::Late, None) => return Err(bad("stall and late need +DURATION")),
        (FaultAction::Kill | FaultAction::Nan, Some(_)) => return Err(bad("kill and nan take no duration")),
        (FaultAction::Kill | FaultAction::Nan, None) => 0,
    };
    Ok(Injection { action, target, at_seq, duration_ns })
}

#[cfg(test)]
mod tests {
    use super::*;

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
            let err = parse_injection(spec, 0.001, 20_000).expect_err(spec);
            assert!(err.contains(expected) && err.contains(spec), "{spec}: {err}");
        }
    }
}
