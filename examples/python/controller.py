#!/usr/bin/env python3
"""A controller process for the robot stack, in Python, written from docs/protocol.md.

It takes controller-proc's command line, opens the controller's ports on the run's iceoryx2 services, announces
itself ready, then answers every PlantState k with ControlCommand k: computed torque with PD on the nominal model
of the paper's 3-DOF arm (docs/method.md),

    tau = H0(q) (qdd_ref + Kd (qd_ref - qd) + Kp (q_ref - q)) + C0(q, qd) qd + g0(q),

clipped to the scenario's `limits.torque`, on the scenario's reference (Eq. 32 of the paper, or a circle or a
lemniscate, through the arm's closed-form inverse kinematics). It waits for Estimate k as the contract says
(DEGRADED without it) and, with `--use-estimate`, adds the observer's H0 Delta_hat to the law.

Standard library plus `iceoryx2==0.10.0` only.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import math
import os
import signal
import statistics
import sys
import time
import tomllib
from dataclasses import dataclass, field
from collections import deque
from typing import Deque, List, Optional, Sequence, Tuple

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import robot_stack_wire as wire  # noqa: E402
from robot_stack_wire import CommandFlags, ProcessKind, StateFlags  # noqa: E402

N_JOINTS = 3
# Layout version of this controller's state checkpoint: [has_estimate, estimate_seq, delta_hat_1..N]
CHECKPOINT_VERSION = 1
DEFAULT_KP = (900.0, 900.0, 900.0)  # 1/s^2: a natural frequency of 30 rad/s per joint
DEFAULT_KD = (60.0, 60.0, 60.0)  # 1/s: critically damped
STATS_WINDOW = 100_000  # cycles kept for the exit statistics


class StartupError(Exception):
    """A failure before the loop: exit status 2."""


class LoopError(Exception):
    """A failure in the loop (or a refused checkpoint): exit status 1."""


def log(msg: str) -> None:
    print(f"controller.py: {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------------------
# The paper's arm in closed form (docs/method.md, "The arm", Table 2)


@dataclass(frozen=True)
class Arm3Params:
    l1: float = 0.25
    l2: float = 0.7
    l3: float = 0.6
    m2: float = 34.129
    m3: float = 15.612
    lc2: float = 0.3477
    lc3: float = 0.3142
    i1zz: float = 0.5570
    i2xx: float = 0.3080
    i2yy: float = 2.4655
    i2zz: float = 2.3938
    i3xx: float = 0.0446
    i3yy: float = 0.7092
    i3zz: float = 0.7207
    gravity: float = 9.81


class Arm3Model:
    """H(q), C(q, qd) qd and g(q) of the paper's arm, times `scale` (the nominal model: scale = 1 - model_error)."""

    def __init__(self, params: Arm3Params = Arm3Params(), scale: float = 1.0):
        self.p = params
        self.scale = scale

    def mass_matrix(self, q: Sequence[float]) -> List[List[float]]:
        p, k = self.p, self.scale
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        c3 = math.cos(q[2])
        r3 = p.l2 * c2 + p.lc3 * c23
        h11 = (p.i1zz + p.i2xx * s2 * s2 + (p.i2yy + p.m2 * p.lc2 ** 2) * c2 * c2
               + p.i3xx * s23 * s23 + p.i3yy * c23 * c23 + p.m3 * r3 * r3)
        h22 = p.i2zz + p.m2 * p.lc2 ** 2 + p.i3zz + p.m3 * (p.l2 ** 2 + p.lc3 ** 2 + 2 * p.l2 * p.lc3 * c3)
        h23 = p.i3zz + p.m3 * (p.lc3 ** 2 + p.l2 * p.lc3 * c3)
        h33 = p.i3zz + p.m3 * p.lc3 ** 2
        return [[k * h11, 0.0, 0.0], [0.0, k * h22, k * h23], [0.0, k * h23, k * h33]]

    def coriolis_times_velocity(self, q: Sequence[float], qd: Sequence[float]) -> List[float]:
        """C(q, qd) qd with C from the Christoffel symbols (docs/method.md)."""
        p, k = self.p, self.scale
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        s3 = math.sin(q[2])
        r3 = p.l2 * c2 + p.lc3 * c23
        # A = dH11/dq2, B = dH11/dq3, b = m3 l2 lc3 s3
        a = (2 * (p.i2xx - p.i2yy - p.m2 * p.lc2 ** 2) * s2 * c2 + 2 * (p.i3xx - p.i3yy) * s23 * c23
             - 2 * p.m3 * r3 * (p.l2 * s2 + p.lc3 * s23))
        bb = 2 * (p.i3xx - p.i3yy) * s23 * c23 - 2 * p.m3 * r3 * p.lc3 * s23
        b = p.m3 * p.l2 * p.lc3 * s3
        d1, d2, d3 = qd[0], qd[1], qd[2]
        return [
            k * d1 * (a * d2 + bb * d3),
            k * (-0.5 * a * d1 * d1 - b * (2 * d2 * d3 + d3 * d3)),
            k * (-0.5 * bb * d1 * d1 + b * d2 * d2),
        ]

    def gravity(self, q: Sequence[float]) -> List[float]:
        p, k = self.p, self.scale
        c2, c23 = math.cos(q[1]), math.cos(q[1] + q[2])
        return [0.0,
                k * p.gravity * ((p.m2 * p.lc2 + p.m3 * p.l2) * c2 + p.m3 * p.lc3 * c23),
                k * p.gravity * p.m3 * p.lc3 * c23]


# ----------------------------------------------------------------------------------------------------------
# The reference: a tip path through the arm's closed-form inverse kinematics (elbow-up branch, q3 < 0)


def solve3(a: List[List[float]], b: Sequence[float]) -> List[float]:
    """Solves the 3x3 system a x = b (Gaussian elimination with partial pivoting)."""
    m = [list(a[0]) + [b[0]], list(a[1]) + [b[1]], list(a[2]) + [b[2]]]
    for col in range(3):
        piv = max(range(col, 3), key=lambda r: abs(m[r][col]))
        if m[piv][col] == 0.0:
            raise ZeroDivisionError("singular matrix")
        m[col], m[piv] = m[piv], m[col]
        for r in range(col + 1, 3):
            f = m[r][col] / m[col][col]
            for c in range(col, 4):
                m[r][c] -= f * m[col][c]
    x = [0.0, 0.0, 0.0]
    for r in (2, 1, 0):
        x[r] = (m[r][3] - sum(m[r][c] * x[c] for c in range(r + 1, 3))) / m[r][r]
    return x


class TipReference:
    """Joint reference (q, qd, qdd) at time t from a tip path X(t) and its derivatives."""

    def __init__(self, tip, params: Arm3Params = Arm3Params()):
        self.tip = tip  # t -> (X, X', X'') as three 3-lists
        self.p = params

    def inverse_kinematics(self, x: Sequence[float]) -> List[float]:
        p = self.p
        q1 = math.atan2(x[1], x[0])
        r = math.hypot(x[0], x[1])
        z = x[2] - p.l1
        d = (r * r + z * z - p.l2 ** 2 - p.l3 ** 2) / (2 * p.l2 * p.l3)
        if not -1.0 <= d <= 1.0:
            raise ValueError(f"tip target {list(x)} out of reach")
        q3 = -math.acos(d)
        q2 = math.atan2(z, r) - math.atan2(p.l3 * math.sin(q3), p.l2 + p.l3 * math.cos(q3))
        return [q1, q2, q3]

    def jacobian(self, q: Sequence[float]) -> List[List[float]]:
        p = self.p
        s1, c1 = math.sin(q[0]), math.cos(q[0])
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        r = p.l2 * c2 + p.l3 * c23
        dr2, dr3 = -(p.l2 * s2 + p.l3 * s23), -p.l3 * s23
        return [[-r * s1, c1 * dr2, c1 * dr3], [r * c1, s1 * dr2, s1 * dr3], [0.0, r, p.l3 * c23]]

    def jacobian_dot_times(self, q: Sequence[float], qd: Sequence[float]) -> List[float]:
        """J'(q, qd) qd: the tip's acceleration when qdd = 0."""
        p = self.p
        s1, c1 = math.sin(q[0]), math.cos(q[0])
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        d1, d2, d3 = qd
        d23 = d2 + d3
        r = p.l2 * c2 + p.l3 * c23
        dr2, dr3 = -(p.l2 * s2 + p.l3 * s23), -p.l3 * s23
        rd = dr2 * d2 + dr3 * d3
        ddr2 = -(p.l2 * c2 * d2 + p.l3 * c23 * d23)  # d/dt of dr/dq2
        ddr3 = -p.l3 * c23 * d23  # d/dt of dr/dq3
        jd = [
            [-rd * s1 - r * c1 * d1, -s1 * d1 * dr2 + c1 * ddr2, -s1 * d1 * dr3 + c1 * ddr3],
            [rd * c1 - r * s1 * d1, c1 * d1 * dr2 + s1 * ddr2, c1 * d1 * dr3 + s1 * ddr3],
            [0.0, rd, -p.l3 * s23 * d23],
        ]
        return [jd[i][0] * d1 + jd[i][1] * d2 + jd[i][2] * d3 for i in range(3)]

    def at(self, t: float) -> Tuple[List[float], List[float], List[float]]:
        x, xd, xdd = self.tip(t)
        q = self.inverse_kinematics(x)
        j = self.jacobian(q)
        qd = solve3(j, xd)
        jdqd = self.jacobian_dot_times(q, qd)
        qdd = solve3(j, [xdd[i] - jdqd[i] for i in range(3)])
        return q, qd, qdd


def paper_tip(t: float):
    """Eq. (32): X = 0.85 - 0.01 t, Y = 0.2 + 0.2 sin(0.5 t), Z = 0.7 + 0.2 cos(0.5 t)."""
    s, c = math.sin(0.5 * t), math.cos(0.5 * t)
    return ([0.85 - 0.01 * t, 0.2 + 0.2 * s, 0.7 + 0.2 * c],
            [-0.01, 0.1 * c, -0.1 * s],
            [0.0, -0.05 * s, -0.05 * c])


def circle_tip(center, radius, u, v, period, phase=0.0):
    w = 2 * math.pi / period

    def tip(t):
        s, c = math.sin(w * t + phase), math.cos(w * t + phase)
        return ([center[i] + radius * (c * u[i] + s * v[i]) for i in range(3)],
                [radius * w * (-s * u[i] + c * v[i]) for i in range(3)],
                [-radius * w * w * (c * u[i] + s * v[i]) for i in range(3)])

    return tip


def lemniscate_tip(center, a, b, u, v, period):
    w = 2 * math.pi / period

    def tip(t):
        s1, c1 = math.sin(w * t), math.cos(w * t)
        s2, c2 = math.sin(2 * w * t), math.cos(2 * w * t)
        return ([center[i] + a * s1 * u[i] + 0.5 * b * s2 * v[i] for i in range(3)],
                [a * w * c1 * u[i] + b * w * c2 * v[i] for i in range(3)],
                [-a * w * w * s1 * u[i] - 2 * b * w * w * s2 * v[i] for i in range(3)])

    return tip


# ----------------------------------------------------------------------------------------------------------
# The law


def computed_torque(model: Arm3Model, q, qd, q_ref, qd_ref, qdd_ref, kp, kd, limits,
                    delta_hat: Optional[Sequence[float]] = None) -> Tuple[List[float], bool]:
    """tau = H0 (qdd_ref + Kd (qd_ref - qd) + Kp (q_ref - q) [+ Delta_hat]) + C0 qd + g0, clipped to the limits.

    Returns (tau, saturated). A non-finite input gives a non-finite tau (the caller flags STEP_FAILED).
    """
    v = [qdd_ref[i] + kd[i] * (qd_ref[i] - qd[i]) + kp[i] * (q_ref[i] - q[i]) for i in range(3)]
    if delta_hat is not None:
        v = [v[i] + delta_hat[i] for i in range(3)]
    h = model.mass_matrix(q)
    cqd = model.coriolis_times_velocity(q, qd)
    g = model.gravity(q)
    tau = [h[i][0] * v[0] + h[i][1] * v[1] + h[i][2] * v[2] + cqd[i] + g[i] for i in range(3)]
    saturated = False
    for i in range(3):
        if tau[i] > limits[i]:
            tau[i], saturated = limits[i], True
        elif tau[i] < -limits[i]:
            tau[i], saturated = -limits[i], True
    return tau, saturated


# ----------------------------------------------------------------------------------------------------------
# The scenario


def _per_joint(value, name: str) -> List[float]:
    if isinstance(value, (int, float)):
        return [float(value)] * N_JOINTS
    if isinstance(value, list) and len(value) == N_JOINTS:
        return [float(x) for x in value]
    raise StartupError(f"scenario key `{name}`: one value or {N_JOINTS} values, got {value!r}")


def _vec3(section: dict, key: str, kind: str) -> List[float]:
    value = section.get(key)
    if not (isinstance(value, list) and len(value) == 3):
        raise StartupError(f"scenario key `trajectory.{key}` ({kind}): 3 values, got {value!r}")
    return [float(x) for x in value]


@dataclass
class Scenario:
    dt: float
    duration: float
    controller_wait_us: int
    torque_limits: List[float]
    model_error: float
    reference: TipReference
    trajectory_kind: str


def load_scenario(path: str) -> Scenario:
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise StartupError(f"scenario {path}: {e}") from e
    run = doc.get("run", {})
    dt = float(run.get("dt", 0.001))
    duration = float(run.get("duration", 20.0))
    if not (dt > 0 and math.isfinite(dt)):
        raise StartupError(f"scenario {path}: run.dt {dt}")
    stack = doc.get("stack", {})
    wait_us = int(stack.get("controller_wait_us", 350))  # default of stack-rt/config/stack.toml
    arm = doc.get("arm", {})
    urdf = arm.get("urdf")
    if urdf not in (None, "arm3"):
        raise StartupError(f"scenario {path}: arm.urdf = {urdf!r}; this controller models only the paper's arm")
    model_error = float(arm.get("model_error", 0.2))
    limits = _per_joint(doc.get("limits", {}).get("torque", [300.0, 600.0, 300.0]), "limits.torque")
    traj = doc.get("trajectory", {"kind": "paper"})
    kind = traj.get("kind", "paper")
    if kind == "paper":
        tip = paper_tip
    elif kind == "circle":
        tip = circle_tip(_vec3(traj, "center", kind), float(traj["radius"]), _vec3(traj, "u", kind),
                         _vec3(traj, "v", kind), float(traj["period"]), float(traj.get("phase", 0.0)))
    elif kind == "lemniscate":
        tip = lemniscate_tip(_vec3(traj, "center", kind), float(traj["a"]), float(traj["b"]),
                             _vec3(traj, "u", kind), _vec3(traj, "v", kind), float(traj["period"]))
    else:
        raise StartupError(f"scenario {path}: trajectory.kind = {kind!r} is not supported here "
                           "(paper, circle, lemniscate are)")
    return Scenario(dt, duration, wait_us, limits, model_error, TipReference(tip), kind)


# ----------------------------------------------------------------------------------------------------------
# Process set-up: signals, parent, real-time requests

_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
PR_SET_PDEATHSIG = 1
PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


class Stop:
    def __init__(self):
        self.signal: Optional[int] = None

    def __bool__(self) -> bool:
        return self.signal is not None

    def install(self) -> None:
        def handler(signum, _frame):
            self.signal = signum

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)


def check_parent(parent_pid: Optional[int]) -> None:
    if parent_pid is None:
        return
    if _libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        log(f"warning: prctl(PR_SET_PDEATHSIG) failed: {os.strerror(ctypes.get_errno())}")
    if os.getppid() != parent_pid:
        raise StartupError(f"parent is {os.getppid()}, not --parent-pid {parent_pid}")


def apply_rt(args) -> None:
    # short sleeps in the estimate wait: ask for a 1 us timer slack instead of the default 50 us
    _libc.prctl(PR_SET_TIMERSLACK, 1000, 0, 0, 0)
    if args.core is not None:
        try:
            os.sched_setaffinity(0, {args.core})
        except OSError as e:
            log(f"warning: pinning to core {args.core} denied: {e}")
    if args.fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo_priority))
        except OSError as e:
            log(f"warning: SCHED_FIFO priority {args.fifo_priority} denied: {e}")
    if args.lock_memory:
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            log(f"warning: mlockall denied: {os.strerror(ctypes.get_errno())}")


# ----------------------------------------------------------------------------------------------------------
# The controller process


@dataclass
class EstimateInfo:
    seq: int
    delta_hat: List[float]
    recv_ns: int


@dataclass
class CycleStats:
    # the newest STATS_WINDOW cycles (a run until stopped must not grow without bound)
    compute_publish_ns: Deque[int] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))  # law..notify
    law_ns: Deque[int] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))
    sent_to_wake_ns: Deque[int] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))  # state sent -> awake
    degraded: int = 0
    saturated: int = 0
    cycles: int = 0

    def summary(self) -> str:
        def pct(xs, p):
            xs = sorted(xs)
            return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))] / 1000 if xs else float("nan")

        cp = self.compute_publish_ns
        return (f"{self.cycles} cycles, {self.degraded} degraded, {self.saturated} saturated; compute+publish "
                f"median {statistics.median(cp) / 1000 if cp else float('nan'):.1f} us, p99 {pct(cp, 99):.1f} us, "
                f"max {max(cp) / 1000 if cp else float('nan'):.1f} us; law median "
                f"{statistics.median(self.law_ns) / 1000 if self.law_ns else float('nan'):.1f} us; state sent to "
                f"wake median {statistics.median(self.sent_to_wake_ns) / 1000 if self.sent_to_wake_ns else 0:.1f} us")


class Controller:
    """The controller's ports and per-cycle logic. `run()` is the process's loop; tests drive `cycle()`."""

    def __init__(self, *, tag: str, root: Optional[str], run_id: int, scenario: Scenario, realtime: bool,
                 parent_pid: Optional[int] = None, kp=DEFAULT_KP, kd=DEFAULT_KD, use_estimate: bool = False,
                 checkpoints: bool = True, stop: Optional[Stop] = None):
        self.tag, self.root, self.run_id = tag, root, run_id
        self.sc = scenario
        self.realtime = realtime
        self.period_ns = int(round(scenario.dt * 1e9))
        self.wait_ns = scenario.controller_wait_us * 1000
        self.kp, self.kd = list(kp), list(kd)
        self.use_estimate = use_estimate
        self.checkpoints = checkpoints
        self.stop = stop if stop is not None else Stop()
        self.model = Arm3Model(scale=1.0 - scenario.model_error)
        self.trusted = wire.process_tree_trust(parent_pid) if parent_pid is not None else None
        self.first_seq = 0
        self.restored_pending = False
        self.resumed: Optional[Tuple[int, int]] = None
        self.last_good: Optional[EstimateInfo] = None
        self.pending: List[EstimateInfo] = []  # accepted estimates not yet matched to a state (seq increasing)
        self.faults = {}  # at_seq -> FaultCommand
        self.stats = CycleStats()
        self.step_failures = 0
        self.watch_pid: Optional[int] = None
        self.next_watch_ns = 0
        self.node = None

    # -- set-up -------------------------------------------------------------------------------------------

    def open(self) -> None:
        """Node and output ports, fault subscriber, listeners (start-up steps 5 and 6)."""
        iox = wire.iox2()
        try:
            self.node, self.config = wire.open_node(self.tag, self.root, "controller")
        except Exception as e:  # noqa: BLE001 (the binding raises its own exception types)
            raise StartupError(f"node: {e!r}") from e
        names = self.names = wire.ServiceNames(self.tag)
        self.command_topic = wire.open_topic(self.node, names, names.COMMAND)
        self.command_out = wire.Outlet(self.command_topic)
        self.checkpoint_topic = wire.open_topic(self.node, names, names.checkpoint(ProcessKind.CONTROLLER))
        self.checkpoint_out = wire.Outlet(self.checkpoint_topic)
        self.fault_topic = wire.open_topic(self.node, names, names.FAULT)
        self.fault_in = wire.Receiver(self.fault_topic.subscriber(), wire.FaultCommand, self.run_id,
                                      trusted=self.trusted)
        # The external processes the supervisor adopted (an observer or a plant started by hand, too), from the
        # supervisor alone.
        self.trust_topic = wire.open_topic(self.node, names, names.TRUST)
        self.trust_in = wire.Receiver(self.trust_topic.subscriber(), wire.Trust, self.run_id,
                                      trusted=(lambda pid: pid == self.trusted.supervisor_pid)
                                      if self.trusted is not None else None)
        self.state_topic = wire.open_topic(self.node, names, names.STATE)
        self.estimate_topic = wire.open_topic(self.node, names, names.ESTIMATE)
        self.state_listener = self.state_topic.listener()
        self.estimate_listener = self.estimate_topic.listener()
        self.waitset = (iox.WaitSetBuilder.new().signal_handling_mode(iox.SignalHandlingMode.Disabled)
                        .create(iox.ServiceType.Ipc))
        self._guards = [self.waitset.attach_notification(self.state_listener),
                        self.waitset.attach_notification(self.estimate_listener)]

    def resume(self) -> None:
        """Takes the checkpoint back from restore/controller (poll every 2 ms for up to 500 ms)."""
        topic = wire.open_topic(self.node, self.names, self.names.restore(ProcessKind.CONTROLLER))
        rx = wire.Receiver(topic.subscriber(), wire.Checkpoint, self.run_id, trusted=self.trusted,
                           expect_increasing=False)
        newest = None
        give_up = time.monotonic() + 0.5
        try:
            while newest is None and time.monotonic() < give_up and not self.stop:
                self.restore_poll_hook()
                values, _ = rx.receive()
                if values:
                    newest = values[-1]
                else:
                    time.sleep(0.002)
        finally:
            rx.close()
            del topic
        if newest is None:
            raise LoopError("--resume: no checkpoint on restore/controller within 500 ms")
        cp = newest
        if cp.process != ProcessKind.CONTROLLER:
            raise LoopError(f"--resume: checkpoint of process {cp.process}, not the controller's (3)")
        if cp.kind & wire.CHECKPOINT_KIND_MASK != wire.CHECKPOINT_STATE:
            raise LoopError(f"--resume: checkpoint kind {cp.kind} is not a state checkpoint")
        if cp.kind != wire.state_checkpoint_kind(CHECKPOINT_VERSION):
            raise LoopError(f"--resume: checkpoint layout version {cp.kind >> 8}, this controller reads "
                            f"{CHECKPOINT_VERSION}")
        values = list(cp.values[:cp.n_values])
        if cp.n_values != N_JOINTS + 2:
            raise LoopError(f"--resume: {cp.n_values} values, expected {N_JOINTS + 2}")
        if not wire.all_finite(values):
            raise LoopError("--resume: a value is not finite")
        has, seq = values[0], values[1]
        if has not in (0.0, 1.0) or seq < 0 or seq != int(seq):
            raise LoopError(f"--resume: bad estimate flag {has} or seq {seq}")
        if has == 1.0:
            self.last_good = EstimateInfo(int(seq), values[2:], 0)
        self.first_seq = cp.header.seq + 1
        self.restored_pending = True
        self.resumed = (cp.header.seq, wire.digest(values))
        log(f"resumed from checkpoint seq {cp.header.seq}")

    def restore_poll_hook(self) -> None:
        """Called before each poll of the restore topic (tests use it to stand in for the supervisor)."""

    def open_inputs(self) -> None:
        period = self.period_ns if self.realtime else None
        self.state_in = wire.Receiver(self.state_topic.subscriber(), wire.PlantState, self.run_id,
                                      trusted=self.trusted, period_ns=period, first_seq=self.first_seq)
        self.estimate_in = wire.Receiver(self.estimate_topic.subscriber(), wire.Estimate, self.run_id,
                                         trusted=self.trusted, period_ns=period, first_seq=self.first_seq)

    def announce_ready(self) -> None:
        self.checkpoint_out.send(wire.ready_checkpoint(self.run_id, ProcessKind.CONTROLLER, self.resumed))

    def start(self, resume: bool = False) -> None:
        self.open()
        if resume:
            self.resume()
        self.open_inputs()
        self.announce_ready()

    # -- inputs -------------------------------------------------------------------------------------------

    def _estimate_good(self, e: wire.Estimate) -> bool:
        return e.n_joints == N_JOINTS and wire.all_finite(e.delta_hat[:N_JOINTS])

    def drain_estimates(self) -> None:
        values, _warmups = self.estimate_in.receive()
        now = time.monotonic_ns()
        for e in values:
            dh = list(e.delta_hat[:N_JOINTS]) if self._estimate_good(e) else None
            self.pending.append(EstimateInfo(e.header.seq, dh, now))

    def wait_event(self, timeout_ns: int) -> None:
        """Waits for a state or estimate event (or the timeout; 1 ms granularity), then consumes the events."""
        iox = wire.iox2()
        self.waitset.wait_and_process_with_timeout(iox.Duration.from_nanos(max(timeout_ns, 0)))
        self.state_listener.try_wait()
        self.estimate_listener.try_wait()

    def take_estimate(self, k: int, deadline_ns: Optional[int]) -> Tuple[Optional[EstimateInfo], bool]:
        """Waits for estimate k until the deadline (None: until it comes). Returns (estimate k if good, waited out)."""
        while True:
            self.drain_estimates()
            # estimates older than k only update the last good one
            while self.pending and self.pending[0].seq < k:
                e = self.pending.pop(0)
                if e.delta_hat is not None:
                    self.last_good = e
            if self.pending:
                e = self.pending[0]
                if e.seq == k:
                    self.pending.pop(0)
                    if e.delta_hat is not None:
                        self.last_good = e
                        return e, False
                    return None, False  # estimate k came but carries no value: degraded
                return None, False  # an estimate of a later seq ends the wait
            if self.stop:
                return None, True
            if deadline_ns is None:
                self.wait_event(1_000_000)
            else:
                remaining = deadline_ns - time.monotonic_ns()
                if remaining <= 0:
                    return None, True
                # the waitset's timeout has a 1 ms granularity: poll with short sleeps instead
                time.sleep(min(remaining, 20_000) / 1e9)

    def read_faults(self) -> None:
        values, _ = self.fault_in.receive()
        for f in values:
            if f.target == ProcessKind.CONTROLLER:
                self.faults[f.at_seq] = (f.kind, f.late_us)

    # -- one cycle ------------------------------------------------------------------------------------------

    def warm_up(self) -> None:
        """Answers a warm-up state with a warm-up command, and runs the law once (caches)."""
        cmd = wire.ControlCommand()  # header all zero: run id 0 marks a warm-up
        cmd.n_joints = N_JOINTS
        self.command_out.send(cmd)
        q, qd, qdd = self.sc.reference.at(0.0)
        computed_torque(self.model, q, qd, q, qd, qdd, self.kp, self.kd, self.sc.torque_limits)

    def build_command(self, state: wire.PlantState, state_recv_ns: int,
                      est: Optional[EstimateInfo]) -> wire.ControlCommand:
        """The law on state k: ControlCommand k (everything but sent_ns)."""
        k = state.header.seq
        t0 = time.monotonic_ns()
        cmd = wire.ControlCommand()  # all zero: reserved, padding, the entries after the joints
        cmd.header.run_id = self.run_id
        cmd.header.seq = k
        cmd.header.cycle_start_ns = state.header.cycle_start_ns
        cmd.n_joints = N_JOINTS
        flags = 0
        used = est if est is not None else self.last_good
        if est is None:
            flags |= CommandFlags.DEGRADED
        if used is not None:
            cmd.estimate_seq = used.seq
            cmd.estimate_recv_ns = used.recv_ns if est is not None else 0
        cmd.state_recv_ns = state_recv_ns
        if self.restored_pending:
            flags |= CommandFlags.RESTORED
            self.restored_pending = False
        n = state.n_joints
        q = list(state.position[:N_JOINTS])
        qd = list(state.velocity[:N_JOINTS])
        try:
            if n != N_JOINTS:
                raise ValueError(f"state {k}: n_joints {n}, this arm has {N_JOINTS}")
            if not (wire.all_finite(q) and wire.all_finite(qd)):
                raise ValueError(f"state {k}: a position or velocity is not finite")
            q_ref, qd_ref, qdd_ref = self.sc.reference.at(k * self.sc.dt)
            dh = used.delta_hat if (self.use_estimate and used is not None) else None
            tau, saturated = computed_torque(self.model, q, qd, q_ref, qd_ref, qdd_ref, self.kp, self.kd,
                                             self.sc.torque_limits, dh)
            if not wire.all_finite(tau):
                raise ValueError(f"state {k}: torque not finite")
        except (ValueError, ZeroDivisionError, OverflowError) as e:
            self.step_failures += 1
            if self.step_failures == 1 or self.step_failures % 1000 == 0:
                log(f"step failed ({self.step_failures} so far): {e}")
            tau, saturated = [math.nan] * N_JOINTS, False
            flags |= CommandFlags.STEP_FAILED
        if saturated:
            flags |= CommandFlags.SATURATED
            self.stats.saturated += 1
        for i in range(N_JOINTS):
            cmd.torque[i] = tau[i]
        cmd.flags = flags
        cmd.compute_ns = time.monotonic_ns() - t0
        return cmd

    def state_checkpoint(self, state: wire.PlantState) -> wire.Checkpoint:
        cp = wire.Checkpoint()
        cp.header.run_id = self.run_id
        cp.header.seq = state.header.seq
        cp.header.cycle_start_ns = state.header.cycle_start_ns
        cp.process = ProcessKind.CONTROLLER
        cp.kind = wire.state_checkpoint_kind(CHECKPOINT_VERSION)
        lg = self.last_good
        values = [1.0, float(lg.seq)] + list(lg.delta_hat) if lg is not None else [0.0, 0.0] + [0.0] * N_JOINTS
        for i, v in enumerate(values):
            cp.values[i] = v
        cp.n_values = len(values)
        return cp

    def handle_state(self, state: wire.PlantState, state_recv_ns: int) -> wire.ControlCommand:
        """Cycle k after state k was accepted: estimate wait, law, command, checkpoint, faults."""
        k = state.header.seq
        deadline = state.header.cycle_start_ns + self.wait_ns if self.realtime else None
        est, _ = self.take_estimate(k, deadline)
        t0 = time.monotonic_ns()
        cmd = self.build_command(state, state_recv_ns, est)
        fault = self.faults.pop(k, None)
        for stale in [seq for seq in self.faults if seq < k]:  # cycles this controller did not get to
            del self.faults[stale]
        if fault is not None:
            kind, late_us = fault
            if kind == wire.FaultKind.NAN:
                cmd.torque[0] = math.nan
            elif kind == wire.FaultKind.LATE:
                time.sleep(late_us / 1e6)
        self.command_out.send(cmd)
        t1 = time.monotonic_ns()
        if self.checkpoints:
            self.checkpoint_out.send(self.state_checkpoint(state))
        self.read_faults()
        st = self.stats
        st.cycles += 1
        st.degraded += 1 if cmd.flags & CommandFlags.DEGRADED else 0
        st.compute_publish_ns.append(t1 - t0)
        st.law_ns.append(cmd.compute_ns)
        return cmd

    def watch_supervisor(self) -> None:
        """Started by hand (`watch_pid`, from --supervisor-pid), the controller gets no death signal: it looks every
        50 ms, and a gone supervisor is taken as SIGTERM."""
        if self.watch_pid is None or time.monotonic_ns() < self.next_watch_ns:
            return
        self.next_watch_ns = time.monotonic_ns() + 50_000_000
        try:
            os.kill(self.watch_pid, 0)
        except ProcessLookupError:
            self.stop.signal = signal.SIGTERM
        except PermissionError:
            pass

    def cycle(self, timeout_ns: int = 1_000_000) -> Optional[str]:
        """One wake of the loop. Returns None, 'final' on the FINAL state, or 'stop' on a signal."""
        self.watch_supervisor()
        if self.stop:
            return "stop"
        self.wait_event(timeout_ns)
        wake_ns = time.monotonic_ns()
        self.take_trust()
        state, warmups = self.state_in.newest()
        if warmups:
            self.drain_estimates()  # drains (and maps) the warm-up estimate if it is there; keeps real ones
            self.warm_up()
        if state is None:
            if self.stop:
                return "stop"
            self.drain_estimates()
            return None
        recv_ns = time.monotonic_ns()
        if state.flags & StateFlags.FINAL:
            return "final"
        self.stats.sent_to_wake_ns.append(wake_ns - state.header.sent_ns)
        self.handle_state(state, recv_ns)
        return None

    def take_trust(self) -> None:
        """The external processes the supervisor names, read before each state: a plant adopted anew is trusted
        from its first state on."""
        if self.trusted is not None:
            wire.take_trust(self.trust_in, self.trusted)

    def run(self) -> str:
        while True:
            why = self.cycle()
            if why is not None:
                return why

    # -- shutdown -------------------------------------------------------------------------------------------

    def close(self) -> None:
        """Drops every port, then the node, so that nothing of the run stays behind."""
        for g in getattr(self, "_guards", []):
            g.delete()
        self._guards = []
        if getattr(self, "waitset", None) is not None:
            self.waitset.delete()
            self.waitset = None
        for name in ("state_in", "estimate_in", "fault_in", "trust_in"):
            rx = getattr(self, name, None)
            if rx is not None:
                rx.close()
        for name in ("state_listener", "estimate_listener"):
            port = getattr(self, name, None)
            if port is not None:
                port.delete()
                setattr(self, name, None)
        for name in ("command_out", "checkpoint_out"):
            out = getattr(self, name, None)
            if out is not None:
                out.close()
        for name in ("command_topic", "checkpoint_topic", "fault_topic", "trust_topic", "state_topic",
                     "estimate_topic"):
            if hasattr(self, name):
                delattr(self, name)
        self.node = None
        import gc  # noqa: PLC0415

        gc.collect()

    def remove_run_files_if_last(self) -> None:
        """After SIGTERM (the supervisor is gone): the last process out removes the run's files and root."""
        iox = wire.iox2()
        try:
            nodes = iox.Node.list(iox.ServiceType.Ipc, self.config)
        except Exception:  # noqa: BLE001
            return
        if any(isinstance(s, iox.NodeState.Alive) for s in nodes):
            return
        prefix = self.tag + "_"
        for f in os.listdir("/dev/shm"):
            if f.startswith(prefix):
                try:
                    os.unlink(os.path.join("/dev/shm", f))
                except OSError:
                    pass
        if self.root:
            import shutil  # noqa: PLC0415

            shutil.rmtree(self.root, ignore_errors=True)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="A Python controller process for the robot stack (controller-proc's "
                                             "command line).")
    wire.add_child_args(ap, "controller")
    ap.add_argument("--start-ns", type=int, help=argparse.SUPPRESS)
    # this controller's own options
    ap.add_argument("--kp", type=float, nargs=N_JOINTS, default=list(DEFAULT_KP), help="1/s^2 per joint")
    ap.add_argument("--kd", type=float, nargs=N_JOINTS, default=list(DEFAULT_KD), help="1/s per joint")
    ap.add_argument("--use-estimate", action="store_true", help="add H0 Delta_hat (the observer's estimate)")
    ap.add_argument("--no-checkpoints", action="store_true", help="publish no state checkpoint per cycle")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    stop = Stop()
    ctl = None
    try:
        wire.validate_run_tag(args.run_tag)
        if args.run_id == wire.WARMUP_RUN_ID or not 0 < args.run_id < 2 ** 64:
            raise StartupError(f"--run-id {args.run_id}")
        sc = load_scenario(args.scenario)
        stop.install()
        check_parent(args.parent_pid)
        apply_rt(args)
        ctl = Controller(tag=args.run_tag, root=args.root, run_id=args.run_id, scenario=sc,
                         realtime=args.mode == "realtime",
                         parent_pid=args.parent_pid if args.parent_pid is not None else args.supervisor_pid,
                         kp=args.kp, kd=args.kd,
                         use_estimate=args.use_estimate, checkpoints=not args.no_checkpoints, stop=stop)
        ctl.watch_pid = args.supervisor_pid
        try:
            ctl.open()
        except StartupError:
            raise
        except Exception as e:  # noqa: BLE001
            raise StartupError(f"ports: {e!r}") from e
        if args.resume:
            ctl.resume()
        ctl.open_inputs()
        ctl.announce_ready()
        log(f"ready: run {args.run_id}, tag {args.run_tag}, {args.mode}, trajectory {sc.trajectory_kind}, "
            f"Kp {args.kp}, Kd {args.kd}")
        why = ctl.run()
        log(f"{why}: {ctl.stats.summary()}; state drops {ctl.state_in.drops}, estimate drops "
            f"{ctl.estimate_in.drops}")
        code = 0
    except StartupError as e:
        log(f"error: {e}")
        code = 2
    except LoopError as e:
        log(f"error: {e}")
        code = 1
    except Exception as e:  # noqa: BLE001
        log(f"error: the loop failed: {e!r}")
        code = 1
    finally:
        if ctl is not None:
            ctl.close()
            if stop.signal == signal.SIGTERM:
                ctl.remove_run_files_if_last()
    return code


if __name__ == "__main__":
    sys.exit(main())
