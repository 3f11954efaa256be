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


def near_obstacles_trajectory(model, seed: int = 0):
    """(trajectory, its model with the TCP, cell): a planned continuous path 15 mm above the
    table for the tool (100 mm flange-to-TCP, checked to its tip), with a box beside it whose
    face the tool passes about 15 mm from: the collision check works near obstacles all along."""
    from ..sim.arm import Box, Cell, ToolShape
    from ..tcp import parse_tcp
    from ..trajectory import PlanRequest, plan
    from ..testing import synthetic_demo
    tcp_model = model.with_tcp(parse_tcp("0,0,0.1,0,0,0"))
    rng = np.random.default_rng(seed)
    sd = synthetic_demo(rng, "continuous", n_samples=1500, size_m=0.1, centre_m=np.array([0.45, 0.1, 0.05]),
                        noise_m=0.0, sway_m=0.0, noise_rad=0.0, curviness=0.5)
    P = sd.T_base_tcp_true[:, :3, 3]
    # the path's lowest point 15 mm above the table, its tool within 15 mm of the box's face
    T_base_cam = sd.T_base_cam.copy()
    T_base_cam[2, 3] += 0.015 - P[:, 2].min()
    tool = ToolShape(radius_m=0.02, tip_m=0.0)
    top = P - 0.1 * sd.T_base_tcp_true[:, :3, 2]          # the tool's flange end (it tilts)
    x_face = max(P[:, 0].max(), top[:, 0].max()) + tool.radius_m + 0.015
    box = Box("fixture", np.block([[np.eye(3), np.array([[x_face + 0.05], [0.1], [0.05]])],
                                   [np.zeros((1, 3)), np.ones((1, 1))]]), np.array([0.1, 0.3, 0.1]))
    cell = Cell(boxes=(box,), tool=tool, name="table and a box beside the path")
    traj = plan(PlanRequest(sd.demo, tcp_model, T_base_cam, cell=cell)).trajectory
    return traj, tcp_model, cell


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
    near, near_model, near_cell = near_obstacles_trajectory(model, seed)
    near_rows = []
    for tracking in (False, True):
        walls = []
        for _ in range(repeat):
            rep_n = dry_run(near, DryRunSettings(cell=near_cell, tracking=tracking), near_model)
            walls.append(rep_n.wall_time_s)
        wall = min(walls)
        near_rows.append(["kinematic checks" if not tracking else "full (checks + dynamics)", f"{wall:.3f}",
                          f"{near.duration_s / wall:.1f}", f"{rep_n.figures['collision_checks']} of {len(near)}",
                          f"{rep_n.figures['min_clearance_m'] * 1e3:.1f} mm ({rep_n.figures['min_clearance_pair']})",
                          "pass" if rep_n.passed else f"FAIL: {rep_n.first}"])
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
    print(format_table(f"near the table and a box: {near.duration_s:.1f} s planned path, tool 15 mm above the "
                       f"table and about 15 mm from the box ({len(near)} samples)",
                       ["dry run", "wall s", "x real time", "collision checks", "min clearance", "result"], near_rows))
    results = {"near_obstacles": {"duration_s": near.duration_s, "samples": len(near),
                                  "kinematic_wall_s": float(near_rows[0][1]), "full_wall_s": float(near_rows[1][1]),
                                  "collision_checks": rep_n.figures["collision_checks"],
                                  "min_clearance_m": rep_n.figures["min_clearance_m"],
                                  "min_clearance_pair": rep_n.figures["min_clearance_pair"], "passed": rep_n.passed},
               "robot": robot, "duration_s": traj.duration_s, "samples": len(traj), "period_s": traj.period_s,
               "kinematic_wall_s": float(rows[0][1]), "full_wall_s": full_wall,
               "realtime_factor_kinematic": traj.duration_s / float(rows[0][1]),
               "realtime_factor_full": traj.duration_s / full_wall,
               "yardstick_steps_per_s": steps, "full_vs_yardstick": real_rate / steps,
               "passed": best.passed, "figures": best.figures}
    path = write_results("dryrun", results, output)
    print(f"wrote {path}")
    return results
