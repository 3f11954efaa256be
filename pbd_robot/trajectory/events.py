"""Process events on a trajectory: each taught event (``process_on`` at demonstration time
t) is placed where the operator was when it happened, at its *place on the path*, not at
its clock time: the time the planned TCP passes closest to the taught position, searched
between the knots around the event's time. When the plan re-times the path (speed,
smoothing, stops, a slow-down or a resumption) the event keeps its place.

A :class:`TrajectoryEvent` says when the TCP reaches the place (``t``), at which streamed
sample the output is commanded (``sample``: the one nearest ``t - lead_s``), which output
(``digital_out[0]``) and value, and where the place is: ``path_s``, the distance along the
planned TCP path from its start [m], and ``taught_xyz_m``, the taught position in the
base frame [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry import closest_on_polyline


@dataclass(frozen=True)
class TrajectoryEvent:
    """One output switch on a trajectory.

    name : the event's name in the demonstration (``process_on``)
    t : when the TCP reaches the event's place [s] (trajectory time)
    sample : the sample whose period commands the output: nearest to ``t - lead_s``
        (0 if that is before the start)
    output : the output's name (``digital_out[0]``, ``tool_digital_out[1]``, ``analog_out[0]``)
    value : true / false, or a fraction 0..1 for an analog output
    lead_s : how early the output is commanded [s] (the valve's latency)
    path_s : distance along the planned TCP path from its start to the place [m]
    taught_xyz_m : (3,) the taught position of the event, base frame [m]
    """
    name: str
    t: float
    sample: int
    output: str
    value: float | bool
    lead_s: float
    path_s: float
    taught_xyz_m: tuple[float, float, float]

    @property
    def command_t(self) -> float:
        """The planned time the output is commanded [s]: ``t - lead_s``."""
        return self.t - self.lead_s

    def to_dict(self) -> dict:
        return {"name": self.name, "t": self.t, "sample": self.sample, "output": self.output, "value": self.value,
                "lead_s": self.lead_s, "path_s": self.path_s, "taught_xyz_m": list(self.taught_xyz_m)}

    @staticmethod
    def from_dict(d, where: str, samples: int) -> "TrajectoryEvent":
        from ..process import Output
        if not isinstance(d, dict):
            raise InputError(f"{where}: an event must be a mapping")
        try:
            name, out = str(d["name"]), Output.parse(d["output"], where)
            value = out.check_value(d["value"], where)
            t, lead, s = (float(d[k]) for k in ("t", "lead_s", "path_s"))
            sample = d["sample"]
            xyz = tuple(float(x) for x in d["taught_xyz_m"])
        except KeyError as e:
            raise InputError(f"{where}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError):
            raise InputError(f"{where}: t, lead_s, path_s must be numbers and taught_xyz_m three numbers") from None
        if isinstance(sample, bool) or not isinstance(sample, int) or not 0 <= sample < samples:
            raise InputError(f"{where}: sample must be a sample index in [0, {samples}), got {sample!r}")
        if len(xyz) != 3 or not all(math.isfinite(x) for x in (t, lead, s, *xyz)) or lead < 0:
            raise InputError(f"{where}: t, lead_s (>= 0), path_s and taught_xyz_m (3) must be finite numbers")
        return TrajectoryEvent(name, t, sample, out.name, value, lead, s, xyz)


def command_sample(t: float, lead_s: float, period_s: float, samples: int) -> int:
    """The sample whose period commands an output planned at ``t - lead_s`` [s]."""
    return int(min(max(round((t - lead_s) / period_s), 0), samples - 1))


def path_length(P: np.ndarray) -> np.ndarray:
    """(M,) distance along the polyline through P (M, 3) from its start [m]."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def at_time(P: np.ndarray, period_s: float, t: float) -> np.ndarray:
    """(3,) the sampled path P (M, 3) at time t [s], linear between samples."""
    x = min(max(t / period_s, 0.0), len(P) - 1.0)
    i = min(int(x), len(P) - 2) if len(P) > 1 else 0
    u = x - i
    return P[i] if len(P) == 1 else (1 - u) * P[i] + u * P[i + 1]


@dataclass(frozen=True)
class Placed:
    """Events placed on a trajectory, with how far each place is from its taught position."""
    events: tuple[TrajectoryEvent, ...]
    offset_m: np.ndarray        # (E,) distance of the planned TCP at ``t`` from ``taught_xyz_m`` [m]


def place_events(demo_events, process, demo_t: np.ndarray, demo_P: np.ndarray, knot_demo_t: np.ndarray,
                 knot_samples: np.ndarray, P_traj: np.ndarray, period_s: float) -> Placed:
    """Place the demonstration's events on the sampled trajectory.

    demo_events : ((t [s], name), ...) in demonstration time; process : the ProcessMap
    demo_t (N,), demo_P (N, 3) : the (smoothed) taught TCP positions and their times [s, m]
    knot_demo_t (K,) : the demonstration time of each knot of the trajectory [s], increasing
    knot_samples (K,) : the trajectory sample of each knot; P_traj (M, 3) : planned TCP [m]

    An event's taught position is demo_P at its time; its place is the point of the planned
    TCP path closest to it between the knots around its time (one knot of margin each way).
    Where the path rests (a stop), the arrival is taken.
    """
    if not demo_events:
        return Placed((), np.zeros(0))
    M = len(P_traj)
    s_path = path_length(P_traj)
    knot_demo_t = np.asarray(knot_demo_t, dtype=np.float64)
    knot_samples = np.asarray(knot_samples, dtype=int)
    K = len(knot_samples)
    out, offsets = [], []
    for t_e, name in demo_events:
        action = process.action(name, f"demonstration event {name!r} at t = {t_e:.3f} s")
        p_e = np.array([np.interp(t_e, demo_t, demo_P[:, c]) for c in range(3)])
        if K >= 2:
            i = int(np.clip(np.searchsorted(knot_demo_t, t_e, side="right") - 1, 0, K - 2))
            a, b = int(knot_samples[max(i - 1, 0)]), int(knot_samples[min(i + 2, K - 1)])
        else:
            a, b = 0, M - 1
        if b <= a:
            x = float(a)
        else:
            _, seg, tau = closest_on_polyline(p_e[None], P_traj[a:b + 1])
            x = a + float(seg[0]) + float(tau[0])
        x = min(max(x, 0.0), M - 1.0)
        t = x * period_s
        k = min(int(x), M - 2) if M > 1 else 0
        u = x - k
        s = float(s_path[k] + u * (s_path[min(k + 1, M - 1)] - s_path[k]))
        offsets.append(float(np.linalg.norm(at_time(P_traj, period_s, t) - p_e)))
        out.append(TrajectoryEvent(name, t, command_sample(t, action.lead_s, period_s, M), action.output.name,
                                   action.value, action.lead_s, s, tuple(float(v) for v in p_e)))
    order = np.argsort([e.t for e in out], kind="stable")
    return Placed(tuple(out[i] for i in order), np.asarray(offsets)[order])


def retime_events(events, sigma: np.ndarray, P_traj: np.ndarray, period_s: float) -> tuple[TrajectoryEvent, ...]:
    """The events of a trajectory re-timed onto a resampling of its path: new sample n sits at
    source time sigma[n] [s] (non-decreasing), P_traj (M', 3) the new planned TCP [m]. Each
    event keeps its place (source time -> new time); events before sigma[0] are dropped
    (already passed). ``path_s`` is measured on the new path (from its own start)."""
    sigma = np.asarray(sigma, dtype=np.float64)
    s_new = path_length(P_traj)
    n = np.arange(len(sigma), dtype=np.float64)
    out = []
    for e in events:
        if e.t < sigma[0] - 1e-12:
            continue
        # first new sample reaching the source time (the arrival where the new timing rests)
        j = int(np.searchsorted(sigma, e.t, side="left"))
        if j == 0:
            x = 0.0
        elif j >= len(sigma):
            x = n[-1]
        else:
            d = sigma[j] - sigma[j - 1]
            x = j - 1 + (0.0 if d <= 0 else (e.t - sigma[j - 1]) / d)
        t = x * period_s
        k = min(int(x), len(P_traj) - 2) if len(P_traj) > 1 else 0
        u = x - k
        s = float(s_new[k] + u * (s_new[min(k + 1, len(P_traj) - 1)] - s_new[k]))
        out.append(TrajectoryEvent(e.name, t, command_sample(t, e.lead_s, period_s, len(P_traj)), e.output, e.value,
                                   e.lead_s, s, e.taught_xyz_m))
    return tuple(out)


def output_states(events, before_t: float) -> dict[str, float | bool]:
    """Output name -> the value the events have set it to by time ``before_t`` [s] (place time)."""
    state: dict[str, float | bool] = {}
    for e in sorted(events, key=lambda e: e.t):
        if e.t < before_t:
            state[e.output] = e.value
    return state


def events_hash_bytes(events) -> bytes:
    """The events' content for the trajectory hash (exact floats)."""
    import json
    return json.dumps([e.to_dict() for e in events], separators=(",", ":")).encode()
