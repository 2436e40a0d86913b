//! Fault-episode analysis: what each injected fault did, measured cycle by cycle as the recorder takes the cycles
//! in order (in constant memory, so that a run of any length can carry faults).
//!
//! A cycle is affected by a fault on the controller or the plant when it was held; by a fault on the observer when
//! the controller ran degraded (the design keeps control going on the last estimate) or it was held. An episode
//! runs from the first cycle at its injection's seq until control resumed, or until the next injection's seq
//! (an in-band fault, nan or late, shows in its own cycle or the next, or not at all: then its episode ends
//! there; a stall shows while it lasts or within [`STALL_EFFECT_WINDOW_NS`] of its end, or not at all).

use std::sync::atomic::Ordering;

use control_core::metrics::{CycleRecord, FLAG_DEGRADED};
use control_core::safety::CommandSource;
use ipc_types::ProcessKind;
use stack_rt::NS_PER_MS;

use super::inject::{FaultAction, Injection};
use super::shared::{child_index, Shared};
use stack_telemetry::record::{CycleTiming, EpisodeMeasures, FaultEpisode};

/// How long after a stall ends its effect may first show (ns): the chain's next cycles, with the stalled process
/// catching up. A stall that changed no cycle by then had no effect.
pub const STALL_EFFECT_WINDOW_NS: u64 = 20 * NS_PER_MS;

/// One injection's episode as far as the cycles seen so far tell.
#[derive(Debug, Clone, Copy, Default)]
struct Episode {
    /// Record index of the first cycle at or after the injection's seq.
    start: Option<usize>,
    /// The first index no longer in the episode (resume or the episode's stop), once known.
    end: Option<usize>,
    /// The gate first decided differently because of the fault: its actuator stamp.
    detect_ns: Option<u64>,
    /// The first hold: when it reached the plant.
    hold_ns: Option<u64>,
    /// Control resumed: the actuator stamp of the first healthy cycle.
    resume_ns: Option<u64>,
    hold_cycles: u64,
    max_error: f64,
    /// The tick of the start cycle (in-band faults act in it).
    start_tick_ns: u64,
}

/// The episodes of a run's injections, advanced one cycle at a time.
pub(super) struct EpisodeTracker {
    injections: Vec<Injection>,
    episodes: Vec<Episode>,
    /// For each injection, the seq of the next one (its episode stops there).
    next_at: Vec<u64>,
    /// The injections' indices by their seq; those before `first_open` have ended.
    order: Vec<usize>,
    first_open: usize,
    /// The injections whose episode began with the cycle last pushed.
    started: Vec<usize>,
    /// The injections whose episode ended with the cycle last pushed.
    ended: Vec<usize>,
}

impl EpisodeTracker {
    pub(super) fn new(injections: &[Injection]) -> Self {
        let next_at = (0..injections.len())
            .map(|idx| injections.iter().skip(idx + 1).map(|i| i.at_seq).min().unwrap_or(u64::MAX))
            .collect();
        let mut order: Vec<usize> = (0..injections.len()).collect();
        order.sort_by_key(|&idx| injections[idx].at_seq);
        Self {
            injections: injections.to_vec(),
            episodes: vec![Episode::default(); injections.len()],
            next_at,
            order,
            first_open: 0,
            started: Vec::with_capacity(injections.len()),
            ended: Vec::with_capacity(injections.len()),
        }
    }

    /// When injection `idx` was acted out (ns; 0 while unknown).
    fn injected_ns(&self, idx: usize, shared: &Shared) -> u64 {
        match self.injections[idx].action {
            FaultAction::Kill | FaultAction::Stall => shared.injected_ns[idx].load(Ordering::Acquire),
            FaultAction::Nan | FaultAction::Late => self.episodes[idx].start_tick_ns,
        }
    }

    /// Takes cycle `cycle_idx` (records come in order). Returns the injections whose episode began with it.
    pub(super) fn push(
        &mut self,
        cycle_idx: usize,
        record: &CycleRecord,
        timing: &CycleTiming,
        shared: &Shared,
    ) -> impl Iterator<Item = &Injection> + '_ {
        self.started.clear();
        self.ended.clear();
        while self.order.get(self.first_open).is_some_and(|&idx| self.episodes[idx].end.is_some()) {
            self.first_open += 1;
        }
        for position in self.first_open..self.order.len() {
            let idx = self.order[position];
            let injection = self.injections[idx];
            if self.episodes[idx].end.is_some() {
                continue;
            }
            if self.episodes[idx].start.is_none() {
                // The rest are later still.
                if record.seq < injection.at_seq {
                    break;
                }
                self.episodes[idx].start = Some(cycle_idx);
                self.episodes[idx].start_tick_ns = timing.tick_ns;
                self.started.push(idx);
            }
            let start = self.episodes[idx].start.unwrap_or(cycle_idx);
            // An in-band fault that changed neither its own cycle nor the next had no effect, nor had a stall that
            // changed no cycle by STALL_EFFECT_WINDOW_NS after it ended: what comes later is not its doing. A fault
            // that did change a cycle runs until control resumes.
            let injected_ns = self.injected_ns(idx, shared);
            let undetected = self.episodes[idx].detect_ns.is_none();
            let no_effect = undetected
                && match injection.action {
                    FaultAction::Nan | FaultAction::Late => cycle_idx >= start + 2,
                    FaultAction::Stall => {
                        injected_ns != 0
                            && timing.tick_ns > injected_ns + injection.duration_ns + STALL_EFFECT_WINDOW_NS
                    }
                    FaultAction::Kill => false,
                };
            if record.seq >= self.next_at[idx] || no_effect {
                self.episodes[idx].end = Some(cycle_idx);
                self.ended.push(idx);
                continue;
            }
            let affected = record.source.is_fallback()
                || (injection.target == ProcessKind::Observer && record.flags & FLAG_DEGRADED != 0);
            let healthy = record.source == CommandSource::Controller && record.flags & FLAG_DEGRADED == 0;
            // A cycle that began before the injection cannot show its effect (a stall may hit mid-cycle).
            let after_injection = timing.tick_ns + NS_PER_MS >= injected_ns;
            let episode = &mut self.episodes[idx];
            let resumed = match (injection.action, injection.target) {
                // A resumed plant: the first cycle it ticks after its restart with the controller in charge.
                (FaultAction::Kill, ProcessKind::Plant) => {
                    let respawn_ns = shared.injection_respawn_ns[idx].load(Ordering::Acquire);
                    healthy && timing.tick_ns > respawn_ns && respawn_ns > injected_ns
                }
                _ => healthy && episode.detect_ns.is_some(),
            };
            if resumed {
                episode.resume_ns = Some(timing.actuator_sent_ns);
                episode.end = Some(cycle_idx);
                self.ended.push(idx);
                continue;
            }
            if episode.detect_ns.is_none() && affected && after_injection {
                episode.detect_ns = Some(timing.actuator_sent_ns);
            }
            // The plant being dead, nothing is gated: the arm (simulated) stands still until the plant is back.
            if episode.hold_ns.is_none()
                && record.source.is_hold()
                && after_injection
                && injection.target != ProcessKind::Plant
            {
                // The hold reached the plant (or, if the gate's command did not, the plant held on its own).
                let reached = if timing.plant_command_recv_ns != 0 {
                    timing.plant_command_recv_ns
                } else {
                    timing.actuator_sent_ns
                };
                episode.hold_ns = Some(reached);
            }
            episode.hold_cycles += u64::from(record.source.is_hold());
            episode.max_error = episode.max_error.max(record.position_error().amax());
        }
        self.started.iter().map(|&idx| &self.injections[idx])
    }

    /// Whether an injected fault was in effect in cycle `cycle_idx`, the newest pushed.
    pub(super) fn in_fault(&self, cycle_idx: usize) -> bool {
        self.order[self.first_open.min(self.order.len())..]
            .iter()
            .map(|&idx| &self.episodes[idx])
            .take_while(|e| e.start.is_some())
            .any(|e| e.start.is_some_and(|s| s <= cycle_idx) && e.end.is_none_or(|end| cycle_idx < end))
    }

    /// The injections whose episode ended with the cycle last pushed.
    pub(super) fn ended(&self) -> &[usize] {
        &self.ended
    }

    /// The measures of every episode; those still open end with the record (`records` cycles).
    pub(super) fn finish(&self, records: usize, shared: &Shared, dt: f64) -> Vec<FaultEpisode> {
        (0..self.injections.len()).map(|idx| self.measure(idx, records, shared, dt)).collect()
    }

    /// The measures of injection `idx`'s episode so far; if still open, it ends with the record (`records` cycles).
    pub(super) fn measure(&self, idx: usize, records: usize, shared: &Shared, dt: f64) -> FaultEpisode {
        let injection = &self.injections[idx];
        let e = &self.episodes[idx];
        let injected_ns = self.injected_ns(idx, shared);
        let since = |ns: u64| (ns > injected_ns && injected_ns != 0).then(|| (ns - injected_ns) as f64);
        let start = e.start.unwrap_or(records);
        let end = e.end.unwrap_or(records).max(start);
        let respawn_ns = shared.injection_respawn_ns[idx].load(Ordering::Acquire);
        FaultEpisode {
            kind: injection.action.name().into(),
            target: injection.target.as_str().into(),
            at_s: injection.at_seq as f64 * dt,
            measures: EpisodeMeasures {
                detect_us: e.detect_ns.and_then(since).map(|v| v / 1e3),
                hold_us: e.hold_ns.and_then(since).map(|v| v / 1e3),
                restart_ms: (injection.action == FaultAction::Kill)
                    .then(|| since(respawn_ns))
                    .flatten()
                    .map(|v| v / 1e6),
                resume_ms: e.resume_ns.and_then(since).map(|v| v / 1e6),
                hold_cycles: e.hold_cycles,
                max_error_rad: e.max_error,
            },
            not_resumed: e
                .resume_ns
                .is_none()
                .then(|| shared.left_dead_since(child_index(injection.target), injection.at_seq))
                .flatten()
                .map(|why| format!("left dead: {}", why.name())),
            cycles: start..end,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs cycles 0..len at 1 ms (tick k at k ms), with the gate's fallback in the cycles of `held`, through a
    /// tracker of one stall of the plant injected at cycle 100 for 30 ms.
    fn stall_episode(held: &[u64], len: u64) -> FaultEpisode {
        let injection = Injection {
            action: FaultAction::Stall,
            target: ProcessKind::Plant,
            at_seq: 100,
            duration_ns: 30 * NS_PER_MS,
        };
        let shared = Shared::new(1);
        shared.injected_ns[0].store(100 * NS_PER_MS, Ordering::Release);
        let mut tracker = EpisodeTracker::new(&[injection]);
        for seq in 0..len {
            let source = if held.contains(&seq) { CommandSource::RepeatLast } else { CommandSource::Controller };
            let timing = CycleTiming {
                tick_ns: seq * NS_PER_MS,
                actuator_sent_ns: seq * NS_PER_MS + 50_000,
                ..Default::default()
            };
            let _ = tracker
                .push(seq as usize, &CycleRecord::zeroed(seq, seq as f64 * 1e-3, source), &timing, &shared)
                .count();
        }
        tracker.finish(len as usize, &shared, 1e-3).remove(0)
    }

    /// A stall that changed a cycle while it lasted runs until control resumes; one that changed none by the end
    /// of its window had no effect, and a fallback long after it (the VM's) is not put down to it.
    #[test]
    fn a_stall_is_measured_only_within_its_window() {
        let seen = stall_episode(&[131, 132], 3000);
        assert!(seen.measures.detect_us.is_some_and(|us| (31_000.0..31_100.0).contains(&us)), "{seen:?}");
        assert!(seen.measures.resume_ms.is_some_and(|ms| (33.0..33.1).contains(&ms)), "{seen:?}");
        let unrelated = stall_episode(&[2500], 3000);
        assert_eq!((unrelated.measures.detect_us, unrelated.measures.resume_ms), (None, None), "{unrelated:?}");
        assert_eq!(unrelated.cycles.end, 151, "the episode ends after the stall's 30 ms and its 20 ms window");
    }
}
