"""How far a sampled TCP path is from its reference path: position distance to the
reference polyline, and orientation error at the closest reference pose. The planner's
verification (:mod:`.planner`) judges every segment between knots against the part of the
reference it was planned from."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import closest_on_polyline, quat_exp, quat_log, quat_mul

POSE_METRIC_M_PER_RAD = 0.02   # matching poses, a radian of rotation counts as 20 mm (1 deg ~ 0.35 mm)
BATCH_MAX_VERTICES = 64        # reference windows up to this long are compared all at once (brute force)


def rotation_deviation(P: np.ndarray, R: Rotation, ref_P: np.ndarray, ref_R: Rotation) -> float:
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


def _closest_in_windows(X: np.ndarray, win: np.ndarray, V: np.ndarray, n_vert: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """closest_on_polyline of each row X[r] (S, d) against its own polyline V[win[r]]
    (V (W, L, d): the vertices of each window, padded to L by repeating the last one;
    n_vert (W,) how many are real), brute force: (dist (S,), segment (S,) within the
    window, tau (S,))."""
    A = V[win, :-1]
    AB = V[win, 1:] - A
    L2 = np.maximum(np.einsum("ncd,ncd->nc", AB, AB), 1e-30)
    tau = np.clip(np.einsum("ncd,ncd->nc", X[:, None, :] - A, AB) / L2, 0.0, 1.0)
    dist = np.linalg.norm(X[:, None, :] - (A + tau[..., None] * AB), axis=2)
    j = dist.argmin(axis=1)
    rows = np.arange(len(X))
    d, t = dist[rows, j], tau[rows, j]
    last = n_vert[win] - 2                   # a padded (zero-length) segment is the last real one's end
    padded = j > last
    return d, np.where(padded, last, j), np.where(padded, 1.0, t)


def segment_deviations(P: np.ndarray, R: Rotation, sample_knot: np.ndarray, knots: np.ndarray,
                       ref_P: np.ndarray, ref_R: Rotation) -> tuple[np.ndarray, np.ndarray]:
    """Per segment between knots: the largest distance [m] of its samples from the reference
    polyline and the largest orientation error [rad] (:func:`rotation_deviation`), both
    against the reference from one pose before its first knot to one after its last.

    P (M, 3), R (M,) : the sampled TCP path; sample_knot (K,) the sample of each knot
    knots (K,) : the knots' indices into the reference ref_P (N, 3), ref_R (N,)
    Returns (dev_m (K-1,), rot_dev_rad (K-1,)). Windows of at most BATCH_MAX_VERTICES
    poses are compared all at once, longer ones one by one (as closest_on_polyline)."""
    n_seg = len(knots) - 1
    dev, rot_dev = np.zeros(n_seg), np.zeros(n_seg)
    lo = np.maximum(knots[:-1] - 1, 0)
    hi = np.minimum(knots[1:] + 1, len(ref_P) - 1)
    n_vert = hi - lo + 1
    small = np.flatnonzero(n_vert <= BATCH_MAX_VERTICES)
    for i in np.flatnonzero(n_vert > BATCH_MAX_VERTICES):
        a, b = sample_knot[i], sample_knot[i + 1]
        dev[i] = closest_on_polyline(P[a:b + 1], ref_P[lo[i]:hi[i] + 1])[0].max()
        rot_dev[i] = rotation_deviation(P[a:b + 1], R[a:b + 1], ref_P[lo[i]:hi[i] + 1], ref_R[lo[i]:hi[i] + 1])
    if not len(small):
        return dev, rot_dev
    # rows: the samples of each small segment (its end knots included); windows: its reference
    counts = sample_knot[small + 1] - sample_knot[small] + 1
    win = np.repeat(np.arange(len(small)), counts)
    rows = np.concatenate([np.arange(sample_knot[i], sample_knot[i + 1] + 1) for i in small])
    L = int(n_vert[small].max())
    vert = np.minimum(lo[small, None] + np.arange(L)[None, :], hi[small, None])          # (W, L), padded
    d_pos = _closest_in_windows(P[rows], win, ref_P[vert], n_vert[small])[0]
    # the pose metric, in the frame of each window's first reference pose (unit quaternions,
    # scalar last, as arrays: the same products and logs as rotation_deviation's)
    q, q_ref = R.as_quat()[rows], ref_R.as_quat()
    conj = np.array([-1.0, -1.0, -1.0, 1.0])
    frame = q_ref[lo[small]] * conj                                                     # (W, 4) inverses
    X = np.hstack([P[rows], POSE_METRIC_M_PER_RAD * quat_log(quat_mul(frame[win], q))])
    rv = quat_log(quat_mul(frame[:, None, :], q_ref[vert]))                             # (W, L, 3)
    V = np.concatenate([ref_P[vert], POSE_METRIC_M_PER_RAD * rv], axis=2)
    _, seg, tau = _closest_in_windows(X, win, V, n_vert[small])
    seg = lo[small][win] + seg
    nxt = np.minimum(seg + 1, len(ref_P) - 1)
    step = quat_log(quat_mul(q_ref[seg] * conj, q_ref[nxt]))
    q_at = quat_mul(q_ref[seg], quat_exp(tau[:, None] * step))                         # slerp at tau
    err = np.linalg.norm(quat_log(quat_mul(q_at * conj, q)), axis=1)
    dev[small] = np.maximum.reduceat(d_pos, np.concatenate([[0], np.cumsum(counts)[:-1]]))
    rot_dev[small] = np.maximum.reduceat(err, np.concatenate([[0], np.cumsum(counts)[:-1]]))
    return dev, rot_dev
