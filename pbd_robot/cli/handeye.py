"""Commands of the camera-to-robot calibration: ``calibrate handeye``, ``calibrate touch``,
``bench handeye``."""

from __future__ import annotations

import math

import numpy as np

from ..tables import format_table
from ..errors import InputError
from ..geometry import rotvec_from_matrix
from ..handeye import (ExpectedNoise, HandEyeResult, calibrate_robot_held, calibrate_touch_points, load_pose_pairs,
                       load_touch_points, save_handeye)
from . import input_path

DEFAULT_OUT = "calib/handeye.yaml"


def register(commands, groups) -> None:
    p = groups["calibrate"].add_parser(
        "handeye", help="camera-to-robot calibration from robot poses with the teaching tool on the flange")
    p.add_argument("--samples", required=True, type=input_path,
                   help='JSON Lines, one pair a line: {"T_base_flange": [[4x4]], "T_cam_tool": [[4x4]]} (metres)')
    p.add_argument("--out", default=DEFAULT_OUT, help=f"hand-eye file to write (default {DEFAULT_OUT})")
    p.add_argument("--noise-mm", type=float, default=0.3,
                   help="expected per-axis disagreement of a good pair at the tool tip [mm] (default 0.3)")
    p.add_argument("--noise-deg", type=float, default=0.2,
                   help="expected per-axis disagreement of a good pair in orientation [deg] (default 0.2)")
    p.add_argument("--keep-outliers", action="store_true", help="use every pair, drop none")
    p.set_defaults(run=_calibrate_handeye)

    p = groups["calibrate"].add_parser(
        "touch", help="camera-to-robot calibration from points touched with the tool tip and the robot's TCP")
    p.add_argument("--points", required=True, type=input_path,
                   help='JSON Lines, one point a line: {"p_base": [x, y, z], "p_cam": [x, y, z]} (metres)')
    p.add_argument("--out", default=DEFAULT_OUT, help=f"hand-eye file to write (default {DEFAULT_OUT})")
    p.add_argument("--noise-mm", type=float, default=0.5,
                   help="expected per-axis disagreement of a good touch [mm] (default 0.5)")
    p.add_argument("--keep-outliers", action="store_true", help="use every point, drop none")
    p.set_defaults(run=_calibrate_touch)

    p = groups["bench"].add_parser("handeye", help="hand-eye calibration against OpenCV's solvers on synthetic cells")
    p.add_argument("--trials", type=int, default=50, help="synthetic cells (default 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON results (default bench_results/handeye.json)")
    p.set_defaults(run=_bench)


def _positive(args, *names) -> None:
    for name in names:
        value = getattr(args, name)
        if not (value > 0 and math.isfinite(value)):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {value}")


def _calibrate_handeye(args) -> int:
    _positive(args, "noise_mm", "noise_deg")
    noise = ExpectedNoise(args.noise_mm * 1e-3, math.radians(args.noise_deg))
    A, B, labels = load_pose_pairs(args.samples)
    result = calibrate_robot_held(A, B, labels=labels, noise=noise, drop_outliers=not args.keep_outliers)
    _report(result)
    print(f"wrote {save_handeye(result, args.out)}")
    return 0


def _calibrate_touch(args) -> int:
    _positive(args, "noise_mm")
    P_base, P_cam, labels = load_touch_points(args.points)
    result = calibrate_touch_points(P_base, P_cam, labels=labels, noise_m=args.noise_mm * 1e-3,
                                    drop_outliers=not args.keep_outliers)
    _report(result)
    print(f"wrote {save_handeye(result, args.out)}")
    return 0


def _bench(args) -> int:
    from ..bench.handeye import main
    table, path = main(args.trials, args.seed, args.out)
    print(table)
    print(f"wrote {path}")
    return 0


def _pose_line(name: str, T: np.ndarray) -> str:
    r = np.degrees(rotvec_from_matrix(T[:3, :3]))
    p = T[:3, 3] * 1e3
    return (f"{name}: position [{p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}] mm, "
            f"rotation vector [{r[0]:.3f}, {r[1]:.3f}, {r[2]:.3f}] deg")


def _report(result: HandEyeResult) -> None:
    touch = result.T_flange_tool is None
    columns = ["sample", "position mm"] + ([] if touch else ["rotation deg"]) + ["used"]
    rows = []
    for r in result.residuals:
        row = [r.label, f"{r.position_m * 1e3:.3f}"]
        if not touch:
            row.append(f"{math.degrees(r.rotation_rad):.3f}")
        rows.append(row + ["yes" if r.used else "DROPPED"])
    print(format_table(f"residuals ({result.method})", columns, rows))
    print()
    for r in result.dropped:
        print(f"dropped {r.label}: {r.reason}")
    rms = f"RMS {result.rms_position_m * 1e3:.3f} mm"
    if result.rms_rotation_rad is not None:
        rms += f", {math.degrees(result.rms_rotation_rad):.3f} deg"
    print(f"{len(result.used)} samples used, {len(result.dropped)} dropped; {rms}")
    print(f"leave-one-out spread of T_base_cam: {result.loo_spread_m * 1e3:.3f} mm, "
          f"{math.degrees(result.loo_spread_rad):.4f} deg" + (f" (most influential: {result.loo_worst})" if result.loo_worst else ""))
    print(_pose_line("T_base_cam", result.T_base_cam))
    if not touch:
        print(_pose_line("T_flange_tool", result.T_flange_tool))
    for w in result.warnings:
        print(f"warning: {w}")
