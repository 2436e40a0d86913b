//! Run and seq filtering of received samples.

use ipc_types::Header;

use crate::clock::monotonic_ns;

/// Cycles a seq may be ahead of the grid's clock before it is from the future: a sample of cycle k is sent after
/// t_k, so 1 covers the rounding of the division and 1 more the reading of the clock.
pub const GRID_SLACK_CYCLES: u64 = 2;

/// What a [`SeqGate`] decided about a header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Newer than everything accepted so far; `missed` seqs were skipped since the last one.
    Accept { missed: u64 },
    /// Belongs to another run.
    OtherRun,
    /// A warm-up sample ([`ipc_types::WARMUP_RUN_ID`]): dropped, counted apart.
    WarmUp,
    /// Older than the last accepted seq (or than the first seq the gate expects).
    Stale,
    /// Same seq as the last accepted one.
    Duplicate,
    /// Ahead of the run's clock: no process can have sent this seq yet (see [`SeqGate::on_grid`]).
    Future,
}

/// Counters of a [`SeqGate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SeqCounts {
    pub accepted: u64,
    /// Seqs skipped between accepted samples (gaps).
    pub missed: u64,
    pub other_run: u64,
    pub stale: u64,
    pub duplicate: u64,
    pub warmup: u64,
    /// Seqs ahead of the run's clock.
    pub future: u64,
    /// Samples of a process outside the stack (see [`crate::PublisherFilter`]).
    pub foreign: u64,
    /// Samples with a field no sender writes (see [`ipc_types::WirePayload::check`]).
    pub malformed: u64,
}

impl SeqCounts {
    /// Every sample dropped, warm-ups aside.
    pub fn dropped(&self) -> u64 {
        self.other_run + self.stale + self.duplicate + self.future + self.foreign + self.malformed
    }
}

/// Accepts only samples of one run with strictly increasing seq, and counts what it drops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeqGate {
    run_id: u64,
    /// The next seq must be at least this.
    next_min_seq: u64,
    last_seq: Option<u64>,
    grid: Option<Grid>,
    counts: SeqCounts,
}

/// The run's clock as a gate sees it: the period, and the origin learned from the first accepted sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Grid {
    period_ns: u64,
    origin_ns: Option<u64>,
}

impl SeqGate {
    /// A gate for run `run_id` that accepts any first seq.
    pub const fn new(run_id: u64) -> Self {
        Self::starting_at(run_id, 0)
    }

    /// A gate for run `run_id` that rejects seqs below `first_seq` as stale, for example after
    /// a restart that resumed from the checkpoint of cycle `first_seq - 1`.
    pub const fn starting_at(run_id: u64, first_seq: u64) -> Self {
        Self {
            run_id,
            next_min_seq: first_seq,
            last_seq: None,
            grid: None,
            counts: SeqCounts {
                accepted: 0,
                missed: 0,
                other_run: 0,
                stale: 0,
                duplicate: 0,
                warmup: 0,
                future: 0,
                foreign: 0,
                malformed: 0,
            },
        }
    }

    /// Also drops seqs ahead of the run's clock, a realtime run's grid of `period_ns`: seq k is sent after its
    /// tick, origin + k period, so a seq above (now - origin) / period + [`GRID_SLACK_CYCLES`] is `Future`. The
    /// origin is that of the first accepted sample (its tick minus seq periods); the plant only ever moves its
    /// grid later (a slip, a restart), so the bound holds for every later sample. Without it, one sample with a
    /// seq far ahead would make every real one stale.
    pub const fn on_grid(mut self, period_ns: u64) -> Self {
        if period_ns > 0 {
            self.grid = Some(Grid { period_ns, origin_ns: None });
        }
        self
    }

    fn is_future(&self, header: &Header) -> bool {
        let Some(Grid { period_ns, origin_ns }) = self.grid else { return false };
        let origin_ns =
            origin_ns.unwrap_or_else(|| header.cycle_start_ns.saturating_sub(header.seq.saturating_mul(period_ns)));
        let now_cycles = monotonic_ns().saturating_sub(origin_ns) / period_ns;
        header.seq > now_cycles.saturating_add(GRID_SLACK_CYCLES)
    }

    /// Starts the seqs afresh from `first_seq` (a restarted peer resumes there), keeping the run, the grid and
    /// the counts.
    pub fn restart_at(&mut self, first_seq: u64) {
        self.next_min_seq = first_seq;
        self.last_seq = None;
    }

    /// Counts a sample dropped before its header was looked at: of a process outside the stack.
    pub fn count_foreign(&mut self) {
        self.counts.foreign += 1;
    }

    /// Counts a sample dropped for a malformed field.
    pub fn count_malformed(&mut self) {
        self.counts.malformed += 1;
    }

    /// Classifies `header`, and on `Accept` remembers its seq.
    pub fn check(&mut self, header: &Header) -> SeqVerdict {
        let verdict = if header.is_warmup() {
            SeqVerdict::WarmUp
        } else if header.run_id != self.run_id {
            SeqVerdict::OtherRun
        } else if self.last_seq == Some(header.seq) {
            SeqVerdict::Duplicate
        } else if header.seq < self.next_min_seq {
            SeqVerdict::Stale
        } else if self.is_future(header) {
            SeqVerdict::Future
        } else {
            let missed = match self.last_seq {
                Some(last) => header.seq - last - 1,
                None => 0,
            };
            SeqVerdict::Accept { missed }
        };
        match verdict {
            SeqVerdict::Accept { missed } => {
                self.counts.accepted += 1;
                self.counts.missed += missed;
                self.last_seq = Some(header.seq);
                self.next_min_seq = header.seq.saturating_add(1);
                if let Some(grid) = &mut self.grid {
                    if grid.origin_ns.is_none() {
                        grid.origin_ns =
                            Some(header.cycle_start_ns.saturating_sub(header.seq.saturating_mul(grid.period_ns)));
                    }
                }
            }
            SeqVerdict::OtherRun => self.counts.other_run += 1,
            SeqVerdict::WarmUp => self.counts.warmup += 1,
            SeqVerdict::Stale => self.counts.stale += 1,
            SeqVerdict::Duplicate => self.counts.duplicate += 1,
            SeqVerdict::Future => self.counts.future += 1,
        }
        verdict
    }

    pub fn run_id(&self) -> u64 {
        self.run_id
    }

    /// The last accepted seq.
    pub fn last_seq(&self) -> Option<u64> {
        self.last_seq
    }

    pub fn counts(&self) -> SeqCounts {
        self.counts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(run_id: u64, seq: u64) -> Header {
        Header::new(run_id, seq, 0)
    }

    #[test]
    fn gate_classifies_a_sequence_of_headers() {
        let mut gate = SeqGate::new(7);
        let cases = [
            (header(7, 10), SeqVerdict::Accept { missed: 0 }),
            (header(7, 11), SeqVerdict::Accept { missed: 0 }),
            (header(7, 11), SeqVerdict::Duplicate),
            (header(7, 9), SeqVerdict::Stale),
            (header(8, 12), SeqVerdict::OtherRun),
            (header(7, 14), SeqVerdict::Accept { missed: 2 }),
            (header(7, 13), SeqVerdict::Stale),
            (header(7, 15), SeqVerdict::Accept { missed: 0 }),
            (Header::warmup(), SeqVerdict::WarmUp),
            (header(7, 16), SeqVerdict::Accept { missed: 0 }),
        ];
        for (i, (header, expected)) in cases.iter().enumerate() {
            assert_eq!(gate.check(header), *expected, "case {i}");
        }
        assert_eq!(
            gate.counts(),
            SeqCounts {
                accepted: 5,
                missed: 2,
                other_run: 1,
                stale: 2,
                duplicate: 1,
                warmup: 1,
                ..SeqCounts::default()
            }
        );
        assert_eq!(gate.last_seq(), Some(16));
    }

    #[test]
    fn gate_starting_at_rejects_older_seqs() {
        let mut gate = SeqGate::starting_at(1, 100);
        assert_eq!(gate.check(&header(1, 99)), SeqVerdict::Stale);
        assert_eq!(gate.check(&header(1, 100)), SeqVerdict::Accept { missed: 0 });
        let mut gate = SeqGate::starting_at(1, 100);
        // The first accepted sample reports no gap: nothing was accepted before it.
        assert_eq!(gate.check(&header(1, 105)), SeqVerdict::Accept { missed: 0 });
    }

    #[test]
    fn a_seq_ahead_of_the_clock_is_from_the_future() {
        const PERIOD: u64 = 1_000_000;
        let now = monotonic_ns();
        // The run began 100 cycles ago: its tick 100 is now.
        let origin = now - 100 * PERIOD;
        let mut gate = SeqGate::new(1).on_grid(PERIOD);
        assert_eq!(gate.check(&Header::new(1, 100, origin + 100 * PERIOD)), SeqVerdict::Accept { missed: 0 });
        for seq in [1_000, 1_000_000, u64::MAX] {
            assert_eq!(gate.check(&Header::new(1, seq, origin + 100 * PERIOD)), SeqVerdict::Future, "{seq}");
        }
        // The forged seqs left the gate as it was: the next real one is taken.
        assert_eq!(gate.check(&Header::new(1, 101, origin + 101 * PERIOD)), SeqVerdict::Accept { missed: 0 });
        assert_eq!(gate.counts().future, 3);
        // A grid moved later (a slip) keeps seqs under the bound.
        assert_eq!(gate.check(&Header::new(1, 102, origin + 150 * PERIOD)), SeqVerdict::Accept { missed: 0 });
        // Without a grid (lockstep), any seq ahead is taken.
        let mut gate = SeqGate::new(1);
        assert_eq!(gate.check(&Header::new(1, u64::MAX - 1, 0)), SeqVerdict::Accept { missed: 0 });
    }

    #[test]
    fn seq_zero_is_accepted_first() {
        let mut gate = SeqGate::new(1);
        assert_eq!(gate.check(&header(1, 0)), SeqVerdict::Accept { missed: 0 });
        assert_eq!(gate.check(&header(1, 0)), SeqVerdict::Duplicate);
    }
}
