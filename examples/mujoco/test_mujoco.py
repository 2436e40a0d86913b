"""`python -m unittest` tests of the MuJoCo plant's parts that need no stack: the model built from the shipped
URDFs, the exact resume from a checkpoint's values, the drive's rule, the cross-check's error measure."""

from __future__ import annotations

import math
import os
import unittest
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

import crosscheck
import mjarm
import mujoco_plant as mp
from robot_stack_wire import ActuatorCommand, CommandSource

ASSETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "control-scenario", "assets")
ARMS = {"arm3": ("base_link", "tool", 3), "ur5": ("base_link", "tool0", 6), "panda": ("panda_link0", "panda_link8", 7)}
PANDA_READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


def urdf(name: str) -> str:
    with open(os.path.join(ASSETS, f"{name}.urdf")) as f:
        return f.read()


def panda(friction=None, payload=None) -> mjarm.Arm:
    return mjarm.build(urdf("panda"), "panda_link0", "panda_link8", 0.001, friction=friction, payload=payload)


def scenario(n: int, position, amplitude=None, frequency=1.0, limits=None) -> mp.Scenario:
    initial = {"position": list(position), "velocity": [0.0] * n}
    return mp.Scenario(0.001, 1.0, initial, limits or [100.0] * n, amplitude or [0.0] * n, frequency)


PANDA_FRICTION = mjarm.Friction("stick", [0.1, 0.1, 0.1, 0.1, 0.02, 0.02, 0.01], [0.1] * 4 + [0.02] * 2 + [0.01],
                                [0.5, 0.5, 0.5, 0.5, 0.1, 0.1, 0.05], [0.01] * 7)


class TheModel(unittest.TestCase):
    def test_each_shipped_arm_has_its_chain_joints_only_and_every_link_as_a_body(self):
        for name, (base, tip, n) in ARMS.items():
            arm = mjarm.build(urdf(name), base, tip, 0.001)
            m = arm.model
            self.assertEqual((m.nq, m.nv, arm.n), (n, n, n), name)
            self.assertEqual(m.ngeom, 0, f"{name}: no visual or collision geometry is left")
            self.assertEqual(m.body(arm.tip_body).name, tip, "the tip link survives as a body (fusestatic off)")
            self.assertEqual(m.body(1).name, base, "the base link is the root body")
            self.assertEqual(m.opt.timestep, 0.001)
            self.assertEqual(m.opt.integrator, mujoco.mjtIntegrator.mjINT_EULER)
            for bit in (mujoco.mjtDisableBit.mjDSBL_WARMSTART, mujoco.mjtDisableBit.mjDSBL_CONTACT,
                        mujoco.mjtDisableBit.mjDSBL_LIMIT, mujoco.mjtDisableBit.mjDSBL_AUTORESET):
                self.assertTrue(m.opt.disableflags & bit, f"{name}: {bit}")
            self.assertTrue(np.all(m.dof_armature == 0.0))

    def test_the_pandas_fingers_are_locked_and_stay_as_mass(self):
        text, chain = mjarm.edited_urdf(urdf("panda"), "panda_link0", "panda_link8")
        robot = ET.fromstring(text)
        joints = {j.get("name"): j for j in robot.findall("joint")}
        for finger in ("panda_finger_joint1", "panda_finger_joint2"):
            self.assertEqual(joints[finger].get("type"), "fixed")
            self.assertIsNone(joints[finger].find("mimic"))
        self.assertEqual(chain, [f"panda_joint{i}" for i in range(1, 8)])
        m = panda().model
        total = sum(float(link.find("inertial/mass").get("value"))
                    for link in ET.fromstring(urdf("panda")).findall("link") if link.find("inertial") is not None)
        self.assertAlmostEqual(float(np.sum(m.body_mass)), total, places=12, msg="every link's mass is in the model")
        self.assertGreater(m.body_mass[m.body("panda_leftfinger").id], 0.0)

    def test_the_links_above_the_base_are_not_in_the_model(self):
        m = mjarm.build(urdf("ur5"), "base_link", "tool0", 0.001).model
        names = [m.body(i).name for i in range(m.nbody)]
        self.assertEqual(names.count("world"), 1, "the URDF's link `world` above the base is gone: only MuJoCo's own")
        self.assertEqual(names[1], "base_link")

    def test_friction_is_mujocos_frictionloss_and_damping(self):
        arm = panda(friction=PANDA_FRICTION)
        np.testing.assert_array_equal(arm.model.dof_frictionloss[arm.dof_index], PANDA_FRICTION.coulomb)
        np.testing.assert_array_equal(arm.model.dof_damping[arm.dof_index], PANDA_FRICTION.viscous)
        np.testing.assert_array_equal(arm.model.dof_solref[arm.dof_index], [[0.002, 1.0]] * 7,
                                      "the friction constraint as stiff as MuJoCo takes: 2 dt")
        with self.assertRaises(mjarm.ModelError):
            mjarm.build(urdf("panda"), "panda_link0", "panda_link8", 0.001, friction_timeconst=0.001)

    def test_a_payload_is_mass_on_the_tip(self):
        bare, loaded = panda(), panda(payload=mjarm.Payload(2.0, [0.0, 0.0, 0.1], [0.01, 0.01, 0.01]))
        self.assertAlmostEqual(float(np.sum(loaded.model.body_mass) - np.sum(bare.model.body_mass)), 2.0, places=12)
        g_bare = mjarm.Dynamics(bare).gravity(PANDA_READY)
        g_loaded = mjarm.Dynamics(loaded).gravity(PANDA_READY)
        self.assertGreater(abs(g_loaded[1] - g_bare[1]), 0.5, "2 kg on the flange loads the shoulder")
        self.assertEqual(g_loaded[0], 0.0, "the vertical axis carries no gravity torque")

    def test_a_chain_that_the_stack_names_otherwise_is_refused(self):
        with self.assertRaises(mjarm.ModelError):
            mjarm.build(urdf("arm3"), "base_link", "tool", 0.001, joints=["joint1", "joint2"])
        with self.assertRaises(mjarm.ModelError):
            mjarm.build(urdf("arm3"), "base_link", "nowhere", 0.001)


class TheArm(unittest.TestCase):
    def test_a_resume_from_the_checkpoint_values_is_bit_exact(self):
        arm = panda(friction=PANDA_FRICTION)
        sc = scenario(7, PANDA_READY, amplitude=[0.5, 1.5, 1.0, 1.0, 0.05, 0.05, 0.01])
        rng = np.random.default_rng(7)
        torques = rng.normal(0.0, 1.0, (600, 7)).tolist()
        first = mp.MujocoArm(arm, sc)
        for k in range(300):
            first.drive(torques[k])
        saved = first.physics_state()
        self.assertEqual(len(saved), first.physics_size())
        second = mp.MujocoArm(arm, sc)
        second.drive(torques[0])  # some other history, overwritten by the restore
        second.restore(saved, 300)
        for k in range(300, 600):
            first.drive(torques[k])
            second.drive(torques[k])
            self.assertEqual(first.measure(), second.measure(), f"step {k}")
        self.assertEqual(first.data.time, second.data.time)

    def test_the_disturbance_enters_as_minus_tau_d_at_k_dt(self):
        arm = mjarm.build(urdf("arm3"), "base_link", "tool", 0.001)
        q0 = [0.2, 0.5, -0.4]
        plain = mp.MujocoArm(arm, scenario(3, q0))
        disturbed = mp.MujocoArm(arm, scenario(3, q0, amplitude=[4.0, 5.0, 6.0], frequency=2.0))
        plain.k = disturbed.k = 700
        tau = [1.0, 2.0, 3.0]
        tau_d = [a * math.sin(2.0 * 700 * 0.001) for a in (4.0, 5.0, 6.0)]
        plain.drive([t - d for t, d in zip(tau, tau_d)])
        disturbed.drive(tau)
        np.testing.assert_allclose(disturbed.measure(), plain.measure(), rtol=0, atol=1e-15)


class TheDrive(unittest.TestCase):
    def setUp(self):
        arm = mjarm.build(urdf("arm3"), "base_link", "tool", 0.001)
        self.arm = mp.MujocoArm(arm, scenario(3, [0.2, 0.5, -0.4]))
        self.drive = mp.pyplant.DriveWatchdog([300.0, 600.0, 300.0], 5, self.arm.gravity)

    def command(self, torque, source=CommandSource.CONTROLLER, n=3) -> ActuatorCommand:
        c = ActuatorCommand()
        c.n_joints, c.source = n, source
        for j, t in enumerate(torque):
            c.torque[j] = t
        return c

    def test_a_missed_command_repeats_the_last_then_holds(self):
        q, qd = [0.2, 0.5, -0.4], [0.1, -0.2, 0.3]
        self.assertEqual(self.drive.decide(self.command([1.0, 2.0, 3.0]), q, qd), [1.0, 2.0, 3.0])
        for _ in range(4):
            self.assertEqual(self.drive.decide(None, q, qd), [1.0, 2.0, 3.0])
            self.assertEqual(self.drive.source, CommandSource.REPEAT_LAST)
        hold = self.drive.decide(None, q, qd)
        self.assertEqual(self.drive.source, CommandSource.PLANT_WATCHDOG)
        g = self.arm.gravity(q)
        self.assertEqual(hold, [gi - 30.0 * v for gi, v in zip(g, qd)], "gravity on MuJoCo's model, damping 30")

    def test_an_unfit_command_is_held_on(self):
        q, qd = [0.2, 0.5, -0.4], [0.0, 0.0, 0.0]
        for bad in (self.command([math.nan, 0.0, 0.0]), self.command([301.0, 0.0, 0.0]),
                    self.command([1.0, 2.0], n=2), self.command([1.0, 2.0, 3.0], source=7)):
            self.drive.decide(bad, q, qd)
            self.assertEqual(self.drive.source, CommandSource.PLANT_WATCHDOG)

    def test_the_hold_is_clipped_to_the_limits(self):
        hold = self.drive.hold([0.2, 0.5, -0.4], [-100.0, 100.0, 0.0])
        self.assertEqual(hold[0], 300.0)
        self.assertEqual(hold[1], -600.0)


class TheCrossCheck(unittest.TestCase):
    def test_the_error_is_relative_to_the_largest_entry_and_absolute_below_one(self):
        self.assertEqual(crosscheck.relative_error([2.0, 0.0], [1.0, 0.0]), 1.0)
        self.assertAlmostEqual(crosscheck.relative_error([100.0, 1e-6], [100.0, 0.0]), 1e-8, places=20)
        self.assertAlmostEqual(crosscheck.relative_error([1e-16], [0.0]), 1e-16, places=30)
        self.assertEqual(crosscheck.relative_error([1.0, 2.0], [1.0]), math.inf)


if __name__ == "__main__":
    unittest.main()
