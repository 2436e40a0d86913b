#!/usr/bin/env python3
"""A plant process for the robot stack, in Python, written from docs/protocol.md: the skeleton of a hardware
interface, with the paper's 3-DOF arm simulated in place of the hardware.

It takes plant-proc's command line and keeps the plant's contract: it is the clock of the chain (tick t_k on an
absolute grid in realtime, as soon as the previous actuator command came in lockstep), publishes PlantState k at
t_k, waits for ActuatorCommand k until t_k + `watchdog_us`, and applies it over [t_k, t_(k+1)], or its own drive
watchdog's fallback: the last torque again while fewer than `policy.latch_after_misses` cycles in a row lost their
command, then the hold. It publishes its checkpoint every cycle, takes it back with `--resume`, acts out the
in-band `nan` fault, ends the run with FINAL, and on SIGTERM (the supervisor is gone) holds the arm for 200 ms.

What a hardware interface replaces is `SimulatedArm`: `measure()` reads the joints, `drive()` sends the torque.
The hold here is gravity compensation with velocity damping on the nominal model, clipped to the torque limits.
The simulation has no truth of the lumped uncertainty: `true_uncertainty` is NaN, as for hardware.

Standard library plus `iceoryx2==0.10.0` only.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from typing import Callable, List, Optional, Tuple

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import robot_stack_wire as wire  # noqa: E402
from robot_stack_wire import CommandSource, FaultKind, ProcessKind, StateFlags  # noqa: E402
import controller as ctl  # noqa: E402  (the arm's model, the scenario, signals and the real-time requests)

N = ctl.N_JOINTS
# Layout version of this plant's checkpoint: x_(k+1) (N positions, N velocities), the torque applied over k,
# its source code, 1 if command k came in time.
CHECKPOINT_VERSION = 1
HOLD_DAMPING = 30.0  # N m s/rad: the hold's velocity damping
DEFAULT_START_DELAY_NS = 20_000_000  # tick 0 without --start-ns, and after a resume
WARMUP_LEAD_NS = 3_000_000
SIGTERM_HOLD_NS = 200_000_000
MAX_CYCLE_WAIT_NS = 1_000_000  # a lockstep wait looks at the stop flag this often


def log(msg: str) -> None:
    print(f"plant.py: {msg}", file=sys.stderr, flush=True)


def clip(values: List[float], limits: List[float]) -> List[float]:
    return [max(-lim, min(lim, v)) for v, lim in zip(values, limits)]


class SimulatedArm:
    """The arm (the hardware's place): state, the torque applied, Euler steps of the paper's model."""

    def __init__(self, q: List[float], qd: List[float], dt: float):
        self.model = ctl.Arm3Model(scale=1.0)
        self.q, self.qd, self.dt = list(q), list(qd), dt

    def measure(self) -> Tuple[List[float], List[float]]:
        return list(self.q), list(self.qd)

    def drive(self, torque: List[float]) -> None:
        """Applies `torque` over one period: qdd = H^-1 (tau - C qd - g), then a semi-implicit Euler step."""
        m = self.model
        rhs = [t - c - g for t, c, g in zip(torque, m.coriolis_times_velocity(self.q, self.qd), m.gravity(self.q))]
        qdd = ctl.solve3(m.mass_matrix(self.q), rhs)
        self.qd = [v + a * self.dt for v, a in zip(self.qd, qdd)]
        self.q = [p + v * self.dt for p, v in zip(self.q, self.qd)]


class DriveWatchdog:
    """The plant's own rule when a command does not come or is not fit to apply: repeat, then hold. For as many
    joints as `limits` has; the hold is `gravity(q)` with velocity damping, clipped to the limits."""

    def __init__(self, limits: List[float], latch_after: int, gravity: Callable[[List[float]], List[float]]):
        self.n, self.limits, self.latch_after, self.gravity = len(limits), limits, latch_after, gravity
        self.applied = [0.0] * self.n
        self.source = CommandSource.HOLD_STARTUP
        self.misses = 0
        self.last_good: Optional[List[float]] = None

    def hold(self, q: List[float], qd: List[float]) -> List[float]:
        g = self.gravity(q)
        return clip([gi - HOLD_DAMPING * v for gi, v in zip(g, qd)], self.limits)

    def decide(self, command: Optional[wire.ActuatorCommand], q, qd) -> List[float]:
        n = self.n
        torque = None
        if command is not None and command.n_joints == n and command.source in CommandSource.CODES:
            candidate = list(command.torque[:n])
            if wire.all_finite(candidate) and all(abs(t) <= lim for t, lim in zip(candidate, self.limits)):
                torque = candidate
        if torque is not None:
            self.misses = 0
            self.source = command.source
            if command.source == CommandSource.CONTROLLER:
                self.last_good = torque
        else:
            self.misses += 1
            if self.last_good is not None and self.misses < self.latch_after and command is None:
                torque, self.source = list(self.last_good), CommandSource.REPEAT_LAST
            else:
                torque, self.source = self.hold(q, qd), CommandSource.PLANT_WATCHDOG
        self.applied = torque
        return torque


class Plant:
    checkpoint_version = CHECKPOINT_VERSION  # the layout of `checkpoint_values`

    def __init__(self, args, scenario: ctl.Scenario, latch_after: int, watchdog_us: int, stop: ctl.Stop):
        self.args, self.sc, self.stop = args, scenario, stop
        self.run_id = args.run_id
        self.realtime = args.mode == "realtime"
        self.period_ns = int(round(scenario.dt * 1e9))
        self.watchdog_ns = watchdog_us * 1000
        self.cycles = int(round(scenario.duration / scenario.dt))
        q0, qd0, _ = scenario.reference.at(0.0)
        self.arm = SimulatedArm(q0, qd0, scenario.dt)
        self.n = N
        self.watchdog = DriveWatchdog(scenario.torque_limits, latch_after,
                                      ctl.Arm3Model(scale=1.0 - scenario.model_error).gravity)
        supervisor = args.parent_pid if args.parent_pid is not None else args.supervisor_pid
        self.supervisor_pid = supervisor
        self.trusted = wire.process_tree_trust(supervisor) if supervisor is not None else None
        self.seq = 0
        self.in_time = False
        self.command_recv_ns = 0
        self.command_seq = 0
        self.faults = {}
        self.resumed: Optional[Tuple[int, int]] = None
        self.next_watch_ns = 0
        # what the last process out needs to remove the run's files (controller.Controller.remove_run_files_if_last)
        self.tag, self.root = args.run_tag, args.root
        self.node = None

    # -- ports ----------------------------------------------------------------------------------------------

    def open(self) -> None:
        iox = wire.iox2()
        self.node, self.config = wire.open_node(self.args.run_tag, self.args.root, "plant")
        names = self.names = wire.ServiceNames(self.args.run_tag)
        self.state_topic = wire.open_topic(self.node, names, names.STATE)
        self.state_out = wire.Outlet(self.state_topic)
        self.checkpoint_topic = wire.open_topic(self.node, names, names.checkpoint(ProcessKind.PLANT))
        self.checkpoint_out = wire.Outlet(self.checkpoint_topic)
        self.fault_topic = wire.open_topic(self.node, names, names.FAULT)
        self.fault_in = wire.Receiver(self.fault_topic.subscriber(), wire.FaultCommand, self.run_id,
                                      trusted=self.trusted)
        self.actuator_topic = wire.open_topic(self.node, names, names.ACTUATOR)
        self.actuator_listener = self.actuator_topic.listener()
        self.waitset = (iox.WaitSetBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled)
                        .create(iox.ServiceType.Ipc))
        self._guards = [self.waitset.attach_notification(self.actuator_listener)]

    def receive_checkpoint(self) -> Tuple[wire.Checkpoint, List[float]]:
        """The checkpoint the supervisor hands back on restore/plant, checked to be the plant's of this layout
        version, and its values."""
        topic = wire.open_topic(self.node, self.names, self.names.restore(ProcessKind.PLANT))
        rx = wire.Receiver(topic.subscriber(), wire.Checkpoint, self.run_id, trusted=self.trusted,
                           expect_increasing=False)
        until = time.monotonic_ns() + 500_000_000
        got = None
        while got is None and time.monotonic_ns() < until and not self.stop:
            values, _ = rx.receive()
            got = values[-1] if values else None
            if got is None:
                time.sleep(0.002)
        rx.close()
        del topic
        if got is None:
            raise ctl.LoopError("no checkpoint for plant within 500 ms")
        if got.process != ProcessKind.PLANT:
            raise ctl.LoopError(f"the checkpoint is process {got.process}'s, not the plant's")
        if got.kind != wire.state_checkpoint_kind(self.checkpoint_version):
            raise ctl.LoopError(f"the checkpoint is of kind {got.kind}, not "
                                f"{wire.state_checkpoint_kind(self.checkpoint_version)} (this plant's layout)")
        return got, list(got.values[:got.n_values])

    def resume(self) -> None:
        """Takes the checkpoint the supervisor hands back on restore/plant; resumes at its seq on a new grid."""
        got, values = self.receive_checkpoint()
        if len(values) != 3 * N + 2 or not wire.all_finite(values) or values[-1] not in (0.0, 1.0) \
                or int(values[-2]) not in CommandSource.CODES:
            raise ctl.LoopError(f"the plant's checkpoint (layout version {CHECKPOINT_VERSION}) is corrupt")
        self.arm.q, self.arm.qd = values[:N], values[N:2 * N]
        self.watchdog.applied = values[2 * N:3 * N]
        self.watchdog.source = int(values[3 * N])
        self.in_time = values[3 * N + 1] == 1.0
        self.seq = got.header.seq
        self.resumed = (got.header.seq, wire.digest(values))

    def open_inputs(self) -> None:
        period = self.period_ns if self.realtime else None
        self.actuator_in = wire.Receiver(self.actuator_topic.subscriber(), wire.ActuatorCommand, self.run_id,
                                         trusted=self.trusted, period_ns=period, first_seq=self.seq)
        self.actuator_in.receive()  # maps the publisher's segment now, not in cycle 0

    def announce_ready(self) -> None:
        self.checkpoint_out.send(wire.ready_checkpoint(self.run_id, ProcessKind.PLANT, self.resumed))

    def wait_adopted(self) -> None:
        """Started by hand (--supervisor-pid): waits until the supervisor names this process on its trust topic;
        before that the states it sent would be dropped as foreign."""
        if self.args.supervisor_pid is None:
            return
        topic = wire.open_topic(self.node, self.names, self.names.TRUST)
        rx = wire.Receiver(topic.subscriber(), wire.Trust, self.run_id,
                           trusted=lambda pid: pid == self.args.supervisor_pid)
        until = time.monotonic_ns() + 5_000_000_000
        try:
            while not self.stop:
                values, _ = rx.receive()
                if any(v.pids[0] == os.getpid() for v in values):
                    return
                if time.monotonic_ns() > until:
                    raise ctl.StartupError("the supervisor did not adopt this process within 5 s: is the plant "
                                           "external (supervisor run --external plant) and vacant?")
                time.sleep(0.001)
        finally:
            rx.close()

    # -- the cycle ------------------------------------------------------------------------------------------

    def state(self, k: int, tick_ns: int, lateness_ns: int, flags: int) -> wire.PlantState:
        q, qd = self.arm.measure()
        s = wire.PlantState()
        s.header.run_id, s.header.seq, s.header.cycle_start_ns = self.run_id, k, tick_ns
        s.n_joints = self.n
        for j in range(self.n):
            s.position[j], s.velocity[j], s.applied_torque[j] = q[j], qd[j], self.watchdog.applied[j]
        for j in range(wire.MAX_JOINTS):
            s.true_uncertainty[j] = math.nan
        s.applied_source = self.watchdog.source
        s.flags = StateFlags.SIMULATED | flags
        if self.watchdog.source == CommandSource.PLANT_WATCHDOG:
            s.flags |= StateFlags.WATCHDOG_HOLD
        if self.in_time:
            s.flags |= StateFlags.COMMAND_IN_TIME
        s.sim_time = k * self.sc.dt
        s.tick_lateness_ns = lateness_ns
        s.command_recv_ns, s.command_seq = self.command_recv_ns, self.command_seq
        return s

    def checkpoint_values(self) -> List[float]:
        return (self.arm.q + self.arm.qd + list(self.watchdog.applied)
                + [float(self.watchdog.source), 1.0 if self.in_time else 0.0])

    def checkpoint(self, k: int, tick_ns: int) -> wire.Checkpoint:
        values = self.checkpoint_values()
        c = wire.Checkpoint()
        c.header.run_id, c.header.seq, c.header.cycle_start_ns = self.run_id, k, tick_ns
        c.process, c.kind, c.n_values = ProcessKind.PLANT, wire.state_checkpoint_kind(self.checkpoint_version), len(values)
        for i, v in enumerate(values):
            c.values[i] = v
        return c

    def wait_command(self, k: int, deadline_ns: Optional[int]):
        """Actuator command k, or None when the deadline passed (lockstep: no deadline) or a stop came."""
        iox = wire.iox2()
        while True:
            for value in self.actuator_in.receive()[0]:
                if value.header.seq == k:
                    return value, time.monotonic_ns()
            if self.stop:
                return None, 0
            now = time.monotonic_ns()
            if deadline_ns is not None and now >= deadline_ns:
                return None, 0
            wait = MAX_CYCLE_WAIT_NS if deadline_ns is None else min(deadline_ns - now, MAX_CYCLE_WAIT_NS)
            self.waitset.wait_and_process_with_timeout(iox.Duration.from_nanos(wait))
            self.actuator_listener.try_wait()

    def sleep_until(self, t_ns: int) -> None:
        """Sleeps to 300 us before `t_ns`, then spins to it (Python's sleep wakes up to ~100 us late)."""
        while True:
            left = t_ns - time.monotonic_ns()
            if left <= 0 or self.stop:
                return
            if left > 300_000:
                time.sleep((left - 300_000) / 1e9)

    def warm_up(self, first_tick_ns: int) -> None:
        """The chain's warm-up state shortly before tick 0, and the supervisor's answer awaited briefly."""
        if self.realtime:
            self.sleep_until(first_tick_ns - WARMUP_LEAD_NS)
        warm = self.state(0, 0, 0, 0)
        warm.header.run_id = wire.WARMUP_RUN_ID
        self.state_out.send(warm)
        until = first_tick_ns - 1_000_000 if self.realtime else time.monotonic_ns() + DEFAULT_START_DELAY_NS
        iox = wire.iox2()
        while time.monotonic_ns() < until and not self.stop:
            if self.actuator_in.receive()[1]:
                return
            self.waitset.wait_and_process_with_timeout(iox.Duration.from_nanos(500_000))
            self.actuator_listener.try_wait()

    def run(self, first_tick_ns: int) -> str:
        self.warm_up(first_tick_ns)
        origin = first_tick_ns - self.seq * self.period_ns
        restored = self.resumed is not None
        while True:
            k = self.seq
            tick_ns = origin + k * self.period_ns
            if self.realtime:
                self.sleep_until(tick_ns)
            else:
                tick_ns = time.monotonic_ns()
            if self.stop:
                return "stop"
            lateness = max(0, time.monotonic_ns() - tick_ns)
            flags = 0
            if self.realtime and lateness >= self.period_ns:
                skip = lateness // self.period_ns * self.period_ns
                origin += skip
                tick_ns += skip
                flags |= StateFlags.GRID_SLIPPED
            if restored:
                flags |= StateFlags.RESTORED
                restored = False
            final = k >= self.cycles
            if final:
                flags |= StateFlags.FINAL
            s = self.state(k, tick_ns, lateness, flags)
            if self.faults.pop(k, None) == FaultKind.NAN:
                s.position[0] = math.nan
            self.state_out.send(s)
            if final:
                return "final"
            command, recv_ns = self.wait_command(k, tick_ns + self.watchdog_ns if self.realtime else None)
            if self.stop:
                return "stop"
            self.in_time = command is not None
            if command is not None:
                self.command_recv_ns, self.command_seq = recv_ns, command.header.seq
            q, qd = self.arm.measure()
            self.arm.drive(self.watchdog.decide(command, q, qd))
            self.seq = k + 1
            self.checkpoint_out.send(self.checkpoint(k + 1, origin + (k + 1) * self.period_ns))
            for f in self.fault_in.receive()[0]:
                if f.target == ProcessKind.PLANT:
                    self.faults[f.at_seq] = f.kind
            self.watch_supervisor()

    def watch_supervisor(self) -> None:
        """Started by hand (--supervisor-pid), the plant gets no death signal: it looks every 50 ms, and a gone
        supervisor is taken as SIGTERM."""
        if self.args.supervisor_pid is None or time.monotonic_ns() < self.next_watch_ns:
            return
        self.next_watch_ns = time.monotonic_ns() + 50_000_000
        try:
            os.kill(self.args.supervisor_pid, 0)
        except ProcessLookupError:
            self.stop.signal = signal.SIGTERM
        except PermissionError:
            pass

    def hold_before_exit(self) -> None:
        """The supervisor is gone: the drive's fallback on the grid for 200 ms, publishing nothing."""
        until = time.monotonic_ns() + SIGTERM_HOLD_NS
        while time.monotonic_ns() < until:
            q, qd = self.arm.measure()
            self.arm.drive(self.watchdog.decide(None, q, qd))
            time.sleep(self.sc.dt)

    def close(self) -> None:
        for g in getattr(self, "_guards", []):
            g.delete()
        self._guards = []
        if getattr(self, "waitset", None) is not None:
            self.waitset.delete()
            self.waitset = None
        for name in ("actuator_in", "fault_in"):
            rx = getattr(self, name, None)
            if rx is not None:
                rx.close()
        if getattr(self, "actuator_listener", None) is not None:
            self.actuator_listener.delete()
            self.actuator_listener = None
        for name in ("state_out", "checkpoint_out"):
            out = getattr(self, name, None)
            if out is not None:
                out.close()
        for name in ("state_topic", "checkpoint_topic", "fault_topic", "actuator_topic"):
            if hasattr(self, name):
                delattr(self, name)
        self.node = None
        import gc  # noqa: PLC0415

        gc.collect()


def stack_settings(path: str) -> Tuple[int, int]:
    """(policy.latch_after_misses, stack.watchdog_us) of the scenario, with the stack's defaults."""
    import tomllib  # noqa: PLC0415

    with open(path, "rb") as f:
        doc = tomllib.load(f)
    latch = int(doc.get("policy", {}).get("latch_after_misses", 5))
    watchdog_us = int(doc.get("stack", {}).get("watchdog_us", 900))
    if latch < 1 or watchdog_us < 1:
        raise ctl.StartupError(f"scenario {path}: policy.latch_after_misses {latch}, stack.watchdog_us {watchdog_us}")
    return latch, watchdog_us


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="A Python plant process for the robot stack (plant-proc's command "
                                             "line).")
    wire.add_child_args(ap, "plant")
    ap.add_argument("--start-ns", type=int, help="CLOCK_MONOTONIC time of tick 0 (default: 20 ms from now)")
    return ap.parse_args(argv)


def serve(args, stop: ctl.Stop, make: Callable[[], "Plant"], first_tick: Callable[["Plant"], int],
          say: Callable[[str], None] = log, epilogue: Callable[["Plant"], List[str]] = lambda plant: []) -> int:
    """A plant process's life, for this plant and the ones built on it: checks --run-tag and --run-id, `make()`
    (what the plant needs, the signals, the real-time requests, the plant), the ports and the start-up, the loop
    from `first_tick(plant)`, SIGTERM's hold, then `epilogue(plant)`'s lines. Start-up errors exit 2, the loop's 1;
    the plant is closed whatever happened (and the run's files removed when a SIGTERM found it the last one)."""
    plant = None
    try:
        wire.validate_run_tag(args.run_tag)
        if args.run_id == wire.WARMUP_RUN_ID or not 0 < args.run_id < 2 ** 64:
            raise ctl.StartupError(f"--run-id {args.run_id}")
        plant = make()
        try:
            plant.open()
        except Exception as e:  # noqa: BLE001
            raise ctl.StartupError(f"ports: {e!r}") from e
        if args.resume:
            plant.resume()
        plant.open_inputs()
        plant.announce_ready()
        plant.wait_adopted()
        why = plant.run(first_tick(plant))
        if why == "stop" and stop.signal == signal.SIGTERM and plant.realtime:
            plant.hold_before_exit()
        say(f"{why} at seq {plant.seq}; actuator drops {plant.actuator_in.drops}")
        for line in epilogue(plant):
            say(line)
        code = 0
    except ctl.StartupError as e:
        say(f"error: {e}")
        code = 2
    except ctl.LoopError as e:
        say(f"error: {e}")
        code = 1
    except Exception as e:  # noqa: BLE001
        say(f"error: the loop failed: {e!r}")
        code = 1
    finally:
        if plant is not None:
            plant.close()
            if stop.signal == signal.SIGTERM:
                ctl.Controller.remove_run_files_if_last(plant)
    return code


def main(argv=None) -> int:
    args = parse_args(argv)
    stop = ctl.Stop()
    started_ns = time.monotonic_ns()

    def make() -> Plant:
        sc = ctl.load_scenario(args.scenario)
        latch, watchdog_us = stack_settings(args.scenario)
        stop.install()
        ctl.check_parent(args.parent_pid)
        ctl.apply_rt(args)
        return Plant(args, sc, latch, watchdog_us, stop)

    def first_tick(plant: Plant) -> int:
        log(f"ready: run {args.run_id}, tag {args.run_tag}, {args.mode}, from seq {plant.seq}")
        if args.start_ns is not None and not args.resume:
            return args.start_ns
        return max(started_ns + DEFAULT_START_DELAY_NS, time.monotonic_ns() + WARMUP_LEAD_NS + 1_000_000)

    return serve(args, stop, make, first_tick)


if __name__ == "__main__":
    sys.exit(main())
