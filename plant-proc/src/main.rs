//! `plant-proc`: the simulated arm (in deployment, the hardware interface).
//!
//! It is the clock of the chain (`stack_rt::task::run_clock_task`): at each tick t_k it publishes x_k with the
//! torque applied over k-1 and its source, then takes actuator command k if it came by the watchdog deadline
//! t_k + watchdog (lockstep: however long it takes). The drive watchdog ([`DriveWatchdog`], safety layer 2, the
//! gate's policy) decides what is applied, and the simulated arm takes the Euler step to x_(k+1).

use std::process::ExitCode;

use clap::Parser;
use control_core::cycle::{PlantSnapshot, SnapshotLayout};
use control_core::laws;
use control_core::model::arm3::Arm3;
use control_core::plant::Plant;
use control_core::safety::{CommandSource, DriveWatchdog};
use control_core::scenario::Scenario;
use ipc_types::{state_flags, ActuatorCommand, Header, PlantState, ProcessKind, ServiceNames, TopicSpec};
use nalgebra::Vector3;
use stack_rt::child::{self, ChildArgs, ChildError};
use stack_rt::task::{self, ClockPlan, ClockTask, Task, Tick, DEFAULT_START_DELAY_NS};
use stack_rt::{monotonic_ns, Received, NS_PER_US};

#[derive(Debug, Parser)]
#[command(name = "plant-proc", about = "The arm as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
    /// Realtime: CLOCK_MONOTONIC time of tick 0 (ns). Default: 20 ms from now.
    #[arg(long)]
    start_ns: Option<u64>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let start_ns = args.start_ns;
    child::run_child(ProcessKind::Plant, args.child, SimulatedArm::new, |ctx, (arm, scenario)| {
        let period_ns = (scenario.dt * 1e9).round() as u64;
        // The deadlines must fit in the period (the supervisor checks it too; this plant may run alone).
        ctx.settings.validate(Some(period_ns / NS_PER_US)).map_err(|e| ctx.args.scenario_error(e))?;
        let plan = ClockPlan {
            period_ns,
            watchdog_ns: ctx.settings.watchdog_us * NS_PER_US,
            pre_wake_ns: ctx.settings.plant_pre_wake_us * NS_PER_US,
            first_tick_ns: start_ns.unwrap_or_else(|| monotonic_ns() + DEFAULT_START_DELAY_NS),
            cycles: scenario.cycles,
        };
        task::run_clock_task(ctx, arm, plan)
    })
}

/// The arm of the scenario, its drive watchdog, and what the next state reports of the last cycle.
struct SimulatedArm {
    plant: Plant<Arm3, 3>,
    watchdog: DriveWatchdog<Arm3, 3>,
    /// The true lumped uncertainty over the last cycle.
    uncertainty: Vector3<f64>,
    /// The receive stamp and seq of the last command that came.
    command_recv_ns: u64,
    command_seq: u64,
    dt: f64,
}

impl SimulatedArm {
    fn new(args: &ChildArgs) -> Result<(Self, Scenario), ChildError> {
        let scenario = args.load_scenario(|path| Scenario::from_file(path, None))?;
        let initial = laws::initial_state(&scenario).map_err(|e| ChildError::config("initial state", e))?;
        let arm = Self {
            plant: laws::plant(&scenario, initial),
            watchdog: DriveWatchdog::new(laws::hold_law(&scenario), scenario.torque_limit, scenario.policy),
            uncertainty: Vector3::repeat(f64::NAN),
            command_recv_ns: 0,
            command_seq: 0,
            dt: scenario.dt,
        };
        Ok((arm, scenario))
    }
}

impl Task for SimulatedArm {
    const PROCESS: ProcessKind = ProcessKind::Plant;
    const CHECKPOINT_VERSION: u32 = PlantSnapshot::VERSION;
    type Output = PlantState;

    fn output_topic(names: &ServiceNames) -> TopicSpec<PlantState> {
        names.state()
    }

    fn warm_up(&mut self) -> PlantState {
        // One step of a copy, with the hold law's torque.
        let (mut plant, mut watchdog) = (self.plant, self.watchdog);
        let (torque, _) = watchdog.apply(&plant.state, None);
        let _ = plant.step(&torque, 0.0, self.dt);
        PlantState { header: Header::warmup(), ..self.state(&Tick { seq: 0, tick_ns: 0, lateness_ns: 0, flags: 0 }) }
    }

    fn corrupt(output: &mut PlantState) {
        let mut position = Vector3::from(output.position);
        control_core::cycle::corrupt(&mut position);
        output.position = position.into();
    }

    fn save(&self, out: &mut [f64]) -> usize {
        let snapshot = PlantSnapshot {
            state: self.plant.state,
            applied: self.watchdog.applied,
            uncertainty: self.uncertainty,
            source: self.watchdog.applied_source,
        };
        snapshot.encode(out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        let snapshot = PlantSnapshot::decode(values)?;
        self.plant.state = snapshot.state;
        self.watchdog.applied = snapshot.applied;
        self.watchdog.applied_source = snapshot.source;
        self.uncertainty = snapshot.uncertainty;
        Ok(())
    }
}

impl ClockTask for SimulatedArm {
    fn state(&mut self, tick: &Tick) -> PlantState {
        let mut flags = state_flags::SIMULATED;
        if self.watchdog.applied_source == CommandSource::PlantWatchdog {
            flags |= state_flags::WATCHDOG_HOLD;
        }
        PlantState {
            header: Header::default(),
            position: self.plant.state.position.into(),
            velocity: self.plant.state.velocity.into(),
            applied_torque: self.watchdog.applied.into(),
            applied_source: self.watchdog.applied_source.code(),
            flags,
            sim_time: laws::cycle_time(tick.seq, self.dt),
            true_uncertainty: self.uncertainty.into(),
            tick_lateness_ns: tick.lateness_ns,
            command_recv_ns: self.command_recv_ns,
            command_seq: self.command_seq,
        }
    }

    fn apply(&mut self, tick: &Tick, command: Option<&Received<ActuatorCommand>>) -> Result<(), ChildError> {
        let command = command.map(|received| {
            self.command_recv_ns = received.recv_ns;
            self.command_seq = received.value.header.seq;
            // A source code this build does not know is an invalid command: the watchdog holds on it.
            let source = CommandSource::try_from(received.value.source).unwrap_or(CommandSource::HoldInvalid);
            (Vector3::from(received.value.torque), source)
        });
        let (torque, _) = self.watchdog.apply(&self.plant.state, command);
        let time = laws::cycle_time(tick.seq, self.dt);
        let step = self
            .plant
            .step(&torque, time, self.dt)
            .map_err(|e| ChildError::role(format!("plant step {}", tick.seq), e))?;
        self.uncertainty = step.uncertainty;
        Ok(())
    }
}
