"""Planning, the thin top: a :class:`PlanRequest` (demonstration, robot, calibration,
limits, mode) to a :class:`PlanResult` with a verified :class:`Trajectory`. It runs the
stages of :mod:`.filtering`, :mod:`.waypoints` and :mod:`.timing` in order, then verifies
the sampled TCP path against the reference (adding knots / slowing where it deviates or
is too fast) and every sample against the limits."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.spatial.transform import Rotation

from ..demonstration import Demonstration, demo_hash
from ..errors import InputError, PlanError, UnreachableError
from ..geometry import pose_error
from ..provenance import Provenance
from ..reachability import PathIK
from .filtering import FilterSettings, OutlierReport, reject_outliers, smooth_path, tcp_poses, trim_idle
from .model import DOF, MODES, SEGMENT_KINDS, JointLimits, Trajectory, check_limits
from .events import Placed, place_events
from .branches import choose_branch
from .timing import Timed, concatenate, join_at_rest, time_path, time_ptp
from .deviation import segment_deviations
from .waypoints import WaypointSettings, collapse_dwells, decimate, find_waypoints


@dataclass(frozen=True)
class PathSettings:
    """Knots of a path (continuous mode, linear segments) and where it stops."""

    decimate_m: float = 0.3e-3              # Douglas-Peucker tolerance, position [m]
    decimate_rad: float = math.radians(0.5)  # ... and orientation [rad]
    max_step_m: float = 0.05                # knots at most this far apart [m]
    max_step_rad: float = math.radians(10.0)
    deviation_m: float = 0.4e-3             # planned TCP path within this of the reference [m] ...
    deviation_rad: float = math.radians(0.5)  # ... and its orientation refined towards this [rad] (at the
                                             # closest reference pose, 1 rad counting as POSE_METRIC_M_PER_RAD)
    stop_at_dwells: bool = True             # continuous mode: rest where the operator held still ...
    hold_s: float = 0.2                     # ... for this long (keep_timing: as long as demonstrated)
    max_refinements: int = 10
    linear_step_m: float = 1e-3             # reference of a linear segment: a pose every mm ...
    linear_step_rad: float = math.radians(0.5)  # ... or half a degree


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """What to plan. ``robot`` is a kinematics model (``load_robot``); ``T_base_cam`` (4, 4)
    the hand-eye calibration; ``T_tool_tcp`` (4, 4) the robot TCP in the teaching tool's
    frame (identity: the TCP is the pointer tip). ``speed`` scales the joint limits (see
    :meth:`JointLimits.scaled`); ``tcp_speed_max_m_s`` caps the TCP speed before that scaling.
    ``keep_timing``: segments take at least as long as demonstrated (divided by speed).
    ``q_seed`` (6,) [rad]: the robot's configuration to start the IK from (default: home).
    The robot's own TCP is ``robot.T_flange_tcp`` (``load_robot(...).with_tcp(T)``);
    ``tcp_source`` says where it came from and ``calibrations`` (CalibrationRecord, ...)
    what the plan rests on: both go into the trajectory's provenance. ``cell``: the dry
    run's Cell; the arm's configuration is chosen to keep every link clear of it
    (:mod:`.branches`; None: reachability and singularities only).
    ``process``: the cell's :class:`~pbd_robot.process.ProcessMap`; the demonstration's
    events are placed on the trajectory by their place on the path (:mod:`.events`); an
    event it does not name is refused (the neutral marker ``mark`` is left out, with a note)."""

    demo: Demonstration
    robot: Any
    T_base_cam: np.ndarray
    T_tool_tcp: np.ndarray | None = None
    mode: str = "continuous"
    segment: str = "joint"
    speed: float = 0.5
    tcp_speed_max_m_s: float = 0.25
    keep_timing: bool = False
    q_seed: np.ndarray | None = None
    filter: FilterSettings = FilterSettings()
    waypoint: WaypointSettings = WaypointSettings()
    path: PathSettings = PathSettings()
    tcp_source: str = "robot description"
    calibrations: tuple = ()
    cell: Any = None
    process: Any = None


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned trajectory with the figures to judge it.

    peak_qd / qd_limit : (6,) largest |joint speed| and the limit used [rad/s]
    worst_deviation_m / _rad : TCP distance from the reference path (continuous: the
        smoothed demonstration; linear segments: the line) [m], and orientation error [rad]
    waypoint_errors : (W, 2) position [m] and rotation [rad] error at each waypoint
    stage_s : wall time per stage [s]
    event_offsets_m : (E,) per process event, the planned TCP at the event's time from its
        taught position [m]
    """

    trajectory: Trajectory
    reachability: Any
    duration_s: float
    peak_qd: np.ndarray
    qd_limit: np.ndarray
    peak_tcp_speed_m_s: float
    worst_deviation_m: float
    worst_deviation_rad: float
    waypoint_errors: np.ndarray
    outliers: OutlierReport
    trimmed_s: float
    stage_s: dict
    notes: tuple[str, ...] = ()
    event_offsets_m: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def summary(self) -> str:
        tr = self.trajectory
        lines = [f"{tr.mode} trajectory for {tr.robot}: {self.duration_s:.2f} s, {len(tr)} samples at "
                 f"{tr.period_s * 1e3:g} ms, {len(tr.knots)} knots, speed factor {tr.speed:g}",
                 f"demonstration: {self.outliers.summary()}; {self.trimmed_s:.2f} s of idle time trimmed"]
        lines.append("peak joint speed / limit [rad/s]: " + "  ".join(
            f"j{j} {self.peak_qd[j]:.2f}/{self.qd_limit[j]:.2f}" for j in range(DOF)))
        tcp_lim = tr.limits.tcp_speed_max
        lines.append(f"peak TCP speed {self.peak_tcp_speed_m_s * 1e3:.1f} mm/s"
                     + (f" (limit {tcp_lim * 1e3:.1f} mm/s)" if np.isfinite(tcp_lim) else ""))
        if np.isfinite(self.worst_deviation_m):
            lines.append(f"worst path deviation {self.worst_deviation_m * 1e3:.3f} mm, "
                         f"{math.degrees(self.worst_deviation_rad):.3f} deg")
        if len(self.waypoint_errors):
            lines.append(f"{len(self.waypoint_errors)} waypoints reached within "
                         f"{self.waypoint_errors[:, 0].max() * 1e3:.4f} mm, "
                         f"{math.degrees(self.waypoint_errors[:, 1].max()):.4f} deg")
        if tr.events:
            lines.append(f"{len(tr.events)} process event(s) placed on the path, at most "
                         f"{self.event_offsets_m.max() * 1e3:.3f} mm from where they were taught")
        lines.append("time per stage: " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in self.stage_s.items()))
        lines += list(self.notes)
        return "\n".join(lines)


def _fk_many(robot, Q: np.ndarray) -> np.ndarray:
    """(M, 4, 4) T_base_tcp for joints Q (M, 6)."""
    return robot.fk_tcp_many(Q)


@dataclass(frozen=True)
class _PathLeg:
    timed: Timed
    q_knots: np.ndarray
    knots: np.ndarray            # indices into the reference
    deviation_m: float
    deviation_rad: float
    reachability: Any


def _describe_unreachable(report, where: Callable[[int], str]) -> str:
    bad = [int(i) for i in report.failing]
    parts = [f"{where(i)}: {report.details[i]}" for i in bad[:8]]
    more = f"; ... and {len(bad) - 8} more" if len(bad) > 8 else ""
    return "; ".join(parts) + more


def _plan_path_leg(robot, ref_T: np.ndarray, ref_t: np.ndarray | None, knots: np.ndarray, q_start: np.ndarray,
                   limits: JointLimits, period_s: float, settings: PathSettings, min_speed_time: float | None,
                   where: Callable[[int], str], what: str, stops: np.ndarray = np.zeros(0, dtype=int),
                   holds_s: np.ndarray = np.zeros(0), scale0: np.ndarray | None = None,
                   knot_ik=None) -> _PathLeg:
    """Knots on a reference path ref_T (R, 4, 4): IK (or ``knot_ik``, the path IK of
    ref_T[knots] from q_start already made: .q_knots, .report), then per part between stops: time,
    check the TCP path against the reference and the TCP speed, add knots / slow down where
    needed, repeat (:func:`_refine_part`). ``stops`` (indices into the reference, each one
    of the knots): the robot rests there for ``holds_s``; a part starts and ends at rest, so
    each is refined on its own. ``scale0`` (K,): the path speed at each knot starts as this
    fraction (segment speeds); default 1."""
    ik = robot.ik_path(ref_T[knots], q_start) if knot_ik is None else PathIK(knot_ik.q_knots, knot_ik.report)
    if not ik.report.ok:
        raise PlanError(f"{what}: part of the path cannot be reached, refusing to plan: "
                        + _describe_unreachable(ik.report, lambda i: where(int(knots[i]))))
    knots = np.asarray(knots)
    scale = np.ones(len(knots)) if scale0 is None else np.asarray(scale0, dtype=np.float64)
    ref = (ref_T[:, :3, 3], Rotation.from_matrix(ref_T[:, :3, :3]))
    bounds = [0, *(int(k) for k in np.searchsorted(knots, stops)), len(knots) - 1]
    parts, all_knots, all_q, dev, rot_dev = [], [knots[:1]], [ik.q[:1]], 0.0, 0.0
    q_from = ik.q[0]
    for a, b in zip(bounds[:-1], bounds[1:]):
        q_part = ik.q[a:b + 1].copy()
        q_part[0] = q_from            # exactly where the previous part came to rest
        timed, k_part, q_k, d, r = _refine_part(robot, ref_T, ref, ref_t, knots[a:b + 1], q_part, scale[a:b + 1],
                                                limits, period_s, settings, min_speed_time, where, what)
        q_from = timed.q[-1]
        parts.append(timed)
        all_knots.append(k_part[1:]); all_q.append(q_k[1:])
        dev, rot_dev = max(dev, d), max(rot_dev, r)
    timed = join_at_rest(parts, holds_s, period_s)
    return _PathLeg(timed, np.concatenate(all_q), np.concatenate(all_knots), dev, rot_dev, ik.report)


def _refine_part(robot, ref_T, ref, ref_t, knots, q_knots, scale, limits: JointLimits, period_s: float,
                 settings: PathSettings, min_speed_time, where, what):
    """One part of a path leg, from rest to rest through knots (indices into the reference
    ref_T, with ref = (positions, Rotation)) at joints q_knots: timed, then checked and
    refined (knots added where the TCP leaves the reference, slowed where it is too fast)
    until it holds or settings.max_refinements is reached. Returns (timed, knots, q_knots,
    deviation [m], [rad])."""
    ref_P, ref_R = ref
    scale = scale.copy()
    for attempt in range(settings.max_refinements + 1):
        min_dur = None
        if ref_t is not None and min_speed_time is not None:
            min_dur = np.diff(ref_t[knots]) / min_speed_time
        timed = time_path(q_knots, limits, period_s, ref_P[knots], speed_scale=scale, min_durations=min_dur,
                          what=what)
        T_traj = _fk_many(robot, timed.q)
        P = T_traj[:, :3, 3]
        dev, rot_dev = segment_deviations(P, Rotation.from_matrix(T_traj[:, :3, :3]), timed.knot, knots,
                                          ref_P, ref_R)
        speed = np.linalg.norm(np.diff(P, axis=0), axis=1) / period_s
        too_fast = np.zeros(len(knots) - 1, dtype=bool)
        if np.isfinite(limits.tcp_speed_max):
            seg_of_sample = np.clip(np.searchsorted(timed.knot, np.arange(len(speed)), side="right") - 1, 0, len(knots) - 2)
            fast = speed > limits.tcp_speed_max * (1 + 1e-4)
            too_fast[np.unique(seg_of_sample[fast])] = True
        far_m = dev > settings.deviation_m
        far = far_m | (rot_dev > settings.deviation_rad)     # orientation: refined as far as it goes
        if not far.any() and not too_fast.any():
            break
        if attempt == settings.max_refinements:
            if not far_m.any() and not too_fast.any():
                break                 # only the orientation is off: the figures report how far
            i = int(np.argmax(dev))
            raise PlanError(f"{what}: cannot follow the path within {settings.deviation_m * 1e3:.2f} mm "
                            f"(near {where(int(knots[i]))}: {dev[i] * 1e3:.2f} mm) or the TCP speed limit "
                            f"after {attempt} refinements")
        for i in np.flatnonzero(too_fast):
            scale[i] *= 0.9
            scale[i + 1] *= 0.9
        new_knots, new_q, new_scale = [knots[0]], [q_knots[0]], [scale[0]]
        for i in range(len(knots) - 1):
            a, b = int(knots[i]), int(knots[i + 1])
            if far[i] and b - a >= 2:
                m = (a + b) // 2
                try:
                    qm = robot.ik(ref_T[m], q_knots[i])
                except UnreachableError as e:
                    raise PlanError(f"{what}: {where(m)} cannot be reached ({e})") from None
                if np.abs(qm - q_knots[i]).max() > 0.3:
                    raise PlanError(f"{what}: {where(m)}: the IK solution jumps to another branch "
                                    f"(joint step {np.abs(qm - q_knots[i]).max():.2f} rad)")
                new_knots.append(m); new_q.append(qm); new_scale.append(0.5 * (scale[i] + scale[i + 1]))
            new_knots.append(b); new_q.append(q_knots[i + 1]); new_scale.append(scale[i + 1])
        knots, q_knots, scale = np.asarray(new_knots), np.asarray(new_q), np.asarray(new_scale)
    return timed, knots, q_knots, float(dev.max(initial=0.0)), float(rot_dev.max(initial=0.0))


PTP_KNOT_STEP_RAD = 0.02   # knot spacing along a joint line timed as a path (largest joint) [rad]


def _tcp_too_fast(robot, timed: Timed, limits: JointLimits, period_s: float) -> np.ndarray:
    """(M-1,) True where the sampled TCP speed exceeds the limit."""
    P = _fk_many(robot, timed.q)[:, :3, 3]
    return np.linalg.norm(np.diff(P, axis=0), axis=1) / period_s > limits.tcp_speed_max * (1 + 1e-4)


def _ptp_slowed_uniformly(robot, q0, q1, limits: JointLimits, period_s: float, min_duration: float | None,
                          what: str) -> Timed:
    """ruckig's rest-to-rest move with every limit slowed by one time scale until the
    sampled TCP speed keeps its limit."""
    lim = limits
    for _ in range(8):
        timed = time_ptp(q0, q1, lim, period_s, min_duration=min_duration, what=what)
        P = _fk_many(robot, timed.q)[:, :3, 3]
        peak = float(np.max(np.linalg.norm(np.diff(P, axis=0), axis=1), initial=0.0)) / period_s
        if peak <= limits.tcp_speed_max * (1 + 1e-4):
            return timed
        f = 0.97 * limits.tcp_speed_max / peak * (lim.qd_max[0] / limits.qd_max[0])
        lim = JointLimits(limits.q_min, limits.q_max, limits.qd_max * f, limits.qdd_max * f**2,
                     limits.qddd_max * f**3, limits.tcp_speed_max)
    raise PlanError(f"{what}: cannot keep the TCP speed limit {limits.tcp_speed_max * 1e3:.0f} mm/s")


def _ptp_line_as_path(robot, q0, q1, limits: JointLimits, period_s: float, min_duration: float | None,
                      what: str) -> Timed | None:
    """The straight joint line q0 -> q1 timed as a path (knots every PTP_KNOT_STEP_RAD), slowed
    knot by knot where the sampled TCP speed exceeds its limit; None if that does not settle."""
    n = max(int(math.ceil(float(np.max(np.abs(q1 - q0))) / PTP_KNOT_STEP_RAD)), 4) + 1
    u = np.linspace(0.0, 1.0, n)
    q = q0[None, :] + u[:, None] * (q1 - q0)[None, :]
    P = _fk_many(robot, q)[:, :3, 3]
    min_durations = None if min_duration is None else np.diff(u) * min_duration
    scale = np.ones(n)
    for _ in range(12):
        timed = time_path(q, limits, period_s, P, speed_scale=scale, min_durations=min_durations, what=what)
        fast = _tcp_too_fast(robot, timed, limits, period_s)
        if not fast.any():
            return Timed(timed.q, timed.qd, timed.qdd, timed.knot[[0, -1]], timed.knot_t[[0, -1]])
        seg = np.clip(np.searchsorted(timed.knot, np.flatnonzero(fast), side="right") - 1, 0, n - 2)
        for i in np.unique(seg):
            scale[i] *= 0.9
            scale[i + 1] *= 0.9
    return None


def _plan_ptp(robot, q0, q1, limits: JointLimits, period_s: float, min_duration: float | None, what: str) -> Timed:
    """A rest-to-rest joint move q0 -> q1: ruckig's time-optimal move under the joint limits
    if its TCP keeps the speed limit; otherwise the faster of two slower moves that keep it:
    the straight joint-space line (as movej) timed as a path, slowed only where the TCP is
    fast (usually the faster), and ruckig's move slowed as a whole."""
    timed = time_ptp(q0, q1, limits, period_s, min_duration=min_duration, what=what)
    if not np.isfinite(limits.tcp_speed_max) or not _tcp_too_fast(robot, timed, limits, period_s).any():
        return timed
    line = _ptp_line_as_path(robot, q0, q1, limits, period_s, min_duration, what)
    try:
        whole = _ptp_slowed_uniformly(robot, q0, q1, limits, period_s, min_duration, what)
    except PlanError:
        if line is None:
            raise
        return line
    return whole if line is None or len(whole.q) < len(line.q) else line


def _line(T_a: np.ndarray, T_b: np.ndarray, step_m: float, step_rad: float) -> np.ndarray:
    """Poses (R, 4, 4) on the Cartesian line from T_a to T_b: position linear, rotation slerp."""
    d = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    rv = (Rotation.from_matrix(T_a[:3, :3]).inv() * Rotation.from_matrix(T_b[:3, :3])).as_rotvec()
    n = max(int(math.ceil(max(d / step_m, np.linalg.norm(rv) / step_rad))), 1)
    tau = np.linspace(0.0, 1.0, n + 1)
    out = np.repeat(np.eye(4)[None], n + 1, axis=0)
    out[:, :3, 3] = T_a[:3, 3] + tau[:, None] * (T_b[:3, 3] - T_a[:3, 3])
    out[:, :3, :3] = (Rotation.from_matrix(T_a[:3, :3]) * Rotation.from_rotvec(tau[:, None] * rv)).as_matrix()
    return out


def _validate_request(req: PlanRequest) -> None:
    if req.mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {req.mode!r}")
    if req.segment not in SEGMENT_KINDS:
        raise InputError(f"segment must be one of {', '.join(SEGMENT_KINDS)}, got {req.segment!r}")
    if not (0.0 < req.speed <= 1.0):
        raise InputError(f"speed factor must be in (0, 1], got {req.speed}")
    if not (req.tcp_speed_max_m_s > 0):
        raise InputError(f"TCP speed limit must be positive, got {req.tcp_speed_max_m_s} m/s")
    if len(req.demo) < 2:
        raise InputError(f"the demonstration has {len(req.demo)} samples; at least 2 are needed")


def plan(req: PlanRequest) -> PlanResult:
    """Plan a trajectory from a demonstration (see the module docstring for the stages).
    Raises PlanError when part of the path is unreachable, the path cannot be followed
    within the tolerance, or a limit would be violated."""
    _validate_request(req)
    stage: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str):
        nonlocal clock
        now = time.perf_counter()
        stage[name] = stage.get(name, 0.0) + now - clock
        clock = now

    robot, demo = req.robot, req.demo
    period = float(robot.period_s)
    limits = JointLimits.from_robot(robot.limits, req.tcp_speed_max_m_s).scaled(req.speed)
    T_all = tcp_poses(demo, req.T_base_cam, req.T_tool_tcp)
    outliers = reject_outliers(demo, T_all, req.filter)
    kept = np.flatnonzero(outliers.kept)
    if len(kept) < 2:
        raise PlanError(f"only {len(kept)} of {len(demo)} samples are usable ({outliers.summary()})")
    times, T_raw = demo.times[kept], T_all[kept]
    lap("filter")
    T_smooth = smooth_path(times, T_raw, req.filter.smooth_window_s, req.filter.smooth_order,
                           req.filter.smooth_rot_window_s)
    lap("smooth")

    if req.q_seed is not None:
        q_seed = np.asarray(req.q_seed, dtype=np.float64)
    else:  # the IK's own default (home) picks the configuration of the first pose
        try:
            q_seed = robot.ik(T_smooth[0])
        except UnreachableError as e:
            raise PlanError(f"the first pose of the demonstration cannot be reached ({e})") from None

    def sample_name(i: int, offset: int = 0) -> str:
        k = int(kept[offset + i])
        return f"demo sample {k} (t = {demo.times[k]:.2f} s)"

    notes: list[str] = []
    timing_speed = req.speed if req.keep_timing else None
    trimmed_s = 0.0
    waypoint_errors = np.zeros((0, 2))
    if req.mode == "continuous":
        sl = trim_idle(times, T_smooth, req.filter)
        trimmed_s = float((times[sl.start] - times[0]) + (times[-1] - times[sl.stop - 1]))
        if sl.stop - sl.start < 2:
            raise PlanError("the tool never moves in the demonstration: nothing to plan")
        ref_t, ref_T, ref_index = times[sl], T_smooth[sl], np.arange(sl.stop - sl.start)
        stops, holds = np.zeros(0, dtype=int), np.zeros(0)
        if req.path.stop_at_dwells:
            ref_t, ref_T, ref_index, stops, dwell_s = collapse_dwells(ref_t, ref_T, T_raw[sl], req.waypoint)
            holds = np.full(len(stops), req.path.hold_s)
            if req.keep_timing:
                holds = np.maximum(holds, dwell_s / req.speed)
            if len(stops):
                span = f"{holds.min():.2f}" if holds.max() - holds.min() < 5e-3 else f"{holds.min():.2f}-{holds.max():.2f}"
                notes.append(f"stops at {len(stops)} dwell(s) of the demonstration, holding {span} s at each")
            lap("dwells")
        ref_factor = segment_speed(demo.speeds, times[sl][ref_index])
        edges = np.flatnonzero(np.diff(ref_factor) != 0)          # knots where a segment speed starts or ends
        keep = np.unique(np.concatenate([stops, edges, edges + 1])).astype(int)
        knots = decimate(ref_T, req.path.decimate_m, req.path.decimate_rad, req.path.max_step_m, req.path.max_step_rad,
                         keep=keep)
        lap("decimate")
        choice = choose_branch(robot, ref_T[knots], q_seed, req.cell,
                               lambda i: sample_name(int(ref_index[knots[i]]), sl.start), "the continuous path")
        q_seed = choice.q_start
        notes.append(choice.note())
        lap("configuration")
        if demo.speeds:
            notes.append(f"{len(demo.speeds)} segment speed(s) of the demonstration: "
                         + ", ".join(f"{a:.2f}-{b:.2f} s x{f:g}" for a, b, f in demo.speeds))
        leg = _plan_path_leg(robot, ref_T, ref_t, knots, q_seed, limits, period, req.path, timing_speed,
                             lambda i: sample_name(int(ref_index[i]), sl.start), "continuous path",
                             stops=stops, holds_s=holds, scale0=ref_factor[knots], knot_ik=choice)
        stage["ik+timing+verify"] = time.perf_counter() - clock
        clock = time.perf_counter()
        timed, report = leg.timed, leg.reachability
        knot_demo_t = times[sl][ref_index[leg.knots]]
        segments = ("path",) * (len(timed.knot) - 1)
        dev_m, dev_rad = leg.deviation_m, leg.deviation_rad
    else:
        wps = find_waypoints(times, T_smooth, T_raw, demo.waypoint[kept], req.waypoint)
        lap("waypoints")
        if len(wps) < 2:
            raise PlanError(f"found {len(wps)} waypoint(s); at least 2 are needed (hold the tool still for "
                            f"{req.waypoint.dwell_s:g} s within {req.waypoint.dwell_m * 1e3:g} mm, or flag samples)")
        W = np.stack([w.T_base_tcp for w in wps])
        choice = choose_branch(robot, W, q_seed, req.cell, lambda i: f"waypoint {i} ({wps[i].kind} at t = "
                               f"{wps[i].t_s:.2f} s)", "the waypoints", max_joint_step=2 * math.pi)
        notes.append(choice.note())
        q_seed = choice.q_start
        ik = robot.ik_path(W, q_seed, max_joint_step=2 * math.pi)  # big joint moves between waypoints are fine
        report = ik.report
        if not report.ok:
            raise PlanError("waypoints cannot be reached, refusing to plan: " + _describe_unreachable(
                report, lambda i: f"waypoint {i} ({wps[i].kind} at t = {wps[i].t_s:.2f} s)"))
        lap("ik")
        parts, dev_m, dev_rad = [], 0.0, 0.0
        full_limits = limits
        seg_factor = segment_speed(demo.speeds, np.array([0.5 * (wps[i].t_s + wps[i + 1].t_s)
                                                          for i in range(len(wps) - 1)]))
        for i in range(len(wps) - 1):
            limits = full_limits.scaled(float(seg_factor[i])) if seg_factor[i] < 1.0 else full_limits
            what = f"segment {i} (waypoint {i} -> {i + 1})"
            demo_T = times[wps[i + 1].first] - times[wps[i].last]
            min_dur = demo_T / req.speed if req.keep_timing else None
            if req.segment == "joint":
                parts.append(_plan_ptp(robot, ik.q[i], ik.q[i + 1], limits, period, min_dur, what))
            else:
                line = _line(W[i], W[i + 1], req.path.linear_step_m, req.path.linear_step_rad)
                k = decimate(line, req.path.decimate_m, req.path.decimate_rad, req.path.max_step_m,
                             req.path.max_step_rad)
                line_t = None if min_dur is None else np.linspace(0.0, demo_T, len(line))
                leg = _plan_path_leg(robot, line, line_t, k, ik.q[i], limits, period, req.path, timing_speed,
                                     lambda j, i=i: f"segment {i}, line point {j}", what)
                parts.append(leg.timed)
                dev_m, dev_rad = max(dev_m, leg.deviation_m), max(dev_rad, leg.deviation_rad)
            # every leg ends exactly where the next starts
            ik.q[i + 1] = parts[-1].q[-1]
        limits = full_limits
        whole = concatenate(parts, period)
        # keep only the waypoints as knots (intermediate knots of linear legs are internal)
        ends = np.cumsum([0] + [len(p.q) - 1 for p in parts])
        timed = Timed(whole.q, whole.qd, whole.qdd, ends, ends * period)
        knot_demo_t = np.array([w.t_s for w in wps])
        segments = (req.segment,) * (len(wps) - 1)
        if req.segment == "joint":
            dev_m = dev_rad = float("nan")
        lap("timing")
    T_traj = _fk_many(robot, timed.q)
    placed = _place_events(req, times, T_smooth, knot_demo_t, timed.knot, T_traj, period, notes)
    traj = Trajectory(robot=str(robot.name), period_s=period, t=np.arange(len(timed.q)) * period,
                      q=timed.q, qd=timed.qd, qdd=timed.qdd, T_base_tcp=T_traj, limits=limits,
                      speed=float(req.speed), mode=req.mode, demo_hash=demo_hash(demo),
                      knots=np.asarray(timed.knot), segments=segments, events=placed.events,
                      provenance=Provenance(np.array(robot.T_flange_tcp, dtype=float), req.tcp_source,
                                            tuple(req.calibrations)))
    if req.mode == "waypoints":
        errs = [pose_error(T_traj[k], w.T_base_tcp) for k, w in zip(traj.knots, wps)]
        waypoint_errors = np.asarray(errs)
    violations = check_limits(traj)
    lap("fk+limits")
    if violations:
        raise PlanError(f"the planned trajectory violates {len(violations)} limit(s): "
                        + "; ".join(map(str, violations[:5])))
    speed = np.linalg.norm(np.diff(T_traj[:, :3, 3], axis=0), axis=1) / period
    return PlanResult(trajectory=traj, reachability=report, duration_s=traj.duration_s,
                      peak_qd=np.abs(traj.qd).max(axis=0), qd_limit=limits.qd_max.copy(),
                      peak_tcp_speed_m_s=float(speed.max(initial=0.0)), worst_deviation_m=float(dev_m),
                      worst_deviation_rad=float(dev_rad), waypoint_errors=waypoint_errors, outliers=outliers,
                      trimmed_s=trimmed_s, stage_s=stage, notes=tuple(notes), event_offsets_m=placed.offset_m)


def segment_speed(speeds, t: np.ndarray) -> np.ndarray:
    """(N,) the segment-speed factor at demonstration times t (N,) [s]: the smallest factor of
    the spans (t0, t1, factor) that contain it, 1 outside every span."""
    t = np.asarray(t, dtype=np.float64)
    f = np.ones(len(t))
    for t0, t1, factor in speeds:
        inside = (t >= t0) & (t <= t1)
        f[inside] = np.minimum(f[inside], factor)
    return f


NEUTRAL_EVENT = "mark"     # what teach records for a trigger in continuous mode: no output


def _place_events(req: PlanRequest, times, T_smooth, knot_demo_t, knot_samples, T_traj, period, notes) -> Placed:
    """The demonstration's events placed on the planned path (see :mod:`.events`)."""
    from ..process import EMPTY
    events = [(t, n) for t, n in req.demo.events if n != NEUTRAL_EVENT]
    marks = len(req.demo.events) - len(events)
    if marks:
        notes.append(f"{marks} '{NEUTRAL_EVENT}' event(s) of the demonstration switch no output (left out)")
    placed = place_events(events, req.process or EMPTY, times, T_smooth[:, :3, 3], knot_demo_t, knot_samples,
                          T_traj[:, :3, 3], period)
    early = [e for e in placed.events if e.command_t < -0.5 * period]
    if early:
        notes.append(f"{len(early)} event(s) need their output before the trajectory starts: commanded at "
                     f"its first sample, up to {-min(e.command_t for e in early) * 1e3:.0f} ms later than the lead")
    return placed
