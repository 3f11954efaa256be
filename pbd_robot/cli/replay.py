"""Commands that move (or rehearse moving) the arm: ``dry-run``, ``replay``, ``bench dryrun``.

``replay`` always dry-runs exactly the trajectory it is about to stream (after planning,
slowing down or resuming, each of which makes a new trajectory with its own hash) and
hands the passing report to ``stream``, which refuses a real arm without it. A real arm
also needs a confirmation on a terminal (or ``--yes``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..robot.servo import SERVOJ_GAIN, SERVOJ_LOOKAHEAD_S
from . import input_path
from .planning import tcp_options


def register(commands, groups) -> None:
    p = commands.add_parser("dry-run", help="rehearse a trajectory in PyBullet: limits, collisions, TCP speed, "
                                             "singularities, tracking")
    p.add_argument("trajectory", type=input_path, help="trajectory file (JSON, from 'plan')")
    _dry_run_options(p)
    p.set_defaults(run=_dry_run)

    p = commands.add_parser("replay", help="dry-run, then replay a trajectory (or plan a demonstration first) on "
                                           "the simulated or a real arm")
    p.add_argument("input", type=input_path, help="trajectory file (JSON) or demonstration (JSON Lines: planned "
                                                  "first, as 'plan' does)")
    p.add_argument("--robot", dest="address", default="sim", help="sim (default) or ur://HOST")
    p.add_argument("--speed", type=float, help="speed factor in (0, 1]: a demonstration is planned with it "
                                               "(default 0.5), a trajectory is slowed down by it (default 1)")
    p.add_argument("--yes", action="store_true", help="do not ask for confirmation before moving a real arm")
    p.add_argument("--resume", action="store_true", help="continue a replay that stopped, from where it stopped, "
                                                         "after a soft approach")
    p.add_argument("--handeye", help="hand-eye calibration (T_base_cam) for planning a demonstration "
                                     "(default: calib/handeye.yaml)")
    p.add_argument("--plan-robot", default="ur5e", help="robot to plan a demonstration for (default ur5e)")
    tcp_options(p)
    p.add_argument("--tcp-mismatch-ok", action="store_true",
                   help="UR: move even when the controller's active TCP differs from the trajectory's (says what "
                        "differs)")
    p.add_argument("--lookahead-s", type=float, default=SERVOJ_LOOKAHEAD_S,
                   help=f"UR servoJ lookahead time [s] (0.03..0.2, default {SERVOJ_LOOKAHEAD_S:g})")
    p.add_argument("--gain", type=float, default=SERVOJ_GAIN, help=f"UR servoJ gain (100..2000, default {SERVOJ_GAIN:g})")
    p.add_argument("--watchdog-ms", type=float, default=100.0,
                   help="UR: while the arm moves, the controller stops it when no target arrives for this long "
                        "[ms] (default 100)")
    p.add_argument("--package-transit-ms", type=float, default=0.1,
                   help="UR: how long a controller package takes at the least from the end of its control tick's "
                        "work until this computer reads it [ms] (default 0.1, a direct link); process outputs are "
                        "timed to the controller's ticks with it: one that is d too small switches every output d "
                        "early")
    p.add_argument("--stall-limit-ms", type=float,
                   help="stop the replay when this process brings no new target for longer than one period plus "
                        "this [ms] (default 10 periods: 20 ms at 500 Hz); on a real arm a stall of more than a few "
                        "periods is a fault, raise it only for a simulated controller on a loaded machine")
    p.add_argument("--sim-fault", action="append", default=[], metavar="FAULT",
                   help="sim only, for rehearsing faults: pstop@T, estop@T, disconnect@T, stall@T:SECONDS, "
                        "box@X,Y,Z,SX,SY,SZ (m)")
    _dry_run_options(p)
    p.set_defaults(run=_replay)

    p = groups["bench"].add_parser("dryrun", help="dry run of a 60 s, 500 Hz trajectory: x real time, figures")
    p.add_argument("--robot", default="ur5e")
    p.add_argument("--duration-s", type=float, default=60.0, help="trajectory length [s] (default 60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeat", type=int, default=2, help="runs per case, the fastest counts (default 2)")
    p.add_argument("--out", dest="output", help="JSON file (default bench_results/dryrun.json)")
    p.set_defaults(run=_bench)


def _dry_run_options(p) -> None:
    p.add_argument("--cell", type=input_path, help="cell file (default ./calib/cell.yaml or the shipped one)")
    p.add_argument("--tracking-tolerance-mm", type=float, default=1.0,
                   help="largest simulated TCP deviation from the plan [mm] (default 1)")
    p.add_argument("--tcp-speed-mm-s", type=float, help="TCP speed limit [mm/s] (default: the trajectory's)")


def _settings(args):
    from ..dryrun import DryRunSettings, load_cell_or_default
    from ..errors import InputError
    if not args.tracking_tolerance_mm > 0:
        raise InputError(f"--tracking-tolerance-mm must be positive, got {args.tracking_tolerance_mm}")
    if args.tcp_speed_mm_s is not None and not args.tcp_speed_mm_s > 0:
        raise InputError(f"--tcp-speed-mm-s must be positive, got {args.tcp_speed_mm_s}")
    return DryRunSettings(cell=load_cell_or_default(args.cell), tracking_tolerance_m=args.tracking_tolerance_mm * 1e-3,
                          tcp_speed_max_m_s=None if args.tcp_speed_mm_s is None else args.tcp_speed_mm_s * 1e-3)


def _dry_run(args) -> int:
    from ..dryrun import dry_run, report_path, save_report
    from ..export import load_trajectory
    traj = load_trajectory(args.trajectory)
    report = dry_run(traj, _settings(args))
    path = save_report(report, report_path(args.trajectory))
    print(report.summary())
    print(f"wrote {path}")
    return 0 if report.passed else 1


def _replay(args) -> int:
    from ..dryrun import dry_run, report_path, save_report
    from ..errors import DryRunFailed, InputError, RobotFault
    from ..export import load_trajectory, save_trajectory
    from ..replay import prepare_replay
    from ..robot import parse_address, save_execution
    from ..robot.ur import URSettings

    kind, _ = parse_address(args.address)
    if args.speed is not None and not (0 < args.speed <= 1):
        raise InputError(f"--speed must be in (0, 1], got {args.speed}")
    if args.sim_fault and kind != "sim":
        raise InputError("--sim-fault is only for --robot sim")
    faults = _parse_faults(args.sim_fault)
    if not args.watchdog_ms > 0:
        raise InputError(f"--watchdog-ms must be positive, got {args.watchdog_ms}")
    if args.stall_limit_ms is not None and not args.stall_limit_ms > 0:
        raise InputError(f"--stall-limit-ms must be positive, got {args.stall_limit_ms}")
    stall_s = None if args.stall_limit_ms is None else args.stall_limit_ms * 1e-3
    if not (0.0 <= args.package_transit_ms < 10.0):
        raise InputError(f"--package-transit-ms must be within 0..10 ms, got {args.package_transit_ms}")
    ur_settings = URSettings(lookahead_time_s=args.lookahead_s, gain=args.gain, watchdog_s=args.watchdog_ms * 1e-3,
                             package_transit_s=args.package_transit_ms * 1e-3)
    settings = _settings(args)

    src = Path(args.input)
    if src.suffix.lower() == ".jsonl":
        traj_path = src.with_name(src.stem + ".trajectory.json")
        traj = _plan_demo(src, args)
        save_trajectory(traj, traj_path)
        print(f"planned {traj_path} (trajectory {traj.trajectory_hash[:12]}, {traj.duration_s:.2f} s)")
        speed = 1.0
    else:
        if args.tcp is not None or args.tcp_file is not None:
            raise InputError(f"{src}: --tcp and --tcp-file are for planning a demonstration; a trajectory has its "
                             f"TCP (plan the demonstration again for another)")
        traj_path = src
        traj = load_trajectory(src)
        speed = 1.0 if args.speed is None else args.speed
    state_path = traj_path.with_name(traj_path.stem + ".replay.json")

    # what will be streamed (resumed, slowed down), rehearsed
    stopped = _read_state(state_path, traj) if args.resume else None
    prep = prepare_replay(traj, settings, address=args.address, where=str(traj_path), speed=speed,
                          resume_sample=stopped)
    for note in prep.notes:
        print(note)
    save_report(prep.report, report_path(traj_path))
    print(prep.report.summary())
    if not prep.report.passed:
        raise DryRunFailed(f"dry run failed ({prep.report.first}); the arm was not moved")
    if kind != "sim" and not args.yes and not sys.stdin.isatty():
        raise DryRunFailed(f"refusing to move {args.address} without confirmation: no terminal to ask on "
                           f"(pass --yes to confirm in advance)")

    options = {"faults": faults, "cell": settings.cell,
               "q0": _sim_start(traj, prep.streamed, args.resume, state_path)} if kind == "sim" \
        else {"ur_settings": ur_settings}
    result, stopped_at = _stream_with_progress(prep, args.address, stall_s, _safe_outputs(args),
                                               rehearse=lambda a: dry_run(a, settings, prep.model),
                                               confirm=_confirmation(args, kind, prep.streamed),
                                               tcp_mismatch_ok=args.tcp_mismatch_ok, on_message=print, **options)
    csv_path = traj_path.with_name(traj_path.stem + ".executed.csv")
    save_execution(result, prep.streamed, csv_path)
    _write_state(state_path, traj, result, stopped_at, args.address)
    print(result.summary())
    print(f"wrote {csv_path} (planned and executed joints and TCP per period)")
    if not result.completed:
        raise RobotFault(f"stopped at sample {stopped_at} of {traj_path.name} (t = {traj.t[stopped_at]:.3f} s): "
                         f"{result.cause}; after fixing the cause: pbd-robot replay {traj_path} --resume")
    return 0


def _plan_demo(path: Path, args):
    from ..demonstration import read_demo
    from ..planning import PlanOptions, plan_demonstration
    read = read_demo(path)
    if read.dropped:
        print(f"warning: {read.summary(path)}")
    options = PlanOptions(robot=args.plan_robot, speed=0.5 if args.speed is None else args.speed, tcp=args.tcp,
                          tcp_file=args.tcp_file)
    result = plan_demonstration(read.demo, options, args.handeye, args.cell, where=str(path), on_message=print)
    print(result.summary())
    return result.trajectory


def _confirmation(args, kind: str, traj):
    """The ``confirm`` of the stream: says what the approach will do (its dry run passed by
    then) and, for a real arm without --yes, asks on the terminal."""
    from ..errors import DryRunFailed

    def confirm(move) -> None:
        what = move.summary() if move is not None else "the arm is at the first sample (no approach)"
        print(f"{what}; rehearsed: passed" if move is not None else what)
        if kind == "sim" or args.yes:
            return
        answer = input(f"move the arm at {args.address}: {what}; then trajectory {traj.trajectory_hash[:12]} "
                       f"({traj.duration_s:.1f} s)? type 'yes': ")
        if answer.strip().lower() != "yes":
            raise DryRunFailed("not confirmed; the arm was not moved")
    return confirm


def _safe_outputs(args) -> dict:
    """The safe state of every process output, from the cell file's process section."""
    from ..process import load_process_map
    from ..resources import default_file
    pm = load_process_map(args.cell or default_file("calib", "cell.yaml"))
    return {o.name: v for o, v in pm.safe.items()}


def _stream_with_progress(prep, address, stall_s, safe_outputs=None, rehearse=None, confirm=None, **options):
    """run_replay with a progress bar on a terminal; (ExecutionReport, stopped sample of the plan)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn
    from ..replay import run_replay
    traj = prep.streamed
    console = Console(stderr=True)
    worst = [0.0]
    bar = Progress(TextColumn("[bold]replay[/bold]"), BarColumn(), TextColumn("{task.fields[info]}"),
                   console=console, transient=False, disable=not console.is_terminal)
    task = bar.add_task("replay", total=len(traj), info="")
    every = max(1, int(0.05 / traj.period_s))

    def confirmed(move):            # the progress display starts once the operator said yes
        if confirm is not None:
            confirm(move)
        bar.start()

    def on_period(k, t, dev):
        worst[0] = max(worst[0], dev)
        if k % every == 0 or k == len(traj) - 1:
            bar.update(task, completed=k + 1, info=f"t {t:6.2f}/{traj.duration_s:.2f} s  sample {k + 1}/{len(traj)}  "
                                                   f"worst tracking {worst[0] * 1e3:.3f} mm")
    try:
        out = run_replay(prep, address, stall_timeout_s=stall_s, on_period=on_period, safe_outputs=safe_outputs,
                         rehearse=rehearse, confirm=confirmed, **options)
    finally:
        bar.stop()
    return out.execution, out.stopped_at


def _sim_start(traj, streamed, resume: bool, state_path: Path):
    """Where the simulated arm starts: its last executed pose when resuming, else the first sample."""
    if resume and state_path.is_file():
        doc = json.loads(state_path.read_text())
        if doc.get("last_q_rad"):
            return np.asarray(doc["last_q_rad"], dtype=float)
    return streamed.q[0]


def _read_state(path: Path, traj) -> int:
    from ..errors import InputError
    from ..files import check_format, load_document
    if not path.is_file():
        raise InputError(f"{path}: no stopped replay of this trajectory to resume")
    doc = load_document(path, "replay state")
    check_format(doc, path, "pbd-robot.replay")
    if doc.get("trajectory_hash") != traj.trajectory_hash:
        raise InputError(f"{path}: the stopped replay was of another trajectory; cannot resume")
    if doc.get("completed"):
        raise InputError(f"{path}: the last replay completed; nothing to resume")
    k = doc.get("stopped_sample")
    if not isinstance(k, int) or not (0 <= k < len(traj)):
        raise InputError(f"{path}: stopped_sample must be a sample index, got {k!r}")
    return k


def _write_state(path: Path, traj, result, stopped_at, address: str) -> None:
    from ..files import atomic_write_text
    doc = {"format": "pbd-robot.replay", "version": 1, "trajectory_hash": traj.trajectory_hash, "address": address,
           "completed": result.completed, "stopped_sample": stopped_at,
           "stopped_t_s": None if stopped_at is None else float(traj.t[stopped_at]), "cause": result.cause,
           "max_deviation_m": result.max_deviation_m, "max_path_deviation_m": result.max_path_deviation_m,
           "final_error_rad": result.final_error_rad,
           "last_q_rad": result.q[-1].tolist() if len(result.q) else None}
    atomic_write_text(path, json.dumps(doc, indent=2) + "\n")


def _parse_faults(specs):
    from ..errors import InputError
    from ..geometry import make_T
    from ..robot.sim import SimFaults
    from ..sim.arm import Box
    kw, boxes = {}, []
    keys = {"pstop": "protective_stop_at_s", "estop": "emergency_stop_at_s", "disconnect": "disconnect_at_s"}
    for s in specs:
        name, _, val = s.partition("@")
        try:
            if name in keys:
                kw[keys[name]] = float(val)
            elif name == "stall":
                a, _, b = val.partition(":")
                kw["stall_at_s"], kw["stall_s"] = float(a), float(b)
            elif name == "box":
                x = [float(v) for v in val.split(",")]
                if len(x) != 6:
                    raise ValueError
                boxes.append(Box(f"injected box {len(boxes) + 1}", make_T(np.eye(3), x[:3]), np.array(x[3:])))
            else:
                raise ValueError
        except ValueError:
            raise InputError(f"--sim-fault {s!r}: expected pstop@T, estop@T, disconnect@T, stall@T:SECONDS or "
                             f"box@X,Y,Z,SX,SY,SZ") from None
    return SimFaults(boxes=tuple(boxes), **kw)


def _bench(args) -> int:
    from ..bench.dryrun import run
    run(args.robot, args.duration_s, args.seed, args.repeat, args.output)
    return 0
