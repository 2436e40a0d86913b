//! Latency over the last 1, 10 and 60 seconds of a run, for the live status: one histogram per second per
//! measure, kept in a ring of 60, in constant memory however long the run goes on.

use hdrhistogram::Histogram;

use crate::live::{LatencyWindows, WindowPercentiles};

/// Seconds the longest window spans.
pub const LONGEST_WINDOW_S: usize = 60;

/// The measures the live status shows, in its order.
pub const LIVE_HISTOGRAMS: &[&str] = &[
    super::END_TO_END,
    super::PLANT_TICK_LATENESS,
    super::HOP_STATE_TO_OBSERVER,
    super::HOP_ESTIMATE_TO_CONTROLLER,
    super::HOP_COMMAND_TO_SUPERVISOR,
    super::HOP_ACTUATOR_TO_PLANT,
    super::COMPUTE_SUPERVISOR,
    super::GATE_DECISION_AFTER_TICK,
];

/// Values are kept in microseconds with two significant digits: what a live view needs, at a fraction of the
/// memory of the run's own histograms.
const HIGHEST_US: u64 = 10_000_000;

fn new_histogram() -> Histogram<u32> {
    // Fixed, valid bounds: the constructor cannot fail on them.
    Histogram::new_with_bounds(1, HIGHEST_US, 2).expect("valid histogram bounds")
}

/// One measure's seconds.
struct Seconds {
    name: &'static str,
    current: Histogram<u32>,
    /// The last completed seconds, the newest at `newest`.
    ring: Vec<Histogram<u32>>,
}

/// The rolling windows of [`LIVE_HISTOGRAMS`].
pub struct RollingLatency {
    measures: Vec<Seconds>,
    /// Index in each ring of the newest completed second.
    newest: usize,
    /// Completed seconds so far, up to [`LONGEST_WINDOW_S`].
    filled: usize,
    scratch: Histogram<u32>,
    windows: Vec<LatencyWindows>,
}

impl Default for RollingLatency {
    fn default() -> Self {
        Self::new()
    }
}

impl RollingLatency {
    pub fn new() -> Self {
        let measures = LIVE_HISTOGRAMS
            .iter()
            .map(|name| Seconds {
                name,
                current: new_histogram(),
                ring: (0..LONGEST_WINDOW_S).map(|_| new_histogram()).collect(),
            })
            .collect();
        let windows = LIVE_HISTOGRAMS
            .iter()
            .map(|name| LatencyWindows {
                name: (*name).to_owned(),
                last_1s: WindowPercentiles::default(),
                last_10s: WindowPercentiles::default(),
                last_60s: WindowPercentiles::default(),
            })
            .collect();
        Self { measures, newest: LONGEST_WINDOW_S - 1, filled: 0, scratch: new_histogram(), windows }
    }

    /// Index of `name` in [`LIVE_HISTOGRAMS`].
    pub fn index(name: &str) -> Option<usize> {
        LIVE_HISTOGRAMS.iter().position(|n| *n == name)
    }

    /// Records a value (ns) of measure `index` in the current second.
    pub fn record(&mut self, index: usize, value_ns: u64) {
        if let Some(m) = self.measures.get_mut(index) {
            m.current.saturating_record((value_ns / 1_000).clamp(1, HIGHEST_US));
        }
    }

    /// Closes the current second and recomputes the windows.
    pub fn close_second(&mut self) {
        self.newest = (self.newest + 1) % LONGEST_WINDOW_S;
        self.filled = (self.filled + 1).min(LONGEST_WINDOW_S);
        for (m, window) in self.measures.iter_mut().zip(&mut self.windows) {
            let slot = &mut m.ring[self.newest];
            slot.reset();
            // Same bounds on both sides: adding cannot fail.
            let _ = slot.add(&m.current);
            m.current.reset();
            let mut over = |seconds: usize| {
                self.scratch.reset();
                for back in 0..seconds.min(self.filled) {
                    let idx = (self.newest + LONGEST_WINDOW_S - back) % LONGEST_WINDOW_S;
                    let _ = self.scratch.add(&m.ring[idx]);
                }
                percentiles(&self.scratch)
            };
            window.last_1s = over(1);
            window.last_10s = over(10);
            window.last_60s = over(LONGEST_WINDOW_S);
            debug_assert_eq!(window.name, m.name);
        }
    }

    /// The windows as of the last closed second.
    pub fn windows(&self) -> &[LatencyWindows] {
        &self.windows
    }
}

fn percentiles(h: &Histogram<u32>) -> WindowPercentiles {
    if h.is_empty() {
        return WindowPercentiles::default();
    }
    let at = |q: f64| h.value_at_quantile(q) as f64;
    WindowPercentiles { p50: at(0.5), p99: at(0.99), p99_9: at(0.999), max: h.max() as f64, count: h.len() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_cover_the_last_1_10_and_60_seconds() {
        let mut rolling = RollingLatency::new();
        let e2e = RollingLatency::index(super::super::END_TO_END).expect("shown");
        // Second s has 100 samples of (s + 1) * 10 us.
        for second in 0..70u64 {
            for _ in 0..100 {
                rolling.record(e2e, (second + 1) * 10_000);
            }
            rolling.close_second();
        }
        let w = &rolling.windows()[e2e];
        // Two significant digits: a value reads back within 1 %.
        let near = |value: f64, expected: f64| (value - expected).abs() <= expected * 0.01;
        assert!(w.last_1s.count == 100 && near(w.last_1s.max, 700.0), "{w:?}");
        assert_eq!(w.last_10s.count, 1000);
        // Seconds 60..69 hold 610..700 us: their median is 650-660 us.
        assert!((640.0..=665.0).contains(&w.last_10s.p50) && near(w.last_10s.max, 700.0), "{w:?}");
        assert_eq!(w.last_60s.count, 6000, "only the last 60 seconds");
        assert!(w.last_60s.p50 >= 400.0 && w.last_60s.p50 <= 420.0, "{w:?}");
        // A measure with no sample reports zeros.
        assert_eq!(rolling.windows()[1].last_1s, WindowPercentiles::default());
    }
}
