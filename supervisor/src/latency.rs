//! Latency measurement of a run: a fixed set of named HDR histograms, their HdrHistogram interval log, the
//! percentile summary and the budget that says what must hold.
//!
//! - [`LatencySet`] owns one interval histogram and one run-total histogram per name. Values are nanoseconds,
//!   tracked from 1 ns to 10 s with 3 significant digits; every histogram is created with those bounds when the
//!   set is built and is never resized, so [`LatencySet::record`] neither allocates nor panics (it saturates).
//! - About once a second the caller closes the current interval with [`LatencySet::tick_interval`]: each
//!   interval histogram is appended to the set's pending interval log text in the standard V2 format (one line
//!   per histogram, tagged `Tag=<name>`, compressed as the Java tools expect) and cleared. The caller moves
//!   the pending text to `latency.hlog` with [`LatencySet::drain_log`].
//! - After the run, [`LatencySet::summary`] gives [`Percentiles`] in microseconds per name (`latency_us` in
//!   `summary.json`), and a [`Budget`] (TOML) is evaluated against the totals and the caller's counters into a
//!   [`BudgetVerdict`] that prints one PASS or FAIL line per check.

use std::collections::BTreeMap;
use std::fmt;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::{V2DeflateSerializeError, V2DeflateSerializer};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// File name of a run's interval log, in the run's output folder.
pub const HLOG_FILE_NAME: &str = "latency.hlog";

/// Lowest value a histogram discerns (ns).
pub const LOWEST_DISCERNIBLE_NS: u64 = 1;
/// Highest value a histogram tracks (ns); larger values are recorded as this one.
pub const HIGHEST_TRACKABLE_NS: u64 = 10_000_000_000;
/// Significant decimal digits of every histogram: values are kept within 0.1 %.
pub const SIGNIFICANT_DIGITS: u8 = 3;

/// Nanoseconds per microsecond, the unit of the summary and the budget.
const NS_PER_US: f64 = 1_000.0;
/// Initial capacity of the pending interval log text: a few intervals of a dozen histograms.
const LOG_TEXT_CAPACITY: usize = 64 * 1024;

/// Plant tick lateness against the absolute 1 ms grid.
pub const PLANT_TICK_LATENESS: &str = "plant_tick_lateness";
/// Hop: state x_k stamped by the plant -> received by the observer.
pub const HOP_STATE_TO_OBSERVER: &str = "hop_state_to_observer";
/// Hop: state x_k stamped by the plant -> received by the controller.
pub const HOP_STATE_TO_CONTROLLER: &str = "hop_state_to_controller";
/// Hop: estimate Delta_hat_k stamped by the observer -> received by the controller.
pub const HOP_ESTIMATE_TO_CONTROLLER: &str = "hop_estimate_to_controller";
/// Hop: command u_k stamped by the controller -> received by the supervisor.
pub const HOP_COMMAND_TO_SUPERVISOR: &str = "hop_command_to_supervisor";
/// Hop: actuator command k stamped by the supervisor -> received by the plant.
pub const HOP_ACTUATOR_TO_PLANT: &str = "hop_actuator_to_plant";
/// End to end: x_k sent by the plant -> actuator command k received by the plant.
pub const END_TO_END: &str = "end_to_end";
/// Compute time of one observer step.
pub const COMPUTE_OBSERVER: &str = "compute_observer";
/// Compute time of one controller step.
pub const COMPUTE_CONTROLLER: &str = "compute_controller";
/// Compute time of one supervisor gate step.
pub const COMPUTE_SUPERVISOR: &str = "compute_supervisor";
/// Compute time of one plant step.
pub const COMPUTE_PLANT: &str = "compute_plant";
/// When the gate decided, after t_k.
pub const GATE_DECISION_AFTER_TICK: &str = "gate_decision_after_tick";

/// The stack's histograms, in the order they appear in each interval of the log.
pub const STACK_HISTOGRAMS: &[&str] = &[
    PLANT_TICK_LATENESS,
    HOP_STATE_TO_OBSERVER,
    HOP_STATE_TO_CONTROLLER,
    HOP_ESTIMATE_TO_CONTROLLER,
    HOP_COMMAND_TO_SUPERVISOR,
    HOP_ACTUATOR_TO_PLANT,
    END_TO_END,
    COMPUTE_OBSERVER,
    COMPUTE_CONTROLLER,
    COMPUTE_SUPERVISOR,
    COMPUTE_PLANT,
    GATE_DECISION_AFTER_TICK,
];

/// Counter: deadline misses attributable to the stack (not to a fault that a test injected).
pub const DEADLINE_MISSES_STACK: &str = "deadline_misses_stack";
/// Counter: cycles missing from the record (gaps in the seq).
pub const LOST_CYCLES: &str = "lost_cycles";

/// The budget a run is held to when no budget file is given.
pub const DEFAULT_BUDGET_TOML: &str = r#"# Default latency budget of a run.
[[latency]]
metric = "end_to_end"
percentile = 99.0
max_us = 250.0

[[latency]]
metric = "end_to_end"
percentile = 99.9
max_us = 500.0

# The plant's wake-up lateness is the machine's, not the stack's: reported, not held.
[[latency]]
metric = "plant_tick_lateness"
percentile = 99.0
max_us = 250.0
informational = true

[[count]]
metric = "deadline_misses_stack"
max = 0

[[count]]
metric = "lost_cycles"
max = 0
"#;

// ------------------------------------------------------------------------------------------------------------
// The histogram set
// ------------------------------------------------------------------------------------------------------------

/// Handle of one histogram of a [`LatencySet`], from [`LatencySet::id`] or [`LatencySet::ids`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct HistId(usize);

/// Why a [`LatencySet`] could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LatencySetCreateError {
    #[error("latency histogram name #{index} is empty")]
    EmptyName { index: usize },
    #[error("latency histogram name `{name}` contains a comma, a space or a line break, which an interval log tag cannot hold")]
    InvalidName { name: String },
    #[error("latency histogram name `{name}` is given twice")]
    DuplicateName { name: String },
    #[error("cannot create a latency histogram from {low} ns to {high} ns with {digits} significant digits: {reason}")]
    Histogram { low: u64, high: u64, digits: u8, reason: String },
}

/// Why an interval could not be written to the interval log. The interval is closed all the same: the
/// histograms that failed are missing from the log, their samples are still in the totals.
#[derive(Debug, thiserror::Error)]
pub enum IntervalCloseError {
    #[error("cannot write the interval of latency histogram `{name}` to the interval log: {source}")]
    Serialize {
        name: String,
        #[source]
        source: hdrhistogram::serialization::interval_log::IntervalLogWriterError<V2DeflateSerializeError>,
    },
    #[error("cannot start an interval log line: {0}")]
    Io(#[from] io::Error),
}

/// One named histogram: the open interval and the run total.
struct Slot {
    name: String,
    interval: Histogram<u64>,
    total: Histogram<u64>,
}

/// A fixed set of named latency histograms (ns), with interval logging.
///
/// Built once at start; recording is allocation-free and cannot panic. Interval boundaries
/// ([`LatencySet::tick_interval`]) serialize and may allocate; they belong off the hot path.
pub struct LatencySet {
    slots: Vec<Slot>,
    /// CLOCK_MONOTONIC (or simulated) time at which the run began; interval timestamps count from here.
    start_ns: u64,
    /// Start of the open interval, on the same clock as `start_ns`.
    interval_start_ns: u64,
    serializer: V2DeflateSerializer,
    /// Interval log text not yet handed to the caller (header first, then interval lines).
    log_text: Vec<u8>,
}

impl LatencySet {
    /// Builds one interval and one total histogram per name (1 ns .. 10 s, 3 significant digits) and
    /// writes the interval log header.
    ///
    /// `start_ns` is the run's start on the clock that the caller passes to [`LatencySet::tick_interval`]
    /// (CLOCK_MONOTONIC in realtime, simulated time offline); `start_wall` is the same instant on the wall
    /// clock, written as the log's `StartTime` and `BaseTime`. Interval timestamps in the log are seconds
    /// since `start_ns`. Names become log tags: non-empty, unique, without `,`, spaces or line breaks.
    pub fn new(names: &[&str], start_ns: u64, start_wall: SystemTime) -> Result<LatencySet, LatencySetCreateError> {
        let mut slots: Vec<Slot> = Vec::with_capacity(names.len());
        for (index, &name) in names.iter().enumerate() {
            if name.is_empty() {
                return Err(LatencySetCreateError::EmptyName { index });
            }
            if Tag::new(name).is_none() {
                return Err(LatencySetCreateError::InvalidName { name: name.to_owned() });
            }
            if slots.iter().any(|slot| slot.name == name) {
                return Err(LatencySetCreateError::DuplicateName { name: name.to_owned() });
            }
            slots.push(Slot { name: name.to_owned(), interval: new_histogram()?, total: new_histogram()? });
        }

        let mut set = LatencySet {
            slots,
            start_ns,
            interval_start_ns: start_ns,
            serializer: V2DeflateSerializer::new(),
            log_text: Vec::with_capacity(LOG_TEXT_CAPACITY),
        };
        set.write_log_header(start_wall);
        Ok(set)
    }

    /// Writes the header in the order the Java `HistogramLogWriter` does: comments, format version,
    /// StartTime, BaseTime, legend.
    fn write_log_header(&mut self, start_wall: SystemTime) {
        let mut builder = IntervalLogWriterBuilder::new();
        builder
            .add_comment("Latency histograms of one run of the control stack; values in nanoseconds.")
            .add_comment("Each interval holds one histogram per metric, tagged with the metric's name.")
            .add_comment("[Histogram log format version 1.3]")
            .with_start_time(start_wall)
            .with_base_time(start_wall);
        // Writing to a Vec cannot fail; the writer is dropped at once, only its header stays.
        let _ = builder.begin_log_with(&mut self.log_text, &mut self.serializer);
        self.log_text.extend_from_slice(
            b"\"StartTimestamp\",\"Interval_Length\",\"Interval_Max\",\"Interval_Compressed_Histogram\"\n",
        );
    }

    /// Adds the run totals of `other` to this set's, name by name (names only in `other` are left out): the
    /// totals of a measurement taken in several runs. Intervals and the log are not merged.
    pub fn add_totals(&mut self, other: &LatencySet) {
        for slot in &mut self.slots {
            if let Some(theirs) = other.slots.iter().find(|s| s.name == slot.name) {
                // Both come from `new_histogram` with the same bounds: adding cannot overflow the range.
                let _ = slot.total.add(&theirs.total);
            }
        }
    }

    /// Handle of the histogram called `name`, if the set has one.
    pub fn id(&self, name: &str) -> Option<HistId> {
        self.slots.iter().position(|slot| slot.name == name).map(HistId)
    }

    /// Handles and names of all histograms, in construction order.
    #[cfg_attr(not(test), allow(dead_code))]
    pub fn ids(&self) -> impl Iterator<Item = (HistId, &str)> + '_ {
        self.slots.iter().enumerate().map(|(index, slot)| (HistId(index), slot.name.as_str()))
    }

    /// Records one value (ns) into the open interval and the run total of histogram `id`.
    ///
    /// Hot path: no allocation, no panic. Values above 10 s are recorded as 10 s; an `id` of another set
    /// that is out of range here is ignored.
    #[inline]
    pub fn record(&mut self, id: HistId, value_ns: u64) {
        debug_assert!(id.0 < self.slots.len(), "HistId {} out of range for a set of {}", id.0, self.slots.len());
        if let Some(slot) = self.slots.get_mut(id.0) {
            slot.interval.saturating_record(value_ns);
            slot.total.saturating_record(value_ns);
        }
    }

    /// Records the time from `from_ns` to `to_ns` (ns, same clock); a negative span (clock skew between
    /// stamps) is recorded as 0.
    #[inline]
    pub fn record_elapsed(&mut self, id: HistId, from_ns: u64, to_ns: u64) {
        self.record(id, to_ns.saturating_sub(from_ns));
    }

    /// Closes the open interval at `now_ns` (same clock as `start_ns`): appends every interval histogram,
    /// empty ones included, to the pending log text tagged with its name, clears it and opens the next
    /// interval at `now_ns`. Call it about once a second and once more at the end of the run. A `now_ns` not
    /// after the open interval's start closes nothing.
    ///
    /// Off the hot path: it compresses each histogram and may allocate.
    pub fn tick_interval(&mut self, now_ns: u64) -> Result<(), IntervalCloseError> {
        if now_ns <= self.interval_start_ns {
            return Ok(());
        }
        let start = Duration::from_nanos(self.interval_start_ns.saturating_sub(self.start_ns));
        let duration = Duration::from_nanos(now_ns - self.interval_start_ns);
        self.interval_start_ns = now_ns;

        // The crate's log writer borrows its output and serializer for its whole life, so one without any
        // header is made per interval; it writes nothing until a histogram is written.
        let mut writer = IntervalLogWriterBuilder::new().begin_log_with(&mut self.log_text, &mut self.serializer)?;
        let mut first_error = None;
        for slot in &mut self.slots {
            // Names were checked to be valid tags when the set was built.
            let tag = Tag::new(&slot.name);
            if let Err(source) = writer.write_histogram(&slot.interval, start, duration, tag) {
                first_error.get_or_insert(IntervalCloseError::Serialize { name: slot.name.clone(), source });
            }
            slot.interval.reset();
        }
        first_error.map_or(Ok(()), Err)
    }

    /// Moves the pending interval log text (the header on the first call, then the intervals closed since)
    /// to `out`. The buffer keeps its capacity.
    pub fn drain_log<W: io::Write>(&mut self, out: &mut W) -> io::Result<()> {
        out.write_all(&self.log_text)?;
        self.log_text.clear();
        Ok(())
    }

    /// The pending interval log text that [`LatencySet::drain_log`] would write.
    #[cfg_attr(not(test), allow(dead_code))]
    pub fn pending_log(&self) -> &[u8] {
        &self.log_text
    }

    /// Run-total histogram of `id`.
    pub fn total(&self, id: HistId) -> Option<&Histogram<u64>> {
        self.slots.get(id.0).map(|slot| &slot.total)
    }

    /// Names and run-total histograms, in construction order.
    #[allow(dead_code)]
    pub fn totals(&self) -> impl Iterator<Item = (&str, &Histogram<u64>)> + '_ {
        self.slots.iter().map(|slot| (slot.name.as_str(), &slot.total))
    }

    /// Percentiles (us) of every run-total histogram, by name: `latency_us` in `summary.json`.
    pub fn summary(&self) -> BTreeMap<String, Percentiles> {
        self.slots.iter().map(|slot| (slot.name.clone(), Percentiles::from_histogram(&slot.total))).collect()
    }
}

/// A histogram with the set's bounds, never resized.
fn new_histogram() -> Result<Histogram<u64>, LatencySetCreateError> {
    Histogram::new_with_bounds(LOWEST_DISCERNIBLE_NS, HIGHEST_TRACKABLE_NS, SIGNIFICANT_DIGITS).map_err(|e| {
        LatencySetCreateError::Histogram {
            low: LOWEST_DISCERNIBLE_NS,
            high: HIGHEST_TRACKABLE_NS,
            digits: SIGNIFICANT_DIGITS,
            reason: format!("{e:?}"),
        }
    })
}

// ------------------------------------------------------------------------------------------------------------
// Percentiles
// ------------------------------------------------------------------------------------------------------------

/// Percentiles of one histogram, in microseconds; `count` is the number of samples. An empty histogram
/// gives zeros with `count` 0.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p99_9: f64,
    pub p99_99: f64,
    pub max: f64,
    pub count: u64,
}

impl Percentiles {
    /// Percentiles of a histogram of nanoseconds, each the highest value equivalent to the sample at its
    /// rank (so within 0.1 % above the true value).
    pub fn from_histogram(histogram: &Histogram<u64>) -> Percentiles {
        let us = |percentile: f64| ns_to_us(value_at_percentile_ns(histogram, percentile));
        Percentiles {
            p50: us(50.0),
            p90: us(90.0),
            p99: us(99.0),
            p99_9: us(99.9),
            p99_99: us(99.99),
            max: ns_to_us(if histogram.is_empty() { 0 } else { histogram.max() }),
            count: histogram.len(),
        }
    }
}

fn ns_to_us(value_ns: u64) -> f64 {
    value_ns as f64 / NS_PER_US
}

/// Value (ns) at `percentile` in (0, 100]: the highest value equivalent to the sample of rank
/// ceil(percentile / 100 * count), 0 for an empty histogram.
///
/// The rank is computed in integers from the percentile rounded to 1e-6: the crate's `value_at_percentile`
/// computes it in floating point, where 99.9 / 100 * 1000 = 999.0000000000001 rounds up to rank 1000 and
/// reports the maximum as p99.9 of 1000 samples.
fn value_at_percentile_ns(histogram: &Histogram<u64>, percentile: f64) -> u64 {
    const SCALE: u128 = 100_000_000; // 100 % in units of 1e-6 %.
    let count = histogram.len();
    if count == 0 {
        return 0;
    }
    if percentile.is_nan() || percentile >= 100.0 {
        return histogram.max();
    }
    let scaled = (percentile.max(0.0) * 1e6).round() as u128;
    let rank = (scaled * u128::from(count)).div_ceil(SCALE).clamp(1, u128::from(count));
    let mut seen: u128 = 0;
    for value in histogram.iter_recorded() {
        seen += u128::from(value.count_at_value());
        if seen >= rank {
            return value.value_iterated_to();
        }
    }
    histogram.max()
}

// ------------------------------------------------------------------------------------------------------------
// Budget
// ------------------------------------------------------------------------------------------------------------

/// What must hold after a run: bounds on latency percentiles and on counters.
#[derive(Clone, Debug, PartialEq)]
pub struct Budget {
    pub latency: Vec<LatencyBound>,
    pub count: Vec<CountBound>,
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

        Ok(Budget { latency, count })
    }

    /// Reads and parses a budget file.
    pub fn from_path(path: &Path) -> Result<Budget, BudgetLoadError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| BudgetLoadError::Read { path: path.to_path_buf(), source })?;
        Budget::from_toml_str(&text)
    }

    /// Checks every bound against the run-total histograms and the counters, one line per bound in file
    /// order (latency bounds, then counters).
    ///
    /// A bound on a metric that is not there fails with the note "unknown metric", informational or not; a
    /// latency bound on an empty histogram fails with "no samples". The verdict passes when every line that
    /// is not informational passes.
    pub fn evaluate<H: HistogramSource + ?Sized>(
        &self,
        histograms: &H,
        counters: &BTreeMap<String, u64>,
    ) -> BudgetVerdict {
        let mut lines = Vec::with_capacity(self.latency.len() + self.count.len());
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
            BudgetUnit::Count => "",
        };
        match self.note {
            Some(note) => write!(f, "{verdict} {}: {note} (bound {}{unit})", self.description, self.bound)?,
            None => {
                let relation = if self.pass { "<=" } else { ">" };
                match self.unit {
                    BudgetUnit::Us => write!(f, "{verdict} {} = {:.1}{unit}", self.description, self.measured)?,
                    BudgetUnit::Count => write!(f, "{verdict} {} = {}", self.description, self.measured)?,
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

// ------------------------------------------------------------------------------------------------------------
// Tests
// ------------------------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    use hdrhistogram::serialization::Deserializer;

    const T0_NS: u64 = 5_000_000_000;
    const SECOND_NS: u64 = 1_000_000_000;

    fn wall_start() -> SystemTime {
        SystemTime::UNIX_EPOCH + Duration::from_millis(1_700_000_000_123)
    }

    fn set_of(names: &[&str]) -> LatencySet {
        match LatencySet::new(names, T0_NS, wall_start()) {
            Ok(set) => set,
            Err(e) => panic!("cannot build a latency set of {names:?}: {e}"),
        }
    }

    fn id(set: &LatencySet, name: &str) -> HistId {
        set.id(name).unwrap_or_else(|| panic!("no histogram `{name}`"))
    }

    /// A histogram of `values_us` microseconds, recorded as nanoseconds.
    fn histogram_us(values_us: impl IntoIterator<Item = u64>) -> Histogram<u64> {
        let mut h = new_histogram().expect("histogram bounds are valid");
        for v in values_us {
            h.saturating_record(v * 1_000);
        }
        h
    }

    /// HDR reports the highest value equivalent to the sample: at or above it, within 0.1 %.
    fn check_hdr(what: &str, got_us: f64, expected_us: f64) {
        assert!(
            got_us >= expected_us && got_us <= expected_us * (1.0 + 1e-3),
            "{what}: got {got_us} us, expected {expected_us} us within 0.1 % above"
        );
    }

    #[test]
    fn percentiles_of_one_to_a_thousand_microseconds() {
        let p = Percentiles::from_histogram(&histogram_us(1..=1000));
        assert_eq!(p.count, 1000);
        for (what, got, expected) in [
            ("p50", p.p50, 500.0),
            ("p90", p.p90, 900.0),
            ("p99", p.p99, 990.0),
            ("p99.9", p.p99_9, 999.0),
            ("p99.99", p.p99_99, 1000.0),
            ("max", p.max, 1000.0),
        ] {
            check_hdr(what, got, expected);
        }
    }

    #[test]
    fn percentile_ranks_are_exact_for_decimal_percentiles() {
        // (values, percentile, expected value in us): the rank is ceil(p / 100 * n).
        let cases: &[(&[u64], f64, f64)] = &[
            (&[10, 20, 30, 40], 50.0, 20.0),
            (&[10, 20, 30, 40], 50.1, 30.0),
            (&[10, 20, 30, 40], 25.0, 10.0),
            (&[10, 20, 30, 40], 0.001, 10.0),
            (&[10, 20, 30, 40], 100.0, 40.0),
            (&[7], 99.99, 7.0),
        ];
        for &(values, percentile, expected) in cases {
            let h = histogram_us(values.iter().copied());
            check_hdr(
                &format!("p{percentile} of {values:?}"),
                ns_to_us(value_at_percentile_ns(&h, percentile)),
                expected,
            );
        }
        // The crate's floating-point rank gives the maximum as p99.9 of 1..=1000; ours the 999th sample.
        let h = histogram_us(1..=1000);
        check_hdr("crate p99.9", ns_to_us(h.value_at_percentile(99.9)), 1000.0);
        check_hdr("exact p99.9", ns_to_us(value_at_percentile_ns(&h, 99.9)), 999.0);
    }

    #[test]
    fn empty_histogram_gives_zero_percentiles() {
        let p = Percentiles::from_histogram(&histogram_us([]));
        assert_eq!(p, Percentiles { p50: 0.0, p90: 0.0, p99: 0.0, p99_9: 0.0, p99_99: 0.0, max: 0.0, count: 0 });
    }

    #[test]
    fn percentiles_serialize_with_the_summary_keys() {
        let p = Percentiles::from_histogram(&histogram_us([1, 2]));
        let json = serde_json::to_value(p).expect("percentiles serialize");
        let keys: Vec<&str> = json.as_object().expect("an object").keys().map(String::as_str).collect();
        let mut expected = vec!["p50", "p90", "p99", "p99_9", "p99_99", "max", "count"];
        expected.sort_unstable();
        let mut keys = keys;
        keys.sort_unstable();
        assert_eq!(keys, expected);
        assert_eq!(json["count"], 2);
    }

    #[test]
    fn summary_has_every_histogram_by_name() {
        let mut set = set_of(&["a", "b"]);
        let a = id(&set, "a");
        for v in 1..=100 {
            set.record(a, v * 1_000);
        }
        let summary = set.summary();
        assert_eq!(summary.keys().map(String::as_str).collect::<Vec<_>>(), ["a", "b"]);
        assert_eq!(summary["a"].count, 100);
        check_hdr("a p50", summary["a"].p50, 50.0);
        assert_eq!(summary["b"].count, 0);
    }

    /// Totals of a measurement taken in two runs add up by name; a name the other set lacks stays as it was.
    #[test]
    fn totals_of_two_sets_add_by_name() {
        let mut first = set_of(&["a", "b"]);
        let mut second = set_of(&["b", "a", "c"]);
        let (a1, a2, b2, c2) = (id(&first, "a"), id(&second, "a"), id(&second, "b"), id(&second, "c"));
        for v in 1..=50 {
            first.record(a1, v * 1_000);
            second.record(a2, (50 + v) * 1_000);
            second.record(b2, 7_000);
            second.record(c2, 1_000);
        }
        first.add_totals(&second);
        let summary = first.summary();
        assert_eq!(summary.keys().map(String::as_str).collect::<Vec<_>>(), ["a", "b"]);
        assert_eq!((summary["a"].count, summary["b"].count), (100, 50));
        check_hdr("a p50", summary["a"].p50, 50.0);
        check_hdr("a max", summary["a"].max, 100.0);
    }

    #[test]
    fn bad_names_are_refused() {
        let cases: &[(&[&str], LatencySetCreateError)] = &[
            (&["a", ""], LatencySetCreateError::EmptyName { index: 1 }),
            (&["a b"], LatencySetCreateError::InvalidName { name: "a b".into() }),
            (&["a,b"], LatencySetCreateError::InvalidName { name: "a,b".into() }),
            (&["a\n"], LatencySetCreateError::InvalidName { name: "a\n".into() }),
            (&["a", "b", "a"], LatencySetCreateError::DuplicateName { name: "a".into() }),
        ];
        for (names, expected) in cases {
            match LatencySet::new(names, 0, wall_start()) {
                Ok(_) => panic!("{names:?} accepted"),
                Err(e) => assert_eq!(&e, expected, "{names:?}"),
            }
        }
    }

    #[test]
    fn absurd_values_saturate_without_panic() {
        let mut set = set_of(&[END_TO_END]);
        let e2e = id(&set, END_TO_END);
        for v in [0, 1, u64::MAX, HIGHEST_TRACKABLE_NS + 1, u64::MAX / 2] {
            set.record(e2e, v);
        }
        set.record_elapsed(e2e, 10, 5); // Clock skew: recorded as 0.
        let total = set.total(e2e).expect("histogram exists");
        assert_eq!(total.len(), 6);
        check_hdr("max", ns_to_us(total.max()), ns_to_us(HIGHEST_TRACKABLE_NS));
        assert!(set.tick_interval(T0_NS + SECOND_NS).is_ok());
    }

    /// Decodes standard base64 (the crate does not expose its decoder).
    fn base64_decode(text: &str) -> Vec<u8> {
        let value = |c: u8| match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("not base64: {c}"),
        };
        let mut out = Vec::new();
        let (mut acc, mut bits) = (0u32, 0);
        for &c in text.as_bytes().iter().filter(|&&c| c != b'=') {
            acc = (acc << 6) | u32::from(value(c));
            bits += 6;
            if bits >= 8 {
                bits -= 8;
                out.push((acc >> bits) as u8);
            }
        }
        out
    }

    #[test]
    fn interval_log_round_trips_names_counts_and_times() {
        let names = [END_TO_END, COMPUTE_PLANT, "empty"];
        let mut set = set_of(&names);
        let (e2e, plant) = (id(&set, END_TO_END), id(&set, COMPUTE_PLANT));
        // Interval 0: 1000 + 10 samples; interval 1: 500 + 0; interval 2 (half a second): 1 + 3.
        let per_interval: [(u64, u64); 3] = [(1000, 10), (500, 0), (1, 3)];
        let ends = [T0_NS + SECOND_NS, T0_NS + 2 * SECOND_NS, T0_NS + 2 * SECOND_NS + SECOND_NS / 2];
        for (&(n_e2e, n_plant), &end) in per_interval.iter().zip(&ends) {
            for v in 0..n_e2e {
                set.record(e2e, 100_000 + v);
            }
            for v in 0..n_plant {
                set.record(plant, 2_000 + v);
            }
            set.tick_interval(end).expect("interval closes");
        }
        set.tick_interval(ends[2]).expect("a repeated tick closes nothing");

        let mut file = Vec::new();
        set.drain_log(&mut file).expect("drain to a Vec");
        assert!(set.pending_log().is_empty());
        let text = std::str::from_utf8(&file).expect("the log is text");
        assert!(text.contains("#[Histogram log format version 1.3]\n"), "{text}");
        assert!(text.contains("#[StartTime: 1700000000.123 (seconds since epoch)]\n"), "{text}");
        assert!(text.contains("#[BaseTime: 1700000000.123 (seconds since epoch)]\n"), "{text}");

        let mut start_time = None;
        let mut base_time = None;
        let mut intervals = Vec::new();
        let mut deserializer = Deserializer::new();
        for entry in IntervalLogIterator::new(&file) {
            match entry.expect("every line parses") {
                LogEntry::StartTime(t) => start_time = Some(t),
                LogEntry::BaseTime(t) => base_time = Some(t),
                LogEntry::Interval(interval) => {
                    let bytes = base64_decode(interval.encoded_histogram());
                    let h: Histogram<u64> =
                        deserializer.deserialize(&mut bytes.as_slice()).expect("a V2 compressed histogram");
                    let tag = interval.tag().map(|t| t.as_str().to_owned());
                    intervals.push((tag, interval.start_timestamp(), interval.duration(), h.len()));
                }
            }
        }
        assert_eq!(start_time, Some(Duration::from_millis(1_700_000_000_123)));
        assert_eq!(base_time, start_time);

        let mut expected = Vec::new();
        let starts = [Duration::ZERO, Duration::from_secs(1), Duration::from_secs(2)];
        let durations = [Duration::from_secs(1), Duration::from_secs(1), Duration::from_millis(500)];
        for k in 0..3 {
            let (n_e2e, n_plant) = per_interval[k];
            for (name, n) in names.iter().zip([n_e2e, n_plant, 0]) {
                expected.push((Some(name.to_string()), starts[k], durations[k], n));
            }
        }
        assert_eq!(intervals, expected);

        // The totals hold every interval's samples.
        assert_eq!(set.total(e2e).map(Histogram::len), Some(1501));
        assert_eq!(set.total(plant).map(Histogram::len), Some(13));
    }

    // -------------------------------------------------------------------------------------------------------
    // Budget
    // -------------------------------------------------------------------------------------------------------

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
        assert_eq!(parse(""), Budget { latency: Vec::new(), count: Vec::new() });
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
        let verdict = budget.evaluate(&histograms, &counters);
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
        };
        let verdict = passing.evaluate(&histograms, &counters);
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
        assert!(!typo.evaluate(&histograms, &counters).pass);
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
        let verdict = parse(DEFAULT_BUDGET_TOML).evaluate(&set, &counters);
        assert!(verdict.pass, "{verdict}");
        check_hdr("p99.9", line(&verdict, "end_to_end p99.9").measured, 99.9);
        // The plant's lateness has no samples, and its line is informational.
        assert_eq!(line(&verdict, "plant_tick_lateness p99").note, Some(BudgetNote::NoSamples));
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
        let json = serde_json::to_value(budget.evaluate(&histograms, &BTreeMap::new())).expect("verdict serializes");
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

    // -------------------------------------------------------------------------------------------------------
    // Allocation
    // -------------------------------------------------------------------------------------------------------

    #[test]
    fn record_allocates_nothing() {
        let mut set = set_of(STACK_HISTOGRAMS);
        let ids: Vec<HistId> = set.ids().map(|(id, _)| id).collect();
        // Warm-up: one pass, then an interval boundary, so that nothing is allocated lazily later.
        for &id in &ids {
            set.record(id, 1);
        }
        set.tick_interval(T0_NS + SECOND_NS).expect("interval closes");

        // The counter sees an allocation on this thread.
        assert_eq!(alloc_count::count_allocations(|| drop(std::hint::black_box(Vec::<u8>::with_capacity(8)))), 1);

        let allocations = alloc_count::count_allocations(|| {
            for k in 0..10_000u64 {
                for &id in &ids {
                    set.record(id, k.wrapping_mul(7_919) % 20_000_000_000);
                    set.record_elapsed(id, k, 3 * k);
                }
            }
        });
        assert_eq!(allocations, 0);
        assert_eq!(set.total(ids[0]).map(Histogram::len), Some(20_001));
    }
}

/// A counting global allocator for this crate's unit tests. It counts only on a thread that armed it, so the
/// tests running beside it on other threads are neither counted nor slowed. A crate has one global allocator:
/// another `#[global_allocator]` in this crate's unit tests must reuse this one.
#[cfg(test)]
mod alloc_count {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        static ARMED: Cell<bool> = const { Cell::new(false) };
        static COUNT: Cell<u64> = const { Cell::new(0) };
    }

    struct CountingAllocator;

    fn note() {
        let _ = ARMED.try_with(|armed| {
            if armed.get() {
                let _ = COUNT.try_with(|count| count.set(count.get() + 1));
            }
        });
    }

    // SAFETY: every call is forwarded unchanged to the system allocator; counting touches only
    // thread-locals with constant initializers, which never allocate.
    unsafe impl GlobalAlloc for CountingAllocator {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            note();
            unsafe { System.alloc(layout) }
        }
        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            note();
            unsafe { System.alloc_zeroed(layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            note();
            unsafe { System.realloc(ptr, layout, new_size) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    #[global_allocator]
    static GLOBAL: CountingAllocator = CountingAllocator;

    /// Number of allocations (including reallocations) that `f` makes on this thread.
    pub fn count_allocations(f: impl FnOnce()) -> u64 {
        COUNT.with(|count| count.set(0));
        ARMED.with(|armed| armed.set(true));
        f();
        ARMED.with(|armed| armed.set(false));
        COUNT.with(|count| count.get())
    }
}
