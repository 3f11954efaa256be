"""Commands of the kinematics: ``kinematics show|fk|ik`` and ``bench kinematics``."""

from __future__ import annotations

import math

import numpy as np

from ..geometry import make_T, matrix_from_rotvec, rotvec_from_matrix


def register(commands, groups) -> None:
    kin = commands.add_parser("kinematics", help="robot descriptions: limits, forward and inverse kinematics")
    sub = kin.add_subparsers(dest="kinematics_command", required=True, metavar="WHAT")

    p = sub.add_parser("show", help="print a robot description (limits, DH, period)")
    p.add_argument("robot", nargs="?", default="ur5e", help="shipped name (ur3e, ur5e, ur10e, ur16e, ur3, ur5, ur10) or a robot YAML/URDF")
    p.set_defaults(run=_show)

    p = sub.add_parser("fk", help="TCP pose (x y z [m], rx ry rz UR rotation vector [rad]) of joint values")
    p.add_argument("robot", help="robot name or file")
    p.add_argument("q_rad", nargs=6, type=float, metavar="Q", help="six joint values [rad], base first")
    p.set_defaults(run=_fk)

    p = sub.add_parser("ik", help="joint values [rad] for a TCP pose (x y z [m], rx ry rz [rad], as RTDE reports)")
    p.add_argument("robot", help="robot name or file")
    p.add_argument("pose", nargs=6, type=float, metavar="P", help="x y z [m] rx ry rz [rad]")
    p.add_argument("--seed-rad", nargs=6, type=float, metavar="Q", help="joints to stay close to (default: home)")
    p.set_defaults(run=_ik)

    p = groups["bench"].add_parser("kinematics", help="FK vs DH, IK success/accuracy/speed, unreachable poses, path reachability")
    p.add_argument("--robot", default="ur5e", help="robot for the IK and path figures (default ur5e)")
    p.add_argument("--fk-samples", type=int, default=1000, help="random joint sets per robot for FK (default 1000)")
    p.add_argument("--ik-poses", type=int, default=10000, help="random reachable poses (default 10000)")
    p.add_argument("--unreachable-poses", type=int, default=10000, help="unreachable poses (default 10000)")
    p.add_argument("--path-samples", type=int, default=5000, help="samples of the demonstrated-like path (default 5000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", dest="output", help="JSON file (default bench_results/kinematics.json)")
    p.set_defaults(run=_bench)


def _show(args) -> int:
    from ..kinematics import load_robot
    r = load_robot(args.robot)
    print(f"{r.name}: series {r.series}, control period {r.period_s * 1e3:g} ms, reach {r.reach_m:g} m, "
          f"payload {r.payload_kg:g} kg, urdf {r.urdf_path}")
    if r.dh is not None:
        print("DH  a [m]: " + " ".join(f"{x:g}" for x in r.dh.a))
        print("    d [m]: " + " ".join(f"{x:g}" for x in r.dh.d))
    print(f"{'joint':<22}{'min deg':>9}{'max deg':>9}{'deg/s':>8}{'rad/s^2':>9}{'rad/s^3':>9}")
    L = r.limits
    for j, name in enumerate(r.joint_names):
        print(f"{name:<22}{math.degrees(L.q_min[j]):>9.1f}{math.degrees(L.q_max[j]):>9.1f}"
              f"{math.degrees(L.qd_max[j]):>8.0f}{L.qdd_max[j]:>9.1f}{L.qddd_max[j]:>9.0f}")
    return 0


def _fk(args) -> int:
    from ..kinematics import load_robot
    T = load_robot(args.robot).fk_tcp(np.array(args.q_rad))
    print(" ".join(f"{v:.6f}" for v in (*T[:3, 3], *rotvec_from_matrix(T[:3, :3]))))
    return 0


def _ik(args) -> int:
    from ..kinematics import load_robot
    robot = load_robot(args.robot)
    T = make_T(matrix_from_rotvec(args.pose[3:]), args.pose[:3])
    q = robot.ik(T, None if args.seed_rad is None else np.array(args.seed_rad))
    print(" ".join(f"{v:.6f}" for v in q))
    return 0


def _bench(args) -> int:
    from ..bench.kinematics import main
    return main(args)
