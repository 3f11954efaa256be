"""The trajectory value: :class:`Trajectory` (and its hash, its limits a
:class:`~pbd_robot.limits.JointLimits`), and the finite-difference check of every sample
against the limits (:func:`check_limits`), reusable by every stage that holds a trajectory."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..limits import JointLimits
from ..provenance import Provenance
from .events import TrajectoryEvent, events_hash_bytes


DOF = 6
MODES = ("continuous", "waypoints")
SEGMENT_KINDS = ("joint", "linear")


# ---------------------------------------------------------------------------------------
# the trajectory value
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Trajectory:
    """A timed joint trajectory sampled at the robot's period.

    t         : (M,) sample times [s], t[k] = k * period_s
    q, qd, qdd: (M, 6) joint positions [rad], velocities [rad/s], accelerations [rad/s^2]
    T_base_tcp: (M, 4, 4) TCP pose in the robot base frame per sample [m]
    knots     : (K,) sample indices of the path's knots (waypoints, or decimated points)
    segments  : (K-1,) kind of each knot-to-knot segment: "joint", "linear" or "path"
    limits    : the (speed-scaled) limits the trajectory was planned for
    provenance: the robot TCP it was planned for and the calibrations it rests on
                (:class:`~pbd_robot.provenance.Provenance`; None: not recorded)
    events    : the process events on it (:class:`~.events.TrajectoryEvent`), sorted by time
    """

    robot: str
    period_s: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    T_base_tcp: np.ndarray
    limits: JointLimits
    speed: float
    mode: str
    demo_hash: str
    knots: np.ndarray
    segments: tuple[str, ...]
    provenance: Provenance | None = None
    trajectory_hash: str = ""
    events: tuple[TrajectoryEvent, ...] = ()

    def __post_init__(self):
        m = len(self.t)
        for name, shape in (("t", (m,)), ("q", (m, DOF)), ("qd", (m, DOF)), ("qdd", (m, DOF)),
                            ("T_base_tcp", (m, 4, 4))):
            got = np.asarray(getattr(self, name)).shape
            if got != shape:
                raise InputError(f"trajectory: {name} must have shape {shape}, got {got}")
        if len(self.segments) != max(len(self.knots) - 1, 0):
            raise InputError(f"trajectory: {len(self.knots)} knots need {len(self.knots) - 1} segment kinds, "
                             f"got {len(self.segments)}")
        object.__setattr__(self, "events", tuple(sorted(self.events, key=lambda e: e.t)))
        if not self.trajectory_hash:
            object.__setattr__(self, "trajectory_hash", trajectory_hash(self))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def __len__(self) -> int:
        return len(self.t)


def trajectory_hash(traj: Trajectory) -> str:
    """SHA-256 (hex) of a trajectory's content (robot, period, samples, limits, speed, mode,
    source demonstration, knots, process events when there are any, provenance when
    recorded). Exact: JSON keeps every float bit for bit."""
    h = hashlib.sha256(b"pbd-robot.trajectory/1\0")
    h.update(f"{traj.robot}\0{traj.period_s!r}\0{traj.speed!r}\0{traj.mode}\0{traj.demo_hash}\0".encode())
    for a in (traj.t, traj.q, traj.qd, traj.qdd, traj.T_base_tcp):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    lim = traj.limits
    for a in (lim.q_min, lim.q_max, lim.qd_max, lim.qdd_max, lim.qddd_max, [lim.tcp_speed_max]):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    h.update(np.asarray(traj.knots, dtype="<i8").tobytes())
    h.update(",".join(traj.segments).encode())
    if traj.provenance is not None:
        h.update(b"\0provenance\0" + traj.provenance.hash_bytes())
    if traj.events:
        h.update(b"\0events\0" + events_hash_bytes(traj.events))
    return h.hexdigest()


# ---------------------------------------------------------------------------------------
# limit check (reusable by other stages)
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Violation:
    sample: int
    t: float         # [s]
    joint: int       # 0..5, or -1 for the TCP
    quantity: str    # "position", "velocity", "acceleration", "jerk", "tcp speed",
                     # "speed at the start", "speed at the end" (a trajectory starts and ends at rest)
    value: float     # SI
    limit: float     # SI

    def __str__(self) -> str:
        unit = {"position": "rad", "velocity": "rad/s", "acceleration": "rad/s^2", "jerk": "rad/s^3",
                "tcp speed": "m/s", "speed at the start": "rad/s", "speed at the end": "rad/s"}[self.quantity]
        who = "TCP" if self.joint < 0 else f"joint {self.joint}"
        return (f"sample {self.sample} (t = {self.t:.3f} s): {who} {self.quantity} {self.value:.6g} {unit}, "
                f"limit {self.limit:.6g} {unit}")


# Stated tolerance of the finite-difference check: a limit L is met when |x| <= L (1 + REL_TOL)
# + the round-off of the k-th difference (16 eps max|q| / dt^k).
REL_TOL = 1e-6


def finite_differences(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocity (M-1, 6), acceleration (M-2, 6) and jerk (M-3, 6) of samples q (M, 6) at period dt
    by first, second and third differences."""
    d1 = np.diff(q, axis=0)
    d2 = np.diff(d1, axis=0)
    d3 = np.diff(d2, axis=0)
    return d1 / dt, d2 / dt**2, d3 / dt**3


REST_SPEED_RAD_S = 1e-6   # the planned joint speed at the first and the last sample: at rest


def check_limits(traj: Trajectory, limits: JointLimits | None = None, max_report: int = 20) -> list[Violation]:
    """Every sample against the position, velocity, acceleration and jerk limits (finite
    differences of the sampled q at the trajectory's period) and the TCP speed limit
    (differences of the sampled TCP positions), and rest at both ends: the arm stands still
    before the first sample and after the last, so the planned speeds there are zero
    (within REST_SPEED_RAD_S) and the differences into and out of rest are within the
    limits too. Returns at most ``max_report`` violations, worst first within each
    quantity; empty when the trajectory is within its limits."""
    lim = limits or traj.limits
    q = np.asarray(traj.q)
    dt = traj.period_s
    M = len(q)
    roundoff = 16 * np.finfo(float).eps * max(1.0, float(np.abs(q).max(initial=0.0)))
    out: list[Violation] = []

    def add(values: np.ndarray, limit: np.ndarray, slack: float, quantity: str, offset: int):
        excess = np.abs(values) - (limit * (1 + REL_TOL) + slack)
        bad = np.argwhere(excess > 0)
        order = np.argsort(-excess[tuple(bad.T)])[:max_report]
        for k in order:
            i, j = int(bad[k][0]), int(bad[k][1])
            s = min(max(i + offset, 0), M - 1)
            out.append(Violation(s, float(traj.t[s]), j, quantity, float(values[i, j]), float(limit[j])))

    # rest at both ends: the planned speeds, and the samples continued by three at rest
    if M:
        for k, name in ((0, "speed at the start"), (M - 1, "speed at the end")):
            for j in np.flatnonzero(np.abs(traj.qd[k]) > REST_SPEED_RAD_S):
                out.append(Violation(k, float(traj.t[k]), int(j), name, float(traj.qd[k][j]), 0.0))
        if M >= 2:
            n = min(M, 3)
            for edge, offset in ((np.concatenate([np.repeat(q[:1], 3, axis=0), q[:n]]), -2),
                                 (np.concatenate([q[M - n:], np.repeat(q[-1:], 3, axis=0)]), M - n + 1)):
                _, a, jk = finite_differences(edge, dt)          # (the velocities: below)
                add(a, lim.qdd_max, roundoff / dt**2, "acceleration", offset)
                add(jk, lim.qddd_max, roundoff / dt**3, "jerk", offset)

    # position: outside [q_min, q_max]
    below = lim.q_min - q
    above = q - lim.q_max
    worst = np.maximum(below, above)
    bad = np.argwhere(worst > 1e-9)
    for i, j in bad[:max_report]:
        out.append(Violation(int(i), float(traj.t[i]), int(j), "position", float(q[i, j]),
                             float(lim.q_min[j] if below[i, j] > 0 else lim.q_max[j])))
    if len(q) >= 2:
        v, a, jk = finite_differences(q, dt)
        add(v, lim.qd_max, roundoff / dt, "velocity", 1)
        if len(a):
            add(a, lim.qdd_max, roundoff / dt**2, "acceleration", 1)
        if len(jk):
            add(jk, lim.qddd_max, roundoff / dt**3, "jerk", 2)
        if np.isfinite(lim.tcp_speed_max):
            P = np.asarray(traj.T_base_tcp)[:, :3, 3]
            speed = np.linalg.norm(np.diff(P, axis=0), axis=1) / dt
            excess = speed - lim.tcp_speed_max * (1 + 1e-3)
            for i in np.argsort(-excess)[:max_report]:
                if excess[i] <= 0:
                    break
                out.append(Violation(int(i) + 1, float(traj.t[i + 1]), -1, "tcp speed", float(speed[i]),
                                     lim.tcp_speed_max))
    seen, unique = set(), []
    for v in out:           # the differences at the ends are checked twice
        if (v.sample, v.joint, v.quantity) not in seen:
            seen.add((v.sample, v.joint, v.quantity))
            unique.append(v)
    return unique[:max_report]
