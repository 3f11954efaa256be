"""The two trajectory transformations a replay needs: a uniform slow-down
(:func:`slow_down`) and the resumption after a stop, from rest (:func:`resume_from` ->
:class:`Resumption`). Each result is a new trajectory with its own hash, dry-run before it
is streamed; the process events stay at their places on the path."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from ..errors import InputError, PlanError
from ..geometry import min_jerk
from ..trajectory.events import retime_events
from ..trajectory.model import Trajectory, check_limits


def _resample(robot_model, traj: Trajectory, sigma: np.ndarray, sigma_d: np.ndarray, sigma_dd: np.ndarray,
              speed: float, tag: str) -> Trajectory:
    """The trajectory's path at source times sigma (M,) [s] with d sigma / dt and d2 sigma / dt2:
    cubic Hermite through the samples (positions and velocities)."""
    spl = CubicHermiteSpline(traj.t, traj.q, traj.qd, axis=0)
    q = spl(sigma)
    qd = spl(sigma, 1) * sigma_d[:, None]
    qdd = spl(sigma, 2) * (sigma_d ** 2)[:, None] + spl(sigma, 1) * sigma_dd[:, None]
    q[-1] = traj.q[-1] if sigma[-1] >= traj.t[-1] else q[-1]
    T = np.stack([robot_model.fk_tcp(x) for x in q])
    n = len(q)
    kt = np.interp(np.asarray(traj.t)[traj.knots], sigma, np.arange(n))
    knots = np.unique(np.clip(np.round(kt).astype(int), 0, n - 1))
    if len(knots) < 2:
        knots = np.array([0, n - 1])
    segs = tuple(traj.segments[:len(knots) - 1]) if len(traj.segments) >= len(knots) - 1 else ("path",) * (len(knots) - 1)
    return Trajectory(robot=traj.robot, period_s=traj.period_s, t=np.arange(n) * traj.period_s, q=q, qd=qd, qdd=qdd,
                      T_base_tcp=T, limits=traj.limits, speed=speed, mode=traj.mode,
                      demo_hash=f"{traj.demo_hash}|{tag}", knots=knots, segments=segs,
                      events=retime_events(traj.events, sigma, T[:, :3, 3], traj.period_s),
                      provenance=traj.provenance)


def slow_down(robot_model, traj: Trajectory, factor: float) -> Trajectory:
    """The same path ``factor`` (0 < factor <= 1) times as fast: t' = t / factor, sampled at
    the same period. Velocities scale by factor, accelerations by factor^2, so the
    trajectory's limits hold with margin. The result has its own hash (dry-run it)."""
    if not (0.0 < factor <= 1.0):
        raise InputError(f"speed factor must be in (0, 1], got {factor}")
    if factor == 1.0:
        return traj
    dur = traj.duration_s / factor
    n = int(math.ceil(dur / traj.period_s - 1e-9)) + 1
    sigma = np.minimum(np.arange(n) * traj.period_s * factor, traj.duration_s)
    one = np.full(n, factor)
    return _resample(robot_model, traj, sigma, one, np.zeros(n), traj.speed * factor, f"slowed x{factor:g}")


@dataclass(frozen=True, eq=False)
class Resumption:
    """The rest of a trajectory from ``from_sample`` on, starting at rest.

    trajectory : the resumed trajectory (its own hash, to be dry-run)
    source_t_s : (M,) time in the original trajectory of each sample [s]
    speed : the fraction of the original timing the rest runs at
    ramp_s : how long the ramp-up from standstill takes [s]
    """
    trajectory: Trajectory
    source_t_s: np.ndarray
    from_sample: int
    ramp_s: float
    speed: float


def resume_from(robot_model, traj: Trajectory, from_sample: int, speed: float = 0.7,
                ramp_s: float | None = None) -> Resumption:
    """The path of ``traj`` from sample ``from_sample`` to its end, starting at rest.

    The samples stay on the rehearsed path; only the progress along it is re-timed: its
    rate ramps from standstill to ``speed`` (0 < speed < 1) times the original over
    ``ramp_s`` (quintic smooth step) and stays there. Running the rest slower leaves room
    (1 - speed^2 of each acceleration limit) for the ramp's own acceleration, so the
    trajectory's limits hold even where the original was time-optimal. ``ramp_s``
    default: the shortest of 0.2 s * 2^k that passes ``check_limits``."""
    if not (0 <= from_sample < len(traj)):
        raise InputError(f"cannot resume from sample {from_sample}: the trajectory has {len(traj)} samples")
    if not (0.0 < speed < 1.0):
        raise InputError(f"resume speed must be in (0, 1), got {speed}")
    t0 = float(traj.t[from_sample])
    rest = traj.duration_s - t0
    dt = traj.period_s
    tries = [ramp_s] if ramp_s is not None else [0.2 * 2 ** k for k in range(7)]
    last_err = ""
    for T_r in tries:
        n_ramp = max(int(math.ceil(T_r / dt)), 1)
        T_r = n_ramp * dt
        # progress rate f * smoothstep(tau / T_r); distance covered in the ramp: f T_r / 2
        total = T_r + max(rest - speed * T_r / 2, 0.0) / speed
        n = int(math.ceil(total / dt - 1e-9)) + 1
        tau = np.arange(n) * dt
        x = np.clip(tau / T_r, 0.0, 1.0)
        in_ramp = tau < T_r
        s_d = speed * min_jerk(x)
        s_dd = np.where(in_ramp, speed * 30 * x ** 2 * (1 - x) ** 2 / T_r, 0.0)
        s = np.where(in_ramp, speed * T_r * x ** 4 * (2.5 - 3 * x + x ** 2), speed * (T_r / 2 + (tau - T_r)))
        sigma = np.minimum(t0 + s, traj.duration_s)
        done = sigma >= traj.duration_s
        s_d, s_dd = np.where(done, 0.0, s_d), np.where(done, 0.0, s_dd)
        out = _resample(robot_model, traj, sigma, s_d, s_dd, traj.speed * speed, f"resumed from sample {from_sample}")
        out = _restore_outputs(out, traj, t0)
        bad = check_limits(out)
        if not bad:
            return Resumption(out, sigma, from_sample, T_r, speed)
        last_err = str(bad[0])
    raise PlanError(f"cannot ramp up from standstill at sample {from_sample} within the limits ({last_err})")


def _restore_outputs(resumed: Trajectory, traj: Trajectory, t0: float) -> Trajectory:
    """A resumed trajectory starts with the process outputs as the original had set them by
    its source time t0 [s] (a stop put them in their safe state): an event at sample 0 for
    each output that was switched on (true or above 0)."""
    from dataclasses import replace
    from ..trajectory.events import TrajectoryEvent, output_states
    p0 = tuple(float(x) for x in resumed.T_base_tcp[0, :3, 3])
    last = {e.output: e for e in traj.events if e.t < t0}
    restore = [TrajectoryEvent(f"{last[o].name} (restored)", 0.0, 0, o, v, 0.0, 0.0, p0)
               for o, v in sorted(output_states(traj.events, t0).items()) if v]
    if not restore:
        return resumed
    return replace(resumed, events=tuple(restore) + tuple(resumed.events), trajectory_hash="")
