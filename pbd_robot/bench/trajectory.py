"""``pbd-robot bench trajectory``: planned duration against the time-optimal duration of
the same joint path (TOPP-RA, velocity + acceleration limits only), and the time per
stage of planning a continuous demonstration end to end.

The synthetic demonstrations come from :func:`pbd_robot.testing.synthetic_demo` (the tests
use the same generator on small sets): a smooth path in front of the robot, tool pointing
down with a slowly varying tilt and yaw, seen by a camera at a known ``T_base_cam``;
tremor noise (white + an 8-12 Hz sway), optional outliers (jumps, poor fits), idle time at
the ends, and for the waypoint form dwells at known poses.
"""

from __future__ import annotations

import numpy as np

from ..testing import synthetic_demo
from . import format_table, write_results

TOPP_RATIO_BOUND = 1.3       # planned duration / time-optimal duration: the bound the README states


# -- the benchmark --------------------------------------------------------------------------

def topp_duration(q: np.ndarray, P: np.ndarray, limits, gridpoints: int = 2000) -> float:
    """Time-optimal duration [s] (TOPP-RA) along the cubic spline through joint knots q (K, 6)
    (parameter: cumulative joint-space chord length, as the planner's profile) under the
    joint velocity and acceleration limits and the TCP speed limit (through the TCP knot
    positions P (K, 3) [m]), starting and ending at rest. No jerk limit."""
    import toppra as ta  # benchmark-only dependency (pyproject extra "bench")
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    path = ta.SplineInterpolator(s, q)
    tcp = ta.SplineInterpolator(s, P)
    cons = [constraint.JointVelocityConstraint(np.stack([-limits.qd_max, limits.qd_max], 1)),
            constraint.JointAccelerationConstraint(np.stack([-limits.qdd_max, limits.qdd_max], 1))]
    if np.isfinite(limits.tcp_speed_max):
        # |p'(s)| sdot <= v_tcp, written as per-joint bounds |q_j'(s)| sdot <= |q_j'(s)| v_tcp / |p'(s)|
        def vlim(si):
            dq = np.abs(path(si, 1))
            v = np.minimum(limits.qd_max, dq * limits.tcp_speed_max / max(float(np.linalg.norm(tcp(si, 1))), 1e-12) + 1e-9)
            return np.stack([-v, v], 1)
        cons.append(constraint.JointVelocityConstraintVarying(vlim))
    inst = algo.TOPPRA(cons, path, gridpoints=np.linspace(0.0, s[-1], gridpoints))
    jt = inst.compute_trajectory(0.0, 0.0)
    if jt is None:
        raise RuntimeError("TOPP-RA found no parameterisation")
    return float(jt.duration)


def reference_duration(tr) -> float:
    """TOPP-RA's duration [s] of the joint path of a planned trajectory ``tr``: through its
    knots for a continuous path; for waypoints, leg by leg (each starts and ends at rest)
    through 60 of the leg's samples (a linear leg's dense knots are internal)."""
    if tr.mode == "continuous":
        return topp_duration(tr.q[tr.knots], tr.T_base_tcp[tr.knots][:, :3, 3], tr.limits)
    total = 0.0
    for a, b in zip(tr.knots[:-1], tr.knots[1:]):
        idx = np.unique(np.linspace(a, b, 60).round().astype(int))
        total += topp_duration(tr.q[idx], tr.T_base_tcp[idx][:, :3, 3], tr.limits)
    return total


CASES = (
    # name, generator arguments, plan arguments
    ("seam (gentle curve), continuous", dict(form="continuous", size_m=0.15, curviness=0.5), dict(mode="continuous")),
    ("curvy path, continuous", dict(form="continuous", size_m=0.12, curviness=1.0), dict(mode="continuous")),
    ("seam, noise-free tracking", dict(form="continuous", size_m=0.15, curviness=0.5, noise_m=0.0, sway_m=0.0,
                                       noise_rad=0.0), dict(mode="continuous")),
    ("curvy, noise-free tracking", dict(form="continuous", size_m=0.12, curviness=1.0, noise_m=0.0, sway_m=0.0,
                                        noise_rad=0.0), dict(mode="continuous")),
    ("waypoints, linear segments", dict(form="waypoints", n_waypoints=4), dict(mode="waypoints", segment="linear")),
    ("waypoints, joint (PTP) segments", dict(form="waypoints", n_waypoints=4), dict(mode="waypoints", segment="joint")),
)


def main(args) -> int:
    import time

    from ..kinematics import load_robot
    from ..trajectory import PlanRequest, check_limits, plan

    robot = load_robot(args.robot)
    rows, per_case = [], []
    for name, gen, plan_kw in CASES:
        ratios, durations, topps, devs, rdevs = [], [], [], [], []
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            n = args.samples if gen["form"] == "continuous" else 0
            sd = synthetic_demo(rng, n_samples=max(n, 10), n_outliers=10, n_poor=5, **gen)
            for speed in (1.0, 0.5):
                res = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, speed=speed, **plan_kw))
                tr = res.trajectory
                assert not check_limits(tr)
                ref = reference_duration(tr)
                ratios.append(tr.duration_s / ref)
                durations.append(tr.duration_s)
                topps.append(ref)
                devs.append(res.worst_deviation_m)
                rdevs.append(res.worst_deviation_rad)
        rows.append([name, f"{np.mean(durations):.2f}", f"{np.mean(topps):.2f}", f"{np.max(ratios):.3f}",
                     f"{np.mean(ratios):.3f}", "-" if np.all(np.isnan(devs)) else f"{np.nanmax(devs) * 1e3:.3f}",
                     "-" if np.all(np.isnan(rdevs)) else f"{np.degrees(np.nanmax(rdevs)):.3f}"])
        per_case.append({"case": name, "ratios": ratios, "durations_s": durations, "topp_s": topps,
                         "worst_deviation_m": devs, "worst_deviation_rad": rdevs})
    print(format_table(f"trajectory duration vs TOPP-RA (same joint path, same v/a/TCP limits; {args.seeds} demos x speed 1.0, 0.5)",
                       ["case", "ours s (mean)", "TOPP-RA s", "ratio max", "ratio mean", "worst dev mm", "deg"], rows))
    worst = max(max(c["ratios"]) for c in per_case)
    print(f"worst ratio {worst:.3f} (required <= {TOPP_RATIO_BOUND:g}): {'met' if worst <= TOPP_RATIO_BOUND else 'NOT met'}")

    # end to end: a continuous demonstration of args.samples samples
    stage_rows, totals, yard = [], [], []
    stage_sum: dict[str, list[float]] = {}
    for seed in range(args.seeds):
        sd = synthetic_demo(np.random.default_rng(100 + seed), "continuous", n_samples=args.samples,
                            n_outliers=10, n_poor=5)
        req = PlanRequest(sd.demo, robot, sd.T_base_cam, speed=0.5)
        t0 = time.perf_counter()
        res = plan(req)
        totals.append(time.perf_counter() - t0)
        for k, v in res.stage_s.items():
            stage_sum.setdefault(k, []).append(v)
        # yardstick: IK of every raw demonstration pose (what a planner without decimation does)
        T_base = sd.T_base_cam @ sd.demo.T_cam_tool
        t0 = time.perf_counter()
        robot.ik_path(T_base, robot.ik(T_base[0]))
        yard.append(time.perf_counter() - t0)
    for k, v in stage_sum.items():
        stage_rows.append([k, f"{np.median(v) * 1e3:.0f}"])
    stage_rows.append(["total (end to end)", f"{np.median(totals) * 1e3:.0f}"])
    stage_rows.append([f"yardstick: ik_path of all {args.samples} raw poses", f"{np.median(yard) * 1e3:.0f}"])
    print()
    print(format_table(f"planning a {args.samples}-sample continuous demonstration (median of {args.seeds})",
                       ["stage", "ms"], stage_rows))
    print(f"end to end {np.median(totals):.3f} s (required <= 1 s); "
          f"{np.median(totals) / np.median(yard):.2f} x the yardstick")
    path = write_results("trajectory", {
        "robot": args.robot, "samples": args.samples, "seeds": args.seeds,
        "topp_ratio": per_case, "topp_ratio_max": worst, "topp_ratio_bound": TOPP_RATIO_BOUND,
        "plan_total_s": totals, "plan_stage_s": stage_sum, "yardstick_ik_path_s": yard,
        "plan_over_yardstick": float(np.median(totals) / np.median(yard)),
    }, args.output)
    print(f"wrote {path}")
    return 0
