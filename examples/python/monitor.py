#!/usr/bin/env python3
"""Attach to a running stack and check its samples against docs/protocol.md.

    monitor.py --run-tag TAG --root ROOT --run-id ID [--seconds 3] [--publish-command]

Opens the run's state, estimate, command and actuator topics as an extra subscriber (so a wrong type name, size or
alignment fails here with IncompatibleTypes), reads for a while, and checks every sample: check(), run id, strictly
increasing seq, n_joints 3, finite values. With --publish-command it also publishes ControlCommands of its own on
the command topic (the supervisor drops them as `foreign`) and validates them as re-read by its own subscriber.
Find TAG, ROOT and ID of a running stack with `ps -eo args | grep controller-proc`.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import robot_stack_wire as w  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--run-tag", required=True)
    ap.add_argument("--root")
    ap.add_argument("--run-id", required=True, type=int)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--publish-command", action="store_true")
    a = ap.parse_args()
    w.self_check()
    node, _ = w.open_node(a.run_tag, a.root, "pymonitor")
    names = w.ServiceNames(a.run_tag)
    topics = {t: w.open_topic(node, names, t) for t in (names.STATE, names.ESTIMATE, names.COMMAND, names.ACTUATOR)}
    subs = {t: topics[t].subscriber() for t in topics}
    outlet = w.Outlet(topics[names.COMMAND]) if a.publish_command else None
    last = {t: None for t in topics}
    counts = {t: 0 for t in topics}
    problems = []
    own_sent = own_seen = 0
    pid = os.getpid()
    end = time.monotonic() + a.seconds
    while time.monotonic() < end:
        for t, sub in subs.items():
            while True:
                smp = sub.receive()
                if smp is None:
                    break
                v = w.copy_payload(smp, topics[t].payload)
                from_me = w.sample_pid(smp) == pid
                smp.delete()
                if v.header.run_id == w.WARMUP_RUN_ID:
                    continue
                reason = w.check(v)
                if reason:
                    problems.append(f"{t} seq {v.header.seq}: malformed: {reason}")
                if v.header.run_id != a.run_id:
                    problems.append(f"{t} seq {v.header.seq}: run id {v.header.run_id}")
                if from_me:
                    own_seen += 1
                    continue
                if last[t] is not None and v.header.seq <= last[t]:
                    problems.append(f"{t}: seq {v.header.seq} after {last[t]}")
                last[t] = v.header.seq
                counts[t] += 1
                if v.n_joints != 3:
                    problems.append(f"{t} seq {v.header.seq}: n_joints {v.n_joints}")
                arrays = {"state": ("position", "velocity", "applied_torque"), "estimate": ("delta_hat",),
                          "command": ("torque",), "actuator": ("torque",)}[t]
                for name in arrays:
                    if not all(math.isfinite(x) for x in getattr(v, name)[:v.n_joints]):
                        problems.append(f"{t} seq {v.header.seq}: {name} not finite")
                if t == names.STATE and outlet is not None:
                    c = w.ControlCommand()
                    c.header.run_id, c.header.seq = a.run_id, v.header.seq
                    c.header.cycle_start_ns = v.header.cycle_start_ns
                    c.n_joints = 3
                    c.estimate_seq = v.header.seq
                    outlet.send(c)
                    own_sent += 1
        time.sleep(0.0005)
    for t in topics:
        print(f"{t}: {counts[t]} samples, last seq {last[t]}")
    if outlet is not None:
        print(f"own commands: {own_sent} sent, {own_seen} re-read")
    print(f"{len(problems)} problems")
    for p in problems[:20]:
        print("  " + p)
    if outlet is not None:
        outlet.close()
    subs.clear()
    topics.clear()
    return 1 if problems or min(counts[names.STATE], counts[names.ESTIMATE]) == 0 else 0


if __name__ == "__main__":
    sys.exit(main())
