"""Recording what the camera-to-robot calibration needs, with the robot and the cameras.

Two files, read by :mod:`pbd_robot.handeye`:

* ``samples.jsonl`` (robot-held tool, ``calibrate handeye --samples``): one line per
  robot pose, the flange pose ``T_base_flange`` (forward kinematics of the measured
  joints) beside the tracked tool pose ``T_cam_tool``, taken with the arm at rest.

  - :func:`plan_tour` generates the poses around a centre in front of the cameras
    (:func:`pbd_robot.handeye.generate_calibration_poses`), keeps those the arm reaches
    away from singularities with the tool facing the cameras, and rehearses the whole
    tour (each ``moveJ`` as the controller runs it: a straight joint line with a
    trapezoidal speed profile) in the dry run against the cell, like a replay, with the
    tool it carries checked against the table and the boxes as well.
    :func:`record_tour` then drives the arm through it, pose by pose, at low speed,
    stops on any fault and keeps what it recorded.
  - :func:`record_jogged` takes a sample whenever the operator says so (Enter), the arm
    jogged on the pendant between samples.

* ``points.jsonl`` (touch points, ``calibrate touch --points``): :func:`record_touch`,
  per point the tool tip held on it (``p_cam``, tracked) and the robot's TCP on it
  (``p_base``, from the controller).

Each file starts with a header line (``format`` ``pbd-robot.handeye-samples`` or
``pbd-robot.touch-points``, version 1) that names the robot, the source and the stereo
calibration and tool files (with their SHA-256) the tool poses rest on. Lines are
appended and flushed one by one: a fault or Ctrl-C keeps every sample taken so far.

A tracked pose is the mean of ``frames`` tracked pairs; it is refused when fewer are
tracked or when they spread more than ``max_spread_m`` / ``max_spread_rad`` (the tool
moved or shook).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError, UnreachableError
from .files import open_new
from .geometry import inv_T, make_T
from .handeye import POINTS_FORMAT, SAMPLES_FORMAT, generate_calibration_poses, pose_diversity

VERSION = 1


@dataclass(frozen=True)
class RecordSettings:
    """How samples are taken.

    frames : tracked frame pairs averaged per sample
    discard : pairs read and dropped before measuring (a live camera's buffered frames
        were taken while the arm still moved)
    max_spread_m, max_spread_rad : the frames of one sample must agree within this
        (tool tip [m], tool axes [rad]); more means the tool moved
    settle_s : the arm rests this long after a move before a sample is taken [s]
    still_rad : a jogged arm counts as at rest when no joint moves more than this
        during ``settle_s`` [rad]
    still_timeout_s : a jogged arm not at rest within this long is not sampled [s]
    """
    frames: int = 3
    discard: int = 0
    max_spread_m: float = 0.5e-3
    max_spread_rad: float = math.radians(0.3)
    settle_s: float = 0.3
    still_rad: float = 2e-4
    still_timeout_s: float = 5.0

    def __post_init__(self):
        if int(self.frames) != self.frames or self.frames < 1 or int(self.discard) != self.discard or self.discard < 0:
            raise InputError(f"frames must be >= 1 and discard >= 0 (integers), got {self.frames}, {self.discard}")
        if not (self.max_spread_m > 0 and self.max_spread_rad > 0 and self.settle_s >= 0 and self.still_rad > 0):
            raise InputError("max_spread_m, max_spread_rad and still_rad must be positive, settle_s >= 0")


@dataclass(frozen=True)
class TourSettings:
    """The generated poses and how the arm moves between them.

    poses : number of poses (>= 12)
    tilt_rad : largest tilt of the tool axis from its start orientation [rad]
    spin_rad : largest turn about the tool axis, either way [rad]
    spread_m : the tool tip is placed within this distance of the centre [m]
    T_flange_tool : (4, 4) the tool's nominal place on the flange [m] (before calibration
        it is only known roughly: the default is 150 mm along the flange axis)
    speed_rad_s, acceleration_rad_s2 : moveJ of the leading joint (slow; the
        acceleration also bounds the profile's jerk, ``acceleration / period``)
    facing_rad : the tool's marker side must face the cameras within this angle [rad]
    seed : candidate poses beyond the fixed spiral
    """
    poses: int = 15
    tilt_rad: float = math.radians(25.0)
    spin_rad: float = math.radians(40.0)
    spread_m: float = 0.10
    T_flange_tool: np.ndarray | None = None
    speed_rad_s: float = 0.25
    acceleration_rad_s2: float = 0.5
    facing_rad: float = math.radians(50.0)
    seed: int = 0

    def __post_init__(self):
        if int(self.poses) != self.poses or self.poses < 12:
            raise InputError(f"the tour needs at least 12 poses, got {self.poses}")
        for name in ("tilt_rad", "spin_rad", "spread_m", "speed_rad_s", "acceleration_rad_s2", "facing_rad"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise InputError(f"{name} must be positive and finite, got {v}")
        if self.speed_rad_s > 1.0:
            raise InputError(f"a calibration tour runs slowly: speed at most 1 rad/s, got {self.speed_rad_s}")

    @property
    def X(self) -> np.ndarray:
        return make_T(np.eye(3), [0.0, 0.0, 0.15]) if self.T_flange_tool is None else np.asarray(self.T_flange_tool)


# ------------------------------------------------------------------------- files


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def provenance(path: str | os.PathLike | None) -> dict | None:
    """``{"file": name, "sha256": ...}`` of a file the samples rest on (None: not given)."""
    if path is None:
        return None
    return {"file": str(path), "sha256": file_sha256(path)}


class JsonlRecorder:
    """Append-only JSON Lines writer: a header line, then one record per line, each
    flushed and fsync'ed when written (a crash loses at most the line being written).
    Refuses to overwrite an existing file unless ``overwrite``."""

    def __init__(self, path: str | os.PathLike, header: Mapping[str, Any], overwrite: bool = False):
        self.path = Path(path)
        self.header = dict(header)
        self.overwrite = overwrite
        self.records = 0
        self._f = None

    def __enter__(self) -> "JsonlRecorder":
        self._f = open_new(self.path, self.overwrite, "choose another --out or pass --overwrite")
        self._write({**self.header, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        return self

    def __exit__(self, *exc) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def add(self, record: Mapping[str, Any]) -> None:
        self._write(dict(record))
        self.records += 1

    def _write(self, obj: dict) -> None:
        self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())


def _mat(T: np.ndarray) -> list:
    return [[float(x) for x in row] for row in np.asarray(T)]


# ------------------------------------------------------------------------- measuring the tool


@dataclass(frozen=True, eq=False)
class ToolMeasurement:
    """The tool's pose from several tracked frame pairs.

    T_cam_tool : (4, 4) mean pose [m] (None when refused; ``reason`` says why)
    frames : pairs tracked; markers : fewest markers in one of them
    residual_m, reproj_px : the largest fit figures of the frames [m], [px]
    spread_m, spread_rad : largest distance of one frame's tip / axes from the mean [m], [rad]
    """
    T_cam_tool: np.ndarray | None
    frames: int
    markers: int = 0
    residual_m: float = float("nan")
    reproj_px: float = float("nan")
    spread_m: float = float("nan")
    spread_rad: float = float("nan")
    reason: str = ""

    @property
    def valid(self) -> bool:
        return self.T_cam_tool is not None

    def record(self) -> dict:
        return {"frames": self.frames, "markers": self.markers, "residual_m": self.residual_m,
                "reproj_px": self.reproj_px, "spread_m": self.spread_m, "spread_rad": self.spread_rad}


class ToolCamera:
    """Tool poses from an open :class:`~pbd_robot.vision.sources.StereoSource` and a
    :class:`~pbd_robot.tracker.Tracker`, averaged over ``settings.frames`` pairs."""

    def __init__(self, source, tracker, settings: RecordSettings = RecordSettings()):
        self.source, self.tracker, self.settings = source, tracker, settings

    def measure(self) -> ToolMeasurement:
        s = self.settings
        for _ in range(s.discard):
            if self.source.read() is None:
                return ToolMeasurement(None, 0, reason=f"{self.source.name} has no more frames")
        poses, previous = [], None
        reasons = []
        for _ in range(s.frames):
            pair = self.source.read()
            if pair is None:
                return ToolMeasurement(None, len(poses), reason=f"{self.source.name} has no more frames")
            pose = self.tracker.track(pair.left, pair.right, previous)
            if pose.valid:
                poses.append(pose)
                previous = pose
            else:
                reasons.append(pose.reason)
        if len(poses) < s.frames:
            return ToolMeasurement(None, len(poses), reason=f"the tool was tracked in {len(poses)} of {s.frames} frame "
                                   f"pairs ({reasons[0] if reasons else ''}): is it in both cameras' view?")
        T = np.stack([p.T_cam_tool for p in poses])
        p_mean = T[:, :3, 3].mean(axis=0)
        R_mean = Rotation.from_matrix(T[:, :3, :3]).mean()
        spread_m = float(np.linalg.norm(T[:, :3, 3] - p_mean, axis=1).max())
        spread_rad = float((R_mean.inv() * Rotation.from_matrix(T[:, :3, :3])).magnitude().max())
        m = ToolMeasurement(make_T(R_mean.as_matrix(), p_mean), len(poses), min(len(p.markers) for p in poses),
                            max(p.residual_m for p in poses), max(p.reproj_px for p in poses), spread_m, spread_rad)
        if spread_m > s.max_spread_m or spread_rad > s.max_spread_rad:
            return ToolMeasurement(None, len(poses), reason=f"the {len(poses)} frames disagree by "
                                   f"{spread_m * 1e3:.2f} mm / {math.degrees(spread_rad):.2f} deg (limit "
                                   f"{s.max_spread_m * 1e3:.2f} mm / {math.degrees(s.max_spread_rad):.2f} deg): "
                                   "the tool moved")
        return m


# ------------------------------------------------------------------------- the generated tour


@dataclass(frozen=True, eq=False)
class CalibrationTour:
    """Where the arm will go, rehearsed.

    q_start : (6,) joints where the arm is now [rad] (the tour ends there again)
    q : (N, 6) joints of the poses, in visiting order [rad]
    T_base_flange : (N, 4, 4) their flange poses [m]
    center_m : (3,) the centre the tool tip is placed around, base frame [m]
    tip_offsets_m : (N, 3) the nominal tip positions minus the centre [m]
    rotation_range_rad, axis_spread_rad : :func:`~pbd_robot.handeye.pose_diversity` of the poses
    largest_move_rad, largest_move_joint : the largest single joint motion of one move
        [rad] and its joint (1-6)
    duration_s : the moves' total duration at the tour's speed [s]
    rehearsal : the passing DryRunReport of the whole tour
    """
    q_start: np.ndarray
    q: np.ndarray
    T_base_flange: np.ndarray
    center_m: np.ndarray
    tip_offsets_m: np.ndarray
    rotation_range_rad: float
    axis_spread_rad: float
    largest_move_rad: float
    largest_move_joint: int
    duration_s: float
    rehearsal: Any
    settings: TourSettings

    def summary(self) -> str:
        lo, hi = self.tip_offsets_m.min(axis=0) * 1e3, self.tip_offsets_m.max(axis=0) * 1e3
        c = self.center_m * 1e3
        return "\n".join([
            f"{len(self.q)} poses around [{c[0]:.0f}, {c[1]:.0f}, {c[2]:.0f}] mm (base frame): tool tip within "
            f"x {lo[0]:+.0f}..{hi[0]:+.0f}, y {lo[1]:+.0f}..{hi[1]:+.0f}, z {lo[2]:+.0f}..{hi[2]:+.0f} mm of it",
            f"orientation range {math.degrees(self.rotation_range_rad):.0f} deg, rotation axes spread "
            f"{math.degrees(self.axis_spread_rad):.0f} deg",
            f"largest joint motion of one move: {math.degrees(self.largest_move_rad):.1f} deg (joint "
            f"{self.largest_move_joint}); moveJ at {self.settings.speed_rad_s:.2f} rad/s, "
            f"{self.settings.acceleration_rad_s2:.2f} rad/s^2: {self.duration_s:.0f} s of motion, "
            "back to the start pose at the end",
            "rehearsed: " + self.rehearsal.summary().splitlines()[0]])


def joint_moves_trajectory(model, waypoints: np.ndarray, speed_rad_s: float, acceleration_rad_s2: float,
                           period_s: float | None = None):
    """The :class:`~pbd_robot.trajectory.Trajectory` a chain of ``moveJ`` makes: from each
    row of ``waypoints`` (K, 6) [rad] to the next, a straight joint line with a
    synchronised trapezoidal profile (leading joint ``speed_rad_s``, ``acceleration_rad_s2``),
    sampled at ``period_s`` (default the robot's). Its hash is what the dry run approves.
    Also returns the index of the sample at which each waypoint is reached."""
    from .sim.ur_motion import movej_path
    from .trajectory import Limits, Trajectory
    dt = model.period_s if period_s is None else float(period_s)
    W = np.asarray(waypoints, dtype=float)
    parts, at = [W[:1]], [0]
    for a, b in zip(W[:-1], W[1:]):
        Q = movej_path(a, b, speed_rad_s, acceleration_rad_s2, dt)
        parts.append(Q)
        at.append(at[-1] + len(Q))
    q = np.concatenate(parts)
    qd = np.gradient(q, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    qd[at], qdd[at] = 0.0, 0.0                       # every move starts and ends at rest
    L = model.limits
    limits = Limits(L.q_min, L.q_max, np.minimum(L.qd_max, speed_rad_s * 1.001),
                    np.minimum(L.qdd_max, acceleration_rad_s2 * 1.001), L.qddd_max)
    T = np.stack([model.fk_tcp(x) for x in q])
    traj = Trajectory(robot=model.name, period_s=dt, t=np.arange(len(q)) * dt, q=q, qd=qd, qdd=qdd, T_base_tcp=T,
                      limits=limits, speed=1.0, mode="waypoints", demo_hash="calibration tour",
                      knots=np.asarray(at, dtype=int), segments=("joint",) * (len(at) - 1))
    return traj, at


def _where(at: list[int], sample: int) -> str:
    """Which move of the tour a sample of its trajectory belongs to (``at``: the sample at
    which each waypoint is reached: the start, poses 0..N-1, the start again)."""
    m = int(np.searchsorted(np.asarray(at), sample, side="left"))
    if m == 0:
        return "at the start pose"
    if m == len(at) - 1:
        return "on the move back to the start pose"
    return f"on the move to pose {m - 1}"


def _default_tool():
    from .tool import load_tool
    return load_tool()


def tool_collision(T_base_flange: np.ndarray, T_flange_tool: np.ndarray, tool, cell) -> tuple[int, str] | None:
    """The first sample at which the teaching tool on the flange would touch the cell, and
    what it touches; None when it never does.

    T_base_flange : (M, 4, 4) the flange along the moves [m]; T_flange_tool : (4, 4) [m]
    tool : the Tool; its envelope is the tip, the marker spheres (each 5 mm larger, for
        its post) and the line from the tip to the flange (10 mm radius)
    cell : the Cell (table plane and boxes, with its clearance)
    The arm's own links are checked by the dry run; this adds the tool it carries."""
    T = np.asarray(T_base_flange) @ np.asarray(T_flange_tool)
    # points in the tool frame with their radii [m]
    flange_in_tool = inv_T(np.asarray(T_flange_tool))[:3, 3]
    pts = [np.zeros(3), *tool.P_tool] + [flange_in_tool * f for f in (0.2, 0.4, 0.6, 0.8)]
    radii = np.array([0.0, *(tool.radii_m + 0.005)] + [0.01] * 4)
    names = ("tip",) + tuple(f"marker {i}" for i in tool.ids) + ("pointer",) * 4
    P = np.einsum("mij,nj->mni", T[:, :3, :3], np.array(pts)) + T[:, None, :3, 3]     # (M, n, 3) base frame
    c = cell.clearance_m
    first = None
    if cell.table_z_m is not None:
        bad = np.argwhere(P[:, :, 2] - radii[None, :] < cell.table_z_m + c)
        if len(bad):
            k, i = bad[0]
            first = (int(k), f"{names[i]} comes within {(P[k, i, 2] - radii[i] - cell.table_z_m) * 1e3:.1f} mm "
                             f"of the table (clearance {c * 1e3:.1f} mm)")
    for box in cell.boxes:
        local = np.einsum("ji,mnj->mni", box.T_base_box[:3, :3], P - box.T_base_box[:3, 3])
        outside = np.maximum(np.abs(local) - np.asarray(box.size_m) / 2.0, 0.0)
        d = np.linalg.norm(outside, axis=-1) - radii[None, :]
        bad = np.argwhere(d < c)
        if len(bad) and (first is None or bad[0][0] < first[0]):
            k, i = bad[0]
            first = (int(k), f"{names[i]} comes within {d[k, i] * 1e3:.1f} mm of box {box.name!r} "
                             f"(clearance {c * 1e3:.1f} mm)")
    return first


def plan_tour(model, q_start: np.ndarray, settings: TourSettings = TourSettings(), *,
              T_cam_tool_start: np.ndarray | None = None, center_m: np.ndarray | None = None,
              cell=None, tool=None) -> CalibrationTour:
    """Generate, check and rehearse a calibration tour from the arm's joints ``q_start``.

    model : the RobotModel of the arm; its TCP is ignored (the flange is what counts)
    T_cam_tool_start : (4, 4) the tool as tracked at the start pose [m]: with it the
        cameras' rough position is known, and poses whose markers would face away from
        them are skipped (without it, the tour relies on the operator's start pose)
    center_m : (3,) base-frame centre [m]; default the tool tip at the start pose (the
        nominal ``settings.T_flange_tool``)
    cell : the Cell to rehearse in (default: a table at z = 0)
    tool : the teaching tool on the flange (default ``calib/tool.yaml``): it is checked
        against the cell along every move too (:func:`tool_collision`)

    Raises CalibrationError when too few poses qualify, DryRunFailed when the rehearsal
    finds a collision or a limit (naming the pose and the move).
    """
    from .dryrun import DryRunSettings, dry_run
    from .errors import DryRunFailed
    from .reachability import SingularityThresholds
    from .sim.arm import Cell
    flange = model.with_tcp(np.eye(4))
    q_start = np.asarray(q_start, dtype=float)
    X = settings.X
    T_base_tool0 = flange.fk(q_start) @ X
    center = T_base_tool0[:3, 3].copy() if center_m is None else np.asarray(center_m, dtype=float)
    p_cam_base = None
    if T_cam_tool_start is not None:   # the left camera, roughly: T_base_cam = T_base_tool @ inv(T_cam_tool)
        p_cam_base = (T_base_tool0 @ inv_T(np.asarray(T_cam_tool_start)))[:3, 3]
    sing = SingularityThresholds()
    margin = 2.0

    chain = [q_start]      # joints of the poses accepted so far: each IK starts from the previous pose

    def usable(T_base_flange: np.ndarray) -> bool:
        try:
            q = flange.ik(T_base_flange, chain[-1])
        except (UnreachableError, InputError):
            return False
        w, e, s = flange.singularity_measures(q)
        if not (w > margin * sing.wrist and e > margin * sing.elbow and (math.isnan(s) or s > margin * sing.shoulder_m)):
            return False
        if p_cam_base is not None:
            T_tool = T_base_flange @ X
            up = -T_tool[:3, 2]
            to_cam = p_cam_base - T_tool[:3, 3]
            if float(up @ to_cam) < math.cos(settings.facing_rad) * float(np.linalg.norm(to_cam)):
                return False
        chain.append(q)     # generate_calibration_poses keeps every pose this accepts, in order
        return True

    poses = generate_calibration_poses(center, settings.poses, T_flange_tool=X, R_base_tool_nominal=T_base_tool0[:3, :3],
                                       tilt_rad=settings.tilt_rad, spin_rad=settings.spin_rad,
                                       position_spread_m=settings.spread_m, reachable=usable, seed=settings.seed)
    Q = np.array(chain[1:])
    assert len(Q) == len(poses)
    waypoints = np.vstack([q_start, Q, q_start])
    moves = np.abs(np.diff(waypoints, axis=0))
    k, j = np.unravel_index(np.argmax(moves), moves.shape)
    traj, at = joint_moves_trajectory(flange, waypoints, settings.speed_rad_s, settings.acceleration_rad_s2)
    report = dry_run(traj, DryRunSettings(cell=cell if cell is not None else Cell(), tracking=False), flange)
    if not report.passed:
        f = report.first
        raise DryRunFailed(f"the calibration tour fails its dry run {_where(at, f.sample)}: {f}; nothing moved "
                           "(move the start pose, or reduce the tilt / spread)")
    hit = tool_collision(traj.T_base_tcp, X, tool if tool is not None else _default_tool(),
                         cell if cell is not None else Cell())
    if hit is not None:
        k, what = hit
        raise DryRunFailed(f"the calibration tour fails its dry run {_where(at, k)}: the teaching tool on the flange "
                           f"{what} at sample {k} (t = {traj.t[k]:.2f} s); nothing moved (move the start pose, or "
                           "reduce the tilt / spread)")
    rng, spread = pose_diversity(np.array(poses))
    tips = np.array([(T @ X)[:3, 3] for T in poses]) - center
    return CalibrationTour(q_start, Q, np.array(poses), center, tips, rng, spread, float(moves[k, j]), int(j) + 1,
                           traj.duration_s, report, settings)


# ------------------------------------------------------------------------- recording


@dataclass(frozen=True)
class RecordResult:
    """What a recording did: ``samples`` lines written to ``path``; ``skipped`` (label,
    reason) for poses without a sample; ``stopped`` the fault that ended it ('' if none)."""
    path: Path
    samples: int
    skipped: tuple[tuple[str, str], ...]
    stopped: str = ""

    def summary(self) -> str:
        text = f"{self.samples} samples written to {self.path}"
        if self.skipped:
            text += f"; {len(self.skipped)} skipped (" + "; ".join(f"{a}: {b}" for a, b in self.skipped[:5]) + \
                    ("; ..." if len(self.skipped) > 5 else "") + ")"
        if self.stopped:
            text += f"; STOPPED: {self.stopped}"
        return text


def _fault(robot) -> str:
    from .robot import RobotState
    state = robot.state()
    return "" if state is RobotState.OK else (robot.fault() or state.value)


def _flange_sample(flange_model, q: np.ndarray, m: ToolMeasurement, label: dict) -> dict:
    return {**label, "T_base_flange": _mat(flange_model.fk(q)), "T_cam_tool": _mat(m.T_cam_tool),
            "q_rad": [float(x) for x in q], **m.record()}


def record_tour(robot, tour: CalibrationTour, camera: ToolCamera, out, header: Mapping[str, Any], *,
                overwrite: bool = False, on_message: Callable[[str], None] | None = None) -> RecordResult:
    """Drive ``robot`` through ``tour`` and write ``samples.jsonl`` to ``out``.

    robot : a connected Robot (SimRobot, URRobot) standing at ``tour.q_start``
    camera : tracks the tool; its source must be open
    Each move is a slow ``move_joint``; after it the robot state is checked (any fault
    stops the tour: the arm is stopped and the samples so far are kept), the arm rests
    ``settle_s``, then the flange pose (from the measured joints) and the tracked tool
    pose make one line. A pose where the tool is not tracked well is skipped and named.
    """
    say = on_message or (lambda text: None)
    s, ts = camera.settings, tour.settings
    flange = robot_model_flange(robot)
    q_now = np.asarray(robot.joint_positions())
    if np.abs(q_now - tour.q_start).max() > 1e-3:
        raise InputError(f"the arm moved since the tour was planned (by {np.abs(q_now - tour.q_start).max():.4f} rad); "
                         "plan it again")
    skipped, stopped = [], ""
    with JsonlRecorder(out, {"format": SAMPLES_FORMAT, "version": VERSION, **header}, overwrite) as rec:
        for k, q in enumerate(list(tour.q) + [tour.q_start]):
            last = k == len(tour.q)
            where = "on the move back to the start pose" if last else f"on the move to pose {k}"
            robot.move_joint(q, ts.speed_rad_s, ts.acceleration_rad_s2)
            fault = _fault(robot)
            if fault:
                stopped = f"{where}: {fault}"
                break
            short = np.abs(np.asarray(robot.joint_positions()) - q).max()
            if short > 1e-3:
                stopped = f"{where}: the move ended {short:.4f} rad short"
                break
            if last:
                break
            _rest(robot, s.settle_s)
            m = camera.measure()
            q_meas = np.asarray(robot.joint_positions())
            fault = _fault(robot)
            if fault:
                stopped = f"at pose {k}: {fault}"
                break
            if not m.valid:
                skipped.append((f"pose {k}", m.reason))
                say(f"pose {k}: skipped: {m.reason}")
                continue
            rec.add(_flange_sample(flange, q_meas, m, {"pose": k}))
            say(f"pose {k}: sample {rec.records} ({m.markers} markers, spread {m.spread_m * 1e3:.2f} mm)")
        samples = rec.records
    if stopped:
        robot.stop()
        say(f"stopped: {stopped}")
    return RecordResult(Path(out), samples, tuple(skipped), stopped)


def robot_model_flange(robot):
    """The flange model (zero TCP) of a connected robot (SimRobot: its arm's model; URRobot: its model)."""
    model = getattr(robot, "model", None)
    if model is None and hasattr(robot, "arm"):
        model = robot.arm.model
    if model is None:
        raise InputError(f"{robot!r} has no robot model")
    return model.with_tcp(np.eye(4))


def _rest(robot, seconds: float) -> None:
    """Let ``seconds`` pass with the arm at rest (the simulated arm's clock, or the wall clock)."""
    if seconds <= 0:
        return
    idle = getattr(robot, "idle", None)
    if idle is not None:
        idle(seconds)
    else:
        time.sleep(seconds)


def wait_still(robot, settings: RecordSettings) -> bool:
    """True when no joint moves more than ``still_rad`` over ``settle_s`` (within ``still_timeout_s``)."""
    deadline = time.monotonic() + settings.still_timeout_s
    q0 = np.asarray(robot.joint_positions())
    while True:
        _rest(robot, max(settings.settle_s, 0.05))
        q1 = np.asarray(robot.joint_positions())
        if np.abs(q1 - q0).max() <= settings.still_rad:
            return True
        if time.monotonic() > deadline:
            return False
        q0 = q1


# operator callbacks: ``ready(k) -> bool``: True once the operator has put the arm (or the
# tool) in place for sample/point k and pressed Enter, False when the operator is done
ReadyFn = Callable[[int], bool]


def record_jogged(robot, camera: ToolCamera, out, header: Mapping[str, Any], ready: ReadyFn, *,
                  overwrite: bool = False, on_message: Callable[[str], None] | None = None) -> RecordResult:
    """``samples.jsonl`` from poses the operator jogs the arm to (the tool on the flange).

    robot : anything with ``joint_positions``, ``state``, ``fault`` (a read-only
        :class:`~pbd_robot.robot.ur.URMonitor` on a real arm: the pendant keeps control)
    ready(k) : waits for the operator (Enter) before sample k; False ends the recording.
    The arm must be at rest; the line is written when the tool is tracked well, else the
    operator is told why and asked again.
    """
    say = on_message or (lambda text: None)
    flange = robot_model_flange(robot)
    skipped, stopped, taken = [], "", []
    with JsonlRecorder(out, {"format": SAMPLES_FORMAT, "version": VERSION, **header}, overwrite) as rec:
        attempt = 0
        while ready(rec.records):
            attempt += 1
            stopped = _fault(robot)
            if stopped:
                break
            if not wait_still(robot, camera.settings):
                skipped.append((f"attempt {attempt}", "the arm was still moving"))
                say("the arm is still moving: let it come to rest, then press Enter again")
                continue
            m = camera.measure()
            q = np.asarray(robot.joint_positions())
            if not m.valid:
                skipped.append((f"attempt {attempt}", m.reason))
                say(f"no sample: {m.reason}")
                continue
            rec.add(_flange_sample(flange, q, m, {"attempt": attempt}))
            taken.append(flange.fk(q))
            rng, spread = pose_diversity(np.array(taken))
            say(f"sample {rec.records}: {m.markers} markers, spread {m.spread_m * 1e3:.2f} mm; so far the flange turned "
                f"{math.degrees(rng):.0f} deg, rotation axes spread {math.degrees(spread):.0f} deg (aim for 30-60 deg "
                "and over 10 deg, with 15 samples or more)")
        samples = rec.records
    return RecordResult(Path(out), samples, tuple(skipped), stopped)


def record_touch(robot, camera: ToolCamera, out, header: Mapping[str, Any], ready: Callable[[int, str], bool], *,
                 overwrite: bool = False, on_message: Callable[[str], None] | None = None) -> RecordResult:
    """``points.jsonl``: per point, the tool tip on it (tracked, ``p_cam``), then the
    robot's TCP on it (``p_base`` = the controller's TCP position, with the TCP set on the
    pendant).

    robot : anything with ``tcp_pose``, ``joint_positions``, ``state``, ``fault`` (on a real
        arm a read-only :class:`~pbd_robot.robot.ur.URMonitor`, whose ``tcp_pose`` is the
        controller's, with the pendant's TCP)
    ready(k, "tool" | "robot") : waits for the operator (Enter) before that half of point
        k; False ends the recording (a point whose tool half was taken but not its robot
        half is not written).
    """
    say = on_message or (lambda text: None)
    skipped, stopped = [], ""
    with JsonlRecorder(out, {"format": POINTS_FORMAT, "version": VERSION, **header}, overwrite) as rec:
        while True:
            k = rec.records
            if not ready(k, "tool"):
                break
            m = camera.measure()
            if not m.valid:
                skipped.append((f"point {k} (tool)", m.reason))
                say(f"no tool position: {m.reason}; hold the tip still on the point and press Enter again")
                continue
            if not ready(k, "robot"):
                break
            stopped = _fault(robot)
            if stopped:
                break
            if not wait_still(robot, camera.settings):
                skipped.append((f"point {k} (robot)", "the arm was still moving"))
                say("the arm is still moving: point skipped; touch it again with the tool first")
                continue
            T_base_tcp = np.asarray(robot.tcp_pose())
            rec.add({"point": k, "p_base": [float(x) for x in T_base_tcp[:3, 3]],
                     "p_cam": [float(x) for x in m.T_cam_tool[:3, 3]],
                     "q_rad": [float(x) for x in robot.joint_positions()], **m.record()})
            say(f"point {k}: recorded")
        samples = rec.records
    return RecordResult(Path(out), samples, tuple(skipped), stopped)


def header_for(robot_address: str, robot_name: str, mode: str, source_name: str, stereo_path, tool_path,
               source_kind: str = "") -> dict:
    """The header fields of a samples or points file (provenance of the tool poses);
    ``source_kind``: ``synthetic`` (the synthetic rig) or ``cameras``, carried into the
    calibration made from the file (:func:`pbd_robot.provenance.samples_source_kind`)."""
    return {"robot": robot_address, "robot_model": robot_name, "mode": mode, "source": source_name,
            "source_kind": source_kind, "stereo": provenance(stereo_path), "tool": provenance(tool_path)}


__all__ = ["RecordSettings", "TourSettings", "ToolCamera", "ToolMeasurement", "CalibrationTour", "RecordResult",
           "plan_tour", "record_tour", "record_jogged", "record_touch", "joint_moves_trajectory", "JsonlRecorder",
           "header_for", "file_sha256"]
