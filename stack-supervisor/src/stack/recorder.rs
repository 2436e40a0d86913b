//! The recorder thread: takes completed cycles off the gate loop's ring, keeps the record, counts the holds and
//! feeds the latency histograms and their interval log.

use std::path::PathBuf;
use std::time::{Duration, SystemTime};

use rtrb::Consumer;

use control_core::metrics::CycleRecord;
use control_core::safety::CommandSource;
use stack_rt::{monotonic_ns, NS_PER_S};

use super::record::{CycleTiming, Pending, StackCounters};
use crate::latency::{self, HistId, LatencySet, LatencySetCreateError};

/// Completed cycles the ring between the gate loop and the recorder holds (several seconds at 1 kHz).
pub(super) const RECORDER_RING: usize = 8192;

/// Why the recorder could not keep the record or write the interval log.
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
}

/// What the recorder thread built.
pub(super) struct Recorded {
    pub(super) records: Vec<CycleRecord>,
    pub(super) timings: Vec<CycleTiming>,
    pub(super) latency: LatencySet,
    pub(super) counters: StackCounters,
}

/// The recorder thread: takes completed cycles off the ring, keeps the record, feeds the histograms and writes
/// the interval log once a second of plant time. Runs at normal priority.
pub(super) fn record_cycles(
    mut from_gate: Consumer<Pending>,
    capacity: usize,
    hlog_path: &std::path::Path,
    helper_core: Option<usize>,
) -> Result<Recorded, RecorderError> {
    // Move to the helper core first, while still at the gate thread's SCHED_FIFO priority: demoted to normal
    // priority on the gate's core, this thread would not run again while the real-time chain keeps that core
    // busy (lockstep does, for the whole run), and the ring would overflow.
    if let Some(core) = helper_core {
        let _ = stack_rt::pin_current_thread(core);
    }
    let _ = stack_rt::set_normal_scheduling();
    let mut hlog = std::fs::File::create(hlog_path)
        .map_err(|source| RecorderError::CreateLog { path: hlog_path.to_path_buf(), source })?;
    let mut latency = LatencySet::new(latency::STACK_HISTOGRAMS, monotonic_ns(), SystemTime::now())?;
    let hists = Hists::new(&latency)?;
    let mut records = Vec::with_capacity(capacity);
    let mut timings = Vec::with_capacity(capacity);
    let mut counters = StackCounters::default();
    let mut interval_start_ns = 0u64;
    loop {
        match from_gate.pop() {
            Ok(mut done) => {
                let tick_ns = done.timing.tick_ns;
                if interval_start_ns == 0 {
                    interval_start_ns = tick_ns;
                }
                if tick_ns.saturating_sub(interval_start_ns) >= NS_PER_S {
                    interval_start_ns = tick_ns;
                    if latency.tick_interval(tick_ns).is_ok() {
                        let _ = latency.drain_log(&mut hlog);
                    }
                }
                finish_cycle(&mut done, &mut counters, &mut latency, &hists);
                records.push(done.record);
                timings.push(done.timing);
            }
            Err(_) if from_gate.is_abandoned() => break,
            Err(_) => std::thread::sleep(Duration::from_millis(1)),
        }
    }
    let _ = latency.tick_interval(monotonic_ns());
    latency.drain_log(&mut hlog).map_err(|source| RecorderError::WriteLog { path: hlog_path.to_path_buf(), source })?;
    Ok(Recorded { records, timings, latency, counters })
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
        })
    }
}

/// Counts the cycle's holds and feeds its latencies to the histograms (misses are classified after the run).
fn finish_cycle(done: &mut Pending, counters: &mut StackCounters, latency: &mut LatencySet, h: &Hists) {
    let t = &done.timing;
    let source = done.record.source;
    if source.is_hold() {
        counters.hold_cycles += 1;
    }
    match source {
        CommandSource::HoldDeadline => counters.hold_deadline += 1,
        CommandSource::HoldInvalid => counters.hold_invalid += 1,
        CommandSource::HoldLatched => counters.hold_latched += 1,
        CommandSource::PlantWatchdog | CommandSource::HoldStartup => counters.hold_plant_watchdog += 1,
        CommandSource::RepeatLast => counters.repeat_last += 1,
        CommandSource::Controller => {}
    }
    let mut hop = |id: HistId, from: u64, to: u64| {
        if from != 0 && to != 0 {
            latency.record_elapsed(id, from, to);
        }
    };
    hop(h.state_to_observer, t.state_sent_ns, t.observer_state_recv_ns);
    hop(h.state_to_controller, t.state_sent_ns, t.controller_state_recv_ns);
    hop(h.estimate_to_controller, t.estimate_sent_ns, t.controller_estimate_recv_ns);
    hop(h.command_to_supervisor, t.command_sent_ns, t.supervisor_command_recv_ns);
    hop(h.actuator_to_plant, t.actuator_sent_ns, t.plant_command_recv_ns);
    hop(h.end_to_end, t.state_sent_ns, t.plant_command_recv_ns);
    hop(h.compute_supervisor, t.supervisor_command_recv_ns.max(t.supervisor_state_recv_ns), t.actuator_sent_ns);
    hop(h.decision_after_tick, t.tick_ns, t.actuator_sent_ns);
    latency.record(h.lateness, t.lateness_ns);
    if t.observer_compute_ns != 0 {
        latency.record(h.compute_observer, t.observer_compute_ns);
    }
    if t.controller_compute_ns != 0 {
        latency.record(h.compute_controller, t.controller_compute_ns);
    }
}
