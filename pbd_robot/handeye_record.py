"""Recording what the camera-to-robot calibration needs, with the robot and the cameras.

Two files, read by :mod:`pbd_robot.handeye_files`:

* ``samples.jsonl`` (robot-held tool, ``calibrate handeye --samples``): one line per
  robot pose, the flange pose ``T_base_flange`` (forward kinematics of the measured
  joints) beside the tracked tool pose ``T_cam_tool``, taken with the arm at rest.

  - :func:`pbd_robot.handeye_tour.plan_tour` generates the poses around a centre in
    front of the cameras, keeps those the arm reaches and rehearses the whole tour in the
    dry run against the cell, like a replay (see :mod:`pbd_robot.handeye_tour`).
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

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .files import open_new
from .geometry import make_T
from .handeye import pose_diversity
from .handeye_files import POINTS_FORMAT, SAMPLES_FORMAT
from .handeye_tour import CalibrationTour
from .provenance import file_sha256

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


# ------------------------------------------------------------------------- files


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


__all__ = ["RecordSettings", "ToolCamera", "ToolMeasurement", "RecordResult", "record_tour", "record_jogged",
           "record_touch", "JsonlRecorder", "header_for"]
