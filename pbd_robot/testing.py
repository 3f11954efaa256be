"""Synthetic fixtures with their ground truth, shared by the tests and the benchmarks (the
tests use the same generators on small sets):

- :func:`synthetic_demo` — a noisy demonstration (a smooth path in front of the robot, tool
  pointing down with a slowly varying tilt and yaw, seen by a camera at a known
  ``T_base_cam``; tremor noise, optional outliers, idle time at the ends, dwells at known
  poses for the waypoint form);
- :func:`waypoint_trajectory` — a valid joint-move Trajectory of a given length;
- kinematics pose sets: :func:`random_joints` (reachable poses are their FK, ground truth q
  known), :func:`beyond_reach_poses` (TCP farther from the shoulder than the sum of all
  link offsets, |a2| + |a3| + d4 + d5 + d6 + |TCP offset|, so no joint values reach them),
  :func:`outside_limits_poses` (reachable only outside a reduced base-joint range; why,
  below), :func:`demo_path` (FK of a smooth joint curve kept away from every singularity,
  hence on one branch, plus tracking noise);
- a hand-eye cell: :func:`random_handeye_truth`, :func:`simulate_pairs` (robot-held calibration),
  :func:`simulate_touch` (touched points), with the noise of ``*_NOISE_*``.

Only reachable outside the limits: a reduced-limit model (base joint within
[-pi/4, pi/4]) and poses whose wrist centre p5 lies at an azimuth psi in
[pi/4 + m, 3pi/4 - m]. Every UR solution satisfies p5 . z1 = d4 with
z1 = (sin q1, -cos q1, 0), i.e. r sin(q1 - psi) = d4 > 0, so q1 is in (psi, psi + pi)
(mod 2 pi), which never meets [-pi/4, pi/4] (mod 2 pi). The poses are FK of joints
within the full limits, so they are reachable by the full model only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .demonstration import Demonstration
from .errors import InputError
from .geometry import inv_T, look_at, make_T, min_jerk, random_rotation, rotvec_from_matrix, transform_points
from .handeye import generate_calibration_poses
from .kinematics import RobotModel
from .limits import JointLimits


# -------------------------------------------------------------------------------------
# demonstrations
# -------------------------------------------------------------------------------------

WORK_CENTRE_M = np.array([0.45, 0.05, 0.25])   # in front of a UR5e, in its base frame


def synthetic_T_base_cam() -> np.ndarray:
    """A camera 1.5 m from the work area, looking at it (OpenCV optical frame) (4, 4) [m]."""
    eye = np.array([1.3, -0.9, 1.0])
    return make_T(look_at(eye, WORK_CENTRE_M), eye)


@dataclass(frozen=True, eq=False)
class SyntheticDemo:
    demo: Demonstration
    T_base_cam: np.ndarray          # (4, 4)
    T_base_tcp_true: np.ndarray     # (N, 4, 4) noise-free TCP poses (TCP = tool tip)
    waypoints_true: np.ndarray      # (W, 4, 4) dwell poses (waypoint form), else (0, 4, 4)
    outliers: np.ndarray            # (N,) bool, samples corrupted on purpose


def _tool_down(yaw: np.ndarray, tilt_x: np.ndarray, tilt_y: np.ndarray) -> np.ndarray:
    """(N, 3, 3) tool orientations: z pointing down (-z of the base), turned by yaw about
    the vertical and tilted by tilt_x, tilt_y [rad]."""
    return (Rotation.from_euler("z", np.asarray(yaw)[:, None]) * Rotation.from_euler("xy", np.stack([tilt_x, tilt_y], 1))
            * Rotation.from_euler("x", np.pi)).as_matrix()


def synthetic_demo(rng: np.random.Generator, form: str = "continuous", *, n_samples: int = 900,
                   rate_hz: float = 60.0, noise_m: float = 0.15e-3, noise_rad: float = math.radians(0.1),
                   sway_m: float = 0.15e-3, idle_s: float = 1.0, n_waypoints: int = 4, dwell_s: float = 1.0,
                   n_outliers: int = 0, n_poor: int = 0, size_m: float = 0.12,
                   curviness: float = 1.0, centre_m=WORK_CENTRE_M) -> SyntheticDemo:
    """A noisy demonstration with its ground truth.

    form "continuous": idle, one smooth closed-form curve (random sinusoids, amplitude
    about size_m, about `curviness` periods over the path, minimum-jerk time law), idle. form "waypoints": n_waypoints random poses
    near the work centre, a minimum-jerk move between consecutive ones and a dwell of
    dwell_s at each (n_samples is then set by the timing). Rates in Hz, noise as standard
    deviations [m], [rad].
    """
    dt = 1.0 / rate_hz
    if form == "continuous":
        t = np.arange(n_samples) * dt
        move = t[-1] - 2 * idle_s
        s = min_jerk((t - idle_s) / move)
        f = rng.uniform(0.6, 1.3, 3) * curviness
        ph = rng.uniform(0, 2 * np.pi, 3)
        amp = size_m * np.array([1.0, 1.2, 0.4]) * rng.uniform(0.7, 1.0, 3)
        P = np.asarray(centre_m, dtype=float) + amp * (np.sin(2 * np.pi * f * s[:, None] + ph) - np.sin(ph))
        yaw = math.radians(25) * np.sin(2 * np.pi * 0.7 * s + rng.uniform(0, 6))
        tx = math.radians(12) * np.sin(2 * np.pi * 0.5 * s + rng.uniform(0, 6))
        ty = math.radians(12) * np.sin(2 * np.pi * 0.9 * s + rng.uniform(0, 6))
        R = _tool_down(yaw, tx, ty)
        W = np.zeros((0, 4, 4))
    elif form == "waypoints":
        Pw = np.asarray(centre_m, dtype=float) + rng.uniform(-1, 1, (n_waypoints, 3)) * np.array([0.12, 0.15, 0.06])
        Rw = _tool_down(rng.uniform(-0.6, 0.6, n_waypoints), rng.uniform(-0.3, 0.3, n_waypoints),
                        rng.uniform(-0.3, 0.3, n_waypoints))
        W = np.stack([make_T(r, p) for r, p in zip(Rw, Pw)])
        move_s = 1.2
        pieces_P, pieces_R = [], []
        for i in range(n_waypoints):
            n_dwell = int(round(dwell_s * rate_hz))
            pieces_P.append(np.repeat(Pw[i][None], n_dwell, 0))
            pieces_R.append(np.repeat(Rw[i][None], n_dwell, 0))
            if i + 1 < n_waypoints:
                u = min_jerk(np.arange(1, int(round(move_s * rate_hz))) / (move_s * rate_hz))
                pieces_P.append(Pw[i] + u[:, None] * (Pw[i + 1] - Pw[i]))
                rv = (Rotation.from_matrix(Rw[i]).inv() * Rotation.from_matrix(Rw[i + 1])).as_rotvec()
                pieces_R.append((Rotation.from_matrix(Rw[i]) * Rotation.from_rotvec(u[:, None] * rv)).as_matrix())
        P, R = np.concatenate(pieces_P), np.concatenate(pieces_R)
        n_samples = len(P)
        t = np.arange(n_samples) * dt
    else:
        raise ValueError(f"form must be 'continuous' or 'waypoints', got {form!r}")

    T_true = np.repeat(np.eye(4)[None], n_samples, 0)
    T_true[:, :3, :3], T_true[:, :3, 3] = R, P
    # tremor: white noise + a sway at 8-12 Hz
    sway = sway_m * np.sin(2 * np.pi * rng.uniform(8, 12, 3) * t[:, None] + rng.uniform(0, 6, 3))
    P_noisy = P + rng.normal(0, noise_m, P.shape) + sway
    R_noisy = (Rotation.from_matrix(R) * Rotation.from_rotvec(rng.normal(0, noise_rad, (n_samples, 3)))).as_matrix()
    markers = np.full(n_samples, 5)
    residual = np.abs(rng.normal(1.5e-4, 0.3e-4, n_samples))
    reproj = np.abs(rng.normal(0.4, 0.1, n_samples))
    bad = np.zeros(n_samples, dtype=bool)
    inner = np.arange(5, n_samples - 5)
    if n_outliers:
        idx = rng.choice(inner, n_outliers, replace=False)
        bad[idx] = True
        jump = rng.normal(size=(n_outliers, 3))
        P_noisy[idx] += jump / np.linalg.norm(jump, axis=1, keepdims=True) * rng.uniform(0.01, 0.03, (n_outliers, 1))
        half = idx[: n_outliers // 2]
        R_noisy[half] = (Rotation.from_rotvec(rng.normal(size=(len(half), 3)) * 0.3) * Rotation.from_matrix(R_noisy[half])).as_matrix()
    if n_poor:
        idx = rng.choice(np.flatnonzero(~bad[inner]) + 5, n_poor, replace=False)
        bad[idx] = True
        residual[idx] = rng.uniform(2e-3, 5e-3, n_poor)
        P_noisy[idx] += rng.normal(0, 4e-3, (n_poor, 3))
    T_base_cam = synthetic_T_base_cam()
    T_cam_base = inv_T(T_base_cam)
    T_base_tool = np.repeat(np.eye(4)[None], n_samples, 0)
    T_base_tool[:, :3, :3], T_base_tool[:, :3, 3] = R_noisy, P_noisy
    demo = Demonstration.from_arrays(t, T_cam_base @ T_base_tool, markers=markers, residual_m=residual,
                                     reproj_px=reproj, metadata={"source": f"synthetic {form}"})
    return SyntheticDemo(demo, T_base_cam, T_true, W, bad)


def with_events(demo: Demonstration, events) -> Demonstration:
    """The samples of ``demo`` (poses, fit figures, waypoint flags) with the process events
    ``events`` ((time [s], name) pairs, as a trigger marks them) and nothing else."""
    return Demonstration.from_arrays(demo.times, demo.T_cam_tool, demo.markers, demo.residual_m, demo.reproj_px,
                                     demo.waypoint, events=events)


# -------------------------------------------------------------------------------------
# trajectories
# -------------------------------------------------------------------------------------

def waypoint_trajectory(model, duration_s: float, seed: int = 0, speed: float = 0.5, q_home=None):
    """A valid Trajectory of at least ``duration_s`` [s]: joint moves through random
    configurations within +-0.6 rad of ``q_home`` (default upper arm up, wrist down),
    |sin q3| and |sin q5| > 0.4, wrist centre > 0.15 m from the shoulder singularity,
    TCP at least 0.25 m above the base plane."""
    from .trajectory import JointLimits, Trajectory, concatenate, time_ptp
    rng = np.random.default_rng(seed)
    home = np.array([0.0, -1.9, 1.9, -1.57, -1.57, 0.0]) if q_home is None else np.asarray(q_home, float)
    lim = JointLimits.from_robot(model.limits).scaled(speed)
    parts, q, total = [], home, 0.0
    while total < duration_s:
        for _ in range(1000):
            cand = home + rng.uniform(-0.6, 0.6, 6)
            if (abs(math.sin(cand[2])) > 0.4 and abs(math.sin(cand[4])) > 0.4
                    and model.fk_tcp(cand)[2, 3] > 0.25 and model.singularity_measures(cand)[2] > 0.15):
                break
        else:
            raise InputError("no valid random configuration found")
        part = time_ptp(q, cand, lim, model.period_s)
        parts.append(part)
        total += (len(part.q) - 1) * model.period_s
        q = cand
    whole = concatenate(parts, model.period_s)
    T = np.stack([model.fk_tcp(x) for x in whole.q])
    n = len(whole.q)
    return Trajectory(robot=model.name, period_s=model.period_s, t=np.arange(n) * model.period_s, q=whole.q,
                      qd=whole.qd, qdd=whole.qdd, T_base_tcp=T, limits=lim, speed=speed, mode="waypoints",
                      demo_hash=f"bench seed {seed}", knots=np.asarray(whole.knot),
                      segments=("joint",) * (len(whole.knot) - 1))


# -------------------------------------------------------------------------------------
# kinematics pose sets
# -------------------------------------------------------------------------------------

def random_joints(robot: RobotModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 6) joints uniform within the robot's position limits [rad]."""
    return rng.uniform(robot.limits.q_min, robot.limits.q_max, size=(n, 6))


def reach_bound(robot: RobotModel) -> float:
    """Upper bound [m] of the TCP distance from the shoulder point (0, 0, d1) of a UR arm."""
    a, d = robot.dh.a, robot.dh.d
    return float(abs(a[1]) + abs(a[2]) + abs(d[3]) + abs(d[4]) + abs(d[5]) + np.linalg.norm(robot.T_flange_tcp[:3, 3]))


def beyond_reach_poses(robot: RobotModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) TCP poses farther than reach_bound + 10..500 mm from the shoulder."""
    shoulder = np.array([0.0, 0.0, robot.dh.d[0]])
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = reach_bound(robot) + rng.uniform(0.01, 0.5, size=n)
    return np.array([make_T(random_rotation(rng), shoulder + ui * di) for ui, di in zip(u, dist)])


def reduced_base_limits(robot: RobotModel, half_range: float = math.pi / 4) -> RobotModel:
    """The robot with the base joint limited to [-half_range, half_range]."""
    lim = robot.limits
    q_min, q_max = lim.q_min.copy(), lim.q_max.copy()
    q_min[0], q_max[0] = -half_range, half_range
    return robot.with_limits(JointLimits(q_min, q_max, lim.qd_max, lim.qdd_max, lim.qddd_max))


def outside_limits_poses(robot: RobotModel, n: int, rng: np.random.Generator,
                         margin: float = 0.05) -> tuple[RobotModel, np.ndarray]:
    """(reduced-limit model, (n, 4, 4) TCP poses reachable only with the base joint outside
    [-pi/4, pi/4]); see the module docstring for why."""
    reduced = reduced_base_limits(robot)
    d4, d6 = robot.dh.d[3], robot.dh.d[5]
    out = []
    while len(out) < n:
        for q in random_joints(robot, 4 * n, rng):
            T_flange = robot.fk(q)
            p5 = T_flange[:3, 3] - d6 * T_flange[:3, 2]
            psi = math.atan2(p5[1], p5[0])
            if math.pi / 4 + margin <= psi <= 3 * math.pi / 4 - margin and math.hypot(p5[0], p5[1]) > d4 + 0.01:
                out.append(T_flange @ robot.T_flange_tcp)
                if len(out) == n:
                    break
    return reduced, np.array(out)


def demo_path(robot: RobotModel, n: int, rng: np.random.Generator, period_s: float = 0.008,
              noise_m: float = 1e-4, noise_rad: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """A smooth demonstrated-like TCP path on one branch, away from singularities.

    Returns (T_base_tcp (n, 4, 4) with tracking noise, q_true (n, 6) of the noise-free path).
    Joints: sums of slow sines about an elbow-up, wrist-down configuration; the elbow
    stays in [1.1, 2.1] rad and wrist 2 in [-2.2, -0.9] rad.
    """
    t = np.arange(n) * period_s
    centre = np.array([0.0, -1.5, 1.6, -1.6, -1.57, 0.0])
    amp = np.array([0.8, 0.3, 0.45, 0.6, 0.6, 1.0])
    q = np.tile(centre, (n, 1))
    for k, f in enumerate((0.05, 0.13, 0.31)):
        phase = rng.uniform(0, 2 * np.pi, 6)
        q += (amp / (k + 1.5)) * np.sin(2 * np.pi * f * t[:, None] + phase)
    Ts = np.empty((n, 4, 4))
    for i in range(n):
        T = robot.fk_tcp(q[i])
        T_noise = make_T(random_rotation(rng, noise_rad), rng.normal(0.0, noise_m / math.sqrt(3), 3))
        Ts[i] = T @ T_noise
    return Ts, q


def pose_errors(T: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(position error [m], rotation error [rad]) of two poses; the angle from the rotation
    vector, accurate down to 1e-16 rad (an arccos of the trace is not, below 1e-8 rad)."""
    dp = float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]))
    return dp, float(np.linalg.norm(rotvec_from_matrix(T[:3, :3].T @ T_ref[:3, :3])))


# -------------------------------------------------------------------------------------
# a hand-eye cell
# -------------------------------------------------------------------------------------

TRACKER_NOISE_M = 0.3e-3
TRACKER_NOISE_RAD = math.radians(0.2)
ROBOT_NOISE_M = 0.1e-3
ROBOT_NOISE_RAD = math.radians(0.01)
OUTLIER_M = 10e-3
OUTLIER_RAD = math.radians(2.0)
TOUCH_CAM_NOISE_M = 0.3e-3
TOUCH_BASE_NOISE_M = 0.2e-3


@dataclass(frozen=True, eq=False)
class HandEyeTruth:
    """Ground truth of a random camera-to-robot calibration problem (not the fixed synthetic
    cell of :class:`pbd_robot.sim.operator.SyntheticCell`, which the rig renders).

    T_base_cam : (4, 4) left camera in the base frame [m]
    T_flange_tool : (4, 4) teaching tool on the flange [m]
    center_base : (3,) workspace centre the poses are generated around [m]
    """
    T_base_cam: np.ndarray
    T_flange_tool: np.ndarray
    center_base: np.ndarray


def random_handeye_truth(rng: np.random.Generator) -> HandEyeTruth:
    """A camera 1.4-1.6 m from a workspace centre near (0.45, 0, 0.25) m, within +/-40 deg of
    the base x axis, and a tool 0.10-0.20 m out from the flange at a random turn."""
    center = np.array([0.45, 0.0, 0.25]) + rng.uniform(-0.05, 0.05, 3)
    az = math.radians(rng.uniform(-40.0, 40.0))
    dist = rng.uniform(1.4, 1.6)
    height = rng.uniform(0.5, 0.9)
    horiz = math.sqrt(dist ** 2 - height ** 2)
    eye = np.array([horiz * math.cos(az), horiz * math.sin(az), height])
    T_base_cam = make_T(look_at(eye, center), eye)
    offset = np.array([*rng.uniform(-0.03, 0.03, 2), rng.uniform(0.10, 0.20)])
    R_ft = Rotation.from_rotvec([0, 0, rng.uniform(-math.pi, math.pi)]).as_matrix() @ \
        Rotation.from_rotvec(np.append(rng.normal(size=2), 0.0) * math.radians(5)).as_matrix()
    return HandEyeTruth(T_base_cam, make_T(R_ft, offset), center)


def ur5e_like_reachable(T_base_flange: np.ndarray) -> bool:
    """A UR5e-sized reach shell: the flange 0.25-0.85 m from the shoulder (0.163 m above
    the base) and above the table. A stand-in for IK, good enough for a synthetic cell."""
    d = np.linalg.norm(T_base_flange[:3, 3] - [0.0, 0.0, 0.163])
    return bool(0.25 <= d <= 0.85 and T_base_flange[2, 3] > 0.05)


def visible(T_base_cam: np.ndarray, T_base_tool: np.ndarray, half_fov_rad: float = math.radians(30.0)) -> bool:
    p = transform_points(inv_T(T_base_cam), T_base_tool[None, :3, 3])[0]
    return bool(p[2] > 0.3 and math.atan2(math.hypot(p[0], p[1]), p[2]) < half_fov_rad)


def _noisy(T: np.ndarray, rng, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """T @ exp(delta): per-axis Gaussian rotation and translation in T's own (moving) frame."""
    d = make_T(Rotation.from_rotvec(rng.normal(scale=sigma_rad, size=3)).as_matrix(), rng.normal(scale=sigma_m, size=3))
    return T @ d


def _gross(T: np.ndarray, rng, offset_m: float, angle_rad: float) -> np.ndarray:
    u, w = rng.normal(size=3), rng.normal(size=3)
    return T @ make_T(Rotation.from_rotvec(w / np.linalg.norm(w) * angle_rad).as_matrix(), u / np.linalg.norm(u) * offset_m)


def simulate_pairs(cell: HandEyeTruth, rng: np.random.Generator, n: int = 15,
                   outlier: int | None = None, tracker_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Noisy (T_base_flange (n, 4, 4), T_cam_tool (n, 4, 4)) for a robot-held calibration;
    pair ``outlier`` (if given) is grossly wrong; the tracker's noise is ``tracker_scale``
    times TRACKER_NOISE_M / TRACKER_NOISE_RAD (the solver's prior stays at 1x)."""
    X = cell.T_flange_tool
    guess = make_T(np.eye(3), [0.0, 0.0, 0.15])   # what the user knows of the tool mount

    def ok(T):
        return ur5e_like_reachable(T) and visible(cell.T_base_cam, T @ X)

    A_true = np.array(generate_calibration_poses(cell.center_base, n, T_flange_tool=guess, reachable=ok,
                                                 seed=int(rng.integers(1 << 31))))
    B_true = np.array([inv_T(cell.T_base_cam) @ A @ X for A in A_true])
    A = np.array([_noisy(T, rng, ROBOT_NOISE_M, ROBOT_NOISE_RAD) for T in A_true])
    B = np.array([_noisy(T, rng, tracker_scale * TRACKER_NOISE_M, tracker_scale * TRACKER_NOISE_RAD) for T in B_true])
    if outlier is not None:
        B[outlier] = _gross(B[outlier], rng, OUTLIER_M, OUTLIER_RAD)
    return A, B


def simulate_touch(cell: HandEyeTruth, rng: np.random.Generator, n: int = 8,
                   outlier: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noisy (P_base (n, 3), P_cam (n, 3)) touched points; point ``outlier`` is off by 10 mm."""
    P = cell.center_base + rng.uniform(-0.5, 0.5, (n, 3)) * [0.5, 0.5, 0.25]
    P_base = P + rng.normal(scale=TOUCH_BASE_NOISE_M, size=P.shape)
    P_cam = transform_points(inv_T(cell.T_base_cam), P) + rng.normal(scale=TOUCH_CAM_NOISE_M, size=P.shape)
    if outlier is not None:
        u = rng.normal(size=3)
        P_cam[outlier] += u / np.linalg.norm(u) * OUTLIER_M
    return P_base, P_cam
