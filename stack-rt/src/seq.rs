//! Run and seq filtering of received samples.

use ipc_types::Header;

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
}

/// Accepts only samples of one run with strictly increasing seq, and counts what it drops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SeqGate {
    run_id: u64,
    /// The next seq must be at least this.
    next_min_seq: u64,
    last_seq: Option<u64>,
    counts: SeqCounts,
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
            counts: SeqCounts { accepted: 0, missed: 0, other_run: 0, stale: 0, duplicate: 0, warmup: 0 },
        }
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
            }
            SeqVerdict::OtherRun => self.counts.other_run += 1,
            SeqVerdict::WarmUp => self.counts.warmup += 1,
            SeqVerdict::Stale => self.counts.stale += 1,
            SeqVerdict::Duplicate => self.counts.duplicate += 1,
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
            SeqCounts { accepted: 5, missed: 2, other_run: 1, stale: 2, duplicate: 1, warmup: 1 }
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
    fn seq_zero_is_accepted_first() {
        let mut gate = SeqGate::new(1);
        assert_eq!(gate.check(&header(1, 0)), SeqVerdict::Accept { missed: 0 });
        assert_eq!(gate.check(&header(1, 0)), SeqVerdict::Duplicate);
    }
}
