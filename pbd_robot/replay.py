"""Replaying a planned trajectory: what ``pbd-robot replay`` and the operator's station
both call.

1. :func:`prepare_replay` makes the trajectory that will be streamed (resumed from a
   stopped sample and/or slowed down: each a new trajectory with its own hash) and
   dry-runs exactly that one;
2. :func:`run_replay` refuses unless that dry run passed, connects the robot, streams
   (:func:`pbd_robot.robot.stream`, which itself refuses a real arm without the passing
   report of the same hash) and maps where it stopped back to the planned trajectory.

Confirmation before moving a real arm is the caller's (a terminal prompt, a page's
dialog): it happens between the two.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import DryRunFailed


@dataclass(frozen=True, eq=False)
class PreparedReplay:
    """What a replay will stream, rehearsed.

    trajectory : the planned trajectory; streamed : what will be streamed (resumed and/or
    slowed down, or the same); source_t_s : (M,) time in ``trajectory`` of each streamed
    sample [s]; report : the dry run of ``streamed``; notes : lines for the operator
    (resumption, slow-down)
    """
    trajectory: object
    streamed: object
    source_t_s: np.ndarray
    report: object
    model: object
    notes: tuple[str, ...]


@dataclass(frozen=True, eq=False)
class ReplayOutcome:
    """execution : the ExecutionReport; stopped_at : the sample of the planned trajectory
    where it stopped (None if it completed)."""
    execution: object
    stopped_at: int | None


def replay_model(traj):
    """The robot description of ``traj`` with the TCP its poses were computed with
    (:func:`pbd_robot.dryrun.tcp_offset_of`: checked on every sample and against the TCP
    the trajectory records)."""
    from .dryrun import tcp_offset_of
    from .kinematics import load_robot
    plain = load_robot(traj.robot)
    return plain.with_tcp(tcp_offset_of(plain, traj))


def prepare_replay(traj, settings, *, address: str = "sim", where: str = "the trajectory", speed: float = 1.0,
                   resume_sample: int | None = None, model=None) -> PreparedReplay:
    """The streamed trajectory for ``traj`` at ``speed`` (0, 1], resumed from
    ``resume_sample`` if given, and its dry run with ``settings`` (DryRunSettings).

    address : where it will run ("sim" | "ur://HOST"): a trajectory planned on a synthetic
    calibration is refused for a UR arm (InputError), one without provenance gets a note;
    where : its file name, for messages; model : the RobotModel (default
    :func:`replay_model`)."""
    from .dryrun import dry_run
    from .provenance import refuse_synthetic_for_robot
    from .robot import parse_address, resume_from, slow_down
    kind, _ = parse_address(address)
    refuse_synthetic_for_robot(traj, address, where)
    model = model if model is not None else replay_model(traj)
    streamed, source_t, notes = traj, np.asarray(traj.t), []
    if kind != "sim" and traj.provenance is None:
        notes.append(f"warning: {where} records no TCP or calibrations (planned by an older version?): the TCP is "
                     f"taken from its poses, and where its calibrations come from is unknown")
    if resume_sample is not None:
        res = resume_from(model, traj, resume_sample)
        streamed, source_t = res.trajectory, res.source_t_s
        notes.append(f"resuming from sample {resume_sample} (t = {traj.t[resume_sample]:.3f} s) with a "
                     f"{res.ramp_s:.2f} s ramp-up")
    if speed < 1.0:
        slow = slow_down(model, streamed, speed)
        sigma = np.minimum(np.asarray(slow.t) * speed, streamed.duration_s)
        source_t = np.interp(sigma, np.asarray(streamed.t), source_t)
        streamed = slow
        notes.append(f"slowed down x{speed:g}: {streamed.duration_s:.2f} s")
    report = dry_run(streamed, settings, model)
    return PreparedReplay(traj, streamed, source_t, report, model, tuple(notes))


def run_replay(prep: PreparedReplay, address: str, *, cell=None, q0=None, faults=None, ur_settings=None,
               stall_timeout_s: float | None = None,
               on_period: Callable[[int, float, float], None] | None = None,
               should_stop: Callable[[], str] | None = None,
               speed_scale: Callable[[], float] | None = None,
               safe_outputs: dict | None = None,
               rehearse: Callable | None = None,
               confirm: Callable | None = None,
               wrap: Callable | None = None,
               tcp_mismatch_ok: bool = False,
               on_message: Callable[[str], None] | None = None) -> ReplayOutcome:
    """Stream ``prep.streamed`` to the robot at ``address`` ("sim" | "ur://HOST").

    sim: ``cell`` (the dry run's Cell), ``q0`` (6,) start joints [rad] (default: the first
    sample), ``faults`` (SimFaults); ur: ``ur_settings`` (URSettings). ``wrap(robot)`` may
    wrap the connected robot (e.g. to pace a simulated one on the wall clock). The hooks
    go to :func:`~pbd_robot.robot.stream`, and so do ``safe_outputs`` (output name -> the
    value it takes on a stop or fault), ``rehearse`` (the approach's dry run) and ``confirm``.
    On a UR arm the controller's active TCP must be the trajectory's
    (:func:`pbd_robot.tcp.check_active_tcp`; ``tcp_mismatch_ok`` moves anyway, the warning
    goes to ``on_message``). Raises DryRunFailed if the dry run did not pass, InputError for
    a trajectory of a synthetic calibration on a UR arm."""
    from .dryrun import tcp_offset_of
    from .provenance import refuse_synthetic_for_robot
    from .robot import connect_robot, parse_address, stream
    from .tcp import check_active_tcp
    if not prep.report.passed:
        raise DryRunFailed(f"dry run failed ({prep.report.first}); the arm was not moved")
    kind, _ = parse_address(address)
    refuse_synthetic_for_robot(prep.trajectory, address, "the trajectory")
    streamed = prep.streamed
    if kind == "sim":
        from .robot.sim import SimFaults
        options = {"faults": faults if faults is not None else SimFaults(), "cell": cell,
                   "q0": streamed.q[0] if q0 is None else q0}
    else:
        from .robot.ur import URSettings
        options = {"settings": ur_settings if ur_settings is not None else URSettings()}
    robot_model = prep.model.with_tcp(tcp_offset_of(prep.model, streamed))
    with connect_robot(address, robot_model, streamed.period_s, **options) as robot:
        if kind != "sim":
            warning = check_active_tcp(robot.active_tcp(), robot_model.T_flange_tcp, address, tcp_mismatch_ok)
            if warning and on_message is not None:
                on_message(warning)
        arm = wrap(robot) if wrap is not None else robot
        result = stream(arm, streamed, approval=prep.report, on_period=on_period, stall_timeout_s=stall_timeout_s,
                        should_stop=should_stop, speed_scale=speed_scale, safe_outputs=safe_outputs,
                        rehearse=rehearse, confirm=confirm)
    stopped_at = None
    if not result.completed:
        t = np.asarray(prep.trajectory.t)
        stopped_at = int(np.clip(np.searchsorted(t, prep.source_t_s[result.stopped_sample] - 1e-9), 0, len(t) - 1))
    return ReplayOutcome(result, stopped_at)
