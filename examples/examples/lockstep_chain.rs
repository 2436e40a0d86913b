//! A lockstep chain in one process: plant, observer, controller and gate, each in its own thread with its own
//! iceoryx2 node, pass the stack's wire samples over stack-rt ports and run the paper's laws from control-core.
//!
//! plant --PlantState--> observer --Estimate--> controller --ControlCommand--> gate --ActuatorCommand--> plant
//!   (the controller and the gate read the PlantState too)
//!
//! Each role runs its stage of `control_core::cycle` (observe, control, the gate, the drive watchdog and the
//! plant step), the same functions the stack's processes and the offline runner call. No role keeps time: each
//! one blocks in its `Waiter` until its input for cycle k is there, so the chain runs as fast as the samples
//! travel. Then the same scenario runs in one loop (`control_scenario::sim::run_offline`) and the torques of the two
//! must agree bit for bit.
//!
//! `cargo run --release -p examples --example lockstep_chain -- --cycles 2000`

use std::sync::{Arc, Barrier};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use control_core::cycle::{self, ObserveStage};
use control_core::safety::{Candidate, CommandSource};
use control_core::state::JointState;
use control_scenario::laws;
use control_scenario::scenario::Scenario;
use control_scenario::sim::{run_offline, OfflineOptions};
use ipc_types::{
    joint_array, joints_of, ActuatorCommand, ControlCommand, Estimate, EventSpec, Header, PlantState, TopicSpec,
    WirePayload, MAX_JOINTS,
};
use nalgebra::SVector;
use stack_rt::{create_listener, create_node, monotonic_ns, Inlet, IpcNode, Isolation, Outlet, SeqGate, StopSignal};
use stack_rt::{Waiter, Woken, NS_PER_S};

const RUN_ID: u64 = 1;
/// Not a clock: only a guard, so that a broken chain fails instead of hanging.
const STALL_LIMIT_NS: u64 = 5 * NS_PER_S;

/// What the four roles share: the run's isolation and scenario, one stop signal (a failing role wakes the others
/// with it) and the start line (every subscriber exists before the plant sends cycle 0).
#[derive(Clone)]
struct Chain {
    isolation: Isolation,
    scenario: Scenario,
    stop: StopSignal,
    start: Arc<Barrier>,
}

/// The paper's arm: three joints.
const N: usize = 3;

/// x_k of a state sample.
fn joint_state(sample: &PlantState) -> JointState<N> {
    JointState::from_arrays(sample.joint_state())
}

/// A joint array of a sample as the arm's vector (NaN if the sample is of another arm).
fn joints(values: &[f64; MAX_JOINTS], n_joints: u32) -> SVector<f64, N> {
    joints_of::<N>(values, n_joints).map_or(SVector::repeat(f64::NAN), SVector::from)
}

/// `map_err` for any error that displays: "what: error".
fn why<E: std::fmt::Display>(what: &'static str) -> impl FnOnce(E) -> String {
    move |e| format!("{what}: {e}")
}

impl Chain {
    /// A node and a waiter woken by the given events (the role's inputs).
    fn node(&self, name: &str, inputs: &[EventSpec]) -> Result<(IpcNode, Waiter), String> {
        let node = create_node(&self.isolation.config(), name).map_err(why("node"))?;
        let mut waiter = Waiter::new(&self.stop).map_err(why("waiter"))?;
        for event in inputs {
            waiter.attach(create_listener(&node, event).map_err(why("listener"))?).map_err(why("listener"))?;
        }
        Ok((node, waiter))
    }

    /// Waits at the start line with the other roles (also when this role's setup failed, which stops them all).
    fn started<T>(&self, setup: Result<T, String>) -> Result<T, String> {
        self.start.wait();
        if setup.is_err() {
            self.stop.request_stop();
        }
        setup
    }
}

/// An inlet on `spec` that accepts this run's samples only.
fn inlet<T: WirePayload>(node: &IpcNode, spec: &TopicSpec<T>) -> Result<Inlet<T>, String> {
    Inlet::create(node, spec, SeqGate::new(RUN_ID)).map_err(|e| format!("{}: {e}", spec.name))
}

fn outlet<T: WirePayload>(node: &IpcNode, spec: &TopicSpec<T>) -> Result<Outlet<T>, String> {
    Outlet::create(node, spec).map_err(|e| format!("{}: {e}", spec.name))
}

/// The sample of cycle `seq` on `inlet`, waiting as long as it takes.
fn receive<T: WirePayload>(waiter: &mut Waiter, inlet: &mut Inlet<T>, seq: u64) -> Result<T, String> {
    loop {
        // Look in the queue before waiting: the waiter drains every listener it holds, so this topic's wake-up
        // may have been consumed while the role waited for another input.
        if let Some(received) = inlet.receive().map_err(|e| format!("receive: {e:?}"))? {
            let got = received.value.header().seq;
            return if got == seq { Ok(received.value) } else { Err(format!("cycle {seq} expected, {got} came")) };
        }
        match waiter.wait_until(monotonic_ns() + STALL_LIMIT_NS).map_err(why("wait"))? {
            Woken::Event(_) => {}
            Woken::Deadline => return Err(format!("no input for cycle {seq} in 5 s")),
            Woken::Stop => return Err("stopped by another role".into()),
        }
    }
}

/// x_k out, u_k in, the drive watchdog, one Euler step. Returns how long the cycles took.
fn plant(chain: &Chain) -> Result<Duration, String> {
    let (s, names) = (&chain.scenario, chain.isolation.service_names());
    let (_node, state_out, mut actuator_in, mut waiter) = chain.started((|| {
        let (node, waiter) = chain.node("plant", &[names.actuator().event])?;
        let state_out = outlet(&node, &names.state())?;
        let actuator_in = inlet(&node, &names.actuator())?;
        Ok((node, state_out, actuator_in, waiter))
    })())?;
    let mut plant = laws::plant(s, laws::initial_state::<N>(s).map_err(why("x_0"))?);
    // Without a deadline the watchdog never fires; it still checks each command against the limits.
    let mut watchdog = laws::drive_watchdog::<N>(s);
    let started = Instant::now();
    for seq in 0..s.cycles {
        let header = Header::new(RUN_ID, seq, 0);
        let state = PlantState {
            header,
            n_joints: N as u32,
            position: joint_array(&plant.state.position.into()),
            velocity: joint_array(&plant.state.velocity.into()),
            applied_torque: joint_array(&watchdog.applied.into()),
            applied_source: watchdog.applied_source.code(),
            ..Default::default()
        };
        state_out.publish(&state).map_err(why("publish state"))?;
        let command = receive(&mut waiter, &mut actuator_in, seq)?;
        let source = CommandSource::try_from(command.source).unwrap_or(CommandSource::HoldInvalid);
        let (torque, _) = watchdog.apply(&plant.state, Some((joints(&command.torque, command.n_joints), source)));
        plant.step(&torque, laws::cycle_time(seq, s.dt), s.dt).map_err(why("plant step"))?;
    }
    Ok(started.elapsed())
}

/// Delta_hat_k from x_(k-1), the torque applied over k-1 and x_k.
fn observer(chain: &Chain) -> Result<(), String> {
    let (s, names) = (&chain.scenario, chain.isolation.service_names());
    let (_node, mut state_in, estimate_out, mut waiter) = chain.started((|| {
        let (node, waiter) = chain.node("observer", &[names.state().event])?;
        let state_in = inlet(&node, &names.state())?;
        let estimate_out = outlet(&node, &names.estimate())?;
        Ok((node, state_in, estimate_out, waiter))
    })())?;
    let initial = laws::initial_state::<N>(s).map_err(why("x_0"))?;
    let mut stage = ObserveStage::new(laws::observer(s, s.observer, &initial));
    for seq in 0..s.cycles {
        let sample = receive(&mut waiter, &mut state_in, seq)?;
        let applied = joints(&sample.applied_torque, sample.n_joints);
        let estimate = stage.observe(seq, &joint_state(&sample), &applied, s.dt).estimate;
        let header = Header::new(RUN_ID, seq, 0);
        let delta_hat = joint_array(&estimate.into());
        estimate_out
            .publish(&Estimate { header, n_joints: N as u32, delta_hat, ..Default::default() })
            .map_err(why("publish"))?;
    }
    Ok(())
}

/// u_k from x_k, the reference at t_k and Delta_hat_k.
fn controller(chain: &Chain) -> Result<(), String> {
    let (s, names) = (&chain.scenario, chain.isolation.service_names());
    let (_node, mut state_in, mut estimate_in, command_out, mut waiter) = chain.started((|| {
        let (node, waiter) = chain.node("controller", &[names.state().event, names.estimate().event])?;
        let state_in = inlet(&node, &names.state())?;
        let estimate_in = inlet(&node, &names.estimate())?;
        let command_out = outlet(&node, &names.command())?;
        Ok((node, state_in, estimate_in, command_out, waiter))
    })())?;
    let mut stage = laws::control_stage::<N>(s).map_err(why("reference"))?;
    for seq in 0..s.cycles {
        let sample = receive(&mut waiter, &mut state_in, seq)?;
        let estimate = receive(&mut waiter, &mut estimate_in, seq)?;
        // After a hold the envelope re-arms; a failed step gives NaN, which the gate rejects in the same cycle.
        let applied = CommandSource::try_from(sample.applied_source).unwrap_or(CommandSource::Controller);
        let delta_hat = joints(&estimate.delta_hat, estimate.n_joints);
        let control = stage.control(seq, &joint_state(&sample), applied, Some(delta_hat));
        let torque = joint_array(&control.torque.into());
        let header = Header::new(RUN_ID, seq, 0);
        let command = ControlCommand { header, n_joints: N as u32, torque, estimate_seq: seq, ..Default::default() };
        command_out.publish(&command).map_err(why("publish"))?;
    }
    Ok(())
}

/// The actuator command: u_k if it is finite and within the limits, else the graded policy's fallback. Returns
/// every torque it sent.
fn gate(chain: &Chain) -> Result<Vec<[f64; MAX_JOINTS]>, String> {
    let (s, names) = (&chain.scenario, chain.isolation.service_names());
    let (_node, mut state_in, mut command_in, actuator_out, mut waiter) = chain.started((|| {
        let (node, waiter) = chain.node("gate", &[names.state().event, names.command().event])?;
        let state_in = inlet(&node, &names.state())?;
        let command_in = inlet(&node, &names.command())?;
        let actuator_out = outlet(&node, &names.actuator())?;
        Ok((node, state_in, command_in, actuator_out, waiter))
    })())?;
    let trajectory = laws::trajectory::<N>(s).map_err(why("reference"))?;
    let mut gate = laws::gate::<N>(s);
    let mut torques = Vec::with_capacity(s.cycles as usize);
    for seq in 0..s.cycles {
        let state = joint_state(&receive(&mut waiter, &mut state_in, seq)?);
        let command = receive(&mut waiter, &mut command_in, seq)?;
        let reference = cycle::reference(&trajectory, seq, s.dt).map_err(why("reference"))?;
        let candidate = Candidate::Arrived(joints(&command.torque, command.n_joints));
        let decision = gate.decide(&state, &(state.position - reference.position), candidate, false);
        let source = decision.source.code();
        let (header, torque) = (Header::new(RUN_ID, seq, 0), joint_array(&decision.torque.into()));
        let actuator = ActuatorCommand { header, n_joints: N as u32, reserved: 0, torque, source };
        actuator_out.publish(&actuator).map_err(why("publish"))?;
        torques.push(actuator.torque);
    }
    Ok(torques)
}

/// Runs `role` in its own thread; if it fails, the stop signal wakes the other roles.
fn spawn<T: Send + 'static>(chain: &Chain, role: fn(&Chain) -> Result<T, String>) -> JoinHandle<Result<T, String>> {
    let chain = chain.clone();
    thread::spawn(move || role(&chain).inspect_err(|_| chain.stop.request_stop()))
}

fn join<T>(role: JoinHandle<Result<T, String>>) -> Result<T, String> {
    role.join().map_err(|_| "a role panicked".to_string())?
}

fn run(cycles: u64) -> Result<(), String> {
    let paper = Scenario::preset("paper").map_err(why("scenario"))?;
    let scenario = paper.with_duration(cycles as f64 * paper.dt).map_err(why("scenario"))?;
    let isolation = Isolation::unique("chain").map_err(why("isolation"))?;
    // iceoryx2's node and service files go below a root folder of the run's own on /dev/shm, removed at the end.
    let root = stack_rt::run_root(isolation.run_tag());
    let isolation = isolation.in_run_root().map_err(why("isolation"))?;
    println!("run tag: {}", isolation.run_tag());
    let stop = StopSignal::new().map_err(why("stop signal"))?;
    let chain = Chain { isolation, scenario, stop, start: Arc::new(Barrier::new(4)) };
    let roles = (spawn(&chain, plant), spawn(&chain, observer), spawn(&chain, controller), spawn(&chain, gate));
    let (elapsed, observed, controlled, torques) = (join(roles.0), join(roles.1), join(roles.2), join(roles.3));
    // Every node is gone: remove iceoryx2's per-prefix management segment, so nothing is left in /dev/shm.
    let residue = stack_rt::remove_run_residue(&chain.isolation.config());
    let _ = std::fs::remove_dir_all(&root);
    residue.map_err(why("cleanup"))?;
    let (elapsed, torques) = (elapsed?, torques?);
    observed?;
    controlled?;
    let cycles = chain.scenario.cycles;
    println!(
        "chain: {cycles} cycles in {:.3} s, {:.0} cycles/s",
        elapsed.as_secs_f64(),
        cycles as f64 / elapsed.as_secs_f64()
    );

    let offline =
        run_offline(&chain.scenario, &OfflineOptions { shadow: None, faults: Vec::new() }).map_err(why("offline"))?;
    let bits = |t: &[f64]| t.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let differs = (0..offline.records.len().max(torques.len())).find(|&k| {
        let chained = torques.get(k).map(|t| bits(t));
        chained != offline.records.get(k).map(|r| bits(r.torque.as_slice()))
    });
    println!("bit-identical: {}", if differs.is_none() { "yes" } else { "no" });
    match differs {
        None => Ok(()),
        Some(k) => Err(format!(
            "the torques differ from cycle {k} on ({} chain, {} offline cycles)",
            torques.len(),
            offline.records.len()
        )),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let cycles = match args.as_slice() {
        [] => Some(2000),
        [flag, n] if flag == "--cycles" => n.parse::<u64>().ok().filter(|&n| n > 0),
        _ => None,
    };
    let Some(cycles) = cycles else {
        eprintln!("lockstep_chain: bad arguments {args:?}\nusage: lockstep_chain [--cycles N] (N at least 1)");
        std::process::exit(2);
    };
    if let Err(message) = run(cycles) {
        eprintln!("lockstep_chain: {message}");
        std::process::exit(1);
    }
}
