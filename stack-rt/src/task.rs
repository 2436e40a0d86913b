//! One life for every child process. A role implements [`Task`] (what it publishes, its warm-up, its checkpoint)
//! and one of two ways of being driven:
//!
//! - [`StateTask`]: woken by each plant state x_k, it computes its output for cycle k (`observer-proc`,
//!   `controller-proc`); [`run_state_task`] drives it.
//! - [`ClockTask`]: the clock of the chain, it publishes x_k at each tick and applies the actuator command that
//!   comes by its watchdog deadline (`plant-proc`, or a hardware interface); [`run_clock_task`] drives it.
//!
//! The drivers own everything around the role: the ports, the waits, the chain's warm-up, resume from the
//! checkpoint the supervisor hands back, the FINAL state, in-band faults and the checkpoint of every cycle.

use ipc_types::{
    state_flags, ActuatorCommand, Checkpoint, EventSpec, FaultKind, Header, PlantState, ProcessKind, ServiceNames,
    TopicSpec, WirePayload, CHECKPOINT_CAPACITY,
};

use crate::child::{
    self, state_checkpoint_kind, ChildContext, ChildError, CommonPorts, FaultSchedule, Mode, ReadyPhases, RestoreError,
    Resumed, SupervisorWatch,
};
use crate::{monotonic_ns, spin_until_ns, Inlet, Outlet, Received, Waiter, Woken, NS_PER_MS};

/// What every role has: its process, its output, its warm-up and its checkpoint.
pub trait Task: Sized {
    const PROCESS: ProcessKind;
    /// The layout version of the checkpoint: a restarted process refuses a checkpoint of another version.
    const CHECKPOINT_VERSION: u32;
    /// What the task publishes once per cycle.
    type Output: WirePayload;

    /// The topic it publishes on.
    fn output_topic(names: &ServiceNames) -> TopicSpec<Self::Output>;

    /// The chain's warm-up, shortly before tick 0: the task runs its step on a copy (code and data come into the
    /// caches, nothing changes) and returns the sample to send down the chain.
    fn warm_up(&mut self) -> Self::Output;

    /// What an injected `nan` fault does to the output.
    fn corrupt(output: &mut Self::Output);

    /// Writes the state a restarted process resumes from; returns the number of values.
    fn save(&self, out: &mut [f64]) -> usize;

    /// Takes back values written by `save` in this layout version.
    fn restore(&mut self, values: &[f64]) -> Result<(), Box<dyn std::error::Error + Send + Sync>>;
}

/// What the driver hands a [`StateTask`] in each cycle.
pub struct CycleContext<'a> {
    /// The driver's waiter, for a task that waits for a second input until a deadline of its own.
    pub waiter: &'a mut Waiter,
    pub mode: Mode,
    /// This is the first cycle after a resume.
    pub restored: bool,
}

/// A role woken by each plant state.
pub trait StateTask: Task {
    /// Events beside the plant state's that wake the task.
    fn extra_events(_names: &ServiceNames) -> Vec<EventSpec> {
        Vec::new()
    }

    /// The task resumes at `first_seq`: inlets of its own start there.
    fn resume_at(&mut self, _first_seq: u64) {}

    /// Called while no state has come yet (every millisecond): a task with inlets of its own receives on them
    /// now, so that their segments are mapped before cycle 0.
    fn idle(&mut self) -> Result<(), ChildError> {
        Ok(())
    }

    /// The output for cycle k from x_k. `Ok(None)`: a stop was requested while the task waited.
    fn process(
        &mut self,
        cx: &mut CycleContext<'_>,
        state: &Received<PlantState>,
    ) -> Result<Option<Self::Output>, ChildError>;
}

/// How long before tick 0 the plant's warm-up state goes out.
pub const WARMUP_LEAD_NS: u64 = 3 * NS_PER_MS;

/// When the clock's first tick is, if the command line does not say.
pub const DEFAULT_START_DELAY_NS: u64 = 20 * NS_PER_MS;

/// The clock of a [`ClockTask`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockPlan {
    pub period_ns: u64,
    /// No command by t_k + this: the task applies its own fallback.
    pub watchdog_ns: u64,
    /// Sleep until t_k - this, then spin to t_k.
    pub pre_wake_ns: u64,
    /// CLOCK_MONOTONIC time of tick 0.
    pub first_tick_ns: u64,
    /// The state of this seq is the last one (FINAL).
    pub cycles: u64,
}

/// Tick k as the driver found it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    pub seq: u64,
    /// t_k on the grid (after a slip, the realigned tick).
    pub tick_ns: u64,
    /// How late the task woke for it.
    pub lateness_ns: u64,
    /// `state_flags` the driver sets: RESTORED, GRID_SLIPPED, FINAL.
    pub flags: u32,
}

/// The clock of the chain.
pub trait ClockTask: Task<Output = PlantState> {
    /// x_k to publish at `tick`; the driver ORs `tick.flags` into its flags and writes its header.
    fn state(&mut self, tick: &Tick) -> PlantState;

    /// Applies what came for cycle k by the watchdog deadline (`None`: nothing did) and advances to x_(k+1).
    fn apply(&mut self, tick: &Tick, command: Option<&Received<ActuatorCommand>>) -> Result<(), ChildError>;

    /// The name of the source of the torque applied last (`controller`, `repeat_last`, `plant_watchdog`, ...).
    fn applied_source_name(&self) -> &'static str;
}

/// The ports and bookkeeping both drivers share.
struct Life<T: Task> {
    output: Outlet<T::Output>,
    common: CommonPorts,
    faults: FaultSchedule,
    values: [f64; CHECKPOINT_CAPACITY],
    supervisor: SupervisorWatch,
    /// When the role's task was built (the driver entered), the ports created and the checkpoint taken back,
    /// for the line of [`Life::announce_ready`].
    task_ns: u64,
    ports_ns: u64,
    restored_ns: Option<u64>,
}

impl<T: Task> Life<T> {
    fn create(ctx: &ChildContext, events: &[EventSpec]) -> Result<Self, ChildError> {
        let task_ns = monotonic_ns();
        let output = ctx.outlet("output topic", &T::output_topic(&ctx.names))?;
        let common = ctx.common_ports(T::PROCESS, events)?;
        Ok(Self {
            output,
            common,
            faults: FaultSchedule::default(),
            values: [0.0; CHECKPOINT_CAPACITY],
            supervisor: SupervisorWatch::new(&ctx.args),
            task_ns,
            ports_ns: monotonic_ns(),
            restored_ns: None,
        })
    }

    /// Takes the checkpoint the supervisor hands back; returns its seq and digest.
    fn restore(&mut self, ctx: &ChildContext, task: &mut T) -> Result<Resumed, ChildError> {
        let checkpoint = child::wait_for_restore(ctx, T::PROCESS, T::CHECKPOINT_VERSION)?;
        task.restore(checkpoint.values()).map_err(|source| RestoreError::Corrupt {
            process: T::PROCESS,
            version: T::CHECKPOINT_VERSION,
            source,
        })?;
        self.restored_ns = Some(monotonic_ns());
        Ok(Resumed { seq: checkpoint.header.seq, digest: Checkpoint::digest(checkpoint.values()) })
    }

    /// Announces the process ready, then writes where its start-up went (after, so that a slow log file
    /// does not hold up the announcement).
    fn announce_ready(&self, ctx: &ChildContext, resumed: Option<Resumed>) -> Result<(), ChildError> {
        let _ = self.output.update_connections();
        let _ = self.common.checkpoint.update_connections();
        child::announce_ready(&self.common.checkpoint, T::PROCESS, ctx.args.run_id, resumed)?;
        let ready_ns = monotonic_ns();
        let phases = ReadyPhases { task_ns: self.task_ns, ports_ns: self.ports_ns, restored_ns: self.restored_ns };
        eprintln!("{}", ctx.startup.ready_line(T::PROCESS, &phases, ready_ns));
        Ok(())
    }

    /// A process started by hand (`--supervisor-pid`) waits, after its ready announcement, until the supervisor
    /// names it on the trust topic: before that what it publishes is dropped as foreign, by the supervisor and by
    /// the other processes. `Ok(false)`: a stop came first.
    fn wait_adopted(&mut self, ctx: &ChildContext) -> Result<bool, ChildError> {
        if ctx.args.supervisor_pid.is_none() {
            return Ok(true);
        }
        let me = std::process::id();
        let role = (T::PROCESS.code() as usize).saturating_sub(1);
        let until = monotonic_ns() + child::ADOPTION_TIMEOUT.as_nanos() as u64;
        loop {
            if self.common.poll_trust().is_some_and(|pids| pids.get(role) == Some(&me)) {
                return Ok(true);
            }
            if ctx.stop.is_stop_requested() {
                return Ok(false);
            }
            if monotonic_ns() > until {
                return Err(ChildError::NotAdopted { timeout_ms: child::ADOPTION_TIMEOUT.as_millis() });
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
    }

    /// Acts out the fault scheduled for `seq`, if any, on `output` (a `late` one sleeps here).
    fn act_out_fault(&mut self, seq: u64, output: &mut T::Output) {
        match self.faults.take(seq) {
            Some((FaultKind::Nan, _)) => T::corrupt(output),
            Some((FaultKind::Late, late_us)) => child::act_late(late_us),
            None => {}
        }
    }

    fn publish(&self, names: &ServiceNames, output: &T::Output) -> Result<u64, ChildError> {
        self.output.publish(output).map_err(|source| ChildError::PublishCycle {
            topic: T::output_topic(names).name,
            seq: output.header().seq,
            source,
        })
    }

    /// After the cycle's publish, off the part of the cycle that counts: the checkpoint, and the faults that
    /// come many cycles ahead of theirs.
    fn after_publish(&mut self, task: &T, header: Header) {
        let n = task.save(&mut self.values);
        if let Ok(checkpoint) =
            Checkpoint::new(header, T::PROCESS, state_checkpoint_kind(T::CHECKPOINT_VERSION), &self.values[..n])
        {
            let _ = self.common.checkpoint.publish(&checkpoint);
        }
        self.faults.poll(&mut self.common.fault, T::PROCESS);
        if T::PROCESS == ProcessKind::Plant {
            // The plant reads only the supervisor's samples; it drains the topic all the same (and counts the
            // forgeries it drops). The others look at it before each state.
            self.common.poll_trust();
        }
        self.supervisor.check();
    }
}

fn receive_error(what: &'static str) -> impl Fn(iceoryx2::port::ReceiveError) -> ChildError {
    move |source| ChildError::Receive { what, source }
}

/// Runs a [`StateTask`] until the plant's FINAL state or a stop: resume, warm-up, then one output per state.
pub fn run_state_task<T: StateTask>(ctx: &ChildContext, mut task: T) -> Result<(), ChildError> {
    let mut events = vec![ctx.names.state().event];
    events.extend(T::extra_events(&ctx.names));
    let mut life = Life::<T>::create(ctx, &events)?;
    let mut first_seq = 0;
    let mut resumed = None;
    if ctx.args.resume {
        let from = life.restore(ctx, &mut task)?;
        first_seq = from.seq + 1;
        task.resume_at(first_seq);
        resumed = Some(from);
    }
    let mut restored = resumed.is_some();
    let mut state_in = ctx.inlet("state topic", &ctx.names.state(), first_seq)?;
    // Warm-up off the clock, so that cycle 0 costs what any cycle costs.
    let _ = task.warm_up();
    life.announce_ready(ctx, resumed)?;
    ctx.enter_realtime();
    if !life.wait_adopted(ctx)? {
        return Ok(());
    }
    loop {
        // Before the state: the first state of an external plant (a new instance of it) is taken only once the
        // supervisor has named it, which it does as soon as the plant announces itself.
        life.common.poll_trust();
        let received = state_in.receive_latest().map_err(receive_error("the state"))?;
        if state_in.take_warmup() {
            // The chain's warm-up, 3 ms before tick 0: the step on a copy brings code and data back into the
            // caches now, not in cycle 0.
            let template = task.warm_up();
            life.output.publish_warmup(&template).map_err(|source| ChildError::Publish { what: "warm-up", source })?;
        }
        let Some(received) = received else {
            life.supervisor.check();
            // Until the first state, poll every millisecond: a subscriber maps a new publisher's segment on its
            // first receive, and that should happen before cycle 0, not in it.
            let woken = if state_in.gate().last_seq().is_none() {
                task.idle()?;
                life.common.waiter.wait_until(monotonic_ns() + NS_PER_MS)
            } else if ctx.args.supervisor_pid.is_some() {
                // Started by hand: no death signal; wake now and then to look for the supervisor.
                life.common.waiter.wait_until(monotonic_ns() + 50 * NS_PER_MS)
            } else {
                life.common.waiter.wait()
            };
            match woken? {
                Woken::Stop => return Ok(()),
                Woken::Event(_) | Woken::Deadline => continue,
            }
        };
        if received.value.flags & state_flags::FINAL != 0 {
            return Ok(());
        }
        let mut cx = CycleContext { waiter: &mut life.common.waiter, mode: ctx.args.mode, restored };
        let Some(mut output) = task.process(&mut cx, &received)? else { return Ok(()) };
        restored = false;
        let seq = received.value.header.seq;
        life.act_out_fault(seq, &mut output);
        life.publish(&ctx.names, &output)?;
        life.after_publish(&task, Header::new(ctx.args.run_id, seq, received.value.header.cycle_start_ns));
    }
}

/// Runs a [`ClockTask`] until its last cycle or a stop. Realtime: tick k on the absolute grid of `plan`
/// (sleep to t_k - pre-wake, spin to t_k), the command awaited until t_k + watchdog. Lockstep: no clock; the
/// command is awaited however long it takes.
pub fn run_clock_task<T: ClockTask>(ctx: &ChildContext, mut task: T, plan: ClockPlan) -> Result<(), ChildError> {
    let mut life = Life::<T>::create(ctx, &[ctx.names.actuator().event])?;
    let mut seq = 0;
    let mut resumed = None;
    if ctx.args.resume {
        let from = life.restore(ctx, &mut task)?;
        seq = from.seq;
        resumed = Some(from);
    }
    let mut restored = resumed.is_some();
    let mut actuator = ctx.inlet("actuator topic", &ctx.names.actuator(), seq)?;
    let template = task.warm_up();
    // A subscriber maps a publisher's segment on its first receive: do it now, not in cycle 0.
    let _ = actuator.receive();
    life.announce_ready(ctx, resumed)?;
    ctx.enter_realtime();
    if !life.wait_adopted(ctx)? {
        return Ok(());
    }
    let realtime = ctx.args.mode == Mode::Realtime;
    let ClockPlan { period_ns, watchdog_ns, pre_wake_ns, mut first_tick_ns, cycles } = plan;
    if ctx.args.supervisor_pid.is_some() {
        // The wait for the adoption may have taken the start's lead: tick 0 stays ahead of the warm-up, moved by
        // whole milliseconds so that it keeps its place against the kernel's tick (crate::GridPlacement).
        first_tick_ns = crate::clock::later_by_whole_ms(first_tick_ns, monotonic_ns() + WARMUP_LEAD_NS + NS_PER_MS);
    }
    let mut late_commands = 0u64;
    // The warm-up goes through the chain shortly before tick 0, when it also brings the caches back; its answer
    // is awaited until the pre-wake sleep of tick 0 is due.
    let warm_up_until = if realtime {
        let woken = life.common.waiter.sleep_until(first_tick_ns.saturating_sub(WARMUP_LEAD_NS), None)?;
        if woken == Woken::Stop {
            return Ok(());
        }
        first_tick_ns.saturating_sub(pre_wake_ns + NS_PER_MS / 2)
    } else {
        monotonic_ns() + DEFAULT_START_DELAY_NS
    };
    life.output.publish_warmup(&template).map_err(|source| ChildError::Publish { what: "warm-up", source })?;
    match warm_up_answer(&mut actuator, &mut life.common.waiter, warm_up_until, &mut late_commands)? {
        None => return Ok(()),
        Some(false) => {
            eprintln!("{}-proc: note: no answer to the warm-up state in time; cycle 0 may be slow", T::PROCESS)
        }
        Some(true) => {}
    }
    // The grid: tick k at grid_origin + k period. A resumed task puts its next seq on the next tick from now.
    let mut grid_origin = first_tick_ns.saturating_sub(seq * period_ns);
    let mut slipped_ticks = 0u64;
    let mut watchdog_closed_last = false;
    loop {
        let mut tick_ns = if realtime { grid_origin + seq * period_ns } else { monotonic_ns() };
        if realtime {
            // Sleep to shortly before the tick, then spin to it: a vCPU woken from a long halt takes 40-100 us
            // to run again, one that is already running does not. The watchdog deadline of this cycle is armed
            // with the sleep, not after the publish. No spin after a cycle the watchdog closed: the chain is
            // late, and the core is better left to it.
            let pre_wake = if watchdog_closed_last { 0 } else { pre_wake_ns };
            let woken =
                life.common.waiter.sleep_until(tick_ns.saturating_sub(pre_wake), Some(tick_ns + watchdog_ns))?;
            if woken == Woken::Stop {
                return hold_before_exit(ctx, &mut task, seq, grid_origin, period_ns);
            }
            spin_until_ns(tick_ns);
        }
        let lateness_ns = monotonic_ns().saturating_sub(tick_ns);
        let mut flags = 0;
        // Woken more than a period late (the VM stalled us): move the grid forward rather than burst through the
        // missed ticks, which would starve the other processes and hold every burst cycle for nothing. The
        // lateness is recorded as it was.
        if realtime && lateness_ns >= period_ns {
            let skip = lateness_ns / period_ns * period_ns;
            grid_origin += skip;
            tick_ns += skip;
            slipped_ticks += skip / period_ns;
            flags |= state_flags::GRID_SLIPPED;
        }
        if ctx.stop.is_stop_requested() {
            return if realtime { hold_before_exit(ctx, &mut task, seq, grid_origin, period_ns) } else { Ok(()) };
        }
        if std::mem::take(&mut restored) {
            flags |= state_flags::RESTORED;
        }
        let final_cycle = seq >= cycles;
        if final_cycle {
            flags |= state_flags::FINAL;
        }
        let tick = Tick { seq, tick_ns, lateness_ns, flags };
        let mut sample = task.state(&tick);
        sample.header = Header::new(ctx.args.run_id, seq, tick_ns);
        sample.flags |= flags;
        sample.tick_lateness_ns = lateness_ns;
        life.act_out_fault(seq, &mut sample);
        life.publish(&ctx.names, &sample)?;
        if final_cycle {
            if slipped_ticks > 0 {
                eprintln!(
                    "{}-proc: note: the grid slipped by {slipped_ticks} ticks in all (late wake-ups over a period)",
                    T::PROCESS
                );
            }
            if late_commands > 0 {
                eprintln!("{}-proc: note: {late_commands} actuator commands came after their cycle", T::PROCESS);
            }
            return Ok(());
        }
        let deadline = if realtime { tick_ns + watchdog_ns } else { u64::MAX };
        let Some(command) = receive_command(&mut actuator, &mut life.common.waiter, seq, deadline, &mut late_commands)?
        else {
            ctx.stop.request_stop();
            return if realtime { hold_before_exit(ctx, &mut task, seq, grid_origin, period_ns) } else { Ok(()) };
        };
        watchdog_closed_last = command.is_none();
        task.apply(&tick, command.as_ref())?;
        seq += 1;
        // The checkpoint holds x_(k+1): a restarted task publishes it as its first state.
        life.after_publish(&task, Header::new(ctx.args.run_id, seq, grid_origin + seq * period_ns));
    }
}

/// How long a clock task stopped by SIGTERM goes on ticking before it exits, with no command: its drive's fallback
/// (the last command repeated while the policy allows, then the hold) is applied on the grid meanwhile. SIGTERM
/// is what a child gets when its supervisor dies (PR_SET_PDEATHSIG); the supervisor itself stops its children
/// with SIGINT, after the last cycle.
pub const STOP_HOLD_NS: u64 = 200 * NS_PER_MS;

/// The drive's fallback for [`STOP_HOLD_NS`] after a SIGTERM (nothing for another stop), from cycle `seq` on the
/// grid of `grid_origin`, then a line on stderr with the cycles held and by which source.
fn hold_before_exit<T: ClockTask>(
    ctx: &ChildContext,
    task: &mut T,
    mut seq: u64,
    mut grid_origin: u64,
    period_ns: u64,
) -> Result<(), ChildError> {
    if ctx.stop.stop_signal_number() != Some(libc::SIGTERM) {
        return Ok(());
    }
    let first = seq;
    let until = monotonic_ns() + STOP_HOLD_NS;
    // Cycles by the source the drive applied, in the order they came.
    let mut by_source: Vec<(&'static str, u64)> = Vec::new();
    while monotonic_ns() < until {
        let mut tick_ns = grid_origin + seq * period_ns;
        let now = monotonic_ns();
        if now >= tick_ns + period_ns {
            let skip = (now - tick_ns) / period_ns * period_ns;
            grid_origin += skip;
            tick_ns += skip;
        }
        crate::clock::sleep_until_ns(tick_ns);
        let tick = Tick { seq, tick_ns, lateness_ns: monotonic_ns().saturating_sub(tick_ns), flags: 0 };
        task.apply(&tick, None)?;
        seq += 1;
        let source = task.applied_source_name();
        match by_source.last_mut() {
            Some((name, n)) if *name == source => *n += 1,
            _ => by_source.push((source, 1)),
        }
    }
    let sources: Vec<String> = by_source.iter().map(|(name, n)| format!("{n} {name}")).collect();
    eprintln!(
        "{}-proc: stopped by SIGTERM at cycle {first}: the drive held the arm for {} cycles ({}) before exiting",
        T::PROCESS,
        seq - first,
        sources.join(", ")
    );
    Ok(())
}

/// Waits until `until_ns` for the gate's answer to the warm-up state. `Ok(None)` on stop.
fn warm_up_answer(
    actuator: &mut Inlet<ActuatorCommand>,
    waiter: &mut Waiter,
    until_ns: u64,
    late_commands: &mut u64,
) -> Result<Option<bool>, ChildError> {
    let until = until_ns.max(monotonic_ns());
    loop {
        while actuator.receive().map_err(receive_error("an actuator command"))?.is_some() {
            // No command is due before the first state: one that comes is late by definition.
            *late_commands += 1;
        }
        if actuator.take_warmup() {
            return Ok(Some(true));
        }
        match waiter.wait_until(until)? {
            Woken::Event(_) => {}
            Woken::Deadline => return Ok(Some(false)),
            Woken::Stop => return Ok(None),
        }
    }
}

/// Receives actuator command `seq`, waiting until `deadline_ns` (`u64::MAX`: without a deadline). Commands for
/// other seqs are dropped (by the inlet's gate, or counted here as late). `Ok(None)` on stop, `Ok(Some(None))` at
/// the deadline.
fn receive_command(
    actuator: &mut Inlet<ActuatorCommand>,
    waiter: &mut Waiter,
    seq: u64,
    deadline_ns: u64,
    late_commands: &mut u64,
) -> Result<Option<Option<Received<ActuatorCommand>>>, ChildError> {
    loop {
        while let Some(received) = actuator.receive().map_err(receive_error("an actuator command"))? {
            if received.value.header.seq == seq {
                return Ok(Some(Some(received)));
            }
            *late_commands += 1;
        }
        let woken = if deadline_ns == u64::MAX { waiter.wait()? } else { waiter.wait_until(deadline_ns)? };
        match woken {
            Woken::Event(_) => {}
            Woken::Deadline => return Ok(Some(None)),
            Woken::Stop => return Ok(None),
        }
    }
}
