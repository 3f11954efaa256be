"""Commands that edit a demonstration without losing it: ``edit`` and ``history``."""

from __future__ import annotations

import numpy as np

from . import input_path


def register(commands, groups) -> None:
    p = commands.add_parser("edit", help="edit a demonstration into a new version (the original is never changed)")
    p.add_argument("demo", type=input_path, help="demonstration file (JSON Lines)")
    p.add_argument("--out", help="the new version (default DEMO.vN.jsonl, the next free N)")
    p.add_argument("--list", action="store_true", help="show the waypoints, events and segment speeds with their numbers")
    ops = p.add_argument_group("edits (one per call; times on the demonstration's clock [s])")
    ops.add_argument("--trim-start-s", type=float, metavar="T", help="drop what was taught before T")
    ops.add_argument("--trim-end-s", type=float, metavar="T", help="drop what was taught after T")
    ops.add_argument("--cut", nargs=2, type=float, metavar=("T0", "T1"), help="remove the span T0..T1")
    ops.add_argument("--delete-waypoint", type=int, metavar="I", help="delete waypoint I (see --list)")
    ops.add_argument("--move-waypoint", nargs=4, type=float, metavar=("I", "DX", "DY", "DZ"),
                     help="move waypoint I by DX DY DZ [mm] in the robot base frame (uses --handeye)")
    ops.add_argument("--speed", nargs=3, type=float, metavar=("T0", "T1", "FACTOR"),
                     help="plan the span T0..T1 at FACTOR (0, 1] of its speed (a bead, a hole)")
    ops.add_argument("--add-event", nargs=2, metavar=("T", "NAME"), help="add event NAME (e.g. process_on) at T")
    ops.add_argument("--move-event", nargs=2, type=float, metavar=("I", "T"), help="move event I to T")
    ops.add_argument("--delete-event", type=int, metavar="I", help="delete event I")
    ops.add_argument("--smooth", nargs=3, type=float, metavar=("T0", "T1", "WINDOW_S"),
                     help="smooth the span T0..T1 with a window of WINDOW_S [s] (plan's default 0.1)")
    p.add_argument("--handeye", help="hand-eye calibration for --move-waypoint (default: calib/handeye.yaml)")
    p.set_defaults(run=_edit)

    p = commands.add_parser("history", help="list a demonstration's versions back to the original")
    p.add_argument("demo", type=input_path, help="demonstration file (JSON Lines)")
    p.set_defaults(run=_history)


def _op(args) -> tuple[str, dict] | None:
    from ..errors import InputError
    chosen = []
    if args.trim_start_s is not None or args.trim_end_s is not None:
        chosen.append(("trim", {"start_s": args.trim_start_s, "end_s": args.trim_end_s}))
    if args.cut:
        chosen.append(("cut", {"t0": args.cut[0], "t1": args.cut[1]}))
    if args.delete_waypoint is not None:
        chosen.append(("delete_waypoint", {"index": args.delete_waypoint}))
    if args.move_waypoint:
        i, *d = args.move_waypoint
        if i != int(i):
            raise InputError(f"--move-waypoint: I must be a waypoint number, got {i:g}")
        chosen.append(("move_waypoint", {"index": int(i), "delta_base_m": np.array(d) * 1e-3}))
    if args.speed:
        chosen.append(("set_speed", {"t0": args.speed[0], "t1": args.speed[1], "factor": args.speed[2]}))
    if args.add_event:
        try:
            t = float(args.add_event[0])
        except ValueError:
            raise InputError(f"--add-event: T must be a time [s], got {args.add_event[0]!r}") from None
        chosen.append(("add_event", {"t": t, "name": args.add_event[1]}))
    if args.move_event:
        i, t = args.move_event
        if i != int(i):
            raise InputError(f"--move-event: I must be an event number, got {i:g}")
        chosen.append(("move_event", {"index": int(i), "t": t}))
    if args.delete_event is not None:
        chosen.append(("delete_event", {"index": args.delete_event}))
    if args.smooth:
        chosen.append(("smooth", {"t0": args.smooth[0], "t1": args.smooth[1], "window_s": args.smooth[2]}))
    if len(chosen) > 1:
        raise InputError("one edit per call (each edit is a version of its own): got "
                         + ", ".join(name for name, _ in chosen))
    return chosen[0] if chosen else None


def _edit(args) -> int:
    from ..demonstration import read_demo
    from ..edit import edit_file, waypoints
    from ..errors import InputError
    op = _op(args)
    if args.list or op is None:
        if op is None and not args.list:
            raise InputError("name an edit (see 'pbd-robot edit --help'), or --list")
        demo = read_demo(args.demo).demo
        print(f"{args.demo}: {len(demo)} samples, {demo.times[0]:.3f} .. {demo.times[-1]:.3f} s")
        for w in waypoints(demo):
            print(f"  waypoint {w.index}: {w.kind} at {w.t_s:.3f} s (samples {w.first}..{w.last})")
        for i, (t, name) in enumerate(demo.events):
            print(f"  event {i}: {name} at {t:.3f} s")
        for a, b, f in demo.speeds:
            print(f"  speed x{f:g} from {a:.3f} to {b:.3f} s")
        if op is None:
            return 0
    name, params = op
    if name == "move_waypoint":
        from ..handeye_files import load_handeye
        from ..resources import default_file
        params["T_base_cam"] = load_handeye(args.handeye or default_file("calib", "handeye.yaml")).T_base_cam
    res = edit_file(args.demo, name, args.out, **params)
    print(f"wrote {res.path}: {res.description} (demonstration {res.demo_hash[:12]}, parent {res.parent_hash[:12]} "
          f"= {args.demo}, unchanged)")
    return 0


def _history(args) -> int:
    from ..edit import history
    chain = history(args.demo)
    for i, v in enumerate(chain):
        what = v.edit or "the original"
        print(f"{'' if i == 0 else '  <- '}{v.path}  {v.demo_hash[:12]}  {v.samples} samples, {v.events} events  "
              f"({what})" + (f"  PROBLEM: {v.problem}" if v.problem else ""))
    bad = [v for v in chain if v.problem]
    return 1 if bad else 0
