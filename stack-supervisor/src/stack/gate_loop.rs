//! The per-cycle gate loop: wait for x_k, gate u_k against its deadline and limits, publish the actuator
//! command, then (off the critical part of the cycle) complete cycle k-1's record for the recorder.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use rtrb::RingBuffer;

use control_core::arm::ArmModel;
use control_core::cycle::{self, ObserveStage};
use control_core::kinematics::IkSolveError;
use control_core::metrics::{
    pad_reference, pad_state, CycleRecord, FLAG_CONTROLLER_ERROR, FLAG_DEGRADED, FLAG_REARMED,
};
use control_core::replay::{decided, Decisions, Restartable, Resume};
use control_core::safety::{Candidate, CommandSource, Gate, GateDecision};
use control_core::state::{JointReference, JointState};
use control_core::trajectory::Reference;
use control_core::{pad, with_joints, Joints};
use control_scenario::laws;
use iceoryx2::port::ReceiveError;
use ipc_types::{
    command_flags, estimate_flags, joint_array, joints_of, state_flags, ActuatorCommand, ControlCommand, Estimate,
    FaultCommand, FaultKind, Header, PlantState, ProcessKind,
};
use nalgebra::SVector;
use stack_rt::child::Mode;
use stack_rt::{monotonic_ns, Inlet, PublishError, Received, WaiterError, Woken, NS_PER_MS, NS_PER_US};

use super::children::EXTERNAL_END_GRACE_NS;
use super::inject::FaultAction;
use super::misses::CycleWindows;
use super::ports::{tend_restarts, CheckpointStore, Ports};
use super::recorder::{
    record_cycles, RateSlip, RecorderError, RecorderSetup, ARRIVAL_RING, PLOT_CAPACITY, RECORDER_RING,
};
use super::run::{ExternalRole, LeftDead, Pending, RateNotHeld, StackRun};
use super::shared::{LeftDeadWhy, Shared, CHILDREN, CONTROLLER_IDX, PLANT_IDX};
use super::StackOptions;
use crate::setup::StackSection;
use stack_telemetry::live::LiveBoard;
use stack_telemetry::record::{Arrival, CycleTiming, StackCounters};

/// Completes cycle k-1's record with what the plant reports in x_k it applied over k-1, and, if u_(k-1) missed the
/// deadline but has come since (`late`), with that command's stamps: they tell where the time went.
fn complete_cycle(
    mut done: Pending,
    sample: &PlantState,
    late: Option<(ControlCommand, u64)>,
    counters: &mut StackCounters,
) -> Pending {
    if done.timing.command_sent_ns == 0 {
        if let Some((c, _)) = late.filter(|(c, _)| c.header.seq == done.record.seq) {
            done.timing.controller_state_recv_ns = c.state_recv_ns;
            done.timing.controller_estimate_recv_ns = c.estimate_recv_ns;
            done.timing.command_sent_ns = c.header.sent_ns;
            done.timing.controller_compute_ns = c.compute_ns;
        }
    }
    if done.record.seq + 1 == sample.header.seq {
        // The wire's joint arrays are padded as the record's are.
        let applied = Joints::from(sample.applied_torque);
        done.record.torque = applied;
        done.record.uncertainty = Joints::from(sample.true_uncertainty);
        // A code this build does not know is the plant's own doing: counted as its hold.
        done.record.source = CommandSource::try_from(sample.applied_source).unwrap_or(CommandSource::PlantWatchdog);
        if !applied.iter().all(|v| v.is_finite()) {
            counters.non_finite_applied += 1;
        }
        if sample.command_seq == done.record.seq && sample.command_recv_ns != 0 {
            done.timing.plant_command_recv_ns = sample.command_recv_ns;
        }
        if sample.flags & state_flags::COMMAND_IN_TIME != 0 {
            done.decisions.bits |= decided::PLANT_COMMAND_IN_TIME;
        }
    }
    done
}

/// What the gate loop learns from the samples that reach it, for the replay's decisions: every estimate and
/// command (each one a step of its process), the nan faults that took effect, and where restarted children
/// resumed.
struct DecisionTracker {
    arrivals: rtrb::Producer<Arrival>,
    /// Where a fact that did not fit the ring is counted (the recorder then marks its file incomplete).
    shared: Arc<Shared>,
    /// `(target, seq)` of the run's `nan` injections.
    nan_faults: Vec<(ProcessKind, u64)>,
    /// Where a restarted observer or controller resumed (from its ready announcement), and the seq of its first
    /// output flagged restored: the restore is recorded at that step once both are known.
    resumed: [Option<Resume>; 3],
    first_restored: [Option<u64>; 3],
}

impl DecisionTracker {
    fn new(injections: &[super::Injection], arrivals: rtrb::Producer<Arrival>, shared: Arc<Shared>) -> Self {
        let nan_faults =
            injections.iter().filter(|i| i.action == FaultAction::Nan).map(|i| (i.target, i.at_seq)).collect();
        Self { arrivals, shared, nan_faults, resumed: [None; 3], first_restored: [None; 3] }
    }

    fn push(&mut self, arrival: Arrival) {
        if self.arrivals.push(arrival).is_err() {
            self.shared.arrivals_dropped.fetch_add(1, Ordering::AcqRel);
        }
    }

    /// An injected nan fault of `target` at `seq` that shows in the sample's first value.
    fn nan_fault(&self, target: ProcessKind, seq: u64, first_value: f64) -> bool {
        !first_value.is_finite() && self.nan_faults.contains(&(target, seq))
    }

    fn estimate(&mut self, estimate: &Estimate) {
        let seq = estimate.header.seq;
        let mut bits = decided::OBSERVER_STEPPED;
        if self.nan_fault(ProcessKind::Observer, seq, estimate.delta_hat[0]) {
            bits |= decided::NAN_OBSERVER;
        }
        self.push(Arrival { seq, bits, restore: None });
        if estimate.flags & estimate_flags::RESTORED != 0 {
            self.restored_output(Restartable::Observer, seq);
        }
    }

    fn command(&mut self, command: &ControlCommand) {
        let seq = command.header.seq;
        let mut bits = decided::CONTROLLER_STEPPED;
        if command.flags & command_flags::DEGRADED == 0 {
            // u_k on Delta_hat_k proves that the observer computed Delta_hat_k, even when that estimate never
            // reached the supervisor (one can be missed as the run starts): the replay must compute it too.
            bits |= decided::CONTROLLER_FRESH | decided::OBSERVER_STEPPED;
        }
        if self.nan_fault(ProcessKind::Controller, seq, command.torque[0]) {
            bits |= decided::NAN_CONTROLLER;
        }
        self.push(Arrival { seq, bits, restore: None });
        if command.flags & command_flags::RESTORED != 0 {
            self.restored_output(Restartable::Controller, seq);
        }
    }

    fn restored_output(&mut self, process: Restartable, seq: u64) {
        let slot = &mut self.first_restored[process as usize];
        if slot.is_none() {
            *slot = Some(seq);
        }
        self.pair(process);
    }

    /// Takes the resume points the checkpoint store has read from ready announcements. The plant resumes in the
    /// cycle of its checkpoint; the others at their first restored output.
    fn take_resumed(&mut self, store: &mut CheckpointStore) {
        for process in Restartable::ALL {
            let idx = process as usize;
            let Some(resumed) = store.resumed[idx].take() else { continue };
            let resume = Resume { seq: resumed.seq, digest: resumed.digest };
            if process == Restartable::Plant {
                self.push(Arrival { seq: resume.seq, bits: 0, restore: Some((idx as u8, resume)) });
            } else {
                self.resumed[idx] = Some(resume);
                self.pair(process);
            }
        }
    }

    fn pair(&mut self, process: Restartable) {
        let idx = process as usize;
        if let (Some(resume), Some(seq)) = (self.resumed[idx], self.first_restored[idx]) {
            self.push(Arrival { seq, bits: 0, restore: Some((idx as u8, resume)) });
            self.resumed[idx] = None;
            self.first_restored[idx] = None;
        }
    }
}

/// Moves every queued command into `ring` (by seq) unless it is for a cycle before `current_seq`: those are
/// late, counted, and the newest of them is returned (its stamps complete its cycle's record).
fn drain_commands(
    inlet: &mut Inlet<ControlCommand>,
    ring: &mut [Option<(ControlCommand, u64)>; SEQ_SLOTS],
    current_seq: u64,
    counters: &mut StackCounters,
    tracker: &mut DecisionTracker,
) -> Result<Option<(ControlCommand, u64)>, GateLoopError> {
    let mut late = None;
    while let Some(r) = inlet.receive().map_err(GateLoopError::receive("command topic"))? {
        tracker.command(&r.value);
        if r.value.header.seq >= current_seq {
            ring[slot(r.value.header.seq)] = Some((r.value, r.recv_ns));
        } else {
            counters.late_commands += 1;
            late = Some((r.value, r.recv_ns));
        }
    }
    Ok(late)
}

/// How often the waits without a deadline of their own wake to look at the children and the stop request.
const GUARD_PERIOD_NS: u64 = 5 * NS_PER_MS;

/// The guard deadline for a wait at `now_ns`: moved only when less than 1 ms away, because moving the timer costs
/// a timer programming (on this VM an exit to the hypervisor), which every cycle would otherwise pay.
fn guard_deadline(guard_ns: &mut u64, now_ns: u64) -> u64 {
    if *guard_ns < now_ns + NS_PER_MS {
        *guard_ns = now_ns + GUARD_PERIOD_NS;
    }
    *guard_ns
}

/// Hands a finished cycle to the recorder thread. Realtime never waits for it: a full ring drops the cycle
/// (counted as `telemetry_overflow`). Lockstep has no deadline and must record every cycle: it waits for room,
/// as a chain that outruns the recorder (over 30,000 cycles/s) would otherwise fill the ring.
fn hand_to_recorder(ring: &mut rtrb::Producer<Pending>, done: Pending, realtime: bool) -> bool {
    let mut item = done;
    loop {
        match ring.push(item) {
            Ok(()) => return true,
            Err(rtrb::PushError::Full(back)) if !realtime && !ring.is_abandoned() => {
                item = back;
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(_) => return false,
        }
    }
}

fn nan() -> Joints {
    Joints::repeat(f64::NAN)
}

/// A joint array of a sample as the arm's vector: NaN on every joint if the sample is of another arm.
fn joints_or_nan<const N: usize>(values: &[f64; ipc_types::MAX_JOINTS], n_joints: u32) -> SVector<f64, N> {
    joints_of::<N>(values, n_joints).map_or(SVector::repeat(f64::NAN), SVector::from)
}

/// Slots of the gate loop's rings of estimates and commands by seq (a sample is at `seq % SEQ_SLOTS`): a few
/// cycles ahead of the gate or behind it.
const SEQ_SLOTS: usize = 8;

/// The ring slot of cycle `seq`.
fn slot(seq: u64) -> usize {
    (seq % SEQ_SLOTS as u64) as usize
}

/// Why the gate loop stopped before the run's end.
#[derive(Debug, thiserror::Error)]
pub enum GateLoopError {
    #[error("initial state: {0}")]
    InitialState(#[source] control_core::trajectory::ReferenceError),
    #[error("reference at {time} s: {source}")]
    Reference {
        time: f64,
        #[source]
        source: IkSolveError,
    },
    #[error("starting the recorder thread: {0}")]
    RecorderThread(#[source] std::io::Error),
    #[error("the recorder thread panicked")]
    RecorderPanicked,
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    #[error("{topic}: {source}")]
    Receive {
        topic: &'static str,
        #[source]
        source: ReceiveError,
    },
    #[error("warm-up actuator: {0}")]
    WarmupActuator(#[source] PublishError),
    #[error("publishing actuator {seq}: {source}")]
    Actuator {
        seq: u64,
        #[source]
        source: PublishError,
    },
    #[error("wait: {0}")]
    Wait(#[from] WaiterError),
    #[error("a child died in lockstep mode (no restarts there); see the logs folder")]
    DiedInLockstep,
    #[error("no plant state for {ms} ms")]
    NoPlantState { ms: u64 },
}

impl GateLoopError {
    fn receive(topic: &'static str) -> impl Fn(ReceiveError) -> Self {
        move |source| Self::Receive { topic, source }
    }
}

/// What the gate loop needs built before the chain starts: the reference (a [`Reference`] of the arm's N, which
/// for an arm from a URDF is an inverse-kinematics table that takes a while to build).
pub(super) struct Prepared(Box<dyn std::any::Any + Send>);

impl Prepared {
    pub(super) fn new(options: &StackOptions) -> Result<Self, GateLoopError> {
        let scenario = &options.scenario;
        with_joints!(scenario.n_joints, N => {
            let reference = control_scenario::commands::trajectory::<N>(scenario).map_err(GateLoopError::InitialState)?;
            Ok(Self(Box::new(reference)))
        })
    }
}

/// The per-cycle loop ([`GateLoop`]'s phases, cycle after cycle). Every allocation happens before it.
///
/// `board` is the run's live status, for the recorder to fill in; the loop itself never takes its lock.
#[allow(clippy::too_many_arguments)]
pub(super) fn gate_loop(
    prepared: Prepared,
    options: &StackOptions,
    ports: &mut Ports,
    store: &mut CheckpointStore,
    shared: &Arc<Shared>,
    run_id: u64,
    helper_core: Option<usize>,
    board: &Arc<LiveBoard>,
) -> Result<StackRun, GateLoopError> {
    with_joints!(options.scenario.n_joints, N => {
        let trajectory = *prepared.0.downcast::<Reference<N>>().expect("prepared for the scenario's joint count");
        gate_loop_joints::<N>(trajectory, options, ports, store, shared, run_id, helper_core, board)
    })
}

#[allow(clippy::too_many_arguments)]
fn gate_loop_joints<const N: usize>(
    trajectory: Reference<N>,
    options: &StackOptions,
    ports: &mut Ports,
    store: &mut CheckpointStore,
    shared: &Arc<Shared>,
    run_id: u64,
    helper_core: Option<usize>,
    board: &Arc<LiveBoard>,
) -> Result<StackRun, GateLoopError> {
    let initial = laws::initial_state_on(&options.scenario, &trajectory)
        .map_err(|source| GateLoopError::InitialState(source.into()))?;
    let (to_recorder, recorder) = start_recorder::<N>(options, shared, helper_core, board)?;
    let mut gate = GateLoop::new(trajectory, initial, options, ports, store, shared, run_id, to_recorder);
    while !gate.finished {
        let Some(received) = gate.wait_for_state()? else { break };
        let Some(cycle) = gate.read(received)? else { continue };
        let (command, late) = gate.await_command(&cycle)?;
        gate.send_faults(&cycle);
        let decision = gate.update(&cycle, command.as_ref());
        let actuator_sent_ns = gate.write(&cycle, &decision)?;
        gate.complete_previous(&cycle.sample, late);
        gate.supervise_children();
        gate.record(cycle, command, decision, actuator_sent_ns)?;
    }
    gate.finish(recorder)
}

/// The recorder thread, started on its ring of completed cycles (and of decision facts).
type RecorderThread = std::thread::JoinHandle<Result<super::recorder::Recorded, RecorderError>>;

/// Starts the recorder thread; returns the gate loop's end of its rings.
fn start_recorder<const N: usize>(
    options: &StackOptions,
    shared: &Arc<Shared>,
    helper_core: Option<usize>,
    board: &Arc<LiveBoard>,
) -> Result<((rtrb::Producer<Pending>, rtrb::Producer<Arrival>), RecorderThread), GateLoopError> {
    let scenario = &options.scenario;
    // Completed cycles go to the recorder thread through a wait-free ring: no allocation, no I/O and no
    // histogram work on this thread.
    let (to_recorder, from_gate) = RingBuffer::<Pending>::new(RECORDER_RING);
    let (arrivals_to_recorder, arrivals_from_gate) = RingBuffer::<Arrival>::new(ARRIVAL_RING);
    let setup = RecorderSetup {
        out_dir: options.out_dir.clone(),
        helper_core,
        n_joints: N,
        joint_names: scenario.joint_names(),
        dt: scenario.dt,
        rotation: options.rotation,
        injections: options.injections.clone(),
        recorder_stalls: options.recorder_stalls.clone(),
        windows: CycleWindows::of(scenario, options.mode == Mode::Realtime),
        budget: options.budget.clone(),
        board: Arc::clone(board),
        shared: Arc::clone(shared),
        plot_capacity: usize::try_from(scenario.cycles).unwrap_or(usize::MAX).min(PLOT_CAPACITY),
        rate_slip: RateSlip::of(&scenario.stack()),
        watch: options.watch.clone(),
    };
    let figures = control_scenario::metrics::scenario_accumulator::<N>(scenario);
    let recorder = std::thread::Builder::new()
        .name("recorder".into())
        .spawn(move || record_cycles::<N>(from_gate, arrivals_from_gate, setup, figures))
        .map_err(GateLoopError::RecorderThread)?;
    Ok(((to_recorder, arrivals_to_recorder), recorder))
}

/// What the gate loop has of cycle k once x_k is in: the state, its cycle's time, tick and reference.
struct CycleIn<const N: usize> {
    received_ns: u64,
    sample: PlantState,
    seq: u64,
    states_missed: u64,
    state: JointState<N>,
    time: f64,
    tick_ns: u64,
    reference: JointReference<N>,
}

/// The gate's decision on cycle k and what it knew when it made it.
struct Gated<const N: usize> {
    decision: GateDecision<N>,
    controller_dead: bool,
}

/// The gate loop's state across cycles. Each cycle runs its phases in order: wait for x_k
/// ([`GateLoop::wait_for_state`]), read it ([`GateLoop::read`]), wait for u_k ([`GateLoop::await_command`]), send
/// the in-band faults due ([`GateLoop::send_faults`]), gate u_k ([`GateLoop::update`]), publish the actuator
/// command ([`GateLoop::write`]), then, off the critical part of the cycle, complete cycle k-1's record
/// ([`GateLoop::complete_previous`]), supervise the children's restarts ([`GateLoop::supervise_children`]) and
/// set up cycle k's record ([`GateLoop::record`]). Every allocation happens before the first cycle.
struct GateLoop<'a, const N: usize> {
    options: &'a StackOptions,
    ports: &'a mut Ports,
    store: &'a mut CheckpointStore,
    shared: &'a Arc<Shared>,
    run_id: u64,
    realtime: bool,
    gate_budget_ns: u64,
    trajectory: Reference<N>,
    initial: JointState<N>,
    gate: Gate<ArmModel<N>, N>,
    torque_limit: SVector<f64, N>,
    shadow: ObserveStage<N>,
    to_recorder: rtrb::Producer<Pending>,
    tracker: DecisionTracker,
    counters: StackCounters,
    /// Cycle k-1's record, completed when x_k reports what the plant applied.
    pending: Option<Pending>,
    /// The in-band faults by their cycle; `next_fault` is the first not yet sent, and the seq it is sent with
    /// (the children take fault commands in increasing seqs, so the seqs follow the order of sending).
    in_band: Vec<(FaultKind, &'a super::Injection)>,
    next_fault: usize,
    estimates: [Option<(Estimate, u64)>; SEQ_SLOTS],
    /// Commands by seq: one can come before the gate reaches its cycle (the gate runs last, and after a slow
    /// cycle it is one state behind the controller).
    commands: [Option<(ControlCommand, u64)>; SEQ_SLOTS],
    expected_seq: u64,
    last_state_ns: u64,
    silence_limit_ns: u64,
    stopped: bool,
    finished: bool,
    /// When the final state came: an external process that exits on it may be seen gone a little before.
    final_seen_ns: Option<u64>,
    /// The guard deadline of the waits that have no deadline of their own (the next state; u_k in lockstep).
    guard_ns: u64,
    /// The reference of cycle k, computed after cycle k-1's publish (it depends on k alone).
    next_reference: Option<(u64, JointReference<N>)>,
}

impl<'a, const N: usize> GateLoop<'a, N> {
    #[allow(clippy::too_many_arguments)]
    fn new(
        trajectory: Reference<N>,
        initial: JointState<N>,
        options: &'a StackOptions,
        ports: &'a mut Ports,
        store: &'a mut CheckpointStore,
        shared: &'a Arc<Shared>,
        run_id: u64,
        (to_recorder, arrivals): (rtrb::Producer<Pending>, rtrb::Producer<Arrival>),
    ) -> Self {
        let scenario = &options.scenario;
        let realtime = options.mode == Mode::Realtime;
        let mut in_band: Vec<(FaultKind, &super::Injection)> = options
            .injections
            .iter()
            .filter_map(|injection| match injection.action {
                FaultAction::Nan => Some((FaultKind::Nan, injection)),
                FaultAction::Late => Some((FaultKind::Late, injection)),
                FaultAction::Kill | FaultAction::Stall => None,
            })
            .collect();
        in_band.sort_by_key(|(_, injection)| injection.at_seq);
        Self {
            gate: laws::gate::<N>(scenario),
            torque_limit: laws::torque_limit::<N>(scenario),
            shadow: ObserveStage::new(laws::observer(scenario, scenario.observer.other(), &initial)),
            tracker: DecisionTracker::new(&options.injections, arrivals, Arc::clone(shared)),
            gate_budget_ns: scenario.stack().gate_budget_us * NS_PER_US,
            silence_limit_ns: if realtime { 3_000 * NS_PER_MS } else { 30_000 * NS_PER_MS },
            options,
            ports,
            store,
            shared,
            run_id,
            realtime,
            trajectory,
            initial,
            to_recorder,
            counters: StackCounters::default(),
            pending: None,
            in_band,
            next_fault: 0,
            estimates: [None; SEQ_SLOTS],
            commands: [None; SEQ_SLOTS],
            expected_seq: 0,
            last_state_ns: monotonic_ns(),
            stopped: false,
            finished: false,
            final_seen_ns: None,
            guard_ns: 0,
            next_reference: None,
        }
    }

    /// Phase 1: the next plant state (the only unbounded wait; it still wakes every few ms to tend restarts).
    /// None: the run ends here (stopped, or no plant left).
    fn wait_for_state(&mut self) -> Result<Option<Received<PlantState>>, GateLoopError> {
        loop {
            if let Some(r) = self.ports.state.receive().map_err(GateLoopError::receive("state topic"))? {
                return Ok(Some(r));
            }
            // Each cycle does this after its publish; here for as long as no state comes.
            self.supervise_restarts();
            if self.ports.state.take_warmup() {
                self.answer_warmup()?;
            }
            if self.shared.gave_up.load(Ordering::Acquire) {
                if !self.realtime {
                    return Err(GateLoopError::DiedInLockstep);
                }
                if self.shared.left_dead_seq[PLANT_IDX].load(Ordering::Acquire) != 0 {
                    // No plant, no cycle: the run ends here, with the cycles it did not run counted as lost (a run
                    // until stopped ends as stopped), and its report says why.
                    self.stopped = self.options.scenario.until_stopped();
                    return Ok(None);
                }
            }
            let now = monotonic_ns();
            if now.saturating_sub(self.last_state_ns) > self.silence_limit_ns
                && !self.shared.dead[PLANT_IDX].load(Ordering::Acquire)
            {
                return Err(GateLoopError::NoPlantState { ms: self.silence_limit_ns / NS_PER_MS });
            }
            match self.ports.waiter.wait_until(guard_deadline(&mut self.guard_ns, now))? {
                Woken::Stop => {
                    self.stopped = true;
                    return Ok(None);
                }
                Woken::Event(_) | Woken::Deadline => {}
            }
        }
    }

    /// The chain's warm-up (ipc_types::WARMUP_RUN_ID): use the inlets once, answer the plant; a decision on a copy
    /// of the gate brings its code back into the caches before tick 0.
    fn answer_warmup(&mut self) -> Result<(), GateLoopError> {
        let mut warm = self.gate;
        let _ = self.trajectory.joint_reference(0.0);
        let _ = warm.decide(&self.initial, &SVector::zeros(), Candidate::Arrived(SVector::zeros()), false);
        let ports = &mut *self.ports;
        drain_commands(
            &mut ports.command,
            &mut self.commands,
            self.expected_seq,
            &mut self.counters,
            &mut self.tracker,
        )?;
        while let Some(r) = ports.estimate.receive().map_err(GateLoopError::receive("estimate topic"))? {
            self.estimates[slot(r.value.header.seq)] = Some((r.value, r.recv_ns));
        }
        let template = ActuatorCommand {
            header: Header::warmup(),
            n_joints: N as u32,
            reserved: 0,
            torque: [0.0; ipc_types::MAX_JOINTS],
            source: CommandSource::HoldStartup.code(),
        };
        ports.actuator.publish_warmup(&template).map_err(GateLoopError::WarmupActuator)?;
        Ok(())
    }

    /// Phase 2: x_k read: the seq's bookkeeping, and cycle k's time and reference. None at the final state (the
    /// run ends after completing the last record).
    fn read(&mut self, received: Received<PlantState>) -> Result<Option<CycleIn<N>>, GateLoopError> {
        let sample = received.value;
        self.last_state_ns = received.recv_ns;
        let seq = sample.header.seq;
        self.shared.seq.store(seq, Ordering::Release);
        let states_missed = seq.saturating_sub(self.expected_seq);
        self.counters.state_gaps += states_missed;
        self.expected_seq = seq + 1;
        let scenario = &self.options.scenario;
        if sample.flags & state_flags::FINAL != 0 || seq >= scenario.cycles {
            // From here on an external process may end on its own, having seen the final state too.
            self.shared.final_seen.store(true, Ordering::Release);
            self.final_seen_ns.get_or_insert(received.recv_ns);
            if self.pending.is_some() {
                let late = self.drain_commands(seq)?;
                self.complete_previous(&sample, late);
            }
            self.finished = true;
            return Ok(None);
        }
        let dt = scenario.dt;
        let time = laws::cycle_time(seq, dt);
        let reference = match self.next_reference.take() {
            Some((reference_seq, reference)) if reference_seq == seq => reference,
            _ => cycle::reference(&self.trajectory, seq, dt)
                .map_err(|source| GateLoopError::Reference { time, source })?,
        };
        Ok(Some(CycleIn {
            received_ns: received.recv_ns,
            state: JointState::<N>::from_arrays(sample.joint_state()),
            tick_ns: sample.header.cycle_start_ns,
            sample,
            seq,
            states_missed,
            time,
            reference,
        }))
    }

    fn drain_commands(&mut self, seq: u64) -> Result<Option<(ControlCommand, u64)>, GateLoopError> {
        drain_commands(&mut self.ports.command, &mut self.commands, seq, &mut self.counters, &mut self.tracker)
    }

    /// Phase 3: u_k, if it arrives by the deadline (realtime; lockstep waits for it). Also returns a command for
    /// cycle k-1 that came after its deadline: its stamps complete k-1's record.
    #[allow(clippy::type_complexity)]
    fn await_command(
        &mut self,
        cycle: &CycleIn<N>,
    ) -> Result<(Option<(ControlCommand, u64)>, Option<(ControlCommand, u64)>), GateLoopError> {
        let seq = cycle.seq;
        let deadline = if self.realtime { cycle.tick_ns + self.gate_budget_ns } else { u64::MAX };
        let mut late = None;
        loop {
            late = self.drain_commands(seq)?.or(late);
            let command = self.commands[slot(seq)].take().filter(|(c, _)| c.header.seq == seq);
            if command.is_some() {
                return Ok((command, late));
            }
            let woken = if self.realtime {
                self.ports.waiter.wait_until(deadline)
            } else {
                // Lockstep waits for u_k, but still notices a dead child or a stop.
                if self.shared.gave_up.load(Ordering::Acquire) {
                    return Err(GateLoopError::DiedInLockstep);
                }
                self.ports.waiter.wait_until(guard_deadline(&mut self.guard_ns, monotonic_ns()))
            };
            match woken? {
                Woken::Stop => {
                    self.stopped = true;
                    self.finished = true;
                    return Ok((None, late));
                }
                Woken::Deadline if self.realtime => return Ok((None, late)),
                Woken::Deadline | Woken::Event(_) => {}
            }
        }
    }

    /// Phase 4: the in-band faults go out shortly before their cycle, so that a child restarted in the meantime
    /// gets them.
    fn send_faults(&mut self, cycle: &CycleIn<N>) {
        while let Some(&(kind, injection)) =
            self.in_band.get(self.next_fault).filter(|(_, injection)| cycle.seq + FAULT_LEAD_CYCLES >= injection.at_seq)
        {
            let command = FaultCommand {
                header: Header::new(self.run_id, self.next_fault as u64, cycle.tick_ns),
                target: injection.target.code(),
                kind: kind.code(),
                at_seq: injection.at_seq,
                late_us: injection.duration_ns / NS_PER_US,
            };
            let _ = self.ports.fault.publish(&command);
            self.next_fault += 1;
        }
    }

    /// Phase 5: the gate: u_k if it came, is finite and within limits; hold otherwise.
    fn update(&mut self, cycle: &CycleIn<N>, command: Option<&(ControlCommand, u64)>) -> Gated<N> {
        let shared = self.shared;
        let controller_dead = shared.dead[CONTROLLER_IDX].load(Ordering::Acquire)
            || shared.stalled[CONTROLLER_IDX].load(Ordering::Acquire);
        let candidate = match command {
            Some((c, _)) => Candidate::Arrived(joints_or_nan::<N>(&c.torque, c.n_joints)),
            None => Candidate::Missing,
        };
        let position_error = cycle.state.position - cycle.reference.position;
        let decision = self.gate.decide(&cycle.state, &position_error, candidate, controller_dead);
        if decision.rejection.is_some() {
            self.counters.invalid_commands += 1;
        }
        let within = |(tau, limit): (&f64, &f64)| tau.is_finite() && tau.abs() <= *limit;
        if !decision.torque.iter().zip(self.torque_limit.iter()).all(within) {
            self.counters.bad_torque_published += 1;
        }
        Gated { decision, controller_dead }
    }

    /// Phase 6: the actuator command published; returns when it was sent.
    fn write(&mut self, cycle: &CycleIn<N>, gated: &Gated<N>) -> Result<u64, GateLoopError> {
        let seq = cycle.seq;
        let actuator = ActuatorCommand {
            header: Header::new(self.run_id, seq, cycle.tick_ns),
            n_joints: N as u32,
            reserved: 0,
            torque: joint_array(&gated.decision.torque.into()),
            source: gated.decision.source.code(),
        };
        self.ports.actuator.publish(&actuator).map_err(|source| GateLoopError::Actuator { seq, source })
    }

    /// Phase 7 (off the critical part of the cycle): cycle k-1's record completed with what x_k says the plant
    /// applied, and handed to the recorder.
    fn complete_previous(&mut self, sample: &PlantState, late: Option<(ControlCommand, u64)>) {
        if let Some(done) = self.pending.take() {
            let done = complete_cycle(done, sample, late, &mut self.counters);
            if !hand_to_recorder(&mut self.to_recorder, done, self.realtime) {
                self.shared.telemetry_overflow.fetch_add(1, Ordering::AcqRel);
            }
        }
    }

    /// Checkpoints and restarts: hands restarting children their checkpoints and notes where they resumed.
    fn supervise_restarts(&mut self) {
        self.store.drain(self.ports);
        self.tracker.take_resumed(self.store);
        tend_restarts(self.ports, self.store, self.shared);
    }

    /// Phase 8: the children's restarts, and the end of a run whose rate the machine does not hold.
    fn supervise_children(&mut self) {
        self.supervise_restarts();
        if self.shared.rate_not_held_ppm.load(Ordering::Relaxed) != 0 {
            // The recorder found the plant's grid slipping second after second: end the run, which says why.
            self.stopped = true;
            self.finished = true;
        }
    }

    /// Phase 9: cycle k's record as far as the gate knows it (the plant's report completes it at x_(k+1)), and
    /// the next cycle's reference.
    fn record(
        &mut self,
        cycle: CycleIn<N>,
        command: Option<(ControlCommand, u64)>,
        gated: Gated<N>,
        actuator_sent_ns: u64,
    ) -> Result<(), GateLoopError> {
        let (seq, dt) = (cycle.seq, self.options.scenario.dt);
        self.next_reference = cycle::reference(&self.trajectory, seq + 1, dt).ok().map(|r| (seq + 1, r));
        while let Some(r) = self.ports.estimate.receive().map_err(GateLoopError::receive("estimate topic"))? {
            self.tracker.estimate(&r.value);
            self.estimates[slot(r.value.header.seq)] = Some((r.value, r.recv_ns));
        }
        let estimate = self.estimates[slot(seq)].filter(|(e, _)| e.header.seq == seq);
        let sample = &cycle.sample;
        let applied = joints_or_nan::<N>(&sample.applied_torque, sample.n_joints);
        let shadow_estimate = pad(&self.shadow.observe(seq, &cycle.state, &applied, dt).estimate);
        let command_bits = command.as_ref().map_or(0, |(c, _)| c.flags);
        let flags = self.record_flags(command_bits);
        let timing = cycle_timing(&cycle, estimate.as_ref(), command.as_ref(), actuator_sent_ns, gated.decision.source);
        let (band_high, band_low) = command
            .as_ref()
            .map_or((nan(), nan()), |(c, _)| (Joints::from(c.upper_bound), Joints::from(c.lower_bound)));
        let record = CycleRecord {
            seq,
            time: cycle.time,
            state: pad_state(&cycle.state),
            reference: pad_reference(&cycle.reference),
            band_high,
            band_low,
            uncertainty: nan(),
            estimate: estimate.map_or(nan(), |(e, _)| Joints::from(e.delta_hat)),
            shadow_estimate,
            torque: pad(&gated.decision.torque),
            source: gated.decision.source,
            surface: nan(),
            flags,
        };
        let decisions = self.cycle_decisions(&cycle, estimate.is_some(), command.is_some(), gated.controller_dead);
        self.pending = Some(Pending { record, timing, decisions });
        Ok(())
    }

    /// The record's flags from u_k's (a degraded command counted).
    fn record_flags(&mut self, command_bits: u32) -> u32 {
        let mut flags = 0;
        if command_bits & command_flags::ENVELOPE_REARMED != 0 {
            flags |= FLAG_REARMED;
        }
        if command_bits & command_flags::DEGRADED != 0 {
            flags |= FLAG_DEGRADED;
            self.counters.degraded_cycles += 1;
        }
        if command_bits & command_flags::STEP_FAILED != 0 {
            flags |= FLAG_CONTROLLER_ERROR;
        }
        flags
    }

    /// What cycle k's timing decided, as far as the gate knows it at the cycle's end.
    fn cycle_decisions(&self, cycle: &CycleIn<N>, estimate: bool, command: bool, controller_dead: bool) -> Decisions {
        let mut bits = 0;
        if estimate {
            bits |= decided::ESTIMATE_AT_GATE;
        }
        if command {
            bits |= decided::COMMAND_ON_TIME;
        }
        if controller_dead {
            bits |= decided::CONTROLLER_DOWN;
        }
        if self.tracker.nan_fault(ProcessKind::Plant, cycle.seq, cycle.sample.position[0]) {
            bits |= decided::NAN_PLANT;
        }
        if cycle.sample.flags & state_flags::GRID_SLIPPED != 0 {
            bits |= decided::GRID_SLIP;
        }
        Decisions { bits, restores: [None; 3] }
    }

    /// The run's end: the last record handed over, the recorder joined, the run's counters and record.
    fn finish(mut self, recorder: RecorderThread) -> Result<StackRun, GateLoopError> {
        if let Some(done) = self.pending.take() {
            if !hand_to_recorder(&mut self.to_recorder, done, self.realtime) {
                self.shared.telemetry_overflow.fetch_add(1, Ordering::AcqRel);
            }
        }
        let Self { options, ports, store, shared, mut counters, to_recorder, stopped, expected_seq, .. } = self;
        drop(to_recorder);
        let recorded = recorder.join().map_err(|_| GateLoopError::RecorderPanicked)??;
        let scenario = &options.scenario;
        let c = recorded.counters;
        counters.hold_cycles = c.hold_cycles;
        counters.hold_deadline = c.hold_deadline;
        counters.hold_invalid = c.hold_invalid;
        counters.hold_latched = c.hold_latched;
        counters.hold_plant_watchdog = c.hold_plant_watchdog;
        counters.repeat_last = c.repeat_last;
        counters.telemetry_overflow = shared.telemetry_overflow.load(Ordering::Acquire);
        // Cycles never received, never completed, or lost on the way to the recorder: against the run's length,
        // or against the cycles ticked when it was stopped.
        let cycles_expected = if stopped { expected_seq } else { scenario.cycles };
        counters.lost_cycles = cycles_expected.saturating_sub(recorded.records);
        count_dropped(ports, &mut counters);
        let by_cause = recorded.misses;
        counters.deadline_misses = by_cause.total();
        counters.deadline_misses_plant_wakeup = by_cause.plant_wakeup;
        counters.deadline_misses_injected = by_cause.injected;
        counters.deadline_misses_vcpu_away = by_cause.vcpu_away;
        counters.deadline_misses_stack = by_cause.stack;
        Ok(StackRun {
            records: recorded.records,
            cycles_expected,
            figures: recorded.figures,
            plot_stride: recorded.plot.stride,
            plot: recorded.plot.records,
            latency: recorded.latency,
            counters,
            faults: recorded.faults,
            miss_counts: by_cause,
            restarts: [0; 3],
            rt_warnings: Vec::new(),
            kept_cores: Vec::new(),
            child_exits: recorded.warnings,
            wall_time_s: 0.0,
            prefix: String::new(),
            stopped,
            rate_not_held: rate_not_held(shared, scenario),
            left_dead: left_dead(shared, scenario),
            external: external_roles(options, shared, store, self.final_seen_ns),
        })
    }
}

/// Cycle k's stamps, as the gate has them at its end (the plant's receipt of the actuator command comes later).
fn cycle_timing<const N: usize>(
    cycle: &CycleIn<N>,
    estimate: Option<&(Estimate, u64)>,
    command: Option<&(ControlCommand, u64)>,
    actuator_sent_ns: u64,
    gate_source: CommandSource,
) -> CycleTiming {
    let sample = &cycle.sample;
    CycleTiming {
        tick_ns: cycle.tick_ns,
        lateness_ns: sample.tick_lateness_ns,
        state_sent_ns: sample.header.sent_ns,
        supervisor_state_recv_ns: cycle.received_ns,
        observer_state_recv_ns: estimate.map_or(0, |(e, _)| e.state_recv_ns),
        estimate_sent_ns: estimate.map_or(0, |(e, _)| e.header.sent_ns),
        observer_compute_ns: estimate.map_or(0, |(e, _)| e.compute_ns),
        controller_state_recv_ns: command.map_or(0, |(c, _)| c.state_recv_ns),
        controller_estimate_recv_ns: command.map_or(0, |(c, _)| c.estimate_recv_ns),
        command_sent_ns: command.map_or(0, |(c, _)| c.header.sent_ns),
        controller_compute_ns: command.map_or(0, |(c, _)| c.compute_ns),
        supervisor_command_recv_ns: command.map_or(0, |(_, r)| *r),
        actuator_sent_ns,
        plant_command_recv_ns: 0,
        gate_source: Some(gate_source),
        command_flags: command.map_or(0, |(c, _)| c.flags),
        estimate_flags: estimate.map_or(0, |(e, _)| e.flags),
        states_missed: cycle.states_missed,
    }
}

/// The samples the supervisor's inlets dropped, by why.
fn count_dropped(ports: &Ports, counters: &mut StackCounters) {
    let counts = [ports.state.gate().counts(), ports.estimate.gate().counts(), ports.command.gate().counts()];
    counters.dropped_other_run = counts.iter().map(|c| c.other_run).sum();
    counters.dropped_stale = counts.iter().map(|c| c.stale).sum();
    counters.dropped_duplicate = counts.iter().map(|c| c.duplicate).sum();
    counters.dropped_future = counts.iter().map(|c| c.future).sum();
    let all = counts.iter().copied().chain(ports.checkpoints.iter().map(|inlet| inlet.gate().counts()));
    counters.dropped_foreign = all.clone().map(|c| c.foreign).sum();
    counters.dropped_malformed = all.map(|c| c.malformed).sum();
}

/// The roles run by an external process, and what became of it.
fn external_roles(
    options: &StackOptions,
    shared: &Shared,
    store: &CheckpointStore,
    final_seen_ns: Option<u64>,
) -> Vec<ExternalRole> {
    options
        .external
        .iter()
        .enumerate()
        .filter(|(_, external)| **external)
        .map(|(idx, _)| ExternalRole {
            process: CHILDREN[idx].as_str().into(),
            deaths: external_deaths(shared, idx, final_seen_ns),
            comebacks: shared.external_comebacks[idx].load(Ordering::Acquire),
            last_pid: store.adopted[idx],
        })
        .collect()
}

/// The deaths of external role `idx`, less an end at the final state (received at `final_seen_ns`) taken for one.
fn external_deaths(shared: &Shared, idx: usize, final_seen_ns: Option<u64>) -> u64 {
    let deaths = shared.external_deaths[idx].load(Ordering::Acquire);
    let vacant = shared.dead[idx].load(Ordering::Acquire) && shared.pid[idx].load(Ordering::Acquire) == 0;
    let death_ns = shared.death_ns[idx].load(Ordering::Acquire);
    let ended_with_the_run = final_seen_ns.is_some_and(|at| at.saturating_sub(death_ns) < EXTERNAL_END_GRACE_NS);
    deaths.saturating_sub(u64::from(deaths > 0 && vacant && ended_with_the_run))
}

/// The recorder's finding that the machine did not hold the run's rate, if it made one.
fn rate_not_held(shared: &Shared, scenario: &control_scenario::scenario::Scenario) -> Option<RateNotHeld> {
    let ppm = shared.rate_not_held_ppm.load(Ordering::Acquire);
    let stack = scenario.stack();
    (ppm != 0).then(|| RateNotHeld {
        rate_hz: 1.0 / scenario.dt,
        slipped_share: ppm as f64 / 1e6,
        share_bound: stack.rate_slip_percent / 100.0,
        seconds: stack.rate_slip_seconds,
        at_s: laws::cycle_time(shared.rate_not_held_seq.load(Ordering::Acquire), scenario.dt),
    })
}

/// The children the warden gave up on, with the policy that made it.
fn left_dead(shared: &Shared, scenario: &control_scenario::scenario::Scenario) -> Vec<LeftDead> {
    let policy = &scenario.file.policy;
    CHILDREN
        .iter()
        .enumerate()
        .filter_map(|(idx, kind)| {
            let why = shared.left_dead_since(idx, 0)?;
            let seq = shared.left_dead_seq[idx].load(Ordering::Acquire).saturating_sub(1);
            let reason = match why {
                LeftDeadWhy::RestartCap => format!(
                    "the restart cap: restarted {} times within {} s (policy.max_restarts per policy.restart_window_s), \
                     then it died again",
                    policy.max_restarts, policy.restart_window_s
                ),
                LeftDeadWhy::RestartsOff => "restarts are off (--no-restart)".to_owned(),
                LeftDeadWhy::SpawnFailed => "its restart could not be started (see logs/)".to_owned(),
                LeftDeadWhy::ExternalGone => {
                    "the external process did not come back within --external-timeout".to_owned()
                }
            };
            Some(LeftDead { process: kind.as_str().to_owned(), at_s: laws::cycle_time(seq, scenario.dt), reason })
        })
        .collect()
}

/// How many cycles ahead of its cycle an in-band fault is sent.
const FAULT_LEAD_CYCLES: u64 = 20;

#[cfg(test)]
mod tests {
    use super::*;
    use stack_rt::{create_node, Isolation, Outlet, SeqGate};

    fn command(run_id: u64, seq: u64) -> ControlCommand {
        ControlCommand {
            header: Header::new(run_id, seq, seq * NS_PER_MS),
            n_joints: 3,
            reserved: 0,
            torque: [0.0; ipc_types::MAX_JOINTS],
            flags: 0,
            estimate_seq: seq,
            state_recv_ns: seq * NS_PER_MS + 10_000,
            estimate_recv_ns: seq * NS_PER_MS + 20_000,
            compute_ns: 5_000,
            upper_bound: [0.0; ipc_types::MAX_JOINTS],
            lower_bound: [0.0; ipc_types::MAX_JOINTS],
        }
    }

    /// A fresh command proves the observer stepped on its cycle, a degraded one does not: the replay recomputes
    /// Delta_hat_k whenever the controller ran on it, even if the estimate never reached the supervisor.
    #[test]
    fn a_fresh_command_records_that_the_observer_stepped() {
        let (producer, mut consumer) = RingBuffer::<Arrival>::new(8);
        let mut tracker = DecisionTracker::new(&[], producer, Arc::new(Shared::new(0)));
        tracker.command(&command(7, 0));
        tracker.command(&ControlCommand { flags: command_flags::DEGRADED, ..command(7, 1) });
        let fresh = consumer.pop().expect("the fresh command's arrival");
        let degraded = consumer.pop().expect("the degraded command's arrival");
        assert_eq!(fresh.bits, decided::CONTROLLER_STEPPED | decided::CONTROLLER_FRESH | decided::OBSERVER_STEPPED);
        assert_eq!(degraded.bits, decided::CONTROLLER_STEPPED);
    }

    /// A command that comes before the gate reaches its cycle waits for it; one for a closed cycle is late,
    /// counted, and handed back for its record. (Dropping the early one made every slow cycle two misses.)
    #[test]
    fn commands_ahead_of_the_gate_are_kept_and_late_ones_counted() {
        let isolation = Isolation::unique("gt").expect("isolation");
        let root = stack_rt::run_root(isolation.run_tag());
        let isolation = isolation.in_run_root().expect("root");
        let config = isolation.config();
        let names = isolation.service_names();
        let run_id = 7;
        {
            let node = create_node(&config, "gate-test").expect("node");
            let outlet = Outlet::<ControlCommand>::create(&node, &names.command()).expect("outlet");
            let mut inlet =
                Inlet::<ControlCommand>::create(&node, &names.command(), SeqGate::new(run_id)).expect("inlet");
            let mut ring: [Option<(ControlCommand, u64)>; SEQ_SLOTS] = [None; SEQ_SLOTS];
            let mut counters = StackCounters::default();
            for seq in [3, 4, 5, 6] {
                outlet.publish(&command(run_id, seq)).expect("publish");
            }
            // The gate is at cycle 5: 3 and 4 are late (4 comes back), 5 and 6 wait in the ring.
            let (producer, mut consumer) = RingBuffer::<Arrival>::new(8);
            let mut tracker = DecisionTracker::new(&[], producer, Arc::new(Shared::new(0)));
            let late = drain_commands(&mut inlet, &mut ring, 5, &mut counters, &mut tracker).expect("drain");
            // Every command is a step of the controller, late or not.
            let seqs: Vec<u64> = std::iter::from_fn(|| consumer.pop().ok()).map(|a| a.seq).collect();
            assert_eq!(seqs, [3, 4, 5, 6]);
            assert_eq!(late.map(|(c, _)| c.header.seq), Some(4));
            assert_eq!(counters.late_commands, 2);
            assert_eq!(ring[5].map(|(c, _)| c.header.seq), Some(5));
            assert_eq!(ring[6].map(|(c, _)| c.header.seq), Some(6));
            assert!(drain_commands(&mut inlet, &mut ring, 6, &mut counters, &mut tracker).expect("drain").is_none());
            assert_eq!(counters.late_commands, 2);
        }
        let _ = stack_rt::cleanup_dead_nodes(&config);
        stack_rt::remove_run_residue(&config).expect("no residue");
        let _ = std::fs::remove_dir_all(&root);
    }
}
