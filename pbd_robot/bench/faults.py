"""``pbd-robot bench faults``: protective stops injected mid-stream through the real
``ur_rtde`` client and the controller stand-in, ``--runs`` times; how often the replay
names the cause right ("protective stop"), the sample where it stopped against the sample
the stop was injected at, and the stop's delay.

Each run connects (uploading the control script), dry-runs and streams a short planned
trajectory the way ``replay`` does, injects a protective stop at a random sample through
the stand-in's test port, then unlocks it on the dashboard. The stand-in's two RTDE
connections see the stop in their own next packages: the control interface may see the
paused script a period before the receive interface sees the safety status.
"""

from __future__ import annotations

import os
import socket
import time

import numpy as np

from . import format_table, write_results

UNLOCK_DELAY_S = 0.2
WATCHDOG_S, STALL_S = 0.5, 0.25      # as the sim tests: this shared machine pauses processes for tens of ms


def _dashboard(host: str, line: str) -> str:
    from ..sim.ur_controller import DASHBOARD_PORT
    with socket.create_connection((host, DASHBOARD_PORT), timeout=2.0) as s:
        f = s.makefile("rb")
        f.readline()
        s.sendall((line + "\n").encode())
        return f.readline().decode().strip()


def _unlock(host: str, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while _dashboard(host, "safetystatus") != "Safetystatus: NORMAL":
        if time.monotonic() > deadline:
            raise RuntimeError("the stand-in's protective stop could not be unlocked")
        _dashboard(host, "unlock protective stop")
        time.sleep(0.05)


def run(runs: int = 20, robot: str = "ur5e", host: str = "127.0.0.1", seed: int = 0, output=None) -> int:
    from ..bench.dryrun import waypoint_trajectory
    from ..dryrun import DryRunSettings, dry_run
    from ..errors import InputError
    from ..kinematics import load_robot
    from ..robot import connect_robot, stream
    from ..robot.ur import URSettings
    from ..sim.ur_controller import ControllerProcess

    if runs < 1:
        raise InputError(f"--runs must be at least 1, got {runs}")
    model = load_robot(robot)
    traj = waypoint_trajectory(model, 0.6, seed=4)
    approval = dry_run(traj, DryRunSettings(tracking=False), model)
    rehearse = lambda a: dry_run(a, DryRunSettings(tracking=False), model)   # noqa: E731
    rng = np.random.default_rng(seed)
    rows = []
    with ControllerProcess(robot=robot, host=host, unlock_delay_s=UNLOCK_DELAY_S) as ctl:
        for i in range(runs):
            k_fault = int(rng.integers(50, len(traj) - 100))
            injected = []

            def inject(k, t, dev):
                if k == k_fault and not injected:
                    injected.append(ctl.control("protective_stop"))
            with connect_robot(f"ur://{ctl.host}", model, traj.period_s,
                               settings=URSettings(watchdog_s=WATCHDOG_S)) as arm:
                rep = stream(arm, traj, approval=approval, rehearse=rehearse, on_period=inject,
                             stall_timeout_s=STALL_S)
            _unlock(ctl.host)
            rows.append({"run": i, "injected_at_sample": k_fault, "stopped_sample": rep.stopped_sample,
                         "cause": rep.cause, "state": rep.state, "named_right": rep.cause == "protective stop"
                         and rep.state == "protective stop"})
    right = sum(r["named_right"] for r in rows)
    late = np.array([r["stopped_sample"] - r["injected_at_sample"] for r in rows if r["stopped_sample"] is not None])
    causes = sorted({r["cause"] for r in rows})
    table = [["protective stops named 'protective stop'", f"{right} of {runs}", f"{runs} of {runs}"],
             ["stopped after the injection, periods (median / max)",
              f"{np.median(late):.0f} / {late.max():.0f}" if len(late) else "-", ""],
             ["causes reported", "; ".join(causes), ""]]
    print(format_table(f"protective stop mid-stream through ur_rtde and the stand-in, {runs} runs, {robot}; "
                       f"load {os.getloadavg()[0]:.2f}", ["figure", "value", "goal"], table))
    path = write_results("faults", {"robot": robot, "runs": runs, "named_right": right, "causes": causes,
                                    "runs_detail": rows, "load_1min": os.getloadavg()[0]}, output)
    print(f"wrote {path}")
    return 0 if right == runs else 1
