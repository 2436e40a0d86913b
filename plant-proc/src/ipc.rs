//! The plant's iceoryx2 ports, all created before the loop.

use ipc_types::{ActuatorCommand, Checkpoint, FaultCommand, PlantState, ProcessKind};
use stack_rt::child::{ChildContext, CommonPorts};
use stack_rt::{monotonic_ns, Inlet, Outlet, SeqGate, Waiter, Woken};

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
        let actuator =
            Inlet::create(node, &names.actuator(), SeqGate::new(run_id)).map_err(|e| err("actuator topic", &e))?;
        let CommonPorts { checkpoint, fault, waiter } =
            ctx.common_ports(ProcessKind::Plant, &[names.actuator().event])?;
        Ok(Self { state, checkpoint, actuator, fault, waiter, late_commands: 0 })
    }
}

impl Ports {
    /// Sends one warm-up state down the chain (`template` with a warm-up header) and waits, until `until_ns`,
    /// for the gate's warm-up command: every path of a cycle has then been used once (segments mapped, notifiers
    /// connected) before tick 0. Returns whether the answer came; a run goes on without it. `Ok(None)` on stop.
    pub fn warm_up(&mut self, template: &PlantState, until_ns: u64) -> Result<Option<bool>, String> {
        self.state.publish_warmup(template).map_err(|e| format!("warm-up state: {e}"))?;
        let until = until_ns.max(monotonic_ns());
        loop {
            while self.actuator.receive().map_err(|e| format!("actuator: {e}"))?.is_some() {
                // No command is due before the first state: one that comes is late by definition.
                self.late_commands += 1;
            }
            if self.actuator.take_warmup() {
                return Ok(Some(true));
            }
            match self.waiter.wait_until(until).map_err(|e| format!("wait: {e:?}"))? {
                Woken::Event(_) => {}
                Woken::Deadline => return Ok(Some(false)),
                Woken::Stop => return Ok(None),
            }
        }
    }
}
