"""Commands from demonstration to trajectory: ``plan``, ``export``, ``bench trajectory``."""

from __future__ import annotations

from . import input_path


def register(commands, groups) -> None:
    p = commands.add_parser("plan", help="plan a jerk-limited robot trajectory from a demonstration")
    p.add_argument("demo", type=input_path, help="demonstration file (JSON Lines)")
    p.add_argument("--robot", default="ur5e", help="robot name or description file (default ur5e)")
    p.add_argument("--handeye", help="hand-eye calibration with T_base_cam (default: calib/handeye.yaml)")
    p.add_argument("--mode", choices=("waypoints", "continuous"), default="continuous",
                   help="waypoints: dwells and flagged samples; continuous: the whole smoothed path (default)")
    p.add_argument("--segments", choices=("joint", "linear"), default="joint",
                   help="waypoint mode: joint (PTP) or linear (Cartesian line) moves (default joint)")
    p.add_argument("--speed", type=float, default=0.5, help="speed factor in (0, 1] on the robot's limits (default 0.5)")
    p.add_argument("--tcp-speed-mm-s", type=float, default=250.0, help="TCP speed limit at speed 1 [mm/s] (default 250)")
    p.add_argument("--keep-timing", action="store_true", help="take at least as long as demonstrated (divided by --speed)")
    tcp_options(p)
    p.add_argument("--tool-tcp-mm", nargs=3, type=float, metavar=("X", "Y", "Z"),
                   help="where on the taught tool the robot's TCP goes, in the teaching tool's frame [mm] "
                        "(default: the pointer tip)")
    p.add_argument("--tool-tcp-rotvec-deg", nargs=3, type=float, metavar=("RX", "RY", "RZ"),
                   help="rotation of the robot TCP in the tool frame, rotation vector [deg]")
    p.add_argument("--q-start-rad", nargs=6, type=float, metavar="Q",
                   help="the robot's joints to start the IK from [rad] (default: its home configuration)")
    p.add_argument("--dwell-s", type=float, default=0.5,
                   help="the tool held still this long is a dwell [s]: a waypoint, or in continuous mode a stop "
                        "(default 0.5)")
    p.add_argument("--dwell-tolerance-mm", type=float, default=1.5, help="... within this [mm] (default 1.5)")
    p.add_argument("--hold-s", type=float, default=0.2,
                   help="continuous mode: rest this long at each dwell [s] (--keep-timing: as long as shown; default 0.2)")
    p.add_argument("--no-stops", action="store_true", help="continuous mode: pass the dwells without stopping")
    p.add_argument("--cell", type=input_path,
                   help="cell file: the arm's configuration is chosen to stay clear of its table and boxes, and "
                        "its process section maps the demonstration's events to outputs "
                        "(default ./calib/cell.yaml or the shipped one)")
    p.add_argument("--out", required=True, help="trajectory file to write (JSON)")
    p.set_defaults(run=_plan)

    p = commands.add_parser("export", help="export a trajectory as CSV, JSON, URScript or ROS 2 YAML")
    p.add_argument("trajectory", type=input_path, help="trajectory file from 'plan'")
    p.add_argument("--format", required=True, choices=("csv", "json", "urscript", "ros"))
    p.add_argument("--unchecked", action="store_true",
                   help="urscript/ros: export without a passing dry run of this trajectory (NAME.dryrun.json beside "
                        "it); the file then starts with a warning")
    p.add_argument("--out", required=True, help="file to write")
    p.set_defaults(run=_export)

    p = groups["bench"].add_parser("trajectory", help="duration vs TOPP-RA time-optimal; end-to-end planning time per stage")
    p.add_argument("--samples", type=int, default=2000, help="samples of the continuous demonstration (default 2000)")
    p.add_argument("--seeds", type=int, default=8, help="random demonstrations per case (default 8)")
    p.add_argument("--cell-demos", type=int, default=50,
                   help="random demonstrations in the default cell, some near the table, each dry-run (default 50)")
    p.add_argument("--robot", default="ur5e")
    p.add_argument("--out", dest="output", help="JSON file (default bench_results/trajectory.json)")
    p.set_defaults(run=_bench)


def tcp_options(p) -> None:
    """--tcp / --tcp-file: the robot's TCP (``plan`` and ``replay DEMO``)."""
    p.add_argument("--tcp", metavar="X,Y,Z,RX,RY,RZ",
                   help="the robot's TCP as on the pendant: flange to TCP [m] and rotation vector [rad] "
                        "(default: the hand-eye file's T_flange_tool, when calibrated with the teaching tool "
                        "on the flange)")
    p.add_argument("--tcp-file", type=input_path, help="the robot's TCP from a file (pbd-robot.tcp: xyz_m, rotvec_rad)")


def _plan(args) -> int:
    from ..demonstration import read_demo
    from ..export import save_trajectory
    from ..planning import PlanOptions, plan_demonstration

    read = read_demo(args.demo)
    if read.dropped:
        print(f"warning: {read.summary(args.demo)}")
    options = PlanOptions(robot=args.robot, mode=args.mode, segments=args.segments, speed=args.speed,
                          tcp_speed_mm_s=args.tcp_speed_mm_s, keep_timing=args.keep_timing,
                          tool_tcp_mm=args.tool_tcp_mm, tool_tcp_rotvec_deg=args.tool_tcp_rotvec_deg,
                          q_start_rad=args.q_start_rad, dwell_s=args.dwell_s,
                          dwell_tolerance_mm=args.dwell_tolerance_mm, hold_s=args.hold_s, no_stops=args.no_stops,
                          tcp=args.tcp, tcp_file=args.tcp_file)
    result = plan_demonstration(read.demo, options, args.handeye, args.cell, where=str(args.demo), on_message=print)
    what = "the waypoints" if args.mode == "waypoints" else "the path's knots"
    print(f"reachability of {what}: " + result.reachability.summary())
    print(result.summary())
    path = save_trajectory(result.trajectory, args.out)
    print(f"wrote {path} (trajectory {result.trajectory.trajectory_hash[:16]}, "
          f"demonstration {result.trajectory.demo_hash[:16]})")
    return 0


def _export(args) -> int:
    from ..dryrun import load_report, report_path
    from ..export import GATED_FORMATS, approval_problem, export_trajectory, load_trajectory
    traj = load_trajectory(args.trajectory)
    approval = None
    rp = report_path(args.trajectory)
    if args.format in GATED_FORMATS and rp.is_file():
        approval = load_report(rp)
    path = export_trajectory(traj, args.format, args.out, approval=approval, unchecked=args.unchecked)
    print(f"wrote {path} ({args.format}, {len(traj)} samples, {traj.duration_s:.2f} s)")
    if args.format in GATED_FORMATS:
        why = approval_problem(traj, approval)
        print(f"WARNING: {path} is marked as not rehearsed: {why}" if why else f"its dry run ({rp.name}) passed")
    return 0


def _bench(args) -> int:
    from ..bench.trajectory import main
    return main(args)
