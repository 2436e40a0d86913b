//! `plant-proc`: the simulated arm (in deployment, the hardware interface).
//!
//! Realtime: the plant is the clock. At each tick t_k of an absolute 1 ms grid it publishes x_k (with the torque
//! applied over k-1 and its source), then waits for actuator command k until its watchdog deadline t_k + watchdog;
//! without one it applies the hold torque itself (safety layer 2), then takes the Euler step to x_(k+1).
//! Lockstep: the same without a clock; it waits for command k however long it takes.

mod ipc;

use std::process::ExitCode;

use clap::Parser;
use control_core::laws;
use control_core::safety::check_torque;
use control_core::state::JointState;
use ipc_types::{state_flags, ActuatorCommand, Checkpoint, FaultKind, Header, PlantState, ProcessKind};
use nalgebra::Vector3;
use stack_rt::child::{self, ChildArgs, ChildContext, FaultSchedule, Mode, CHECKPOINT_STATE};
use stack_rt::{monotonic_ns, spin_until_ns, Woken, NS_PER_US};

#[derive(Debug, Parser)]
#[command(name = "plant-proc", about = "The arm as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
    /// Realtime: CLOCK_MONOTONIC time of tick 0 (ns). Default: 20 ms from now.
    #[arg(long)]
    start_ns: Option<u64>,
}

/// Values in the plant's checkpoint: x (6), the torque applied over the last cycle (3), the true uncertainty
/// over it (3), its source code (1).
const CHECKPOINT_LEN: usize = 13;

/// How long before tick 0 the warm-up state goes out.
const WARMUP_LEAD_NS: u64 = 3_000_000;

/// The plant's state between cycles.
struct PlantLoop {
    seq: u64,
    applied: Vector3<f64>,
    source: ipc_types::CommandSource,
    uncertainty: Vector3<f64>,
    command_recv_ns: u64,
    command_seq: u64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let start_ns = args.start_ns;
    child::run_child(ProcessKind::Plant, args.child, |ctx| run(ctx, start_ns))
}

fn run(ctx: &ChildContext, start_ns: Option<u64>) -> Result<(), String> {
    let scenario = &ctx.scenario;
    let run_id = ctx.args.run_id;
    let mut ports = ipc::Ports::create(ctx)?;
    let initial = laws::initial_state(scenario).map_err(|e| format!("initial state: {e}"))?;
    let mut plant = laws::plant(scenario, initial);
    let mut hold = laws::hold_law(scenario);
    let mut looped = PlantLoop {
        seq: 0,
        applied: Vector3::zeros(),
        source: ipc_types::CommandSource::HoldStartup,
        uncertainty: Vector3::repeat(f64::NAN),
        command_recv_ns: 0,
        command_seq: 0,
    };
    let mut restored = false;
    if ctx.args.resume {
        let checkpoint = child::wait_for_restore(ctx, ProcessKind::Plant)?;
        let v = checkpoint.values();
        if v.len() != CHECKPOINT_LEN || !child::all_finite(&v[..12]) {
            return Err(format!("plant checkpoint has {} values or non-finite ones", v.len()));
        }
        plant.state = JointState { position: Vector3::new(v[0], v[1], v[2]), velocity: Vector3::new(v[3], v[4], v[5]) };
        looped.seq = checkpoint.header.seq;
        looped.applied = Vector3::new(v[6], v[7], v[8]);
        looped.uncertainty = Vector3::new(v[9], v[10], v[11]);
        looped.source =
            ipc_types::CommandSource::try_from(v[12] as u32).unwrap_or(ipc_types::CommandSource::HoldStartup);
        ports.actuator.gate_mut().clone_from(&stack_rt::SeqGate::starting_at(run_id, looped.seq));
        restored = true;
    }
    // Warm-up off the clock: one step of a copy (and of the hold law), and the ports' connections made.
    let mut warm = plant;
    let _ = warm.step(&hold.clone().torque(&plant.state), 0.0, scenario.dt);
    let _ = ports.state.update_connections();
    let _ = ports.checkpoint.update_connections();
    // A subscriber maps a publisher's segment on its first receive: do it now, not in cycle 0.
    let _ = ports.actuator.receive();
    child::announce_ready(&ports.checkpoint, ProcessKind::Plant, run_id)?;
    let dt = scenario.dt;
    let period_ns = (dt * 1e9).round() as u64;
    let watchdog_ns = scenario.file.stack.watchdog_us * NS_PER_US;
    let pre_wake_ns = scenario.file.stack.plant_pre_wake_us * NS_PER_US;
    // The grid: tick k at grid_origin + k period. A resumed plant puts its next seq on the next tick from now.
    let first_tick = start_ns.unwrap_or_else(|| monotonic_ns() + 20 * 1_000_000);
    let realtime = ctx.args.mode == Mode::Realtime;
    let template = PlantState {
        header: Header::warmup(),
        position: plant.state.position.into(),
        velocity: plant.state.velocity.into(),
        applied_torque: [0.0; 3],
        applied_source: looped.source.code(),
        flags: state_flags::SIMULATED,
        sim_time: 0.0,
        true_uncertainty: [0.0; 3],
        tick_lateness_ns: 0,
        command_recv_ns: 0,
        command_seq: 0,
    };
    // The warm-up goes through the chain shortly before tick 0, when it also brings the caches back; its answer
    // is awaited until the pre-wake sleep of tick 0 is due.
    let warm_up_until = if realtime {
        let woken = ports.waiter.sleep_until(first_tick.saturating_sub(WARMUP_LEAD_NS), None);
        if woken.map_err(|e| format!("sleep: {e}"))? == Woken::Stop {
            return Ok(());
        }
        first_tick.saturating_sub(pre_wake_ns + 500 * NS_PER_US)
    } else {
        monotonic_ns() + 20 * 1_000_000
    };
    match ports.warm_up(&template, warm_up_until)? {
        None => return Ok(()),
        Some(false) => eprintln!("plant-proc: note: no answer to the warm-up state in time; cycle 0 may be slow"),
        Some(true) => {}
    }
    let mut grid_origin = first_tick.saturating_sub(looped.seq * period_ns);
    let mut slipped_ticks = 0u64;
    let mut watchdog_streak = 0u32;
    let mut faults = FaultSchedule::default();
    let mut checkpoint_values = [0.0f64; CHECKPOINT_LEN];
    loop {
        let mut tick_ns = if realtime { grid_origin + looped.seq * period_ns } else { monotonic_ns() };
        if realtime {
            // Sleep to shortly before the tick, then spin to it: a vCPU woken from a long halt takes 40-100 us
            // to run again, one that is already running does not.
            // The watchdog deadline of this cycle is armed before the sleep, not after the publish.
            // No spin after a cycle the watchdog closed: the chain is late, and the core is better left to it.
            let pre_wake = if watchdog_streak == 0 { pre_wake_ns } else { 0 };
            let wake_ns = tick_ns.saturating_sub(pre_wake);
            let woken = ports.waiter.sleep_until(wake_ns, Some(tick_ns + watchdog_ns));
            if woken.map_err(|e| format!("sleep: {e}"))? == Woken::Stop {
                return Ok(());
            }
            spin_until_ns(tick_ns);
        }
        let lateness_ns = monotonic_ns().saturating_sub(tick_ns);
        // Woken more than a period late (the VM stalled us): move the grid forward rather than burst through the
        // missed ticks, which would starve the other processes and hold every burst cycle for nothing. The
        // simulated arm does not move while its simulator is stalled; the lateness is recorded as it was.
        let mut slipped = false;
        if realtime && lateness_ns >= period_ns {
            let skip = lateness_ns / period_ns * period_ns;
            grid_origin += skip;
            tick_ns += skip;
            slipped_ticks += skip / period_ns;
            slipped = true;
        }
        if ctx.stop.is_stop_requested() {
            return Ok(());
        }
        let final_cycle = looped.seq >= ctx.scenario.cycles;
        let mut flags = state_flags::SIMULATED;
        if restored {
            flags |= state_flags::RESTORED;
            restored = false;
        }
        if looped.source == ipc_types::CommandSource::PlantWatchdog {
            flags |= state_flags::WATCHDOG_HOLD;
        }
        if final_cycle {
            flags |= state_flags::FINAL;
        }
        if slipped {
            flags |= state_flags::GRID_SLIPPED;
        }
        let mut sample = PlantState {
            header: Header::new(run_id, looped.seq, tick_ns),
            position: plant.state.position.into(),
            velocity: plant.state.velocity.into(),
            applied_torque: looped.applied.into(),
            applied_source: looped.source.code(),
            flags,
            sim_time: laws::cycle_time(looped.seq, dt),
            true_uncertainty: looped.uncertainty.into(),
            tick_lateness_ns: lateness_ns,
            command_recv_ns: looped.command_recv_ns,
            command_seq: looped.command_seq,
        };
        if let Some((FaultKind::Nan, _)) = faults.take(looped.seq) {
            sample.position[0] = f64::NAN;
        }
        ports.state.publish(&sample).map_err(|e| format!("publishing state {}: {e}", looped.seq))?;
        if final_cycle {
            if slipped_ticks > 0 {
                eprintln!(
                    "plant-proc: note: the grid slipped by {slipped_ticks} ticks in all (late wake-ups over a period)"
                );
            }
            return Ok(());
        }
        // Wait for actuator command k until the watchdog deadline (realtime) or for as long as it takes (lockstep).
        let deadline = if realtime { tick_ns + watchdog_ns } else { u64::MAX };
        let command = match receive_command(ctx, &mut ports, looped.seq, deadline)? {
            Some(command) => command,
            None if ctx.stop.is_stop_requested() => return Ok(()),
            None => None,
        };
        let time = laws::cycle_time(looped.seq, dt);
        let (torque, source) = match command {
            Some((cmd, recv_ns)) => {
                looped.command_recv_ns = recv_ns;
                looped.command_seq = cmd.header.seq;
                let torque = Vector3::from(cmd.torque);
                let source = cmd.source().unwrap_or(ipc_types::CommandSource::HoldInvalid);
                if check_torque(&torque, &scenario.torque_limit).is_ok() {
                    if !source.is_hold() {
                        hold.release();
                    }
                    (torque, source)
                } else {
                    (hold.torque(&plant.state), ipc_types::CommandSource::PlantWatchdog)
                }
            }
            // No command by the watchdog: like a drive that lost one packet, repeat the controller's last torque
            // (if the scenario allows and that is what ran); hold after repeated losses or anything else.
            None => {
                let repeatable = matches!(
                    looped.source,
                    ipc_types::CommandSource::Controller | ipc_types::CommandSource::RepeatLast
                );
                if scenario.policy.repeat_last_on_miss
                    && repeatable
                    && watchdog_streak + 1 < scenario.policy.latch_after_misses
                {
                    (looped.applied, ipc_types::CommandSource::RepeatLast)
                } else {
                    (hold.torque(&plant.state), ipc_types::CommandSource::PlantWatchdog)
                }
            }
        };
        watchdog_streak = if command.is_some() { 0 } else { watchdog_streak + 1 };
        let step = plant.step(&torque, time, dt).map_err(|e| format!("plant step {}: {e}", looped.seq))?;
        looped.applied = torque;
        looped.source = source;
        looped.uncertainty = step.uncertainty;
        looped.seq += 1;
        // The checkpoint holds x_(k+1): a restarted plant publishes it as its first state.
        checkpoint_values[..3].copy_from_slice(plant.state.position.as_slice());
        checkpoint_values[3..6].copy_from_slice(plant.state.velocity.as_slice());
        checkpoint_values[6..9].copy_from_slice(torque.as_slice());
        checkpoint_values[9..12].copy_from_slice(step.uncertainty.as_slice());
        checkpoint_values[12] = f64::from(source.code());
        let header = Header::new(run_id, looped.seq, grid_origin + looped.seq * period_ns);
        if let Ok(checkpoint) = Checkpoint::new(header, ProcessKind::Plant, CHECKPOINT_STATE, &checkpoint_values) {
            let _ = ports.checkpoint.publish(&checkpoint);
        }
        // Faults come many cycles ahead of theirs: picked up here, off the part of the cycle that counts.
        faults.poll(&mut ports.fault, ProcessKind::Plant);
    }
}

/// Receives actuator command `seq`, waiting until `deadline_ns`. Commands for other seqs are dropped (and counted
/// by the inlet's gate or here as late). `Ok(None)` on stop, `Ok(Some(None))` at the deadline.
#[allow(clippy::type_complexity)]
fn receive_command(
    ctx: &ChildContext,
    ports: &mut ipc::Ports,
    seq: u64,
    deadline_ns: u64,
) -> Result<Option<Option<(ActuatorCommand, u64)>>, String> {
    loop {
        while let Some(received) = ports.actuator.receive().map_err(|e| format!("actuator: {e}"))? {
            if received.value.header.seq == seq {
                return Ok(Some(Some((received.value, received.recv_ns))));
            }
            ports.late_commands += 1;
        }
        let woken = if deadline_ns == u64::MAX { ports.waiter.wait() } else { ports.waiter.wait_until(deadline_ns) };
        match woken.map_err(|e| format!("wait: {e:?}"))? {
            Woken::Event(_) => {}
            Woken::Deadline => return Ok(Some(None)),
            Woken::Stop => {
                ctx.stop.request_stop();
                return Ok(None);
            }
        }
    }
}
