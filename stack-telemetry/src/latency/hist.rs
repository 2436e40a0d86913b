//! The fixed set of named latency histograms ([`LatencySet`]), their ids and their percentiles.

use std::collections::BTreeMap;
use std::io;
use std::time::SystemTime;

use hdrhistogram::serialization::interval_log::Tag;
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use super::hlog::{IntervalCloseError, IntervalLog, Slot};
use super::{HIGHEST_TRACKABLE_NS, LOWEST_DISCERNIBLE_NS, NS_PER_US, SIGNIFICANT_DIGITS};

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

/// A fixed set of named latency histograms (ns), with interval logging.
///
/// Built once at start; recording is allocation-free and cannot panic. Interval boundaries
/// ([`LatencySet::tick_interval`]) serialize and may allocate; they belong off the hot path.
pub struct LatencySet {
    slots: Vec<Slot>,
    log: IntervalLog,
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

        Ok(LatencySet { slots, log: IntervalLog::new(start_ns, start_wall) })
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
        self.log.close_interval(&mut self.slots, now_ns)
    }

    /// Moves the pending interval log text (the header on the first call, then the intervals closed since)
    /// to `out`. The buffer keeps its capacity.
    pub fn drain_log<W: io::Write>(&mut self, out: &mut W) -> io::Result<()> {
        self.log.drain(out)
    }

    /// The pending interval log text that [`LatencySet::drain_log`] would write.
    pub fn pending_log(&self) -> &[u8] {
        self.log.pending()
    }

    /// Drops the pending interval log text (once it was written elsewhere). The buffer keeps its capacity.
    pub fn clear_log(&mut self) {
        self.log.clear();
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
pub(super) fn new_histogram() -> Result<Histogram<u64>, LatencySetCreateError> {
    Histogram::new_with_bounds(LOWEST_DISCERNIBLE_NS, HIGHEST_TRACKABLE_NS, SIGNIFICANT_DIGITS).map_err(|e| {
        LatencySetCreateError::Histogram {
            low: LOWEST_DISCERNIBLE_NS,
            high: HIGHEST_TRACKABLE_NS,
            digits: SIGNIFICANT_DIGITS,
            reason: format!("{e:?}"),
        }
    })
}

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

pub(super) fn ns_to_us(value_ns: u64) -> f64 {
    value_ns as f64 / NS_PER_US
}

/// Value (ns) at `percentile` in (0, 100]: the highest value equivalent to the sample of rank
/// ceil(percentile / 100 * count), 0 for an empty histogram.
///
/// The rank is computed in integers from the percentile rounded to 1e-6: the crate's `value_at_percentile`
/// computes it in floating point, where 99.9 / 100 * 1000 = 999.0000000000001 rounds up to rank 1000 and
/// reports the maximum as p99.9 of 1000 samples.
pub(super) fn value_at_percentile_ns(histogram: &Histogram<u64>, percentile: f64) -> u64 {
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

#[cfg(test)]
mod tests {
    use super::super::test_support::*;
    use super::super::*;
    use super::*;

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
