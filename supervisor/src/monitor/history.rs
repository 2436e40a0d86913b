//! What the sparklines show: a few figures of each status kept in small bounded ring buffers.

use std::collections::VecDeque;

use stack_telemetry::live::LiveStatus;

/// Points each sparkline keeps (a wide terminal shows about as many).
pub const HISTORY_POINTS: usize = 240;

/// A bounded series: the oldest point goes when a new one comes to a full buffer.
#[derive(Debug, Clone, Default)]
pub struct Series {
    points: VecDeque<u64>,
}

impl Series {
    pub fn push(&mut self, value: u64) {
        if self.points.len() == HISTORY_POINTS {
            self.points.pop_front();
        }
        self.points.push_back(value);
    }

    /// The newest `n` points, oldest first.
    pub fn last(&self, n: usize) -> Vec<u64> {
        self.points.iter().skip(self.points.len().saturating_sub(n)).copied().collect()
    }

    pub fn newest(&self) -> Option<u64> {
        self.points.back().copied()
    }
}

/// The sparklines' series of one stack.
#[derive(Debug, Clone, Default)]
pub struct History {
    /// End-to-end p99 over the last second, per status (us).
    pub e2e_p99_us: Series,
    /// The largest |tracking error| over the joints, per status (urad).
    pub max_error_urad: Series,
    /// Missed cycles per second of plant time.
    pub misses_per_s: Series,
    last_updated_unix_ms: Option<u64>,
    /// The whole second of plant time being counted, and the miss total at its first status.
    second: Option<(u64, u64)>,
}

impl History {
    /// Adds `status` (a status seen before is not added again).
    pub fn add(&mut self, status: &LiveStatus) {
        if self.last_updated_unix_ms == Some(status.updated_unix_ms) {
            return;
        }
        self.last_updated_unix_ms = Some(status.updated_unix_ms);
        self.e2e_p99_us.push(status.e2e_p99_last_1s().map_or(0, |p99| p99.round() as u64));
        let max_error = status.joints.iter().map(|j| j.error.abs()).filter(|e| e.is_finite()).fold(0.0, f64::max);
        self.max_error_urad.push((max_error * 1e6).round() as u64);
        let second = status.elapsed_s.max(0.0).floor() as u64;
        let total = status.misses.total;
        match self.second {
            None => self.second = Some((second, total)),
            Some((counted, at_start)) if second > counted => {
                self.misses_per_s.push(total.saturating_sub(at_start) / (second - counted));
                self.second = Some((second, total));
            }
            Some(_) => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use stack_telemetry::live::{JointStatus, LatencyWindows, WindowPercentiles};

    fn status(updated: u64, elapsed_s: f64, misses: u64, p99: f64, error: f64) -> LiveStatus {
        let window = WindowPercentiles { p99, count: 1, ..WindowPercentiles::default() };
        let mut status = LiveStatus {
            updated_unix_ms: updated,
            elapsed_s,
            latency: vec![LatencyWindows {
                name: "end_to_end".into(),
                last_1s: window,
                last_10s: window,
                last_60s: window,
            }],
            joints: vec![JointStatus { error, ..JointStatus::default() }, JointStatus::default()],
            ..LiveStatus::default()
        };
        status.misses.total = misses;
        status
    }

    #[test]
    fn series_are_bounded_and_statuses_counted_once() {
        let mut series = Series::default();
        for v in 0..(HISTORY_POINTS as u64 + 10) {
            series.push(v);
        }
        assert_eq!(series.last(usize::MAX).len(), HISTORY_POINTS);
        assert_eq!(series.last(3), [HISTORY_POINTS as u64 + 7, HISTORY_POINTS as u64 + 8, HISTORY_POINTS as u64 + 9]);

        let mut history = History::default();
        history.add(&status(1, 0.5, 0, 80.4, -2e-6));
        history.add(&status(1, 0.5, 0, 80.4, -2e-6));
        assert_eq!(history.e2e_p99_us.last(10), [80]);
        assert_eq!(history.max_error_urad.last(10), [2]);
        // Misses per second of plant time: 3 in second 0-1, then 4 over seconds 1-3 (2 a second).
        history.add(&status(2, 1.1, 3, 90.0, 0.0));
        history.add(&status(3, 1.6, 5, 90.0, 0.0));
        history.add(&status(4, 3.2, 7, 90.0, 0.0));
        assert_eq!(history.misses_per_s.last(10), [3, 2]);
    }
}
