//! `observer-proc`: the lumped-uncertainty observer as a process.
//!
//! Wakes on each plant state x_k, advances the observer from k-1 to k with x_(k-1), x_k and the torque the plant
//! reports it applied over k-1 (so the chain reproduces the single-process order exactly), publishes Delta_hat_k
//! and a checkpoint of its full state.

use std::process::ExitCode;

use clap::Parser;
use control_core::laws::{self, AnyObserver};
use control_core::observer::UncertaintyObserver;
use control_core::state::JointState;
use ipc_types::{estimate_flags, state_flags, Checkpoint, Estimate, FaultKind, Header, PlantState, ProcessKind};
use nalgebra::Vector3;
use stack_rt::child::{self, ChildArgs, ChildContext, FaultSchedule, CHECKPOINT_STATE};
use stack_rt::{monotonic_ns, Inlet, Outlet, SeqGate, Woken};

#[derive(Debug, Parser)]
#[command(name = "observer-proc", about = "The uncertainty observer as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    child::run_child(ProcessKind::Observer, args.child, |ctx| run(ctx))
}

/// Values in the observer's checkpoint after its own: x_(k) (6) and a marker that one is present (1).
const TAIL_LEN: usize = 7;

fn run(ctx: &ChildContext) -> Result<(), String> {
    let scenario = &ctx.scenario;
    let run_id = ctx.args.run_id;
    let names = &ctx.names;
    let node = &ctx.node;
    let err = |what: &str, e: &dyn std::fmt::Display| format!("{what}: {e}");
    let estimate_out = Outlet::<Estimate>::create(node, &names.estimate()).map_err(|e| err("estimate topic", &e))?;
    let ports = ctx.common_ports(ProcessKind::Observer, &[names.state().event])?;
    let (checkpoint_out, mut fault_in, mut waiter) = (ports.checkpoint, ports.fault, ports.waiter);

    let initial = laws::initial_state(scenario).map_err(|e| format!("initial state: {e}"))?;
    let mut observer = AnyObserver::new(scenario, scenario.observer, &initial);
    let mut previous: Option<(u64, JointState<3>)> = None;
    let mut first_seq = 0;
    let mut restored = false;
    if ctx.args.resume {
        let checkpoint = child::wait_for_restore(ctx, ProcessKind::Observer)?;
        let values = checkpoint.values();
        let split = values.len().checked_sub(TAIL_LEN).ok_or("observer checkpoint too short")?;
        observer.restore(&values[..split]).map_err(|e| format!("observer checkpoint: {e}"))?;
        let tail = &values[split..];
        if tail[6] != 0.0 {
            let state = JointState {
                position: Vector3::new(tail[0], tail[1], tail[2]),
                velocity: Vector3::new(tail[3], tail[4], tail[5]),
            };
            previous = Some((checkpoint.header.seq, state));
        }
        first_seq = checkpoint.header.seq + 1;
        restored = true;
    }
    let mut state_in = Inlet::<PlantState>::create(node, &names.state(), SeqGate::starting_at(run_id, first_seq))
        .map_err(|e| err("state topic", &e))?;
    // Warm-up off the clock: one update on a copy, and the ports' connections made, so cycle 0 is an ordinary cycle.
    let mut warm = observer;
    let _ = warm.update(&initial, &Vector3::zeros(), &initial, scenario.dt);
    let _ = estimate_out.update_connections();
    let _ = checkpoint_out.update_connections();
    child::announce_ready(&checkpoint_out, ProcessKind::Observer, run_id)?;
    let mut faults = FaultSchedule::default();
    let mut values = [0.0f64; ipc_types::CHECKPOINT_CAPACITY];
    let dt = scenario.dt;
    loop {
        let received = state_in.receive_latest().map_err(|e| err("state topic", &e))?;
        if state_in.take_warmup() {
            // The chain's warm-up, 3 ms before tick 0: an update on a copy brings the code and data back into the
            // caches now, not in cycle 1 (the first real update once cost 5-6 us against 1 us).
            let mut warm = observer;
            let _ = warm.update(&initial, &Vector3::zeros(), &initial, dt);
            let template =
                Estimate { header: Header::warmup(), delta_hat: [0.0; 3], flags: 0, state_recv_ns: 0, compute_ns: 0 };
            estimate_out.publish_warmup(&template).map_err(|e| err("warm-up estimate", &e))?;
        }
        let Some(received) = received else {
            // Until the first state, poll every millisecond: a subscriber maps a new publisher's segment on its
            // first receive, and that should happen before cycle 0, not in it.
            let woken = if state_in.gate().last_seq().is_none() {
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
        let started = monotonic_ns();
        let seq = sample.header.seq;
        let current = child::joint_state(&sample);
        let mut flags = if restored { estimate_flags::RESTORED } else { 0 };
        restored = false;
        match previous {
            Some((previous_seq, before)) if previous_seq + 1 == seq => {
                // A failed update (non-finite input) keeps the last estimate, as the offline runner does.
                let _ = observer.update(&before, &Vector3::from(sample.applied_torque), &current, dt);
            }
            None if seq == 0 => flags |= estimate_flags::INITIAL,
            _ => flags |= estimate_flags::STATE_GAP,
        }
        if current.is_finite() {
            previous = Some((seq, current));
        }
        let mut delta_hat: [f64; 3] = observer.estimate().into();
        match faults.take(seq) {
            Some((FaultKind::Nan, _)) => delta_hat[0] = f64::NAN,
            Some((FaultKind::Late, late_us)) => child::act_late(late_us),
            None => {}
        }
        let estimate = Estimate {
            header: Header::new(run_id, seq, sample.header.cycle_start_ns),
            delta_hat,
            flags,
            state_recv_ns: received.recv_ns,
            compute_ns: monotonic_ns().saturating_sub(started),
        };
        estimate_out.publish(&estimate).map_err(|e| err("publishing the estimate", &e))?;
        let n = observer.save(&mut values);
        if let Some((_, state)) = previous {
            values[n..n + 3].copy_from_slice(state.position.as_slice());
            values[n + 3..n + 6].copy_from_slice(state.velocity.as_slice());
            values[n + 6] = 1.0;
        }
        let header = Header::new(run_id, seq, sample.header.cycle_start_ns);
        if let Ok(checkpoint) =
            Checkpoint::new(header, ProcessKind::Observer, CHECKPOINT_STATE, &values[..n + TAIL_LEN])
        {
            let _ = checkpoint_out.publish(&checkpoint);
        }
        // Faults come many cycles ahead of theirs: picked up here, after the estimate is out.
        faults.poll(&mut fault_in, ProcessKind::Observer);
    }
}
