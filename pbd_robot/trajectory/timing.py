"""Time parameterisation with ruckig, offline: a path-speed profile, knot states from a
cubic spline, one ruckig segment per pair of knots chained state to state, joint (PTP)
moves, and concatenation of timed parts. ``intermediate_positions`` is never used (the
community ruckig would send them to a web service)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import ruckig
from scipy.interpolate import CubicSpline
from scipy.linalg import solve_banded

from ..errors import PlanError
from .model import DOF, JointLimits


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


def _ruckig_input(limits: JointLimits) -> ruckig.InputParameter:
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


def speed_profile(q: np.ndarray, P: np.ndarray | None, limits: JointLimits, speed_scale: np.ndarray | None = None,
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


def clamped_spline(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Coefficients c (4, K-1, D) of the cubic spline through knots q (K, D) at times t (K,)
    with zero velocity at both ends (what ``CubicSpline(t, q, bc_type="clamped").c`` holds,
    without its per-call overhead): on segment i, q(t) = sum_k c[k, i] (t - t_i)^(3-k).
    The knot slopes solve the tridiagonal system of continuous second derivatives."""
    h = np.diff(t)[:, None]                                   # (K-1, 1)
    delta = np.diff(q, axis=0) / h                            # (K-1, D) chord slopes
    K = len(t)
    m = np.zeros_like(q)                                      # knot slopes; clamped ends stay 0
    if K > 2:
        ab = np.zeros((3, K - 2))
        ab[0, 1:] = h[:-2, 0]                                 # upper: h_{i-1} m_{i+1}
        ab[1] = 2.0 * (h[:-1, 0] + h[1:, 0])                  # diagonal
        ab[2, :-1] = h[2:, 0]                                 # lower: h_i m_{i-1}
        rhs = 3.0 * (h[1:] * delta[:-1] + h[:-1] * delta[1:])
        m[1:-1] = solve_banded((1, 1), ab, rhs, check_finite=False)
    c = np.empty((4, K - 1, q.shape[1]))
    c[0] = (m[:-1] + m[1:] - 2.0 * delta) / h**2
    c[1] = (3.0 * delta - 2.0 * m[:-1] - m[1:]) / h
    c[2] = m[:-1]
    c[3] = q[:-1]
    return c


def _spline_at_knots(c: np.ndarray, T: np.ndarray, nu: int) -> np.ndarray:
    """(K, D) derivative ``nu`` (1 or 2) of the spline c (4, K-1, D) at its K knots, segment
    durations T (K-1,)."""
    h = T[:, None]
    if nu == 1:
        start, end = c[2], 3.0 * c[0] * h**2 + 2.0 * c[1] * h + c[2]
    else:
        start, end = 2.0 * c[1], 6.0 * c[0] * h + 2.0 * c[1]
    return np.concatenate([start, end[-1:]])


def knot_states(q: np.ndarray, t: np.ndarray, limits: JointLimits, P: np.ndarray | None = None,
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
        c = clamped_spline(t, q)
        jerk = 6.0 * np.abs(c[0])                                         # (K-1, 6) constant per segment
        acc = np.abs(_spline_at_knots(c, T, 2))
        acc_seg = np.maximum(acc[:-1], acc[1:])                           # linear within a segment
        x = T[:, None, None] * frac[None, :, None]                        # (K-1, F, 1) inside each segment
        vel_in = 3.0 * c[0][:, None] * x**2 + 2.0 * c[1][:, None] * x + c[2][:, None]
        vel_seg = np.abs(vel_in).max(axis=1)
        vel = np.abs(_spline_at_knots(c, T, 1))
        vel_seg = np.maximum(vel_seg, np.maximum(vel[:-1], vel[1:]))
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
    qd, qdd = _spline_at_knots(c, np.diff(t), 1), _spline_at_knots(c, np.diff(t), 2)   # the last spline's
    qd[[0, -1]] = 0.0
    qdd[[0, -1]] = 0.0
    return t, qd, qdd


def time_path(q: np.ndarray, limits: JointLimits, period_s: float, P: np.ndarray | None = None, *,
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
        q = q.copy()
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            part = time_path(q[a:b + 1], limits, period_s, None if P is None else P[a:b + 1],
                             speed_scale=None if speed_scale is None else speed_scale[a:b + 1],
                             min_durations=None if min_durations is None else min_durations[a:b],
                             what=what)
            # the next part starts exactly where this one came to rest: ruckig reaches its
            # target within about 1e-9 rad, and a step that small between the hold and the
            # next start is, over three periods, a jerk of about 1 rad/s^3
            q[b] = part.q[-1]
            parts.append(part)
        return join_at_rest(parts, holds_s, period_s)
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


def time_ptp(q0: np.ndarray, q1: np.ndarray, limits: JointLimits, period_s: float, *,
             min_duration: float | None = None, what: str = "move") -> Timed:
    """A rest-to-rest joint move q0 -> q1 (each (6,) [rad]), time-optimal under the limits
    (ruckig, all joints arriving together), or at least ``min_duration`` [s] long."""
    otg = ruckig.Ruckig(DOF)
    inp = _ruckig_input(limits)
    zero = np.zeros(DOF)
    tr = _segment(otg, inp, (q0, zero, zero), (q1, zero, zero), min_duration, what)
    Q, QD, QDD = _sample_chain([(0.0, tr)], period_s)
    return Timed(Q, QD, QDD, np.array([0, len(Q) - 1]), np.array([0.0, tr.duration]))


def time_joint_line(q0: np.ndarray, q1: np.ndarray, speed: float, acceleration: float, jerk: float,
                    period_s: float) -> Timed:
    """A rest-to-rest move along the straight joint-space line q0 -> q1 (each (6,) [rad]),
    the path of UR's ``movej``: every joint moves in proportion, the one moving furthest at
    most ``speed`` [rad/s], ``acceleration`` [rad/s^2] and ``jerk`` [rad/s^3] (time-optimal,
    ruckig, on the progress along the line)."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    d = q1 - q0
    D = float(np.abs(d).max())
    if D == 0.0:
        zero = np.zeros((1, DOF))
        return Timed(q0[None].copy(), zero, zero.copy(), np.array([0, 0]), np.array([0.0, 0.0]))
    big = np.full(DOF, 1e9)
    lim = JointLimits(-big, big, np.full(DOF, float(speed)), np.full(DOF, float(acceleration)), np.full(DOF, float(jerk)))
    s = time_ptp(np.zeros(DOF), np.full(DOF, D), lim, period_s, what="joint line")   # every column the same
    u = d / D
    return Timed(q0 + s.q[:, :1] * u, s.qd[:, :1] * u, s.qdd[:, :1] * u, s.knot, s.knot_t)


def join_at_rest(parts: Sequence[Timed], holds_s: Sequence[float], period_s: float) -> Timed:
    """Join timed pieces that each end at rest where the next starts, resting holds_s[i] [s]
    (rounded up to whole periods) after piece i (len(parts) - 1 holds): the last sample
    of the piece is repeated at rest."""
    held = []
    for i, part in enumerate(parts):
        if i < len(holds_s):
            n_hold = int(math.ceil(holds_s[i] / period_s - 1e-9))
            part = Timed(np.concatenate([part.q, np.repeat(part.q[-1:], n_hold, 0)]),
                         np.concatenate([part.qd, np.zeros((n_hold, DOF))]),
                         np.concatenate([part.qdd, np.zeros((n_hold, DOF))]), part.knot, part.knot_t)
        held.append(part)
    return concatenate(held, period_s)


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
