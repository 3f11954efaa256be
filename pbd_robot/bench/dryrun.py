"""``pbd-robot bench dryrun``: speed of the dry run against real time, and its figures.

The trajectory is a chain of rest-to-rest joint moves (ruckig, the arm's limits x speed)
through random configurations around a home pose that stay clear of the table, of
self contact and of singularities, long enough for the requested duration. Yardstick:
the same machine's plain PyBullet step rate (stepSimulation of the arm alone, no
checks), measured in the same run.
"""

from __future__ import annotations

import time

from ..testing import waypoint_trajectory


def _yardstick_steps_per_s(model, n: int = 3000) -> float:
    import pybullet as p
    cid = p.connect(p.DIRECT)
    try:
        p.loadURDF(str(model.urdf_path), useFixedBase=True, physicsClientId=cid)
        p.setTimeStep(model.period_s, physicsClientId=cid)
        t0 = time.perf_counter()
        for _ in range(n):
            p.stepSimulation(physicsClientId=cid)
        return n / (time.perf_counter() - t0)
    finally:
        p.disconnect(cid)


def run(robot: str = "ur5e", duration_s: float = 60.0, seed: int = 0, repeat: int = 2, output=None) -> dict:
    from ..dryrun import DryRunSettings, dry_run
    from ..kinematics import load_robot
    from . import format_table, write_results
    model = load_robot(robot)
    traj = waypoint_trajectory(model, duration_s, seed)
    rows, best = [], None
    for tracking in (False, True):
        walls = []
        for _ in range(repeat):
            rep = dry_run(traj, DryRunSettings(tracking=tracking), model)
            walls.append(rep.wall_time_s)
        wall = min(walls)
        rows.append(["kinematic checks" if not tracking else "full (checks + dynamics)", f"{wall:.3f}",
                     f"{traj.duration_s / wall:.1f}", rep.figures["collision_checks"],
                     "pass" if rep.passed else f"FAIL: {rep.first}"])
        if tracking:
            best = rep
    steps = _yardstick_steps_per_s(model)
    full_wall = float(rows[1][1])
    real_rate = len(traj) / full_wall
    print(format_table(f"bench dryrun: {robot}, {traj.duration_s:.1f} s trajectory at {1 / traj.period_s:.0f} Hz "
                       f"({len(traj)} samples)",
                       ["dry run", "wall s", "x real time", "collision checks", "result"], rows))
    print(f"yardstick: bare stepSimulation {steps:.0f} steps/s ({steps * traj.period_s:.0f}x real time); "
          f"full dry run {real_rate:.0f} samples/s = {real_rate / steps:.2f} x the yardstick")
    print(f"figures: max tracking error {best.figures['max_tracking_error_m'] * 1e3:.4f} mm, "
          f"min clearance {best.figures['min_clearance_m'] * 1e3:.1f} mm ({best.figures['min_clearance_pair']})")
    results = {"robot": robot, "duration_s": traj.duration_s, "samples": len(traj), "period_s": traj.period_s,
               "kinematic_wall_s": float(rows[0][1]), "full_wall_s": full_wall,
               "realtime_factor_kinematic": traj.duration_s / float(rows[0][1]),
               "realtime_factor_full": traj.duration_s / full_wall,
               "yardstick_steps_per_s": steps, "full_vs_yardstick": real_rate / steps,
               "passed": best.passed, "figures": best.figures}
    path = write_results("dryrun", results, output)
    print(f"wrote {path}")
    return results
