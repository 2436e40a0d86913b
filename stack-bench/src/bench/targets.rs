//! The bench's targets: every figure next to the floor it cannot beat, as a ratio.
//!
//! - The plant's tick lateness within 1.2x of the floor (a thread on the same grid, core and priority) at p50
//!   and at p99, in the same run.
//! - The stack's end-to-end p99.9 within 2x of two raw event round trips' p99.9: end-to-end covers two
//!   round trips' worth of hops (state out to the chain and command back, and the chain in between), so
//!   `end_to_end p99.9 / (2 x event round trip p99.9) <= 1`.
//!
//! A target passes or fails; one without samples on either side is "n/a". The bench's exit code does not
//! depend on them.

use std::fmt;

use serde::Serialize;

use stack_telemetry::latency::Percentiles;

/// The largest ratio of the plant's tick lateness to the floor's that passes.
pub const LATENESS_RATIO_TARGET: f64 = 1.2;
/// The largest ratio of end-to-end p99.9 to two event round trips' p99.9 that passes.
pub const END_TO_END_RATIO_TARGET: f64 = 1.0;

/// One ratio and its target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Target {
    /// What is divided by what: `stack plant tick lateness p50 / floor (thread) p50`.
    pub description: String,
    pub numerator_us: f64,
    pub denominator_us: f64,
    /// `None` when either side has no samples (or the denominator is 0).
    pub ratio: Option<f64>,
    pub max_ratio: f64,
    /// `None` when there is no ratio.
    pub pass: Option<bool>,
    /// Reported beside the targets, not one of them.
    pub informational: bool,
}

impl Target {
    /// The ratio `numerator / denominator` held to `max_ratio`; `counts` are the sample counts of both sides.
    pub fn new(
        description: String,
        numerator_us: f64,
        denominator_us: f64,
        counts: (u64, u64),
        max_ratio: f64,
        informational: bool,
    ) -> Target {
        let ratio = (counts.0 > 0 && counts.1 > 0).then(|| ratio(numerator_us, denominator_us)).flatten();
        Target {
            description,
            numerator_us,
            denominator_us,
            ratio,
            max_ratio,
            pass: ratio.map(|r| r <= max_ratio),
            informational,
        }
    }

    /// `PASS`, `FAIL` or `n/a`.
    pub fn verdict(&self) -> &'static str {
        match self.pass {
            Some(true) => "PASS",
            Some(false) => "FAIL",
            None => "n/a ",
        }
    }
}

/// `numerator / denominator` when both are finite, the numerator is not negative and the denominator positive.
pub fn ratio(numerator: f64, denominator: f64) -> Option<f64> {
    (numerator.is_finite() && denominator.is_finite() && numerator >= 0.0 && denominator > 0.0)
        .then(|| numerator / denominator)
}

impl fmt::Display for Target {
    /// `PASS stack plant tick lateness p50 / floor (thread) p50 = 45.2 us / 40.1 us = 1.13x (target <= 1.2x)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.informational { "info" } else { self.verdict() };
        write!(f, "{verdict} {}", self.description)?;
        match self.ratio {
            Some(r) => write!(
                f,
                " = {:.1} us / {:.1} us = {r:.2}x ({} <= {}x)",
                self.numerator_us,
                self.denominator_us,
                if self.informational { "for reference" } else { "target" },
                self.max_ratio
            ),
            None => write!(f, ": no samples on one side (target <= {}x)", self.max_ratio),
        }
    }
}

/// The percentiles the targets are computed from.
#[derive(Debug, Clone, Copy)]
pub struct TargetInputs<'a> {
    pub floor_thread: &'a Percentiles,
    pub floor_cyclictest: Option<&'a Percentiles>,
    /// The floor thread waking the plant's way (pre-wake spin), when measured.
    pub floor_pre_wake: Option<&'a Percentiles>,
    pub plant_tick_lateness: &'a Percentiles,
    pub end_to_end: &'a Percentiles,
    pub event_round_trip: &'a Percentiles,
}

/// The bench's targets in print order: lateness / floor at p50 and p99, end-to-end / two round trips at p99.9,
/// then, when cyclictest ran, the lateness against its floor for reference.
pub fn targets(inputs: &TargetInputs<'_>) -> Vec<Target> {
    let lateness = inputs.plant_tick_lateness;
    let floor = inputs.floor_thread;
    let e2e = inputs.end_to_end;
    let rtt = inputs.event_round_trip;
    let mut out = vec![
        Target::new(
            "stack plant tick lateness p50 / floor (thread) p50".into(),
            lateness.p50,
            floor.p50,
            (lateness.count, floor.count),
            LATENESS_RATIO_TARGET,
            false,
        ),
        Target::new(
            "stack plant tick lateness p99 / floor (thread) p99".into(),
            lateness.p99,
            floor.p99,
            (lateness.count, floor.count),
            LATENESS_RATIO_TARGET,
            false,
        ),
        Target::new(
            "stack end-to-end p99.9 / (2 x iceoryx2 event round trip p99.9)".into(),
            e2e.p99_9,
            2.0 * rtt.p99_9,
            (e2e.count, rtt.count),
            END_TO_END_RATIO_TARGET,
            false,
        ),
    ];
    let references = [("cyclictest", inputs.floor_cyclictest), ("thread, pre-wake spin", inputs.floor_pre_wake)];
    for (name, reference) in references {
        let Some(reference) = reference else { continue };
        for (rank, stack, floor) in [("p50", lateness.p50, reference.p50), ("p99", lateness.p99, reference.p99)] {
            out.push(Target::new(
                format!("stack plant tick lateness {rank} / floor ({name}) {rank}"),
                stack,
                floor,
                (lateness.count, reference.count),
                LATENESS_RATIO_TARGET,
                true,
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(p50: f64, p99: f64, p99_9: f64, count: u64) -> Percentiles {
        Percentiles { p50, p90: p50, p99, p99_9, p99_99: p99_9, max: p99_9, count }
    }

    #[test]
    fn ratios_guard_their_inputs() {
        let cases = [
            ((10.0, 5.0), Some(2.0)),
            ((0.0, 5.0), Some(0.0)),
            ((10.0, 0.0), None),
            ((10.0, -1.0), None),
            ((-1.0, 5.0), None),
            ((f64::NAN, 5.0), None),
            ((10.0, f64::INFINITY), None),
        ];
        for ((numerator, denominator), expected) in cases {
            assert_eq!(ratio(numerator, denominator), expected, "{numerator} / {denominator}");
        }
    }

    /// (floor, lateness, end-to-end, round trip) -> the three verdicts.
    #[test]
    fn targets_pass_and_fail_at_their_bounds() {
        let floor = p(40.0, 80.0, 300.0, 1000);
        let cases: &[(Percentiles, Percentiles, Percentiles, [Option<bool>; 3])] = &[
            // 1.2x exactly passes; end-to-end exactly two round trips passes.
            (p(48.0, 96.0, 0.0, 1000), p(0.0, 0.0, 200.0, 1000), p(0.0, 0.0, 100.0, 1000), [Some(true); 3]),
            // Just over at p50, under at p99; end-to-end over two round trips.
            (
                p(48.1, 80.0, 0.0, 1000),
                p(0.0, 0.0, 200.1, 1000),
                p(0.0, 0.0, 100.0, 1000),
                [Some(false), Some(true), Some(false)],
            ),
            // Better than the floor passes (the floor is measured, the stack can be lucky).
            (p(30.0, 70.0, 0.0, 1000), p(0.0, 0.0, 50.0, 10), p(0.0, 0.0, 100.0, 10), [Some(true); 3]),
            // No stack samples: lateness and end-to-end are n/a.
            (p(0.0, 0.0, 0.0, 0), p(0.0, 0.0, 0.0, 0), p(0.0, 0.0, 100.0, 1000), [None; 3]),
            // No round trips: only the end-to-end target is n/a.
            (p(40.0, 80.0, 0.0, 1000), p(0.0, 0.0, 200.0, 1000), p(0.0, 0.0, 0.0, 0), [Some(true), Some(true), None]),
        ];
        for (lateness, e2e, rtt, expected) in cases {
            let inputs = TargetInputs {
                floor_thread: &floor,
                floor_cyclictest: None,
                floor_pre_wake: None,
                plant_tick_lateness: lateness,
                end_to_end: e2e,
                event_round_trip: rtt,
            };
            let got: Vec<Option<bool>> = targets(&inputs).iter().map(|t| t.pass).collect();
            assert_eq!(got, expected, "lateness {lateness:?}, e2e {e2e:?}, rtt {rtt:?}");
        }
    }

    #[test]
    fn the_end_to_end_target_divides_by_two_round_trips() {
        let (floor, lateness, e2e, rtt) =
            (p(40.0, 80.0, 0.0, 5), p(44.0, 88.0, 0.0, 5), p(0.0, 0.0, 150.0, 5), p(0.0, 0.0, 100.0, 5));
        let inputs = TargetInputs {
            floor_thread: &floor,
            floor_cyclictest: None,
            floor_pre_wake: None,
            plant_tick_lateness: &lateness,
            end_to_end: &e2e,
            event_round_trip: &rtt,
        };
        let t = &targets(&inputs)[2];
        assert_eq!((t.numerator_us, t.denominator_us, t.ratio), (150.0, 200.0, Some(0.75)));
        assert_eq!(
            t.to_string(),
            "PASS stack end-to-end p99.9 / (2 x iceoryx2 event round trip p99.9) = 150.0 us / 200.0 us = 0.75x (target <= 1x)"
        );
        let lateness_p50 = &targets(&inputs)[0];
        assert!((lateness_p50.ratio.unwrap() - 1.1).abs() < 1e-12);
    }

    #[test]
    fn cyclictest_adds_reference_lines_that_are_not_targets() {
        let (floor, cyclictest, lateness, e2e, rtt) = (
            p(40.0, 80.0, 0.0, 5),
            p(20.0, 40.0, 0.0, 5),
            p(44.0, 88.0, 0.0, 5),
            p(0.0, 0.0, 1.0, 5),
            p(0.0, 0.0, 1.0, 5),
        );
        let inputs = TargetInputs {
            floor_thread: &floor,
            floor_cyclictest: Some(&cyclictest),
            floor_pre_wake: None,
            plant_tick_lateness: &lateness,
            end_to_end: &e2e,
            event_round_trip: &rtt,
        };
        let all = targets(&inputs);
        assert_eq!(all.len(), 5);
        assert!(all[..3].iter().all(|t| !t.informational));
        assert!(all[3..].iter().all(|t| t.informational && t.pass == Some(false)));
        assert!(all[3]
            .to_string()
            .starts_with("info stack plant tick lateness p50 / floor (cyclictest) p50 = 44.0 us / 20.0 us = 2.20x"));
        // The pre-wake floor adds two more reference lines, after cyclictest's.
        let pre_wake = p(0.2, 90.0, 0.0, 5);
        let with_pre_wake = targets(&TargetInputs { floor_pre_wake: Some(&pre_wake), ..inputs });
        assert_eq!(with_pre_wake.len(), 7);
        assert!(with_pre_wake[5..].iter().all(|t| t.informational));
        assert!(with_pre_wake[6].to_string().starts_with(
            "info stack plant tick lateness p99 / floor (thread, pre-wake spin) p99 = 88.0 us / 90.0 us = 0.98x"
        ));
        let missing = Target::new("x".into(), 1.0, 0.0, (1, 0), 1.2, false);
        assert_eq!(
            (missing.verdict(), missing.to_string()),
            ("n/a ", "n/a  x: no samples on one side (target <= 1.2x)".into())
        );
    }
}
