"""The synthetic cell and a scripted operator: who holds the teaching tool in the sim.

The cell (:class:`SyntheticCell`), in the robot ``base`` frame (z up, the table top at
z = 0, the robot base standing on it at the origin):

- the paper's validation body: a half-cylinder lying on the table, its axis along base y,
  with two rows of 4 mm deep holes at +-``row_angle_rad`` from its crest
  (:class:`HalfCylinder`);
- the stereo rig beside the body (on the +y side), looking along the body's axis and
  down onto it (``rig_elevation_rad`` below the horizontal), so that the working volume of the
  synthetic rig (``WORK_CENTER_CAM``, ~1 m in front of the cameras) lies on the body,
  half a metre in front of a UR5e. ``T_base_cam`` is the TRUE camera pose, the value a
  perfect camera-to-robot calibration would find.

The operator (:func:`hole_task` -> :class:`OperatorScript`) touches every hole in turn:
a still start, descent into the first hole, a dwell in each hole, lift - traverse -
descend to the next (minimum-jerk motions), one hesitation on the way from one row to
the other, a retreat and a still end; with hand tremor (8-12 Hz): translational while
the tool moves, a small rotation about the tip while the tip sits in a hole.
:meth:`OperatorScript.T_base_tool` evaluates the drawn pose at any time, exactly; it is
the ground truth the executed robot path is judged against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import InputError
from ..geometry import inv_T, look_at, make_T, min_jerk
from .stereo_rig import WORK_AXES_CAM, WORK_CENTER_CAM


# ----------------------------------------------------------------------------- the cell

@dataclass(frozen=True)
class HalfCylinder:
    """The validation body: a half-cylinder on the table, axis along base y (across the
    robot's reach, so that going from one row to the other turns the wrist about one axis).

    axis_center_m : (3,) a point on the cylinder axis, at the middle of its length, base frame [m]
    radius_m, length_m : cylinder radius and length [m]
    row_angle_rad : the two rows of holes sit at +- this angle from the crest (about the axis)
    holes_per_row : holes in each row, evenly spaced along the axis
    hole_pitch_m : distance between neighbouring holes of a row [m]
    hole_depth_m : the tip rests this deep in a hole, along the hole's axis [m]
    """

    axis_center_m: tuple[float, float, float] = (0.45, 0.0, 0.0)
    radius_m: float = 0.12
    length_m: float = 0.30
    row_angle_rad: float = math.radians(15.0)
    holes_per_row: int = 3
    hole_pitch_m: float = 0.06
    hole_depth_m: float = 0.004

    def holes(self) -> tuple[np.ndarray, np.ndarray]:
        """(P_base (H, 3) where the tip rests in each hole [m], N_base (H, 3) unit outward
        hole axes), row by row, in the order the operator visits them (a snake: along the
        first row, back along the second)."""
        c = np.asarray(self.axis_center_m, dtype=np.float64)
        ys = (np.arange(self.holes_per_row) - (self.holes_per_row - 1) / 2) * self.hole_pitch_m
        P, N = [], []
        for row, phi in enumerate((self.row_angle_rad, -self.row_angle_rad)):
            n = np.array([math.sin(phi), 0.0, math.cos(phi)])
            for y in (ys if row == 0 else ys[::-1]):
                P.append(c + np.array([0.0, y, 0.0]) + (self.radius_m - self.hole_depth_m) * n)
                N.append(n)
        return np.array(P), np.array(N)


@dataclass(frozen=True)
class SyntheticCell:
    """The synthetic cell: the body and the cameras, in the robot base frame.

    body : the validation body
    work_center_m : (3,) the point of the base frame the rig's working-volume centre is
        aimed at [m]
    rig_elevation_rad : the rig looks down at this angle below the horizontal
    rig_azimuth_rad : direction (about base z, from base +x) from the work centre to the rig
    """

    body: HalfCylinder = field(default_factory=HalfCylinder)
    work_center_m: tuple[float, float, float] = (0.45, 0.0, 0.13)
    rig_elevation_rad: float = math.radians(55.0)
    rig_azimuth_rad: float = math.radians(90.0)

    @property
    def T_base_cam(self) -> np.ndarray:
        """(4, 4) TRUE pose of the left camera in the robot base frame [m]."""
        c = np.asarray(self.work_center_m, dtype=np.float64)
        e, a = self.rig_elevation_rad, self.rig_azimuth_rad
        towards_rig = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        # distance from the rig origin to the working-volume centre, as the rig is built
        d = float(np.linalg.norm(WORK_CENTER_CAM - _rig_origin_cam()))
        eye = c + d * towards_rig
        R_base_rig = look_at(eye, c, np.array([0.0, 0.0, 1.0]))
        T_base_work = make_T(R_base_rig, c)                 # rig axes, at the volume's centre
        T_cam_work = make_T(WORK_AXES_CAM, WORK_CENTER_CAM)
        return T_base_work @ inv_T(T_cam_work)

    def tool_orientation(self, normal_base: np.ndarray, spin_rad: float = 0.0) -> np.ndarray:
        """(3, 3) R_base_tool of the tool in a hole with outward axis ``normal_base``: tool
        z (towards the work) = -normal; tool x turned so the markers face the cameras,
        then by ``spin_rad`` about the tool axis."""
        z = -np.asarray(normal_base, dtype=np.float64)
        z /= np.linalg.norm(z)
        to_cams = self.T_base_cam[:3, 3] - np.asarray(self.work_center_m)
        # the tool's -x towards the cameras (the marker cap leans that way for this tool)
        x = -(to_cams - (to_cams @ z) * z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.column_stack([x, y, z])
        return R @ Rotation.from_rotvec([0.0, 0.0, spin_rad]).as_matrix()


def true_flange_tool() -> np.ndarray:
    """(4, 4) how the teaching tool is bolted to the flange in the synthetic cell (TRUE):
    its pointer along the flange z axis, the tip 160 mm out, turned 30 deg about the axis."""
    return make_T(Rotation.from_euler("z", 30.0, degrees=True).as_matrix(), [0.0, 0.0, 0.16])


def _rig_origin_cam() -> np.ndarray:
    """(3,) the rig origin (midway between the cameras) in the left camera frame [m]."""
    # the working-volume centre lies on the rig's z axis, WORK_DISTANCE_M from its origin
    from .stereo_rig import WORK_DISTANCE_M
    return WORK_CENTER_CAM - WORK_DISTANCE_M * WORK_AXES_CAM[:, 2]


# ------------------------------------------------------------------------- the script

@dataclass(frozen=True)
class Tremor:
    """Hand tremor: a sum of sinusoids at 8-12 Hz.

    position_m : RMS amplitude of the tip's translational tremor while moving [m]
    rotation_rad : RMS amplitude of the rotational tremor about the tip in a hole [rad]
    """

    position_m: float = 0.3e-3
    rotation_rad: float = math.radians(0.25)
    frequencies_hz: tuple[float, ...] = (8.3, 9.7, 11.4)

    def __post_init__(self):
        if not (self.position_m >= 0 and self.rotation_rad >= 0):
            raise InputError(f"tremor amplitudes must be >= 0, got {self.position_m} m, {self.rotation_rad} rad")
        if any(not 0 < f < 100 for f in self.frequencies_hz):
            raise InputError(f"tremor frequencies must be in (0, 100) Hz, got {self.frequencies_hz}")


@dataclass(frozen=True)
class Segment:
    """One piece of the script, from ``t0_s`` to ``t1_s``: the tool goes from pose ``T0``
    to ``T1`` (base frame, (4, 4) [m]) along a minimum-jerk profile (``T0`` == ``T1``: it
    holds still). ``in_hole``: the tip rests in hole ``hole`` (a dwell)."""

    t0_s: float
    t1_s: float
    T0: np.ndarray
    T1: np.ndarray
    kind: str                       # "still", "move", "dwell", "pause", "away"
    hole: int = -1


@dataclass(frozen=True, eq=False)
class OperatorScript:
    """What the operator does: segments covering [0, duration_s], the cell, the tremor.

    dwells : ((t0 [s], t1 [s], hole index), ...) the times the tip rests in each hole
    events : ((t [s], name), ...) process events the operator marks (a foot pedal), by time
    thumb : ((t0 [s], t1 [s]), ...) spans the thumb covers the tool's switch sphere
    """

    cell: SyntheticCell
    segments: tuple[Segment, ...]
    tremor: Tremor
    seed: int = 0
    events: tuple[tuple[float, str], ...] = ()
    thumb: tuple[tuple[float, float], ...] = ()

    def thumb_on(self, t) -> np.ndarray:
        """(N,) bool: the thumb covers the switch sphere at times t [s]."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.zeros(len(t), dtype=bool)
        for t0, t1 in self.thumb:
            out |= (t >= t0) & (t < t1)
        return out

    @property
    def duration_s(self) -> float:
        return float(self.segments[-1].t1_s)

    @property
    def dwells(self) -> tuple[tuple[float, float, int], ...]:
        return tuple((s.t0_s, s.t1_s, s.hole) for s in self.segments if s.kind == "dwell")

    def away(self, t: np.ndarray) -> np.ndarray:
        """(N,) bool: the tool is out of the cameras' view at times t [s]."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.zeros(len(t), dtype=bool)
        for s in self.segments:
            if s.kind == "away":
                out |= (t >= s.t0_s) & (t < s.t1_s)
        return out

    def T_base_tool(self, t) -> np.ndarray:
        """(N, 4, 4) the pose the operator holds the tool in at times t (N,) [s], base frame
        [m], tremor included. Times outside [0, duration_s] hold the end poses."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.repeat(np.eye(4)[None], len(t), axis=0)
        starts = np.array([s.t0_s for s in self.segments])
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.segments) - 1)
        in_hole = np.zeros(len(t))
        for k in np.unique(idx):
            seg = self.segments[k]
            sel = idx == k
            tau = min_jerk((t[sel] - seg.t0_s) / max(seg.t1_s - seg.t0_s, 1e-9))
            out[sel, :3, 3] = seg.T0[:3, 3] + tau[:, None] * (seg.T1[:3, 3] - seg.T0[:3, 3])
            rots = Rotation.from_matrix(np.stack([seg.T0[:3, :3], seg.T1[:3, :3]]))
            out[sel, :3, :3] = Slerp([0.0, 1.0], rots)(tau).as_matrix()
            if seg.kind == "dwell":
                # the tip settles into the hole: fade the translational tremor in and out
                edge = 0.12
                a = np.clip((t[sel] - seg.t0_s) / edge, 0, 1) * np.clip((seg.t1_s - t[sel]) / edge, 0, 1)
                in_hole[sel] = a
        dp, drot = self._tremor(t)
        out[:, :3, 3] += (1.0 - in_hole)[:, None] * dp
        # rotational tremor about the tip (the tip stays where it is)
        R_tremor = Rotation.from_rotvec(in_hole[:, None] * drot).as_matrix()
        out[:, :3, :3] = R_tremor @ out[:, :3, :3]
        return out

    def tip_base(self, t) -> np.ndarray:
        """(N, 3) the tool tip at times t [s], base frame [m] (the drawn path)."""
        return self.T_base_tool(t)[:, :3, 3]

    def T_cam_tool(self, t) -> np.ndarray:
        """(N, 4, 4) the tool in the left camera frame (TRUE calibration) at times t [s] [m]."""
        return inv_T(self.cell.T_base_cam) @ self.T_base_tool(t)

    def _tremor(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(self.seed)
        f = np.asarray(self.tremor.frequencies_hz)
        dirs = rng.normal(size=(len(f), 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        phase_p = rng.uniform(0, 2 * np.pi, len(f))
        axes = rng.normal(size=(len(f), 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        phase_r = rng.uniform(0, 2 * np.pi, len(f))
        # a sinusoid has RMS amplitude / sqrt(2); k independent ones add in quadrature
        a_p = self.tremor.position_m * math.sqrt(2.0 / len(f))
        a_r = self.tremor.rotation_rad * math.sqrt(2.0 / len(f))
        s_p = np.sin(2 * np.pi * f[None] * t[:, None] + phase_p[None])
        s_r = np.sin(2 * np.pi * f[None] * t[:, None] + phase_r[None])
        return a_p * s_p @ dirs, a_r * s_r @ axes


def hole_task(cell: SyntheticCell | None = None, *, dwell_s: float = 0.6, move_s: float = 0.75,
              lift_m: float = 0.015, lift_s: float = 0.35, approach_m: float = 0.05, still_s: float = 0.4,
              pause_s: float = 0.3, spin_rad: float = math.radians(-60.0), tremor: Tremor = Tremor(), seed: int = 0,
              holes: int | None = None, leave_view: tuple[float, float] | None = None,
              process_row: int | None = 0, process_by: str = "pedal") -> OperatorScript:
    """The operator's script for the hole task (see the module docstring).

    dwell_s : time in each hole [s] (0.5-1 s is what an operator does)
    move_s, lift_s : traverse time between two lifted points, and lift / descent time [s]
        (a calm hand: peak accelerations below ~0.7 m/s^2)
    lift_m : height of the lift out of a hole, along its axis [m]
    approach_m : the start (and end) pose is this far out of the first (last) hole [m]
    still_s : still time at the start and the end [s]; pause_s : the hesitation between
        the rows [s]
    spin_rad : how the operator holds the tool about its axis (-60 deg: every marker
        in full view of both cameras in every hole)
    holes : visit only the first ``holes`` holes (default all)
    leave_view : (after hole k, for d seconds): after the dwell in hole k the operator
        takes the tool out of the cameras' view for d seconds, then carries on
    process_row : along this row of holes (0 or 1; None: none) the operator switches a
        dispenser on and off: ``process_on`` halfway up out of the row's first hole (the
        tool moving), ``process_off`` halfway down into its last hole
    process_by : "pedal" (the script's ``events``) or "switch": the thumb covers the tool's
        switch sphere from the process_on time to the process_off time (``thumb``; no
        ``events``: teach finds them in the images)
    """
    if process_by not in ("pedal", "switch"):
        raise InputError(f"hole_task: process_by must be pedal or switch, got {process_by!r}")
    cell = cell or SyntheticCell()
    P, N = cell.body.holes()
    if holes is not None:
        if not 1 <= holes <= len(P):
            raise InputError(f"hole_task: holes must be in 1..{len(P)}, got {holes}")
        P, N = P[:holes], N[:holes]
    for name, v in (("dwell_s", dwell_s), ("move_s", move_s), ("lift_s", lift_s), ("still_s", still_s)):
        if not v > 0:
            raise InputError(f"hole_task: {name} must be positive, got {v}")
    poses = [make_T(cell.tool_orientation(n, spin_rad), p) for p, n in zip(P, N)]

    def lifted(k: int, h: float) -> np.ndarray:
        T = poses[k].copy()
        T[:3, 3] = P[k] + h * N[k]
        return T

    segs: list[Segment] = []
    t = 0.0

    def add(T0, T1, duration, kind, hole=-1):
        nonlocal t
        segs.append(Segment(t, t + duration, T0, T1, kind, hole))
        t += duration

    start = lifted(0, approach_m)
    add(start, start, still_s, "still")
    add(start, poses[0], 0.8, "move")
    rows_change = cell.body.holes_per_row - 1
    for k in range(len(poses)):
        add(poses[k], poses[k], dwell_s, "dwell", k)
        if k == len(poses) - 1:
            break
        up0, up1 = lifted(k, lift_m), lifted(k + 1, lift_m)
        add(poses[k], up0, lift_s, "move")
        if leave_view is not None and int(leave_view[0]) == k:
            far = up0.copy()
            far[:3, 3] = up0[:3, 3] + np.array([0.0, 1.0, 0.2])     # taken aside, out of the cameras' view
            add(up0, far, 0.5, "move")
            add(far, far, float(leave_view[1]), "away")
            add(far, up0, 0.5, "move")
        if k == rows_change:
            mid = up0.copy()
            mid[:3, 3] = 0.5 * (up0[:3, 3] + up1[:3, 3]) + np.array([0.0, 0.0, lift_m])
            # turning the tool from one row's axis to the other's takes longer
            add(up0, mid, move_s * 1.4, "move")
            add(mid, mid, pause_s, "pause")
            add(mid, up1, move_s * 1.4, "move")
        else:
            add(up0, up1, move_s, "move")
        add(up1, poses[k + 1], lift_s, "move")
    end = lifted(len(poses) - 1, approach_m)
    add(poses[-1], end, 0.8, "move")
    add(end, end, still_s, "still")
    events: list[tuple[float, str]] = []
    per_row = cell.body.holes_per_row
    if process_row is not None:
        if process_row not in (0, 1):
            raise InputError(f"hole_task: process_row must be 0, 1 or None, got {process_row}")
        first, last = process_row * per_row, min(process_row * per_row + per_row - 1, len(poses) - 1)
        dwell = {s.hole: s for s in segs if s.kind == "dwell"}
        if first < last and first in dwell and last in dwell:
            events = [(dwell[first].t1_s + 0.5 * lift_s, "process_on"), (dwell[last].t0_s - 0.5 * lift_s, "process_off")]
    if process_by == "switch":
        thumb = ((events[0][0], events[1][0]),) if events else ()
        return OperatorScript(cell, tuple(segs), tremor, seed, (), thumb)
    return OperatorScript(cell, tuple(segs), tremor, seed, tuple(events))
