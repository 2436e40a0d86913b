#!/usr/bin/env python3
"""Reference values of the shipped arms from Pinocchio, for control-core's URDF chain tests.

Writes control-scenario/tests/fixtures/pin_<arm>.json for arm3, ur5 and panda. Each arm is loaded from the
repository's own control-scenario/assets/<arm>.urdf (not from a package), with a fixed base at the root link and
gravity (0, 0, -9.81) m/s^2. The chain is the same one control-core's loader builds: every joint that is not
between the base and the tip link is locked at zero with pin.buildReducedModel, so its links become payload.

At 20 seeded random states per arm (q uniform within the joint limits, dq and ddq uniform in [-1, 1]) it records
the mass matrix (crba, symmetrised), gravity (computeGeneralizedGravity), coriolis C(q, dq) dq = rnea(q, dq, 0) - g,
the rnea torque, the tip link's position and rotation (row-major 3x3) in the base frame, its 6xN Jacobian
(LOCAL_WORLD_ALIGNED, linear rows first) and J'(q, dq) dq, the tip's classical acceleration at ddq = 0
(getFrameClassicalAcceleration, LOCAL_WORLD_ALIGNED).

Run from the repository root:
    python3 -m venv /tmp/venv-pin
    /tmp/venv-pin/bin/pip install pin==4.1.0 example-robot-data==6.0.0
    /tmp/venv-pin/bin/python tools/pin_fixtures.py
(example-robot-data is where ur5.urdf and panda.urdf came from; this script reads the copies in the repository.)
"""

import json
import pathlib

import numpy as np
import pinocchio as pin

ROOT = pathlib.Path(__file__).resolve().parent.parent
ASSETS = ROOT / "control-scenario" / "assets"
FIXTURES = ROOT / "control-scenario" / "tests" / "fixtures"
STATES = 20
# (name, base link, tip link, seed): the defaults of control_core::model::SHIPPED_ARMS.
ARMS = [
    ("arm3", "base_link", "tool", 3),
    ("ur5", "base_link", "tool0", 5),
    ("panda", "panda_link0", "panda_link8", 7),
]


def reduced_model(path, base, tip):
    """The model with every joint off the base-to-tip path locked at zero."""
    model = pin.buildModelFromUrdf(str(path))
    base_frame = model.frames[model.getFrameId(base)]
    tip_frame = model.frames[model.getFrameId(tip)]
    above_base = set(model.supports[base_frame.parentJoint])
    chain = [j for j in model.supports[tip_frame.parentJoint] if j not in above_base]
    locked = [j for j in range(1, model.njoints) if j not in chain]
    reduced = pin.buildReducedModel(model, locked, pin.neutral(model))
    reduced.gravity = pin.Motion(np.array([0.0, 0.0, -9.81, 0.0, 0.0, 0.0]))
    return reduced


def rows(matrix):
    return [[float(v) for v in row] for row in np.asarray(matrix)]


def vector(values):
    return [float(v) for v in np.asarray(values).ravel()]


def fixture(name, base, tip, seed):
    model = reduced_model(ASSETS / f"{name}.urdf", base, tip)
    data = model.createData()
    assert model.nq == model.nv, f"{name}: every chain joint must have one coordinate"
    base_id = model.getFrameId(base)
    tip_id = model.getFrameId(tip)
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    assert np.allclose(data.oMf[base_id].homogeneous, np.eye(4), atol=0.0), f"{name}: the base must be the world"
    rng = np.random.default_rng(seed)
    lower, upper = model.lowerPositionLimit, model.upperPositionLimit
    states = []
    for _ in range(STATES):
        q = rng.uniform(lower, upper)
        dq = rng.uniform(-1.0, 1.0, model.nv)
        ddq = rng.uniform(-1.0, 1.0, model.nv)
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        gravity = pin.computeGeneralizedGravity(model, data, q)
        coriolis = pin.rnea(model, data, q, dq, np.zeros(model.nv)) - gravity
        torque = pin.rnea(model, data, q, dq, ddq)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        jacobian = pin.getFrameJacobian(model, data, tip_id, pin.LOCAL_WORLD_ALIGNED)
        placement = data.oMf[tip_id]
        pin.forwardKinematics(model, data, q, dq, np.zeros(model.nv))
        jdot_dq = pin.getFrameClassicalAcceleration(model, data, tip_id, pin.LOCAL_WORLD_ALIGNED).vector
        states.append(
            {
                "q": vector(q),
                "dq": vector(dq),
                "ddq": vector(ddq),
                "mass_matrix": rows(mass),
                "gravity": vector(gravity),
                "coriolis": vector(coriolis),
                "rnea": vector(torque),
                "tip_position": vector(placement.translation),
                "tip_rotation": rows(placement.rotation),
                "jacobian": rows(jacobian),
                "jdot_dq": vector(jdot_dq),
            }
        )
    return {
        "generator": "tools/pin_fixtures.py",
        "pinocchio_version": pin.__version__,
        "urdf": f"control-scenario/assets/{name}.urdf",
        "base": base,
        "tip": tip,
        "seed": seed,
        "gravity": [0.0, 0.0, -9.81],
        "joints": [str(n) for n in list(model.names)[1:]],
        "states": states,
    }


def main():
    FIXTURES.mkdir(parents=True, exist_ok=True)
    for name, base, tip, seed in ARMS:
        out = FIXTURES / f"pin_{name}.json"
        out.write_text(json.dumps(fixture(name, base, tip, seed), indent=1) + "\n")
        print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
