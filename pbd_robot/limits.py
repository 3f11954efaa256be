"""Joint limits: one value for the robot description's limits and for those a trajectory
was planned for (the same limits scaled to a speed factor, with a TCP speed cap)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Per-joint limits, (6,) arrays in joint order, SI: q [rad], qd [rad/s], qdd [rad/s^2],
    qddd [rad/s^3], and the TCP speed limit [m/s] (``inf``: none; a robot description has none)."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray
    tcp_speed_max: float = math.inf

    @staticmethod
    def from_robot(robot_limits: "JointLimits", tcp_speed_max: float = math.inf) -> "JointLimits":
        """A writable copy of the robot description's limits, with a TCP speed limit [m/s]."""
        return JointLimits(*(np.asarray(getattr(robot_limits, n), dtype=np.float64).copy()
                             for n in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max")),
                           tcp_speed_max=float(tcp_speed_max))

    def scaled(self, speed: float) -> "JointLimits":
        """JointLimits for a speed factor 0 < speed <= 1: velocity x speed, acceleration x speed^2,
        jerk x speed^3 (a uniform slow-down of time), TCP speed x speed."""
        if not (0.0 < speed <= 1.0):
            raise InputError(f"speed factor must be in (0, 1], got {speed}")
        return JointLimits(self.q_min, self.q_max, self.qd_max * speed, self.qdd_max * speed**2,
                           self.qddd_max * speed**3, self.tcp_speed_max * speed)

    def within(self, q: np.ndarray, tol: float = 0.0) -> bool:
        """True if every joint of ``q`` (6,) is within [q_min - tol, q_max + tol]."""
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.q_min - tol) and np.all(q <= self.q_max + tol))

    def margin(self, q: np.ndarray) -> tuple[float, int]:
        """(smallest distance to a position limit [rad], joint index 0..5); negative outside."""
        m = np.minimum(np.asarray(q) - self.q_min, self.q_max - np.asarray(q))
        j = int(np.argmin(m))
        return float(m[j]), j

    def to_dict(self) -> dict:
        """The trajectory file's ``limits`` mapping (docs/formats.md)."""
        return {"q_min_rad": self.q_min.tolist(), "q_max_rad": self.q_max.tolist(),
                "qd_max_rad_s": self.qd_max.tolist(), "qdd_max_rad_s2": self.qdd_max.tolist(),
                "qddd_max_rad_s3": self.qddd_max.tolist(),
                "tcp_speed_max_m_s": None if math.isinf(self.tcp_speed_max) else self.tcp_speed_max}
