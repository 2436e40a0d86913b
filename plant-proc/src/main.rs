//! `plant-proc`: the simulated arm (in deployment, the hardware interface).
//!
//! It is the clock of the chain (`stack_rt::task::run_clock_task`): at each tick t_k it publishes x_k with the
//! torque applied over k-1 and its source, then takes actuator command k if it came by the watchdog deadline
//! t_k + watchdog (lockstep: however long it takes). The drive watchdog ([`DriveWatchdog`], safety layer 2, the
//! gate's policy) decides what is applied, and the simulated arm takes the Euler step to x_(k+1).

use std::process::ExitCode;

use clap::Parser;
use control_core::arm::ArmModel;
use control_core::cycle::{PlantSnapshot, SnapshotLayout};
use control_core::plant::Plant;
use control_core::safety::{CommandSource, DriveWatchdog};
use control_core::with_joints;
use control_scenario::laws;
use control_scenario::prepared::PreparedReference;
use control_scenario::scenario::Scenario;
use ipc_types::{
    joint_array, joints_of, state_flags, ActuatorCommand, Header, PlantState, ProcessKind, ServiceNames, TopicSpec,
};
use nalgebra::SVector;
use stack_rt::child::{self, ChildArgs, ChildError};
use stack_rt::task::{self, ClockPlan, ClockTask, Task, Tick, DEFAULT_START_DELAY_NS};
use stack_rt::{monotonic_ns, Received, NS_PER_US};

#[derive(Debug, Parser)]
#[command(name = "plant-proc", about = "The arm as a process (launched by `supervisor run`)")]
struct Args {
    #[command(flatten)]
    child: ChildArgs,
    /// Realtime: CLOCK_MONOTONIC time of tick 0 (ns). Default: 20 ms from now, placed clear of the kernel's tick.
    #[arg(long)]
    start_ns: Option<u64>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let start_ns = args.start_ns;
    child::run_child(ProcessKind::Plant, args.child, load_scenario, |ctx, (scenario, reference)| {
        let period_ns = scenario.period_ns();
        // The deadlines must fit in the period (the supervisor checks it too; this plant may run alone).
        ctx.settings.validate(Some(period_ns / NS_PER_US)).map_err(|e| ctx.args.scenario_error(e))?;
        let plan = ClockPlan {
            period_ns,
            watchdog_ns: ctx.settings.watchdog_us * NS_PER_US,
            pre_wake_ns: ctx.settings.plant_pre_wake_us * NS_PER_US,
            first_tick_ns: start_ns.unwrap_or_else(|| {
                ctx.settings.grid_placement(period_ns).first_tick_ns(monotonic_ns() + DEFAULT_START_DELAY_NS)
            }),
            cycles: scenario.cycles,
        };
        with_joints!(scenario.n_joints, N => task::run_clock_task(ctx, SimulatedArm::<N>::new(&scenario, &reference)?, plan))
    })
}

/// The scenario and its reference, with x_0 checked, before anything of the run is created.
fn load_scenario(args: &ChildArgs) -> Result<(Scenario, PreparedReference), ChildError> {
    let scenario = args.load_scenario(|path| Scenario::from_file(path, None))?;
    let reference = PreparedReference::new(&scenario).map_err(|e| ChildError::config("initial state", e))?;
    Ok((scenario, reference))
}

/// The arm of the scenario, its drive watchdog, and what the next state reports of the last cycle.
struct SimulatedArm<const N: usize> {
    plant: Plant<ArmModel<N>, N>,
    watchdog: DriveWatchdog<ArmModel<N>, N>,
    /// The true lumped uncertainty over the last cycle.
    uncertainty: SVector<f64, N>,
    /// The receive stamp and seq of the last command that came.
    command_recv_ns: u64,
    command_seq: u64,
    /// The last cycle's actuator command came by the watchdog deadline.
    command_in_time: bool,
    dt: f64,
}

impl<const N: usize> SimulatedArm<N> {
    fn new(scenario: &Scenario, reference: &PreparedReference) -> Result<Self, ChildError> {
        let initial = reference.initial::<N>();
        Ok(Self {
            plant: laws::plant(scenario, initial),
            watchdog: laws::drive_watchdog(scenario),
            uncertainty: SVector::repeat(f64::NAN),
            command_recv_ns: 0,
            command_seq: 0,
            command_in_time: false,
            dt: scenario.dt,
        })
    }
}

impl<const N: usize> Task for SimulatedArm<N> {
    const PROCESS: ProcessKind = ProcessKind::Plant;
    const CHECKPOINT_VERSION: u32 = PlantSnapshot::<N>::VERSION;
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
        output.position[0] = f64::NAN;
    }

    fn save(&self, out: &mut [f64]) -> usize {
        let snapshot = PlantSnapshot {
            state: self.plant.state,
            applied: self.watchdog.applied,
            uncertainty: self.uncertainty,
            source: self.watchdog.applied_source,
            command_in_time: self.command_in_time,
        };
        snapshot.encode(out)
    }

    fn restore(&mut self, values: &[f64]) -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        let snapshot = PlantSnapshot::<N>::decode(values)?;
        self.plant.state = snapshot.state;
        self.watchdog.applied = snapshot.applied;
        self.watchdog.applied_source = snapshot.source;
        self.uncertainty = snapshot.uncertainty;
        self.command_in_time = snapshot.command_in_time;
        Ok(())
    }
}

/// What an actuator command asks the drive to apply. A source code this build does not know, or a command for
/// another number of joints, is an invalid command: its torque reads as NaN, so the watchdog holds instead of
/// applying it.
fn commanded<const N: usize>(value: &ActuatorCommand) -> (SVector<f64, N>, CommandSource) {
    match (CommandSource::try_from(value.source), joints_of::<N>(&value.torque, value.n_joints)) {
        (Ok(source), Some(torque)) => (SVector::from(torque), source),
        (source, _) => (SVector::repeat(f64::NAN), source.unwrap_or(CommandSource::HoldInvalid)),
    }
}

impl<const N: usize> ClockTask for SimulatedArm<N> {
    fn state(&mut self, tick: &Tick) -> PlantState {
        let mut flags = state_flags::SIMULATED;
        if self.watchdog.applied_source == CommandSource::PlantWatchdog {
            flags |= state_flags::WATCHDOG_HOLD;
        }
        if self.command_in_time {
            flags |= state_flags::COMMAND_IN_TIME;
        }
        PlantState {
            header: Header::default(),
            n_joints: N as u32,
            reserved: 0,
            position: joint_array(&self.plant.state.position.into()),
            velocity: joint_array(&self.plant.state.velocity.into()),
            applied_torque: joint_array(&self.watchdog.applied.into()),
            applied_source: self.watchdog.applied_source.code(),
            flags,
            sim_time: laws::cycle_time(tick.seq, self.dt),
            true_uncertainty: joint_array(&self.uncertainty.into()),
            tick_lateness_ns: tick.lateness_ns,
            command_recv_ns: self.command_recv_ns,
            command_seq: self.command_seq,
        }
    }

    fn apply(&mut self, tick: &Tick, command: Option<&Received<ActuatorCommand>>) -> Result<(), ChildError> {
        let command = command.map(|received| {
            let value = &received.value;
            self.command_recv_ns = received.recv_ns;
            self.command_seq = value.header.seq;
            commanded::<N>(value)
        });
        self.command_in_time = command.is_some();
        let (torque, _) = self.watchdog.apply(&self.plant.state, command);
        let time = laws::cycle_time(tick.seq, self.dt);
        let step = self
            .plant
            .step(&torque, time, self.dt)
            .map_err(|e| ChildError::role(format!("plant step {}", tick.seq), e))?;
        self.uncertainty = step.uncertainty;
        Ok(())
    }

    fn applied_source_name(&self) -> &'static str {
        self.watchdog.applied_source.name()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A command of an unknown source or of another arm is never applied: the drive's watchdog holds on it.
    #[test]
    fn an_invalid_actuator_command_is_held_on_not_applied() {
        let scenario = Scenario::preset("paper").expect("paper");
        let initial = laws::initial_state::<3>(&scenario).expect("initial state");
        let good = ActuatorCommand {
            header: Header::new(1, 0, 0),
            n_joints: 3,
            reserved: 0,
            torque: joint_array(&SVector::<f64, 3>::new(1.0, 2.0, 3.0).into()),
            source: CommandSource::Controller.code(),
        };
        let cases = [
            ("unknown source", ActuatorCommand { source: 99, ..good }, CommandSource::PlantWatchdog),
            ("zero source", ActuatorCommand { source: 0, ..good }, CommandSource::PlantWatchdog),
            ("another arm", ActuatorCommand { n_joints: 6, ..good }, CommandSource::PlantWatchdog),
            ("valid", good, CommandSource::Controller),
        ];
        for (label, command, expected) in cases {
            let mut watchdog = laws::drive_watchdog::<3>(&scenario);
            let (torque, source) = watchdog.apply(&initial, Some(commanded::<3>(&command)));
            assert_eq!(source, expected, "{label}");
            assert!(torque.iter().all(|v| v.is_finite()), "{label}: {torque:?}");
            if expected == CommandSource::PlantWatchdog {
                assert_ne!(torque, SVector::<f64, 3>::new(1.0, 2.0, 3.0), "{label}: the command's torque was applied");
            }
        }
    }
}
