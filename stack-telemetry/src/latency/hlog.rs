//! The HdrHistogram V2 interval log of a [`LatencySet`](super::LatencySet): its header, one line per histogram
//! and interval (tagged with the histogram's name, compressed as the Java tools expect), kept as pending text
//! until the caller drains it to a file.

use std::io;
use std::time::{Duration, SystemTime};

use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::{V2DeflateSerializeError, V2DeflateSerializer};

use hdrhistogram::Histogram;

/// One named histogram of the set: the open interval (what the log writes and clears) and the run total.
pub(super) struct Slot {
    pub(super) name: String,
    pub(super) interval: Histogram<u64>,
    pub(super) total: Histogram<u64>,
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

/// Initial capacity of the pending interval log text: a few intervals of a dozen histograms.
const LOG_TEXT_CAPACITY: usize = 64 * 1024;

/// The interval log of one set: the pending text and where the open interval began.
pub(super) struct IntervalLog {
    /// CLOCK_MONOTONIC (or simulated) time at which the run began; interval timestamps count from here.
    start_ns: u64,
    /// Start of the open interval, on the same clock as `start_ns`.
    interval_start_ns: u64,
    serializer: V2DeflateSerializer,
    /// Interval log text not yet handed to the caller (header first, then interval lines).
    log_text: Vec<u8>,
}

impl IntervalLog {
    /// A log whose first interval opens at `start_ns`, with its header written: `start_wall` is the same
    /// instant on the wall clock.
    pub(super) fn new(start_ns: u64, start_wall: SystemTime) -> Self {
        let mut log = Self {
            start_ns,
            interval_start_ns: start_ns,
            serializer: V2DeflateSerializer::new(),
            log_text: Vec::with_capacity(LOG_TEXT_CAPACITY),
        };
        log.write_header(start_wall);
        log
    }

    /// Writes the header in the order the Java `HistogramLogWriter` does: comments, format version,
    /// StartTime, BaseTime, legend.
    fn write_header(&mut self, start_wall: SystemTime) {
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

    /// Closes the open interval at `now_ns`: appends each slot's interval histogram tagged with its name, clears
    /// it and opens the next interval at `now_ns`. A `now_ns` not after the open interval's start closes nothing.
    pub(super) fn close_interval(&mut self, slots: &mut [Slot], now_ns: u64) -> Result<(), IntervalCloseError> {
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
        for slot in slots {
            // Names were checked to be valid tags when the set was built.
            let tag = Tag::new(&slot.name);
            if let Err(source) = writer.write_histogram(&slot.interval, start, duration, tag) {
                first_error.get_or_insert(IntervalCloseError::Serialize { name: slot.name.clone(), source });
            }
            slot.interval.reset();
        }
        first_error.map_or(Ok(()), Err)
    }

    /// Moves the pending text to `out`; the buffer keeps its capacity.
    pub(super) fn drain<W: io::Write>(&mut self, out: &mut W) -> io::Result<()> {
        out.write_all(&self.log_text)?;
        self.log_text.clear();
        Ok(())
    }

    /// The pending text.
    pub(super) fn pending(&self) -> &[u8] {
        &self.log_text
    }

    /// Drops the pending text.
    pub(super) fn clear(&mut self) {
        self.log_text.clear();
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use base64::Engine;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    use hdrhistogram::serialization::Deserializer;
    use hdrhistogram::Histogram;

    use super::super::test_support::*;
    use super::super::*;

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
                    let bytes = base64::engine::general_purpose::STANDARD
                        .decode(interval.encoded_histogram())
                        .expect("the histogram is base64");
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
}
