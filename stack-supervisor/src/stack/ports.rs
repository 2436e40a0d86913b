//! The supervisor's ports, the children's checkpoints, and the hand-over of a checkpoint to a restarted child.

use std::sync::atomic::Ordering;

use ipc_types::{
    ActuatorCommand, Checkpoint, ControlCommand, Estimate, FaultCommand, Header, PlantState, ProcessKind, Trust,
};
use stack_rt::child::{is_state_checkpoint, Resumed, CHECKPOINT_READY};
use stack_rt::{
    create_listener, Inlet, Outlet, PortCreateError, PublisherFilter, SeqGate, StopSignal, Waiter, WaiterError,
};

use super::children::process_exists;
use super::shared::{child_index, Shared, CHILDREN};

/// The supervisor's ports.
pub(super) struct Ports {
    pub(super) state: Inlet<PlantState>,
    pub(super) estimate: Inlet<Estimate>,
    pub(super) command: Inlet<ControlCommand>,
    pub(super) actuator: Outlet<ActuatorCommand>,
    pub(super) fault: Outlet<FaultCommand>,
    pub(super) checkpoints: [Inlet<Checkpoint>; 3],
    pub(super) restores: [Outlet<Checkpoint>; 3],
    /// The external processes adopted, to every process (sent only when a role is external).
    pub(super) trust: Outlet<Trust>,
    pub(super) waiter: Waiter,
    run_id: u64,
}

/// Why the supervisor's ports could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PortsError {
    #[error("{what}: {source}")]
    Port {
        what: &'static str,
        #[source]
        source: PortCreateError,
    },
    #[error("waiter: {0}")]
    Waiter(#[from] WaiterError),
}

fn port_err(what: &'static str) -> impl Fn(PortCreateError) -> PortsError {
    move |source| PortsError::Port { what, source }
}

impl Ports {
    pub(super) fn create(
        node: &stack_rt::IpcNode,
        names: &ipc_types::ServiceNames,
        run_id: u64,
        grid_period_ns: Option<u64>,
        external: [bool; 3],
        stop: &StopSignal,
    ) -> Result<Self, PortsError> {
        // The per-cycle topics' seqs follow the plant's grid; a checkpoint's seq 0 is a ready announcement.
        let gate = || grid_period_ns.map_or(SeqGate::new(run_id), |period| SeqGate::new(run_id).on_grid(period));
        // An external role's checkpoint topic takes every publisher: its ready announcement is how the process is
        // adopted (`CheckpointStore::drain` then takes only the adopted process's samples).
        let checkpoint = |kind| {
            let inlet = Inlet::create(node, &names.checkpoint(kind), SeqGate::new(run_id))
                .map_err(port_err("checkpoint topic"))?;
            Ok::<_, PortsError>(if external[child_index(kind)] {
                inlet.with_filter(PublisherFilter::any())
            } else {
                inlet
            })
        };
        let restore = |kind| Outlet::create(node, &names.restore(kind)).map_err(port_err("restore topic"));
        let mut waiter = Waiter::new(stop)?;
        for event in [names.state().event, names.command().event] {
            let listener = create_listener(node, &event).map_err(port_err("event"))?;
            waiter.attach(listener)?;
        }
        Ok(Self {
            state: Inlet::create(node, &names.state(), gate()).map_err(port_err("state topic"))?,
            estimate: Inlet::create(node, &names.estimate(), gate()).map_err(port_err("estimate topic"))?,
            command: Inlet::create(node, &names.command(), gate()).map_err(port_err("command topic"))?,
            actuator: Outlet::create(node, &names.actuator()).map_err(port_err("actuator topic"))?,
            fault: Outlet::create(node, &names.fault()).map_err(port_err("fault topic"))?,
            checkpoints: [
                checkpoint(ProcessKind::Plant)?,
                checkpoint(ProcessKind::Observer)?,
                checkpoint(ProcessKind::Controller)?,
            ],
            restores: [
                restore(ProcessKind::Plant)?,
                restore(ProcessKind::Observer)?,
                restore(ProcessKind::Controller)?,
            ],
            trust: Outlet::create(node, &names.trust()).map_err(port_err("trust topic"))?,
            waiter,
            run_id,
        })
    }
}

impl Ports {
    /// Takes the samples of process `pid` as those of role `child_idx` (an external process, adopted).
    fn adopt(&mut self, child_idx: usize, pid: u32) {
        match CHILDREN[child_idx] {
            ProcessKind::Plant => self.state.filter_mut().adopt(pid),
            ProcessKind::Observer => self.estimate.filter_mut().adopt(pid),
            ProcessKind::Controller => self.command.filter_mut().adopt(pid),
            ProcessKind::Supervisor => {}
        }
    }
}

/// The newest checkpoint of each child and whether it announced itself ready.
pub(super) struct CheckpointStore {
    pub(super) latest: [Option<Checkpoint>; 3],
    pub(super) ready: [bool; 3],
    /// A restart of this child is being tended.
    pub(super) restoring: [bool; 3],
    /// Where a restarted child said it resumed, until the gate loop takes it.
    pub(super) resumed: [Option<Resumed>; 3],
    /// The roles whose process is started by hand, and the pid of the instance adopted for each (0: none yet).
    pub(super) external: [bool; 3],
    pub(super) adopted: [u32; 3],
    /// An instance adopted since `tend_restarts` last looked.
    pub(super) newly_adopted: [bool; 3],
    /// Trust samples sent.
    trust_seq: u64,
}

impl CheckpointStore {
    pub(super) fn new(external: [bool; 3]) -> Self {
        Self {
            latest: [None; 3],
            ready: [false; 3],
            restoring: [false; 3],
            resumed: [None; 3],
            external,
            adopted: [0; 3],
            newly_adopted: [false; 3],
            trust_seq: 0,
        }
    }

    pub(super) fn drain(&mut self, ports: &mut Ports) {
        for child_idx in 0..3 {
            while let Ok(Some(received)) = ports.checkpoints[child_idx].receive() {
                let kind = received.value.kind;
                if self.external[child_idx] && received.publisher_pid != self.adopted[child_idx] {
                    // Another process on an external role's topic: adopted if it announces itself while the role
                    // is vacant (never filled, or its instance is gone); otherwise ignored.
                    // Only a ready announcement costs the look at /proc (a flood of forgeries costs none).
                    if kind != CHECKPOINT_READY || received.publisher_pid == 0 {
                        continue;
                    }
                    if self.adopted[child_idx] != 0 && process_exists(self.adopted[child_idx]) {
                        continue;
                    }
                    self.adopted[child_idx] = received.publisher_pid;
                    self.newly_adopted[child_idx] = true;
                    ports.adopt(child_idx, received.publisher_pid);
                }
                // Any sample of an instance says it is up: its ready announcement can be overtaken by its first
                // state checkpoint when the supervisor drains late.
                if kind == CHECKPOINT_READY {
                    // The announcement takes seq 0, and so does the state checkpoint of the instance's first cycle:
                    // the gate takes seqs afresh from the announcement's, so that checkpoint is kept too.
                    ports.checkpoints[child_idx].gate_mut().restart_at(received.value.header.seq);
                    self.ready[child_idx] = true;
                    if let Some(resumed) = Resumed::decode(received.value.values()) {
                        self.resumed[child_idx] = Some(resumed);
                    }
                } else if is_state_checkpoint(kind) {
                    // Kept whatever its layout version: the restarted child checks it.
                    self.ready[child_idx] = true;
                    self.latest[child_idx] = Some(received.value);
                }
            }
        }
        self.publish_trust(ports);
    }

    /// Names the adopted processes on the trust topic, so that the other processes take their samples. Sent at
    /// every drain while a role is external (in every cycle, and every millisecond of the start-up), so that a
    /// process that connects late has it from the history at once; never in a run without external roles.
    fn publish_trust(&mut self, ports: &mut Ports) {
        if !self.external.contains(&true) {
            return;
        }
        let header = Header::new(ports.run_id, self.trust_seq, stack_rt::monotonic_ns());
        if ports.trust.publish(&Trust { header, pids: self.adopted, reserved: 0 }).is_ok() {
            self.trust_seq += 1;
        }
    }
}

/// Hands a restarting child its checkpoint, and marks it alive again once its new instance is ready. An external
/// process adopted anew counts as its role's instance from then on (the warden watches it).
pub(super) fn tend_restarts(ports: &mut Ports, store: &mut CheckpointStore, shared: &Shared) {
    for child_idx in 0..3 {
        if std::mem::take(&mut store.newly_adopted[child_idx]) {
            shared.note_spawn(child_idx, store.adopted[child_idx]);
            if shared.restore_pending[child_idx].load(Ordering::Acquire) {
                shared.respawn_ns[child_idx].store(stack_rt::monotonic_ns(), Ordering::Release);
                shared.external_comebacks[child_idx].fetch_add(1, Ordering::AcqRel);
            }
        }
        if !shared.restore_pending[child_idx].load(Ordering::Acquire) {
            store.restoring[child_idx] = false;
            continue;
        }
        if !store.restoring[child_idx] {
            // First sight of this restart: the old instance's ready flag no longer counts, and the new instance's
            // samples start again from its ready announcement (seq 0), so the checkpoint gate starts afresh.
            store.restoring[child_idx] = true;
            store.ready[child_idx] = false;
            ports.checkpoints[child_idx].gate_mut().restart_at(0);
        }
        if let Some(checkpoint) = store.latest[child_idx] {
            let _ = ports.restores[child_idx].publish(&checkpoint);
        }
        let _ = ports.restores[child_idx].update_connections();
        let respawned =
            shared.respawn_ns[child_idx].load(Ordering::Acquire) > shared.death_ns[child_idx].load(Ordering::Acquire);
        if respawned && store.ready[child_idx] {
            shared.restore_pending[child_idx].store(false, Ordering::Release);
            shared.dead[child_idx].store(false, Ordering::Release);
            store.restoring[child_idx] = false;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stack::children::is_zombie;
    use ipc_types::Header;
    use stack_rt::child::{announce_ready, state_checkpoint_kind};

    /// A killed process is not alive while it waits, a zombie, for its parent to reap it.
    #[test]
    fn a_zombie_is_not_alive() {
        let mut child = std::process::Command::new("sleep").arg("30").spawn().expect("sleep");
        assert!(process_exists(child.id()));
        // SAFETY: SIGKILL to the child just spawned.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGKILL) };
        let until = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while !is_zombie(child.id()) && std::time::Instant::now() < until {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(!process_exists(child.id()), "a killed, unreaped process counts as alive");
        child.wait().expect("reaped");
        assert!(!process_exists(child.id()));
    }

    /// A child announces itself with seq 0 and checkpoints its first cycle with seq 0 too: both are taken, so a
    /// child that dies in its second cycle has a checkpoint to restart from.
    #[test]
    fn the_first_cycles_checkpoint_is_kept_after_the_ready_announcement() {
        const RUN_ID: u64 = 7;
        let isolation = stack_rt::Isolation::unique("ckpt").expect("tag");
        let root = stack_rt::run_root(isolation.run_tag());
        let isolation = isolation.in_run_root().expect("root");
        let config = isolation.config();
        let names = isolation.service_names();
        /// Removes the run's files also when the test fails.
        struct Residue(iceoryx2::config::Config, std::path::PathBuf);
        impl Drop for Residue {
            fn drop(&mut self) {
                let _ = stack_rt::remove_run_residue(&self.0);
                let _ = std::fs::remove_dir_all(&self.1);
            }
        }
        let _residue = Residue(config.clone(), root.clone());
        let node = stack_rt::create_node(&config, "supervisor").expect("node");
        let stop = StopSignal::new().expect("stop");
        let mut ports = Ports::create(&node, &names, RUN_ID, None, [false; 3], &stop).expect("ports");
        let child = stack_rt::create_node(&config, "observer").expect("child node");
        let outlet: Outlet<Checkpoint> =
            Outlet::create(&child, &names.checkpoint(ProcessKind::Observer)).expect("outlet");
        announce_ready(&outlet, ProcessKind::Observer, RUN_ID, None).expect("ready");
        let first = Checkpoint::new(Header::new(RUN_ID, 0, 1), ProcessKind::Observer, state_checkpoint_kind(1), &[4.0])
            .expect("checkpoint");
        outlet.publish(&first).expect("publish");
        let mut store = CheckpointStore::new([false; 3]);
        store.drain(&mut ports);
        assert!(store.ready[1]);
        let kept = store.latest[1].expect("the first cycle's checkpoint is kept");
        assert_eq!((kept.header.seq, kept.values()), (0, &[4.0][..]));
        drop((outlet, child, ports, node));
    }
}
