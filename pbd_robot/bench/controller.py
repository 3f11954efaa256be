"""``pbd-robot bench controller``: a long servoJ stream through the real ``ur_rtde`` client
to the controller stand-in (its own process), in real time.

Figures: client control-period timing (a period is *on time* when it lasts within half a
period of the nominal 2 ms: |period - dt| <= dt / 2), jitter |period - dt| p50/p99/max;
a yardstick loop that only waits
for its periods (same priority, measured in the same run: what the machine allows); the
machine's pauses (a loop that only reads the clock: gaps over dt / 2, which bound the
on-time fraction any loop can reach here); the stand-in's own control loop (ticks later than dt / 2 on its absolute schedule);
tracking (commanded vs actual while streaming, and the final joint error after the stream
holds its last sample and servoStop).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from ..robot.servo import SERVOJ_GAIN as GAIN
from ..robot.servo import SERVOJ_LOOKAHEAD_S as LOOKAHEAD_S   # the servoJ settings replay uses
from . import format_table, write_results

# controller watchdog of the URRobot path [s]: above the ~0.1 s scheduling stalls this
# shared VM shows now and then (the yardstick's max), so a stall is measured, not fatal
WATCHDOG_S = 0.5
RT_PRIORITY = 10     # SCHED_FIFO priority of the streaming loop, as ur_rtde advises for servo loops


def _realtime_priority(priority: int) -> bool:
    """Run the calling thread at SCHED_FIFO ``priority``; False if not permitted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


def demo_trajectory(q0: np.ndarray, duration_s: float, dt: float) -> np.ndarray:
    """Joint samples (N, 6) [rad] every dt [s]: from q0 to q0 + offset along a smoothstep,
    with a slow sine on top that fades in and out (zero velocity at both ends)."""
    t = np.arange(int(round(duration_s / dt)) + 1) * dt
    u = t / duration_s
    smooth = u * u * u * (10 - 15 * u + 6 * u * u)
    offset = np.array([0.3, -0.2, 0.3, -0.3, 0.4, 0.5])
    amp = np.array([0.2, 0.15, 0.2, 0.25, 0.25, 0.3])
    phase = np.linspace(0.0, math.pi, 6)
    wave = np.sin(2 * math.pi * 0.2 * t[:, None] + phase[None, :]) * np.sin(math.pi * u)[:, None] ** 2
    return q0[None, :] + smooth[:, None] * offset[None, :] + wave * amp[None, :]


def stream(host: str, duration_s: float, robot: str = "ur5e", via: str = "urrobot") -> dict:
    """Stream :func:`demo_trajectory` with servoJ to a stand-in at ``host``, through the
    ``URRobot`` backend (``via="urrobot"``: servoJ + kickWatchdog per period) or straight
    through rtde_control (``via="rtde"``); return raw figures (arrays) and summary numbers."""
    from ..kinematics import load_robot
    model = load_robot(robot)
    dt = model.period_s
    if via == "urrobot":
        from ..robot.ur import URRobot, URSettings
        link = URRobot(host, model, period_s=dt,
                       settings=URSettings(lookahead_time_s=LOOKAHEAD_S, gain=GAIN, watchdog_s=WATCHDOG_S))

        def finish():
            state = link.state()
            if link.fault():
                raise RuntimeError(f"the stream was stopped: {link.fault()} (robot state {state.value})")
            link.stop()
        read_q = link.joint_positions
        servo = link.servo
        prepare = lambda q: link.move_joint(q, 1.0, 1.0)
        close = link.close
    elif via == "rtde":
        import rtde_control
        import rtde_receive
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host)
        read_q = lambda: np.asarray(r.getActualQ())

        def servo(q):
            t_start = c.initPeriod()
            if not c.servoJ(list(q), 0.0, 0.0, dt, LOOKAHEAD_S, GAIN):
                raise RuntimeError("servoJ refused by the controller")
            c.waitPeriod(t_start)
        prepare = lambda q: c.moveJ(list(q), 1.0, 1.0)
        finish = lambda: c.servoStop(10.0)

        def close():
            c.stopScript()
            c.disconnect()
            r.disconnect()
    else:
        raise ValueError(f"via must be 'urrobot' or 'rtde', got {via!r}")
    realtime = False
    try:
        q0 = read_q()
        prepare(q0)
        Q = demo_trajectory(q0, duration_s, dt)
        n = len(Q)
        starts = np.empty(n)
        actual = np.empty((n, 6))
        realtime = _realtime_priority(RT_PRIORITY)
        for k in range(n):
            starts[k] = time.perf_counter()
            servo(Q[k])
            actual[k] = read_q()
        for _ in range(int(round(0.5 / dt))):     # hold the last sample while servoJ catches up
            servo(Q[-1])
        if realtime:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        finish()
        time.sleep(0.2)
        q_final = read_q()
    finally:
        if realtime:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        close()
    periods = np.diff(starts)
    lag = int(round(LOOKAHEAD_S / dt))
    return {"dt": dt, "via": via, "periods_s": periods, "client_realtime": realtime, "q_cmd": Q, "q_actual": actual,
            "q_final": q_final, "final_error_rad": float(np.max(np.abs(q_final - Q[-1]))),
            "tracking_error_rad": float(np.max(np.abs(actual - Q))),
            "tracking_error_lag_comp_rad": float(np.max(np.abs(actual[lag:] - Q[:-lag]))) if lag else float("nan")}


def yardstick_periods(n: int, dt: float, realtime: bool) -> np.ndarray:
    """Periods [s] of a loop that does nothing but wait for the next period (same waiting
    scheme and priority as the stream): what this machine allows, measured in the same run."""
    rt = realtime and _realtime_priority(RT_PRIORITY)
    try:
        starts = np.empty(n)
        nxt = time.perf_counter()
        for k in range(n):
            starts[k] = time.perf_counter()
            nxt += dt
            while True:
                d = nxt - time.perf_counter()
                if d <= 0:
                    break
                if d > 2e-4:
                    time.sleep(d - 2e-4)
    finally:
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return np.diff(starts)


def machine_pauses(duration_s: float, dt: float, realtime: bool) -> dict:
    """Gaps in a loop that does nothing but read the clock for ``duration_s`` [s] (same
    priority as the stream): how often and how long this machine pauses a running process.
    Each gap longer than dt / 2 makes at least one control period late, so
    ``best_on_time_fraction`` = 1 - (such gaps) / (periods in the run) bounds what any
    loop can reach here."""
    rt = realtime and _realtime_priority(RT_PRIORITY)
    gaps = []
    try:
        clock = time.perf_counter
        t0 = prev = clock()
        while prev - t0 < duration_s:
            now = clock()
            if now - prev > 0.5 * dt:
                gaps.append(now - prev)
            prev = now
    finally:
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    g = np.asarray(gaps)
    return {"duration_s": duration_s, "gaps_over_half_period": int(len(g)), "max_gap_s": float(g.max(initial=0.0)),
            "time_lost_s": float(g.sum()), "best_on_time_fraction": 1.0 - len(g) * dt / duration_s}


def timing_figures(periods_s: np.ndarray, dt: float) -> dict:
    jitter = np.abs(periods_s - dt)
    return {"periods": int(len(periods_s)), "on_time_fraction": float(np.mean(jitter <= 0.5 * dt)),
            "jitter_p50_s": float(np.percentile(jitter, 50)), "jitter_p99_s": float(np.percentile(jitter, 99)),
            "jitter_max_s": float(np.max(jitter)), "mean_period_s": float(np.mean(periods_s))}


def run(duration_s: float = 30.0, robot: str = "ur5e", host: str = "127.0.0.1", output=None,
        via: str = "urrobot") -> int:
    from ..errors import InputError
    from ..sim.ur_controller import ControllerProcess

    if not duration_s > 0:
        raise InputError(f"--duration-s must be positive, got {duration_s}")
    with ControllerProcess(robot=robot, host=host) as ctl:
        before = ctl.state()
        res = stream(ctl.host, duration_s, robot=robot, via=via)
        after = ctl.state()
    tim = timing_figures(res["periods_s"], res["dt"])
    yard = timing_figures(yardstick_periods(int(min(duration_s, 10.0) / res["dt"]), res["dt"], res["client_realtime"]),
                          res["dt"])
    pauses = machine_pauses(min(duration_s, 10.0), res["dt"], res["client_realtime"])
    ticks = after["ticks"] - before["ticks"]
    late = after["late_ticks"] - before["late_ticks"]
    server = {"ticks": ticks, "late_ticks": late, "on_time_fraction": 1.0 - late / max(ticks, 1),
              "max_lateness_s": after["max_lateness_s"]}
    rows = [
        ["client periods on time", f"{tim['on_time_fraction'] * 100:.3f} %", ">= 99.9 %"],
        ["client jitter p50 / p99 / max", f"{tim['jitter_p50_s'] * 1e6:.0f} / {tim['jitter_p99_s'] * 1e6:.0f} / "
                                          f"{tim['jitter_max_s'] * 1e6:.0f} us", ""],
        ["yardstick (empty loop) periods on time", f"{yard['on_time_fraction'] * 100:.3f} %", ""],
        ["yardstick jitter p50 / p99 / max", f"{yard['jitter_p50_s'] * 1e6:.0f} / {yard['jitter_p99_s'] * 1e6:.0f} / "
                                             f"{yard['jitter_max_s'] * 1e6:.0f} us", ""],
        ["machine pauses (a loop only reading the clock)",
         f"{pauses['gaps_over_half_period']} over {res['dt'] * 500:.0f} ms in {pauses['duration_s']:g} s, "
         f"longest {pauses['max_gap_s'] * 1e3:.1f} ms", ""],
        ["best any loop can be on time here", f"{pauses['best_on_time_fraction'] * 100:.3f} %", ""],
        ["on-time ratio client / yardstick", f"{tim['on_time_fraction'] / max(yard['on_time_fraction'], 1e-9):.4f}", "1"],
        ["client loop at real-time priority", "yes" if res["client_realtime"] else "no (not permitted)", ""],
        ["client rate / nominal", f"{res['dt'] / tim['mean_period_s']:.4f}", "1"],
        ["stand-in ticks on time", f"{server['on_time_fraction'] * 100:.3f} % of {ticks}", ">= 99.9 %"],
        ["stand-in max lateness", f"{server['max_lateness_s'] * 1e3:.2f} ms", ""],
        ["tracking error (raw / lag-compensated)", f"{res['tracking_error_rad']:.4f} / "
                                                   f"{res['tracking_error_lag_comp_rad']:.4f} rad", ""],
        ["final joint error", f"{res['final_error_rad']:.2e} rad", "<= 1e-3 rad"],
    ]
    print(format_table(f"controller stand-in: {duration_s:g} s servoJ stream at {1 / res['dt']:g} Hz via {via} "
                       f"(lookahead {LOOKAHEAD_S} s, gain {GAIN:g}), {robot}", ["figure", "value", "goal"], rows))
    path = write_results("controller", {
        "robot": robot, "via": via, "duration_s": duration_s, "lookahead_s": LOOKAHEAD_S, "gain": GAIN,
        "client": tim, "yardstick": yard, "machine_pauses": pauses, "client_realtime": res["client_realtime"], "stand_in": server, "final_error_rad": res["final_error_rad"],
        "tracking_error_rad": res["tracking_error_rad"],
        "tracking_error_lag_comp_rad": res["tracking_error_lag_comp_rad"]}, output)
    print(f"wrote {path}")
    return 0
