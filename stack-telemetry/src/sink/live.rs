//! The live status: the run so far on its [`LiveBoard`], with the latency of the last 1, 10 and 60 seconds.

use std::sync::Arc;

use super::{Cycle, RunStatus, Sink, SinkError};
use crate::latency::rolling::RollingLatency;
use crate::latency::{self, StackHop};
use crate::live::{HoldsByCause, LiveBoard, MissesByCause};

/// Puts the run's status on the board the status thread publishes.
pub struct LiveStatusSink {
    board: Arc<LiveBoard>,
    rolling: RollingLatency,
    /// The index in the rolling windows of each of [`latency::stack_hops`], and of the tick lateness.
    hops: [Option<usize>; StackHop::COUNT],
    lateness: Option<usize>,
    cycles_per_second: u64,
    records: u64,
}

impl LiveStatusSink {
    /// The board `board`, for a run of `cycles_per_second` cycles a second.
    pub fn new(board: Arc<LiveBoard>, cycles_per_second: u64) -> Self {
        Self {
            board,
            rolling: RollingLatency::new(),
            hops: StackHop::ALL.map(|hop| RollingLatency::index(hop.histogram())),
            lateness: RollingLatency::index(latency::PLANT_TICK_LATENESS),
            cycles_per_second: cycles_per_second.max(1),
            records: 0,
        }
    }
}

impl Sink for LiveStatusSink {
    fn write(&mut self, cycle: &Cycle<'_>) -> Result<(), SinkError> {
        let t = cycle.timing;
        for ((from, to), live) in latency::stack_hops(t).into_iter().zip(self.hops) {
            if let Some(live) = live.filter(|_| from != 0 && to != 0) {
                self.rolling.record(live, to.saturating_sub(from));
            }
        }
        if let Some(live) = self.lateness {
            self.rolling.record(live, t.lateness_ns);
        }
        self.records += 1;
        if self.records % self.cycles_per_second == 0 {
            self.rolling.close_second();
        }
        Ok(())
    }

    fn status(&mut self, s: &RunStatus<'_>) {
        let newest = s.newest;
        let (c, m) = (s.counters, s.misses);
        let windows = self.rolling.windows();
        self.board.update(|status| {
            status.state = "running".into();
            status.elapsed_s = newest.time;
            status.seq = newest.seq;
            status.cycles_recorded = s.records;
            // A cycle the ring could not take is a gap in the seqs, counted in lost_cycles already.
            status.lost_cycles = c.lost_cycles;
            status.telemetry_overflow = c.telemetry_overflow;
            status.degraded_cycles = c.degraded_cycles;
            status.band_violations = s.band_violations;
            if status.latency.len() != windows.len() {
                status.latency = windows.to_vec();
            } else {
                status.latency.clone_from_slice(windows);
            }
            status.misses = MissesByCause {
                total: m.total(),
                plant_wakeup: m.plant_wakeup,
                vcpu_away: m.vcpu_away,
                injected: m.injected,
                stack: m.stack,
            };
            status.holds = HoldsByCause {
                total: c.hold_cycles + c.repeat_last,
                deadline: c.hold_deadline,
                invalid: c.hold_invalid,
                latched: c.hold_latched,
                plant_watchdog: c.hold_plant_watchdog,
                repeat_last: c.repeat_last,
            };
            status.joints.clone_from(&s.joints);
            if let Some(verdict) = &s.verdict {
                status.verdict = verdict.clone();
            }
        });
    }

    fn finish(self: Box<Self>) -> Result<Vec<String>, SinkError> {
        Ok(Vec::new())
    }
}
