//! `controller-proc`: APPTMC (or a baseline) as a process.
//!
//! Wakes on each plant state x_k and waits for Delta_hat_k until its own deadline (t_k + controller_wait in
//! realtime; for as long as it takes in lockstep), then runs [`ControlStage`] (the stage the offline runner calls
//! too): after a hold the law re-arms its envelope; without a fresh estimate it runs on the last one and the
//! command is flagged degraded; a failed step sends NaN, which the gate holds on in the same cycle. Its life
//! (ports, warm-up, resume, checkpoints, faults) is `stack_rt::task`'s.

use std::process::ExitCode;

use clap::Parser;
use control_core::cycle::{ControlStage, ControllerSnapshot, SnapshotLayout};
use control_core::metrics::{FLAG_CONTROLLER_ERROR, FLAG_DEGRADED, FLAG_REARMED};
use control_core::safety::CommandSource;
use control_core::state::JointState;
use control_core::with_joints;
use control_scenario::laws;
use control_scenario::prepared::PreparedReference;
use control_scenario::scenario::Scenario;
use ipc_types::{
    command_flags, ControlCommand, Estimate, EventSpec, Header, PlantState, ProcessKind, ServiceNames, TopicSpec,
};
use ipc_types::{joint_array, joints_of};
use nalgebra::SVector;
use stack_rt::child::{self, ChildArgs, ChildContext, ChildError, Mode};
use stack_rt::task::{self, CycleContext, StateTask, Task};
use stack_rt::{monotonic_ns, Inlet, Received, Woken, NS_PER_US};

#[derive(Debug, Parser)]
#[command(name = "controller-proc", about = "The tracking controller as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    child::run_child(
        ProcessKind::Controller,
        args.child,
        load_scenario,
        |ctx, (scenario, reference)| with_joints!(scenario.n_joints, N => task::run_state_task(ctx, Controller::<N>::new(ctx, &scenario, &reference)?)),
    )
}

/// The scenario and its reference, with x_0 checked, before anything of the run is created.
fn load_scenario(args: &ChildArgs) -> Result<(Scenario, PreparedReference), ChildError> {
    let scenario = args.load_scenario(|path| Scenario::from_file(path, None))?;
    let reference = PreparedReference::new(&scenario).map_err(|e| ChildError::config("initial state", e))?;
    Ok((scenario, reference))
}

struct Controller<const N: usize> {
    stage: ControlStage<N>,
    estimate_in: Inlet<Estimate>,
    /// The newest estimate received and not yet used, with its receive stamp.
    pending_estimate: Option<(Estimate, u64)>,
    initial: JointState<N>,
    run_id: u64,
    wait_ns: u64,
}

impl<const N: usize> Controller<N> {
    fn new(ctx: &ChildContext, scenario: &Scenario, reference: &PreparedReference) -> Result<Self, ChildError> {
        Ok(Self {
            stage: laws::control_stage_on(scenario, reference.reference::<N>()),
            estimate_in: ctx.inlet("estimate topic", &ctx.names.estimate(), 0)?,
            pending_estimate: None,
            initial: reference.initial::<N>(),
            run_id: ctx.args.run_id,
            wait_ns: ctx.settings.controller_wait_us * NS_PER_US,
        })
    }

    fn drain_estimates(&mut self) -> Result<(), ChildError> {
        while let Some(r) =
            self.estimate_in.receive().map_err(|source| ChildError::Receive { what: "an estimate", source })?
        {
            self.pending_estimate = Some((r.value, r.recv_ns));
        }
        Ok(())
    }

    /// Delta_hat_k and its receive stamp, waiting for it until `deadline_ns` (`u64::MAX`: however long it
    /// takes). `Ok(None)` on stop; `Ok(Some(None))` if it did not come.
    #[allow(clippy::type_complexity)]
    fn wait_for_estimate(
        &mut self,
        waiter: &mut stack_rt::Waiter,
        seq: u64,
        deadline_ns: u64,
    ) -> Result<Option<Option<(SVector<f64, N>, u64)>>, ChildError> {
        loop {
            self.drain_estimates()?;
            if let Some((estimate, recv_ns)) = self.pending_estimate {
                if estimate.header.seq == seq {
                    self.pending_estimate = None;
                    // An estimate of another number of joints is no estimate: the law runs degraded.
                    let delta_hat = joints_of::<N>(&estimate.delta_hat, estimate.n_joints)
                        .map_or(SVector::repeat(f64::NAN), SVector::from);
                    return Ok(Some(Some((delta_hat, recv_ns))));
                }
                if estimate.header.seq > seq {
                    return Ok(Some(None));
                }
                self.pending_estimate = None;
            }
            let woken = if deadline_ns == u64::MAX { waiter.wait()? } else { waiter.wait_until(deadline_ns)? };
            match woken {
                Woken::Stop => return Ok(None),
                Woken::Deadline => return Ok(Some(None)),
                Woken::Event(_) => {}
            }
        }
    }
}

impl<const N: usize> Task for Controller<N> {
    const PROCESS: ProcessKind = ProcessKind::Controller;
    const CHECKPOINT_VERSION: u32 = ControllerSnapshot::<N>::VERSION;
    type Output = ControlCommand;

    fn output_topic(names: &ServiceNames) -> TopicSpec<ControlCommand> {
        names.command()
    }

    fn warm_up(&mut self) -> ControlCommand {
        self.stage.warm_up(&self.initial);
        // The observer's warm-up estimate, if it came first, maps its segment here.
        let _ = self.drain_estimates();
        ControlCommand { header: Header::warmup(), ..ControlCommand::default() }
    }

    fn corrupt(output: &mut ControlCommand) {
        output.torque[0] = f64::NAN;
    }

    fn save(&self, out: &mut [f64]) -> usize {
        self.stage.snapshot().encode(out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        Ok(self.stage.restore(&ControllerSnapshot::<N>::decode(values)?)?)
    }
}

impl<const N: usize> StateTask for Controller<N> {
    fn extra_events(names: &ServiceNames) -> Vec<EventSpec> {
        vec![names.estimate().event]
    }

    fn resume_at(&mut self, first_seq: u64) {
        self.estimate_in.gate_mut().restart_at(first_seq);
    }

    fn idle(&mut self) -> Result<(), ChildError> {
        self.drain_estimates()
    }

    fn process(
        &mut self,
        cx: &mut CycleContext<'_>,
        received: &Received<PlantState>,
    ) -> Result<Option<ControlCommand>, ChildError> {
        let sample = &received.value;
        let (seq, tick_ns) = (sample.header.seq, sample.header.cycle_start_ns);
        // Delta_hat_k: waited for until the deadline, then the law goes on with the last one (degraded).
        let deadline = if cx.mode == Mode::Realtime { tick_ns + self.wait_ns } else { u64::MAX };
        let Some(estimate) = self.wait_for_estimate(cx.waiter, seq, deadline)? else { return Ok(None) };
        let started = monotonic_ns();
        let state = JointState::<N>::from_arrays(sample.joint_state());
        // An unknown source code is no hold: the law does not re-arm on it.
        let applied_source = CommandSource::try_from(sample.applied_source).unwrap_or(CommandSource::Controller);
        let control = self.stage.control(seq, &state, applied_source, estimate.map(|(e, _)| e));
        let mut flags = if cx.restored { command_flags::RESTORED } else { 0 };
        for (ours, wire) in [
            (FLAG_DEGRADED, command_flags::DEGRADED),
            (FLAG_REARMED, command_flags::ENVELOPE_REARMED),
            (FLAG_CONTROLLER_ERROR, command_flags::STEP_FAILED),
        ] {
            if control.flags & ours != 0 {
                flags |= wire;
            }
        }
        Ok(Some(ControlCommand {
            header: Header::new(self.run_id, seq, tick_ns),
            n_joints: N as u32,
            reserved: 0,
            torque: joint_array(&control.torque.into()),
            flags,
            estimate_seq: self.stage.estimate_seq(),
            state_recv_ns: received.recv_ns,
            estimate_recv_ns: estimate
                .filter(|(e, _)| e.iter().all(|v| v.is_finite()))
                .map_or(0, |(_, recv_ns)| recv_ns),
            compute_ns: monotonic_ns().saturating_sub(started),
            upper_bound: joint_array(&control.band_high.into()),
            lower_bound: joint_array(&control.band_low.into()),
        }))
    }
}
