"""Tests of robot_stack_wire.py and controller.py against fakes of the other processes.

Run from examples/python with the venv: `.venv/bin/python -m unittest -v`. Every test that touches iceoryx2 uses
its own run tag and root path under /dev/shm and removes them (and the tag's /dev/shm files) afterwards.
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
import unittest
import uuid

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import controller as ctl_mod  # noqa: E402
import plant as plant_mod  # noqa: E402
import robot_stack_wire as w  # noqa: E402
from robot_stack_wire import CommandFlags, ProcessKind, StateFlags  # noqa: E402

try:
    import iceoryx2  # noqa: F401

    HAVE_IOX2 = True
except ImportError:  # the layout and model tests still run; `.venv/bin/python -m unittest` runs them all
    HAVE_IOX2 = False
needs_iox2 = unittest.skipUnless(HAVE_IOX2, "iceoryx2 is not installed (use examples/python/.venv)")

SCENARIO = """\
[run]
duration = 20.0
dt = 0.001
[arm]
model_error = 0.2
[limits]
torque = [300.0, 600.0, 300.0]
[stack]
controller_wait_us = 350
[trajectory]
kind = "paper"
"""


def unique_tag() -> str:
    return f"pyt-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def remove_run(tag: str, root: str) -> None:
    for f in os.listdir("/dev/shm"):
        if f.startswith(tag + "_"):
            try:
                os.unlink(os.path.join("/dev/shm", f))
            except OSError:
                pass
    import shutil

    shutil.rmtree(root, ignore_errors=True)


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


# ----------------------------------------------------------------------------------------------------------


class LayoutTest(unittest.TestCase):
    def test_self_check(self):
        w.self_check()

    def test_sizes_and_names(self):
        for cls, size, name in [
            (w.Header, 32, "robot_stack.Header.v1"), (w.PlantState, 304, "robot_stack.PlantState.v2"),
            (w.Estimate, 120, "robot_stack.Estimate.v2"), (w.ControlCommand, 248, "robot_stack.ControlCommand.v2"),
            (w.ActuatorCommand, 104, "robot_stack.ActuatorCommand.v2"),
            (w.Checkpoint, 560, "robot_stack.Checkpoint.v1"), (w.FaultCommand, 56, "robot_stack.FaultCommand.v1"),
            (w.Trust, 48, "robot_stack.Trust.v1"),
        ]:
            self.assertEqual(ctypes.sizeof(cls), size)
            self.assertEqual(ctypes.alignment(cls), 8)
            self.assertEqual(cls.type_name(), name)

    def test_self_check_catches_a_drift(self):
        saved = w.EXPECTED_LAYOUT["Estimate"]
        try:
            rows = [r if r[0] != "state_recv_ns" else ("state_recv_ns", 100, 8) for r in saved[3]]
            w.EXPECTED_LAYOUT["Estimate"] = (saved[0], saved[1], saved[2], rows)
            with self.assertRaises(AssertionError):
                w.self_check()
        finally:
            w.EXPECTED_LAYOUT["Estimate"] = saved


class CheckTest(unittest.TestCase):
    def good_command(self):
        c = w.ControlCommand()
        c.header.run_id = 7
        c.n_joints = 3
        for i in range(3):
            c.torque[i] = 1.0 + i
        return c

    def test_command_rules(self):
        c = self.good_command()
        self.assertIsNone(w.check(c))
        c.torque[0] = math.nan  # a NaN torque is the gate's to judge, not malformed
        self.assertIsNone(w.check(c))
        for mutate in (lambda c: setattr(c, "n_joints", 0), lambda c: setattr(c, "n_joints", 8),
                       lambda c: setattr(c, "reserved", 1), lambda c: setattr(c, "flags", 0x20),
                       lambda c: c.torque.__setitem__(3, -0.0), lambda c: c.torque.__setitem__(6, math.nan),
                       lambda c: c.upper_bound.__setitem__(5, 1e-300), lambda c: c.lower_bound.__setitem__(3, 1.0)):
            c = self.good_command()
            mutate(c)
            self.assertIsNotNone(w.check(c))

    def test_other_payloads(self):
        s = w.PlantState()
        s.n_joints, s.applied_source = 3, w.CommandSource.HOLD_STARTUP
        s.true_uncertainty[6] = math.nan  # not checked
        self.assertIsNone(w.check(s))
        s.applied_source = 7
        self.assertIsNotNone(w.check(s))
        a = w.ActuatorCommand()
        a.n_joints, a.source = 3, 8
        self.assertIsNone(w.check(a))
        a.source = 0
        self.assertIsNotNone(w.check(a))
        cp = w.Checkpoint()
        cp.process, cp.n_values = 3, 2
        cp.values[1] = 5.0
        self.assertIsNone(w.check(cp))
        cp.values[2] = 1.0
        self.assertIsNotNone(w.check(cp))
        f = w.FaultCommand()
        f.target, f.kind = 3, 2
        self.assertIsNone(w.check(f))
        f.target = 4 + 1
        self.assertIsNotNone(w.check(f))

    def test_digest(self):
        self.assertEqual(w.fnv1a64(b""), 0xCBF29CE484222325)
        self.assertEqual(w.fnv1a64(b"a"), 0xAF63DC4C8601EC8C)  # published FNV-1a 64 test vectors
        self.assertEqual(w.fnv1a64(b"foobar"), 0x85944171F73967E8)
        self.assertEqual(w.digest([1.5, -2.0]), w.fnv1a64(struct.pack("<dd", 1.5, -2.0)))

    def test_names(self):
        n = w.ServiceNames("ax-1-0-ab")
        self.assertEqual(n.topic(n.STATE), "ax-1-0-ab/state")
        self.assertEqual(n.event(n.checkpoint(ProcessKind.CONTROLLER)), "ax-1-0-ab/event/checkpoint/controller")
        with self.assertRaises(ValueError):
            w.validate_run_tag("has_underscore")
        with self.assertRaises(ValueError):
            w.validate_root("/tmp/" + "x" * 80, "ax-1-0-ab")


# ----------------------------------------------------------------------------------------------------------


class ModelTest(unittest.TestCase):
    P = ctl_mod.Arm3Params()

    def test_hand_case(self):
        """q = (0, 0, pi/2), qd = (0, 1, 1): only the planar terms of links 2 and 3 remain (by hand)."""
        p = self.P
        h11 = p.i1zz + p.i2yy + p.m2 * p.lc2 ** 2 + p.i3xx + p.m3 * p.l2 ** 2  # s23 = 1, c23 = 0, r3 = l2
        h23 = h33 = p.i3zz + p.m3 * p.lc3 ** 2  # c3 = 0
        b = p.m3 * p.l2 * p.lc3  # s3 = 1
        g2 = 9.81 * (p.m2 * p.lc2 + p.m3 * p.l2)  # c2 = 1, c23 = 0
        # numbers worked out once by hand from Table 2 (to 1e-9)
        self.assertAlmostEqual(h11, 14.84301535241, places=9)
        self.assertAlmostEqual(h23, 2.26194224368, places=9)
        self.assertAlmostEqual(b, 3.43370328, places=9)
        self.assertAlmostEqual(g2, 223.619472873, places=9)
        q, qd = [0.0, 0.0, math.pi / 2], [0.0, 1.0, 1.0]
        q_ref = [q[0] + 0.01, q[1] - 0.02, q[2] + 0.005]
        qd_ref = [qd[0] + 0.1, qd[1], qd[2] - 0.1]
        qdd_ref = [1.0, 2.0, 3.0]
        kp, kd = [100.0] * 3, [10.0] * 3
        # v = qdd_ref + Kd (qd_ref - qd) + Kp (q_ref - q) = (3, 0, 2.5)
        # tau = 0.8 (H v + C qd + g): C qd = (0, -b (2 q2' q3' + q3'^2), b q2'^2) = (0, -3 b, b)
        expected = [0.8 * h11 * 3.0, 0.8 * (h23 * 2.5 - 3 * b + g2), 0.8 * (h33 * 2.5 + b)]
        self.assertAlmostEqual(expected[0], 35.623236845784, places=8)
        self.assertAlmostEqual(expected[1], 175.17857491376, places=8)
        self.assertAlmostEqual(expected[2], 7.27084711136, places=8)
        model = ctl_mod.Arm3Model(scale=0.8)
        tau, sat = ctl_mod.computed_torque(model, q, qd, q_ref, qd_ref, qdd_ref, kp, kd, [300.0, 600.0, 300.0])
        self.assertFalse(sat)
        for i in range(3):
            self.assertAlmostEqual(tau[i], expected[i], places=9)
        # clipping
        tau, sat = ctl_mod.computed_torque(model, q, qd, q_ref, qd_ref, qdd_ref, kp, kd, [10.0, 100.0, 5.0])
        self.assertTrue(sat)
        self.assertEqual(tau, [10.0, 100.0, 5.0])

    def test_structure(self):
        """H symmetric positive definite, H' - 2C skew, g the gradient of the potential energy."""
        m = ctl_mod.Arm3Model()
        p = self.P
        import random

        rnd = random.Random(1)
        for _ in range(20):
            q = [rnd.uniform(-3, 3) for _ in range(3)]
            qd = [rnd.uniform(-2, 2) for _ in range(3)]
            h = m.mass_matrix(q)
            for i in range(3):
                for j in range(3):
                    self.assertAlmostEqual(h[i][j], h[j][i])
            # positive definite: leading minors
            self.assertGreater(h[0][0], 0)
            self.assertGreater(h[1][1] * h[2][2] - h[1][2] ** 2, 0)
            # x' (H' - 2C) x = 0 for x = qd  <=>  qd' H' qd = 2 qd' C qd
            eps = 1e-6
            qp = [q[i] + eps * qd[i] for i in range(3)]
            qm = [q[i] - eps * qd[i] for i in range(3)]
            hp, hm = m.mass_matrix(qp), m.mass_matrix(qm)
            hdot = [[(hp[i][j] - hm[i][j]) / (2 * eps) for j in range(3)] for i in range(3)]
            lhs = sum(qd[i] * hdot[i][j] * qd[j] for i in range(3) for j in range(3))
            cqd = m.coriolis_times_velocity(q, qd)
            self.assertAlmostEqual(lhs, 2 * sum(qd[i] * cqd[i] for i in range(3)), places=5)

            def potential(q):
                z2 = p.l1 + p.lc2 * math.sin(q[1])
                z3 = p.l1 + p.l2 * math.sin(q[1]) + p.lc3 * math.sin(q[1] + q[2])
                return p.gravity * (p.m2 * z2 + p.m3 * z3)

            g = m.gravity(q)
            for i in range(3):
                dq = [0.0] * 3
                dq[i] = 1e-6
                dv = (potential([q[j] + dq[j] for j in range(3)]) - potential([q[j] - dq[j] for j in range(3)])) / 2e-6
                self.assertAlmostEqual(g[i], dv, places=5)

    def test_reference(self):
        ref = ctl_mod.TipReference(ctl_mod.paper_tip)
        q, qd, qdd = ref.at(0.0)
        for got, want in zip(q, (0.2311, 1.1698, -1.1606)):  # docs/method.md, q_d(0)
            self.assertAlmostEqual(got, want, places=4)
        for t in (0.0, 3.3, 11.7):
            h = 1e-5
            qp, qdp, _ = ref.at(t + h)
            qm, qdm, _ = ref.at(t - h)
            q, qd, qdd = ref.at(t)
            for i in range(3):
                self.assertAlmostEqual(qd[i], (qp[i] - qm[i]) / (2 * h), places=7)
                self.assertAlmostEqual(qdd[i], (qdp[i] - qdm[i]) / (2 * h), places=6)

    def test_scenario(self):
        with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
            f.write(SCENARIO)
        try:
            sc = ctl_mod.load_scenario(f.name)
            self.assertEqual(sc.torque_limits, [300.0, 600.0, 300.0])
            self.assertEqual(sc.controller_wait_us, 350)
        finally:
            os.unlink(f.name)


# ----------------------------------------------------------------------------------------------------------


class FakeStack:
    """The plant, observer and supervisor sides of one isolated run, in this process."""

    def __init__(self, tag, root, run_id):
        self.tag, self.root, self.run_id = tag, root, run_id
        self.node, _ = w.open_node(tag, root, "fake")
        names = self.names = w.ServiceNames(tag)
        self.state_out = w.Outlet(w.open_topic(self.node, names, names.STATE))
        self.estimate_out = w.Outlet(w.open_topic(self.node, names, names.ESTIMATE))
        self.fault_out = w.Outlet(w.open_topic(self.node, names, names.FAULT))
        command = w.open_topic(self.node, names, names.COMMAND)
        self.command_sub = command.subscriber()
        self.command_listener = command.listener()
        cp = w.open_topic(self.node, names, names.checkpoint(ProcessKind.CONTROLLER))
        self.checkpoint_sub = cp.subscriber()
        self.restore_topic = w.open_topic(self.node, names, names.restore(ProcessKind.CONTROLLER))
        self.restore_out = w.Outlet(self.restore_topic)
        self.topics = [command, cp]

    def state(self, k, q, qd, flags=StateFlags.SIMULATED, t_k=None, run_id=None):
        s = w.PlantState()
        s.header.run_id = self.run_id if run_id is None else run_id
        s.header.seq = k
        s.header.cycle_start_ns = time.monotonic_ns() if t_k is None else t_k
        s.n_joints = 3
        for i in range(3):
            s.position[i], s.velocity[i] = q[i], qd[i]
            s.true_uncertainty[i] = 0.0
        for i in range(3, 7):
            s.true_uncertainty[i] = math.nan
        s.applied_source = w.CommandSource.HOLD_STARTUP if k == 0 else w.CommandSource.CONTROLLER
        s.flags = flags
        s.sim_time = k * 0.001
        self.state_out.send(s)
        return s

    def warmup_state(self):
        self.state_out.send(w.PlantState())

    def estimate(self, k, dh=(0.1, -0.2, 0.3), t_k=0):
        e = w.Estimate()
        e.header.run_id, e.header.seq, e.header.cycle_start_ns = self.run_id, k, t_k
        e.n_joints = 3
        for i in range(3):
            e.delta_hat[i] = dh[i]
        self.estimate_out.send(e)

    def commands(self):
        out = []
        while True:
            smp = self.command_sub.receive()
            if smp is None:
                return out
            raw = ctypes.string_at(smp.payload_ptr, ctypes.sizeof(w.ControlCommand))
            out.append((w.copy_payload(smp, w.ControlCommand), raw, w.sample_pid(smp)))
            smp.delete()

    def checkpoints(self):
        out = []
        while True:
            smp = self.checkpoint_sub.receive()
            if smp is None:
                return out
            out.append(w.copy_payload(smp, w.Checkpoint))
            smp.delete()

    def close(self):
        for p in (self.command_listener, self.command_sub, self.checkpoint_sub):
            p.delete()
        for o in (self.state_out, self.estimate_out, self.fault_out, self.restore_out):
            o.close()
        self.topics = self.restore_topic = None
        self.node = None


def scenario_file(tmpdir):
    path = os.path.join(tmpdir, "scenario.toml")
    with open(path, "w") as f:
        f.write(SCENARIO)
    return path


@needs_iox2
class ControllerFakeTest(unittest.TestCase):
    def setUp(self):
        self.tag = unique_tag()
        self.root = f"/dev/shm/iox2-{self.tag}"
        self.tmp = tempfile.mkdtemp(prefix="pyctl-")
        self.run_id = 0x1234_5678_9ABC
        self.sc = ctl_mod.load_scenario(scenario_file(self.tmp))
        self.fake = FakeStack(self.tag, self.root, self.run_id)
        self.ctls = []

    def tearDown(self):
        for c in self.ctls:
            c.close()
        self.fake.close()
        self.fake = None
        import gc
        import shutil

        gc.collect()
        remove_run(self.tag, self.root)
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.assertFalse([f for f in os.listdir("/dev/shm") if f.startswith(self.tag + "_")])

    def controller(self, realtime=True, resume=False, **kw):
        c = ctl_mod.Controller(tag=self.tag, root=self.root, run_id=self.run_id, scenario=self.sc,
                               realtime=realtime, parent_pid=os.getpid(), **kw)
        self.ctls.append(c)
        c.start(resume=resume)
        return c

    def assert_command_valid(self, cmd, raw, state, ctl):
        self.assertIsNone(w.check(cmd))
        self.assertEqual(cmd.header.run_id, self.run_id)
        self.assertEqual(cmd.header.seq, state.header.seq)
        self.assertEqual(cmd.header.cycle_start_ns, state.header.cycle_start_ns)
        self.assertGreaterEqual(cmd.header.sent_ns, cmd.state_recv_ns)
        self.assertGreaterEqual(cmd.state_recv_ns, state.header.sent_ns)
        self.assertEqual(cmd.n_joints, 3)
        self.assertEqual(cmd.reserved, 0)
        # every byte after the joints, and the padding, is zero on the wire
        self.assertEqual(raw[40 + 24:96], bytes(32))  # torque[3..7]
        self.assertEqual(raw[100:104], bytes(4))  # padding
        self.assertEqual(raw[136:248], bytes(112))  # bounds: no band in this controller
        for i in range(3):
            self.assertTrue(math.isfinite(cmd.torque[i]))
            self.assertLessEqual(abs(cmd.torque[i]), self.sc.torque_limits[i])
        self.assertEqual(cmd.flags & ~CommandFlags.ALL, 0)

    def test_cycles(self):
        ctl = self.controller()
        fake = self.fake
        ready = fake.checkpoints()
        self.assertEqual(len(ready), 1)
        cp = ready[0]
        self.assertEqual((cp.process, cp.kind, cp.n_values, cp.header.seq, cp.header.run_id),
                         (3, 1, 0, 0, self.run_id))
        self.assertIsNone(w.check(cp))

        # warm-up: answered with a warm-up command, not counted as a drop
        fake.warmup_state()
        self.assertIsNone(ctl.cycle())
        cmds = fake.commands()
        self.assertEqual(len(cmds), 1)
        self.assertEqual(cmds[0][0].header.run_id, 0)
        self.assertEqual(ctl.state_in.warmups, 1)
        self.assertEqual(sum(ctl.state_in.drops.values()), 0)
        fake.command_listener.try_wait()

        ref = self.sc.reference
        t0 = time.monotonic_ns()
        def wait_until(t_ns):  # a realtime receiver drops a seq ahead of the run's clock (the future rule)
            while time.monotonic_ns() < t_ns:
                time.sleep(0.0001)

        for k in range(6):
            t_k = t0 + k * 1_000_000
            wait_until(t_k)
            q, qd, _ = ref.at(k * 0.001)
            q = [x + 0.005 for x in q]
            if k != 2:  # no estimate 2: the controller waits until t_2 + 350 us, then runs degraded
                fake.estimate(k, t_k=t_k)
            state = fake.state(k, q, qd, t_k=t_k)
            self.assertIsNone(ctl.cycle())
            events = fake.command_listener.timed_wait(w.iox2().Duration.from_millis(20))
            self.assertTrue(events, "the command event was not notified")
            self.assertEqual(events[0].id.as_value, w.EVENT_ID_SAMPLE)
            cmds = fake.commands()
            self.assertEqual(len(cmds), 1)
            cmd, raw, pid = cmds[0]
            self.assertEqual(pid, os.getpid())
            self.assert_command_valid(cmd, raw, state, ctl)
            if k == 2:
                self.assertEqual(cmd.flags, CommandFlags.DEGRADED)
                self.assertEqual(cmd.estimate_seq, 1)
                self.assertEqual(cmd.estimate_recv_ns, 0)
                self.assertGreaterEqual(cmd.header.sent_ns, t_k + 350_000)
            else:
                self.assertEqual(cmd.flags, 0)
                self.assertEqual(cmd.estimate_seq, k)
                self.assertGreater(cmd.estimate_recv_ns, 0)
            # the torque is the law on this state
            q_ref, qd_ref, qdd_ref = ref.at(k * 0.001)
            tau, _ = ctl_mod.computed_torque(ctl.model, q, qd, q_ref, qd_ref, qdd_ref, ctl.kp, ctl.kd,
                                             self.sc.torque_limits)
            self.assertEqual(list(cmd.torque[:3]), tau)
            cps = fake.checkpoints()
            self.assertEqual(len(cps), 1)
            self.assertEqual((cps[0].kind, cps[0].header.seq, cps[0].n_values), (258, k, 5))
            self.assertIsNone(w.check(cps[0]))

        # a duplicate, a stale and a future state, another run's, a malformed one: no command
        q, qd, _ = ref.at(0.005)
        fake.state(5, q, qd, t_k=t0 + 5_000_000)
        fake.state(3, q, qd, t_k=t0 + 3_000_000)
        fake.state(10_000, q, qd, t_k=t0 + 10_000_000_000)
        fake.state(6, q, qd, run_id=self.run_id + 1)
        bad = w.PlantState()
        bad.header.run_id, bad.header.seq, bad.n_joints, bad.applied_source = self.run_id, 7, 3, 7
        fake.state_out.send(bad)
        self.assertIsNone(ctl.cycle())
        self.assertEqual(fake.commands(), [])
        self.assertEqual(ctl.state_in.drops,
                         {"foreign": 0, "malformed": 1, "other_run": 1, "duplicate": 1, "stale": 1, "future": 1})

        # a large error: the torque is clipped and SATURATED set
        q, qd, _ = ref.at(0.006)
        wait_until(t0 + 6_000_000)
        fake.estimate(6)
        state = fake.state(6, [q[0] + 0.5, q[1] - 0.5, q[2] + 0.5], qd, t_k=t0 + 6_000_000)
        self.assertIsNone(ctl.cycle())
        cmd, raw, _ = fake.commands()[0]
        self.assert_command_valid(cmd, raw, state, ctl)
        self.assertEqual(cmd.flags, CommandFlags.SATURATED)
        self.assertEqual([abs(x) for x in cmd.torque[:3]], self.sc.torque_limits)

        # a NaN position: STEP_FAILED, NaN torque (still well-formed)
        wait_until(t0 + 7_000_000)
        state = fake.state(7, [math.nan, 0.0, 0.0], qd, t_k=t0 + 7_000_000)
        self.assertIsNone(ctl.cycle())
        cmd, raw, _ = fake.commands()[0]
        self.assertIsNone(w.check(cmd))
        self.assertTrue(cmd.flags & CommandFlags.STEP_FAILED)
        self.assertTrue(all(math.isnan(x) for x in cmd.torque[:3]))

        # an in-band NaN fault for cycle 9
        f = w.FaultCommand()
        f.header.run_id, f.header.seq = self.run_id, 0
        f.target, f.kind, f.at_seq = ProcessKind.CONTROLLER, w.FaultKind.NAN, 9
        fake.fault_out.send(f)
        for k in (8, 9):
            q, qd, _ = ref.at(k * 0.001)
            wait_until(t0 + k * 1_000_000)
            fake.estimate(k)
            fake.state(k, q, qd, t_k=t0 + k * 1_000_000)
            self.assertIsNone(ctl.cycle())
            cmd = fake.commands()[0][0]
            self.assertEqual(math.isnan(cmd.torque[0]), k == 9)

        # FINAL: no command, the loop ends
        wait_until(t0 + 10_000_000)
        fake.state(10, q, qd, flags=StateFlags.SIMULATED | StateFlags.FINAL, t_k=t0 + 10_000_000)
        self.assertEqual(ctl.cycle(), "final", (ctl.state_in.drops, ctl.state_in.last_drop, ctl.state_in.last_seq))
        self.assertEqual(fake.commands(), [])

    def test_resume(self):
        cp = w.Checkpoint()
        cp.header.run_id, cp.header.seq, cp.header.cycle_start_ns = self.run_id, 41, 123
        cp.process, cp.kind = ProcessKind.CONTROLLER, w.state_checkpoint_kind(ctl_mod.CHECKPOINT_VERSION)
        vals = [1.0, 40.0, 0.5, -0.25, 0.125]
        for i, v in enumerate(vals):
            cp.values[i] = v
        cp.n_values = len(vals)
        self.fake.restore_out.send(cp)
        # history 1: the restarted controller's subscriber gets it on the supervisor's next update_connections()
        ctl_mod.Controller.restore_poll_hook = lambda _self: self.fake.restore_out.publisher.update_connections()
        try:
            ctl = self.controller(realtime=False, resume=True)
        finally:
            del ctl_mod.Controller.restore_poll_hook
        ready = self.fake.checkpoints()[-1]
        dig = w.digest(vals)
        self.assertEqual(ready.kind, 1)
        self.assertEqual(list(ready.values[:ready.n_values]), [41.0, float(dig & 0xFFFFFFFF), float(dig >> 32)])
        self.assertEqual(ctl.first_seq, 42)
        q, qd, _ = self.sc.reference.at(0.041)
        self.fake.state(41, q, qd)  # the resumed controller drops what it already did
        self.fake.estimate(42)
        self.fake.state(42, q, qd)
        self.assertIsNone(ctl.cycle())
        cmds = self.fake.commands()
        self.assertEqual([c[0].header.seq for c in cmds], [42])
        self.assertEqual(cmds[0][0].flags, CommandFlags.RESTORED)

    def test_resume_refuses_a_wrong_checkpoint(self):
        cp = w.Checkpoint()
        cp.header.run_id, cp.header.seq = self.run_id, 41
        cp.process, cp.kind = ProcessKind.CONTROLLER, w.state_checkpoint_kind(ctl_mod.CHECKPOINT_VERSION + 1)
        self.fake.restore_out.send(cp)
        ctl_mod.Controller.restore_poll_hook = lambda _self: self.fake.restore_out.publisher.update_connections()
        try:
            with self.assertRaisesRegex(ctl_mod.LoopError, "layout version 2"):
                self.controller(realtime=False, resume=True)
        finally:
            del ctl_mod.Controller.restore_poll_hook

    def test_cycle_time(self):
        """Several thousand realtime cycles at 1 kHz: compute+publish median and p99 (printed)."""
        ctl = self.controller()
        fake = self.fake
        ref = self.sc.reference
        n = int(os.environ.get("PYCTL_CYCLES", "3000"))
        t0 = time.monotonic_ns() + 2_000_000
        total = []
        for k in range(n):
            t_k = t0 + k * 1_000_000
            while time.monotonic_ns() < t_k:
                pass
            q, qd, _ = ref.at(k * 0.001)
            fake.estimate(k, t_k=t_k)
            fake.state(k, [x + 0.001 for x in q], qd, t_k=t_k)
            a = time.monotonic_ns()
            self.assertIsNone(ctl.cycle())
            total.append(time.monotonic_ns() - a)
            fake.commands()
            fake.checkpoints()
        st = ctl.stats
        self.assertEqual(st.cycles, n)
        self.assertEqual(st.degraded, 0)
        cp = st.compute_publish_ns
        law = st.law_ns
        msg = (f"\n  {n} cycles: compute+publish median {pct(cp, 50) / 1e3:.1f} us, p99 {pct(cp, 99) / 1e3:.1f} us,"
               f" max {max(cp) / 1e3:.1f} us; law alone median {pct(law, 50) / 1e3:.1f} us, p99 "
               f"{pct(law, 99) / 1e3:.1f} us; whole cycle() median {pct(total, 50) / 1e3:.1f} us, p99 "
               f"{pct(total, 99) / 1e3:.1f} us\n")
        sys.stderr.write(msg)
        with open(os.path.join(HERE, ".last_cycle_time.txt"), "w") as f:
            f.write(msg.strip() + "\n")
        self.assertLess(pct(cp, 50), 600_000)


@needs_iox2
class ProcessTest(unittest.TestCase):
    """controller.py as its own process, as the supervisor would start it (this test is its parent)."""

    def setUp(self):
        self.tag = unique_tag()
        self.root = f"/dev/shm/iox2-{self.tag}"
        self.tmp = tempfile.mkdtemp(prefix="pyctl-")
        self.scenario = scenario_file(self.tmp)
        self.run_id = 987654321

    def tearDown(self):
        import gc
        import shutil

        gc.collect()
        remove_run(self.tag, self.root)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def spawn(self, *extra, scenario=None):
        return subprocess.Popen(
            [sys.executable, os.path.join(HERE, "controller.py"), "--run-tag", self.tag, "--root", self.root,
             "--run-id", str(self.run_id), "--scenario", scenario or self.scenario, "--mode", "lockstep",
             "--parent-pid", str(os.getpid()), *extra],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def test_bad_scenario_exits_2(self):
        bad = os.path.join(self.tmp, "bad.toml")
        with open(bad, "w") as f:
            f.write('[trajectory]\nkind = "csv"\nfile = "x.csv"\n')
        p = self.spawn(scenario=bad)
        _, err = p.communicate(timeout=30)
        self.assertEqual(p.returncode, 2, err)

    def test_wrong_parent_exits_2(self):
        p = subprocess.run([sys.executable, os.path.join(HERE, "controller.py"), "--run-tag", self.tag,
                            "--root", self.root, "--run-id", "5", "--scenario", self.scenario, "--mode",
                            "lockstep", "--parent-pid", "1"], capture_output=True, text=True, timeout=30)
        self.assertEqual(p.returncode, 2, p.stderr)

    def run_child(self, end):
        fake = FakeStack(self.tag, self.root, self.run_id)
        proc = self.spawn()
        try:
            deadline = time.monotonic() + 20
            ready = []
            while not ready and time.monotonic() < deadline:
                ready = fake.checkpoints()
                time.sleep(0.005)
            self.assertTrue(ready, "no ready checkpoint")
            self.assertEqual(ready[0].kind, 1)
            ref = ctl_mod.TipReference(ctl_mod.paper_tip)
            fake.warmup_state()
            got = []
            for k in range(20):
                q, qd, _ = ref.at(k * 0.001)
                fake.estimate(k)
                fake.state(k, q, qd)
                t = time.monotonic() + 5
                cmds = []
                while not cmds and time.monotonic() < t:
                    cmds = [c for c in fake.commands() if c[0].header.run_id != 0]
                    time.sleep(0.0005)
                if len(cmds) != 1:
                    proc.send_signal(signal.SIGINT)
                    _, err = proc.communicate(timeout=10)
                    self.fail(f"cycle {k}: {len(cmds)} commands; controller's stderr:\n{err}")
                cmd, raw, pid = cmds[0]
                self.assertEqual(pid, proc.pid)  # the spawned process itself created the node
                self.assertIsNone(w.check(cmd))
                self.assertEqual((cmd.header.seq, cmd.flags), (k, 0))
                got.append(cmd)
            if end == "final":
                fake.state(20, q, qd, flags=StateFlags.FINAL)
            else:
                proc.send_signal(end)
            _, err = proc.communicate(timeout=10)
            self.assertEqual(proc.returncode, 0, err)
            self.assertIn("20 cycles", err)
            return err
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            fake.close()

    def test_process_final(self):
        self.run_child("final")

    def test_process_sigint(self):
        self.run_child(signal.SIGINT)


@needs_iox2
class RunShTest(unittest.TestCase):
    """run.sh end to end against fake_supervisor.py, which speaks the `--external controller` interface."""

    def test_run_sh_lockstep(self):
        tmp = tempfile.mkdtemp(prefix="pyctl-runsh-")
        try:
            shim = os.path.join(tmp, "supervisor")
            with open(shim, "w") as f:
                f.write(f'#!/bin/sh\nexec "{sys.executable}" "{os.path.join(HERE, "fake_supervisor.py")}" "$@"\n')
            os.chmod(shim, 0o755)
            out = os.path.join(tmp, "run")
            p = subprocess.run(["bash", os.path.join(HERE, "run.sh"), "--mode", "lockstep", "--duration", "2.5",
                                "--out", out], env={**os.environ, "SUPERVISOR": shim}, capture_output=True,
                               text=True, timeout=300)
            self.assertEqual(p.returncode, 0, p.stderr)
            self.assertEqual(p.stdout.strip().splitlines()[-1], out)
            import json

            with open(os.path.join(out, "summary.json")) as f:
                summary = json.load(f)
            self.assertEqual(summary["missed_commands"], 0)
            self.assertEqual(summary["problems"], [])
            self.assertLess(summary["max_error_after_2s_rad"], 0.02)
            with open(os.path.join(out, "logs", "python-controller.log")) as f:
                self.assertIn("final: 2500 cycles, 0 degraded", f.read())
        finally:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    unittest.main()


class PlantWatchdogTest(unittest.TestCase):
    """plant.py's drive watchdog: a valid command is applied; an unfit one is held on; a missing one repeats the
    last controller torque, then holds."""

    LIMITS = [300.0, 600.0, 300.0]

    def command(self, torque, source=w.CommandSource.CONTROLLER, n=3):
        c = w.ActuatorCommand()
        c.n_joints, c.source = n, source
        for j, t in enumerate(torque):
            c.torque[j] = t
        return c

    def test_the_rules(self):
        wd = plant_mod.DriveWatchdog(self.LIMITS, 3, ctl_mod.Arm3Model(scale=0.8).gravity)
        q, qd = [0.0, 0.3, -0.6], [0.1, 0.0, -0.2]
        hold = wd.hold(q, qd)
        self.assertEqual(wd.decide(self.command([1.0, 2.0, 3.0]), q, qd), [1.0, 2.0, 3.0])
        self.assertEqual(wd.source, w.CommandSource.CONTROLLER)
        for bad in (self.command([math.nan, 0.0, 0.0]), self.command([0.0, 700.0, 0.0]),
                    self.command([1.0, 2.0, 3.0], source=99), self.command([1.0, 2.0, 3.0], n=6)):
            self.assertEqual(wd.decide(bad, q, qd), hold)
            self.assertEqual(wd.source, w.CommandSource.PLANT_WATCHDOG)
        wd.decide(self.command([1.0, 2.0, 3.0]), q, qd)
        self.assertEqual(wd.decide(None, q, qd), [1.0, 2.0, 3.0])
        self.assertEqual(wd.source, w.CommandSource.REPEAT_LAST)
        self.assertEqual(wd.decide(None, q, qd), [1.0, 2.0, 3.0])
        self.assertEqual(wd.decide(None, q, qd), hold, "the third miss in a row holds (latch after 3)")
        self.assertEqual(wd.source, w.CommandSource.PLANT_WATCHDOG)
        self.assertTrue(all(abs(t) <= lim for t, lim in zip(hold, self.LIMITS)))

    def test_the_arm_falls_without_torque_and_is_held_with_the_hold(self):
        arm = plant_mod.SimulatedArm([0.0, 0.3, -0.6], [0.0, 0.0, 0.0], 0.001)
        for _ in range(100):
            arm.drive([0.0, 0.0, 0.0])
        self.assertLess(arm.q[1], 0.3 - 0.01, "gravity pulls joint 2 down without torque")
        arm = plant_mod.SimulatedArm([0.0, 0.3, -0.6], [0.0, 0.0, 0.0], 0.001)
        wd = plant_mod.DriveWatchdog(self.LIMITS, 3, ctl_mod.Arm3Model(scale=1.0).gravity)
        for _ in range(100):
            q, qd = arm.measure()
            arm.drive(wd.hold(q, qd))
        self.assertAlmostEqual(arm.q[1], 0.3, delta=1e-9, msg="the exact model's hold keeps the arm in place")
