"""Commands of the tracker: ``tool show``, ``track``, ``bench tracking``."""

from __future__ import annotations

import csv
import io
import json

import numpy as np

from ..errors import InputError
from ..files import atomic_write_text
from ..geometry import xyzw_from_matrix
from ..resources import default_file
from ..tool import load_tool
from ..vision.camera import load_stereo

TRACK_COLUMNS = ["frame", "t", "x", "y", "z", "qx", "qy", "qz", "qw", "markers", "residual_m", "reproj_px"]
LIVE_PHASE_MAX_MS = 16.7     # the live test's right camera at most half a 30 fps period off the left [ms]


def register(commands, groups) -> None:
    p = groups["tool"].add_parser("show", help="print the teaching tool's geometry (tool frame, metres)")
    p.add_argument("--tool", help="tool file (default: calib/tool.yaml)")
    p.add_argument("--json", action="store_true", help="print the tool as JSON")
    p.set_defaults(run=_tool_show)

    p = commands.add_parser("track", help="tool poses from stereo image pairs -> CSV",
                            description="Track the tool in two image folders. Frames are timed by their file names "
                                        "when those are integer nanoseconds, else by a times.csv beside the images "
                                        "(file,t_s), else by their order at --fps; each left frame is paired with "
                                        "the right frame nearest in time, and the pose is given at the left frame's "
                                        "time with the right camera's view brought to it.")
    p.add_argument("--calib", help="stereo calibration (default: calib/stereo.yaml)")
    p.add_argument("--tool", help="tool file (default: calib/tool.yaml)")
    p.add_argument("--left", required=True, help="left images: a glob pattern, e.g. 'L/*.png'")
    p.add_argument("--right", required=True, help="right images: a glob pattern, e.g. 'R/*.png'")
    p.add_argument("--out", required=True, help="CSV of poses (tool tip frame in the left camera frame, metres; "
                                                "t: the left frame's time [s])")
    _timing_arguments(p)
    p.set_defaults(run=_track)

    p = groups["calibrate"].add_parser(
        "time-offset", help="estimate the right camera's clock offset from a recording of the moving tool",
        description="Track a recording of the tool moving (0.1-0.3 m/s, in all directions, a few seconds), find "
                    "the offset between the cameras' clocks that fits the stereo views best and store it as "
                    "time_offset_s in the stereo calibration (the OpenCV nodes stay as they are).")
    p.add_argument("--left", required=True, help="left images: a glob pattern")
    p.add_argument("--right", required=True, help="right images: a glob pattern")
    p.add_argument("--calib", help="stereo calibration to read (default: calib/stereo.yaml)")
    p.add_argument("--tool", help="tool file (default: calib/tool.yaml)")
    p.add_argument("--out", help="stereo calibration to write (default: the one read)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate when the images carry no times [1/s]")
    p.add_argument("--line-delay-us", type=float,
                   help="rolling shutter: each row exposed this much after the one above [us]; stored as line_delay_s")
    p.add_argument("--exposure-ms", type=float,
                   help="the cameras' exposure time [ms] (motion blur in the marker fit); stored as exposure_s")
    p.set_defaults(run=_calibrate_time_offset)

    p = groups["bench"].add_parser("switch", help="the tool's switch sphere read while teaching the hole task, "
                                                  "against the synthetic operator's thumb")
    p.add_argument("--lighting", nargs="+", default=["office"], metavar="NAME",
                   help="lighting conditions (names of the synthetic rig's, or all; default office)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the webcams (default 30)")
    p.add_argument("--holes", type=int, default=3, help="holes of the task (3..6; default 3: the first row)")
    p.add_argument("--seed", type=int, default=0, help="tremor and sensor noise")
    p.add_argument("--out", dest="output", help="JSON file (default bench_results/switch.json)")
    p.set_defaults(run=_bench_switch)

    p = groups["bench"].add_parser("tracking", help="tracker accuracy, robustness and speed on the synthetic rig")
    p.add_argument("--quick", action="store_true", help="fewer frames (a few minutes)")
    p.add_argument("--poses", type=int, help="number of random poses (default 300)")
    p.add_argument("--lighting-frames", type=int, help="frames per lighting condition (default 30)")
    p.add_argument("--only", help="comma-separated sections: accuracy, lighting, ghosts, occlusion, speed, live "
                                  "(default all)")
    p.add_argument("--live-seconds", type=float, help="length of the live test [s] (default 60)")
    p.add_argument("--live-workers", type=int, help="the live test's tracking workers (teach --track-workers; default 1)")
    p.add_argument("--live-phase-ms", type=float,
                   help="the live test's right camera exposes this long after the left one [ms] (free-running "
                        "webcams: anything in -16.7..16.7 at 30 fps; default 0, the cameras in step)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="JSON file (default bench_results/tracking.json)")
    p.add_argument("--motion", action="store_true",
                   help="only the motion section: the tool moving 0.05-0.3 m/s, free-running cameras (phase, "
                        "exposure, rolling shutter, clock offset), with and without the compensation "
                        "(writes bench_results/tracking_motion.json)")
    p.add_argument("--motion-frames", type=int, default=90, help="pairs per motion case (default 90)")
    p.add_argument("--motion-cases", metavar="KEYS",
                   help="comma-separated motion cases (phase13, phase16.7, phase-13, same-instant, offset7, rolling30, "
                        "exposure20, slow, exposure4, fast; default all)")
    p.set_defaults(run=_bench_tracking)


def _bench_tracking(args) -> int:
    if args.motion_cases and not args.motion:
        raise InputError("--motion-cases selects cases of the motion section: give --motion too")
    if args.motion:
        from ..bench import tracking_motion
        return tracking_motion.main_motion(args.motion_frames, args.seed, args.out, args.motion_cases)
    if args.live_workers is not None and args.live_workers < 1:
        raise InputError(f"--live-workers {args.live_workers}: expected 1 or more tracking workers")
    if args.live_phase_ms is not None and not abs(args.live_phase_ms) <= LIVE_PHASE_MAX_MS:
        raise InputError(f"--live-phase-ms {args.live_phase_ms:g}: expected a phase within "
                         f"-{LIVE_PHASE_MAX_MS}..{LIVE_PHASE_MAX_MS} ms (half a frame period at 30 fps)")
    from ..bench import tracking   # renders hundreds of frames; imported only when run
    only = None
    if args.only:
        only = tuple(x.strip() for x in args.only.split(",") if x.strip())
        unknown = [x for x in only if x not in tracking.SECTIONS]
        if unknown:
            raise InputError(f"--only {args.only!r}: unknown section {unknown[0]!r}; sections are "
                             f"{', '.join(tracking.SECTIONS)}")
    return tracking.main(args.quick, args.seed, args.out, args.poses, only, args.lighting_frames, args.live_seconds,
                         args.live_workers, args.live_phase_ms)


def _bench_switch(args) -> int:
    from ..bench.switch import run
    return run(lighting=args.lighting, fps=args.fps, holes=args.holes, seed=args.seed, output=args.output)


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
    if tool.switch is not None:
        c = tool.switch.center_m * 1e3
        print(f"switch sphere (not used for the pose): diameter {2 * tool.switch.radius_m * 1e3:.1f} mm at "
              f"({c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f}) mm")
    for problem in tool.check_design():
        print(f"warning: {problem}")
    return 0


def _timing_arguments(p) -> None:
    p.add_argument("--fps", type=float, default=30.0, help="frame rate when the images carry no times [1/s] (default 30)")
    p.add_argument("--time-offset-ms", type=float,
                   help="the right camera's clock minus the left one's [ms] (default: stereo.yaml's time_offset_s, "
                        "else estimated from the moving tool)")
    p.add_argument("--line-delay-us", type=float,
                   help="rolling shutter line delay [us] (default: stereo.yaml's line_delay_s, else 0)")
    p.add_argument("--exposure-ms", type=float,
                   help="the cameras' exposure time [ms]: the marker fit models the motion blur of a moving tool "
                        "(default: stereo.yaml's exposure_s, else 0 = not modelled)")


def _timing(args, rig):
    """(CameraTiming, whether to estimate the offset) from the flags and the calibration."""
    from dataclasses import replace
    from ..vision.timing import CameraTiming
    timing = CameraTiming.from_rig(rig)
    if args.line_delay_us is not None:
        timing = replace(timing, line_delay_s=args.line_delay_us * 1e-6)
    if args.exposure_ms is not None:
        timing = replace(timing, exposure_s=args.exposure_ms * 1e-3)
    if args.time_offset_ms is not None:
        return replace(timing, time_offset_s=args.time_offset_ms * 1e-3), False
    return timing, "time_offset_s" not in rig.extra


def _run_tracking(args, rig, tool, timing, estimate: bool):
    from ..tracker import Tracker
    from ..vision.file_sources import ImageFolderSource
    from ..timed_tracker import track_recording
    source = ImageFolderSource(args.left, args.right, fps=args.fps, time_offset_s=timing.time_offset_s)
    unpaired = len(source.files[0]) - len(source)
    print(f"{source.timing}; {len(source)} pairs by time"
          + (f" ({unpaired} left frames without a right one within {source.pair_tolerance_s * 1e3:.1f} ms)"
             if unpaired else ""))
    return source, track_recording(source, Tracker(rig, tool), timing, estimate_offset=estimate)


def _offset_line(result, timing, estimate: bool) -> str:
    if result.offset is not None:
        return "clock offset: estimated " + result.offset.line()
    if estimate:
        note = result.offset_note.removeprefix("clock offset: ")
        return f"clock offset: not estimated ({note}); using {timing.time_offset_s * 1e3:+.2f} ms"
    return f"clock offset: {timing.time_offset_s * 1e3:+.2f} ms (given)"


def _track(args) -> int:
    rig = load_stereo(args.calib or default_file("calib", "stereo.yaml"))
    tool = load_tool(args.tool)
    timing, estimate = _timing(args, rig)
    source, result = _run_tracking(args, rig, tool, timing, estimate)
    print(_offset_line(result, timing, estimate))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(TRACK_COLUMNS)
    found = 0
    for record, pose in zip(result.records, result.poses):
        t = f"{record.t_s:.9f}"
        if pose.valid:
            found += 1
            p, q = pose.T_cam_tool[:3, 3], xyzw_from_matrix(pose.T_cam_tool[:3, :3])
            writer.writerow([record.index, t, *(f"{v:.7f}" for v in p), *(f"{v:.8f}" for v in q), len(pose.markers),
                             f"{pose.residual_m:.3e}", f"{pose.reproj_px:.4f}"])
        else:
            writer.writerow([record.index, t, "", "", "", "", "", "", "", 0, "", ""])
    atomic_write_text(args.out, buf.getvalue())
    print(f"{found} of {len(result.records)} pairs with a pose; written {args.out}")
    return 0


def _calibrate_time_offset(args) -> int:
    from dataclasses import replace
    from ..vision.camera import save_stereo
    from ..vision.timing import CameraTiming
    path = args.calib or default_file("calib", "stereo.yaml")
    rig = load_stereo(path)
    tool = load_tool(args.tool)
    timing = replace(CameraTiming.from_rig(rig), time_offset_s=0.0)
    if args.line_delay_us is not None:
        timing = replace(timing, line_delay_s=args.line_delay_us * 1e-6)
    if args.exposure_ms is not None:
        timing = replace(timing, exposure_s=args.exposure_ms * 1e-3)
    _, result = _run_tracking(args, rig, tool, timing, True)
    if result.offset is None:
        raise InputError(f"time offset: {result.offset_note}")
    out = args.out or path
    extra = {**rig.extra, "time_offset_s": float(result.offset.offset_s), "line_delay_s": float(timing.line_delay_s),
             "exposure_s": float(timing.exposure_s)}
    save_stereo(replace(rig, extra=extra), out)
    print(result.offset.line())
    print(f"written {out} (time_offset_s {result.offset.offset_s:.6f}, line_delay_s {timing.line_delay_s:.3e})")
    return 0
