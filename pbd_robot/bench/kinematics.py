"""``pbd-robot bench kinematics``: FK against DH, IK success/accuracy/speed, unreachable
poses, path reachability.

The pose sets are built by :mod:`pbd_robot.testing` (the tests use the same constructions on
small sets):
- reachable poses: FK of random joints within the limits (ground truth q known);
- beyond reach: TCP farther from the shoulder than the sum of all link offsets
  (|a2| + |a3| + d4 + d5 + d6 + |TCP offset|), so no joint values can reach them;
- only reachable outside the limits: a reduced-limit model (base joint within
  [-pi/4, pi/4]) and poses whose wrist centre p5 lies at an azimuth psi in
  [pi/4 + m, 3pi/4 - m]. Every UR solution satisfies p5 . z1 = d4 with
  z1 = (sin q1, -cos q1, 0), i.e. r sin(q1 - psi) = d4 > 0, so q1 is in (psi, psi + pi)
  (mod 2 pi), which never meets [-pi/4, pi/4] (mod 2 pi). The poses are FK of joints
  within the full limits, so they are reachable by the full model only.
- a smooth demonstrated-like path: FK of a smooth joint curve kept away from every
  singularity (hence a single branch admits it), plus tracking noise.
"""

from __future__ import annotations

import time

import numpy as np

from ..errors import UnreachableError
from ..kinematics import RobotModel, load_robot, shipped_robots
from ..reachability import BRANCH_FLIP
from ..ur_ik import dh_fk
from ..testing import beyond_reach_poses, demo_path, outside_limits_poses, pose_errors, random_joints
from . import format_table, write_results


def _fk_check(n: int, rng) -> list[dict]:
    rows = []
    for name in shipped_robots():
        robot = load_robot(name)
        q = random_joints(robot, n, rng)
        err_p = err_R = 0.0
        for qi in q:
            T, T_dh = robot.fk(qi), dh_fk(robot.dh, qi)
            err_p = max(err_p, float(np.abs(T[:3, 3] - T_dh[:3, 3]).max()))
            err_R = max(err_R, float(np.abs(T[:3, :3] - T_dh[:3, :3]).max()))
        rows.append({"robot": name, "samples": n, "max_pos_err_m": err_p, "max_rot_elem_err": err_R})
    return rows


def _ik_check(robot: RobotModel, n: int, rng) -> dict:
    q_true = random_joints(robot, n, rng)
    Ts = [robot.fk_tcp(q) for q in q_true]
    t_fk = []
    for q in q_true[: min(n, 2000)]:
        t0 = time.perf_counter()
        robot.fk(q)
        t_fk.append(time.perf_counter() - t0)
    res = {}
    for mode in ("warm", "cold"):
        times, ok, outside, e_p, e_r = [], 0, 0, 0.0, 0.0
        for T, q in zip(Ts, q_true):
            seed = q + rng.normal(0.0, 0.05, 6) if mode == "warm" else None
            t0 = time.perf_counter()
            try:
                sol = robot.ik(T, seed)
            except UnreachableError:
                times.append(time.perf_counter() - t0)
                continue
            times.append(time.perf_counter() - t0)
            ok += 1
            outside += not robot.limits.within(sol)
            dp, dr = pose_errors(robot.fk_tcp(sol), T)
            e_p, e_r = max(e_p, dp), max(e_r, dr)
        res[mode] = {"success_rate": ok / n, "max_pos_err_m": e_p, "max_rot_err_rad": e_r,
                     "outside_limits": outside, "median_time_s": float(np.median(times))}
    res["fk_median_time_s"] = float(np.median(t_fk))
    # the numeric-only solver (used for arms without a DH table), on a subset
    m = min(n, 500)
    times, ok = [], 0
    for T in Ts[:m]:
        t0 = time.perf_counter()
        try:
            sol = robot.ik(T, method="numeric")
            ok += robot.limits.within(sol)
        except UnreachableError:
            pass
        times.append(time.perf_counter() - t0)
    res["numeric"] = {"samples": m, "success_rate": ok / m, "median_time_s": float(np.median(times))}
    return res


def _unreachable_check(robot: RobotModel, n: int, rng) -> dict:
    n1 = n // 2
    far = beyond_reach_poses(robot, n1, rng)
    reduced, lim = outside_limits_poses(robot, n - n1, rng)
    out = {}
    for label, model, poses in (("beyond_reach", robot, far), ("outside_limits", reduced, lim)):
        claimed, reasons = 0, {}
        for T in poses:
            try:
                model.ik(T)
                claimed += 1
            except UnreachableError as e:
                reasons[e.reason] = reasons.get(e.reason, 0) + 1
        out[label] = {"poses": len(poses), "claimed_reachable": claimed, "reasons": reasons}
    return out


def _path_check(robot: RobotModel, n: int, rng) -> dict:
    Ts, q_true = demo_path(robot, n, rng)
    t0 = time.perf_counter()
    path = robot.ik_path(Ts, q_start=q_true[0])
    dt = time.perf_counter() - t0
    rep = path.report
    dev = float(np.nanmax(np.abs(path.q - q_true)))
    return {"samples": n, "time_s": dt, "reachable": int(rep.reachable.sum()), "ok": rep.ok,
            "branch_flips": rep.count(BRANCH_FLIP), "flagged": int(len(rep.failing)),
            "max_dev_from_true_q_rad": dev, "max_joint_step_rad": rep.worst()["max_joint_step"][0]}


def run(n_fk: int = 1000, n_ik: int = 10000, n_unreachable: int = 10000, n_path: int = 5000,
        seed: int = 0, robot_name: str = "ur5e") -> dict:
    """Run every check; return plain results."""
    rng = np.random.default_rng(seed)
    robot = load_robot(robot_name)
    return {
        "fk": _fk_check(n_fk, rng),
        "ik": {"robot": robot_name, "poses": n_ik, **_ik_check(robot, n_ik, rng)},
        "unreachable": _unreachable_check(robot, n_unreachable, rng),
        "path": _path_check(robot, n_path, rng),
    }


def report(results: dict) -> str:
    """Tables of the results, with the required bound of each figure."""
    out = [format_table("FK (Pinocchio on the URDF) vs independent DH FK", ["robot", "samples", "max pos err m", "max rot err", "<= 1e-9"],
                        [[r["robot"], r["samples"], r["max_pos_err_m"], r["max_rot_elem_err"],
                          "yes" if r["max_pos_err_m"] <= 1e-9 else "NO"] for r in results["fk"]])]
    ik = results["ik"]
    rows = []
    for mode in ("warm", "cold"):
        r = ik[mode]
        rows.append([mode, f"{100 * r['success_rate']:.2f} %", r["max_pos_err_m"], r["max_rot_err_rad"], r["outside_limits"],
                     f"{r['median_time_s'] * 1e3:.4f}", f"{r['median_time_s'] / ik['fk_median_time_s']:.1f}"])
    r = ik["numeric"]
    rows.append([f"numeric ({r['samples']})", f"{100 * r['success_rate']:.2f} %", "", "", "",
                 f"{r['median_time_s'] * 1e3:.4f}", f"{r['median_time_s'] / ik['fk_median_time_s']:.1f}"])
    out.append(format_table(f"IK on {ik['poses']} random reachable {ik['robot']} poses (need >= 99.9 %, <= 1e-6 m/rad, "
                            f"0 outside, warm median <= 0.2 ms); yardstick: one FK call {ik['fk_median_time_s'] * 1e6:.1f} us",
                            ["seed", "success", "max pos err m", "max rot err rad", "outside limits", "median ms", "x FK"], rows))
    un = results["unreachable"]
    out.append(format_table("Unreachable poses (need 0 claimed reachable)", ["set", "poses", "claimed reachable", "reasons"],
                            [[k, v["poses"], v["claimed_reachable"], ", ".join(f"{a}: {b}" for a, b in v["reasons"].items())]
                             for k, v in un.items()]))
    p = results["path"]
    out.append(format_table("Smooth demonstrated-like path (need <= 2 s, no branch flip)",
                            ["samples", "time s", "reachable", "flagged", "branch flips", "max |q - q_true| rad", "max step rad"],
                            [[p["samples"], p["time_s"], p["reachable"], p["flagged"], p["branch_flips"],
                              p["max_dev_from_true_q_rad"], p["max_joint_step_rad"]]]))
    return "\n\n".join(out)


def passed(results: dict) -> bool:
    """True if every figure meets its required bound."""
    ik, un, p = results["ik"], results["unreachable"], results["path"]
    return (all(r["max_pos_err_m"] <= 1e-9 for r in results["fk"])
            and all(ik[m]["success_rate"] >= 0.999 and ik[m]["max_pos_err_m"] <= 1e-6 and ik[m]["max_rot_err_rad"] <= 1e-6
                    and ik[m]["outside_limits"] == 0 for m in ("warm", "cold"))
            and ik["warm"]["median_time_s"] <= 2e-4
            and all(v["claimed_reachable"] == 0 for v in un.values())
            and p["time_s"] <= 2.0 and p["branch_flips"] == 0)


def main(args) -> int:
    results = run(n_fk=args.fk_samples, n_ik=args.ik_poses, n_unreachable=args.unreachable_poses,
                  n_path=args.path_samples, seed=args.seed, robot_name=args.robot)
    results["passed"] = passed(results)
    print(report(results))
    path = write_results("kinematics", results, args.output)
    print(f"\n{'all bounds met' if results['passed'] else 'SOME BOUNDS NOT MET'}; results written to {path}")
    return 0 if results["passed"] else 1
