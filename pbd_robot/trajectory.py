"""From a demonstration to a jerk-limited joint trajectory.

Stages (each a plain function of plain values; :func:`plan` runs them in order):

1. :func:`tcp_poses` — ``T_base_tcp = T_base_cam @ T_cam_tool @ T_tool_tcp`` per sample.
2. :func:`reject_outliers` — poor fit quality, and position/orientation jumps that the
   neighbouring samples do not predict (median over interpolations of sample pairs).
3. :func:`trim_idle` — the still time before the tool starts and after it stops.
4. :func:`smooth_path` — a local cubic fit with Gaussian weights on the actual sample
   times (Savitzky-Golay-like) for positions; the same kind of weights applied in the
   tangent space of SO(3) around each sample for rotations (quaternion components are
   never averaged).
5. The targets. *waypoints*: :func:`find_waypoints` — dwells (tool held within a
   tolerance for a set time) and flagged samples; a dwell's pose is the median position
   and the SO(3) mean rotation of its samples. *continuous*: :func:`collapse_dwells` —
   where the operator held the tool still mid-path the robot stops at the dwell's pose
   and holds; then :func:`decimate` — Douglas-Peucker over position and orientation down
   to the fewest knots within a tolerance (stops kept as knots).
6. IK (``robot.ik_path``) and time parameterisation with ruckig, offline: one
   ``ruckig.Ruckig`` calculation per segment between knots, chained state to state.
   Pass-through velocities and accelerations come from a cubic spline q(t) through the
   knots, timed first by a path-speed profile (forward/backward pass under the joint
   velocity/acceleration and TCP speed limits, :func:`speed_profile`), then stretched
   where the spline itself would exceed a velocity, acceleration or jerk limit
   (:func:`knot_states`); each ruckig segment is at least as long as the spline's, so
   the path is followed, not cut. A joint (PTP) move is ruckig's time-optimal move, or
   where its TCP would be too fast, the straight joint line timed the same way (slowed
   only where the TCP is fast). Samples are taken on the robot's clock
   (t_k = k * period). ``intermediate_positions`` is never used: the community ruckig
   would send those to a web service.
7. Verification: the sampled TCP path (FK of every sample) is compared with the
   reference (the polyline through the smoothed demonstration, or the Cartesian line of
   a linear segment) and the TCP speed with its limit; where either fails, knots are
   added / the path is slowed there and timed again. :func:`check_limits` checks every
   sample by finite differences; a violation is a :class:`PlanError`.
"""

from __future__ import annotations

import hashlib
import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import ruckig
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from .demo import Demonstration, demo_hash
from .errors import InputError, PlanError, UnreachableError
from .geometry import closest_on_polyline, is_rigid, pose_error

DOF = 6
MODES = ("continuous", "waypoints")
SEGMENT_KINDS = ("joint", "linear")


# ---------------------------------------------------------------------------------------
# limits
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Limits:
    """Joint limits (each (6,), SI: rad, rad/s, rad/s^2, rad/s^3) and the TCP speed limit [m/s]
    (``inf``: none)."""

    q_min: np.ndarray
    q_max: np.ndarray
    qd_max: np.ndarray
    qdd_max: np.ndarray
    qddd_max: np.ndarray
    tcp_speed_max: float = math.inf

    @staticmethod
    def from_robot(robot_limits, tcp_speed_max: float = math.inf) -> "Limits":
        """From the robot description's limits (attributes q_min ... qddd_max)."""
        return Limits(*(np.asarray(getattr(robot_limits, n), dtype=np.float64).copy()
                        for n in ("q_min", "q_max", "qd_max", "qdd_max", "qddd_max")),
                      tcp_speed_max=float(tcp_speed_max))

    def scaled(self, speed: float) -> "Limits":
        """Limits for a speed factor 0 < speed <= 1: velocity x speed, acceleration x speed^2,
        jerk x speed^3 (a uniform slow-down of time), TCP speed x speed."""
        if not (0.0 < speed <= 1.0):
            raise InputError(f"speed factor must be in (0, 1], got {speed}")
        return Limits(self.q_min, self.q_max, self.qd_max * speed, self.qdd_max * speed**2,
                      self.qddd_max * speed**3, self.tcp_speed_max * speed)

    def to_dict(self) -> dict:
        return {"q_min_rad": self.q_min.tolist(), "q_max_rad": self.q_max.tolist(),
                "qd_max_rad_s": self.qd_max.tolist(), "qdd_max_rad_s2": self.qdd_max.tolist(),
                "qddd_max_rad_s3": self.qddd_max.tolist(),
                "tcp_speed_max_m_s": None if math.isinf(self.tcp_speed_max) else self.tcp_speed_max}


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
    """

    robot: str
    period_s: float
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    T_base_tcp: np.ndarray
    limits: Limits
    speed: float
    mode: str
    demo_hash: str
    knots: np.ndarray
    segments: tuple[str, ...]
    trajectory_hash: str = ""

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
        if not self.trajectory_hash:
            object.__setattr__(self, "trajectory_hash", trajectory_hash(self))

    @property
    def duration_s(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def __len__(self) -> int:
        return len(self.t)


def trajectory_hash(traj: Trajectory) -> str:
    """SHA-256 (hex) of a trajectory's content (robot, period, samples, limits, speed, mode,
    source demonstration, knots). Exact: JSON keeps every float bit for bit."""
    h = hashlib.sha256(b"pbd-robot.trajectory/1\0")
    h.update(f"{traj.robot}\0{traj.period_s!r}\0{traj.speed!r}\0{traj.mode}\0{traj.demo_hash}\0".encode())
    for a in (traj.t, traj.q, traj.qd, traj.qdd, traj.T_base_tcp):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    lim = traj.limits
    for a in (lim.q_min, lim.q_max, lim.qd_max, lim.qdd_max, lim.qddd_max, [lim.tcp_speed_max]):
        h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
    h.update(np.asarray(traj.knots, dtype="<i8").tobytes())
    h.update(",".join(traj.segments).encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------
# limit check (reusable by other stages)
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Violation:
    sample: int
    t: float         # [s]
    joint: int       # 0..5, or -1 for the TCP
    quantity: str    # "position", "velocity", "acceleration", "jerk", "tcp speed"
    value: float     # SI
    limit: float     # SI

    def __str__(self) -> str:
        unit = {"position": "rad", "velocity": "rad/s", "acceleration": "rad/s^2", "jerk": "rad/s^3",
                "tcp speed": "m/s"}[self.quantity]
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


def check_limits(traj: Trajectory, limits: Limits | None = None, max_report: int = 20) -> list[Violation]:
    """Every sample against the position, velocity, acceleration and jerk limits (finite
    differences of the sampled q at the trajectory's period) and the TCP speed limit
    (differences of the sampled TCP positions). Returns at most ``max_report`` violations,
    worst first within each quantity; empty when the trajectory is within its limits."""
    lim = limits or traj.limits
    q = np.asarray(traj.q)
    dt = traj.period_s
    roundoff = 16 * np.finfo(float).eps * max(1.0, float(np.abs(q).max(initial=0.0)))
    out: list[Violation] = []

    def add(values: np.ndarray, limit: np.ndarray, slack: float, quantity: str, offset: int):
        excess = np.abs(values) - (limit * (1 + REL_TOL) + slack)
        bad = np.argwhere(excess > 0)
        order = np.argsort(-excess[tuple(bad.T)])[:max_report]
        for k in order:
            i, j = int(bad[k][0]), int(bad[k][1])
            out.append(Violation(i + offset, float(traj.t[min(i + offset, len(traj.t) - 1)]), j, quantity,
                                 float(values[i, j]), float(limit[j])))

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
    return out[:max_report]


# ---------------------------------------------------------------------------------------
# path processing
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FilterSettings:
    """Outlier rejection, idle trimming and smoothing of the demonstrated path."""

    min_markers: int = 4                    # fewer markers used: dropped
    max_residual_m: float = 1.0e-3          # pose-fit residual above this: dropped
    max_reproj_px: float = 2.0              # reprojection RMS above this: dropped
    jump_m: float = 3.0e-3                  # off the neighbours by more than this: dropped
    jump_rad: float = math.radians(3.0)
    jump_half_window: int = 4               # neighbours on each side for the jump test
    idle_m: float = 2.0e-3                  # trimming: the tool counts as moving once this far ...
    idle_rad: float = math.radians(2.0)     # ... or turned this much from its first/last pose
    smooth_window_s: float = 0.6            # local polynomial span (time) for positions [s]
    smooth_rot_window_s: float = 1.5        # ... and for orientations [s]
    smooth_order: int = 3


def tcp_poses(demo: Demonstration, T_base_cam: np.ndarray, T_tool_tcp: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 4) T_base_tcp = T_base_cam @ T_cam_tool @ T_tool_tcp for every sample [m]."""
    T_tool_tcp = np.eye(4) if T_tool_tcp is None else np.asarray(T_tool_tcp, dtype=np.float64)
    for name, T in (("T_base_cam", T_base_cam), ("T_tool_tcp", T_tool_tcp)):
        if not is_rigid(T, tol=1e-6):
            raise InputError(f"{name} must be a rigid 4x4 pose")
    return np.asarray(T_base_cam, dtype=np.float64) @ demo.T_cam_tool @ T_tool_tcp


@dataclass(frozen=True)
class OutlierReport:
    kept: np.ndarray           # (N,) bool
    poor_quality: int          # dropped for markers / residual / reprojection
    jumps: int                 # dropped as position/orientation jumps

    @property
    def dropped(self) -> int:
        return int((~self.kept).sum())

    def summary(self) -> str:
        return (f"{self.dropped} of {len(self.kept)} samples dropped "
                f"({self.poor_quality} poor fit quality, {self.jumps} jumps)")


def _neighbour_index(n: int, half: int) -> np.ndarray:
    """(n, 2*half) indices of each sample's neighbours (excluding itself), shifted inwards at the ends."""
    w = min(2 * half + 1, n)
    start = np.clip(np.arange(n) - half, 0, n - w)
    idx = start[:, None] + np.arange(w)
    keep = idx != np.arange(n)[:, None]
    # each row has exactly one self-entry to remove (w <= n)
    return idx[keep].reshape(n, w - 1)


def _jump_offsets(times: np.ndarray, P: np.ndarray, Q: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, how far it is off what its neighbours predict: position (N,) [m] and
    rotation (N,) [rad]. The prediction for sample i from the pair (i-k, i+k), k = 1..3, is
    the interpolation at t_i (position linear, rotation in the tangent space at i); the
    median over the pairs ignores one bad neighbour and is not fooled by fast motion.
    Samples with fewer than two pairs (the ends) use the median offset to their ``half``
    neighbours on each side instead."""
    n = len(times)
    conj = Q * np.array([-1.0, -1.0, -1.0, 1.0])
    idx = np.arange(n)
    dps, drs = [], []
    for k in (1, 2, 3):
        lo, hi = np.clip(idx - k, 0, n - 1), np.clip(idx + k, 0, n - 1)
        ok = (idx - k >= 0) & (idx + k < n)
        tau = ((times - times[lo]) / np.maximum(times[hi] - times[lo], 1e-12))[:, None]
        dp = P[lo] + tau * (P[hi] - P[lo]) - P
        r_lo, r_hi = _qlog(_qmul(conj, Q[lo])), _qlog(_qmul(conj, Q[hi]))
        dr = (1 - tau) * r_lo + tau * r_hi
        dps.append(np.where(ok[:, None], dp, np.nan))
        drs.append(np.where(ok[:, None], dr, np.nan))
    pairs = np.sum(~np.isnan(np.stack(dps)[..., 0]), axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN rows at the ends, handled below
        e_pos = np.linalg.norm(np.nanmedian(np.stack(dps), axis=0), axis=1)
        e_rot = np.linalg.norm(np.nanmedian(np.stack(drs), axis=0), axis=1)
    ends = np.flatnonzero(pairs < 2)
    if len(ends) and n >= 3:
        nb = _neighbour_index(n, half)[ends]
        e_pos[ends] = np.linalg.norm(np.median(P[nb] - P[ends, None, :], axis=1), axis=1)
        rel = _qlog(_qmul(conj[ends][:, None, :], Q[nb]))
        e_rot[ends] = np.linalg.norm(np.median(rel, axis=1), axis=1)
    return e_pos, e_rot


def reject_outliers(demo: Demonstration, T_base_tcp: np.ndarray, settings: FilterSettings = FilterSettings()
                    ) -> OutlierReport:
    """Samples to keep. Dropped: poor quality (markers < min_markers, residual_m or
    reproj_px above the settings), then jumps: a sample farther than jump_m / jump_rad
    from what its neighbours predict (:func:`_jump_offsets`); the test is repeated on the
    remaining samples until nothing changes."""
    good = ((demo.markers >= settings.min_markers) & (demo.residual_m <= settings.max_residual_m)
            & (demo.reproj_px <= settings.max_reproj_px))
    poor = int((~good).sum())
    kept = good.copy()
    quats = Rotation.from_matrix(T_base_tcp[:, :3, :3]).as_quat()
    for _ in range(10):
        idx_kept = np.flatnonzero(kept)
        if len(idx_kept) < 3:
            break
        e_pos, e_rot = _jump_offsets(demo.times[idx_kept], T_base_tcp[idx_kept, :3, 3], quats[idx_kept],
                                     settings.jump_half_window)
        jump = (e_pos > settings.jump_m) | (e_rot > settings.jump_rad)
        if not jump.any():
            break
        # drop the worst first when jumps are side by side: a neighbour of a big outlier
        # can look off too; it is tested again without it
        worst = jump & (np.maximum(e_pos / settings.jump_m, e_rot / settings.jump_rad)
                        >= 0.5 * np.max(np.maximum(e_pos / settings.jump_m, e_rot / settings.jump_rad)[jump]))
        kept[idx_kept[worst]] = False
    return OutlierReport(kept=kept, poor_quality=poor, jumps=int(good.sum() - kept.sum()))


def trim_idle(times: np.ndarray, T: np.ndarray, settings: FilterSettings = FilterSettings()) -> slice:
    """The slice of samples from the last still sample before the tool first leaves its
    start pose (by idle_m / idle_rad) to the first still sample after it last arrives at
    its end pose. T : (N, 4, 4) poses (smoothed, any frame)."""
    n = len(times)
    if n < 3:
        return slice(0, n)

    def moved(ref: int) -> np.ndarray:
        d = np.linalg.norm(T[:, :3, 3] - T[ref, :3, 3], axis=1)
        c = (np.einsum("nij,ij->n", T[:, :3, :3], T[ref, :3, :3]) - 1.0) / 2.0
        return (d > settings.idle_m) | (np.arccos(np.clip(c, -1, 1)) > settings.idle_rad)

    away_from_start = np.flatnonzero(moved(0))
    if not len(away_from_start):
        return slice(0, n)            # never moved: nothing to trim (caller decides)
    first = max(int(away_from_start[0]) - 1, 0)
    away_from_end = np.flatnonzero(moved(n - 1))
    last = min(int(away_from_end[-1]) + 1, n - 1)
    return slice(first, last + 1)


def local_poly_weights(times: np.ndarray, window_s: float, order: int, max_points: int = 1001
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Weights of a local polynomial fit on non-uniform times (a Savitzky-Golay filter with
    Gaussian instead of box weights, sigma = window_s / 6: far better stop-band for tremor).

    For sample i the window is the samples within about ``window_s`` centred on it
    (shifted inwards at the ends), every ``stride``-th one so that at most ``max_points``
    are used; the weighted least-squares polynomial of ``order`` is evaluated at t_i.
    Returns idx (N, W) sample indices and w (N, W) weights: smoothed x_i = sum_k w[i, k]
    x[idx[i, k]] (each row sums to 1).
    """
    n = len(times)
    dt = float(np.median(np.diff(times))) if n > 1 else 1.0
    half = max(int(round(window_s / dt / 2)), 1)
    span = min(2 * half + 1, n if n % 2 else n - 1)
    if span < 3:
        return np.arange(n)[:, None], np.ones((n, 1))
    half = span // 2
    stride = max(1, int(math.ceil(span / max_points)))
    offsets = np.arange(-half, half + 1, stride)
    if offsets[-1] != half:
        offsets = np.append(offsets, half)
    order = min(order, len(offsets) - 2)
    start = np.clip(np.arange(n) - half, 0, n - span)
    idx = (start + half)[:, None] + offsets
    d = times[idx] - times[:, None]
    scale = np.maximum(np.abs(d).max(axis=1, keepdims=True), 1e-12)
    V = (d / scale)[..., None] ** np.arange(order + 1)                 # (N, W, P)
    k = np.exp(-0.5 * (d / (window_s / 6.0)) ** 2) * stride            # (N, W) Gaussian weights
    # near the ends the window is one-sided: a straight line there (a cubic extrapolated to
    # the edge would amplify the noise several times)
    near = max(half // 3, 1)            # within one kernel sigma of an end
    edge = (np.arange(n) < near) | (np.arange(n) > n - 1 - near)
    V[edge, :, 2:] = 0.0
    A = np.einsum("nwp,nw,nwq->npq", V, k, V)
    A[edge, 2:, 2:] += np.eye(order - 1) if order >= 2 else 0.0
    e0 = np.zeros(order + 1)
    e0[0] = 1.0
    x = np.linalg.solve(A, np.broadcast_to(e0, (n, order + 1))[..., None])[..., 0]
    w = np.einsum("nwp,np->nw", V, x) * k
    return idx, w


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (..., 4), scalar last (x, y, z, w)."""
    x1, y1, z1, w1 = np.moveaxis(p, -1, 0)
    x2, y2, z2, w2 = np.moveaxis(q, -1, 0)
    return np.stack([w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
                     w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2], axis=-1)


def _qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) [rad] of unit quaternions (..., 4) (the shorter way round)."""
    q = np.where(q[..., 3:4] < 0, -q, q)
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    return v * np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)


def _qexp(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of rotation vectors (..., 3) [rad]."""
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    k = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-300), 0.5)
    return np.concatenate([r * k, np.cos(half)], axis=-1)


def smooth_path(times: np.ndarray, T: np.ndarray, window_s: float = 0.6, order: int = 3,
                rot_window_s: float | None = None, iterations: int = 2) -> np.ndarray:
    """Smoothed poses (N, 4, 4): positions by a local polynomial in time (span window_s);
    rotations by the weights of a span rot_window_s (default: window_s) applied to the
    rotation vectors log(R_ref^T R_k) around a reference R_ref (first the sample itself,
    then the previous estimate), i.e. a weighted local fit in the tangent space of SO(3)
    (quaternion components are never averaged)."""
    idx, w = local_poly_weights(times, window_s, order)
    out = np.repeat(np.eye(4)[None], len(times), axis=0)
    out[:, :3, 3] = np.einsum("nk,nkd->nd", w, T[idx, :3, 3])
    if rot_window_s is not None and rot_window_s != window_s:
        idx, w = local_poly_weights(times, rot_window_s, order)
    Q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    ref = Q
    for _ in range(iterations):
        inv = ref * np.array([-1.0, -1.0, -1.0, 1.0])
        rel = _qlog(_qmul(inv[:, None, :], Q[idx]))                      # (N, W, 3) in the tangent space at ref
        ref = _qmul(ref, _qexp(np.einsum("nk,nkd->nd", w, rel)))
        ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    out[:, :3, :3] = Rotation.from_quat(ref).as_matrix()
    return out


@dataclass(frozen=True)
class WaypointSettings:
    dwell_s: float = 0.5                    # held still at least this long: a waypoint
    dwell_m: float = 1.5e-3                 # ... within this distance
    dwell_rad: float = math.radians(2.0)    # ... and this angle of the dwell's first pose
    trim_fraction: float = 0.2              # dwell ends left out of the robust mean (each side)


@dataclass(frozen=True)
class Waypoint:
    T_base_tcp: np.ndarray    # (4, 4) [m]
    first: int                # index range (into the path's samples) it was taken from
    last: int
    t_s: float                # time of the waypoint's middle [s]
    kind: str                 # "dwell" or "flag"


def _still_run_end(P: np.ndarray, R: np.ndarray, i: int, tol_m: float, tol_rad: float) -> int:
    """Last index j >= i such that samples i..j stay within tol of sample i."""
    n, width = len(P), 32
    while True:       # look at a growing window: a still run is short next to the path
        end = min(i + width, n)
        d = np.linalg.norm(P[i:end] - P[i], axis=1)
        c = (np.einsum("nij,ij->n", R[i:end], R[i]) - 1.0) / 2.0
        out = (d > tol_m) | (np.arccos(np.clip(c, -1, 1)) > tol_rad)
        if out.any():
            return i + int(np.argmax(out)) - 1
        if end == n:
            return n - 1
        width *= 2


def find_waypoints(times: np.ndarray, T_smooth: np.ndarray, T_raw: np.ndarray, flags: np.ndarray,
                   settings: WaypointSettings = WaypointSettings()) -> list[Waypoint]:
    """Waypoints: dwells found on the smoothed poses T_smooth (N, 4, 4), and flagged
    samples outside a dwell. A dwell's pose is the robust mean of the raw (outlier-free,
    unsmoothed) poses T_raw over its middle part: median position, SO(3) mean rotation
    (scipy ``Rotation.mean``). A flagged sample's pose is the smoothed one."""
    n = len(times)
    P, R = T_smooth[:, :3, 3], T_smooth[:, :3, :3]
    runs: list[list[int]] = []
    i = 0
    while i < n:
        j = _still_run_end(P, R, i, settings.dwell_m, settings.dwell_rad)
        if times[j] - times[i] >= settings.dwell_s:
            # a dwell entered while still creeping can break into two runs: join runs that
            # follow each other and whose poses agree within the tolerance
            if runs and runs[-1][1] == i - 1:
                a = runs[-1][0]
                d = np.linalg.norm(P[a:j + 1] - np.median(P[a:j + 1], axis=0), axis=1).max()
                if d <= settings.dwell_m:
                    runs[-1][1] = j
                    i = j + 1
                    continue
            runs.append([i, j])
            i = j + 1
        else:
            i += 1
    out: list[Waypoint] = []
    in_dwell = np.zeros(n, dtype=bool)
    for i, j in runs:
        cut = int(round((j - i + 1) * settings.trim_fraction))
        sel = slice(i + cut, j - cut + 1)
        T = np.eye(4)
        T[:3, 3] = np.median(T_raw[sel, :3, 3], axis=0)
        T[:3, :3] = Rotation.from_matrix(T_raw[sel, :3, :3]).mean().as_matrix()
        out.append(Waypoint(T, i, j, float(0.5 * (times[i] + times[j])), "dwell"))
        in_dwell[i:j + 1] = True
    for k in np.flatnonzero(flags & ~in_dwell):
        out.append(Waypoint(T_smooth[k].copy(), int(k), int(k), float(times[k]), "flag"))
    out.sort(key=lambda w: w.first)
    return out


def collapse_dwells(times: np.ndarray, T_smooth: np.ndarray, T_raw: np.ndarray,
                    settings: WaypointSettings = WaypointSettings()):
    """A path's dwells (as :func:`find_waypoints` finds them) collapsed to one sample each,
    at the dwell's robust mean pose: where the operator held the tool still, the robot is
    to stop, not pass by. Only dwells with motion before and after count: the path goes
    more than twice the dwell tolerance away from the dwell on both sides, and no other
    still stretch follows it back to back (the tool creeping, as at the start and end of a
    slow move, gives such chains).

    Returns (times (R,), T (R, 4, 4), index (R,) of each sample in the input, stops (S,)
    the collapsed samples' indices, dwell_s (S,) how long each dwell lasted [s]); the
    times after a dwell are moved earlier by its duration (the dwell becomes a hold).
    """
    n = len(times)
    found = find_waypoints(times, T_smooth, T_raw, np.zeros(n, dtype=bool), settings)
    bounds = [(-2, -2)] + [(w.first, w.last) for w in found] + [(n + 1, n + 1)]
    P = T_smooth[:, :3, 3]

    def moves_away(sel: slice, w: Waypoint) -> bool:
        return float(np.linalg.norm(P[sel] - w.T_base_tcp[:3, 3], axis=1).max(initial=0.0)) > 2 * settings.dwell_m

    dwells = [w for k, w in enumerate(found, start=1)
              if bounds[k - 1][1] + 1 < w.first and w.last + 1 < bounds[k + 1][0]
              and moves_away(slice(0, w.first), w) and moves_away(slice(w.last + 1, n), w)]
    keep = np.ones(n, dtype=bool)
    T = T_smooth.copy()
    t = np.asarray(times, dtype=np.float64).copy()
    for w in dwells:
        keep[w.first + 1:w.last + 1] = False
        T[w.first] = w.T_base_tcp
        t[w.last + 1:] -= times[w.last] - times[w.first]
    index = np.flatnonzero(keep)
    stops = np.searchsorted(index, [w.first for w in dwells]).astype(int)
    dwell_s = np.array([times[w.last] - times[w.first] for w in dwells])
    return t[index], T[index], index, stops, dwell_s


def decimate(T: np.ndarray, tol_m: float, tol_rad: float, max_step_m: float = math.inf,
             max_step_rad: float = math.inf, keep: Sequence[int] = ()) -> np.ndarray:
    """Douglas-Peucker over position and orientation: the fewest knots (sorted indices into
    T (N, 4, 4), ends and ``keep`` included) such that every sample lies within tol_m of
    the chord between its neighbouring knots and within tol_rad of the slerp between their
    rotations (at the chord parameter of its projection), and no two consecutive knots
    are more than max_step_m / max_step_rad apart."""
    n = len(T)
    inner = sorted({int(k) for k in keep if 0 < int(k) < n - 1})
    if inner:
        bounds = [0, *inner, n - 1]
        return np.unique(np.concatenate([a + decimate(T[a:b + 1], tol_m, tol_rad, max_step_m, max_step_rad)
                                         for a, b in zip(bounds[:-1], bounds[1:])]))
    if n <= 2:
        return np.arange(n)
    P = T[:, :3, 3]
    R = Rotation.from_matrix(T[:, :3, :3])
    keep = np.zeros(n, dtype=bool)
    keep[[0, n - 1]] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        k = np.arange(i + 1, j)
        chord = P[j] - P[i]
        L2 = float(chord @ chord)
        tau = np.clip(((P[k] - P[i]) @ chord) / L2, 0, 1) if L2 > 0 else np.linspace(0, 1, len(k) + 2)[1:-1]
        e_pos = np.linalg.norm(P[i] + tau[:, None] * chord - P[k], axis=1)
        rv = (R[i].inv() * R[j]).as_rotvec()
        interp = R[i] * Rotation.from_rotvec(tau[:, None] * rv)
        e_rot = (interp.inv() * R[k]).magnitude()
        err = np.maximum(e_pos / tol_m, e_rot / tol_rad)
        too_long = math.sqrt(L2) > max_step_m or np.linalg.norm(rv) > max_step_rad
        worst = int(np.argmax(err))
        if err[worst] > 1.0 or too_long:
            m = int(k[worst]) if err[worst] > 1.0 else (i + j) // 2
            keep[m] = True
            stack += [(i, m), (m, j)]
    return np.flatnonzero(keep)


# ---------------------------------------------------------------------------------------
# time parameterisation with ruckig
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Timed:
    """Samples of a timed joint path that starts and ends at rest: q, qd, qdd (M, 6) at
    t[k] = k * period; knot (K,) the sample nearest each knot (exact for the first and the
    last); knot_t (K,) the knot times [s]."""
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    knot: np.ndarray
    knot_t: np.ndarray


# Fractions of the limits the knot states are planned for; ruckig enforces the full limits
# between knots (the remainder absorbs the difference between its profiles and the spline).
PROFILE_VELOCITY = 0.95
PROFILE_ACCELERATION = 0.9
PROFILE_JERK = 0.85
PROFILE_CENTRIPETAL = 0.9
PROFILE_TCP = 0.95
STRETCH_HALF = 1        # knot_states: stretch +-1 segment around a violation ...
STRETCH_POW = 0.5       # ... by the square root of the needed factor per iteration


def _ruckig_input(limits: Limits) -> ruckig.InputParameter:
    inp = ruckig.InputParameter(DOF)
    inp.max_velocity = limits.qd_max.tolist()
    inp.max_acceleration = limits.qdd_max.tolist()
    inp.max_jerk = limits.qddd_max.tolist()
    inp.min_position = limits.q_min.tolist()
    inp.max_position = limits.q_max.tolist()
    # intermediate_positions is deliberately never set (see module docstring)
    return inp


def _segment(otg, inp, state0, state1, min_duration: float | None, what: str) -> ruckig.Trajectory:
    """One ruckig offline calculation from state0 = (q, qd, qdd) to state1 (each (6,) SI);
    at least ``min_duration`` [s] long. If that duration falls in a range the boundary
    states cannot meet (ruckig then picks a much longer profile), the time-optimal
    profile is taken instead (the path check downstream judges it)."""
    inp.current_position, inp.current_velocity, inp.current_acceleration = (list(map(float, x)) for x in state0)
    inp.target_position, inp.target_velocity, inp.target_acceleration = (list(map(float, x)) for x in state1)
    tr = ruckig.Trajectory(DOF)
    for md in ((min_duration, None) if min_duration else (None,)):
        inp.minimum_duration = md
        try:
            result = otg.calculate(inp, tr)
        except (RuntimeError, ValueError):  # invalid input (some bindings cannot name the code)
            result = None
        if result is None or int(result.value if hasattr(result, "value") else result) < 0:
            try:
                inp.validate(False, True)
                reason = f"ruckig result {result}"
            except (RuntimeError, ValueError) as e:
                reason = str(e).strip().splitlines()[0]
            raise PlanError(f"{what}: ruckig cannot time this segment ({reason})")
        if md is None or tr.duration <= 1.5 * max(md, max(tr.independent_min_durations)) + 1e-3:
            return tr
    return tr


def _sample_chain(chain: Sequence[tuple[float, ruckig.Trajectory]], period_s: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample segments (start time [s], ruckig trajectory) that follow each other on the
    grid t_k = k * period_s, up to the first grid time at or after the end; the samples
    after the end hold the final state (at rest)."""
    t_end = chain[-1][0] + chain[-1][1].duration
    n = int(math.ceil(t_end / period_s - 1e-9)) + 1
    t = np.arange(n) * period_s
    starts = np.array([c[0] for c in chain])
    seg = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(chain) - 1)
    Q = np.empty((n, DOF)); QD = np.empty((n, DOF)); QDD = np.empty((n, DOF))
    for k in range(n):
        t0, tr = chain[seg[k]]
        p, v, a = tr.at_time(min(t[k] - t0, tr.duration))
        Q[k], QD[k], QDD[k] = p, v, a
    return Q, QD, QDD


def _knot_times(x: np.ndarray, ds: np.ndarray) -> np.ndarray:
    """Knot times (K,) [s] of squared path speeds x (K,) over segment lengths ds (K-1,)."""
    mean_speed = 0.5 * (np.sqrt(np.maximum(x[:-1], 0)) + np.sqrt(np.maximum(x[1:], 0)))
    return np.concatenate([[0.0], np.cumsum(ds / np.maximum(mean_speed, 1e-9))])


def _ease(x: np.ndarray, ds: np.ndarray, window_s: float) -> np.ndarray:
    """Smooth a squared-speed profile x (K,) in time so that the path acceleration changes
    gradually (time for the jerk limit to act): a moving minimum then a moving (time-
    weighted) mean over +-window_s/2. Never above x anywhere: every value averaged at a
    knot is a minimum over a window that contains that knot."""
    K = len(x)
    if K < 4 or window_s <= 0:
        return x
    t = _knot_times(x, ds)
    near = np.abs(t[:, None] - t[None, :]) <= window_s / 2
    inner = np.where(near[:, 1:-1], x[None, 1:-1], np.inf).min(axis=1)    # moving minimum, ends excluded
    x_min = np.concatenate([[0.0], inner[1:-1], [0.0]])
    w = np.gradient(t)
    out = (near * w[None, :] * x_min[None, :]).sum(axis=1) / (near * w[None, :]).sum(axis=1)
    out = np.minimum(out, x)
    out[0] = out[-1] = 0.0
    return out


def speed_profile(q: np.ndarray, P: np.ndarray | None, limits: Limits, speed_scale: np.ndarray | None = None,
                  full: bool = False):
    """Knot times (K,) [s] of a first path-speed profile for knots q (K, 6), at rest at both ends.

    A spline q(s) over the cumulative joint-space chord length s gives tangents q'(s) and
    curvatures q''(s); the squared path speed x = sdot^2 is bounded per knot by the joint
    velocity limits, the TCP speed limit (|p'(s)|, P (K, 3) TCP positions [m]) and a
    centripetal share of the acceleration limits, then by a forward and a backward pass
    under the acceleration limits (x_{i+1} <= x_i + 2 ds u_max). ``speed_scale`` (K,)
    multiplies sdot per knot (used to slow down where a check failed).
    """
    K = len(q)
    ds = np.linalg.norm(np.diff(q, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    if K == 2:
        d1 = np.stack([(q[1] - q[0]) / s[1]] * 2)
        d2 = np.zeros((2, DOF))
        p1 = None if P is None else np.stack([(P[1] - P[0]) / s[1]] * 2)
    else:
        bc = "not-a-knot" if K >= 4 else "natural"
        spline = CubicSpline(s, q, bc_type=bc)
        d1, d2 = spline(s, 1), spline(s, 2)
        p1 = None if P is None else CubicSpline(s, P, bc_type=bc)(s, 1)
    vmax = PROFILE_VELOCITY * limits.qd_max
    amax = PROFILE_ACCELERATION * limits.qdd_max
    with np.errstate(divide="ignore", invalid="ignore"):
        x_max = np.min(np.where(np.abs(d1) > 1e-12, (vmax / np.abs(d1)) ** 2, np.inf), axis=1)
        x_max = np.minimum(x_max, np.min(np.where(np.abs(d2) > 1e-12,
                                                  PROFILE_CENTRIPETAL * limits.qdd_max / np.abs(d2), np.inf), axis=1))
        if p1 is not None and np.isfinite(limits.tcp_speed_max):
            x_max = np.minimum(x_max, (PROFILE_TCP * limits.tcp_speed_max
                                       / np.maximum(np.linalg.norm(p1, axis=1), 1e-12)) ** 2)
    if speed_scale is not None:
        x_max = x_max * speed_scale**2
    x_max[0] = x_max[-1] = 0.0

    def u_range(i: int, x: float) -> tuple[float, float]:
        a1, a2 = d1[i], d2[i]
        ok = np.abs(a1) > 1e-12
        lo_b = (-amax[ok] - a2[ok] * x) / a1[ok]
        hi_b = (amax[ok] - a2[ok] * x) / a1[ok]
        lo = np.where(a1[ok] > 0, lo_b, hi_b)
        hi = np.where(a1[ok] > 0, hi_b, lo_b)
        return (float(lo.max()) if len(lo) else -np.inf), (float(hi.min()) if len(hi) else np.inf)

    x = x_max.copy()
    for i in range(K - 1):                      # forward: how fast can we get
        hi = u_range(i, x[i])[1]
        x[i + 1] = min(x[i + 1], max(x[i] + 2 * ds[i] * max(hi, 0.0), 0.0))
    for i in range(K - 2, -1, -1):              # backward: how fast may we be to stop in time
        lo = u_range(i + 1, x[i + 1])[0]
        x[i] = min(x[i], max(x[i + 1] - 2 * ds[i] * min(lo, 0.0), 0.0))
    x = _ease(x, ds, float(np.max(limits.qdd_max / limits.qddd_max)))
    if full:
        return x, s, d1, d2
    return _knot_times(x, ds)


def knot_states(q: np.ndarray, t: np.ndarray, limits: Limits, P: np.ndarray | None = None,
                max_iterations: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pass-through states of knots q (K, 6) from a cubic spline q(t) in time, at rest at
    both ends (clamped), whose segment times are stretched until the spline itself is
    within the (planning shares of the) velocity, acceleration and jerk limits and the
    TCP chord speed (P (K, 3) [m]) is within the TCP limit. A cubic segment has constant
    jerk, so the spline is a jerk-limited motion ruckig can reproduce segment by segment.

    t : (K,) initial knot times [s], increasing. Returns (t (K,), qd (K, 6), qdd (K, 6)).
    """
    K = len(q)
    T = np.maximum(np.diff(t), 1e-4)
    vmax = PROFILE_VELOCITY * limits.qd_max
    amax = PROFILE_ACCELERATION * limits.qdd_max
    jmax = PROFILE_JERK * limits.qddd_max
    chord = None if P is None or not np.isfinite(limits.tcp_speed_max) else np.linalg.norm(np.diff(P, axis=0), axis=1)
    frac = np.linspace(0.0, 1.0, 6)[1:-1]
    for _ in range(max_iterations):
        t = np.concatenate([[0.0], np.cumsum(T)])
        sp = CubicSpline(t, q, bc_type="clamped")
        jerk = 6.0 * np.abs(sp.c[0])                                      # (K-1, 6) constant per segment
        acc = np.abs(sp(t, 2))
        acc_seg = np.maximum(acc[:-1], acc[1:])                           # linear within a segment
        tv = (t[:-1, None] + T[:, None] * frac[None, :]).ravel()
        vel_seg = np.abs(sp(tv, 1)).reshape(K - 1, len(frac), DOF).max(axis=1)
        vel_seg = np.maximum(vel_seg, np.maximum(np.abs(sp(t, 1))[:-1], np.abs(sp(t, 1))[1:]))
        factor = np.maximum.reduce([np.ones(K - 1), (vel_seg / vmax).max(axis=1),
                                    np.sqrt((acc_seg / amax).max(axis=1)), np.cbrt((jerk / jmax).max(axis=1))])
        if chord is not None:
            factor = np.maximum(factor, chord / T / (PROFILE_TCP * limits.tcp_speed_max))
        if factor.max() <= 1.0 + 1e-6:
            break
        # a local stretch makes the spline ring at its neighbours: stretch a smooth region
        # (moving maximum then moving mean over +-STRETCH_HALF segments)
        h = STRETCH_HALF
        f = np.minimum(factor, 3.0) ** STRETCH_POW
        if h:
            win = np.lib.stride_tricks.sliding_window_view(np.pad(f, h, mode="edge"), 2 * h + 1)
            f = np.lib.stride_tricks.sliding_window_view(np.pad(win.max(axis=1), h, mode="edge"), 2 * h + 1).mean(axis=1)
        T = T * np.maximum(f, 1.0 + 1e-3 * (factor > 1.0 + 1e-6))
    else:
        pass  # the last spline is still used; ruckig enforces the limits, the checks judge the result
    qd, qdd = sp(t, 1), sp(t, 2)
    qd[[0, -1]] = 0.0
    qdd[[0, -1]] = 0.0
    return t, qd, qdd


def time_path(q: np.ndarray, limits: Limits, period_s: float, P: np.ndarray | None = None, *,
              speed_scale: np.ndarray | None = None, min_durations: np.ndarray | None = None,
              stops: Sequence[int] = (), holds_s: Sequence[float] = (), what: str = "path") -> Timed:
    """Time knots q (K, 6) that the robot passes through without stopping (at rest at the
    first and last, and at the knots ``stops``). Pass-through states from
    :func:`speed_profile` and :func:`knot_states`; then one ruckig calculation per segment
    from the state reached to the next knot's state, at least as long as the spline's
    segment (so the knots' velocities shape the path instead of a shortcut), sampled at
    period_s.

    P : (K, 3) TCP positions of the knots [m] (for the TCP speed limit), optional.
    min_durations : (K-1,) lower bounds on the segment durations [s] (demonstrated timing).
    stops, holds_s : (S,) inner knot indices where the robot comes to rest, and how long it
        stays there [s] (rounded up to whole periods).
    """
    q = np.asarray(q, dtype=np.float64)
    if len(q) < 2:
        raise PlanError(f"{what}: a path needs at least two knots")
    if len(stops):
        bounds = [0, *(int(k) for k in stops), len(q) - 1]
        if any(b <= a for a, b in zip(bounds[:-1], bounds[1:])) or len(holds_s) != len(stops):
            raise ValueError(f"stops must be increasing inner knot indices with one hold each, got {list(stops)}")
        parts = []
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            part = time_path(q[a:b + 1], limits, period_s, None if P is None else P[a:b + 1],
                             speed_scale=None if speed_scale is None else speed_scale[a:b + 1],
                             min_durations=None if min_durations is None else min_durations[a:b],
                             what=what)
            if i < len(stops):       # rest there: repeat the last sample (at rest)
                n_hold = int(math.ceil(holds_s[i] / period_s - 1e-9))
                part = Timed(np.concatenate([part.q, np.repeat(part.q[-1:], n_hold, 0)]),
                             np.concatenate([part.qd, np.zeros((n_hold, DOF))]),
                             np.concatenate([part.qdd, np.zeros((n_hold, DOF))]), part.knot, part.knot_t)
            parts.append(part)
        return concatenate(parts, period_s)
    if len(q) == 2:
        md = None if min_durations is None else float(min_durations[0])
        return time_ptp(q[0], q[1], limits, period_s, min_duration=md, what=what)
    t0 = speed_profile(q, P, limits, speed_scale)
    if min_durations is not None:
        t0 = np.concatenate([[0.0], np.cumsum(np.maximum(np.diff(t0), min_durations))])
    t_spl, qd_k, qdd_k = knot_states(q, t0, limits, P)
    T_spl = np.diff(t_spl)
    otg = ruckig.Ruckig(DOF)
    inp = _ruckig_input(limits)
    chain: list[tuple[float, ruckig.Trajectory]] = []
    knot_t = [0.0]
    state = (q[0], np.zeros(DOF), np.zeros(DOF))
    for i in range(len(q) - 1):
        target = (q[i + 1], qd_k[i + 1], qdd_k[i + 1])
        tr = _segment(otg, inp, state, target, float(T_spl[i]), f"{what}, segment {i}")
        chain.append((knot_t[-1], tr))
        # the next segment starts from the state this one reached, so the chain is C2 exactly
        state = tuple(np.asarray(x) for x in tr.at_time(tr.duration))
        knot_t.append(knot_t[-1] + tr.duration)
    Q, QD, QDD = _sample_chain(chain, period_s)
    knot_t = np.asarray(knot_t)
    knot = np.minimum(np.round(knot_t / period_s).astype(int), len(Q) - 1)
    knot[-1] = len(Q) - 1
    return Timed(Q, QD, QDD, knot, knot_t)


def time_ptp(q0: np.ndarray, q1: np.ndarray, limits: Limits, period_s: float, *,
             min_duration: float | None = None, what: str = "move") -> Timed:
    """A rest-to-rest joint move q0 -> q1 (each (6,) [rad]), time-optimal under the limits
    (ruckig, all joints arriving together), or at least ``min_duration`` [s] long."""
    otg = ruckig.Ruckig(DOF)
    inp = _ruckig_input(limits)
    zero = np.zeros(DOF)
    tr = _segment(otg, inp, (q0, zero, zero), (q1, zero, zero), min_duration, what)
    Q, QD, QDD = _sample_chain([(0.0, tr)], period_s)
    return Timed(Q, QD, QDD, np.array([0, len(Q) - 1]), np.array([0.0, tr.duration]))


def concatenate(parts: Sequence[Timed], period_s: float) -> Timed:
    """Join timed pieces that each start where the previous one ends, at rest (a piece
    may hold its last knot's state for some samples after it)."""
    Q, QD, QDD = [parts[0].q[:1]], [parts[0].qd[:1]], [parts[0].qdd[:1]]
    knots, knot_t = [0], [0.0]
    offset = 0
    for p in parts:
        Q.append(p.q[1:]); QD.append(p.qd[1:]); QDD.append(p.qdd[1:])
        knots += list(offset + p.knot[1:])
        knot_t += list(offset * period_s + p.knot_t[1:])
        offset += len(p.q) - 1
    return Timed(np.concatenate(Q), np.concatenate(QD), np.concatenate(QDD), np.asarray(knots), np.asarray(knot_t))


# ---------------------------------------------------------------------------------------
# planning: request -> result
# ---------------------------------------------------------------------------------------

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
    :meth:`Limits.scaled`); ``tcp_speed_max_m_s`` caps the TCP speed before that scaling.
    ``keep_timing``: segments take at least as long as demonstrated (divided by speed).
    ``q_seed`` (6,) [rad]: the robot's configuration to start the IK from (default: home)."""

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


@dataclass(frozen=True, eq=False)
class PlanResult:
    """A planned trajectory with the figures to judge it.

    peak_qd / qd_limit : (6,) largest |joint speed| and the limit used [rad/s]
    worst_deviation_m / _rad : TCP distance from the reference path (continuous: the
        smoothed demonstration; linear segments: the line) [m], and orientation error [rad]
    waypoint_errors : (W, 2) position [m] and rotation [rad] error at each waypoint
    stage_s : wall time per stage [s]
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
        lines.append("time per stage: " + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in self.stage_s.items()))
        lines += list(self.notes)
        return "\n".join(lines)


def _fk_many(robot, Q: np.ndarray) -> np.ndarray:
    """(M, 4, 4) T_base_tcp for joints Q (M, 6)."""
    return np.stack([robot.fk_tcp(q) for q in Q])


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


POSE_METRIC_M_PER_RAD = 0.02   # matching poses, a radian of rotation counts as 20 mm (1 deg ~ 0.35 mm)


def _rotation_deviation(P: np.ndarray, R: Rotation, ref_P: np.ndarray, ref_R: Rotation) -> float:
    """Largest orientation error [rad] of poses (P (n, 3), R) against a reference path
    (ref_P (m, 3), ref_R): at the closest reference pose in position and rotation together
    (rotation as a rotation vector from the first reference pose, weighted by
    POSE_METRIC_M_PER_RAD, so that where the tool turns in place the comparison still finds
    its place), slerped between the two reference poses around it."""
    frame = ref_R[0].inv()
    X = np.hstack([P, POSE_METRIC_M_PER_RAD * (frame * R).as_rotvec()])
    V = np.hstack([ref_P, POSE_METRIC_M_PER_RAD * (frame * ref_R).as_rotvec()])
    _, seg, tau = closest_on_polyline(X, V)
    nxt = np.minimum(seg + 1, len(ref_P) - 1)
    R_ref = ref_R[seg] * Rotation.from_rotvec(tau[:, None] * (ref_R[seg].inv() * ref_R[nxt]).as_rotvec())
    return float((R_ref.inv() * R).magnitude().max())


def _plan_path_leg(robot, ref_T: np.ndarray, ref_t: np.ndarray | None, knots: np.ndarray, q_start: np.ndarray,
                   limits: Limits, period_s: float, settings: PathSettings, min_speed_time: float | None,
                   where: Callable[[int], str], what: str, stops: np.ndarray = np.zeros(0, dtype=int),
                   holds_s: np.ndarray = np.zeros(0)) -> _PathLeg:
    """Knots on a reference path ref_T (R, 4, 4): IK, time, check the TCP path against the
    reference and the TCP speed; add knots / slow down where needed; repeat. ``stops``
    (indices into the reference, each one of the knots): the robot rests there for
    ``holds_s``."""
    ik = robot.ik_path(ref_T[knots], q_start)
    if not ik.report.ok:
        raise PlanError(f"{what}: part of the path cannot be reached, refusing to plan: "
                        + _describe_unreachable(ik.report, lambda i: where(int(knots[i]))))
    q_knots = ik.q
    knots = np.asarray(knots)
    scale = np.ones(len(knots))
    ref_P = ref_T[:, :3, 3]
    ref_R = Rotation.from_matrix(ref_T[:, :3, :3])
    for attempt in range(settings.max_refinements + 1):
        min_dur = None
        if ref_t is not None and min_speed_time is not None:
            min_dur = np.diff(ref_t[knots]) / min_speed_time
        timed = time_path(q_knots, limits, period_s, ref_P[knots], speed_scale=scale, min_durations=min_dur,
                          stops=np.searchsorted(knots, stops), holds_s=holds_s, what=what)
        T_traj = _fk_many(robot, timed.q)
        P = T_traj[:, :3, 3]
        R_traj = Rotation.from_matrix(T_traj[:, :3, :3])
        dev, rot_dev = np.zeros(len(knots) - 1), np.zeros(len(knots) - 1)
        for i in range(len(knots) - 1):
            a, b = timed.knot[i], timed.knot[i + 1]
            lo, hi = max(int(knots[i]) - 1, 0), min(int(knots[i + 1]) + 1, len(ref_P) - 1)
            dev[i] = closest_on_polyline(P[a:b + 1], ref_P[lo:hi + 1])[0].max()
            rot_dev[i] = _rotation_deviation(P[a:b + 1], R_traj[a:b + 1], ref_P[lo:hi + 1], ref_R[lo:hi + 1])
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
    return _PathLeg(timed, q_knots, knots, float(dev.max(initial=0.0)), float(rot_dev.max(initial=0.0)), ik.report)


PTP_KNOT_STEP_RAD = 0.02   # knot spacing along a joint line timed as a path (largest joint) [rad]


def _tcp_too_fast(robot, timed: Timed, limits: Limits, period_s: float) -> np.ndarray:
    """(M-1,) True where the sampled TCP speed exceeds the limit."""
    P = _fk_many(robot, timed.q)[:, :3, 3]
    return np.linalg.norm(np.diff(P, axis=0), axis=1) / period_s > limits.tcp_speed_max * (1 + 1e-4)


def _ptp_slowed_uniformly(robot, q0, q1, limits: Limits, period_s: float, min_duration: float | None,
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
        lim = Limits(limits.q_min, limits.q_max, limits.qd_max * f, limits.qdd_max * f**2,
                     limits.qddd_max * f**3, limits.tcp_speed_max)
    raise PlanError(f"{what}: cannot keep the TCP speed limit {limits.tcp_speed_max * 1e3:.0f} mm/s")


def _ptp_line_as_path(robot, q0, q1, limits: Limits, period_s: float, min_duration: float | None,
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


def _plan_ptp(robot, q0, q1, limits: Limits, period_s: float, min_duration: float | None, what: str) -> Timed:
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
    limits = Limits.from_robot(robot.limits, req.tcp_speed_max_m_s).scaled(req.speed)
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
        knots = decimate(ref_T, req.path.decimate_m, req.path.decimate_rad, req.path.max_step_m, req.path.max_step_rad,
                         keep=stops)
        lap("decimate")
        leg = _plan_path_leg(robot, ref_T, ref_t, knots, q_seed, limits, period, req.path, timing_speed,
                             lambda i: sample_name(int(ref_index[i]), sl.start), "continuous path",
                             stops=stops, holds_s=holds)
        stage["ik+timing+verify"] = time.perf_counter() - clock
        clock = time.perf_counter()
        timed, report = leg.timed, leg.reachability
        segments = ("path",) * (len(timed.knot) - 1)
        dev_m, dev_rad = leg.deviation_m, leg.deviation_rad
    else:
        wps = find_waypoints(times, T_smooth, T_raw, demo.waypoint[kept], req.waypoint)
        lap("waypoints")
        if len(wps) < 2:
            raise PlanError(f"found {len(wps)} waypoint(s); at least 2 are needed (hold the tool still for "
                            f"{req.waypoint.dwell_s:g} s within {req.waypoint.dwell_m * 1e3:g} mm, or flag samples)")
        W = np.stack([w.T_base_tcp for w in wps])
        ik = robot.ik_path(W, q_seed, max_joint_step=2 * math.pi)  # big joint moves between waypoints are fine
        report = ik.report
        if not report.ok:
            raise PlanError("waypoints cannot be reached, refusing to plan: " + _describe_unreachable(
                report, lambda i: f"waypoint {i} ({wps[i].kind} at t = {wps[i].t_s:.2f} s)"))
        lap("ik")
        parts, dev_m, dev_rad = [], 0.0, 0.0
        for i in range(len(wps) - 1):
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
        whole = concatenate(parts, period)
        # keep only the waypoints as knots (intermediate knots of linear legs are internal)
        ends = np.cumsum([0] + [len(p.q) - 1 for p in parts])
        timed = Timed(whole.q, whole.qd, whole.qdd, ends, ends * period)
        segments = (req.segment,) * (len(wps) - 1)
        if req.segment == "joint":
            dev_m = dev_rad = float("nan")
        lap("timing")
    T_traj = _fk_many(robot, timed.q)
    traj = Trajectory(robot=str(robot.name), period_s=period, t=np.arange(len(timed.q)) * period,
                      q=timed.q, qd=timed.qd, qdd=timed.qdd, T_base_tcp=T_traj, limits=limits,
                      speed=float(req.speed), mode=req.mode, demo_hash=demo_hash(demo),
                      knots=np.asarray(timed.knot), segments=segments)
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
                      trimmed_s=trimmed_s, stage_s=stage, notes=tuple(notes))

