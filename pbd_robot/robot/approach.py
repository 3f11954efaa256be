"""The approach: the move from wherever the arm is to a trajectory's first sample, before a
stream starts (:func:`approach_move` -> :class:`Approach`). It is the straight joint line
``move_joint`` follows, at low speed, from rest to rest, slower where the TCP would exceed
the trajectory's TCP speed limit; :func:`pbd_robot.robot.stream.stream` has it rehearsed
and confirmed before anything moves."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..trajectory.model import Trajectory
from ..trajectory.timing import time_joint_line
from .base import MOVE_JERK_PER_ACCELERATION

APPROACH_SPEED_RAD_S = 0.3        # leading joint speed of the soft approach
APPROACH_ACCELERATION_RAD_S2 = 0.6
APPROACH_TOLERANCE_RAD = 2e-3     # closer than this to the first sample: no approach move


@dataclass(frozen=True, eq=False)
class Approach:
    """The move from where the arm is to a trajectory's first sample, as it is rehearsed and
    as ``move_joint`` runs it: the straight joint line, from rest to rest.

    q_from : (6,) the arm's joints [rad]; trajectory : the move as a Trajectory (its own
    hash, the trajectory's limits; what ``rehearse`` dry-runs)
    largest_rad, joint : the largest joint motion [rad] and its joint (0..5)
    speed_rad_s, acceleration_rad_s2 : the leading joint's speed and acceleration (the
        speed lowered where the TCP would exceed the trajectory's TCP speed limit)
    """
    q_from: np.ndarray
    trajectory: Trajectory
    largest_rad: float
    joint: int
    speed_rad_s: float
    acceleration_rad_s2: float

    @property
    def duration_s(self) -> float:
        return self.trajectory.duration_s

    def summary(self) -> str:
        return (f"approach to the first sample: largest joint motion {self.largest_rad:.3f} rad "
                f"({math.degrees(self.largest_rad):.1f} deg, joint {self.joint + 1}) in {self.duration_s:.1f} s, "
                f"leading joint at most {self.speed_rad_s:.2f} rad/s")


def approach_move(model, q_from, traj: Trajectory, speed: float = APPROACH_SPEED_RAD_S,
                  acceleration: float = APPROACH_ACCELERATION_RAD_S2) -> Approach | None:
    """The approach from joints ``q_from`` (6,) [rad] to ``traj.q[0]`` with ``model`` (the
    RobotModel with the trajectory's TCP), or None when the arm is within
    APPROACH_TOLERANCE_RAD of it. The leading joint moves at most ``speed`` [rad/s] and
    ``acceleration`` [rad/s^2] (jerk MOVE_JERK_PER_ACCELERATION times that), slower where
    the TCP would exceed the trajectory's TCP speed limit."""
    q_from = np.asarray(q_from, dtype=float).reshape(6)
    d = traj.q[0] - q_from
    largest = float(np.abs(d).max())
    if largest <= APPROACH_TOLERANCE_RAD:
        return None
    vmax = traj.limits.tcp_speed_max
    if math.isfinite(vmax):
        # TCP path length per radian of the leading joint, worst along the line
        line = q_from + np.linspace(0.0, 1.0, 65)[:, None] * d
        P = np.stack([model.fk_tcp(q)[:3, 3] for q in line])
        per_rad = float(np.linalg.norm(np.diff(P, axis=0), axis=1).max()) / (largest / 64)
        if per_rad > 0:
            speed = min(speed, 0.9 * vmax / per_rad)
    move = time_joint_line(q_from, traj.q[0], speed, acceleration, MOVE_JERK_PER_ACCELERATION * acceleration,
                           traj.period_s)
    n = len(move.q)
    T = np.stack([model.fk_tcp(q) for q in move.q])
    t = Trajectory(robot=traj.robot, period_s=traj.period_s, t=np.arange(n) * traj.period_s, q=move.q, qd=move.qd,
                   qdd=move.qdd, T_base_tcp=T, limits=traj.limits, speed=traj.speed, mode="waypoints",
                   demo_hash=f"approach to {traj.trajectory_hash} from {np.round(q_from, 6).tolist()}",
                   knots=np.array([0, n - 1]), segments=("joint",))
    return Approach(q_from, t, largest, int(np.argmax(np.abs(d))), float(speed), float(acceleration))
