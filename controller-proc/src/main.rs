//! `controller-proc`: APPTMC (or a baseline) as a process.
//!
//! Wakes on each plant state x_k. If the plant reports that a hold torque was applied over k-1, the controller
//! re-arms its performance envelope. It waits for Delta_hat_k until its own deadline (t_k + controller_wait in
//! realtime; for as long as it takes in lockstep), then runs on the last estimate and flags the command degraded.
//! It publishes u_k and a checkpoint of its full state every cycle.

use std::process::ExitCode;

use clap::Parser;
use control_core::controller::ControlInput;
use control_core::laws::{self, AnyController};
use ipc_types::{
    command_flags, state_flags, Checkpoint, ControlCommand, Estimate, FaultKind, Header, PlantState, ProcessKind,
};
use nalgebra::Vector3;
use stack_rt::child::{self, ChildArgs, ChildContext, FaultSchedule, Mode, CHECKPOINT_STATE};
use stack_rt::{monotonic_ns, Inlet, Outlet, SeqGate, Woken, NS_PER_US};

#[derive(Debug, Parser)]
#[command(name = "controller-proc", about = "The tracking controller as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    child::run_child(ProcessKind::Controller, args.child, |ctx| run(ctx))
}

/// Values after the law's own in a controller checkpoint: the last good estimate (3) and its seq (1).
const TAIL_LEN: usize = 4;

fn run(ctx: &ChildContext) -> Result<(), String> {
    let scenario = &ctx.scenario;
    let run_id = ctx.args.run_id;
    let names = &ctx.names;
    let node = &ctx.node;
    let err = |what: &str, e: &dyn std::fmt::Display| format!("{what}: {e}");
    let command_out = Outlet::<ControlCommand>::create(node, &names.command()).map_err(|e| err("command topic", &e))?;
    let ports = ctx.common_ports(ProcessKind::Controller, &[names.state().event, names.estimate().event])?;
    let (checkpoint_out, mut fault_in, mut waiter) = (ports.checkpoint, ports.fault, ports.waiter);

    let trajectory = laws::trajectory();
    let dt = scenario.dt;
    let mut controller = AnyController::new(scenario, scenario.controller);
    let mut estimate = Vector3::from(<[f64; 3]>::from(scenario.observer_estimate));
    let mut estimate_seq = 0u64;
    let mut first_seq = 0;
    let mut restored = false;
    if ctx.args.resume {
        let checkpoint = child::wait_for_restore(ctx, ProcessKind::Controller)?;
        let values = checkpoint.values();
        let split = values.len().checked_sub(TAIL_LEN).ok_or("controller checkpoint too short")?;
        controller.restore(&values[..split]).map_err(|e| format!("controller checkpoint: {e}"))?;
        let tail = &values[split..];
        estimate = Vector3::new(tail[0], tail[1], tail[2]);
        estimate_seq = tail[3] as u64;
        first_seq = checkpoint.header.seq + 1;
        restored = true;
    }
    let mut state_in = Inlet::<PlantState>::create(node, &names.state(), SeqGate::starting_at(run_id, first_seq))
        .map_err(|e| err("state topic", &e))?;
    let mut estimate_in = Inlet::<Estimate>::create(node, &names.estimate(), SeqGate::starting_at(run_id, first_seq))
        .map_err(|e| err("estimate topic", &e))?;
    // Warm-up off the clock: one step on a copy (code, data and lazily bound libm symbols get hot), and the ports'
    // connections made, so cycle 0 costs what any cycle costs.
    let warm_estimate = estimate;
    let warm_step = |controller: &AnyController| {
        if let (Ok(reference), Ok(initial)) = (trajectory.joint_reference(0.0), laws::initial_state(scenario)) {
            let mut warm = *controller;
            let input = ControlInput { time: 0.0, state: initial, reference, uncertainty_estimate: warm_estimate, dt };
            let _ = warm.step(&input);
        }
    };
    warm_step(&controller);
    let _ = command_out.update_connections();
    let _ = checkpoint_out.update_connections();
    child::announce_ready(&checkpoint_out, ProcessKind::Controller, run_id)?;
    let realtime = ctx.args.mode == Mode::Realtime;
    let wait_ns = scenario.file.stack.controller_wait_us * NS_PER_US;
    let mut faults = FaultSchedule::default();
    let mut values = [0.0f64; ipc_types::CHECKPOINT_CAPACITY];
    let mut pending_estimate: Option<(Estimate, u64)> = None;
    loop {
        let received = state_in.receive_latest().map_err(|e| err("state topic", &e))?;
        if state_in.take_warmup() {
            // The chain's warm-up, 3 ms before tick 0: a step on a copy brings the code and data back into the
            // caches now, not in cycle 0 (whose step once cost 20-38 us against 1-3 us).
            warm_step(&controller);
            // The observer's warm-up estimate, if it came first, maps its segment here.
            while let Some(r) = estimate_in.receive().map_err(|e| err("estimate topic", &e))? {
                pending_estimate = Some((r.value, r.recv_ns));
            }
            let template = ControlCommand {
                header: Header::warmup(),
                torque: [0.0; 3],
                flags: 0,
                estimate_seq: 0,
                state_recv_ns: 0,
                estimate_recv_ns: 0,
                compute_ns: 0,
                upper_bound: [0.0; 3],
                lower_bound: [0.0; 3],
            };
            command_out.publish_warmup(&template).map_err(|e| err("warm-up command", &e))?;
        }
        let Some(received) = received else {
            // Until the first state, poll every millisecond: a subscriber maps a new publisher's segment on its
            // first receive, and that should happen before cycle 0, not in it.
            let woken = if state_in.gate().last_seq().is_none() {
                let _ = estimate_in.receive().map(|r| r.map(|r| pending_estimate = Some((r.value, r.recv_ns))));
                waiter.wait_until(monotonic_ns() + 1_000_000)
            } else {
                waiter.wait()
            };
            match woken.map_err(|e| format!("wait: {e:?}"))? {
                Woken::Stop => return Ok(()),
                Woken::Event(_) | Woken::Deadline => continue,
            }
        };
        let sample = received.value;
        if sample.flags & state_flags::FINAL != 0 {
            return Ok(());
        }
        let seq = sample.header.seq;
        let tick_ns = sample.header.cycle_start_ns;
        if sample.applied_source().is_ok_and(|s| s.is_hold()) {
            controller.request_rearm();
        }
        // Delta_hat_k: wait for it until the deadline, then go on with the last one (degraded).
        let deadline = if realtime { tick_ns + wait_ns } else { u64::MAX };
        let mut estimate_recv_ns = 0;
        let mut got = false;
        loop {
            while let Some(r) = estimate_in.receive().map_err(|e| err("estimate topic", &e))? {
                pending_estimate = Some((r.value, r.recv_ns));
            }
            if let Some((e, recv_ns)) = pending_estimate {
                if e.header.seq == seq {
                    pending_estimate = None;
                    if child::all_finite(&e.delta_hat) {
                        estimate = Vector3::from(e.delta_hat);
                        estimate_seq = seq;
                        estimate_recv_ns = recv_ns;
                        got = true;
                    }
                    break;
                }
                if e.header.seq > seq {
                    break;
                }
                pending_estimate = None;
            }
            let woken = if realtime { waiter.wait_until(deadline) } else { waiter.wait() };
            match woken.map_err(|e| format!("wait: {e:?}"))? {
                Woken::Stop => return Ok(()),
                Woken::Deadline => break,
                Woken::Event(_) => {}
            }
        }
        let started = monotonic_ns();
        let time = laws::cycle_time(seq, dt);
        let mut flags = if got { 0 } else { command_flags::DEGRADED };
        if restored {
            flags |= command_flags::RESTORED;
            restored = false;
        }
        let (mut torque, upper, lower) = match trajectory.joint_reference(time) {
            Ok(reference) => {
                let input = ControlInput {
                    time,
                    state: child::joint_state(&sample),
                    reference,
                    uncertainty_estimate: estimate,
                    dt,
                };
                match controller.step(&input) {
                    Ok(out) => {
                        if out.rearmed {
                            flags |= command_flags::ENVELOPE_REARMED;
                        }
                        (out.torque.into(), out.band_high.into(), out.band_low.into())
                    }
                    // No torque from a failed step: NaN makes the gate hold at once instead of at its deadline.
                    Err(_) => ([f64::NAN; 3], [f64::NAN; 3], [f64::NAN; 3]),
                }
            }
            Err(_) => ([f64::NAN; 3], [f64::NAN; 3], [f64::NAN; 3]),
        };
        match faults.take(seq) {
            Some((FaultKind::Nan, _)) => torque[0] = f64::NAN,
            Some((FaultKind::Late, late_us)) => child::act_late(late_us),
            None => {}
        }
        let command = ControlCommand {
            header: Header::new(run_id, seq, tick_ns),
            torque,
            flags,
            estimate_seq,
            state_recv_ns: received.recv_ns,
            estimate_recv_ns,
            compute_ns: monotonic_ns().saturating_sub(started),
            upper_bound: upper,
            lower_bound: lower,
        };
        command_out.publish(&command).map_err(|e| err("publishing the command", &e))?;
        let n = controller.save(&mut values);
        values[n..n + 3].copy_from_slice(estimate.as_slice());
        values[n + 3] = estimate_seq as f64;
        let header = Header::new(run_id, seq, tick_ns);
        if let Ok(checkpoint) =
            Checkpoint::new(header, ProcessKind::Controller, CHECKPOINT_STATE, &values[..n + TAIL_LEN])
        {
            let _ = checkpoint_out.publish(&checkpoint);
        }
        // Faults come many cycles ahead of theirs: picked up here, after the command is out.
        faults.poll(&mut fault_in, ProcessKind::Controller);
    }
}
