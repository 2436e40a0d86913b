//! `observer-proc`: the lumped-uncertainty observer as a process.
//!
//! Wakes on each plant state x_k, advances the observer from k-1 to k with x_(k-1), x_k and the torque the plant
//! reports it applied over k-1 ([`ObserveStage`], the stage the offline runner calls too), and publishes
//! Delta_hat_k. Its life (ports, warm-up, resume, checkpoints, faults) is `stack_rt::task`'s.

use std::process::ExitCode;

use clap::Parser;
use control_core::cycle::{Continuity, ObserveStage, ObserverSnapshot, SnapshotLayout};
use control_core::laws::{self, AnyObserver};
use control_core::scenario::Scenario;
use control_core::state::JointState;
use ipc_types::{estimate_flags, Estimate, Header, PlantState, ProcessKind, ServiceNames, TopicSpec};
use nalgebra::Vector3;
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
    child::run_child(ProcessKind::Observer, args.child, Observer::new, task::run_state_task)
}

struct Observer {
    stage: ObserveStage,
    initial: JointState<3>,
    dt: f64,
}

impl Observer {
    fn new(args: &ChildArgs) -> Result<Self, ChildError> {
        let scenario = args.load_scenario(|path| Scenario::from_file(path, None))?;
        let initial = laws::initial_state(&scenario).map_err(|e| ChildError::config("initial state", e))?;
        let stage = ObserveStage::new(AnyObserver::new(&scenario, scenario.observer, &initial));
        Ok(Self { stage, initial, dt: scenario.dt })
    }
}

impl Task for Observer {
    const PROCESS: ProcessKind = ProcessKind::Observer;
    const CHECKPOINT_VERSION: u32 = ObserverSnapshot::VERSION;
    type Output = Estimate;

    fn output_topic(names: &ServiceNames) -> TopicSpec<Estimate> {
        names.estimate()
    }

    fn warm_up(&mut self) -> Estimate {
        self.stage.warm_up(&self.initial, self.dt);
        Estimate { header: Header::warmup(), ..Estimate::default() }
    }

    fn corrupt(output: &mut Estimate) {
        let mut delta_hat = Vector3::from(output.delta_hat);
        control_core::cycle::corrupt(&mut delta_hat);
        output.delta_hat = delta_hat.into();
    }

    fn save(&self, out: &mut [f64]) -> usize {
        self.stage.snapshot().encode(out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        Ok(self.stage.restore(&ObserverSnapshot::decode(values)?)?)
    }
}

impl StateTask for Observer {
    fn process(
        &mut self,
        cx: &mut CycleContext<'_>,
        received: &Received<PlantState>,
    ) -> Result<Option<Estimate>, ChildError> {
        let started = monotonic_ns();
        let sample = &received.value;
        let state = JointState { position: sample.position.into(), velocity: sample.velocity.into() };
        let observation = self.stage.observe(sample.header.seq, &state, &sample.applied_torque.into(), self.dt);
        let mut flags = if cx.restored { estimate_flags::RESTORED } else { 0 };
        flags |= match observation.continuity {
            Continuity::Advanced => 0,
            Continuity::Initial => estimate_flags::INITIAL,
            Continuity::Gap => estimate_flags::STATE_GAP,
        };
        Ok(Some(Estimate {
            header: Header::new(sample.header.run_id, sample.header.seq, sample.header.cycle_start_ns),
            delta_hat: observation.estimate.into(),
            flags,
            state_recv_ns: received.recv_ns,
            compute_ns: monotonic_ns().saturating_sub(started),
        }))
    }
}
