//! The recorder thread: takes completed cycles off the gate loop's ring and streams them, in constant memory
//! however long the run goes on: `telemetry.csv` (rotated when asked), `misses.csv`, the latency histograms and
//! their interval log, the control figures accumulated cycle by cycle, the fault episodes, a decimated copy of
//! the record for the figures, and the live status on the [`LiveBoard`]. The files and the live status are
//! [`Sink`]s: each cycle, event and final decision goes to every one of them in turn.
//!
//! A cycle is processed once [`LOOKAHEAD`] newer ones have come (or the run ended): its miss is classified with
//! the next cycle's stamps, and by then the warden thread has stamped any kill or stall that hit it.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use rtrb::Consumer;

use control_core::metrics::{ControlFigures, CycleRecord, FiguresAccumulator};
use control_core::replay::Decisions;
use control_core::safety::CommandSource;
use control_core::unpad;
use stack_rt::{monotonic_ns, NS_PER_S};
use stack_telemetry::decisions::{DecisionLog, DECISIONS_FILE_NAME};
use stack_telemetry::latency::budget::{budget_counters, control_values};
use stack_telemetry::latency::{self, Budget, HistId, LatencySet, LatencySetCreateError, StackHop};
use stack_telemetry::live::{JointStatus, LiveBoard, LiveVerdict};
use stack_telemetry::record::{Arrival, CycleTiming, FaultEpisode, MissCounts, RunEvent, StackCounters};
use stack_telemetry::sink::csv::{MissesCsv, TelemetryCsv};
use stack_telemetry::sink::decisions::DecisionsCsv;
use stack_telemetry::sink::hlog::HlogFile;
use stack_telemetry::sink::live::LiveStatusSink;
use stack_telemetry::sink::{Cycle, RunStatus, Sink, SinkError};
use stack_telemetry::stream::rotate::Rotation;

use super::episodes::EpisodeTracker;
use super::inject::{Injection, RecorderStall};
use super::misses::{self, CycleWindows};
use super::run::Pending;
use super::shared::{Shared, CHILDREN};

/// Completed cycles the ring between the gate loop and the recorder holds (several seconds at 1 kHz).
pub(super) const RECORDER_RING: usize = 8192;

/// Capacity of the ring of decision facts from the gate loop: a few per cycle, as many cycles as the ring of
/// records holds.
pub(super) const ARRIVAL_RING: usize = 4 * RECORDER_RING;

/// Cycles the recorder stays behind the newest one it has taken.
pub const LOOKAHEAD: usize = 128;

/// The most records kept for the figures: beyond it, every other one is dropped and the stride doubles.
pub const PLOT_CAPACITY: usize = 32_768;

/// Why the recorder could not keep the record or write its files.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("histograms: {0}")]
    Histograms(#[from] LatencySetCreateError),
    #[error("histogram {0} missing")]
    MissingHistogram(&'static str),
    #[error(transparent)]
    Sink(#[from] SinkError),
}

/// What the recorder needs to know of the run.
pub(super) struct RecorderSetup {
    pub(super) out_dir: PathBuf,
    pub(super) helper_core: Option<usize>,
    pub(super) n_joints: usize,
    pub(super) joint_names: Vec<String>,
    pub(super) dt: f64,
    pub(super) rotation: Option<Rotation>,
    pub(super) injections: Vec<Injection>,
    /// Injected stalls of this thread.
    pub(super) recorder_stalls: Vec<RecorderStall>,
    pub(super) windows: CycleWindows,
    pub(super) budget: Budget,
    pub(super) board: Arc<LiveBoard>,
    pub(super) shared: Arc<Shared>,
    /// Records kept for the figures at most (the run's length if shorter than [`PLOT_CAPACITY`]).
    pub(super) plot_capacity: usize,
    pub(super) rate_slip: RateSlip,
    /// Checks fed each cycle once its decisions are final, and each episode once measured.
    pub(super) watch: Option<super::watch::Watch>,
}

/// What the recorder thread built.
pub(super) struct Recorded {
    pub(super) records: u64,
    pub(super) figures: ControlFigures,
    pub(super) plot: DecimatedRecords,
    pub(super) latency: LatencySet,
    pub(super) counters: StackCounters,
    pub(super) faults: Vec<FaultEpisode>,
    pub(super) misses: MissCounts,
    /// What went wrong with a streamed file that did not stop the run (the MCAP file stops at its first error).
    pub(super) warnings: Vec<String>,
}

/// A copy of the record that keeps at most a fixed number of cycles, evenly spaced: every `stride`-th.
#[derive(Debug, Clone, Default)]
pub struct DecimatedRecords {
    pub records: Vec<CycleRecord>,
    pub stride: u64,
    capacity: usize,
    seen: u64,
}

impl DecimatedRecords {
    pub fn new(capacity: usize) -> Self {
        Self { records: Vec::with_capacity(capacity.max(2)), stride: 1, capacity: capacity.max(2), seen: 0 }
    }

    /// Offers the run's next record.
    pub fn push(&mut self, record: &CycleRecord) {
        if self.seen % self.stride == 0 {
            if self.records.len() == self.capacity {
                // Keep the even ones: those at multiples of twice the stride.
                let mut keep = 0;
                for idx in (0..self.records.len()).step_by(2) {
                    self.records[keep] = self.records[idx];
                    keep += 1;
                }
                self.records.truncate(keep);
                self.stride *= 2;
            }
            if self.seen % self.stride == 0 {
                self.records.push(*record);
            }
        }
        self.seen += 1;
    }
}

/// The recorder thread: takes completed cycles off the ring until the gate loop drops its end. Runs at normal
/// priority, on the helper core.
pub(super) fn record_cycles<const N: usize>(
    mut from_gate: Consumer<Pending>,
    mut arrivals: Consumer<Arrival>,
    setup: RecorderSetup,
    figures: FiguresAccumulator<N>,
) -> Result<Recorded, RecorderError> {
    // Move to the helper core first, while still at the gate thread's SCHED_FIFO priority: demoted to normal
    // priority on the gate's core, this thread would not run again while the real-time chain keeps that core
    // busy (lockstep does, for the whole run), and the ring would overflow.
    if let Some(core) = setup.helper_core {
        let _ = stack_rt::pin_current_thread(core);
    }
    let _ = stack_rt::set_normal_scheduling();
    let joint_names = setup.joint_names.clone();
    let mut stalls = setup.recorder_stalls.clone();
    stalls.sort_by_key(|s| std::cmp::Reverse(s.at_seq));
    let mut recorder = Recorder::<N>::new(setup, figures, joint_names)?;
    let mut lookahead: VecDeque<Pending> = VecDeque::with_capacity(LOOKAHEAD + 1);
    let mut outcome = Ok(());
    loop {
        recorder.decisions.arrive_all(&mut arrivals);
        match from_gate.pop() {
            Ok(done) => {
                if stalls.last().is_some_and(|s| s.at_seq <= done.record.seq) {
                    if let Some(stall) = stalls.pop() {
                        std::thread::sleep(Duration::from_nanos(stall.duration_ns));
                    }
                }
                lookahead.push_back(done);
                if lookahead.len() > LOOKAHEAD {
                    if let Some(oldest) = lookahead.pop_front() {
                        outcome = outcome.and_then(|()| recorder.take(oldest, lookahead.front()));
                    }
                }
            }
            Err(_) if from_gate.is_abandoned() => break,
            Err(_) => {
                recorder.idle();
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
    recorder.decisions.arrive_all(&mut arrivals);
    while let Some(oldest) = lookahead.pop_front() {
        outcome = outcome.and_then(|()| recorder.take(oldest, lookahead.front()));
    }
    outcome?;
    recorder.finish()
}

/// When a run's rate counts as not held: `stack.rate_slip_percent` and `stack.rate_slip_seconds`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct RateSlip {
    /// The share of a second's ticks that may go unkept before that second counts against the rate.
    pub(super) share: f64,
    /// Seconds in a row over `share` that end the run (0: never).
    pub(super) seconds: u32,
}

impl RateSlip {
    pub(super) fn of(stack: &stack_rt::StackSettings) -> Self {
        Self { share: stack.rate_slip_percent / 100.0, seconds: stack.rate_slip_seconds }
    }
}

/// Whether the chain keeps its ticks, second by second of plant time: the ticks the plant's grid skipped (woken a
/// period late or more) and the states that never reached the gate (a gate too slow for the rate).
#[derive(Debug)]
struct RateWatch {
    period_ns: u64,
    rule: RateSlip,
    cycles: u64,
    slipped: u64,
    seconds_over: u32,
}

impl RateWatch {
    fn new(period_ns: u64, rule: RateSlip) -> Self {
        Self { period_ns, rule, cycles: 0, slipped: 0, seconds_over: 0 }
    }

    /// Takes one cycle's tick lateness and the states missed before it; at the end of a second over the rule's
    /// share for the rule's `seconds`th time in a row, returns that second's share of ticks not kept.
    fn push(&mut self, lateness_ns: u64, states_missed: u64, cycles_per_second: u64) -> Option<f64> {
        self.cycles += 1 + states_missed;
        self.slipped += states_missed;
        if self.period_ns > 0 && lateness_ns >= self.period_ns {
            self.slipped += lateness_ns / self.period_ns;
        }
        if self.cycles < cycles_per_second {
            return None;
        }
        let share = self.slipped as f64 / (self.cycles + self.slipped) as f64;
        (self.cycles, self.slipped) = (0, 0);
        self.seconds_over = if share > self.rule.share { self.seconds_over + 1 } else { 0 };
        (self.rule.seconds > 0 && self.seconds_over >= self.rule.seconds).then_some(share)
    }
}

/// Histogram ids of the stack's measures.
struct Hists {
    lateness: HistId,
    /// Each of [`latency::stack_hops`], in [`StackHop::ALL`]'s order.
    hops: [HistId; StackHop::COUNT],
    compute_observer: HistId,
    compute_controller: HistId,
}

impl Hists {
    fn new(set: &LatencySet) -> Result<Self, RecorderError> {
        let id = |name: &'static str| set.id(name).ok_or(RecorderError::MissingHistogram(name));
        let mut hops = [id(latency::PLANT_TICK_LATENESS)?; StackHop::COUNT];
        for (slot, hop) in hops.iter_mut().zip(StackHop::ALL) {
            *slot = id(hop.histogram())?;
        }
        Ok(Self {
            lateness: id(latency::PLANT_TICK_LATENESS)?,
            hops,
            compute_observer: id(latency::COMPUTE_OBSERVER)?,
            compute_controller: id(latency::COMPUTE_CONTROLLER)?,
        })
    }
}

struct Recorder<const N: usize> {
    setup: RecorderSetup,
    /// The run's outputs, each cycle handed to every one in this order.
    sinks: Vec<Box<dyn Sink>>,
    /// The part of the rotated files being written.
    part: u32,
    latency: LatencySet,
    hists: Hists,
    decisions: DecisionLog,
    /// Cycles whose decisions became final, on their way to the sinks (and the watch).
    finalized: Vec<(u64, Decisions)>,
    figures: FiguresAccumulator<N>,
    plot: DecimatedRecords,
    episodes: EpisodeTracker,
    counters: StackCounters,
    miss_counts: MissCounts,
    records: u64,
    last_seq: Option<u64>,
    interval_start_ns: u64,
    cycles_per_second: u64,
    rate: RateWatch,
    hold_run: u64,
    seen_restarts: [u32; 3],
    seen_gave_up: bool,
    seen_overflow: u64,
    newest: Option<CycleRecord>,
    /// With a watch: the cycles taken whose decisions are not final yet.
    awaiting: VecDeque<(CycleRecord, Option<CommandSource>)>,
    /// With a watch: the episodes already handed over.
    episodes_told: Vec<bool>,
    /// CLOCK_REALTIME - CLOCK_MONOTONIC at the start (ns): a tick on the wall clock, for the sinks' log times.
    wall_offset_ns: i128,
    /// The wall clock at the start (ns since the Unix epoch), for cycles without a tick.
    wall_start_ns: u64,
    warnings: Vec<String>,
}

/// The run's sinks in `setup.out_dir`: telemetry.csv, misses.csv, latency.hlog, decisions.csv, telemetry.mcap (a
/// file that cannot be written, or an MCAP not built in, is a warning) and the live status.
fn open_sinks(
    setup: &RecorderSetup,
    joint_names: Vec<String>,
    cycles_per_second: u64,
    warnings: &mut Vec<String>,
) -> Result<Vec<Box<dyn Sink>>, RecorderError> {
    let dir = &setup.out_dir;
    let hlog = HlogFile::create(dir)?;
    let telemetry = TelemetryCsv::create(dir, setup.n_joints, setup.rotation)?;
    let misses = MissesCsv::create(dir)?;
    let decisions = DecisionsCsv::create(dir)?;
    let mut sinks: Vec<Box<dyn Sink>> =
        vec![Box::new(telemetry), Box::new(misses), Box::new(hlog), Box::new(decisions)];
    match stack_telemetry::sink::mcap_sink(dir, joint_names, setup.rotation.is_some()) {
        Ok(mcap) => sinks.push(mcap),
        Err(note) => warnings.push(note),
    }
    sinks.push(Box::new(LiveStatusSink::new(Arc::clone(&setup.board), cycles_per_second)));
    Ok(sinks)
}

impl<const N: usize> Recorder<N> {
    fn new(
        setup: RecorderSetup,
        figures: FiguresAccumulator<N>,
        joint_names: Vec<String>,
    ) -> Result<Self, RecorderError> {
        let latency = LatencySet::new(latency::STACK_HISTOGRAMS, monotonic_ns(), SystemTime::now())?;
        let hists = Hists::new(&latency)?;
        let cycles_per_second = (1.0 / setup.dt).round().max(1.0) as u64;
        let mut warnings = Vec::new();
        let sinks = open_sinks(&setup, joint_names, cycles_per_second, &mut warnings)?;
        let wall_start_ns = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let wall_offset_ns = i128::from(wall_start_ns) - i128::from(monotonic_ns());
        Ok(Self {
            sinks,
            part: 0,
            wall_offset_ns,
            wall_start_ns,
            warnings,
            episodes: EpisodeTracker::new(&setup.injections),
            plot: DecimatedRecords::new(setup.plot_capacity),
            latency,
            hists,
            decisions: DecisionLog::new(RECORDER_RING + LOOKAHEAD),
            finalized: Vec::with_capacity(64),
            figures,
            counters: StackCounters::default(),
            miss_counts: MissCounts::default(),
            records: 0,
            last_seq: None,
            interval_start_ns: 0,
            cycles_per_second,
            rate: RateWatch::new((setup.dt * 1e9).round() as u64, setup.rate_slip),
            hold_run: 0,
            seen_restarts: [0; 3],
            seen_gave_up: false,
            seen_overflow: 0,
            newest: None,
            awaiting: VecDeque::new(),
            episodes_told: vec![false; setup.injections.len()],
            setup,
        })
    }

    /// A cycle's log time: its tick on the wall clock.
    fn log_time_ns(&self, tick_ns: u64, time_s: f64) -> u64 {
        if tick_ns == 0 {
            self.wall_start_ns + (time_s * 1e9) as u64
        } else {
            u64::try_from(i128::from(tick_ns) + self.wall_offset_ns).unwrap_or(0)
        }
    }

    /// An event of the run, to every sink.
    fn event(&mut self, tick_ns: u64, event: RunEvent) -> Result<(), RecorderError> {
        let time_s = self.newest.map_or(0.0, |r| r.time);
        let log_time = self.log_time_ns(tick_ns, time_s);
        for sink in &mut self.sinks {
            sink.event(log_time, &event)?;
        }
        Ok(())
    }

    /// Hands the interval log text closed since the last call to the sinks (it stays pending if one failed).
    fn interval_log(&mut self) -> Result<(), RecorderError> {
        let text = self.latency.pending_log();
        for sink in &mut self.sinks {
            sink.interval_log(text)?;
        }
        self.latency.clear_log();
        Ok(())
    }

    /// Hands the cycles whose decisions became final to the sinks, then to the watch.
    fn decided(&mut self) -> Result<(), RecorderError> {
        for (seq, decisions) in &self.finalized {
            for sink in &mut self.sinks {
                sink.decided(*seq, decisions)?;
            }
        }
        if self.setup.watch.is_some() {
            self.watch_cycles();
        }
        self.finalized.clear();
        Ok(())
    }

    /// Takes one cycle; `next` is the one after it, if already here.
    fn take(&mut self, done: Pending, next: Option<&Pending>) -> Result<(), RecorderError> {
        let Pending { record, timing, decisions } = done;
        let dropped = self.setup.shared.arrivals_dropped.load(Ordering::Acquire);
        self.decisions.take(record.seq, decisions, dropped, &mut self.finalized);
        if self.setup.watch.is_some() {
            self.awaiting.push_back((record, timing.gate_source));
        }
        self.decided()?;
        let cycle_idx = self.records as usize;
        if let Some(last) = self.last_seq {
            self.counters.lost_cycles += record.seq.saturating_sub(last + 1);
        }
        self.last_seq = Some(record.seq);
        self.records += 1;
        let tick_ns = timing.tick_ns;
        // The interval log closes once a second of plant time.
        if self.interval_start_ns == 0 {
            self.interval_start_ns = tick_ns;
        }
        if tick_ns.saturating_sub(self.interval_start_ns) >= NS_PER_S {
            self.interval_start_ns = tick_ns;
            if self.latency.tick_interval(tick_ns).is_ok() {
                let _ = self.interval_log();
            }
        }
        self.count_cycle(&record, &timing);
        if let Some(share) = self.rate.push(timing.lateness_ns, timing.states_missed, self.cycles_per_second) {
            let shared = &self.setup.shared;
            if shared.rate_not_held_ppm.load(Ordering::Acquire) == 0 {
                shared.rate_not_held_seq.store(record.seq, Ordering::Release);
                shared.rate_not_held_ppm.store(((share * 1e6) as u64).max(1), Ordering::Release);
            }
        }
        self.episodes_of(cycle_idx, &record, &timing)?;
        let in_fault = self.episodes.in_fault(cycle_idx);
        let next_timing = next.map(|n| &n.timing);
        let miss = misses::classify_one(cycle_idx, &timing, record.source, next_timing, in_fault, &self.setup.windows);
        if let Some(miss) = &miss {
            self.miss_counts.add(miss);
            let event = RunEvent::Miss {
                seq: record.seq,
                cause: miss.cause,
                site: miss.site,
                evidence_us: miss.evidence_ns as f64 / 1e3,
            };
            self.event(tick_ns, event)?;
        }
        self.hold_events(&record, tick_ns)?;
        self.process_events(record.seq, tick_ns)?;

        if self.sinks.iter().any(|sink| sink.rotation_due(record.time)) {
            self.part += 1;
            for sink in &mut self.sinks {
                sink.rotate(self.part, record.time)?;
            }
        }
        let cycle = Cycle {
            record: &record,
            timing: &timing,
            miss: miss.as_ref(),
            log_time_ns: self.log_time_ns(tick_ns, record.time),
        };
        for sink in &mut self.sinks {
            sink.write(&cycle)?;
        }

        self.figures.push(&record);
        self.plot.push(&record);
        self.newest = Some(record);
        if self.records % (self.cycles_per_second / 10).max(1) == 0 {
            self.publish_live(self.records % self.cycles_per_second == 0);
        }
        Ok(())
    }

    /// The fault episodes that start with this cycle (an event each), and, with a watch, those that ended.
    fn episodes_of(
        &mut self,
        cycle_idx: usize,
        record: &CycleRecord,
        timing: &CycleTiming,
    ) -> Result<(), RecorderError> {
        let started: Vec<RunEvent> = self
            .episodes
            .push(cycle_idx, record, timing, &self.setup.shared)
            .map(|i| RunEvent::Fault {
                seq: record.seq,
                kind: i.action.name().into(),
                target: i.target.as_str().into(),
            })
            .collect();
        for event in started {
            self.event(timing.tick_ns, event)?;
        }
        if let Some(watch) = &self.setup.watch {
            for &idx in self.episodes.ended() {
                self.episodes_told[idx] = true;
                let episode = self.episodes.measure(idx, self.records as usize, &self.setup.shared, self.setup.dt);
                watch.episode_ended(idx, &episode, record.seq);
            }
        }
        Ok(())
    }

    /// Counts the cycle's holds and feeds its latencies to the histograms.
    fn count_cycle(&mut self, record: &CycleRecord, t: &CycleTiming) {
        self.counters.count_record(record);
        let h = &self.hists;
        for (id, (from, to)) in h.hops.into_iter().zip(latency::stack_hops(t)) {
            if from != 0 && to != 0 {
                self.latency.record_elapsed(id, from, to);
            }
        }
        self.latency.record(h.lateness, t.lateness_ns);
        if t.observer_compute_ns != 0 {
            self.latency.record(h.compute_observer, t.observer_compute_ns);
        }
        if t.controller_compute_ns != 0 {
            self.latency.record(h.compute_controller, t.controller_compute_ns);
        }
    }

    fn hold_events(&mut self, record: &CycleRecord, tick_ns: u64) -> Result<(), RecorderError> {
        if record.source.is_hold() {
            if self.hold_run == 0 {
                self.event(tick_ns, RunEvent::HoldStarted { seq: record.seq, source: record.source.name() })?;
            }
            self.hold_run += 1;
        } else if self.hold_run > 0 {
            let cycles = std::mem::take(&mut self.hold_run);
            self.event(tick_ns, RunEvent::HoldEnded { seq: record.seq, cycles })?;
        }
        Ok(())
    }

    /// Restarts, a given-up child and ring overflows, as the shared counters tell.
    fn process_events(&mut self, seq: u64, tick_ns: u64) -> Result<(), RecorderError> {
        let shared = Arc::clone(&self.setup.shared);
        for (idx, kind) in CHILDREN.iter().enumerate() {
            let count = shared.restarts[idx].load(Ordering::Acquire);
            if count > self.seen_restarts[idx] {
                self.seen_restarts[idx] = count;
                self.event(tick_ns, RunEvent::Restart { seq, process: kind.as_str(), count })?;
            }
        }
        if !self.seen_gave_up && shared.gave_up.load(Ordering::Acquire) {
            self.seen_gave_up = true;
            let process =
                (0..3).find(|&i| shared.dead[i].load(Ordering::Acquire)).map_or("a child", |i| CHILDREN[i].as_str());
            self.event(tick_ns, RunEvent::GaveUp { seq, process })?;
        }
        let overflow = shared.telemetry_overflow.load(Ordering::Acquire);
        if overflow > self.seen_overflow {
            let cycles = overflow - self.seen_overflow;
            self.seen_overflow = overflow;
            self.event(tick_ns, RunEvent::Overflow { seq, cycles })?;
        }
        Ok(())
    }

    /// Hands the cycles whose decisions became final to the watch.
    fn watch_cycles(&mut self) {
        let Some(watch) = &self.setup.watch else { return };
        for &(seq, decisions) in &self.finalized {
            while let Some(&(record, gate_source)) = self.awaiting.front() {
                if record.seq > seq {
                    // Facts of a cycle that was never recorded.
                    break;
                }
                self.awaiting.pop_front();
                // A cycle older than `seq` lost its facts from the log: nominal as far as is known.
                let known = if record.seq == seq { &decisions } else { &Decisions::NOMINAL };
                watch.cycle(&record, gate_source, known);
                if record.seq == seq {
                    break;
                }
            }
        }
    }

    /// While no cycle comes: writes out what is buffered, so that the files are current.
    fn idle(&mut self) {
        for sink in &mut self.sinks {
            let _ = sink.flush();
        }
    }

    /// The counters a budget names, as of now.
    fn counters_so_far(&self) -> StackCounters {
        let m = &self.miss_counts;
        StackCounters {
            deadline_misses: m.total(),
            deadline_misses_stack: m.stack,
            deadline_misses_plant_wakeup: m.plant_wakeup,
            deadline_misses_vcpu_away: m.vcpu_away,
            deadline_misses_injected: m.injected,
            telemetry_overflow: self.setup.shared.telemetry_overflow.load(Ordering::Acquire),
            ..self.counters
        }
    }

    /// Hands the figures so far to the sinks (`with_verdict`: the budget evaluated too, once a second).
    fn publish_live(&mut self, with_verdict: bool) {
        let Some(newest) = self.newest else { return };
        let so_far = self.figures.so_far();
        let counters = self.counters_so_far();
        let verdict = with_verdict.then(|| {
            let verdict = self.setup.budget.evaluate(
                &self.latency,
                &budget_counters(&counters),
                &control_values(self.records, counters.hold_latched, so_far.ppf_violations, so_far.max_error.amax()),
            );
            LiveVerdict {
                pass: verdict.pass,
                failures: verdict.lines.iter().filter(|l| !l.pass && !l.informational).map(|l| l.to_string()).collect(),
            }
        });
        let error: nalgebra::SVector<f64, N> = unpad(&newest.position_error());
        let joints: Vec<JointStatus> = (0..N)
            .map(|j| {
                let finite = |v: f64| v.is_finite().then_some(v);
                JointStatus {
                    position: newest.state.position[j],
                    velocity: newest.state.velocity[j],
                    reference: newest.reference.position[j],
                    error: error[j],
                    band_upper: finite(newest.band_high[j]),
                    band_lower: finite(newest.band_low[j]),
                    torque: newest.torque[j],
                    max_error: so_far.max_error[j],
                    rmse: so_far.rmse[j],
                }
            })
            .collect();
        let status = RunStatus {
            newest: &newest,
            records: self.records,
            counters: &counters,
            misses: &self.miss_counts,
            band_violations: so_far.ppf_violations,
            joints,
            verdict,
        };
        for sink in &mut self.sinks {
            sink.status(&status);
        }
    }

    fn finish(mut self) -> Result<Recorded, RecorderError> {
        if self.hold_run > 0 {
            let seq = self.last_seq.unwrap_or(0) + 1;
            let cycles = self.hold_run;
            self.event(0, RunEvent::HoldEnded { seq, cycles })?;
        }
        self.publish_live(true);
        let _ = self.latency.tick_interval(monotonic_ns());
        self.interval_log()?;
        let faults = self.episodes.finish(self.records as usize, &self.setup.shared, self.setup.dt);
        self.decisions.finish(&mut self.finalized);
        self.decided()?;
        if let Some(watch) = &self.setup.watch {
            for (record, gate_source) in self.awaiting.drain(..) {
                watch.cycle(&record, gate_source, &Decisions::NOMINAL);
            }
            let last_seq = self.last_seq.unwrap_or(0);
            for (idx, episode) in faults.iter().enumerate().filter(|(idx, _)| !self.episodes_told[*idx]) {
                watch.episode_ended(idx, episode, last_seq);
            }
        }
        if self.decisions.lost > 0 {
            self.warnings.push(format!(
                "{DECISIONS_FILE_NAME} is incomplete: {} samples came too late or too many at once to be placed; a \
                 replay stops at the first cycle marked lost",
                self.decisions.lost
            ));
        }
        for sink in std::mem::take(&mut self.sinks) {
            let told = sink.finish()?;
            self.warnings.extend(told);
        }
        Ok(Recorded {
            warnings: self.warnings,
            records: self.records,
            figures: self.figures.finish(),
            plot: self.plot,
            latency: self.latency,
            counters: self.counters,
            faults,
            misses: self.miss_counts,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use control_core::safety::CommandSource;

    /// A second with a long stall counts against the rate, and only seconds over the share in a row end it.
    #[test]
    fn the_rate_is_not_held_after_seconds_of_slipped_ticks_in_a_row() {
        let rule = RateSlip { share: 0.05, seconds: 3 };
        let second = |watch: &mut RateWatch, slipped_every: u64| {
            (0..1000u64)
                .map(|k| {
                    watch.push(if slipped_every > 0 && k % slipped_every == 0 { 2_500_000 } else { 40_000 }, 0, 1000)
                })
                .last()
                .flatten()
        };
        // 1 tick in 20 woken 2.5 periods late slips 2 ticks each: 100 of 1100, over 5 %.
        let mut watch = RateWatch::new(1_000_000, rule);
        assert_eq!(second(&mut watch, 20), None);
        assert_eq!(second(&mut watch, 20), None);
        // A clean second starts the count again.
        assert_eq!(second(&mut watch, 0), None);
        assert_eq!(second(&mut watch, 20), None);
        assert_eq!(second(&mut watch, 20), None);
        let share = second(&mut watch, 20).expect("the third second over the share in a row");
        assert!((share - 100.0 / 1100.0).abs() < 1e-12, "{share}");
        // Under the share (1 tick in 50 slips 2: 40 of 1040) never counts.
        let mut watch = RateWatch::new(1_000_000, rule);
        assert!((0..10).all(|_| second(&mut watch, 50).is_none()));
        // The same ticks against a stricter share do.
        let mut watch = RateWatch::new(1_000_000, RateSlip { share: 0.01, seconds: 3 });
        assert!((0..3).filter_map(|_| second(&mut watch, 50)).next().is_some());
        // Seconds 0: the rule never ends a run.
        let mut watch = RateWatch::new(1_000_000, RateSlip { share: 0.05, seconds: 0 });
        assert!((0..10).all(|_| second(&mut watch, 2).is_none()));
        // States lost before the gate count as ticks not kept: 1 lost after every 10th state recorded.
        let mut watch = RateWatch::new(1_000_000, rule);
        let lossy = |watch: &mut RateWatch| {
            (0..1000u64).map(|k| watch.push(40_000, u64::from(k % 10 == 0), 1000)).flatten().last()
        };
        let shares: Vec<Option<f64>> = (0..3).map(|_| lossy(&mut watch)).collect();
        assert!(shares[0].is_none() && shares[2].is_some_and(|s| s > 0.05), "{shares:?}");
    }

    #[test]
    fn the_decimated_record_stays_bounded_and_evenly_spaced() {
        let mut plot = DecimatedRecords::new(8);
        let mut record = CycleRecord::zeroed(0, 0.0, CommandSource::Controller);
        for seq in 0..100 {
            record.seq = seq;
            plot.push(&record);
            assert!(plot.records.len() <= 8);
        }
        let seqs: Vec<u64> = plot.records.iter().map(|r| r.seq).collect();
        assert_eq!(plot.stride, 16);
        assert_eq!(seqs, [0, 16, 32, 48, 64, 80, 96]);
    }
}
