//! The recorder thread: takes completed cycles off the gate loop's ring and streams them, in constant memory
//! however long the run goes on: `telemetry.csv` (rotated when asked), `misses.csv`, the latency histograms and
//! their interval log, the control figures accumulated cycle by cycle, the fault episodes, a decimated copy of
//! the record for the figures, and the live status on the [`LiveBoard`].
//!
//! A cycle is processed once [`LOOKAHEAD`] newer ones have come (or the run ended): its miss is classified with
//! the next cycle's stamps, and by then the monitor thread has stamped any kill or stall that hit it.

use std::collections::VecDeque;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use rtrb::Consumer;

use control_core::metrics::{ControlFigures, CycleRecord, FiguresAccumulator};
use control_core::unpad;
use stack_rt::{monotonic_ns, NS_PER_S};

use super::children::{Shared, CHILDREN};
use super::decisions::{DecisionLog, DECISIONS_FILE_NAME};
use super::episodes::EpisodeTracker;
use super::inject::{Injection, RecorderStall};
use super::misses::{self, CycleWindows, Miss, MissCounts};
use super::record::{Arrival, CycleTiming, FaultEpisode, Pending, RunEvent, StackCounters};
use crate::latency::rolling::RollingLatency;
use crate::latency::{self, Budget, HistId, LatencySet, LatencySetCreateError};
use crate::live::{HoldsByCause, JointStatus, LiveBoard, LiveVerdict, MissesByCause};
use crate::stream::mcap::McapSink;
use crate::stream::rotate::{PartNames, RotatingText, Rotation, StreamWriteError};
use control_core::replay::Decisions;
use control_core::safety::CommandSource;

/// Completed cycles the ring between the gate loop and the recorder holds (several seconds at 1 kHz).
pub(super) const RECORDER_RING: usize = 8192;

/// Capacity of the ring of decision facts from the gate loop: a few per cycle, as many cycles as the ring of
/// records holds.
pub(super) const ARRIVAL_RING: usize = 4 * RECORDER_RING;

/// Cycles the recorder stays behind the newest one it has taken.
pub const LOOKAHEAD: usize = 128;

/// The most records kept for the figures: beyond it, every other one is dropped and the stride doubles.
pub const PLOT_CAPACITY: usize = 32_768;

/// The name of the run folder's per-cycle file (numbered parts when rotated).
pub const TELEMETRY_STEM: &str = "telemetry";

/// Why the recorder could not keep the record or write its files.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    #[error("creating {}: {source}", path.display())]
    CreateLog {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("histograms: {0}")]
    Histograms(#[from] LatencySetCreateError),
    #[error("histogram {0} missing")]
    MissingHistogram(&'static str),
    #[error("writing {}: {source}", path.display())]
    WriteLog {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Stream(#[from] StreamWriteError),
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
    state_to_observer: HistId,
    state_to_controller: HistId,
    estimate_to_controller: HistId,
    command_to_supervisor: HistId,
    actuator_to_plant: HistId,
    end_to_end: HistId,
    compute_observer: HistId,
    compute_controller: HistId,
    compute_supervisor: HistId,
    decision_after_tick: HistId,
    /// The index in the rolling windows of each hop of [`Recorder::count_cycle`], in its order, and of the lateness.
    live_hops: [Option<usize>; 8],
    live_lateness: Option<usize>,
}

impl Hists {
    fn new(set: &LatencySet) -> Result<Self, RecorderError> {
        let id = |name: &'static str| set.id(name).ok_or(RecorderError::MissingHistogram(name));
        Ok(Self {
            lateness: id(latency::PLANT_TICK_LATENESS)?,
            state_to_observer: id(latency::HOP_STATE_TO_OBSERVER)?,
            state_to_controller: id(latency::HOP_STATE_TO_CONTROLLER)?,
            estimate_to_controller: id(latency::HOP_ESTIMATE_TO_CONTROLLER)?,
            command_to_supervisor: id(latency::HOP_COMMAND_TO_SUPERVISOR)?,
            actuator_to_plant: id(latency::HOP_ACTUATOR_TO_PLANT)?,
            end_to_end: id(latency::END_TO_END)?,
            compute_observer: id(latency::COMPUTE_OBSERVER)?,
            compute_controller: id(latency::COMPUTE_CONTROLLER)?,
            compute_supervisor: id(latency::COMPUTE_SUPERVISOR)?,
            decision_after_tick: id(latency::GATE_DECISION_AFTER_TICK)?,
            live_hops: [
                latency::HOP_STATE_TO_OBSERVER,
                latency::HOP_STATE_TO_CONTROLLER,
                latency::HOP_ESTIMATE_TO_CONTROLLER,
                latency::HOP_COMMAND_TO_SUPERVISOR,
                latency::HOP_ACTUATOR_TO_PLANT,
                latency::END_TO_END,
                latency::COMPUTE_SUPERVISOR,
                latency::GATE_DECISION_AFTER_TICK,
            ]
            .map(RollingLatency::index),
            live_lateness: RollingLatency::index(latency::PLANT_TICK_LATENESS),
        })
    }
}

/// The header of the stack's timing columns, after the record's own (see [`crate::report::telemetry_header`]).
pub const TIMING_HEADER: &str = ",gate_source,tick_lateness_us,observer_recv_us,estimate_sent_us,controller_recv_us,\
    command_sent_us,supervisor_recv_us,actuator_sent_us,plant_recv_us,observer_compute_us,controller_compute_us,\
    command_flags,estimate_flags,miss_cause,miss_site";

/// The run folder's list of missed cycles.
pub const MISSES_FILE_NAME: &str = "misses.csv";

/// Writes the timing columns of one cycle, each with a leading comma.
fn write_timing_columns(out: &mut Vec<u8>, t: &CycleTiming, miss: Option<&Miss>) -> std::io::Result<()> {
    // Stamps relative to the cycle's tick, in microseconds; empty when unknown.
    let rel = |out: &mut Vec<u8>, ns: u64| -> std::io::Result<()> {
        if ns == 0 {
            out.push(b',');
            Ok(())
        } else {
            write!(out, ",{:.1}", (ns as f64 - t.tick_ns as f64) / 1e3)
        }
    };
    write!(out, ",{},{:.1}", t.gate_source.map_or("", |s| s.name()), t.lateness_ns as f64 / 1e3)?;
    for ns in [
        t.observer_state_recv_ns,
        t.estimate_sent_ns,
        t.controller_state_recv_ns,
        t.command_sent_ns,
        t.supervisor_command_recv_ns,
        t.actuator_sent_ns,
        t.plant_command_recv_ns,
    ] {
        rel(out, ns)?;
    }
    write!(
        out,
        ",{:.2},{:.2},{},{},{},{}",
        t.observer_compute_ns as f64 / 1e3,
        t.controller_compute_ns as f64 / 1e3,
        t.command_flags,
        t.estimate_flags,
        miss.map_or("", |m| m.cause.as_str()),
        miss.and_then(|m| m.site).map_or("", |s| s.as_str()),
    )
}

struct Recorder<const N: usize> {
    setup: RecorderSetup,
    hlog: std::fs::File,
    hlog_path: PathBuf,
    latency: LatencySet,
    hists: Hists,
    rolling: RollingLatency,
    telemetry: RotatingText,
    misses_file: std::io::BufWriter<std::fs::File>,
    misses_path: PathBuf,
    decisions: DecisionLog,
    row: Vec<u8>,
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
    /// With a watch: the cycles taken whose decisions are not final yet, and the final decisions to hand over.
    awaiting: VecDeque<(CycleRecord, Option<CommandSource>)>,
    finalized: Vec<(u64, Decisions)>,
    /// With a watch: the episodes already handed over.
    episodes_told: Vec<bool>,
    mcap: Option<McapSink>,
    mcap_names: PartNames,
    joint_names: Vec<String>,
    /// CLOCK_REALTIME - CLOCK_MONOTONIC at the start (ns): a tick on the wall clock, for MCAP's log times.
    wall_offset_ns: i128,
    /// The wall clock at the start (ns since the Unix epoch), for cycles without a tick.
    wall_start_ns: u64,
    warnings: Vec<String>,
}

impl<const N: usize> Recorder<N> {
    fn new(
        setup: RecorderSetup,
        figures: FiguresAccumulator<N>,
        joint_names: Vec<String>,
    ) -> Result<Self, RecorderError> {
        let hlog_path = setup.out_dir.join(latency::HLOG_FILE_NAME);
        let hlog = std::fs::File::create(&hlog_path)
            .map_err(|source| RecorderError::CreateLog { path: hlog_path.clone(), source })?;
        let latency = LatencySet::new(latency::STACK_HISTOGRAMS, monotonic_ns(), SystemTime::now())?;
        let hists = Hists::new(&latency)?;
        let header = format!("{}{TIMING_HEADER}", crate::report::telemetry_header(setup.n_joints));
        let telemetry = RotatingText::create(&setup.out_dir, TELEMETRY_STEM, "csv", setup.rotation, header)?;
        let misses_path = setup.out_dir.join(MISSES_FILE_NAME);
        let mut misses_file = std::fs::File::create(&misses_path)
            .map(std::io::BufWriter::new)
            .map_err(|source| RecorderError::CreateLog { path: misses_path.clone(), source })?;
        writeln!(misses_file, "seq,t,cause,site,evidence_us,tick_lateness_us")
            .map_err(|source| RecorderError::WriteLog { path: misses_path.clone(), source })?;
        let mut decisions = DecisionLog::create(&setup.out_dir)
            .map_err(|source| RecorderError::CreateLog { path: setup.out_dir.join(DECISIONS_FILE_NAME), source })?;
        if setup.watch.is_some() {
            decisions.keep_final();
        }
        let cycles_per_second = (1.0 / setup.dt).round().max(1.0) as u64;
        let mcap_names = PartNames {
            dir: setup.out_dir.clone(),
            stem: TELEMETRY_STEM,
            ext: "mcap",
            numbered: setup.rotation.is_some(),
        };
        let mut warnings = Vec::new();
        let mcap = match McapSink::create(&mcap_names.path(0), &joint_names) {
            Ok(sink) => Some(sink),
            Err(e) => {
                warnings.push(format!("telemetry.mcap not written: {e}"));
                None
            }
        };
        let wall_start_ns = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        let wall_offset_ns = i128::from(wall_start_ns) - i128::from(monotonic_ns());
        Ok(Self {
            mcap,
            mcap_names,
            joint_names,
            wall_offset_ns,
            wall_start_ns,
            warnings,
            episodes: EpisodeTracker::new(&setup.injections),
            plot: DecimatedRecords::new(setup.plot_capacity),
            hlog,
            hlog_path,
            latency,
            hists,
            rolling: RollingLatency::new(),
            telemetry,
            misses_file,
            misses_path,
            decisions,
            row: Vec::with_capacity(4096),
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
            finalized: Vec::new(),
            episodes_told: vec![false; setup.injections.len()],
            setup,
        })
    }

    /// A cycle's log time in the MCAP file: its tick on the wall clock.
    fn log_time_ns(&self, tick_ns: u64, time_s: f64) -> u64 {
        if tick_ns == 0 {
            self.wall_start_ns + (time_s * 1e9) as u64
        } else {
            u64::try_from(i128::from(tick_ns) + self.wall_offset_ns).unwrap_or(0)
        }
    }

    /// Stops writing the MCAP file after its first error (the CSV goes on).
    fn mcap_failed(&mut self, error: crate::stream::mcap::McapError) {
        self.warnings.push(format!("telemetry.mcap stopped after {} cycles: {error}", self.records));
        self.mcap = None;
    }

    /// An event on the MCAP file's /events.
    fn event(&mut self, tick_ns: u64, event: RunEvent) {
        let time_s = self.newest.map_or(0.0, |r| r.time);
        let log_time = self.log_time_ns(tick_ns, time_s);
        if let Some(mcap) = self.mcap.as_mut() {
            if let Err(e) = mcap.event(log_time, &event) {
                self.mcap_failed(e);
            }
        }
    }

    /// Takes one cycle; `next` is the one after it, if already here.
    fn take(&mut self, done: Pending, next: Option<&Pending>) -> Result<(), RecorderError> {
        let Pending { record, timing, decisions } = done;
        let dropped = self.setup.shared.arrivals_dropped.load(Ordering::Acquire);
        self.decisions
            .take(record.seq, decisions, dropped)
            .map_err(|source| RecorderError::WriteLog { path: self.decisions.path().to_path_buf(), source })?;
        if self.setup.watch.is_some() {
            self.awaiting.push_back((record, timing.gate_source));
            self.watch_cycles();
        }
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
                let _ = self.latency.drain_log(&mut self.hlog);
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

        let started: Vec<RunEvent> = self
            .episodes
            .push(cycle_idx, &record, &timing, &self.setup.shared)
            .map(|i| RunEvent::Fault {
                seq: record.seq,
                kind: i.action.name().into(),
                target: i.target.as_str().into(),
            })
            .collect();
        for event in started {
            self.event(tick_ns, event);
        }
        if let Some(watch) = &self.setup.watch {
            for &idx in self.episodes.ended() {
                self.episodes_told[idx] = true;
                let episode = self.episodes.measure(idx, self.records as usize, &self.setup.shared, self.setup.dt);
                watch.episode_ended(idx, &episode, record.seq);
            }
        }
        let in_fault = self.episodes.in_fault(cycle_idx);
        let next_timing = next.map(|n| &n.timing);
        let miss = misses::classify_one(cycle_idx, &timing, record.source, next_timing, in_fault, &self.setup.windows);
        if let Some(miss) = &miss {
            self.miss_counts.add(miss);
            writeln!(
                self.misses_file,
                "{},{:.3},{},{},{:.1},{:.1}",
                record.seq,
                record.time,
                miss.cause.as_str(),
                miss.site.map_or("", |s| s.as_str()),
                miss.evidence_ns as f64 / 1e3,
                timing.lateness_ns as f64 / 1e3,
            )
            .map_err(|source| RecorderError::WriteLog { path: self.misses_path.clone(), source })?;
            let event = RunEvent::Miss {
                seq: record.seq,
                cause: miss.cause,
                site: miss.site,
                evidence_us: miss.evidence_ns as f64 / 1e3,
            };
            self.event(tick_ns, event);
        }
        self.hold_events(&record, tick_ns);
        self.process_events(record.seq, tick_ns);

        if self.telemetry.due(record.time) {
            let part = self.telemetry.rotate(record.time)?;
            if let Some(old) = self.mcap.take() {
                let next = old.finish().and_then(|()| McapSink::create(&self.mcap_names.path(part), &self.joint_names));
                match next {
                    Ok(sink) => self.mcap = Some(sink),
                    Err(e) => self.mcap_failed(e),
                }
            }
        }
        let log_time = self.log_time_ns(tick_ns, record.time);
        if let Some(mcap) = self.mcap.as_mut() {
            if let Err(e) = mcap.cycle(log_time, &record, &timing) {
                self.mcap_failed(e);
            }
        }
        self.row.clear();
        let written = crate::report::write_record_row(&mut self.row, &record, self.setup.n_joints)
            .and_then(|()| write_timing_columns(&mut self.row, &timing, miss.as_ref()));
        // Writing into a Vec cannot fail; the file's errors come from write_line.
        let _ = written;
        self.telemetry.write_line(&self.row)?;

        self.figures.push(&record);
        self.plot.push(&record);
        self.newest = Some(record);
        if self.records % self.cycles_per_second == 0 {
            self.rolling.close_second();
        }
        if self.records % (self.cycles_per_second / 10).max(1) == 0 {
            self.publish_live(self.records % self.cycles_per_second == 0);
        }
        Ok(())
    }

    /// Counts the cycle's holds and feeds its latencies to the histograms.
    fn count_cycle(&mut self, record: &CycleRecord, t: &CycleTiming) {
        self.counters.count_record(record);
        let h = &self.hists;
        let hops = [
            (h.state_to_observer, t.state_sent_ns, t.observer_state_recv_ns),
            (h.state_to_controller, t.state_sent_ns, t.controller_state_recv_ns),
            (h.estimate_to_controller, t.estimate_sent_ns, t.controller_estimate_recv_ns),
            (h.command_to_supervisor, t.command_sent_ns, t.supervisor_command_recv_ns),
            (h.actuator_to_plant, t.actuator_sent_ns, t.plant_command_recv_ns),
            (h.end_to_end, t.state_sent_ns, t.plant_command_recv_ns),
            (h.compute_supervisor, t.supervisor_command_recv_ns.max(t.supervisor_state_recv_ns), t.actuator_sent_ns),
            (h.decision_after_tick, t.tick_ns, t.actuator_sent_ns),
        ];
        for ((id, from, to), live) in hops.into_iter().zip(h.live_hops) {
            if from != 0 && to != 0 {
                self.latency.record_elapsed(id, from, to);
                if let Some(live) = live {
                    self.rolling.record(live, to.saturating_sub(from));
                }
            }
        }
        self.latency.record(h.lateness, t.lateness_ns);
        if let Some(live) = h.live_lateness {
            self.rolling.record(live, t.lateness_ns);
        }
        if t.observer_compute_ns != 0 {
            self.latency.record(h.compute_observer, t.observer_compute_ns);
        }
        if t.controller_compute_ns != 0 {
            self.latency.record(h.compute_controller, t.controller_compute_ns);
        }
    }

    fn hold_events(&mut self, record: &CycleRecord, tick_ns: u64) {
        if record.source.is_hold() {
            if self.hold_run == 0 {
                self.event(tick_ns, RunEvent::HoldStarted { seq: record.seq, source: record.source.name() });
            }
            self.hold_run += 1;
        } else if self.hold_run > 0 {
            let cycles = std::mem::take(&mut self.hold_run);
            self.event(tick_ns, RunEvent::HoldEnded { seq: record.seq, cycles });
        }
    }

    /// Restarts, a given-up child and ring overflows, as the shared counters tell.
    fn process_events(&mut self, seq: u64, tick_ns: u64) {
        let shared = Arc::clone(&self.setup.shared);
        for (idx, kind) in CHILDREN.iter().enumerate() {
            let count = shared.restarts[idx].load(Ordering::Acquire);
            if count > self.seen_restarts[idx] {
                self.seen_restarts[idx] = count;
                self.event(tick_ns, RunEvent::Restart { seq, process: kind.as_str(), count });
            }
        }
        if !self.seen_gave_up && shared.gave_up.load(Ordering::Acquire) {
            self.seen_gave_up = true;
            let process =
                (0..3).find(|&i| shared.dead[i].load(Ordering::Acquire)).map_or("a child", |i| CHILDREN[i].as_str());
            self.event(tick_ns, RunEvent::GaveUp { seq, process });
        }
        let overflow = shared.telemetry_overflow.load(Ordering::Acquire);
        if overflow > self.seen_overflow {
            let cycles = overflow - self.seen_overflow;
            self.seen_overflow = overflow;
            self.event(tick_ns, RunEvent::Overflow { seq, cycles });
        }
    }

    /// Hands the cycles whose decisions became final to the watch.
    fn watch_cycles(&mut self) {
        let Some(watch) = &self.setup.watch else { return };
        self.decisions.take_final(&mut self.finalized);
        for (seq, decisions) in self.finalized.drain(..) {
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
        let _ = self.telemetry.flush();
        let _ = self.misses_file.flush();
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

    /// Puts the figures so far on the live board (`with_verdict`: the budget evaluated too, once a second).
    fn publish_live(&mut self, with_verdict: bool) {
        let Some(newest) = self.newest else { return };
        let so_far = self.figures.so_far();
        let counters = self.counters_so_far();
        let verdict = with_verdict.then(|| {
            let verdict = self.setup.budget.evaluate(
                &self.latency,
                &super::report::budget_counters(&counters),
                &super::report::control_values(
                    self.records,
                    counters.hold_latched,
                    so_far.ppf_violations,
                    so_far.max_error.amax(),
                ),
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
        let records = self.records;
        let m = self.miss_counts;
        let c = counters;
        let windows = self.rolling.windows();
        self.setup.board.update(|status| {
            status.state = "running".into();
            status.elapsed_s = newest.time;
            status.seq = newest.seq;
            status.cycles_recorded = records;
            // A cycle the ring could not take is a gap in the seqs, counted in lost_cycles already.
            status.lost_cycles = c.lost_cycles;
            status.telemetry_overflow = c.telemetry_overflow;
            status.degraded_cycles = c.degraded_cycles;
            status.band_violations = so_far.ppf_violations;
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
            status.joints = joints;
            if let Some(verdict) = verdict {
                status.verdict = verdict;
            }
        });
    }

    fn finish(mut self) -> Result<Recorded, RecorderError> {
        if self.hold_run > 0 {
            let seq = self.last_seq.unwrap_or(0) + 1;
            let cycles = self.hold_run;
            self.event(0, RunEvent::HoldEnded { seq, cycles });
        }
        self.publish_live(true);
        self.telemetry.flush()?;
        self.misses_file
            .flush()
            .map_err(|source| RecorderError::WriteLog { path: self.misses_path.clone(), source })?;
        let _ = self.latency.tick_interval(monotonic_ns());
        let hlog_path = self.hlog_path.clone();
        self.latency.drain_log(&mut self.hlog).map_err(|source| RecorderError::WriteLog { path: hlog_path, source })?;
        let faults = self.episodes.finish(self.records as usize, &self.setup.shared, self.setup.dt);
        if self.decisions.lost > 0 {
            self.warnings.push(format!(
                "{DECISIONS_FILE_NAME} is incomplete: {} samples came too late or too many at once to be placed; a \
                 replay stops at the first cycle marked lost",
                self.decisions.lost
            ));
        }
        let decisions_path = self.decisions.path().to_path_buf();
        self.decisions.finish().map_err(|source| RecorderError::WriteLog { path: decisions_path, source })?;
        self.watch_cycles();
        if let Some(watch) = &self.setup.watch {
            for (record, gate_source) in self.awaiting.drain(..) {
                watch.cycle(&record, gate_source, &Decisions::NOMINAL);
            }
            let last_seq = self.last_seq.unwrap_or(0);
            for (idx, episode) in faults.iter().enumerate().filter(|(idx, _)| !self.episodes_told[*idx]) {
                watch.episode_ended(idx, episode, last_seq);
            }
        }
        if let Some(mcap) = self.mcap.take() {
            if let Err(e) = mcap.finish() {
                self.warnings.push(format!("telemetry.mcap not closed: {e}"));
            }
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
        let mut record = super::super::record::test_record(0, CommandSource::Controller);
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
