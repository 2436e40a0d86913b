//! The plant's iceoryx2 ports, all created before the loop.

use ipc_types::{ActuatorCommand, Checkpoint, FaultCommand, PlantState, ProcessKind};
use stack_rt::child::ChildContext;
use stack_rt::{create_listener, Inlet, Outlet, SeqGate, Waiter};

pub struct Ports {
    pub state: Outlet<PlantState>,
    pub checkpoint: Outlet<Checkpoint>,
    pub actuator: Inlet<ActuatorCommand>,
    pub fault: Inlet<FaultCommand>,
    pub waiter: Waiter,
    /// Commands that arrived for a cycle already closed by the watchdog.
    pub late_commands: u64,
}

impl Ports {
    pub fn create(ctx: &ChildContext) -> Result<Self, String> {
        let names = &ctx.names;
        let node = &ctx.node;
        let run_id = ctx.args.run_id;
        let err = |what: &str, e: &dyn std::fmt::Display| format!("{what}: {e}");
        let state = Outlet::create(node, &names.state()).map_err(|e| err("state topic", &e))?;
        let checkpoint =
            Outlet::create(node, &names.checkpoint(ProcessKind::Plant)).map_err(|e| err("checkpoint topic", &e))?;
        let actuator =
            Inlet::create(node, &names.actuator(), SeqGate::new(run_id)).map_err(|e| err("actuator topic", &e))?;
        let fault = Inlet::create(node, &names.fault(), SeqGate::new(run_id)).map_err(|e| err("fault topic", &e))?;
        let mut waiter = Waiter::new(&ctx.stop).map_err(|e| format!("waiter: {e:?}"))?;
        let listener = create_listener(node, &names.actuator().event).map_err(|e| err("actuator event", &e))?;
        waiter.attach(listener).map_err(|e| format!("waiter: {e:?}"))?;
        Ok(Self { state, checkpoint, actuator, fault, waiter, late_commands: 0 })
    }
}
