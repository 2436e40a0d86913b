//! `observer-proc`: the lumped-uncertainty observer as a process.
//!
//! Wakes on each plant state x_k, advances the observer from k-1 to k with x_(k-1), x_k and the torque the plant
//! reports it applied over k-1 ([`ObserveStage`], the stage the offline runner calls too), and publishes
//! Delta_hat_k. Its life (ports, warm-up, resume, checkpoints, faults) is `stack_rt::task`'s.

use std::process::ExitCode;

use clap::Parser;
use control_core::cycle::{Continuity, ObserveStage, ObserverSnapshot, SnapshotLayout};
use control_core::state::JointState;
use control_core::with_joints;
use control_scenario::laws;
use control_scenario::prepared::PreparedReference;
use control_scenario::scenario::Scenario;
use ipc_types::{
    estimate_flags, joint_array, joints_of, Estimate, Header, PlantState, ProcessKind, ServiceNames, TopicSpec,
};
use nalgebra::SVector;
use stack_rt::child::{self, ChildArgs, ChildError};
use stack_rt::task::{self, CycleContext, StateTask, Task};
use stack_rt::{monotonic_ns, Received};

#[derive(Debug, Parser)]
#[command(name = "observer-proc", about = "The uncertainty observer as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
}

fn main() -> ExitCode {
    let args = Args::parse();
    child::run_child(
        ProcessKind::Observer,
        args.child,
        load_scenario,
        |ctx, (scenario, reference)| with_joints!(scenario.n_joints, N => task::run_state_task(ctx, Observer::<N>::new(&scenario, &reference)?)),
    )
}

/// The scenario and its reference, with x_0 checked, before anything of the run is created.
fn load_scenario(args: &ChildArgs) -> Result<(Scenario, PreparedReference), ChildError> {
    let scenario = args.load_scenario(|path| Scenario::from_file(path, None))?;
    let reference = PreparedReference::new(&scenario).map_err(|e| ChildError::config("initial state", e))?;
    Ok((scenario, reference))
}

struct Observer<const N: usize> {
    stage: ObserveStage<N>,
    initial: JointState<N>,
    dt: f64,
}

impl<const N: usize> Observer<N> {
    fn new(scenario: &Scenario, reference: &PreparedReference) -> Result<Self, ChildError> {
        let initial = reference.initial::<N>();
        let stage = ObserveStage::new(laws::observer(scenario, scenario.observer, &initial));
        Ok(Self { stage, initial, dt: scenario.dt })
    }
}

impl<const N: usize> Task for Observer<N> {
    const PROCESS: ProcessKind = ProcessKind::Observer;
    const CHECKPOINT_VERSION: u32 = ObserverSnapshot::<N>::VERSION;
    type Output = Estimate;

    fn output_topic(names: &ServiceNames) -> TopicSpec<Estimate> {
        names.estimate()
    }

    fn warm_up(&mut self) -> Estimate {
        self.stage.warm_up(&self.initial, self.dt);
        Estimate { header: Header::warmup(), ..Estimate::default() }
    }

    fn corrupt(output: &mut Estimate) {
        output.delta_hat[0] = f64::NAN;
    }

    fn save(&self, out: &mut [f64]) -> usize {
        self.stage.snapshot().encode(out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        Ok(self.stage.restore(&ObserverSnapshot::<N>::decode(values)?)?)
    }
}

impl<const N: usize> StateTask for Observer<N> {
    fn process(
        &mut self,
        cx: &mut CycleContext<'_>,
        received: &Received<PlantState>,
    ) -> Result<Option<Estimate>, ChildError> {
        let started = monotonic_ns();
        let sample = &received.value;
        let state = JointState::<N>::from_arrays(sample.joint_state());
        let applied =
            joints_of::<N>(&sample.applied_torque, sample.n_joints).map_or(SVector::repeat(f64::NAN), SVector::from);
        let observation = self.stage.observe(sample.header.seq, &state, &applied, self.dt);
        let mut flags = if cx.restored { estimate_flags::RESTORED } else { 0 };
        flags |= match observation.continuity {
            Continuity::Advanced => 0,
            Continuity::Initial => estimate_flags::INITIAL,
            Continuity::Gap => estimate_flags::STATE_GAP,
        };
        Ok(Some(Estimate {
            header: Header::new(sample.header.run_id, sample.header.seq, sample.header.cycle_start_ns),
            n_joints: N as u32,
            reserved: 0,
            delta_hat: joint_array(&observation.estimate.into()),
            flags,
            state_recv_ns: received.recv_ns,
            compute_ns: monotonic_ns().saturating_sub(started),
        }))
    }
}
