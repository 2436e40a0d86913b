#!/usr/bin/env python3
"""MuJoCo's rigid-body model of each shipped arm against the stack's: at random states (seeded), H(q)
(`mj_fullM`), g(q) (`qfrc_bias` at zero velocity), C(q, q') q' (`qfrc_bias` at q' minus g), the tip's pose and its
Jacobian (`mj_jacBody`), against `supervisor model --json` at the same state.

    crosscheck.py [--scenario NAME|FILE]... [--states N] [--seed S] [--tolerance T] [--json]

The arm of each scenario is what `supervisor initial --scenario F --json` prints (its URDF text, base, tip and
joints), compiled by mjarm.py as the MuJoCo plant compiles it, without the scenario's friction and payload (which
`supervisor model` does not take). Default: the shipped arms, through the scenarios paper (arm3), ur5 and panda.

The error of a quantity at a state is max|mujoco - stack| / max(max|stack|, 1): relative to the quantity's largest
entry (absolute below 1, so that a g(q) of a joint on the vertical axis, exactly 0 in one and 1e-16 in the other,
is not a relative error of 1). It prints the largest error of each quantity over the states, and exits with
status 1 if any exceeds the tolerance (default 1e-10), 2 if it cannot run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from typing import Dict, List

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.normpath(os.path.join(HERE, "..", ".."))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

import mjarm  # noqa: E402

SHIPPED = ("paper", "ur5", "panda")
QUANTITIES = ("H", "g", "Cqd", "tip_position", "tip_rotation", "jacobian")
DEFAULT_TOLERANCE = 1e-10


def scenario_file(name: str) -> str:
    """A shipped scenario's file by its name (control-scenario/scenarios/NAME.toml), or the path given."""
    shipped = os.path.join(REPO, "control-scenario", "scenarios", f"{name}.toml")
    if not os.path.exists(name) and os.path.exists(shipped):
        return shipped
    return name


def supervisor_bin() -> str:
    if os.environ.get("SUPERVISOR"):
        return os.environ["SUPERVISOR"]
    target = os.environ.get("CARGO_TARGET_DIR") or os.path.join(REPO, "target")
    return os.path.join(target, "release", "supervisor")


def run_json(args: List[str]) -> dict:
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited with {done.returncode}: {done.stderr.strip()}")
    return json.loads(done.stdout)


def relative_error(mine, theirs) -> float:
    mine, theirs = np.asarray(mine, dtype=float), np.asarray(theirs, dtype=float)
    if mine.shape != theirs.shape:
        return math.inf
    return float(np.max(np.abs(mine - theirs)) / max(float(np.max(np.abs(theirs))), 1.0))


def random_states(rng, n: int, count: int):
    """q uniform in [-pi, pi], q' uniform in [-2, 2] rad/s; the first state at q' = 0."""
    for i in range(count):
        q = rng.uniform(-math.pi, math.pi, n)
        dq = np.zeros(n) if i == 0 else rng.uniform(-2.0, 2.0, n)
        yield q, dq


def check_scenario(name: str, supervisor: str, states: int, seed: int) -> Dict[str, object]:
    path = scenario_file(name)
    initial = run_json([supervisor, "initial", "--scenario", path, "--json"])
    arm = mjarm.build_from_initial(initial, with_uncertainty=False)
    dynamics = mjarm.Dynamics(arm)
    worst = {q: 0.0 for q in QUANTITIES}
    where = {q: None for q in QUANTITIES}
    rng = np.random.default_rng(seed)
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
        f.write(initial["urdf_xml"])  # exactly the text the stack loaded
        urdf_file = f.name
    try:
        for index, (q, dq) in enumerate(random_states(rng, arm.n, states)):
            h, g, c, pos, rot, jac = dynamics.terms(q, dq)
            fmt = lambda v: ",".join(repr(float(x)) for x in v)  # noqa: E731 (repr: every bit of the state)
            stack = run_json([supervisor, "model", "--urdf", urdf_file, "--base", initial["base"], "--tip",
                              initial["tip"], "--q", fmt(q), "--dq", fmt(dq), "--json"])
            if stack["joints"] != arm.joints:
                raise RuntimeError(f"{name}: the stack's joints {stack['joints']} are not MuJoCo's {arm.joints}")
            for quantity, mine, theirs in (("H", h, stack["mass_matrix"]), ("g", g, stack["gravity"]),
                                           ("Cqd", c, stack["coriolis"]),
                                           ("tip_position", pos, stack["tip_position"]),
                                           ("tip_rotation", rot, stack["tip_rotation"]),
                                           ("jacobian", jac, stack["jacobian"])):
                if quantity == "Cqd" and not np.any(dq):
                    continue
                err = relative_error(mine, theirs)
                if err > worst[quantity] or where[quantity] is None:
                    worst[quantity], where[quantity] = err, index
    finally:
        os.unlink(urdf_file)
    return {"scenario": name, "arm": f"{initial['base']}..{initial['tip']}", "joints": arm.n, "states": states,
            "seed": seed, "max_relative_error": worst, "at_state": where,
            "mass": float(np.sum(arm.model.body_mass))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", action="append", help="a shipped scenario's name or a scenario file "
                                                        "(repeatable; default: paper, ur5, panda)")
    ap.add_argument("--states", type=int, default=25, help="random states per arm (default 25)")
    ap.add_argument("--seed", type=int, default=20261216, help="the random states' seed")
    ap.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE,
                    help=f"the largest error accepted (default {DEFAULT_TOLERANCE:g})")
    ap.add_argument("--json", action="store_true", help="print the results as one JSON document")
    args = ap.parse_args(argv)
    supervisor = supervisor_bin()
    results = []
    try:
        for name in args.scenario or SHIPPED:
            results.append(check_scenario(name, supervisor, args.states, args.seed))
    except (RuntimeError, OSError, subprocess.TimeoutExpired, json.JSONDecodeError, mjarm.ModelError) as e:
        print(f"crosscheck.py: error: {e}", file=sys.stderr)
        return 2
    failed = [(r["scenario"], q, e) for r in results for q, e in r["max_relative_error"].items()
              if not e <= args.tolerance]
    if args.json:
        print(json.dumps({"tolerance": args.tolerance, "results": results, "pass": not failed}))
    else:
        print(f"MuJoCo against `supervisor model`: the largest relative error over {args.states} random states "
              f"(seed {args.seed}); tolerance {args.tolerance:g}")
        print(f"  {'scenario':<10} {'arm':<26} " + " ".join(f"{q:>12}" for q in QUANTITIES))
        for r in results:
            print(f"  {r['scenario']:<10} {r['arm']:<26} "
                  + " ".join(f"{r['max_relative_error'][q]:>12.2e}" for q in QUANTITIES))
        print("PASS" if not failed else "FAIL: " + "; ".join(f"{s} {q} {e:.3g}" for s, q, e in failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
