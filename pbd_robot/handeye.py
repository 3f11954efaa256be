"""Camera-to-robot calibration with the cameras fixed in the cell (eye-to-hand).

Two ways to find ``T_base_cam`` (left camera optical frame in the robot base frame):

* **robot-held tool** (:func:`calibrate_robot_held`): the teaching tool is bolted to the
  flange and the robot visits N poses. Each pair (``T_base_flange_i`` from the robot,
  ``T_cam_tool_i`` from the tracker) satisfies

      T_base_flange_i @ T_flange_tool = T_base_cam @ T_cam_tool_i        (A_i X = Z B_i)

  with two unknowns, ``T_base_cam`` (Z) and ``T_flange_tool`` (X). A closed form
  (Kronecker product for the rotations, linear least squares for the translations, made
  robust by trying subsets) starts a nonlinear least-squares fit over all pairs on
  SO(3) x R^3 local coordinates: tool-tip position residuals [m] and rotation residuals
  [rad], each divided by its expected noise, with a soft-L1 loss at three standard
  deviations. Pairs that disagree with the rest are dropped one at a time, worst first,
  and named. A leave-one-out refit gives the spread of ``T_base_cam``.
* **touch points** (:func:`calibrate_touch_points`): the same N >= 4 physical points are
  touched with the tool tip (``p_cam``) and with the robot's TCP (``p_base``); a rigid
  point registration (Kabsch) gives ``T_base_cam``.

Both return a :class:`HandEyeResult`; :func:`~pbd_robot.handeye_files.save_handeye` /
:func:`~pbd_robot.handeye_files.load_handeye` keep it in ``calib/handeye.yaml`` (format
``pbd-robot.handeye``, version 1; every field in docs/formats.md), and
:mod:`pbd_robot.handeye_files` reads the recorded samples and touch points too. Frames as in docs/frames.md: ``tool`` origin at the pointer tip,
``flange`` = UR tool0.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from .errors import CalibrationError, InputError
from .geometry import inv_T, is_rigid, make_T, pose_error, transform_points
from .pose import kabsch

METHOD_ROBOT_HELD = "robot-held-tool"
METHOD_TOUCH = "touch-points"
METHOD_SYNTHETIC = "synthetic-truth"     # the synthetic cell's true camera pose (calib/handeye.yaml shipped)
METHODS = (METHOD_ROBOT_HELD, METHOD_TOUCH, METHOD_SYNTHETIC)

MIN_PAIRS = 5            # robot-held: 3 determine the unknowns; 5 leave room to find a bad one
MIN_POINTS = 4           # touch points
RIGID_TOL = 1e-4         # orthonormality tolerance for poses read from files (6-decimal JSON is fine)
_OUTLIER_P = 0.9999      # chi-square quantile beyond which a sample is called an outlier


@dataclass(frozen=True)
class ExpectedNoise:
    """Expected per-axis standard deviation of a pair's disagreement, tracker and robot
    together: ``position_m`` of the tool tip [m], ``rotation_rad`` of the tool axes [rad].
    Sets the weight between position and rotation residuals, the robust-loss scale and
    the outlier threshold (which grows when the data are noisier than this)."""
    position_m: float = 0.3e-3
    rotation_rad: float = math.radians(0.2)

    def __post_init__(self):
        if not (self.position_m > 0 and self.rotation_rad > 0 and math.isfinite(self.position_m)
                and math.isfinite(self.rotation_rad)):
            raise InputError(f"expected noise must be positive and finite, got {self.position_m} m, {self.rotation_rad} rad")


@dataclass(frozen=True)
class SampleResidual:
    """How one sample agrees with the calibration.

    index : 0-based position of the sample in the input
    label : where it came from (``samples.jsonl line 7``)
    position_m : tool-tip (robot-held) or point (touch) disagreement [m]
    rotation_rad : tool-axes disagreement [rad]; None for touch points
    used : False if the sample was dropped as an outlier; ``reason`` says why
    """
    index: int
    label: str
    position_m: float
    rotation_rad: float | None
    used: bool
    reason: str = ""


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    """A camera-to-robot calibration and the figures to judge it.

    T_base_cam : (4, 4) left camera optical frame in the robot base frame [m]
    T_flange_tool : (4, 4) teaching tool on the flange [m] (robot-held method; synthetic-truth: the
        synthetic cell's tool mount), else None
    residuals : one per input sample, dropped ones included (``used=False``)
    rms_position_m, rms_rotation_rad : RMS over the used samples [m], [rad] (rotation None for touch)
    loo_spread_m, loo_spread_rad : largest change of T_base_cam when one used sample is
        left out [m], [rad]; ``loo_worst`` names that sample
    warnings : things the operator should look at (pose diversity, geometry, noise)
    date : ISO 8601 time of the calibration
    source_kind : where the samples' tool poses came from (the samples file's header):
        ``synthetic`` (the synthetic rig) or ``cameras``; "" when not recorded
    """
    method: str
    T_base_cam: np.ndarray
    T_flange_tool: np.ndarray | None
    residuals: tuple[SampleResidual, ...]
    rms_position_m: float
    rms_rotation_rad: float | None
    loo_spread_m: float
    loo_spread_rad: float
    loo_worst: str
    warnings: tuple[str, ...]
    date: str
    source_kind: str = ""

    @property
    def used(self) -> tuple[SampleResidual, ...]:
        return tuple(r for r in self.residuals if r.used)

    @property
    def dropped(self) -> tuple[SampleResidual, ...]:
        return tuple(r for r in self.residuals if not r.used)


# ---------------------------------------------------------------------------------------
# input checks


def _labels(labels: Sequence[str] | None, n: int, what: str) -> list[str]:
    if labels is None:
        return [f"{what} {i}" for i in range(n)]
    labels = [str(s) for s in labels]
    if len(labels) != n:
        raise InputError(f"{len(labels)} labels given for {n} {what}s")
    return labels


def _check_poses(T: np.ndarray, labels: list[str], name: str) -> np.ndarray:
    """(N, 4, 4) rigid poses, rotation re-orthonormalised; names the sample otherwise."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"{name} must be an (N, 4, 4) array of poses, got shape {T.shape}")
    out = T.copy()
    for i, Ti in enumerate(T):
        if not np.all(np.isfinite(Ti)):
            raise InputError(f"{labels[i]}: {name} contains NaN or infinite values")
        if not is_rigid(Ti, RIGID_TOL):
            R = Ti[:3, :3]
            raise InputError(
                f"{labels[i]}: {name} is not a rigid transform (expected an orthonormal rotation with det +1 "
                f"and last row 0 0 0 1; |R^T R - I| = {np.abs(R.T @ R - np.eye(3)).max():.2g}, "
                f"det R = {np.linalg.det(R):.4g}, last row {np.round(Ti[3], 4).tolist()})")
        U, _, Vt = np.linalg.svd(Ti[:3, :3])
        out[i, :3, :3] = U @ Vt
        out[i, 3] = [0.0, 0.0, 0.0, 1.0]
    return out


def pose_diversity(R: np.ndarray) -> tuple[float, float]:
    """How much a set of orientations differ, for hand-eye calibration.

    R : (N, 3, 3) or (N, 4, 4) flange orientations in the base frame.
    Returns (range [rad], axis spread [rad]): the largest rotation between two poses, and
    how far the axes of the relative rotations R_i^T R_j spread out of a common direction
    (arctan sqrt(l2 / l1) of the angle-weighted axis scatter matrix: 0 when all are about
    one axis, 45 deg when two equal rotations are about perpendicular axes).
    """
    R = np.asarray(R, dtype=np.float64)[:, :3, :3]
    i, j = np.triu_indices(len(R), 1)
    if len(i) == 0:
        return 0.0, 0.0
    r = Rotation.from_matrix(np.swapaxes(R[i], 1, 2) @ R[j]).as_rotvec()
    M = r.T @ r
    lam = np.sort(np.linalg.eigvalsh(M))[::-1]
    rng = float(np.max(np.linalg.norm(r, axis=1)))
    spread = float(np.arctan(np.sqrt(max(lam[1], 0.0) / lam[0]))) if lam[0] > 0 else 0.0
    return rng, spread


def _diversity_findings(T_base_flange: np.ndarray) -> list[str]:
    """Warnings on the robot poses; raises CalibrationError when they cannot determine the result."""
    rng, spread = pose_diversity(T_base_flange)
    if rng < math.radians(3.0):
        raise CalibrationError(
            f"the flange orientation changes by only {math.degrees(rng):.1f} deg over the samples; "
            "hand-eye calibration needs rotations of tens of degrees about at least two different axes")
    if spread < math.radians(1.0):
        raise CalibrationError(
            f"all rotations between the samples are about one axis (axis spread {math.degrees(spread):.2f} deg); "
            "the offset along that axis cannot be found: tilt the tool about a second axis too")
    warnings = []
    if rng < math.radians(30.0):
        warnings.append(f"small rotation range: the flange orientation varies by only {math.degrees(rng):.0f} deg "
                        "(aim for 30-60 deg)")
    if spread < math.radians(10.0):
        warnings.append(f"rotation axes nearly parallel (axis spread {math.degrees(spread):.1f} deg, aim for > 10 deg): "
                        "tilt the tool about more than one axis")
    return warnings


# ---------------------------------------------------------------------------------------
# robot-held tool: A_i X = Z B_i, A_i = T_base_flange_i, X = T_flange_tool, Z = T_base_cam, B_i = T_cam_tool_i


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt


def closed_form_axzb(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form solution of A_i X = Z B_i (rotations by the Kronecker product, then
    translations by linear least squares).

    A, B : (N, 4, 4) with N >= 3; returns (X, Z) (4, 4). Not robust to outliers.
    """
    RA, RB = A[:, :3, :3], B[:, :3, :3]
    I3 = np.eye(3)
    # row-major vec: vec(RA RX) = (RA kron I) vec(RX), vec(RZ RB) = (I kron RB^T) vec(RZ)
    K = np.concatenate([np.concatenate([np.kron(Ra, I3), -np.kron(I3, Rb.T)], axis=1) for Ra, Rb in zip(RA, RB)])
    v = np.linalg.svd(K)[2][-1]
    Xr, Zr = v[:9].reshape(3, 3), v[9:].reshape(3, 3)
    if np.linalg.det(Zr) < 0:
        Xr, Zr = -Xr, -Zr
    RX, RZ = _project_so3(Xr), _project_so3(Zr)
    # RA tX + tA = RZ tB + tZ  ->  [RA, -I] [tX; tZ] = RZ tB - tA
    M = np.concatenate([np.concatenate([Ra, -I3], axis=1) for Ra in RA])
    rhs = np.concatenate([RZ @ B[k, :3, 3] - A[k, :3, 3] for k in range(len(A))])
    t = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return make_T(RX, t[:3]), make_T(RZ, t[3:])


def _pair_errors(A, B, X, Z) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair disagreement of T_base_tool via the robot (A X) and via the camera (Z B):
    tool-tip offset (N, 3) in the base frame [m], rotation vector (N, 3) in the tool frame [rad]."""
    L = A @ X
    Rt = Z @ B
    dp = L[:, :3, 3] - Rt[:, :3, 3]
    dr = Rotation.from_matrix(np.swapaxes(L[:, :3, :3], 1, 2) @ Rt[:, :3, :3]).as_rotvec()
    return dp, dr


def _d2(A, B, X, Z, noise: ExpectedNoise) -> np.ndarray:
    """(N,) squared normalised disagreement (chi-square with 6 dof under the noise model)."""
    dp, dr = _pair_errors(A, B, X, Z)
    return np.sum(dp ** 2, axis=1) / noise.position_m ** 2 + np.sum(dr ** 2, axis=1) / noise.rotation_rad ** 2


def _perturb(T0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Local SE(3) coordinates: rotation R0 exp([w]) and translation t0 + v; p = (w, v)."""
    return make_T(T0[:3, :3] @ Rotation.from_rotvec(p[:3]).as_matrix(), T0[:3, 3] + p[3:6])


def _refine(A, B, X0, Z0, noise: ExpectedNoise) -> tuple[np.ndarray, np.ndarray]:
    """Nonlinear least squares over the pairs: tip residuals [m] / sigma_p and rotation
    residuals [rad] / sigma_r, soft-L1 loss with its knee at 3 sigma."""
    def fun(p):
        dp, dr = _pair_errors(A, B, _perturb(X0, p[:6]), _perturb(Z0, p[6:]))
        return np.concatenate([dp.ravel() / noise.position_m, dr.ravel() / noise.rotation_rad])

    sol = least_squares(fun, np.zeros(12), loss="soft_l1", f_scale=3.0, x_scale="jac", method="trf")
    return _perturb(X0, sol.x[:6]), _perturb(Z0, sol.x[6:])


def _robust_start(A, B, noise: ExpectedNoise, n_subsets: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Closed form on all pairs and on subsets of 4 (fixed seed, so the result is
    repeatable); keep the candidate with the lowest median disagreement."""
    n = len(A)
    candidates = [closed_form_axzb(A, B)]
    if n > 5:
        rng = np.random.default_rng(0)
        for _ in range(n_subsets):
            idx = rng.choice(n, size=4, replace=False)
            candidates.append(closed_form_axzb(A[idx], B[idx]))
    scores = [np.median(_d2(A, B, X, Z, noise)) for X, Z in candidates]
    return candidates[int(np.argmin(scores))]


def _chi2_scale(d2: np.ndarray, dof: int) -> float:
    """Factor by which the data are noisier than expected (>= 1), from the median."""
    return max(1.0, float(np.median(d2)) / chi2.median(dof))


def calibrate_robot_held(T_base_flange: np.ndarray, T_cam_tool: np.ndarray, *,
                         labels: Sequence[str] | None = None, noise: ExpectedNoise = ExpectedNoise(),
                         drop_outliers: bool = True, leave_one_out: bool = True) -> HandEyeResult:
    """Calibrate T_base_cam (and T_flange_tool) from robot poses and tracked tool poses.

    T_base_flange : (N, 4, 4) flange (UR tool0) in the base frame, from the robot [m]
    T_cam_tool : (N, 4, 4) teaching tool in the left camera frame, from the tracker [m]
    labels : N names used in messages (e.g. ``samples.jsonl line 7``); default ``pair i``
    noise : expected disagreement of a good pair (weights, loss scale, outlier threshold)
    drop_outliers : drop pairs that disagree with the rest, worst first, at most a third
    leave_one_out : compute the leave-one-out spread (N extra fits)

    Raises InputError for malformed poses (naming the sample) and CalibrationError for
    too few pairs or poses that cannot determine the calibration.
    """
    if np.ndim(T_base_flange) != 3 or np.ndim(T_cam_tool) != 3 or len(T_base_flange) != len(T_cam_tool):
        raise InputError(f"T_base_flange and T_cam_tool must both be (N, 4, 4) with the same N, got shapes "
                         f"{np.shape(T_base_flange)} and {np.shape(T_cam_tool)}")
    n = len(T_base_flange)
    names = _labels(labels, n, "pair")
    A = _check_poses(T_base_flange, names, "T_base_flange")
    B = _check_poses(T_cam_tool, names, "T_cam_tool")
    if n < MIN_PAIRS:
        raise CalibrationError(f"{n} pose pairs given; the robot-held calibration needs at least {MIN_PAIRS} "
                               "(15 or more recommended)")
    warnings = _diversity_findings(A)
    if n < 10:
        warnings.append(f"only {n} pose pairs: 15 or more give a steadier result and better outlier detection")

    X, Z = _robust_start(A, B, noise)
    active = np.ones(n, dtype=bool)
    reasons = [""] * n
    max_drop = min(n - MIN_PAIRS, n // 3) if drop_outliers else 0
    limit = chi2.ppf(_OUTLIER_P, 6)
    while True:
        X, Z = _refine(A[active], B[active], X, Z, noise)
        d2 = _d2(A, B, X, Z, noise)
        scale = _chi2_scale(d2[active], 6)
        cand = np.where(active & (d2 > scale * limit))[0]
        if len(cand) == 0:
            break
        if int((~active).sum()) >= max_drop:
            if drop_outliers:
                warnings.append(f"{len(cand)} more pairs disagree with the rest beyond the outlier threshold "
                                f"but no more than {max_drop} are dropped: check that the tool is rigid on the flange "
                                "and that each robot pose was read when the robot stood still")
            break
        active[int(cand[np.argmax(d2[cand])])] = False

    dp, dr = _pair_errors(A, B, X, Z)
    ep, er = np.linalg.norm(dp, axis=1), np.linalg.norm(dr, axis=1)
    for i in np.where(~active)[0]:
        reasons[i] = (f"disagrees with the fit of the others by {ep[i] * 1e3:.2f} mm / {math.degrees(er[i]):.2f} deg, "
                      f"{math.sqrt(d2[i] / scale / 6):.1f}x the expected noise (outlier threshold {math.sqrt(limit / 6):.1f}x)")
    residuals = tuple(SampleResidual(i, names[i], float(ep[i]), float(er[i]), bool(active[i]), reasons[i])
                      for i in range(n))
    rms_p = float(np.sqrt(np.mean(ep[active] ** 2)))
    rms_r = float(np.sqrt(np.mean(er[active] ** 2)))
    if rms_p > 3 * math.sqrt(3) * noise.position_m or rms_r > 3 * math.sqrt(3) * noise.rotation_rad:
        warnings.append(f"residuals (RMS {rms_p * 1e3:.2f} mm, {math.degrees(rms_r):.2f} deg) are over three times the "
                        f"expected noise ({noise.position_m * 1e3:.2f} mm, {math.degrees(noise.rotation_rad):.2f} deg per axis)")

    loo_m, loo_rad, loo_worst = 0.0, 0.0, ""
    if leave_one_out:
        idx = np.where(active)[0]
        for k in idx:
            keep = active.copy()
            keep[k] = False
            _, Zk = _refine(A[keep], B[keep], X, Z, noise)
            dt, drot = pose_error(Zk, Z)
            if dt > loo_m:
                loo_m, loo_worst = dt, names[k]
            loo_rad = max(loo_rad, drot)

    return HandEyeResult(METHOD_ROBOT_HELD, Z, X, residuals, rms_p, rms_r, loo_m, loo_rad, loo_worst,
                         tuple(warnings), _now())


# ---------------------------------------------------------------------------------------
# touch points


def _touch_geometry(P: np.ndarray) -> list[str]:
    """Warnings on the spread of touched points; raises CalibrationError when collinear."""
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False) / math.sqrt(len(P))  # RMS extent along the axes [m]
    if s[1] < 3e-3:
        raise CalibrationError(f"the touched points are (nearly) collinear (RMS {s[1] * 1e3:.1f} mm off their line); "
                               "the rotation about that line cannot be found: touch points off the line")
    warnings = []
    if s[1] < 0.15 * s[0] or s[1] < 0.02:
        warnings.append(f"touched points nearly collinear (RMS {s[1] * 1e3:.0f} mm off their line, "
                        f"{s[0] * 1e3:.0f} mm along it): spread them in two directions")
    if s[2] < 0.1 * s[1] or s[2] < 5e-3:
        warnings.append("touched points coplanar: fine for a rigid fit, but check the result at a point off the plane")
    if s[0] < 0.05:
        warnings.append(f"touched points span only {s[0] * 1e3:.0f} mm RMS: errors grow with distance from them")
    return warnings


def calibrate_touch_points(P_base: np.ndarray, P_cam: np.ndarray, *, labels: Sequence[str] | None = None,
                           noise_m: float = 0.5e-3, drop_outliers: bool = True) -> HandEyeResult:
    """Calibrate T_base_cam from points touched with the robot's TCP and the tool tip.

    P_base : (N, 3) the points touched with the robot's TCP, base frame [m]
    P_cam : (N, 3) the same points touched with the teaching tool's tip, camera frame [m]
    labels : N names used in messages; default ``point i``
    noise_m : expected per-axis disagreement of a good point [m] (sets the outlier threshold,
        which grows when the data are noisier than this)
    drop_outliers : drop points whose held-out residual is too large, worst first, while
        at least MIN_POINTS + 1 remain

    Raises InputError for malformed points and CalibrationError for fewer than 4 or collinear points.
    """
    names = _labels(labels, len(P_base), "point")
    P_base = np.asarray(P_base, dtype=np.float64)
    P_cam = np.asarray(P_cam, dtype=np.float64)
    if P_base.ndim != 2 or P_base.shape[1] != 3 or P_cam.shape != P_base.shape:
        raise InputError(f"P_base and P_cam must both be (N, 3) with the same N, got shapes {P_base.shape} and {P_cam.shape}")
    for i in range(len(P_base)):
        for P, name in ((P_base, "p_base"), (P_cam, "p_cam")):
            if not np.all(np.isfinite(P[i])):
                raise InputError(f"{names[i]}: {name} contains NaN or infinite values")
    if not (noise_m > 0 and math.isfinite(noise_m)):
        raise InputError(f"expected touch noise must be positive, got {noise_m} m")
    n = len(P_base)
    if n < MIN_POINTS:
        raise CalibrationError(f"{n} touched points given; touch-point calibration needs at least {MIN_POINTS}")
    warnings = _touch_geometry(P_cam)
    if n < 6:
        warnings.append(f"only {n} points: 6 or more allow a bad touch to be found and dropped")

    def loo_residuals(active):
        """Held-out residual (N,) [m] of each active point against a fit without it."""
        out = np.zeros(n)
        for k in np.where(active)[0]:
            keep = active.copy()
            keep[k] = False
            T = kabsch(P_cam[keep], P_base[keep])
            out[k] = np.linalg.norm(transform_points(T, P_cam[k:k + 1])[0] - P_base[k])
        return out

    active = np.ones(n, dtype=bool)
    reasons = [""] * n
    limit = chi2.ppf(_OUTLIER_P, 3)
    while drop_outliers and active.sum() > MIN_POINTS:
        e = loo_residuals(active)
        d2 = e ** 2 / noise_m ** 2
        scale = _chi2_scale(d2[active], 3)
        cand = np.where(active & (d2 > scale * limit))[0]
        if len(cand) == 0:
            break
        worst = int(cand[np.argmax(d2[cand])])
        reasons[worst] = (f"held-out residual {e[worst] * 1e3:.2f} mm, threshold {math.sqrt(scale * limit) * noise_m * 1e3:.2f} mm")
        active[worst] = False
    if (~active).any():
        warnings += _touch_geometry(P_cam[active]) if active.sum() >= MIN_POINTS else []
        warnings = list(dict.fromkeys(warnings))

    T = kabsch(P_cam[active], P_base[active])
    e = np.linalg.norm(transform_points(T, P_cam) - P_base, axis=1)
    residuals = tuple(SampleResidual(i, names[i], float(e[i]), None, bool(active[i]), reasons[i]) for i in range(n))
    rms = float(np.sqrt(np.mean(e[active] ** 2)))
    if rms > 3 * math.sqrt(3) * noise_m:
        warnings.append(f"residuals (RMS {rms * 1e3:.2f} mm) are over three times the expected noise "
                        f"({noise_m * 1e3:.2f} mm per axis)")
    loo_m, loo_rad, loo_worst = 0.0, 0.0, ""
    if active.sum() > MIN_POINTS - 1:
        for k in np.where(active)[0]:
            keep = active.copy()
            keep[k] = False
            dt, drot = pose_error(kabsch(P_cam[keep], P_base[keep]), T)
            if dt > loo_m:
                loo_m, loo_worst = dt, names[k]
            loo_rad = max(loo_rad, drot)
    return HandEyeResult(METHOD_TOUCH, T, None, residuals, rms, None, loo_m, loo_rad, loo_worst,
                         tuple(warnings), _now())


# ---------------------------------------------------------------------------------------
# poses for the robot to visit


def generate_calibration_poses(center_base: np.ndarray, n: int = 15, *,
                               T_flange_tool: np.ndarray | None = None,
                               R_base_tool_nominal: np.ndarray | None = None,
                               tilt_rad: float = math.radians(40.0), spin_rad: float = math.radians(60.0),
                               position_spread_m: float = 0.20,
                               reachable: Callable[[np.ndarray], bool] | None = None,
                               seed: int = 0, max_candidates: int = 2000) -> list[np.ndarray]:
    """Flange poses for a robot-held calibration, diverse in rotation, with the tool
    around a centre point in front of the cameras.

    center_base : (3,) where the tool tip should be, on average, base frame [m]
    n : number of poses, >= 12
    T_flange_tool : (4, 4) approximate tool on the flange [m]; default 0.15 m along flange z
    R_base_tool_nominal : (3, 3) tool orientation the poses tilt about; default tool z
        pointing down (-z of the base), tool x along base x
    tilt_rad : largest tilt of the tool axis from the nominal one [rad]
    spin_rad : largest rotation about the tool axis, either way [rad]
    position_spread_m : the tip is placed within this distance of ``center_base`` [m]
    reachable : optional ``f(T_base_flange) -> bool`` (IK, visibility, collisions); poses
        for which it is False are skipped
    seed : the first poses follow a fixed spiral; later candidates (when some are not
        reachable) are drawn from ``default_rng(seed)``

    Returns n (4, 4) T_base_flange poses. Raises CalibrationError when fewer than n of
    ``max_candidates`` candidates are reachable or the reachable ones are not diverse.
    """
    if int(n) != n or n < 12:
        raise InputError(f"generate_calibration_poses: n must be an integer >= 12, got {n}")
    center = np.asarray(center_base, dtype=np.float64)
    if center.shape != (3,) or not np.all(np.isfinite(center)):
        raise InputError(f"generate_calibration_poses: center_base must be 3 finite numbers [m], got {center_base!r}")
    X = make_T(np.eye(3), [0.0, 0.0, 0.15]) if T_flange_tool is None else np.asarray(T_flange_tool, dtype=np.float64)
    if not is_rigid(X, RIGID_TOL):
        raise InputError("generate_calibration_poses: T_flange_tool must be a 4x4 rigid transform")
    R0 = np.diag([1.0, -1.0, -1.0]) if R_base_tool_nominal is None else np.asarray(R_base_tool_nominal, dtype=np.float64)
    X_inv = inv_T(X)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    rng = np.random.default_rng(seed)

    def candidate(k: int) -> np.ndarray:
        if k < 2 * n:   # deterministic: tilt direction by the golden angle, tilt size and spin cycling,
            m = k % n   # tip offsets on a Fibonacci sphere (a second, shifted round if some are unreachable)
            shift = 0.5 if k >= n else 0.0
            az = (m + shift) * golden
            tilt = tilt_rad * math.sqrt((m + 0.5) / n)
            spin = spin_rad * math.cos((m + shift) * 2.0 * math.pi * 0.382)
            zc = 1.0 - 2.0 * (m + 0.5) / n
            oaz = (m + shift) * golden * 1.618 + 1.0
            direction = np.array([math.sqrt(1 - zc * zc) * math.cos(oaz), math.sqrt(1 - zc * zc) * math.sin(oaz), zc])
            off = position_spread_m * (0.6 + 0.4 * (((m + shift) * 0.618) % 1.0)) * direction
        else:
            az = rng.uniform(0, 2 * math.pi)
            tilt = tilt_rad * math.sqrt(rng.uniform())
            spin = rng.uniform(-spin_rad, spin_rad)
            direction = rng.normal(size=3)
            off = position_spread_m * rng.uniform(0.6, 1.0) * direction / np.linalg.norm(direction)
        u = np.array([math.cos(az), math.sin(az), 0.0])
        # tilt about a horizontal axis u of the nominal tool frame, then spin about the tool axis
        R = R0 @ Rotation.from_rotvec(u * tilt).as_matrix() @ Rotation.from_rotvec([0.0, 0.0, spin]).as_matrix()
        return make_T(R, center + off) @ X_inv

    poses = []
    for k in range(max_candidates):
        T = candidate(k)
        if reachable is None or reachable(T):
            poses.append(T)
            if len(poses) == n:
                break
    if len(poses) < n:
        raise CalibrationError(f"only {len(poses)} of {max_candidates} candidate calibration poses around "
                               f"{np.round(center, 3).tolist()} m are reachable; {n} are needed: move the centre "
                               "or reduce tilt_rad / position_spread_m")
    _diversity_findings(np.array(poses))
    return poses


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
