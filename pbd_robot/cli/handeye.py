"""Commands of the camera-to-robot calibration: ``calibrate handeye``, ``calibrate touch``,
``bench handeye``."""

from __future__ import annotations

import math
import sys
from dataclasses import replace

import numpy as np

from ..tables import format_table
from ..errors import InputError
from ..geometry import rotvec_from_matrix
from ..handeye import ExpectedNoise, HandEyeResult, calibrate_robot_held, calibrate_touch_points
from ..handeye_files import load_pose_pairs, load_touch_points, save_handeye
from ..provenance import samples_source_kind
from . import input_path

DEFAULT_OUT = "calib/handeye.yaml"


def register(commands, groups) -> None:
    p = groups["calibrate"].add_parser(
        "handeye", help="camera-to-robot calibration from robot poses with the teaching tool on the flange")
    p.add_argument("--samples", type=input_path,
                   help='JSON Lines, one pair a line: {"T_base_flange": [[4x4]], "T_cam_tool": [[4x4]]} (metres)')
    p.add_argument("--out", help=f"hand-eye file to write (default {DEFAULT_OUT}); with --record: the samples "
                                 "file to write (required)")
    p.add_argument("--noise-mm", type=float, default=0.3,
                   help="expected per-axis disagreement of a good pair at the tool tip [mm] (default 0.3)")
    p.add_argument("--noise-deg", type=float, default=0.2,
                   help="expected per-axis disagreement of a good pair in orientation [deg] (default 0.2)")
    p.add_argument("--keep-outliers", action="store_true", help="use every pair, drop none")
    _record_options(p, touch=False)
    p.set_defaults(run=_calibrate_handeye)

    p = groups["calibrate"].add_parser(
        "touch", help="camera-to-robot calibration from points touched with the tool tip and the robot's TCP")
    p.add_argument("--points", type=input_path,
                   help='JSON Lines, one point a line: {"p_base": [x, y, z], "p_cam": [x, y, z]} (metres)')
    p.add_argument("--out", help=f"hand-eye file to write (default {DEFAULT_OUT}); with --record: the points "
                                 "file to write (required)")
    p.add_argument("--noise-mm", type=float, default=0.5,
                   help="expected per-axis disagreement of a good touch [mm] (default 0.5)")
    p.add_argument("--keep-outliers", action="store_true", help="use every point, drop none")
    _record_options(p, touch=True)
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
    if args.record:
        return _record(args, touch=False)
    if args.samples is None:
        raise InputError("calibrate handeye needs --samples FILE (or --record --robot ADDRESS --out FILE to record one)")
    _positive(args, "noise_mm", "noise_deg")
    noise = ExpectedNoise(args.noise_mm * 1e-3, math.radians(args.noise_deg))
    A, B, labels = load_pose_pairs(args.samples)
    result = calibrate_robot_held(A, B, labels=labels, noise=noise, drop_outliers=not args.keep_outliers)
    result = replace(result, source_kind=samples_source_kind(args.samples))
    _report(result)
    print(f"wrote {save_handeye(result, args.out or DEFAULT_OUT)}")
    return 0


def _calibrate_touch(args) -> int:
    if args.record:
        return _record(args, touch=True)
    if args.points is None:
        raise InputError("calibrate touch needs --points FILE (or --record --robot ADDRESS --out FILE to record one)")
    _positive(args, "noise_mm")
    P_base, P_cam, labels = load_touch_points(args.points)
    result = calibrate_touch_points(P_base, P_cam, labels=labels, noise_m=args.noise_mm * 1e-3,
                                    drop_outliers=not args.keep_outliers)
    result = replace(result, source_kind=samples_source_kind(args.points))
    _report(result)
    print(f"wrote {save_handeye(result, args.out or DEFAULT_OUT)}")
    return 0


# ------------------------------------------------------------------------------ recording


def _record_options(p, touch: bool) -> None:
    what = "points" if touch else "samples"
    g = p.add_argument_group(f"recording the {what} (--record)")
    g.add_argument("--record", action="store_true",
                   help=f"record the {what} file (--out) with the robot and the cameras instead of calibrating")
    g.add_argument("--robot", dest="address", help="sim (the simulated arm) or ur://HOST")
    g.add_argument("--robot-model", default="ur5e", help="the arm's robot description (default ur5e)")
    g.add_argument("--source", nargs="+", default=["sim"], metavar="SRC",
                   help="sim (default: the synthetic rig, with the simulated arm or the controller stand-in) | "
                        "cameras 0,1")
    g.add_argument("--calib", help="stereo calibration (default: calib/stereo.yaml)")
    g.add_argument("--tool", help="tool file (default: calib/tool.yaml)")
    g.add_argument("--width", type=int, help="cameras: frame width [px]")
    g.add_argument("--height", type=int, help="cameras: frame height [px]")
    g.add_argument("--exposure", type=float, help="cameras: exposure (driver units; turns auto exposure off)")
    g.add_argument("--frames", type=int, default=3, help="tracked frame pairs averaged per sample (default 3)")
    g.add_argument("--discard", type=int, help="frame pairs dropped before each sample (default: 8 for cameras, "
                                               "0 for sim)")
    g.add_argument("--settle-s", type=float, default=0.3, help="the arm rests this long before a sample [s] (default 0.3)")
    g.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    g.add_argument("--seed", type=int, default=0, help="sim: sensor noise")
    if touch:
        return
    g.add_argument("--jogged", action="store_true",
                   help="take a sample whenever Enter is pressed, the arm jogged on the pendant in between "
                        "(default: the arm moves through generated poses after confirmation)")
    g.add_argument("--poses", type=int, default=15, help="generated poses (>= 12, default 15)")
    g.add_argument("--center-mm", help="X,Y,Z: centre of the poses in the base frame [mm] (default: the tool tip "
                                       "where the arm is now)")
    g.add_argument("--tilt-deg", type=float, default=25.0, help="largest tilt of the tool axis [deg] (default 25)")
    g.add_argument("--spin-deg", type=float, default=40.0, help="largest turn about the tool axis [deg] (default 40)")
    g.add_argument("--spread-mm", type=float, default=100.0, help="tool tip within this of the centre [mm] (default 100)")
    g.add_argument("--tool-offset-mm", type=float, default=150.0,
                   help="the tool tip's rough distance from the flange along its axis [mm] (default 150)")
    g.add_argument("--speed-rad-s", type=float, default=0.25, help="moveJ speed of the leading joint [rad/s] "
                                                                   "(default 0.25, at most 1)")
    g.add_argument("--acceleration-rad-s2", type=float, default=0.5, help="moveJ acceleration [rad/s^2] (default 0.5)")
    g.add_argument("--cell", type=input_path, help="cell file the moves are rehearsed in (default ./calib/cell.yaml "
                                                   "or the shipped one)")
    g.add_argument("--watchdog-ms", type=float, default=100.0,
                   help="UR: while the arm moves, the controller stops it when no command arrives for this long "
                        "[ms] (default 100; raise it only for the controller stand-in on a loaded machine)")
    g.add_argument("--yes", action="store_true", help="do not ask for confirmation before moving a real arm")


def _record(args, touch: bool) -> int:
    from contextlib import ExitStack

    from ..handeye_record import RecordSettings, ToolCamera, header_for
    from ..provenance import SYNTHETIC_SOURCE
    from ..kinematics import load_robot
    from ..resources import default_file
    from ..robot import parse_address
    from ..tool import load_tool
    from ..tracker import Tracker
    from ..vision.camera import load_stereo

    if not args.address:
        raise InputError("--record needs --robot sim or --robot ur://HOST")
    if not args.out:
        raise InputError(f"--record needs --out FILE (the {'points' if touch else 'samples'} file to write)")
    kind, host = parse_address(args.address)
    source_kind = args.source[0]
    if source_kind not in ("sim", "cameras"):
        raise InputError(f"--source must be sim or cameras for recording, got {source_kind!r}")
    if kind == "sim" and source_kind != "sim":
        raise InputError("--robot sim films the simulated arm: it needs --source sim")
    if kind == "ur" and source_kind == "sim":
        from ..sim.ur_controller import check_loopback
        try:
            check_loopback(host)
        except InputError:
            raise InputError(f"--source sim renders the synthetic cell, not the cell of the arm at {args.address}: give "
                             "the cameras (--source cameras 0,1); --source sim goes with the controller stand-in on "
                             "127.0.0.1 only") from None
        if touch:
            raise InputError("touch points on the synthetic rig are recorded with --robot sim (a scripted operator "
                             "touches the synthetic cell's points)")
    settings = RecordSettings(frames=args.frames, settle_s=args.settle_s,
                              discard=args.discard if args.discard is not None else (8 if source_kind == "cameras" else 0))
    stereo_path = args.calib or default_file("calib", "stereo.yaml")
    tool_path = args.tool or default_file("calib", "tool.yaml")
    rig, tool = load_stereo(stereo_path), load_tool(tool_path)
    model = load_robot(args.robot_model)
    flange = model.with_tcp(np.eye(4))
    jogged = touch or args.jogged
    with ExitStack() as stack:
        robot, extra = _record_robot(args, kind, host, flange, touch, jogged, stack)
        source = stack.enter_context(_record_source(args, source_kind, robot, flange, extra, tool))
        camera = ToolCamera(source, Tracker(rig, tool), settings)
        mode = "touch" if touch else ("jogged" if args.jogged else "generated")
        header = header_for(args.address, model.name, mode, source.name, stereo_path, tool_path,
                            SYNTHETIC_SOURCE if source_kind == "sim" else source_kind)
        if touch:
            result = _record_touch(args, robot, camera, header, extra)
        elif args.jogged:
            result = _record_jogged(args, robot, camera, header, extra)
        else:
            result = _record_tour(args, kind, robot, flange, camera, header)
    print(result.summary())
    need = 4 if touch else 5
    if result.samples >= need:
        verb = "touch --points" if touch else "handeye --samples"
        print(f"next: pbd-robot calibrate {verb} {result.path} --out calib/handeye.yaml")
    if result.stopped:
        return 1
    if result.samples < need:
        print(f"pbd-robot: error: {result.samples} {'points' if touch else 'samples'} recorded; the calibration needs "
              f"at least {need}", file=sys.stderr)
        return 1
    return 0


def _record_robot(args, kind, host, flange, touch, jogged, stack):
    """The robot to record with, and for the simulated arm the stand-in operator's data."""
    from ..robot import connect_robot
    from ..robot.ur import URMonitor
    extra = {}
    if kind == "sim":
        from ..dryrun import load_cell_or_default
        from ..robot.sim import SimRobot
        from ..sim.calibration_view import start_joints, touch_start_joints
        cell = load_cell_or_default(getattr(args, "cell", None))
        model = flange.with_tcp(_SIM_TOUCH_TCP) if touch else flange
        q0 = touch_start_joints(model) if touch else start_joints(flange)
        robot = stack.enter_context(SimRobot(model, q0=q0, cell=cell))
        extra["model"] = model
        if touch:       # the stand-in operator touches the synthetic cell's points
            from ..sim.calibration_view import SimulatedToucher, touch_points
            extra["touch"] = SimulatedToucher(robot, model, touch_points())
        return robot, extra
    if jogged:      # read only: the pendant keeps control of the arm
        return stack.enter_context(URMonitor(host, flange)), extra
    from ..robot.ur import URSettings
    _positive(args, "watchdog_ms")
    settings = URSettings(watchdog_s=args.watchdog_ms * 1e-3)
    return stack.enter_context(connect_robot(args.address, flange, flange.period_s, settings=settings)), extra


def _record_source(args, source_kind, robot, flange, extra, tool):
    from ..vision.camera_source import CameraSettings, CameraSource
    if source_kind == "cameras":
        rest = args.source[1:]
        if len(rest) != 1 or len(rest[0].split(",")) != 2:
            raise InputError("--source cameras needs two devices as one value, e.g. 'cameras 0,1'")
        return CameraSource(rest[0].split(","), CameraSettings(
            width=args.width, height=args.height, exposure=args.exposure,
            auto_exposure=False if args.exposure is not None else None))
    if len(args.source) != 1:
        raise InputError("--source sim takes no further values")
    from ..sim.calibration_view import LiveSyntheticSource, tool_on_arm, true_flange_tool
    from ..sim.operator import SyntheticCell
    if "touch" in extra:
        return LiveSyntheticSource(extra["touch"].hand_pose, tool=tool, seed=args.seed)
    return LiveSyntheticSource(tool_on_arm(robot, flange, SyntheticCell().T_base_cam, true_flange_tool()),
                               tool=tool, seed=args.seed)


# the simulated arm's touch pointer for `calibrate touch --record --robot sim`: 150 mm along the flange axis
_SIM_TOUCH_TCP = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0.15], [0, 0, 0, 1.0]])


def _tour_settings(args):
    from ..geometry import make_T
    from ..handeye_tour import TourSettings
    _positive(args, "tilt_deg", "spin_deg", "spread_mm", "tool_offset_mm", "speed_rad_s", "acceleration_rad_s2")
    return TourSettings(poses=args.poses, tilt_rad=math.radians(args.tilt_deg), spin_rad=math.radians(args.spin_deg),
                        spread_m=args.spread_mm * 1e-3, T_flange_tool=make_T(np.eye(3), [0, 0, args.tool_offset_mm * 1e-3]),
                        speed_rad_s=args.speed_rad_s, acceleration_rad_s2=args.acceleration_rad_s2, seed=args.seed)


def _center(args):
    if not args.center_mm:
        return None
    try:
        c = np.array([float(v) for v in args.center_mm.split(",")])
    except ValueError:
        c = np.zeros(0)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"--center-mm must be X,Y,Z in millimetres, got {args.center_mm!r}")
    return c * 1e-3


def _record_tour(args, kind, robot, flange, camera, header):
    from ..dryrun import load_cell_or_default
    from ..errors import DryRunFailed
    from ..handeye_record import record_tour
    from ..handeye_tour import plan_tour
    settings = _tour_settings(args)
    start = camera.measure()
    if not start.valid:
        raise InputError(f"the tool is not tracked at the arm's start pose ({start.reason}): jog the arm so that the "
                         "tool on the flange faces both cameras, then run this again")
    tour = plan_tour(flange, np.asarray(robot.joint_positions()), settings, T_cam_tool_start=start.T_cam_tool,
                     center_m=_center(args), cell=load_cell_or_default(args.cell))
    print(tour.summary())
    if robot.moves_hardware and not args.yes:
        if not sys.stdin.isatty():
            raise DryRunFailed(f"refusing to move {args.address} without confirmation: no terminal to ask on "
                               "(pass --yes to confirm in advance)")
        if input(f"move the arm at {args.address} through these {len(tour.q)} poses? type 'yes': ").strip().lower() != "yes":
            raise DryRunFailed("not confirmed; the arm was not moved")
    return record_tour(robot, tour, camera, args.out, header, overwrite=args.overwrite, on_message=print)


def _ask(text: str) -> bool:
    """Wait for Enter; False on 'q' or the end of input."""
    try:
        answer = input(text)
    except EOFError:
        print()
        return False
    return answer.strip().lower() not in ("q", "quit", "done")


def _record_jogged(args, robot, camera, header, extra):
    from ..handeye_record import record_jogged
    from ..handeye_tour import plan_tour
    if "model" in extra:     # the simulated arm: the stand-in operator jogs it through generated poses
        from ..sim.calibration_view import SimulatedJogger
        tour = plan_tour(extra["model"], np.asarray(robot.joint_positions()), _tour_settings(args))
        ready = SimulatedJogger(robot, extra["model"], tour.T_base_flange)
    else:
        def ready(k: int) -> bool:
            return _ask(f"sample {k + 1}: jog the arm to a new pose (tool in view of both cameras, turned tens of "
                        "degrees from the others), let it rest, press Enter (q + Enter: finish): ")
    return record_jogged(robot, camera, args.out, header, ready, overwrite=args.overwrite, on_message=print)


def _record_touch(args, robot, camera, header, extra):
    from ..handeye_record import record_touch
    ready = extra.get("touch")
    if ready is None:
        def ready(k: int, half: str) -> bool:
            if half == "tool":
                return _ask(f"point {k + 1}: hold the teaching tool's tip on the point, still, press Enter "
                            "(q + Enter: finish): ")
            return _ask(f"point {k + 1}: take the tool away, jog the robot's TCP (set on the pendant) onto the same "
                        "point, press Enter: ")
    return record_touch(robot, camera, args.out, header, ready, overwrite=args.overwrite, on_message=print)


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
