"""Commands of the tracker: ``tool show``, ``track``, ``bench tracking``."""

from __future__ import annotations

import csv
import glob
import io
import json

import numpy as np

from ..errors import InputError
from ..files import atomic_write_text
from ..geometry import xyzw_from_matrix
from ..resources import default_file
from ..tool import load_tool
from ..vision.camera import load_stereo
from ..vision.images import read_grey

TRACK_COLUMNS = ["frame", "x", "y", "z", "qx", "qy", "qz", "qw", "markers", "residual_m", "reproj_px"]


def register(commands, groups) -> None:
    p = groups["tool"].add_parser("show", help="print the teaching tool's geometry (tool frame, metres)")
    p.add_argument("--tool", help="tool file (default: calib/tool.yaml)")
    p.add_argument("--json", action="store_true", help="print the tool as JSON")
    p.set_defaults(run=_tool_show)

    p = commands.add_parser("track", help="tool poses from stereo image pairs -> CSV")
    p.add_argument("--calib", help="stereo calibration (default: calib/stereo.yaml)")
    p.add_argument("--tool", help="tool file (default: calib/tool.yaml)")
    p.add_argument("--left", required=True, help="left images: a glob pattern, e.g. 'L/*.png'")
    p.add_argument("--right", required=True, help="right images: a glob pattern, e.g. 'R/*.png'")
    p.add_argument("--out", required=True, help="CSV of poses (tool tip frame in the left camera frame, metres)")
    p.set_defaults(run=_track)

    p = groups["bench"].add_parser("tracking", help="tracker accuracy, robustness and speed on the synthetic rig")
    p.add_argument("--quick", action="store_true", help="fewer frames (a few minutes)")
    p.add_argument("--poses", type=int, help="number of random poses (default 300)")
    p.add_argument("--lighting-frames", type=int, help="frames per lighting condition (default 30)")
    p.add_argument("--only", help="comma-separated sections: accuracy, lighting, ghosts, occlusion, speed, live "
                                  "(default all)")
    p.add_argument("--live-seconds", type=float, help="length of the live test [s] (default 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON file (default bench_results/tracking.json)")
    p.set_defaults(run=_bench_tracking)


def _bench_tracking(args) -> int:
    from ..bench.tracking import SECTIONS, main   # renders hundreds of frames; imported only when run
    only = None
    if args.only:
        only = tuple(x.strip() for x in args.only.split(",") if x.strip())
        unknown = [x for x in only if x not in SECTIONS]
        if unknown:
            raise InputError(f"--only {args.only!r}: unknown section {unknown[0]!r}; sections are {', '.join(SECTIONS)}")
    return main(args.quick, args.seed, args.out, args.poses, only, args.lighting_frames, args.live_seconds)


def _tool_show(args) -> int:
    tool = load_tool(args.tool)
    if args.json:
        print(json.dumps(tool.to_dict(), indent=2))
        return 0
    center, radius = tool.sphere()
    print(f"{tool.name}: {len(tool.markers)} markers, imaginary sphere radius {radius*1e3:.2f} mm, "
          f"tip {np.linalg.norm(center)*1e3:.2f} mm from its centre")
    print(f"{'id':>3} {'diameter mm':>12} {'x mm':>9} {'y mm':>9} {'z mm':>9}")
    for m in tool.markers:
        print(f"{m.id:>3} {2*m.radius_m*1e3:>12.1f} {m.center_m[0]*1e3:>9.3f} {m.center_m[1]*1e3:>9.3f} {m.center_m[2]*1e3:>9.3f}")
    for problem in tool.check_design():
        print(f"warning: {problem}")
    return 0


def _files(pattern: str, side: str) -> list[str]:
    files = sorted(glob.glob(pattern))
    if not files:
        raise InputError(f"--{side} {pattern!r}: no files match")
    return files


def _track(args) -> int:
    from ..tracker import Tracker   # the tracker pulls in the vision stack; only track needs it

    rig = load_stereo(args.calib or default_file("calib", "stereo.yaml"))
    tool = load_tool(args.tool)
    lefts, rights = _files(args.left, "left"), _files(args.right, "right")
    if len(lefts) != len(rights):
        raise InputError(f"--left matches {len(lefts)} files but --right {len(rights)}; pairs need equal counts")
    tracker = Tracker(rig, tool)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(TRACK_COLUMNS)
    previous = None
    found = 0
    for i, (lp, rp) in enumerate(zip(lefts, rights)):
        left, right = read_grey(lp), read_grey(rp)
        if left.shape != right.shape:
            raise InputError(f"pair {i}: {lp} is {left.shape[1]}x{left.shape[0]} but {rp} is {right.shape[1]}x{right.shape[0]}")
        if left.shape != (rig.left.height, rig.left.width):
            raise InputError(f"{lp}: image is {left.shape[1]}x{left.shape[0]} but the calibration is for "
                             f"{rig.left.width}x{rig.left.height}")
        pose = tracker.track(left, right, previous)
        previous = pose if pose.valid else None
        if pose.valid:
            found += 1
            p, q = pose.T_cam_tool[:3, 3], xyzw_from_matrix(pose.T_cam_tool[:3, :3])
            writer.writerow([i, *(f"{v:.7f}" for v in p), *(f"{v:.8f}" for v in q), len(pose.markers),
                             f"{pose.residual_m:.3e}", f"{pose.reproj_px:.4f}"])
        else:
            writer.writerow([i, "", "", "", "", "", "", "", 0, "", ""])
    atomic_write_text(args.out, buf.getvalue())
    print(f"{found} of {len(lefts)} pairs with a pose; written {args.out}")
    return 0
