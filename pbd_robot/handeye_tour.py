"""The robot-held calibration's tour: where the arm goes to take the samples, planned and
rehearsed before it moves (:func:`plan_tour` -> :class:`CalibrationTour`; recorded by
:func:`pbd_robot.handeye_record.record_tour`).

The poses come from :func:`pbd_robot.handeye.generate_calibration_poses` around a centre in
front of the cameras; the tour keeps those the arm reaches away from singularities with the
tool facing the cameras, and rehearses all of it (each ``moveJ`` as the controller runs it:
a straight joint line with a trapezoidal speed profile, :func:`joint_moves_trajectory`) in
the dry run against the cell, like a replay, with the tool it carries checked against the
table and the boxes as well (:func:`tool_collision`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InputError, UnreachableError
from .geometry import inv_T, make_T
from .handeye import generate_calibration_poses, pose_diversity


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
    from .trajectory import JointLimits, Trajectory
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
    limits = JointLimits(L.q_min, L.q_max, np.minimum(L.qd_max, speed_rad_s * 1.001),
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
