"""Time in the stereo pipeline: two free-running cameras, a rolling shutter, a clock offset.

The temporal model. Every frame carries its own time (:class:`~pbd_robot.vision.sources.FramePair`:
``t_s`` the left frame's, ``t_right_s`` the right frame's, each on its own camera's clock;
a frame's time is when its first row was exposed, mid-exposure). The right camera's
clock runs ``time_offset_s`` ahead of the left one's (its stamp minus the left's for
frames exposed at the same instant: USB cameras stamp with different latencies). With a
rolling shutter, row ``v`` of a frame is exposed ``line_delay_s * v`` after its first row.
So an outline whose centre lies in row ``v`` of camera ``c``'s frame stamped ``t_c`` was
seen at, on the left camera's clock,

    t_obs = t_c - [c is the right camera] * time_offset_s + line_delay_s * v      [s]

The pose is estimated at the left frame's time ``t_L``. The tool's motion near ``t_L``
(:class:`Motion`: a quadratic in position and in rotation fitted to the neighbouring
poses) relates what each camera saw at its own time to the pose at ``t_L``:
``T_cam_tool(t_L + dt) = T_cam_tool(t_L) @ B(dt)``. Each marker's model point is moved by
``B(t_obs - t_L)`` before its outline's centre ray is compared with it, so the six pose
parameters are refined on outlines seen at different times (:func:`refine_timed`).

:class:`TimedTracker` runs the tracker on each pair with the right camera's pose
corrected for the predicted motion between the two exposures (so that matching and
identification see a consistent stereo pair), then refines the pose at ``t_L`` from the
time-stamped outlines, with the motion of the poses so far (live, causal).
:func:`refine_records` does it again offline with the motion fitted to the poses on both
sides, and :func:`estimate_time_offset` finds the clock offset that fits the moving
tool's outlines best (a still tool carries no information about it: it refuses).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError
from ..geometry import inv_T
from ..pose import refine_pose

LEFT, RIGHT = 0, 1


@dataclass(frozen=True)
class CameraTiming:
    """The temporal calibration of a stereo rig (``stereo.yaml``: ``time_offset_s``,
    ``line_delay_s``, ``exposure_s``).

    time_offset_s : the right camera's stamp minus the left camera's for frames exposed at
        the same instant [s]
    line_delay_s : rolling shutter: row v is exposed v * line_delay_s after row 0 [s]
        (0 = global shutter)
    exposure_s : the cameras' exposure time [s]: the marker fit models the streak a
        moving marker leaves over it (0 = not modelled)
    """

    time_offset_s: float = 0.0
    line_delay_s: float = 0.0
    exposure_s: float = 0.0

    def __post_init__(self):
        if not np.isfinite(self.time_offset_s) or abs(self.time_offset_s) > 1.0:
            raise InputError(f"time offset must be a finite number of seconds within +-1 s, got {self.time_offset_s}")
        if not (np.isfinite(self.line_delay_s) and 0.0 <= self.line_delay_s < 1e-3):
            raise InputError(f"line delay must be in [0, 1 ms) per row, got {self.line_delay_s} s")
        if not (np.isfinite(self.exposure_s) and 0.0 <= self.exposure_s <= 0.1):
            raise InputError(f"exposure must be in 0..100 ms, got {self.exposure_s * 1e3:g} ms")

    @staticmethod
    def from_rig(rig) -> "CameraTiming":
        """The timing stored with a stereo calibration (``rig.extra``; absent: zero)."""
        extra = getattr(rig, "extra", {}) or {}
        return CameraTiming(float(extra.get("time_offset_s", 0.0)), float(extra.get("line_delay_s", 0.0)),
                            float(extra.get("exposure_s", 0.0)))

    def observed_at(self, camera: int, frame_t_s: float, row_px: float) -> float:
        """When an outline centred in row ``row_px`` of camera ``camera``'s frame stamped
        ``frame_t_s`` was seen, on the left camera's clock [s]."""
        return frame_t_s - (self.time_offset_s if camera == RIGHT else 0.0) + self.line_delay_s * row_px


# ----------------------------------------------------------------------------- motion

@dataclass(frozen=True)
class Motion:
    """The tool's motion near ``t_s``: ``T(t_s + tau) = [R_ref exp(r(tau)), p(tau)]`` with
    p, r polynomials in tau [s] (coefficients lowest order first; p [m] in the left camera
    frame, r the rotation vector in the tool frame relative to ``R_ref``)."""

    t_s: float
    R_ref: np.ndarray
    p_coef: np.ndarray           # (3, d + 1)
    r_coef: np.ndarray           # (3, d + 1)

    def T_at(self, dt) -> np.ndarray:
        """(n, 4, 4) T_cam_tool at t_s + dt (n,) [s]."""
        dt = np.atleast_1d(np.asarray(dt, dtype=np.float64))
        powers = dt[:, None] ** np.arange(self.p_coef.shape[1])[None]
        p = powers @ self.p_coef.T
        r = powers @ self.r_coef.T
        out = np.repeat(np.eye(4)[None], len(dt), axis=0)
        out[:, :3, :3] = self.R_ref @ Rotation.from_rotvec(r).as_matrix()
        out[:, :3, 3] = p
        return out

    def relative(self, dt) -> np.ndarray:
        """(n, 4, 4) B(dt) = T(t_s)^-1 T(t_s + dt): the motion from t_s, in the tool frame."""
        T0 = self.T_at([0.0])[0]
        return inv_T(T0)[None] @ self.T_at(dt)

    @property
    def speed_m_s(self) -> float:
        """Speed of the tool tip at t_s [m/s]."""
        return float(np.linalg.norm(self.p_coef[:, 1])) if self.p_coef.shape[1] > 1 else 0.0


def fit_motion(times_s: np.ndarray, T_cam_tool: np.ndarray, t_s: float, half_window_s: float,
               causal: bool = False) -> Motion | None:
    """The motion near ``t_s`` from poses ``T_cam_tool`` (N, 4, 4) at ``times_s`` (N,) [s]:
    every pose within ``half_window_s`` of t_s (``causal``: only those up to t_s, over
    twice the window), a quadratic when there are four or more of them, a line for two or
    three, a still pose for one; None for none."""
    times_s = np.asarray(times_s, dtype=np.float64)
    if causal:
        sel = (times_s <= t_s + 1e-9) & (times_s >= t_s - 2.0 * half_window_s)
    else:
        sel = np.abs(times_s - t_s) <= half_window_s + 1e-9
    idx = np.nonzero(sel)[0]
    if len(idx) == 0:
        return None
    tau = times_s[idx] - t_s
    T = np.asarray(T_cam_tool)[idx]
    ref = int(np.argmin(np.abs(tau)))
    R_ref = Rotation.from_matrix(T[ref, :3, :3]).as_matrix()   # exactly orthonormal: poses are chained from it
    r = Rotation.from_matrix(np.einsum("ji,njk->nik", R_ref, T[:, :3, :3])).as_rotvec()
    degree = 2 if len(idx) >= 4 else (1 if len(idx) >= 2 else 0)
    if degree > 0 and np.ptp(tau) < 1e-6:
        degree = 0
    A = tau[:, None] ** np.arange(degree + 1)[None]
    p_coef = np.linalg.lstsq(A, T[:, :3, 3], rcond=None)[0].T
    r_coef = np.linalg.lstsq(A, r, rcond=None)[0].T
    return Motion(float(t_s), R_ref.copy(), p_coef, r_coef)


# ------------------------------------------------------------------------ observations

@dataclass(frozen=True)
class Observation:
    """One identified outline with its time.

    camera : 0 left, 1 right; marker : marker index in the tool
    axis : (3,) unit ray through the sphere's centre, in that camera's frame
    sigma_px : its uncertainty [px]; frame_t_s : the frame's stamp on that camera's clock [s]
    row_px : the row of the outline's centre [px] (rolling shutter)
    """

    camera: int
    marker: int
    axis: np.ndarray
    sigma_px: float
    frame_t_s: float
    row_px: float


@dataclass(frozen=True)
class TimedRecord:
    """What :class:`TimedTracker` kept of one pair: the pose time (the left frame's) [s],
    the pose found (also when it was not given: the first pair after acquisition) and
    the outlines it rests on (empty when no pose was found)."""

    index: int
    t_s: float
    pose: object                 # ToolPose
    observations: tuple[Observation, ...]


def observations_from(details, t_left_s: float, t_right_s: float, min_sigma_px: float = 0.0) -> tuple[Observation, ...]:
    """The time-stamped outlines the tracker's last pose used (``TrackDetails.observations``,
    their fits in ``TrackDetails.fits``), with the tracker's floor on their uncertainty."""
    if details is None:
        return ()
    out = []
    for c, k in sorted(details.observations):
        circ = details.fits[(c, k)].circle
        out.append(Observation(c, k, np.asarray(circ.axis, float), max(float(circ.sigma_px), min_sigma_px),
                               t_left_s if c == LEFT else t_right_s, float(circ.uv[1])))
    return tuple(out)


def refine_timed(T_cam_tool: np.ndarray, observations, timing: CameraTiming, t_pose_s: float,
                 motion: Motion | None, tool_P: np.ndarray, T_cams_cam, f_px) -> tuple[np.ndarray, np.ndarray]:
    """T_cam_tool (4, 4) at ``t_pose_s`` refined on outlines seen at their own times (see
    the module docstring); ``motion``: None = the tool still. Returns (T_cam_tool,
    reprojection residuals (2 n,) [px])."""
    obs = list(observations)
    dts = np.array([timing.observed_at(o.camera, o.frame_t_s, o.row_px) - t_pose_s for o in obs])
    B = motion.relative(dts) if motion is not None else np.repeat(np.eye(4)[None], len(obs), axis=0)
    k = np.array([o.marker for o in obs])
    P_moved = np.einsum("nij,nj->ni", B[:, :3, :3], tool_P[k]) + B[:, :3, 3]
    per_obs = [(i, i, o.axis, o.sigma_px) for i, o in enumerate(obs)]
    return refine_pose(T_cam_tool, per_obs, P_moved, [T_cams_cam[o.camera] for o in obs],
                       [f_px[o.camera] for o in obs])


# ------------------------------------------------------------------------ the tracker

class TimedTracker:
    """Poses at the left frames' times from two free-running cameras (module docstring).

    tracker : a :class:`~pbd_robot.tracker.Tracker` for the calibrated rig
    timing : the temporal calibration (clock offset, line delay)
    compensate : False tracks every pair as if both frames were exposed at the left
        frame's time (the plain tracker; for comparisons)
    half_window_s : the motion model's reach on either side [s]
    """

    def __init__(self, tracker, timing: CameraTiming = CameraTiming(), compensate: bool = True,
                 half_window_s: float = 0.075):
        self.tracker = tracker
        self.timing = timing
        self.compensate = compensate
        self.half_window_s = float(half_window_s)
        self.records: list[TimedRecord] = []
        self.last_details = None
        self._history: list[tuple[float, np.ndarray, tuple]] = []     # (t [s], T_cam_tool, observations)
        self._seeds: list = []             # the pairs that seeded the motion, to be measured again
        self._wide_tracker = tracker
        self._T_cams_cam = [np.eye(4), tracker.rig.T_cam2_cam]
        self._f = [tracker.rig.left.f_px, tracker.rig.right.f_px]
        self._min_sigma = float(getattr(tracker.config, "min_sigma_px", 0.0))

    @property
    def rig(self):
        return self.tracker.rig

    def reset(self) -> None:
        """Forget the motion so far (a new recording)."""
        self._history.clear()
        self._seeds.clear()
        self.records.clear()

    def _motion(self, t_s: float, extra: tuple[float, np.ndarray] | None = None) -> Motion | None:
        hist = [h[:2] for h in self._history] + ([extra] if extra is not None else [])
        if not hist:
            return None
        return fit_motion(np.array([h[0] for h in hist]), np.array([h[1] for h in hist]), t_s, self.half_window_s,
                          causal=True)

    def _row(self, camera: int, T_cam_tool: np.ndarray) -> float:
        """Row [px] of the tool's markers' centroid in a camera's image."""
        c = T_cam_tool[:3, :3] @ self.tracker.tool.P_tool.mean(axis=0) + T_cam_tool[:3, 3]
        c = self._T_cams_cam[camera][:3, :3] @ c + self._T_cams_cam[camera][:3, 3]
        return float(self.rig.camera(camera).project(c[None])[0, 1])

    def _measure(self, pair, motion: Motion | None, start):
        """Track ``pair`` with the right camera's pose corrected for ``motion`` (and the
        streaks of the exposure modelled) when one is known, else from ``start``, widened
        when no motion is known. Returns (pose, the tracker used, dt_L: when the left
        camera saw the tool's rows after the left frame's time [s])."""
        from ..tracker import ToolPose
        t_L = float(pair.t_s)
        tracker = self.tracker
        dt_L = 0.0
        if motion is not None:
            T_pred = motion.T_at([t_L - motion.t_s])[0]
            # the tool's motion from when the left camera saw it to when the right one did,
            # folded into the right camera's pose for this pair
            dt_L = self.timing.line_delay_s * self._row(LEFT, T_pred)
            dt_R = self.timing.observed_at(RIGHT, float(pair.t_right_s), self._row(RIGHT, T_pred)) - t_L
            B = motion.relative(np.array([dt_L, dt_R]) + (t_L - motion.t_s))
            B0 = motion.relative([t_L - motion.t_s])[0]
            T_at_L = T_pred @ inv_T(B0) @ B[0]                 # the pose when the left camera saw it
            T_at_R = T_pred @ inv_T(B0) @ B[1]
            delta = T_at_R @ inv_T(T_at_L)                     # left camera frame, left seen -> right seen
            tracker = self.tracker.with_right_camera(self._T_cams_cam[RIGHT] @ delta)
            if self.timing.exposure_s > 0:
                tracker = tracker.with_motion_blur(self._turns(motion, T_pred @ inv_T(B0), t_L - motion.t_s,
                                                               (dt_L, dt_R)))
            start = ToolPose(T_at_L)
        pose = tracker.track(pair.left, pair.right, start)
        if not pose.valid and (motion is None or motion.p_coef.shape[1] < 2) \
                and abs(pair.skew_s - self.timing.time_offset_s) > 1e-3:
            # no motion known yet: the right frame may show the tool several pixels off
            # its epipolar line; look again with the line widened by what a hand can move
            pose = self._wide(abs(pair.skew_s - self.timing.time_offset_s)).track(pair.left, pair.right, start)
            tracker = self._wide_tracker
        return pose, tracker, dt_L

    def track(self, pair, previous=None):
        """The tool's pose at ``pair.t_s`` (a ToolPose). ``previous``: a pose to search
        from when this tracker has no motion of its own yet (e.g. the caller's prediction)."""
        from ..tracker import ToolPose
        t_L = float(pair.t_s)
        t_R_stamp = float(pair.t_right_s)
        if not self.compensate:
            pose = self.tracker.track(pair.left, pair.right, previous)
            self.last_details = self.tracker.last_details
            self._keep(pair, t_L, pose, observations_from(self.last_details, t_L, t_R_stamp, self._min_sigma) if pose.valid else ())
            return pose
        motion = self._motion(t_L)
        pose, tracker, dt_L = self._measure(pair, motion, previous)
        self.last_details = tracker.last_details
        if not pose.valid:
            self._keep(pair, t_L, pose, ())
            return pose
        obs = observations_from(self.last_details, t_L, t_R_stamp, self._min_sigma)
        # first guess at t_L: the pose found (it is at the left camera's view time)
        T0 = pose.T_cam_tool
        if motion is not None and dt_L:
            T0 = T0 @ inv_T(motion.relative([dt_L])[0])
        # the motion through the poses so far and this one, then the pose at t_L, twice
        T = T0
        for _ in range(2):
            m = self._motion(t_L, (t_L, T))
            T, res = refine_timed(T, obs, self.timing, t_L, m, self.tracker.tool.P_tool, self._T_cams_cam, self._f)
        earlier = sum(1 for h in self._history if t_L - 2 * self.half_window_s <= h[0] < t_L)
        self._history.append((t_L, T, obs))
        del self._history[:-8]
        seed = earlier < 2 and self._seen_apart(obs) > 1e-3
        if seed:
            self._seeds.append(pair)
        elif self._seeds:
            self._measure_seeds()
        if self._rerefine():
            # the earlier poses are better now: the motion through them, and this pose again
            m = self._motion(t_L)
            T, res = refine_timed(T, obs, self.timing, t_L, m, self.tracker.tool.P_tool, self._T_cams_cam, self._f)
            self._history[-1] = (t_L, T, obs)
        pose = replace(pose, T_cam_tool=T, reproj_px=float(np.sqrt(np.mean(res ** 2))))
        self._keep(pair, t_L, pose, obs)
        if seed:
            # the first two poses after (re)acquisition: their frames were seen apart in
            # time and the motion in between is not known well enough yet. They seed the
            # motion, they are not given (offline, refine_records gives them).
            return ToolPose(None, reason=f"first frame pairs after acquisition: the cameras saw the tool "
                                         f"{self._seen_apart(obs) * 1e3:.1f} ms apart and its motion is not known yet")
        return pose

    def _measure_seeds(self) -> None:
        """The pairs that seeded the motion measured again, now that it is known: found
        without it, their outlines were measured from a pose the skew had pulled off (and
        with no streaks modelled), millimetres off in depth, and the motion fitted
        through them predicted the next pairs as far off (at 0.3 m/s and 20 ms of
        exposure, further than the marker fit reaches). Their kept poses and outlines
        (history and records) are replaced where the new measurement holds."""
        from ..tracker import ToolPose
        times = np.array([h[0] for h in self._history])
        Ts = np.array([h[1] for h in self._history])
        for pair in self._seeds:
            t = float(pair.t_s)
            k = int(np.argmin(np.abs(times - t)))
            if abs(times[k] - t) > 1e-9:
                continue                                   # no longer in the history
            m = fit_motion(times, Ts, t, self.half_window_s)
            pose, tracker, dt_L = self._measure(pair, m, ToolPose(Ts[k]))
            if not pose.valid:
                continue
            obs = observations_from(tracker.last_details, t, float(pair.t_right_s), self._min_sigma)
            T0 = pose.T_cam_tool @ inv_T(m.relative([dt_L])[0]) if dt_L else pose.T_cam_tool
            T, _ = refine_timed(T0, obs, self.timing, t, m, self.tracker.tool.P_tool, self._T_cams_cam, self._f)
            self._history[k] = (t, T, obs)
            for j in range(len(self.records) - 1, max(len(self.records) - 8, -1), -1):
                r = self.records[j]
                if r.index == int(pair.index) and r.observations:
                    self.records[j] = replace(r, pose=replace(r.pose, T_cam_tool=T), observations=obs)
                    break
        self._seeds.clear()

    def _turns(self, motion: Motion, T_origin: np.ndarray, dt_pose: float, dts) -> list[np.ndarray]:
        """Per camera, (markers, 3) how far each marker's centre ray turns over the
        exposure around ``dt_pose + dts[camera]`` [s] (its camera's frame), with the pose
        at motion time tau being ``T_origin @ motion.relative(tau)``."""
        e = self.timing.exposure_s
        out = []
        for c, dt in enumerate(dts):
            B = motion.relative(np.array([dt - e / 2, dt + e / 2]) + dt_pose)
            rays = []
            for Bk in B:
                T = self._T_cams_cam[c] @ T_origin @ Bk
                P = self.tracker.tool.P_tool @ T[:3, :3].T + T[:3, 3]
                rays.append(P / np.linalg.norm(P, axis=1, keepdims=True))
            out.append(rays[1] - rays[0])
        return out

    def _seen_apart(self, obs) -> float:
        """Largest time between two of the outlines [s]."""
        t = [self.timing.observed_at(o.camera, o.frame_t_s, o.row_px) for o in obs]
        return float(max(t) - min(t)) if t else 0.0

    def _rerefine(self) -> bool:
        """The poses kept for the motion model refined again with the motion fitted on both
        sides of them, now that a newer pose is known (what is given is not changed)."""
        if len(self._history) < 2:
            return False
        times = np.array([h[0] for h in self._history])
        Ts = np.array([h[1] for h in self._history])
        for i in range(len(self._history) - 1):
            t, T, obs = self._history[i]
            m = fit_motion(times, Ts, t, self.half_window_s)
            T2, _ = refine_timed(T, obs, self.timing, t, m, self.tracker.tool.P_tool, self._T_cams_cam, self._f)
            self._history[i] = (t, T2, obs)
        return True

    def _wide(self, skew_s: float):
        """The tracker with its gates widened by ``skew_s`` of hand motion (0.5 m/s)."""
        import copy
        f = self.rig.right.f_px
        tol = self.tracker.config.match.epipolar_tol_px + f * 0.5 * skew_s / 1.0
        t = copy.copy(self.tracker)
        cfg = self.tracker.config
        # the gates on the reprojection and on the 3-D fit widened alike: this pose only
        # seeds the motion (see track), it is not given
        t.config = replace(cfg, match=replace(cfg.match, epipolar_tol_px=tol),
                           max_reproj_px=cfg.max_reproj_px + f * 0.5 * skew_s,
                           max_residual_m=cfg.max_residual_m + 0.3 * skew_s)
        self._wide_tracker = t
        return t

    def _keep(self, pair, t_L, pose, obs) -> None:
        self.records.append(TimedRecord(int(pair.index), t_L, pose, obs))


# ------------------------------------------------------------------------ offline

def _geometry(tracker):
    rig = tracker.rig
    return tracker.tool.P_tool, [np.eye(4), rig.T_cam2_cam], [rig.left.f_px, rig.right.f_px]


def _refine_all(records, tracker, timing, half_window_s, poses_T):
    tool_P, T_cams, f = _geometry(tracker)
    valid = [i for i, r in enumerate(records) if r.observations]
    times = np.array([records[i].t_s for i in valid])
    Ts = np.array([poses_T[i] for i in valid])
    out, cost, motions = list(poses_T), 0.0, {}
    for j, i in enumerate(valid):
        r = records[i]
        m = fit_motion(times, Ts, r.t_s, half_window_s)
        T, res = refine_timed(Ts[j], r.observations, timing, r.t_s, m, tool_P, T_cams, f)
        w = np.repeat([1.0 / o.sigma_px for o in r.observations], 2)
        out[i] = T
        cost += float(np.sum((res * w) ** 2))
        motions[i] = m
    return out, cost, motions


def refine_records(records, tracker, timing: CameraTiming, half_window_s: float = 0.075,
                   iterations: int = 8, tol_m: float = 1e-6) -> list:
    """Every pose of ``records`` again at its left frame's time, with the motion fitted to
    the poses on both sides (offline; better than live where the tool accelerates).
    The poses and the motion through them are refined in turn until no tip moves by more
    than ``tol_m`` [m] (at most ``iterations`` rounds: the first pairs after acquisition,
    found without a motion, need four or five). Returns one ToolPose per record (invalid
    ones as they were)."""
    Ts = [r.pose.T_cam_tool if r.observations else None for r in records]
    for _ in range(iterations):
        before = Ts
        Ts, _, _ = _refine_all(records, tracker, timing, half_window_s, Ts)
        moved = [np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(Ts, before) if a is not None]
        if not moved or max(moved) < tol_m:
            break
    return [replace(r.pose, T_cam_tool=T) if r.observations else r.pose for r, T in zip(records, Ts)]


@dataclass(frozen=True)
class OffsetEstimate:
    """offset_s : the right camera's clock minus the left one's [s]; sigma_s : its
    1-sigma uncertainty [s] (statistical_s and OFFSET_SYSTEMATIC_S together);
    statistical_s : the part the recording shows (:func:`offset_uncertainty`); frames :
    moving frames it rests on; median_speed_m_s : the tool tip's median speed over the
    recording [m/s]"""

    offset_s: float
    sigma_s: float
    frames: int
    median_speed_m_s: float
    statistical_s: float = float("nan")

    def line(self) -> str:
        return (f"clock offset {self.offset_s * 1e3:+.2f} ms (+-{self.sigma_s * 1e3:.2f} ms, of which "
                f"{self.statistical_s * 1e3:.2f} ms statistical) from {self.frames} frames of the moving tool "
                f"(median speed {self.median_speed_m_s * 1e3:.0f} mm/s)")


#: The part of the clock offset's uncertainty a recording does not show [s]: biases of the
#: marker measurement that vary with the place in the image, not from frame to frame, and
#: that the tool's motion turns into an offset. On the synthetic rig (0.2 m/s figure of
#: eight, 90 pairs, 8 ms exposure, offsets 0 and 7 ms) the estimate is 0.22-0.28 ms low
#: where its statistical part says +-0.06-0.08 ms (``bench tracking --motion``).
OFFSET_SYSTEMATIC_S = 0.3e-3

#: Frames of one block of the offset's uncertainty estimate [s]: errors of neighbouring
#: frames (the detector on a marker seen the same way, the motion model over the same
#: stretch) are alike, so the spread is measured between blocks this long, not frames.
OFFSET_BLOCK_S = 0.2


class _FrameCosts:
    """Each record's weighted reprojection cost (squared residuals over sigma, summed)
    with its pose refined at its left frame's time, as a function of the clock offset
    (the records' poses and motions held): :func:`refine_timed` for all records at once
    (one Gauss-Newton step for all poses: the offset search calls it a hundred times)."""

    def __init__(self, records, Ts, motions, tracker, timing: CameraTiming):
        tool_P, T_cams, f = _geometry(tracker)
        obs = [(i, o) for i, r in enumerate(records) for o in r.observations]
        self.n = len(records)
        self.frame = np.array([i for i, _ in obs])
        self.starts = np.searchsorted(self.frame, np.arange(self.n))   # every record has outlines, in order
        cam = np.array([o.camera for _, o in obs])
        self.right = cam == RIGHT
        axis = np.array([o.axis for _, o in obs])
        self.meas = axis[:, :2] / axis[:, 2:3]
        self.w = np.array([1.0 / o.sigma_px for _, o in obs])
        self.P_tool = tool_P[np.array([o.marker for _, o in obs])]
        # dt of every outline but for the offset: frame stamp - pose time + row * line delay
        self.dt0 = np.array([o.frame_t_s + timing.line_delay_s * o.row_px - records[i].t_s for i, o in obs])
        self.Rc = np.array([T_cams[c][:3, :3] for c in cam])
        self.tc = np.array([T_cams[c][:3, 3] for c in cam])
        self.fc = np.array([f[c] for c in cam], dtype=np.float64)
        self.T_start = np.array(Ts, dtype=np.float64)
        d = 3
        self.p_coef = np.zeros((self.n, 3, d))
        self.r_coef = np.zeros((self.n, 3, d))
        self.R_ref = np.repeat(np.eye(3)[None], self.n, axis=0)
        self.moving = np.zeros(self.n, bool)
        for k, m in enumerate(motions):
            if m is not None:
                self.p_coef[k, :, :m.p_coef.shape[1]] = m.p_coef
                self.r_coef[k, :, :m.r_coef.shape[1]] = m.r_coef
                self.R_ref[k] = m.R_ref
                self.moving[k] = True
        self.T0_inv = np.array([inv_T(m.T_at([0.0])[0]) if m is not None else np.eye(4) for m in motions])

    def _moved_points(self, offset: float) -> np.ndarray:
        """(m, 3) each outline's marker in the tool frame at the pose time, moved by the
        tool's motion from then to when it was seen: B(dt) @ P (see refine_timed)."""
        fr = self.frame
        dt = self.dt0 - offset * self.right
        powers = dt[:, None] ** np.arange(self.p_coef.shape[2])[None]
        p = np.einsum("mk,mjk->mj", powers, self.p_coef[fr])
        r = np.einsum("mk,mjk->mj", powers, self.r_coef[fr])
        R = self.R_ref[fr] @ Rotation.from_rotvec(r).as_matrix()
        Ti = self.T0_inv[fr]
        B_R = Ti[:, :3, :3] @ R
        B_t = np.einsum("mij,mj->mi", Ti[:, :3, :3], p) + Ti[:, :3, 3]
        P = np.einsum("mij,mj->mi", B_R, self.P_tool) + B_t
        still = ~self.moving[fr]
        P[still] = self.P_tool[still]
        return P

    def __call__(self, offset: float, iterations: int = 10) -> np.ndarray:
        """(n,) the costs at clock offset ``offset`` [s]."""
        fr = self.frame
        P_tool = self._moved_points(offset)
        R, t = self.T_start[:, :3, :3].copy(), self.T_start[:, :3, 3].copy()
        scale = (self.fc * self.w)[:, None, None]
        for it in range(iterations + 1):
            P = np.einsum("mij,mj->mi", R[fr], P_tool) + t[fr]
            Pc = np.einsum("mij,mj->mi", self.Rc, P) + self.tc
            x, y, z = Pc[:, 0], Pc[:, 1], Pc[:, 2]
            res = (Pc[:, :2] / Pc[:, 2:3] - self.meas) * self.fc[:, None] * self.w[:, None]
            if it == iterations:
                break
            J_proj = np.zeros((len(fr), 2, 3))
            J_proj[:, 0, 0] = J_proj[:, 1, 1] = 1 / z
            J_proj[:, 0, 2] = -x / z ** 2
            J_proj[:, 1, 2] = -y / z ** 2
            J_P = np.zeros((len(fr), 3, 6))
            J_P[:, 0, 1], J_P[:, 0, 2] = P[:, 2], -P[:, 1]
            J_P[:, 1, 0], J_P[:, 1, 2] = -P[:, 2], P[:, 0]
            J_P[:, 2, 0], J_P[:, 2, 1] = P[:, 1], -P[:, 0]
            J_P[:, :, 3:] = np.eye(3)
            J = np.einsum("mab,mbc,mcd->mad", J_proj, self.Rc, J_P) * scale
            H = np.add.reduceat(np.einsum("mai,maj->mij", J, J), self.starts, axis=0)
            g = np.add.reduceat(np.einsum("mai,ma->mi", J, res), self.starts, axis=0)
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g[:, :, None])[:, :, 0]
            dR = Rotation.from_rotvec(delta[:, :3]).as_matrix()
            R = dR @ R
            t = np.einsum("nij,nj->ni", dR, t) + delta[:, 3:]
            if np.abs(delta).max() < 1e-10:
                iterations = it + 1
        return np.add.reduceat(np.sum(res ** 2, axis=1), self.starts)


def _minimise(cost, lo: float, hi: float, step: float, tol: float) -> float:
    """The minimum of ``cost`` over [lo, hi]: a grid of ``step``, then golden section on
    the best cell's bracket down to ``tol``."""
    grid = np.arange(lo, hi + 1e-12, step)
    costs = np.array([cost(o) for o in grid])
    best = int(np.argmin(costs))
    a, b = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    g = (np.sqrt(5) - 1) / 2
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = cost(x1), cost(x2)
    while b - a > tol:
        if f1 < f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = cost(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = cost(x2)
    return 0.5 * (a + b)


def offset_uncertainty(t_s: np.ndarray, c_lo: np.ndarray, c_mid: np.ndarray, c_hi: np.ndarray, h: float,
                       n_res: int, n_params: int, block_s: float = OFFSET_BLOCK_S) -> float:
    """1-sigma uncertainty [s] of an offset at the minimum of a sum of per-frame costs,
    from each frame's cost at the minimum and ``h`` [s] either side (``c_*`` (n,), frames
    at times ``t_s`` (n,) [s]). The larger of: the curvature of the total cost with the
    fit's own noise level (``n_res`` residuals, ``n_params`` parameters), and the spread of
    the per-frame slopes between blocks of ``block_s`` (a sandwich estimate: it holds
    when neighbouring frames' errors are alike and the noise is not what the model
    says)."""
    slope = (c_hi - c_lo) / (2 * h)
    curvature = float(np.sum(c_lo + c_hi - 2 * c_mid) / h ** 2)
    if not curvature > 0:
        return float("inf")
    scale = float(np.sum(c_mid)) / max(n_res - n_params, 1)
    model = np.sqrt(2.0 * scale / curvature)
    # the slopes summed per block; the estimate moves by -sum(slopes) / curvature
    blocks = np.floor((np.asarray(t_s) - np.min(t_s)) / block_s).astype(int)
    g = np.bincount(blocks, weights=slope)
    g = g[np.bincount(blocks) > 0]
    nb = len(g)
    sandwich = np.sqrt(nb / max(nb - 1, 1) * np.sum((g - g.mean()) ** 2)) / curvature if nb > 1 else np.inf
    return float(max(model, sandwich))


def estimate_time_offset(records, tracker, timing: CameraTiming = CameraTiming(), search_s: float = 0.025,
                         half_window_s: float = 0.075, min_speed_m_s: float = 0.02,
                         max_sigma_s: float = 0.5e-3) -> OffsetEstimate:
    """The right camera's clock offset that best fits the moving tool's outlines: the
    weighted reprojection cost of every pose refined at its left frame's time, as a
    function of the offset, searched over ``timing.time_offset_s +- search_s`` and
    refined to its minimum; then the poses and their motion are refined again with that
    offset and the minimum is looked for once more near it (the motion fitted to poses
    made with a wrong offset is slightly wrong too). Only frames where the tip moves
    faster than ``min_speed_m_s`` count. The uncertainty: :func:`offset_uncertainty` and
    OFFSET_SYSTEMATIC_S.
    Raises InputError when the tool hardly moved or the minimum is not sharp enough
    (uncertainty over ``max_sigma_s``): a still tool says nothing about the offset."""
    usable = [r for r in records if r.observations]
    if len(usable) < 5:
        raise InputError(f"clock offset: {len(usable)} frame pairs with a pose; at least 5 are needed")
    Ts = [r.pose.T_cam_tool for r in usable]
    Ts, _, motions = _refine_all(usable, tracker, timing, half_window_s, Ts)
    speeds = np.array([motions[i].speed_m_s if motions.get(i) is not None else 0.0 for i in range(len(usable))])
    median_speed = float(np.median(speeds))
    moving_idx = [i for i, s in enumerate(speeds) if s > min_speed_m_s]
    if len(moving_idx) < 10:
        raise InputError(f"clock offset: the tool hardly moved (median speed {median_speed * 1e3:.1f} mm/s, "
                         f"{len(moving_idx)} frames faster than {min_speed_m_s * 1e3:.0f} mm/s): a still tool says "
                         "nothing about the cameras' clock offset; record the tool moving (0.1-0.3 m/s) or give it "
                         "(--time-offset-ms)")
    moving = [usable[i] for i in moving_idx]
    c0 = timing.time_offset_s
    offset, lo, hi, step, tol = c0, c0 - search_s, c0 + search_s, 2.5e-3, 0.1e-3
    for _ in range(2):
        Tm, mm = [Ts[i] for i in moving_idx], [motions[i] for i in moving_idx]

        costs = _FrameCosts(moving, Tm, mm, tracker, timing)

        def cost(o, costs=costs):
            return float(np.sum(costs(o)))

        offset = _minimise(cost, lo, hi, step, tol)
        if abs(offset - c0) > search_s - 1e-3:
            raise InputError(f"clock offset: the best fit {offset * 1e3:+.1f} ms is at the edge of the search "
                             f"({c0 * 1e3:+.1f} +- {search_s * 1e3:.0f} ms); the cameras' clocks differ more than that")
        # the poses and their motion again with this offset, the search again near it
        Ts, _, motions = _refine_all(usable, tracker, replace(timing, time_offset_s=offset), half_window_s, Ts)
        lo, hi, step, tol = offset - 1.5e-3, offset + 1.5e-3, 0.75e-3, 0.01e-3
    Tm, mm = [Ts[i] for i in moving_idx], [motions[i] for i in moving_idx]
    h = 1.0e-3
    costs = _FrameCosts(moving, Tm, mm, tracker, timing)
    c_lo, c_mid, c_hi = (costs(o) for o in (offset - h, offset, offset + h))
    n_res = sum(2 * len(r.observations) for r in moving)
    statistical = offset_uncertainty(np.array([r.t_s for r in moving]), c_lo, c_mid, c_hi, h, n_res,
                                     6 * len(moving) + 1)
    sigma = float(np.hypot(statistical, OFFSET_SYSTEMATIC_S))
    if not sigma <= max_sigma_s:
        raise InputError(f"clock offset: not determined by this recording (uncertainty {sigma * 1e3:.2f} ms, "
                         f"{len(moving_idx)} moving frames, median speed {median_speed * 1e3:.0f} mm/s); record the "
                         "tool moving in all directions or give it (--time-offset-ms)")
    return OffsetEstimate(float(offset), sigma, len(moving_idx), median_speed, statistical)


# ------------------------------------------------------------------------ recordings

@dataclass(frozen=True, eq=False)
class OfflineTrack:
    """A whole recording tracked (:func:`track_recording`).

    records : what the live pass kept per pair; poses : per pair, the pose at the left
    frame's time refined with the motion on both sides; timing : the timing used (with
    the estimated offset); offset : the estimate, None when not estimated; offset_note :
    why not, when it was asked for and could not be made
    """

    records: list
    poses: list
    timing: CameraTiming
    offset: OffsetEstimate | None
    offset_note: str = ""


def _track_pass(source, tracker, timing: CameraTiming, compensate: bool, progress) -> TimedTracker:
    """One pass of a TimedTracker over every pair of ``source`` (opened here)."""
    from ..errors import TrackingError
    from .sources import check_size
    tt = TimedTracker(tracker, timing, compensate=compensate)
    rig = tracker.rig
    with source:
        while True:
            pair = source.read()
            if pair is None:
                break
            check_size(pair, rig.left.width, rig.left.height, source.name)
            try:
                tt.track(pair)
            except TrackingError as e:
                raise InputError(f"{source.name}, pair {pair.index}: {e}") from None
            if progress is not None:
                progress(len(tt.records))
    return tt


#: A clock offset estimated this far [s] from the one the pairs were tracked with is
#: estimated again from a second pass tracked with it (see track_recording).
RETRACK_OFFSET_S = 0.1e-3


def track_recording(source, tracker, timing: CameraTiming = CameraTiming(), *, estimate_offset: bool = True,
                    compensate: bool = True, progress=None) -> OfflineTrack:
    """Track every pair of a finite ``source`` (opened here, and again for a second
    pass); estimate the clock offset from the moving tool when ``estimate_offset`` (else
    keep ``timing``'s), then refine every pose at its left frame's time.

    The outlines are measured where the tracker expects them, and those expectations of
    the right camera's depend on the offset: measured with a wrong one they keep a trace
    of it (0.49 ms of a 7 ms offset on the synthetic rig). So when the estimate differs
    from the offset tracked with by more than RETRACK_OFFSET_S, the source is tracked
    again with the estimate and the offset estimated again from that pass (0.22 ms off).
    ``progress(pairs done)`` after each pair. Frames of another size than the calibration
    raise InputError."""
    tt = _track_pass(source, tracker, timing, compensate, progress)
    offset, note = None, ""
    if estimate_offset and compensate:
        try:
            offset = estimate_time_offset(tt.records, tracker, timing)
            if abs(offset.offset_s - timing.time_offset_s) > RETRACK_OFFSET_S:
                first = replace(timing, time_offset_s=offset.offset_s)
                tt = _track_pass(source, tracker, first, compensate, progress)
                offset = estimate_time_offset(tt.records, tracker, first)
            timing = replace(timing, time_offset_s=offset.offset_s)
        except InputError as e:
            offset, note = None, str(e)
    poses = refine_records(tt.records, tracker, timing) if compensate else [r.pose for r in tt.records]
    return OfflineTrack(tt.records, poses, timing, offset, note)
