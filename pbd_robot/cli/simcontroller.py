"""``pbd-robot sim-controller``: the local UR controller stand-in, and ``bench controller``."""

from __future__ import annotations


def register(commands, groups) -> None:
    p = commands.add_parser(
        "sim-controller",
        help="run a local UR e-Series controller stand-in (dashboard, script, RTDE ports) backed by the PyBullet arm",
        description="Serve the ports of a UR e-Series controller that ur_rtde uses (dashboard 29999, script "
                    "30002/30003, RTDE 30004) on a loopback address, backed by the PyBullet arm, in real time "
                    "(500 Hz). Try `pbd-robot replay traj.json --robot ur://127.0.0.1` against it. Test control "
                    "on port 29990: 'protective_stop', 'state', 'shutdown' (one line each); SIGUSR1 also "
                    "injects a protective stop. Ctrl-C stops it and frees the ports.")
    p.add_argument("--robot", default="ur5e", help="robot description (default ur5e)")
    p.add_argument("--host", default="127.0.0.1", help="loopback address to listen on (127.0.0.0/8; default 127.0.0.1)")
    p.add_argument("--unlock-delay-s", type=float, default=5.0,
                   help="the dashboard refuses 'unlock protective stop' this long after the stop (default 5, as a real controller)")
    p.add_argument("--tcp", metavar="X,Y,Z,RX,RY,RZ",
                   help="its active TCP, as set on a pendant [m, rad] (default: the robot description's)")
    p.set_defaults(run=_serve)

    b = groups["bench"].add_parser("controller", help="servoJ streaming through the real ur_rtde client and the stand-in: "
                                                      "duration against the plan, lateness per period, tracking")
    b.add_argument("--trajectory", help="trajectory file to stream (e.g. pbd_demo_out/trajectory.json; default: "
                                        "random joint moves of --duration-s)")
    b.add_argument("--duration-s", type=float, default=30.0, help="trajectory length without --trajectory (default 30 s)")
    b.add_argument("--robot", default="ur5e", help="robot description (default ur5e)")
    b.add_argument("--host", default="127.0.0.1", help="loopback address for the stand-in (default 127.0.0.1)")
    b.add_argument("--via", choices=("urrobot", "rtde"), default="urrobot",
                   help="stream through the URRobot backend (default) or straight through rtde_control")
    b.add_argument("--out", dest="output", help="JSON file (default bench_results/controller.json)")
    b.set_defaults(run=_bench)

    io = groups["bench"].add_parser("process-io", help="process outputs switched during a stream through ur_rtde's "
                                                       "RTDEIOInterface and the stand-in, timed by its own output bits")
    io.add_argument("--duration-s", type=float, default=20.0, help="stream length (default 20 s)")
    io.add_argument("--every-s", type=float, default=0.1, help="an output switch this often (default 0.1 s)")
    io.add_argument("--robot", default="ur5e", help="robot description (default ur5e)")
    io.add_argument("--host", default="127.0.0.1", help="loopback address for the stand-in (default 127.0.0.1)")
    io.add_argument("--seed", type=int, default=0, help="the joint moves and the switch times")
    io.add_argument("--out", dest="output", help="JSON file (default bench_results/process_io.json)")
    io.set_defaults(run=_bench_process_io)

    f = groups["bench"].add_parser("faults", help="protective stops injected mid-stream through ur_rtde and the stand-in: "
                                                  "how often the replay names the cause right")
    f.add_argument("--runs", type=int, default=20, help="streams, each stopped once (default 20)")
    f.add_argument("--robot", default="ur5e", help="robot description (default ur5e)")
    f.add_argument("--host", default="127.0.0.1", help="loopback address for the stand-in (default 127.0.0.1)")
    f.add_argument("--seed", type=int, default=0, help="where the stops are injected")
    f.add_argument("--out", dest="output", help="JSON file (default bench_results/faults.json)")
    f.set_defaults(run=_bench_faults)


def _serve(args) -> int:
    from ..sim.ur_controller import serve
    if not args.unlock_delay_s >= 0:
        from ..errors import InputError
        raise InputError(f"--unlock-delay-s must be >= 0, got {args.unlock_delay_s}")
    from ..tcp import parse_tcp
    tcp = None if args.tcp is None else parse_tcp(args.tcp)
    return serve(robot=args.robot, host=args.host, unlock_delay_s=args.unlock_delay_s, T_flange_tcp=tcp)


def _bench_process_io(args) -> int:
    from ..bench.process_io import run
    return run(duration_s=args.duration_s, every_s=args.every_s, robot=args.robot, host=args.host,
               output=args.output, seed=args.seed)


def _bench(args) -> int:
    from ..bench.controller import run
    return run(duration_s=args.duration_s, robot=args.robot, host=args.host, output=args.output, via=args.via,
               trajectory=args.trajectory)


def _bench_faults(args) -> int:
    from ..bench.faults import run
    return run(runs=args.runs, robot=args.robot, host=args.host, seed=args.seed, output=args.output)
