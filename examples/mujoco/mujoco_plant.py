#!/usr/bin/env python3
"""The robot stack's plant process with MuJoCo as the arm: an independent physics engine in the plant's place.

It takes plant-proc's command line and keeps the whole plant contract of docs/protocol.md. The contract's loop is
examples/python/plant.py's `Plant`, reused as it is (the clock: the absolute tick grid in realtime and the slip
rule, lockstep, PlantState k at t_k, ActuatorCommand k awaited until t_k + watchdog_us, the checkpoint after every
step, `--resume`, the in-band faults, FINAL, SIGTERM's 200 ms hold, the trust of `--supervisor-pid`). What this
file puts in its place is the arm, for 1 to 7 joints:

- `MujocoArm`: the scenario's URDF compiled by MuJoCo (mjarm.py), stepped with `mj_step` (Euler, dt = run.dt),
  the gated torque and the disturbance in `qfrc_applied` (tau - amplitude sin(frequency k dt)), friction as MuJoCo's
  own `frictionloss` and `damping`;
- the drive's rule, plant.py's `DriveWatchdog` for N joints (repeat the last controller torque while fewer than
  `policy.latch_after_misses` cycles in a row lost their command, else hold), the hold being gravity compensation
  on this MuJoCo model with velocity damping (30 N m s/rad), clipped to the torque limits;
- the checkpoint (layout version 1): time, qpos, qvel, act, the torque applied over k, its source, 1 if command k
  came in time; a resume restores qpos, qvel, act and time exactly (warm start is off, so the next step is the one
  the dead process would have taken, bit for bit).

Everything about the scenario (joints, x_0, URDF, dt, torque limits, friction, disturbance, payload) comes from
`supervisor initial --scenario FILE --json`; from the scenario file itself it reads only the run's length and
the stack's settings plant.py reads (`run.duration`, `stack.watchdog_us`, `policy.latch_after_misses`).
"""

from __future__ import annotations

import argparse
import collections
import gc
import json
import math
import os
import resource
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import List, Optional, Tuple

IMPORTS_START_NS = time.monotonic_ns()  # numpy, MuJoCo and iceoryx2 take most of the start-up

HERE = os.path.dirname(os.path.abspath(__file__))
PYTHON_EXAMPLE = os.path.normpath(os.path.join(HERE, "..", "python"))
sys.path.insert(0, HERE)
sys.path.insert(1, PYTHON_EXAMPLE)

import mujoco  # noqa: E402

import robot_stack_wire as wire  # noqa: E402  (examples/python)
from robot_stack_wire import CommandSource  # noqa: E402
import controller as ctl  # noqa: E402  (examples/python: signals, parent check, real-time requests, errors)
import plant as pyplant  # noqa: E402  (examples/python: the plant's loop)
import mjarm  # noqa: E402

CHECKPOINT_VERSION = 1
HOLD_DAMPING = pyplant.HOLD_DAMPING  # N m s/rad, as plant.py's hold
STEP_STATS_WINDOW = 100_000


def log(msg: str) -> None:
    print(f"mujoco_plant.py: {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------------------
# The scenario, from `supervisor initial --json`


@dataclass
class Scenario:
    dt: float  # plant.py's loop reads `sc.dt`
    duration: float
    initial: dict
    torque_limits: List[float]
    disturbance_amplitude: List[float]
    disturbance_frequency: float


def find_supervisor(args) -> str:
    """The supervisor executable: --supervisor-bin, $SUPERVISOR, the running supervisor's own executable, or the
    repository's target/release/supervisor."""
    if args.supervisor_bin:
        return args.supervisor_bin
    if os.environ.get("SUPERVISOR"):
        return os.environ["SUPERVISOR"]
    pid = args.supervisor_pid or args.parent_pid
    if pid:
        exe = f"/proc/{pid}/exe"
        try:
            if os.path.basename(os.readlink(exe)).split(" ")[0] == "supervisor":
                return exe
        except OSError:
            pass
    target = os.environ.get("CARGO_TARGET_DIR") or os.path.join(HERE, "..", "..", "target")
    return os.path.join(target, "release", "supervisor")


def initial_report(supervisor: str, scenario_path: str) -> dict:
    """What `supervisor initial --scenario FILE --json` prints."""
    try:
        done = subprocess.run([supervisor, "initial", "--scenario", scenario_path, "--json"], capture_output=True,
                              text=True, timeout=60, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ctl.StartupError(f"{supervisor} initial: {e}") from e
    if done.returncode != 0:
        raise ctl.StartupError(f"{supervisor} initial --scenario {scenario_path} exited with {done.returncode}: "
                               f"{done.stderr.strip()}")
    try:
        return json.loads(done.stdout)
    except json.JSONDecodeError as e:
        raise ctl.StartupError(f"{supervisor} initial printed no JSON: {e}") from e


def run_duration(path: str) -> float:
    """`run.duration` of the resolved scenario (inf: until stopped)."""
    import tomllib  # noqa: PLC0415

    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ctl.StartupError(f"scenario {path}: {e}") from e
    duration = float(doc.get("run", {}).get("duration", 20.0))
    if not duration > 0:
        raise ctl.StartupError(f"scenario {path}: run.duration {duration}")
    return duration


def load_scenario(initial: dict, scenario_path: str) -> Scenario:
    n = len(initial.get("joints", []))
    if not 1 <= n <= wire.MAX_JOINTS:
        raise ctl.StartupError(f"the scenario's arm has {n} joints; the wire carries 1 to {wire.MAX_JOINTS}")
    missing = [k for k in ("dt", "torque_limit", "friction", "disturbance", "position", "velocity", "urdf_xml",
                           "base", "tip") if k not in initial]
    if missing:
        raise ctl.StartupError(f"`supervisor initial --json` has no {', '.join(missing)}: a newer supervisor is "
                               "needed")
    dt = float(initial["dt"])
    limits = [float(v) for v in initial["torque_limit"]]
    dist = initial["disturbance"] or {}
    amplitude = [float(v) for v in dist.get("amplitude", [0.0] * n)]
    frequency = float(dist.get("frequency", 0.0))
    for name, values in (("torque_limit", limits), ("disturbance.amplitude", amplitude),
                         ("position", initial["position"]), ("velocity", initial["velocity"])):
        if len(values) != n or not wire.all_finite(values):
            raise ctl.StartupError(f"`supervisor initial`: {name} = {values}, not {n} finite values")
    if not (dt > 0 and math.isfinite(dt)) or not math.isfinite(frequency):
        raise ctl.StartupError(f"`supervisor initial`: dt {dt}, disturbance frequency {frequency}")
    return Scenario(dt, run_duration(scenario_path), initial, limits, amplitude, frequency)


# ----------------------------------------------------------------------------------------------------------
# The arm


class MujocoArm:
    """The arm (the hardware's place): MuJoCo's data, stepped one period at a time with the applied torque."""

    def __init__(self, arm: mjarm.Arm, sc: Scenario):
        self.arm, self.model = arm, arm.model
        self.data = mujoco.MjData(self.model)
        self.n = arm.n
        self.dt = sc.dt
        self.amplitude = list(sc.disturbance_amplitude)
        # the model's dofs are the arm's joints in order (always, for a chain whose other joints are fixed)
        self.direct = list(arm.dof_index) == list(range(self.model.nv)) and self.model.nv == arm.n
        self.frequency = sc.disturbance_frequency
        self.k = 0  # the step about to be taken is over [k dt, (k + 1) dt]
        self.data.qpos[arm.qpos_index] = sc.initial["position"]
        self.data.qvel[arm.dof_index] = sc.initial["velocity"]
        self.hold_dynamics = mjarm.Dynamics(arm)  # a data of its own: the hold never touches the arm's
        self.scratch = mujoco.MjData(self.model)  # for the warm-up
        self.step_ns: collections.deque = collections.deque(maxlen=STEP_STATS_WINDOW)

    def measure(self) -> Tuple[List[float], List[float]]:
        d, a = self.data, self.arm
        if self.direct:
            return d.qpos.tolist(), d.qvel.tolist()
        return d.qpos[a.qpos_index].tolist(), d.qvel[a.dof_index].tolist()

    def _step(self, d: mujoco.MjData, torque: List[float], k: int) -> None:
        s = math.sin(self.frequency * (k * self.dt))
        applied = [t - a * s for t, a in zip(torque, self.amplitude)]
        if self.direct:
            d.qfrc_applied[:] = applied
        else:
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[self.arm.dof_index] = applied
        mujoco.mj_step(self.model, d)

    def drive(self, torque: List[float]) -> None:
        """Applies `torque` over one period: qfrc_applied = tau - tau_d(k dt), one mj_step."""
        d = self.data
        started = time.perf_counter_ns()
        self._step(d, torque, self.k)
        self.step_ns.append(time.perf_counter_ns() - started)
        self.k += 1
        if not all(map(math.isfinite, d.qpos.tolist() + d.qvel.tolist())):  # (numpy's sum is slower for 7)
            raise ctl.LoopError(f"MuJoCo's state is not finite after step {self.k - 1}")

    def gravity(self, q: List[float]) -> List[float]:
        return self.hold_dynamics.gravity(q).tolist()

    def warm_up(self) -> None:
        """Runs a step and the hold's gravity once on a copy of the state, before tick 0: MuJoCo's and numpy's
        first-use work (allocations, caches) is then not in cycle 0."""
        scratch = self.scratch
        mujoco.mj_copyData(scratch, self.model, self.data)
        q, _ = self.measure()
        for _ in range(3):
            self._step(scratch, [0.0] * self.n, self.k)
            self.gravity(q)

    # the state a checkpoint carries: time, qpos, qvel, act
    def physics_state(self) -> List[float]:
        d = self.data
        return [float(d.time)] + d.qpos.tolist() + d.qvel.tolist() + d.act.tolist()

    def physics_size(self) -> int:
        return 1 + self.model.nq + self.model.nv + self.model.na

    def restore(self, values: List[float], k: int) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.time = values[0]
        d.qpos[:] = values[1:1 + m.nq]
        d.qvel[:] = values[1 + m.nq:1 + m.nq + m.nv]
        d.act[:] = values[1 + m.nq + m.nv:1 + m.nq + m.nv + m.na]
        self.k = k

    def step_summary(self) -> str:
        if not self.step_ns:
            return "no MuJoCo step"
        us = sorted(v / 1000.0 for v in self.step_ns)
        pct = lambda p: us[min(len(us) - 1, int(p / 100.0 * len(us)))]  # noqa: E731
        return (f"MuJoCo step (qfrc_applied + mj_step) over the last {len(us)} cycles: median {pct(50):.1f} us, "
                f"p99 {pct(99):.1f} us, max {us[-1]:.1f} us")


# ----------------------------------------------------------------------------------------------------------
# The plant: plant.py's loop on this arm


class MujocoPlant(pyplant.Plant):
    """plant.py's `Plant` (ports, grid, watchdog wait, warm-up, faults, trust, shutdown) with MuJoCo's arm, N
    joints, and a checkpoint of MuJoCo's state."""

    checkpoint_version = CHECKPOINT_VERSION

    def __init__(self, args, sc: Scenario, arm: mjarm.Arm, latch_after: int, watchdog_us: int, stop: ctl.Stop):
        # Everything pyplant.Plant.__init__ sets, for this arm (its own builds the paper's arm).
        self.args, self.sc, self.stop = args, sc, stop
        self.run_id = args.run_id
        self.realtime = args.mode == "realtime"
        self.period_ns = int(round(sc.dt * 1e9))
        self.watchdog_ns = watchdog_us * 1000
        self.cycles = int(round(sc.duration / sc.dt)) if math.isfinite(sc.duration) else 2 ** 63
        self.n = arm.n
        self.arm = MujocoArm(arm, sc)
        self.watchdog = pyplant.DriveWatchdog(sc.torque_limits, latch_after, self.arm.gravity)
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
        self.tag, self.root = args.run_tag, args.root
        self.node = None

    def checkpoint_values(self) -> List[float]:
        return (self.arm.physics_state() + list(self.watchdog.applied)
                + [float(self.watchdog.source), 1.0 if self.in_time else 0.0])

    def warm_up_own(self) -> None:
        """Before tick 0 is set: the arm's step, the hold and a checkpoint once on copies (first-use work)."""
        self.arm.warm_up()
        self.watchdog.hold(*self.arm.measure())
        self.checkpoint(self.seq, 0)

    def resume(self) -> None:
        """Takes the checkpoint the supervisor hands back on restore/plant; resumes at its seq."""
        got, values = self.receive_checkpoint()
        physics = self.arm.physics_size()
        n = self.n
        if (len(values) != physics + n + 2 or not wire.all_finite(values) or values[-1] not in (0.0, 1.0)
                or int(values[-2]) not in CommandSource.CODES or values[-2] != int(values[-2])):
            raise ctl.LoopError(f"the plant's checkpoint (layout version {CHECKPOINT_VERSION}, {physics + n + 2} "
                                f"values for this arm) is corrupt: {len(values)} values")
        self.arm.restore(values[:physics], got.header.seq)
        self.watchdog.applied = values[physics:physics + n]
        self.watchdog.source = int(values[physics + n])
        self.in_time = values[physics + n + 1] == 1.0
        self.seq = got.header.seq
        self.resumed = (got.header.seq, wire.digest(values))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="The robot stack's plant with MuJoCo as the arm (plant-proc's "
                                             "command line).")
    wire.add_child_args(ap, "plant")
    ap.add_argument("--start-ns", type=int, help="CLOCK_MONOTONIC time of tick 0 (default: 20 ms from now)")
    ap.add_argument("--supervisor-bin", help="the supervisor executable that prints `initial` (default: "
                                             "$SUPERVISOR, the running supervisor's, or target/release/supervisor)")
    ap.add_argument("--friction-timeconst", type=float, metavar="S",
                    help="time constant of MuJoCo's dry-friction constraint, at least 2 dt (default 2 dt; MuJoCo's "
                         "own default is 0.02)")
    ap.add_argument("--initial", help="a file with what `supervisor initial --scenario FILE --json` printed, "
                                      "instead of running it")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    stop = ctl.Stop()
    started_ns = time.monotonic_ns()

    def make() -> MujocoPlant:
        if args.initial:
            with open(args.initial) as f:
                initial = json.load(f)
        else:
            initial = initial_report(find_supervisor(args), args.scenario)
        sc = load_scenario(initial, args.scenario)
        latch, watchdog_us = pyplant.stack_settings(args.scenario)
        try:
            arm = mjarm.build_from_initial(initial, friction_timeconst=args.friction_timeconst)
        except mjarm.ModelError as e:
            raise ctl.StartupError(str(e)) from e
        friction = initial.get("friction") or {}
        if any(s > c for s, c in zip(friction.get("static", []), friction.get("coulomb", []))):
            log("warning: static friction above Coulomb's level cannot be expressed in MuJoCo's frictionloss: "
                "the joints break away at Coulomb's level")
        stop.install()
        ctl.check_parent(args.parent_pid)
        ctl.apply_rt(args)
        return MujocoPlant(args, sc, arm, latch, watchdog_us, stop)

    def first_tick(plant: MujocoPlant) -> int:
        plant.warm_up_own()
        # No cyclic garbage collection in the loop: a full collection of the heap MuJoCo and numpy leave takes
        # milliseconds. The loop makes no reference cycles; what it frees goes by reference counting.
        gc.collect()
        gc.freeze()
        gc.disable()
        # Tick 0: --start-ns, or 20 ms after the start-up began; Python's start-up takes longer, so 20 ms from now
        # (plant.py leaves 4 ms, which a process that locks MuJoCo's memory does not always make).
        first = args.start_ns if args.start_ns is not None and not args.resume else \
            max(started_ns, time.monotonic_ns()) + pyplant.DEFAULT_START_DELAY_NS
        log(f"ready: run {args.run_id}, tag {args.run_tag}, {args.mode}, {plant.n} joints "
            f"({plant.arm.arm.joints[0]}..{plant.arm.arm.joints[-1]}), MuJoCo {mujoco.__version__}, from seq {plant.seq}"
            f"{' (resumed)' if plant.resumed else ''}; {(time.monotonic_ns() - started_ns) / 1e6:.0f} ms after its start "
            f"(the imports before it: {(started_ns - IMPORTS_START_NS) / 1e6:.0f} ms)")
        return first

    def epilogue(plant: MujocoPlant) -> List[str]:
        return [plant.arm.step_summary(),
                f"max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.1f} MiB; objects left to the "
                f"collector {gc.get_count()[0]}"]

    return pyplant.serve(args, stop, make, first_tick, log, epilogue)


if __name__ == "__main__":
    sys.exit(main())
