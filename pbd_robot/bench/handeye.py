"""``pbd-robot bench handeye``: camera-to-robot calibration on a synthetic cell with
ground truth, ours beside OpenCV's hand-eye solvers on the same data.

The cell: the left camera about 1.5 m from the robot base, 0.5-0.9 m above it, looking
at a workspace centre in front of a UR5e-sized arm; the teaching tool on the flange
0.10-0.20 m out along the flange axis with a small sideways offset and a random twist.
The 15 robot poses come from :func:`pbd_robot.handeye.generate_calibration_poses`,
filtered by a UR5e-like reach shell and by the camera's field of view.

Noise (Gaussian, standard deviation per axis, applied in the moving frame):
tracker 0.3 mm / 0.2 deg on T_cam_tool, robot 0.1 mm / 0.01 deg on T_base_flange.
Outlier trials: one pair of the 15 has its T_cam_tool off by 10 mm and 2 deg.
Prior mismatch: the same, with the tracker's noise half and double what the solver
expects (its ExpectedNoise prior stays at 0.3 mm / 0.2 deg): errors, outliers dropped alone,
false drops on clean data.
Touch points: 8 points in a 0.5 x 0.5 x 0.25 m box, p_cam 0.3 mm and p_base 0.2 mm per
axis; outlier trials have one point off by 10 mm.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import inv_T, make_T, pose_error
from ..handeye import calibrate_robot_held, calibrate_touch_points
from ..testing import (OUTLIER_M, OUTLIER_RAD, ROBOT_NOISE_M, ROBOT_NOISE_RAD, TOUCH_BASE_NOISE_M, TOUCH_CAM_NOISE_M,
                       TRACKER_NOISE_M, TRACKER_NOISE_RAD, random_handeye_truth, simulate_pairs, simulate_touch)
from . import format_table, write_results

PRIOR_MISMATCH = (0.5, 2.0)   # tracker noise / the solver's prior

HAND_EYE_METHODS = (("TSAI", cv2.CALIB_HAND_EYE_TSAI), ("PARK", cv2.CALIB_HAND_EYE_PARK),
                    ("HORAUD", cv2.CALIB_HAND_EYE_HORAUD), ("ANDREFF", cv2.CALIB_HAND_EYE_ANDREFF),
                    ("DANIILIDIS", cv2.CALIB_HAND_EYE_DANIILIDIS))
ROBOT_WORLD_METHODS = (("SHAH", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH), ("LI", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI))


def opencv_hand_eye(A: np.ndarray, B: np.ndarray, method: int) -> np.ndarray:
    """T_base_cam from cv2.calibrateHandEye, eye-to-hand: the robot poses are fed inverted
    (base in flange, as 'gripper2base'), the tool poses as 'target2cam'; the result
    'cam2gripper' is then T_base_cam."""
    Ainv = np.array([inv_T(T) for T in A])
    R, t = cv2.calibrateHandEye(list(Ainv[:, :3, :3]), list(Ainv[:, :3, 3:]), list(B[:, :3, :3]),
                                list(B[:, :3, 3:]), method=method)
    return make_T(R, t.ravel())


def opencv_robot_world(A: np.ndarray, B: np.ndarray, method: int) -> np.ndarray:
    """T_base_cam from cv2.calibrateRobotWorldHandEye. Its equation is
    cTw_i wTb = cTg gTb_i; ours, inverted on the camera side, reads
    T_cam_tool_i T_tool_flange = T_cam_base T_base_flange_i, so 'world2cam' = T_cam_tool,
    'base2gripper' = T_base_flange, and 'gripper2cam' comes out as T_cam_base."""
    _, _, R, t = cv2.calibrateRobotWorldHandEye(list(B[:, :3, :3]), list(B[:, :3, 3:]), list(A[:, :3, :3]),
                                                list(A[:, :3, 3:]), method=method)
    return inv_T(make_T(R, t.ravel()))


def _errors(T_est, T_true):
    dt, dr = pose_error(T_est, T_true)
    return dt * 1e3, math.degrees(dr)


def _summary(errs):
    e = np.array(errs)
    return {"median_mm": float(np.median(e[:, 0])), "p90_mm": float(np.percentile(e[:, 0], 90)),
            "median_deg": float(np.median(e[:, 1])), "p90_deg": float(np.percentile(e[:, 1], 90))}


def run(trials: int = 50, seed: int = 0, n_pairs: int = 15, n_points: int = 8) -> dict:
    """Run the benchmark; returns plain values (see the module docstring for the set-up)."""
    if trials < 1:
        raise InputError(f"bench handeye: --trials must be at least 1, got {trials}")
    rng = np.random.default_rng(seed)
    solvers = {"pbd-robot": None}
    solvers.update({f"cv2.calibrateRobotWorldHandEye {name}": (opencv_robot_world, m) for name, m in ROBOT_WORLD_METHODS})
    solvers.update({f"cv2.calibrateHandEye {name}": (opencv_hand_eye, m) for name, m in HAND_EYE_METHODS})
    clean = {k: [] for k in solvers}
    dirty = {k: [] for k in solvers}
    times = {k: 0.0 for k in solvers}
    loo_mm, loo_deg, false_drops, detected, X_err = [], [], 0, 0, []
    touch_clean, touch_dirty, touch_detected, touch_false = [], [], 0, 0

    for _ in range(trials):
        cell = random_handeye_truth(rng)
        k_out = int(rng.integers(n_pairs))
        A, B = simulate_pairs(cell, rng, n_pairs)
        A2, B2 = simulate_pairs(cell, rng, n_pairs, outlier=k_out)
        for name, solver in solvers.items():
            for data, store in (((A, B), clean), ((A2, B2), dirty)):
                t0 = time.perf_counter()
                if solver is None:
                    res = calibrate_robot_held(*data)
                    T = res.T_base_cam
                else:
                    T = solver[0](*data, solver[1])
                times[name] += time.perf_counter() - t0
                store[name].append(_errors(T, cell.T_base_cam))
                if solver is None and store is clean:
                    loo_mm.append(res.loo_spread_m * 1e3)
                    loo_deg.append(math.degrees(res.loo_spread_rad))
                    false_drops += bool(res.dropped)
                    X_err.append(_errors(res.T_flange_tool, cell.T_flange_tool))
                elif solver is None:
                    detected += [r.index for r in res.dropped] == [k_out]
        j_out = int(rng.integers(n_points))
        Pb, Pc = simulate_touch(cell, rng, n_points)
        res = calibrate_touch_points(Pb, Pc)
        touch_clean.append(_errors(res.T_base_cam, cell.T_base_cam))
        touch_false += bool(res.dropped)
        Pb, Pc = simulate_touch(cell, rng, n_points, outlier=j_out)
        res = calibrate_touch_points(Pb, Pc)
        touch_dirty.append(_errors(res.T_base_cam, cell.T_base_cam))
        touch_detected += [r.index for r in res.dropped] == [j_out]

    mismatch = {}
    for scale in PRIOR_MISMATCH:
        errs, bad, found, best_cv_errs = [], 0, 0, []
        for _ in range(trials):
            cell = random_handeye_truth(rng)
            k_out = int(rng.integers(n_pairs))
            A, B = simulate_pairs(cell, rng, n_pairs, tracker_scale=scale)
            res = calibrate_robot_held(A, B)
            errs.append(_errors(res.T_base_cam, cell.T_base_cam))
            bad += bool(res.dropped)
            best_cv_errs.append(_errors(opencv_robot_world(A, B, cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH), cell.T_base_cam))
            A2, B2 = simulate_pairs(cell, rng, n_pairs, outlier=k_out, tracker_scale=scale)
            found += [r.index for r in calibrate_robot_held(A2, B2).dropped] == [k_out]
        mismatch[f"{scale:g}"] = {"clean": _summary(errs), "false_drop_rate_clean": bad / trials,
                                  "outlier_detected_rate": found / trials,
                                  "cv2_shah_clean": _summary(best_cv_errs)}
    yard = times["cv2.calibrateHandEye TSAI"]
    methods = {name: {"clean": _summary(clean[name]), "one_outlier": _summary(dirty[name]),
                      "time_ratio_vs_tsai": times[name] / yard} for name in solvers}
    best_cv = min((n for n in solvers if n != "pbd-robot"), key=lambda n: methods[n]["clean"]["median_mm"])
    ours = methods["pbd-robot"]["clean"]
    return {
        "setup": {"trials": trials, "seed": seed, "pairs": n_pairs, "touch_points": n_points,
                  "tracker_noise_mm_deg_per_axis": [TRACKER_NOISE_M * 1e3, math.degrees(TRACKER_NOISE_RAD)],
                  "robot_noise_mm_deg_per_axis": [ROBOT_NOISE_M * 1e3, math.degrees(ROBOT_NOISE_RAD)],
                  "outlier_mm_deg": [OUTLIER_M * 1e3, math.degrees(OUTLIER_RAD)],
                  "touch_noise_cam_base_mm_per_axis": [TOUCH_CAM_NOISE_M * 1e3, TOUCH_BASE_NOISE_M * 1e3]},
        "methods": methods,
        "pbd_robot": {
            "T_flange_tool": _summary(X_err),
            "loo_spread_median_mm": float(np.median(loo_mm)), "loo_spread_median_deg": float(np.median(loo_deg)),
            "outlier_detected_rate": detected / trials, "false_drop_rate_clean": false_drops / trials,
            "targets_met": bool(ours["median_mm"] <= 1.0 and ours["median_deg"] <= 0.1
                                and ours["median_mm"] <= methods[best_cv]["clean"]["median_mm"]
                                and ours["median_deg"] <= min(m["clean"]["median_deg"] for n, m in methods.items()
                                                              if n != "pbd-robot")),
            "best_opencv_by_position": best_cv,
        },
        "prior_mismatch": mismatch,
        "touch_points": {"clean": _summary(touch_clean), "one_outlier": _summary(touch_dirty),
                         "outlier_detected_rate": touch_detected / trials, "false_drop_rate_clean": touch_false / trials},
    }


def report(results: dict) -> str:
    s = results["setup"]
    rows = []
    for name, m in results["methods"].items():
        c, d = m["clean"], m["one_outlier"]
        rows.append([name, f"{c['median_mm']:.3f}", f"{c['p90_mm']:.3f}", f"{c['median_deg']:.4f}", f"{c['p90_deg']:.4f}",
                     f"{d['median_mm']:.2f}", f"{d['median_deg']:.3f}", f"{m['time_ratio_vs_tsai']:.1f}"])
    out = [format_table(
        f"T_base_cam error, robot-held tool, {s['pairs']} poses, {s['trials']} trials (tracker {s['tracker_noise_mm_deg_per_axis'][0]} mm / "
        f"{s['tracker_noise_mm_deg_per_axis'][1]} deg, robot {s['robot_noise_mm_deg_per_axis'][0]} mm / "
        f"{s['robot_noise_mm_deg_per_axis'][1]} deg per axis)",
        ["method", "median mm", "p90 mm", "median deg", "p90 deg", "1 outlier: mm", "1 outlier: deg", "time / TSAI"], rows)]
    p = results["pbd_robot"]
    out.append("")
    out.append(f"pbd-robot: T_flange_tool median error {p['T_flange_tool']['median_mm']:.3f} mm / "
               f"{p['T_flange_tool']['median_deg']:.4f} deg; leave-one-out spread median {p['loo_spread_median_mm']:.3f} mm / "
               f"{p['loo_spread_median_deg']:.4f} deg")
    out.append(f"pbd-robot: outlier pair ({s['outlier_mm_deg'][0]:.0f} mm, {s['outlier_mm_deg'][1]:.0f} deg) dropped alone in "
               f"{p['outlier_detected_rate'] * 100:.0f}% of trials; a pair dropped from clean data in "
               f"{p['false_drop_rate_clean'] * 100:.0f}%")
    out.append(f"targets (<= 1 mm, <= 0.1 deg, no worse than the best OpenCV method): "
               f"{'met' if p['targets_met'] else 'NOT met'}")
    out.append("")
    out.append(format_table(
        "pbd-robot with tracker noise unlike its prior (prior: 1x = "
        f"{s['tracker_noise_mm_deg_per_axis'][0]} mm / {s['tracker_noise_mm_deg_per_axis'][1]} deg)",
        ["tracker noise", "median mm", "p90 mm", "median deg", "outlier dropped alone", "false drops",
         "cv2 SHAH median mm"],
        [[f"{k}x", f"{m['clean']['median_mm']:.3f}", f"{m['clean']['p90_mm']:.3f}", f"{m['clean']['median_deg']:.4f}",
          f"{m['outlier_detected_rate'] * 100:.0f}%", f"{m['false_drop_rate_clean'] * 100:.0f}%",
          f"{m['cv2_shah_clean']['median_mm']:.3f}"] for k, m in results["prior_mismatch"].items()]))
    t = results["touch_points"]
    out.append("")
    out.append(format_table(
        f"T_base_cam error, touch points, {s['touch_points']} points (p_cam {s['touch_noise_cam_base_mm_per_axis'][0]} mm, "
        f"p_base {s['touch_noise_cam_base_mm_per_axis'][1]} mm per axis)",
        ["data", "median mm", "p90 mm", "median deg", "p90 deg", "outlier dropped alone", "false drops"],
        [["clean", f"{t['clean']['median_mm']:.3f}", f"{t['clean']['p90_mm']:.3f}", f"{t['clean']['median_deg']:.4f}",
          f"{t['clean']['p90_deg']:.4f}", "-", f"{t['false_drop_rate_clean'] * 100:.0f}%"],
         ["1 point off 10 mm", f"{t['one_outlier']['median_mm']:.3f}", f"{t['one_outlier']['p90_mm']:.3f}",
          f"{t['one_outlier']['median_deg']:.4f}", f"{t['one_outlier']['p90_deg']:.4f}",
          f"{t['outlier_detected_rate'] * 100:.0f}%", "-"]]))
    return "\n".join(out)


def main(trials: int = 50, seed: int = 0, out: str | None = None) -> tuple[str, str]:
    results = run(trials, seed)
    path = write_results("handeye", results, out)
    return report(results), str(path)
