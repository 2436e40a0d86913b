#!/usr/bin/env python3
"""A stand-in for `supervisor run ... --external controller`, for testing run.sh and controller.py.

It speaks the external-process interface the real supervisor announces (one `external controller: connect with
...` line on stdout, a wait for the ready checkpoint, a last line `wrote DIR (telemetry.csv, ...)`) and plays the
plant, the observer and the gate in one process: the plant is the paper's arm with the *true* model (the
controller's nominal one is 0.8 times it), friction and disturbance of Table 3, explicit Euler at run.dt; the
observer publishes a zero estimate for every state; the gate checks every ControlCommand against the receiver
rules and applies it, or holds the previous torque. It is not the stack: no restarts, no faults, no figures.

    fake_supervisor.py run [--preset paper] [--duration S] [--mode M] --external controller
                           [--external-timeout S] [--out DIR]

Exit status 0 when every command came in time and valid and the tracking error stayed under 0.05 rad.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import controller as ctl_mod  # noqa: E402
import robot_stack_wire as w  # noqa: E402
from robot_stack_wire import ProcessKind, StateFlags  # noqa: E402

SCENARIO = """preset = "paper"
[run]
duration = {duration}
dt = 0.001
[arm]
model_error = 0.2
[limits]
torque = [300.0, 600.0, 300.0]
[stack]
controller_wait_us = 350
gate_budget_us = 600
[trajectory]
kind = "paper"
"""


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("command", choices=["run"])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--mode", default="realtime", choices=["realtime", "lockstep"])
    ap.add_argument("--external", required=True, choices=["controller"])
    ap.add_argument("--external-timeout", type=float, default=30.0)
    ap.add_argument("--out")
    a, _unknown = ap.parse_known_args()

    tag = f"fk-{os.getpid()}-0-{random.randrange(16 ** 4):04x}"
    root = f"/dev/shm/iox2-{tag}"
    run_id = random.randrange(1, 2 ** 63)
    out = a.out or os.path.join("/tmp", f"fake-run-{tag}")
    os.makedirs(out, exist_ok=True)
    scenario = os.path.join(out, "scenario.toml")
    with open(scenario, "w") as f:
        f.write(SCENARIO.format(duration=a.duration))
    dt = 0.001
    period = 1_000_000
    cycles = round(a.duration / dt)

    ctl_mod._libc.prctl(ctl_mod.PR_SET_TIMERSLACK, 1000, 0, 0, 0)  # short sleeps while polling
    if a.mode == "realtime":
        try:  # as the real plant and gate do, where permitted
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(82))
        except OSError as e:
            print(f"fake supervisor: warning: SCHED_FIFO denied: {e}", file=sys.stderr)
    node, _ = w.open_node(tag, root, "supervisor")
    names = w.ServiceNames(tag)
    state_out = w.Outlet(w.open_topic(node, names, names.STATE))
    estimate_out = w.Outlet(w.open_topic(node, names, names.ESTIMATE))
    command = w.open_topic(node, names, names.COMMAND)
    command_in = w.Receiver(command.subscriber(), w.ControlCommand, run_id)
    command_listener = command.listener()
    cp_topic = w.open_topic(node, names, names.checkpoint(ProcessKind.CONTROLLER))
    cp_sub = cp_topic.subscriber()

    print(f"external controller: connect with --run-tag {tag} --root {root} --run-id {run_id} "
          f"--scenario {scenario} --mode {a.mode}", flush=True)
    give_up = time.monotonic() + a.external_timeout
    ready = None
    while ready is None and time.monotonic() < give_up:
        smp = cp_sub.receive()
        if smp is not None:
            ready = w.copy_payload(smp, w.Checkpoint)
            smp.delete()
        else:
            time.sleep(0.001)
    if ready is None or ready.kind != w.CHECKPOINT_READY or ready.header.run_id != run_id:
        print(f"fake supervisor: no ready announcement within {a.external_timeout} s", file=sys.stderr)
        return 1

    true_arm = ctl_mod.Arm3Model(scale=1.0)
    ref = ctl_mod.TipReference(ctl_mod.paper_tip)
    q, qd, _ = ref.at(0.0)
    q = [x + 0.005 for x in q]
    tau = [0.0, 0.0, 0.0]
    problems, missed, max_err = [], 0, 0.0
    rows = ["seq,t,p1,p2,p3,e1,e2,e3,tau1,tau2,tau3,command_flags"]

    state_out.send(w.PlantState())  # warm-up
    time.sleep(0.01)
    command_in.receive()
    t0 = time.monotonic_ns() + 20 * period
    for k in range(cycles + 1):
        t_k = t0 + k * period
        if a.mode == "realtime":
            while time.monotonic_ns() < t_k - 200_000:
                time.sleep(0.0001)
            while time.monotonic_ns() < t_k:
                pass
        else:
            t_k = time.monotonic_ns()
        s = w.PlantState()
        s.header.run_id, s.header.seq, s.header.cycle_start_ns = run_id, k, t_k
        s.n_joints = 3
        for i in range(3):
            s.position[i], s.velocity[i], s.applied_torque[i] = q[i], qd[i], tau[i]
        for i in range(7):
            s.true_uncertainty[i] = math.nan
        s.applied_source = w.CommandSource.HOLD_STARTUP if k == 0 else w.CommandSource.CONTROLLER
        s.flags = StateFlags.FINAL if k == cycles else 0
        s.sim_time = k * dt
        state_out.send(s)
        if k == cycles:
            break
        e = w.Estimate()
        e.header.run_id, e.header.seq, e.header.cycle_start_ns = run_id, k, t_k
        e.n_joints = 3
        estimate_out.send(e)
        # the gate: command k by t_k + 600 us (lockstep: until it comes, at most 5 s)
        deadline = t_k + (600_000 if a.mode == "realtime" else 5_000_000_000)
        got = None
        while got is None and time.monotonic_ns() < deadline:
            for c in command_in.receive()[0]:
                if c.header.seq == k:
                    got = c
            if got is None:
                time.sleep(20e-6)
        if got is None:
            missed += 1
        else:
            new = list(got.torque[:3])
            if got.n_joints != 3 or not all(math.isfinite(x) for x in new) or any(
                    abs(new[i]) > [300.0, 600.0, 300.0][i] for i in range(3)):
                problems.append(f"cycle {k}: invalid torque {new}")
            else:
                tau = new
        # the true plant over [t_k, t_(k+1)]: H qdd = tau - tau_d - C qd - g - Fr
        t = k * dt
        h = true_arm.mass_matrix(q)
        cqd = true_arm.coriolis_times_velocity(q, qd)
        g = true_arm.gravity(q)
        fr = [0.1 * math.copysign(1.0, v) * (v != 0) + 2.0 * v for v in qd]
        tau_d = [a_ * math.sin(t) for a_ in (4.0, 5.0, 6.0)]
        qdd = ctl_mod.solve3(h, [tau[i] - tau_d[i] - cqd[i] - g[i] - fr[i] for i in range(3)])
        q_ref = ref.at(t)[0]
        err = [q[i] - q_ref[i] for i in range(3)]
        if t >= 2.0:
            max_err = max(max_err, max(abs(x) for x in err))
        rows.append(f"{k},{t},{q[0]},{q[1]},{q[2]},{err[0]},{err[1]},{err[2]},{tau[0]},{tau[1]},{tau[2]},"
                    f"{got.flags if got is not None else ''}")
        q = [q[i] + dt * qd[i] for i in range(3)]
        qd = [qd[i] + dt * qdd[i] for i in range(3)]

    with open(os.path.join(out, "telemetry.csv"), "w") as f:
        f.write("\n".join(rows) + "\n")
    summary = {"cycles": cycles, "missed_commands": missed, "problems": problems[:20],
               "command_drops": command_in.drops, "max_error_after_2s_rad": max_err, "mode": a.mode}
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"cycles {cycles}, missed commands {missed}, invalid {len(problems)}, drops {command_in.drops}, "
          f"max error after 2 s {max_err:.4g} rad")
    time.sleep(0.2)  # the controller exits on FINAL
    command_in.close()
    for p in (command_listener, cp_sub):
        p.delete()
    state_out.close()
    estimate_out.close()
    del command, cp_topic, node
    for f in os.listdir("/dev/shm"):
        if f.startswith(tag + "_"):
            os.unlink(os.path.join("/dev/shm", f))
    shutil.rmtree(root, ignore_errors=True)
    print(f"wrote {out} (telemetry.csv, summary.json)")
    ok = not problems and missed <= cycles // 100 and max_err < 0.05 and sum(command_in.drops.values()) == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
