"""``pbd-robot calibrate stereo``: stereo calibration from chessboard image pairs."""

from __future__ import annotations

import argparse
import glob
import math
import os
import sys

from ..tables import format_table
from ..errors import InputError


def register(commands, groups) -> None:
    p = groups["calibrate"].add_parser(
        "stereo", help="calibrate the stereo rig from chessboard image pairs",
        description="Calibrate both cameras and their relative pose from chessboard image pairs "
                    "(left and right images paired in sorted order), drop outlier pairs, and write "
                    "an OpenCV FileStorage YAML file (K1, D1, K2, D2, R, T [m], rms_px).")
    p.add_argument("--left", nargs="+", required=True, metavar="IMAGE",
                   help="left images: glob pattern(s) (quote them) or files; sorted, paired in order")
    p.add_argument("--right", nargs="+", required=True, metavar="IMAGE",
                   help="right images: glob pattern(s) or files, as --left")
    p.add_argument("--board", type=_board, default=(9, 6), metavar="COLSxROWS",
                   help="inner corners of the chessboard, e.g. 9x6 (default 9x6)")
    p.add_argument("--charuco", type=_board, default=None, metavar="COLSxROWS",
                   help="use a ChArUco board of this many squares (e.g. 7x5) instead of a chessboard")
    p.add_argument("--marker-mm", type=float, default=None, help="ChArUco marker size [mm] (with --charuco)")
    p.add_argument("--dictionary", default="DICT_5X5_100",
                   help="ChArUco ArUco dictionary, an OpenCV name (default DICT_5X5_100)")
    p.add_argument("--legacy-charuco", action="store_true",
                   help="ChArUco board in the pre-OpenCV-4.6 layout (even row counts; calib.io boards)")
    p.add_argument("--square-mm", type=float, required=True, help="board square size [mm] (required)")
    p.add_argument("--out", default="calib/stereo.yaml", help="calibration file to write (default calib/stereo.yaml)")
    p.add_argument("--min-pairs", type=int, default=5, help="fewest usable pairs (default 5)")
    p.add_argument("--outlier-factor", type=float, default=3.0,
                   help="drop a pair whose RMS error exceeds this times the median (default 3)")
    p.add_argument("--outlier-floor-px", type=float, default=0.5,
                   help="...and also exceeds this many pixels (default 0.5)")
    p.add_argument("--subpix-window-px", type=int, default=None,
                   help="cornerSubPix half-window [px] (default: from the board's size in each image)")
    p.add_argument("--no-refine", dest="refine", action="store_false",
                   help="keep the mono intrinsics fixed; solve only R, T (default: refine everything jointly at the end)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_calibrate_stereo)


def _board(text: str) -> tuple[int, int]:
    parts = text.lower().split("x")
    try:
        cols, rows = (int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected inner corners as COLSxROWS, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"{text!r}: a board needs at least 2x2 inner corners")
    return cols, rows


def expand_images(items: list[str], side: str) -> list[str]:
    """Files named by ``items`` (glob patterns or paths), each pattern's matches sorted,
    in the order given. A pattern that matches nothing or a missing file is an error."""
    out: list[str] = []
    for item in items:
        if glob.has_magic(item):
            matches = sorted(p for p in glob.glob(item) if os.path.isfile(p))
            if not matches:
                raise InputError(f"--{side} {item!r}: no files match this pattern")
            out += matches
        elif os.path.isfile(item):
            out.append(item)
        else:
            raise InputError(f"--{side} {item}: no such image file")
    return out


def _calibrate_stereo(args) -> int:
    from ..vision.boards import CharucoBoard
    from ..vision.calibrate import calibrate_stereo, calibrate_stereo_charuco
    from ..vision.camera import save_stereo

    if not (math.isfinite(args.square_mm) and args.square_mm > 0):
        raise InputError(f"--square-mm must be a positive number of millimetres, got {args.square_mm:g}")
    left = expand_images(args.left, "left")
    right = expand_images(args.right, "right")
    options = dict(min_pairs=args.min_pairs, outlier_factor=args.outlier_factor,
                   outlier_floor_px=args.outlier_floor_px, refine=args.refine)
    if args.charuco is not None:
        if args.marker_mm is None:
            raise InputError("--charuco needs --marker-mm (the ArUco marker size in millimetres)")
        board = CharucoBoard(args.charuco, args.square_mm * 1e-3, args.marker_mm * 1e-3, args.dictionary,
                             legacy=args.legacy_charuco)
        run = lambda **kw: calibrate_stereo_charuco(left, right, board, **kw, **options)  # noqa: E731
    else:
        run = lambda **kw: calibrate_stereo(left, right, args.board, args.square_mm * 1e-3,  # noqa: E731
                                            subpix_half_window=args.subpix_window_px, **kw, **options)
    if args.quiet or not sys.stderr.isatty():
        result = run()
    else:
        from rich.progress import Progress
        with Progress(transient=True) as bar:
            task = bar.add_task("finding the board", total=2 * len(left))
            result = run(progress=lambda done, total, what: bar.update(task, completed=done))

    rows = []
    for p in result.pairs:
        rows.append([p.index + 1, os.path.basename(p.left_name), os.path.basename(p.right_name), p.n_points,
                     _px(p.left_rms_px), _px(p.right_rms_px), _px(p.rms_px), "yes" if p.used else "no"])
    print(format_table(f"Stereo calibration, {result.board}",
                       ["pair", "left", "right", "points", "left px", "right px", "rms px", "used"], rows))
    for p in result.dropped:
        print(f"dropped pair {p.index + 1} ({os.path.basename(p.left_name)}, {os.path.basename(p.right_name)}): {p.reason}")
    for w in result.warnings:
        print(f"warning: {w}")
    rig = result.rig
    print(f"mono RMS: left {result.mono_rms_px[0]:.3f} px, right {result.mono_rms_px[1]:.3f} px")
    print(f"stereo RMS {result.rms_px:.3f} px over {len(result.used)} of {len(result.pairs)} pairs"
          f"{', intrinsics refined jointly' if result.refined else ', intrinsics from the mono calibrations'}")
    print(f"focal length: left {rig.left.f_px:.2f} px, right {rig.right.f_px:.2f} px; "
          f"baseline {rig.baseline_m * 1e3:.2f} mm")
    path = save_stereo(rig, args.out, comment=f"pbd-robot calibrate stereo: {len(result.used)} pairs, {result.board}")
    print(f"wrote {path}")
    return 0


def _px(v: float) -> str:
    return "-" if math.isnan(v) else f"{v:.3f}"
