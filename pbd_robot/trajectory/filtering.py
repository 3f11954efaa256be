"""The demonstrated path made fit to plan: TCP poses per sample, outlier rejection, idle
trimming and smoothing (positions by a local polynomial in time, rotations by the same
kind of weights in the tangent space of SO(3))."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..demonstration import Demonstration
from ..errors import InputError
from ..geometry import is_rigid, quat_exp, quat_log, quat_mul, quat_mul_matrix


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
        r_lo, r_hi = quat_log(quat_mul(conj, Q[lo])), quat_log(quat_mul(conj, Q[hi]))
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
        rel = quat_log(quat_mul(conj[ends][:, None, :], Q[nb]))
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
    u = d / scale
    V = np.empty(d.shape + (order + 1,))                               # (N, W, P): powers of u
    V[..., 0] = 1.0
    for p in range(1, order + 1):
        V[..., p] = V[..., p - 1] * u
    k = np.exp(-0.5 * (d / (window_s / 6.0)) ** 2) * stride            # (N, W) Gaussian weights
    # near the ends the window is one-sided: a straight line there (a cubic extrapolated to
    # the edge would amplify the noise several times)
    near = max(half // 3, 1)            # within one kernel sigma of an end
    edge = (np.arange(n) < near) | (np.arange(n) > n - 1 - near)
    V[edge, :, 2:] = 0.0
    Vk = V * k[..., None]
    A = np.matmul(Vk.transpose(0, 2, 1), V)                            # sum_w k V^T V per sample
    A[edge, 2:, 2:] += np.eye(order - 1) if order >= 2 else 0.0
    # a sample whose window holds fewer than order + 1 samples of any weight (seconds of
    # gap beside it: the tracker had no time, or the tool was lost) gets a lower-order fit,
    # not a singular system: a ridge far below the weights' sum on the non-constant terms
    # (the rows still sum to 1: the constant term's equation is untouched)
    if order >= 1:
        A[:, 1:, 1:] += 1e-9 * A[:, :1, :1] * np.eye(order)
    e0 = np.zeros(order + 1)
    e0[0] = 1.0
    x = np.linalg.solve(A, np.broadcast_to(e0, (n, order + 1))[..., None])[..., 0]
    w = np.matmul(Vk, x[..., None])[..., 0]
    return idx, w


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
        # (N, W, 3) in the tangent space at ref: log(ref^-1 Q_k), the product as one matrix per row
        rel = quat_log(np.matmul(Q[idx], np.swapaxes(quat_mul_matrix(inv), -1, -2)))
        ref = quat_mul(ref, quat_exp(np.einsum("nk,nkd->nd", w, rel)))
        ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    out[:, :3, :3] = Rotation.from_quat(ref).as_matrix()
    return out
