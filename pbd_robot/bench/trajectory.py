"""``pbd-robot bench trajectory``: planned duration against the time-optimal duration of
the same joint path (TOPP-RA, velocity + acceleration limits only), the share of random
demonstrations in the default cell (some near the table) whose plans pass their dry run,
and the time per stage of planning a continuous demonstration end to end, with and
without stops. Every figure is computed on plans that pass their dry run only.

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


def random_cell_demo(seed: int, n_samples: int = 300):
    """A random small continuous demonstration around a UR5e (the base frame's x -0.5..0.5 m,
    |y| 0.25..0.55 m), in every third case 7-12 cm above the table, else 15-40 cm."""
    rng = np.random.default_rng(seed)
    low = seed % 3 == 0
    c = np.array([rng.uniform(-0.5, 0.5), rng.uniform(0.25, 0.55) * rng.choice([-1, 1]),
                  rng.uniform(0.07, 0.12) if low else rng.uniform(0.15, 0.4)])
    return synthetic_demo(rng, "continuous", n_samples=n_samples, size_m=0.08, centre_m=c), low


def cell_sweep(robot, n: int, cell=None) -> dict:
    """Plan ``n`` random demonstrations (:func:`random_cell_demo`) in ``cell`` (default: the
    default Cell, a table at z = 0) and dry-run each plan: counts of plans passing, failing,
    refused because no configuration is clear (or for another reason, named), and the
    TOPP-RA ratio of the passing ones."""
    from ..dryrun import DryRunSettings, dry_run
    from ..errors import PlanError
    from ..sim.arm import Cell
    from ..trajectory import PlanRequest, plan
    cell = Cell() if cell is None else cell
    out = {"n": n, "passed": 0, "failed": [], "no_clear_configuration": [], "refused_other": [], "ratios": [],
           "near_table": 0, "near_table_passed": 0}
    for seed in range(n):
        sd, low = random_cell_demo(seed)
        out["near_table"] += int(low)
        try:
            tr = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, cell=cell)).trajectory
        except PlanError as e:
            key = "no_clear_configuration" if "no configuration" in str(e) else "refused_other"
            out[key].append((seed, str(e)[:300]))
            continue
        rep = dry_run(tr, DryRunSettings(cell=cell), robot)
        if rep.passed:
            out["passed"] += 1
            out["near_table_passed"] += int(low)
            out["ratios"].append(tr.duration_s / reference_duration(tr))
        else:
            out["failed"].append((seed, str(rep.first)))
    return out


def main(args) -> int:
    import os
    import time

    from ..dryrun import DryRunSettings, dry_run
    from ..kinematics import load_robot
    from ..sim.arm import Cell
    from ..trajectory import PlanRequest, check_limits, plan

    robot = load_robot(args.robot)
    cell = Cell()
    rows, per_case = [], []
    failed_dry_runs = []
    for name, gen, plan_kw in CASES:
        ratios, durations, topps, devs, rdevs = [], [], [], [], []
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            n = args.samples if gen["form"] == "continuous" else 0
            sd = synthetic_demo(rng, n_samples=max(n, 10), n_outliers=10, n_poor=5, **gen)
            for speed in (1.0, 0.5):
                res = plan(PlanRequest(sd.demo, robot, sd.T_base_cam, speed=speed, cell=cell, **plan_kw))
                tr = res.trajectory
                assert not check_limits(tr)
                rep = dry_run(tr, DryRunSettings(cell=cell), robot)
                if not rep.passed:      # figures only on plans that pass their dry run
                    failed_dry_runs.append(f"{name}, seed {seed}, speed {speed}: {rep.first}")
                    continue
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
    worst = max(max(c["ratios"]) for c in per_case if c["ratios"])
    print(f"worst ratio {worst:.3f} (required <= {TOPP_RATIO_BOUND:g}): {'met' if worst <= TOPP_RATIO_BOUND else 'NOT met'}"
          f"; {len(failed_dry_runs)} plan(s) failed their dry run and are not counted"
          + "".join(f"\n  {x}" for x in failed_dry_runs))

    # random demonstrations in the default cell, some near the table
    sweep = cell_sweep(robot, args.cell_demos, cell)
    clear = sweep["n"] - len(sweep["no_clear_configuration"]) - len(sweep["refused_other"])
    r = np.asarray(sweep["ratios"])
    print()
    print(format_table(f"{sweep['n']} random demonstrations in the default cell ({sweep['near_table']} of them "
                       f"7-12 cm above the table)", ["", "count"],
                       [["planned and passed the dry run", sweep["passed"]],
                        ["... of those near the table", sweep["near_table_passed"]],
                        ["planned, failed the dry run", len(sweep["failed"])],
                        ["refused: no configuration clear of the cell", len(sweep["no_clear_configuration"])],
                        ["refused for another reason", len(sweep["refused_other"])],
                        ["TOPP-RA ratio of the passing plans, max / mean",
                         f"{r.max():.3f} / {r.mean():.3f}" if len(r) else "-"]]))
    print(f"share passing their dry run where a configuration is clear: {sweep['passed']}/{clear}"
          + "".join(f"\n  failed: seed {k}: {w}" for k, w in sweep["failed"])
          + "".join(f"\n  refused: seed {k}: {w}" for k, w in sweep["no_clear_configuration"] + sweep["refused_other"]))

    # end to end: a continuous demonstration of about args.samples samples, without and with stops
    timing = {}
    for kind in ("no stops", "with stops"):
        stage_rows, totals, cpu, yard, yard_cpu, samples = [], [], [], [], [], []
        stage_sum: dict[str, list[float]] = {}
        for seed in range(args.seeds):
            rng = np.random.default_rng(100 + seed)
            if kind == "no stops":
                sd = synthetic_demo(rng, "continuous", n_samples=args.samples, n_outliers=10, n_poor=5)
            else:   # dwells of 1 s at 8 poses, moves between them, at the rate that gives about args.samples
                sd = synthetic_demo(rng, "waypoints", n_waypoints=8, rate_hz=args.samples / 16.0, n_outliers=10,
                                    n_poor=5)
            req = PlanRequest(sd.demo, robot, sd.T_base_cam, speed=0.5, cell=cell)
            t0, c0 = time.perf_counter(), time.process_time()
            res = plan(req)
            elapsed, cpu_s = time.perf_counter() - t0, time.process_time() - c0
            if not dry_run(res.trajectory, DryRunSettings(cell=cell), robot).passed:
                failed_dry_runs.append(f"planning time, {kind}, seed {seed}")
                continue
            totals.append(elapsed)
            cpu.append(cpu_s)
            samples.append(len(sd.demo))
            for k, v in res.stage_s.items():
                stage_sum.setdefault(k, []).append(v)
            # yardstick: IK of every raw demonstration pose (what a planner without decimation does)
            T_base = sd.T_base_cam @ sd.demo.T_cam_tool
            t0, c0 = time.perf_counter(), time.process_time()
            robot.ik_path(T_base, robot.ik(T_base[0]))
            yard.append(time.perf_counter() - t0)
            yard_cpu.append(time.process_time() - c0)
        if not totals:
            print(f"planning time, {kind}: no plan passed its dry run")
            continue
        for k, v in stage_sum.items():
            stage_rows.append([k, f"{np.median(v) * 1e3:.0f}"])
        stage_rows.append(["total (end to end)", f"{np.median(totals) * 1e3:.0f}"])
        stage_rows.append(["... its CPU time (this process)", f"{np.median(cpu) * 1e3:.0f}"])
        stage_rows.append([f"yardstick: ik_path of all raw poses", f"{np.median(yard) * 1e3:.0f}"])
        stage_rows.append(["... its CPU time", f"{np.median(yard_cpu) * 1e3:.0f}"])
        print()
        print(format_table(f"planning a continuous demonstration, {kind} ({int(np.median(samples))} samples, "
                           f"median of {len(totals)})", ["stage", "ms"], stage_rows))
        print(f"end to end {np.median(totals):.3f} s (required <= 1 s for 2,000 samples); "
              f"{np.median(totals) / np.median(yard):.2f} x the yardstick (CPU time {np.median(cpu):.3f} s, "
              f"{np.median(cpu) / np.median(yard_cpu):.2f} x the yardstick's); load average {os.getloadavg()[0]:.1f} "
              f"on {os.cpu_count()} cores")
        timing[kind] = {"samples": samples, "plan_total_s": totals, "plan_cpu_s": cpu, "plan_stage_s": stage_sum,
                        "yardstick_ik_path_s": yard, "yardstick_cpu_s": yard_cpu,
                        "plan_over_yardstick": float(np.median(totals) / np.median(yard)),
                        "plan_cpu_over_yardstick_cpu": float(np.median(cpu) / np.median(yard_cpu)),
                        "load_average_1min": os.getloadavg()[0], "cores": os.cpu_count()}
    path = write_results("trajectory", {
        "robot": args.robot, "samples": args.samples, "seeds": args.seeds,
        "topp_ratio": per_case, "topp_ratio_max": worst, "topp_ratio_bound": TOPP_RATIO_BOUND,
        "failed_dry_runs": failed_dry_runs, "cell_sweep": sweep, "planning_time": timing,
    }, args.output)
    print(f"wrote {path}")
    return 0
