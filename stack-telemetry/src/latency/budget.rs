//! The latency budget: what must hold after a run (bounds on percentiles and counters), loaded from TOML and
//! evaluated into a verdict that prints one PASS or FAIL line per check.

use std::collections::BTreeMap;
use std::fmt;
use std::io;
use std::path::{Path, PathBuf};

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use super::hist::{ns_to_us, value_at_percentile_ns, LatencySet};
use crate::record::StackCounters;

/// What must hold after a run: bounds on latency percentiles, on counters, and on the health of control.
#[derive(Clone, Debug, PartialEq)]
pub struct Budget {
    pub latency: Vec<LatencyBound>,
    pub count: Vec<CountBound>,
    pub control: Vec<ControlBound>,
}

/// A bound on one figure of control health supplied by the caller (`latched_hold_fraction`,
/// `band_violation_fraction`, `max_tracking_error_rad`, ...).
#[derive(Clone, Debug, PartialEq)]
pub struct ControlBound {
    pub metric: String,
    pub max: f64,
    /// Reported but not part of the verdict.
    pub informational: bool,
}

/// A bound on one percentile of one latency histogram.
#[derive(Clone, Debug, PartialEq)]
pub struct LatencyBound {
    pub metric: String,
    pub percentile: PercentileRank,
    pub max_us: f64,
    /// Reported but not part of the verdict.
    pub informational: bool,
}

/// A bound on one counter supplied by the caller.
#[derive(Clone, Debug, PartialEq)]
pub struct CountBound {
    pub metric: String,
    pub max: u64,
    /// Reported but not part of the verdict.
    pub informational: bool,
}

/// Which value of a histogram a bound holds: a percentile in (0, 100] or the maximum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PercentileRank {
    At(f64),
    Max,
}

impl fmt::Display for PercentileRank {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PercentileRank::At(p) => write!(f, "p{p}"),
            PercentileRank::Max => f.write_str("max"),
        }
    }
}

/// Why a budget could not be loaded. Schema errors (unknown or missing keys, wrong types) carry the TOML
/// parser's message with the key and its line; range errors name the entry's key, the value and the reason.
#[derive(Debug, thiserror::Error)]
pub enum BudgetLoadError {
    #[error("cannot read budget file `{path}`: {source}")]
    Read { path: PathBuf, source: io::Error },
    #[error("budget does not match the schema: {0}")]
    Parse(#[from] toml::de::Error),
    #[error("budget `{key}` = {value}: {reason}")]
    Invalid { key: String, value: String, reason: &'static str },
}

/// The budget file as written; validated into a [`Budget`].
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BudgetFile {
    #[serde(default)]
    latency: Vec<LatencyEntry>,
    #[serde(default)]
    count: Vec<CountEntry>,
    #[serde(default)]
    control: Vec<ControlEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ControlEntry {
    metric: String,
    max: f64,
    #[serde(default)]
    informational: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LatencyEntry {
    metric: String,
    percentile: PercentileValue,
    max_us: f64,
    #[serde(default)]
    informational: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CountEntry {
    metric: String,
    max: u64,
    #[serde(default)]
    informational: bool,
}

/// `percentile = 99.9`, `percentile = 99` or `percentile = "max"`, before validation.
enum PercentileValue {
    Number(f64),
    Word(String),
}

impl<'de> Deserialize<'de> for PercentileValue {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = PercentileValue;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a percentile in (0, 100] or \"max\"")
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<PercentileValue, E> {
                Ok(PercentileValue::Number(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<PercentileValue, E> {
                Ok(PercentileValue::Number(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<PercentileValue, E> {
                Ok(PercentileValue::Number(v as f64))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<PercentileValue, E> {
                Ok(PercentileValue::Word(v.to_owned()))
            }
        }
        deserializer.deserialize_any(Visitor)
    }
}

impl Budget {
    /// The embedded default budget, [`DEFAULT_BUDGET_TOML`](super::DEFAULT_BUDGET_TOML).
    pub fn default_budget() -> Budget {
        // The embedded text is fixed, and a unit test parses it.
        Self::from_toml_str(super::DEFAULT_BUDGET_TOML).expect("the embedded default budget parses")
    }

    /// Parses and validates a budget: every percentile in (0, 100] or `"max"`, every `max_us` finite and
    /// positive, every metric name non-empty. Whether a metric exists is checked by [`Budget::evaluate`].
    pub fn from_toml_str(text: &str) -> Result<Budget, BudgetLoadError> {
        let file: BudgetFile = toml::from_str(text)?;
        let invalid = |key: String, value: String, reason| BudgetLoadError::Invalid { key, value, reason };

        let mut latency = Vec::with_capacity(file.latency.len());
        for (index, entry) in file.latency.into_iter().enumerate() {
            if entry.metric.is_empty() {
                return Err(invalid(format!("latency[{index}].metric"), "\"\"".into(), "must name a histogram"));
            }
            let percentile = match entry.percentile {
                PercentileValue::Number(p) if p > 0.0 && p <= 100.0 => PercentileRank::At(p),
                PercentileValue::Word(word) if word == "max" => PercentileRank::Max,
                PercentileValue::Number(p) => {
                    return Err(invalid(
                        format!("latency[{index}].percentile"),
                        p.to_string(),
                        "must be in (0, 100] or \"max\"",
                    ));
                }
                PercentileValue::Word(word) => {
                    return Err(invalid(
                        format!("latency[{index}].percentile"),
                        format!("{word:?}"),
                        "must be in (0, 100] or \"max\"",
                    ));
                }
            };
            if !(entry.max_us.is_finite() && entry.max_us > 0.0) {
                return Err(invalid(
                    format!("latency[{index}].max_us"),
                    entry.max_us.to_string(),
                    "must be finite and positive",
                ));
            }
            latency.push(LatencyBound {
                metric: entry.metric,
                percentile,
                max_us: entry.max_us,
                informational: entry.informational,
            });
        }

        let mut count = Vec::with_capacity(file.count.len());
        for (index, entry) in file.count.into_iter().enumerate() {
            if entry.metric.is_empty() {
                return Err(invalid(format!("count[{index}].metric"), "\"\"".into(), "must name a counter"));
            }
            count.push(CountBound { metric: entry.metric, max: entry.max, informational: entry.informational });
        }

        let mut control = Vec::with_capacity(file.control.len());
        for (index, entry) in file.control.into_iter().enumerate() {
            if entry.metric.is_empty() {
                return Err(invalid(format!("control[{index}].metric"), "\"\"".into(), "must name a figure"));
            }
            if !(entry.max.is_finite() && entry.max >= 0.0) {
                return Err(invalid(
                    format!("control[{index}].max"),
                    entry.max.to_string(),
                    "must be finite and not negative",
                ));
            }
            control.push(ControlBound { metric: entry.metric, max: entry.max, informational: entry.informational });
        }

        Ok(Budget { latency, count, control })
    }

    /// Reads and parses a budget file.
    pub fn from_path(path: &Path) -> Result<Budget, BudgetLoadError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| BudgetLoadError::Read { path: path.to_path_buf(), source })?;
        Budget::from_toml_str(&text)
    }

    /// Checks every bound against the run-total histograms, the counters and the control figures, one line per
    /// bound in file order (latency bounds, then counters, then control).
    ///
    /// A bound on a metric that is not there fails with the note "unknown metric", informational or not; a
    /// latency bound on an empty histogram fails with "no samples". The verdict passes when every line that
    /// is not informational passes.
    pub fn evaluate<H: HistogramSource + ?Sized>(
        &self,
        histograms: &H,
        counters: &BTreeMap<String, u64>,
        control: &BTreeMap<String, f64>,
    ) -> BudgetVerdict {
        let mut lines = Vec::with_capacity(self.latency.len() + self.count.len() + self.control.len());
        for bound in &self.latency {
            let description = format!("{} {}", bound.metric, bound.percentile);
            let (measured, pass, note) = match histograms.histogram(&bound.metric) {
                None => (f64::NAN, false, Some(BudgetNote::UnknownMetric)),
                Some(h) if h.is_empty() => (f64::NAN, false, Some(BudgetNote::NoSamples)),
                Some(h) => {
                    let value_ns = match bound.percentile {
                        PercentileRank::At(p) => value_at_percentile_ns(h, p),
                        PercentileRank::Max => h.max(),
                    };
                    let measured = ns_to_us(value_ns);
                    (measured, measured <= bound.max_us, None)
                }
            };
            lines.push(BudgetLine {
                description,
                measured,
                bound: bound.max_us,
                pass,
                unit: BudgetUnit::Us,
                informational: bound.informational,
                note,
            });
        }
        for bound in &self.count {
            let (measured, pass, note) = match counters.get(&bound.metric) {
                None => (f64::NAN, false, Some(BudgetNote::UnknownMetric)),
                Some(&value) => (value as f64, value <= bound.max, None),
            };
            lines.push(BudgetLine {
                description: bound.metric.clone(),
                measured,
                bound: bound.max as f64,
                pass,
                unit: BudgetUnit::Count,
                informational: bound.informational,
                note,
            });
        }
        for bound in &self.control {
            let (measured, pass, note) = match control.get(&bound.metric) {
                None => (f64::NAN, false, Some(BudgetNote::UnknownMetric)),
                // A figure that could not be measured (NaN) does not pass.
                Some(&value) => (value, value <= bound.max, None),
            };
            let unit = if bound.metric.ends_with("_rad") { BudgetUnit::Rad } else { BudgetUnit::Fraction };
            lines.push(BudgetLine {
                description: bound.metric.clone(),
                measured,
                bound: bound.max,
                pass,
                unit,
                informational: bound.informational,
                note,
            });
        }
        let pass =
            lines.iter().all(|line| line.pass || (line.informational && line.note != Some(BudgetNote::UnknownMetric)));
        BudgetVerdict { pass, lines }
    }
}

/// Where [`Budget::evaluate`] finds a run's histograms (ns) by name.
pub trait HistogramSource {
    fn histogram(&self, name: &str) -> Option<&Histogram<u64>>;
}

impl HistogramSource for LatencySet {
    fn histogram(&self, name: &str) -> Option<&Histogram<u64>> {
        self.id(name).and_then(|id| self.total(id))
    }
}

impl HistogramSource for BTreeMap<String, Histogram<u64>> {
    fn histogram(&self, name: &str) -> Option<&Histogram<u64>> {
        self.get(name)
    }
}

/// The outcome of a budget: `budget` in `summary.json`. Its `Display` prints one line per check.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BudgetVerdict {
    pub pass: bool,
    pub lines: Vec<BudgetLine>,
}

/// One check of a budget. `measured` is NaN (`null` in JSON) when there was nothing to measure; `note`
/// then says why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BudgetLine {
    /// Metric and, for latencies, the percentile: `end_to_end p99.9`.
    pub description: String,
    pub measured: f64,
    pub bound: f64,
    pub pass: bool,
    pub unit: BudgetUnit,
    /// Reported but not part of the verdict.
    pub informational: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<BudgetNote>,
}

/// Unit of a budget line's `measured` and `bound`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BudgetUnit {
    /// Microseconds.
    Us,
    /// A plain count.
    Count,
    /// A share of the run's cycles, 0 to 1.
    Fraction,
    /// Radians (or metres, for a prismatic joint).
    Rad,
}

/// Why a budget line has nothing measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BudgetNote {
    /// No histogram or counter of that name.
    UnknownMetric,
    /// The histogram has no sample.
    NoSamples,
}

impl fmt::Display for BudgetNote {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            BudgetNote::UnknownMetric => "unknown metric",
            BudgetNote::NoSamples => "no samples",
        })
    }
}

impl fmt::Display for BudgetLine {
    /// `PASS end_to_end p99.9 = 312.4 us <= 500 us`, `FAIL lost_cycles = 3 > 0`,
    /// `FAIL end_to_edn p99: unknown metric (bound 250 us)`; informational lines end in `(informational)`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let verdict = if self.pass { "PASS" } else { "FAIL" };
        let unit = match self.unit {
            BudgetUnit::Us => " us",
            BudgetUnit::Count | BudgetUnit::Fraction => "",
            BudgetUnit::Rad => " rad",
        };
        match self.note {
            Some(note) => write!(f, "{verdict} {}: {note} (bound {}{unit})", self.description, self.bound)?,
            None => {
                let relation = if self.pass { "<=" } else { ">" };
                match self.unit {
                    BudgetUnit::Us => write!(f, "{verdict} {} = {:.1}{unit}", self.description, self.measured)?,
                    BudgetUnit::Count => write!(f, "{verdict} {} = {}", self.description, self.measured)?,
                    BudgetUnit::Fraction => write!(f, "{verdict} {} = {:.4}", self.description, self.measured)?,
                    BudgetUnit::Rad => write!(f, "{verdict} {} = {:.3e}{unit}", self.description, self.measured)?,
                }
                write!(f, " {relation} {}{unit}", self.bound)?;
            }
        }
        if self.informational {
            f.write_str(" (informational)")?;
        }
        Ok(())
    }
}

impl fmt::Display for BudgetVerdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for line in &self.lines {
            writeln!(f, "{line}")?;
        }
        Ok(())
    }
}

/// The counters the budget can name.
pub fn budget_counters(c: &StackCounters) -> BTreeMap<String, u64> {
    [
        (super::DEADLINE_MISSES_STACK, c.deadline_misses_stack),
        (super::LOST_CYCLES, c.lost_cycles),
        ("deadline_misses", c.deadline_misses),
        ("deadline_misses_plant_wakeup", c.deadline_misses_plant_wakeup),
        ("deadline_misses_vcpu_away", c.deadline_misses_vcpu_away),
        ("deadline_misses_injected", c.deadline_misses_injected),
        ("hold_cycles", c.hold_cycles),
        ("non_finite_applied", c.non_finite_applied),
        ("bad_torque_published", c.bad_torque_published),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The control figures the budget's `[[control]]` bounds name, of a run of `records` cycles: the share of them
/// the latched hold was in charge, the share outside the band, and the largest tracking error on any joint after
/// the metrics' start. NaN (not measured, so failing) when nothing was recorded.
pub fn control_values(
    records: u64,
    hold_latched: u64,
    band_violations: u64,
    max_error_rad: f64,
) -> BTreeMap<String, f64> {
    let share = |n: u64| if records == 0 { f64::NAN } else { n as f64 / records as f64 };
    [
        ("latched_hold_fraction", share(hold_latched)),
        ("band_violation_fraction", share(band_violations)),
        ("max_tracking_error_rad", if records == 0 { f64::NAN } else { max_error_rad }),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect()
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::super::test_support::*;
    use super::super::*;
    use super::*;

    fn parse(text: &str) -> Budget {
        Budget::from_toml_str(text).unwrap_or_else(|e| panic!("budget does not parse: {e}\n{text}"))
    }

    #[test]
    fn default_budget_parses_and_names_the_stack_metrics() {
        let budget = parse(DEFAULT_BUDGET_TOML);
        let latency: Vec<(&str, PercentileRank, f64, bool)> =
            budget.latency.iter().map(|b| (b.metric.as_str(), b.percentile, b.max_us, b.informational)).collect();
        assert_eq!(
            latency,
            [
                (END_TO_END, PercentileRank::At(99.0), 250.0, false),
                (END_TO_END, PercentileRank::At(99.9), 500.0, false),
                (PLANT_TICK_LATENESS, PercentileRank::At(99.0), 250.0, true),
            ]
        );
        let count: Vec<(&str, u64, bool)> =
            budget.count.iter().map(|b| (b.metric.as_str(), b.max, b.informational)).collect();
        assert_eq!(count, [(DEADLINE_MISSES_STACK, 0, false), (LOST_CYCLES, 0, false)]);
        assert!(budget.latency.iter().all(|b| STACK_HISTOGRAMS.contains(&b.metric.as_str())));
    }

    #[test]
    fn budget_accepts_integer_percentiles_max_and_an_empty_file() {
        let budget = parse(
            "[[latency]]\nmetric = \"a\"\npercentile = 99\nmax_us = 1\n\
             [[latency]]\nmetric = \"a\"\npercentile = \"max\"\nmax_us = 2.5\n",
        );
        assert_eq!(budget.latency[0].percentile, PercentileRank::At(99.0));
        assert_eq!(budget.latency[1].percentile, PercentileRank::Max);
        assert_eq!(parse(""), Budget { latency: Vec::new(), count: Vec::new(), control: Vec::new() });
    }

    #[test]
    fn budget_errors_name_the_key_the_value_and_the_reason() {
        const OK: &str = "[[latency]]\nmetric = \"end_to_end\"\npercentile = 99.9\nmax_us = 500.0\n";
        // (budget text, fragments the message must contain)
        let cases: &[(String, &[&str])] = &[
            (OK.replace("max_us", "maxus"), &["maxus"]),
            (OK.replace("99.9", "0"), &["`latency[0].percentile` = 0", "(0, 100]"]),
            (OK.replace("99.9", "-1.0"), &["`latency[0].percentile` = -1", "(0, 100]"]),
            (OK.replace("99.9", "100.5"), &["`latency[0].percentile` = 100.5"]),
            (OK.replace("99.9", "nan"), &["`latency[0].percentile` = NaN"]),
            (OK.replace("99.9", "\"p99\""), &["`latency[0].percentile` = \"p99\"", "\"max\""]),
            (OK.replace("99.9", "true"), &["percentile", "(0, 100] or \"max\""]),
            (format!("{OK}{}", OK.replace("500.0", "-1.0")), &["`latency[1].max_us` = -1", "finite and positive"]),
            (OK.replace("500.0", "inf"), &["`latency[0].max_us` = inf"]),
            (OK.replace("500.0", "0.0"), &["`latency[0].max_us` = 0"]),
            (OK.replace("\"end_to_end\"", "\"\""), &["`latency[0].metric`"]),
            (OK.replace("metric = \"end_to_end\"\n", ""), &["metric"]),
            (OK.replace("[[latency]]", "[[latencies]]"), &["latencies"]),
            ("[[count]]\nmetric = \"lost_cycles\"\nmax = -1\n".into(), &["max", "-1"]),
            ("[[count]]\nmetric = \"lost_cycles\"\nmax = 0\nmin = 0\n".into(), &["min"]),
            ("[[count]]\nmetric = \"\"\nmax = 0\n".into(), &["`count[0].metric`"]),
        ];
        for (text, fragments) in cases {
            match Budget::from_toml_str(text) {
                Ok(b) => panic!("accepted {b:?} from\n{text}"),
                Err(e) => {
                    let message = e.to_string();
                    for fragment in *fragments {
                        assert!(message.contains(fragment), "`{fragment}` missing from `{message}` for\n{text}");
                    }
                }
            }
        }
    }

    fn line<'a>(verdict: &'a BudgetVerdict, description: &str) -> &'a BudgetLine {
        verdict
            .lines
            .iter()
            .find(|l| l.description == description)
            .unwrap_or_else(|| panic!("no line `{description}` in\n{verdict}"))
    }

    #[test]
    fn evaluation_passes_and_fails_the_right_lines() {
        let mut histograms = BTreeMap::new();
        histograms.insert(END_TO_END.to_owned(), histogram_us(1..=1000));
        histograms.insert(PLANT_TICK_LATENESS.to_owned(), histogram_us([]));
        let counters: BTreeMap<String, u64> =
            [(DEADLINE_MISSES_STACK.to_owned(), 0), (LOST_CYCLES.to_owned(), 3)].into_iter().collect();
        let budget = parse(
            r#"
            [[latency]]
            metric = "end_to_end"
            percentile = 99.0
            max_us = 995.0
            [[latency]]
            metric = "end_to_end"
            percentile = 99.9
            max_us = 500.0
            [[latency]]
            metric = "end_to_end"
            percentile = "max"
            max_us = 2000.0
            [[latency]]
            metric = "end_to_edn"
            percentile = 50
            max_us = 1.0
            [[latency]]
            metric = "plant_tick_lateness"
            percentile = 99
            max_us = 250.0
            informational = true
            [[count]]
            metric = "deadline_misses_stack"
            max = 0
            [[count]]
            metric = "lost_cycles"
            max = 0
            [[count]]
            metric = "restarts"
            max = 5
            "#,
        );
        let verdict = budget.evaluate(&histograms, &counters, &BTreeMap::new());
        // (description, pass, measured: None for NaN, note)
        let expected: &[(&str, bool, Option<f64>, Option<BudgetNote>)] = &[
            ("end_to_end p99", true, Some(990.0), None),
            ("end_to_end p99.9", false, Some(999.0), None),
            ("end_to_end max", true, Some(1000.0), None),
            ("end_to_edn p50", false, None, Some(BudgetNote::UnknownMetric)),
            ("plant_tick_lateness p99", false, None, Some(BudgetNote::NoSamples)),
            ("deadline_misses_stack", true, Some(0.0), None),
            ("lost_cycles", false, Some(3.0), None),
            ("restarts", false, None, Some(BudgetNote::UnknownMetric)),
        ];
        assert_eq!(verdict.lines.len(), expected.len(), "{verdict}");
        for &(description, pass, measured, note) in expected {
            let l = line(&verdict, description);
            assert_eq!(l.pass, pass, "{l}");
            assert_eq!(l.note, note, "{l}");
            match measured {
                None => assert!(l.measured.is_nan(), "{l}"),
                Some(m) if l.unit == BudgetUnit::Us => check_hdr(description, l.measured, m),
                Some(m) => assert_eq!(l.measured, m, "{l}"),
            }
        }
        assert!(!verdict.pass);

        // Only the informational line fails: the verdict passes.
        let passing = Budget {
            latency: budget.latency.iter().filter(|b| b.max_us != 500.0 && b.metric != "end_to_edn").cloned().collect(),
            count: budget.count.iter().filter(|b| b.metric == DEADLINE_MISSES_STACK).cloned().collect(),
            control: Vec::new(),
        };
        let verdict = passing.evaluate(&histograms, &counters, &BTreeMap::new());
        assert_eq!(verdict.lines.len(), 4, "{verdict}");
        assert!(verdict.pass, "{verdict}");

        // An unknown metric fails the verdict even on an informational line: a typo must not hide a check.
        let mut typo = passing.clone();
        typo.latency.push(LatencyBound {
            metric: "typo".into(),
            percentile: PercentileRank::Max,
            max_us: 1.0,
            informational: true,
        });
        assert!(!typo.evaluate(&histograms, &counters, &BTreeMap::new()).pass);
    }

    #[test]
    fn evaluation_reads_a_latency_set() {
        let mut set = set_of(STACK_HISTOGRAMS);
        let e2e = id(&set, END_TO_END);
        for v in 1..=1000 {
            set.record(e2e, v * 100); // 0.1 .. 100 us.
        }
        let counters: BTreeMap<String, u64> =
            [(DEADLINE_MISSES_STACK.to_owned(), 0), (LOST_CYCLES.to_owned(), 0)].into_iter().collect();
        let healthy: BTreeMap<String, f64> = [
            ("latched_hold_fraction".to_owned(), 0.0),
            ("band_violation_fraction".to_owned(), 0.0),
            ("max_tracking_error_rad".to_owned(), 2e-4),
        ]
        .into_iter()
        .collect();
        let verdict = parse(DEFAULT_BUDGET_TOML).evaluate(&set, &counters, &healthy);
        assert!(verdict.pass, "{verdict}");
        check_hdr("p99.9", line(&verdict, "end_to_end p99.9").measured, 99.9);
        // The plant's lateness has no samples, and its line is informational.
        assert_eq!(line(&verdict, "plant_tick_lateness p99").note, Some(BudgetNote::NoSamples));
    }

    /// The default budget fails a run that lost control however good its latency: held for most of its cycles, out
    /// of the band, or far off the reference; and a figure that is missing or NaN does not pass.
    #[test]
    fn the_default_budget_fails_a_run_that_lost_control() {
        let mut set = set_of(STACK_HISTOGRAMS);
        let e2e = id(&set, END_TO_END);
        for v in 1..=1000 {
            set.record(e2e, v * 100);
        }
        let counters: BTreeMap<String, u64> =
            [(DEADLINE_MISSES_STACK.to_owned(), 0), (LOST_CYCLES.to_owned(), 0)].into_iter().collect();
        let figures = |latched: f64, band: f64, error: f64| -> BTreeMap<String, f64> {
            [
                ("latched_hold_fraction".to_owned(), latched),
                ("band_violation_fraction".to_owned(), band),
                ("max_tracking_error_rad".to_owned(), error),
            ]
            .into_iter()
            .collect()
        };
        let budget = parse(DEFAULT_BUDGET_TOML);
        let cases = [
            ("healthy", figures(0.0, 0.0, 2e-4), None),
            ("held for every cycle", figures(1.0, 0.9888, 0.17), Some("latched_hold_fraction")),
            ("lost a joint", figures(0.55, 0.5, 2.0), Some("max_tracking_error_rad")),
            ("out of the band", figures(0.0, 0.2, 0.01), Some("band_violation_fraction")),
            ("not measured", figures(0.0, 0.0, f64::NAN), Some("max_tracking_error_rad")),
        ];
        for (case, control, failing) in cases {
            let verdict = budget.evaluate(&set, &counters, &control);
            assert_eq!(verdict.pass, failing.is_none(), "{case}: {verdict}");
            if let Some(metric) = failing {
                assert!(!line(&verdict, metric).pass, "{case}: {verdict}");
            }
        }
        let missing = budget.evaluate(&set, &counters, &BTreeMap::new());
        assert_eq!(line(&missing, "latched_hold_fraction").note, Some(BudgetNote::UnknownMetric));
        let printed = budget.evaluate(&set, &counters, &figures(0.55, 0.5, 2.0)).to_string();
        assert!(printed.contains("FAIL latched_hold_fraction = 0.5500 > 0.01"), "{printed}");
        assert!(printed.contains("FAIL max_tracking_error_rad = 2.000e0 rad > 0.05 rad"), "{printed}");
    }

    #[test]
    fn budget_lines_print_pass_or_fail_with_the_numbers() {
        let us = |description: &str, measured, bound, pass| BudgetLine {
            description: description.into(),
            measured,
            bound,
            pass,
            unit: BudgetUnit::Us,
            informational: false,
            note: None,
        };
        let cases = [
            (us("end_to_end p99.9", 312.4, 500.0, true), "PASS end_to_end p99.9 = 312.4 us <= 500 us"),
            (us("end_to_end p99", 612.449, 250.0, false), "FAIL end_to_end p99 = 612.4 us > 250 us"),
            (
                BudgetLine { informational: true, ..us("plant_tick_lateness p99", 12.0, 250.5, true) },
                "PASS plant_tick_lateness p99 = 12.0 us <= 250.5 us (informational)",
            ),
            (
                BudgetLine { note: Some(BudgetNote::UnknownMetric), ..us("end_to_edn max", f64::NAN, 250.0, false) },
                "FAIL end_to_edn max: unknown metric (bound 250 us)",
            ),
            (BudgetLine { unit: BudgetUnit::Count, ..us("lost_cycles", 3.0, 0.0, false) }, "FAIL lost_cycles = 3 > 0"),
            (
                BudgetLine { unit: BudgetUnit::Count, ..us("deadline_misses_stack", 0.0, 0.0, true) },
                "PASS deadline_misses_stack = 0 <= 0",
            ),
        ];
        for (l, expected) in &cases {
            assert_eq!(l.to_string(), *expected);
        }
        let verdict = BudgetVerdict { pass: false, lines: cases.iter().map(|(l, _)| l.clone()).collect() };
        let printed = verdict.to_string();
        assert_eq!(printed.lines().collect::<Vec<_>>(), cases.iter().map(|(_, e)| *e).collect::<Vec<_>>());
    }

    #[test]
    fn verdict_serializes_for_the_summary() {
        let mut histograms = BTreeMap::new();
        histograms.insert(END_TO_END.to_owned(), histogram_us([100]));
        let budget = parse(
            "[[latency]]\nmetric = \"end_to_end\"\npercentile = 99\nmax_us = 250\n[[count]]\nmetric = \"x\"\nmax = 0\n",
        );
        let json = serde_json::to_value(budget.evaluate(&histograms, &BTreeMap::new(), &BTreeMap::new()))
            .expect("verdict serializes");
        assert_eq!(json["pass"], false);
        let first = &json["lines"][0];
        assert_eq!(first["description"], "end_to_end p99");
        assert_eq!(first["bound"], 250.0);
        assert_eq!(first["pass"], true);
        assert_eq!(first["unit"], "us");
        assert!(first.get("note").is_none());
        assert!((first["measured"].as_f64().expect("a number") - 100.0).abs() < 0.1);
        let second = &json["lines"][1];
        assert_eq!(second["measured"], serde_json::Value::Null);
        assert_eq!(second["note"], "unknown_metric");
        assert_eq!(second["unit"], "count");
    }
}
