#!/usr/bin/env python3
"""The controller comparison of docs/results.md: every shipped arm, every controller (APPTMC, SMC, TSMC, FTSMC
and the computed-torque PD), with the stack's plant and with MuJoCo as the plant, with the arm's friction as
shipped and with an unmodelled 1 kg payload at the Panda's and the UR5's flange.

    tools/comparison.py [--out DIR] [--duration S] [--no-mujoco]

The stack's plant rows are `supervisor offline` runs (lockstep runs of the stack give them bit for bit); the
MuJoCo rows are lockstep runs through `examples/mujoco/run.sh`. Prints the markdown table on stdout, and writes
it with every run's summary under DIR (default runs/comparison-<time>). Standard library only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONTROLLERS = ["apptmc", "smc", "tsmc", "ftsmc", "ctpd"]
# (label, shipped scenario, payload kg at the tip link's origin, or None)
CASES = [
    ("arm3", "paper", None),
    ("UR5", "ur5", None),
    ("UR5 + 1 kg", "ur5", 1.0),
    ("Panda", "panda", None),
    ("Panda + 1 kg", "panda", 1.0),
]


def log(msg: str) -> None:
    print(f"comparison.py: {msg}", file=sys.stderr, flush=True)


def supervisor() -> str:
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(REPO, "target"))
    return os.environ.get("SUPERVISOR", os.path.join(target, "release", "supervisor"))


def scenario_file(out: str, name: str, payload) -> str:
    """A scenario file for the case: the shipped one, with the payload added to its [uncertainty]."""
    if name == "paper":
        text = 'preset = "tuned"\n'
    else:
        with open(os.path.join(REPO, "control-scenario", "scenarios", f"{name}.toml")) as f:
            text = f.read()
    if payload is not None:
        if "\n[uncertainty]\n" not in text:
            raise SystemExit(f"comparison.py: {name}.toml has no [uncertainty] section to add the payload to")
        text = text.replace("\n[uncertainty]\n", f"\n[uncertainty]\npayload_mass = {payload}\n", 1)
    path = os.path.join(out, f"{name}-{'bare' if payload is None else f'{payload}kg'}.toml")
    with open(path, "w") as f:
        f.write(text)
    return path


def run(cmd, what: str) -> None:
    done = subprocess.run(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise SystemExit(f"comparison.py: {what} failed ({done.returncode}):\n{done.stderr[-3000:]}")


def figures(summary_dir: str) -> dict:
    with open(os.path.join(summary_dir, "summary.json")) as f:
        s = json.load(f)
    rmse = s["rmse"]["joint"]
    return {
        "rmse_max": max(rmse),
        "max_error": max(s["max_error_after"]),
        "violations": s["ppf_violations"],
        "holds": s["hold_cycles"],
        "lost": s.get("lost_cycles", 0),
        "chattering": max(s["chattering"]["mean"]),
    }


def cell(f) -> str:
    if f is None:
        return "| | | |"
    held = f" ({f['holds']} held)" if f["holds"] else ""
    return f"| {f['rmse_max']:.2e} | {f['max_error']:.2e} | {f['violations']}{held} | {f['chattering']:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="output folder (default runs/comparison-<time>)")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run (default 20)")
    ap.add_argument("--no-mujoco", action="store_true", help="only the stack's plant")
    args = ap.parse_args()
    out = os.path.abspath(args.out or os.path.join(REPO, "runs", time.strftime("comparison-%Y%m%d-%H%M%S")))
    os.makedirs(out, exist_ok=True)
    if not os.path.exists(supervisor()):
        raise SystemExit(f"comparison.py: {supervisor()} is missing: cargo build --release --workspace --locked")
    results = {}
    for label, name, payload in CASES:
        path = scenario_file(out, name, payload)
        for controller in CONTROLLERS:
            key = f"{label} / {controller}"
            tag = os.path.splitext(os.path.basename(path))[0] + f"-{controller}"
            stack_dir = os.path.join(out, tag + "-stack")
            log(f"{key}: the stack's plant")
            run([supervisor(), "offline", "--scenario", path, "--controller", controller,
                 "--duration", str(args.duration), "--out", stack_dir], f"{key} offline")
            row = {"stack": figures(stack_dir), "mujoco": None}
            if not args.no_mujoco:
                mj_dir = os.path.join(out, tag + "-mujoco")
                log(f"{key}: MuJoCo")
                run([os.path.join(REPO, "examples", "mujoco", "run.sh"), "--scenario", path, "--mode", "lockstep",
                     "--duration", str(args.duration), "--controller", controller, "--out", mj_dir],
                    f"{key} with MuJoCo")
                row["mujoco"] = figures(mj_dir)
            results[key] = row
    lines = [
        f"Runs of {args.duration:g} s; RMSE and largest error over t >= 2 s, worst joint (rad); band violations "
        "in cycles against the paper's band (14), with the cycles held in brackets; chattering: the mean |tau_k - "
        "tau_(k-1)| after 2 s, worst joint (N m). arm3 runs the `tuned` preset (Table 3's sign friction in the "
        "stack's plant, MuJoCo's frictionloss in MuJoCo).",
        "",
        "| arm | controller | RMSE | max error | band violations | chattering "
        "| RMSE (MuJoCo) | max error (MuJoCo) | band violations (MuJoCo) | chattering (MuJoCo) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, _, _ in CASES:
        for controller in CONTROLLERS:
            row = results[f"{label} / {controller}"]
            lines.append(f"| {label} | {controller.upper()} {cell(row['stack'])} {cell(row['mujoco'])} |")
    table = "\n".join(lines) + "\n"
    with open(os.path.join(out, "comparison.md"), "w") as f:
        f.write(table)
    with open(os.path.join(out, "comparison.json"), "w") as f:
        json.dump(results, f, indent=1)
    sys.stdout.write(table)
    log(f"wrote {out}/comparison.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
