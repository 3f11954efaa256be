"""Rigid transforms and rotation conversions. A pose is a (4, 4) float64 matrix;
``T_a_b`` is frame b in frame a (``p_a = T_a_b @ p_b``). Every conversion to or from a
bare vector (quaternion ``qx, qy, qz, qw``, UR rotation vector) happens here, and so does
rotation arithmetic (the log and exp maps of SO(3), through scipy's ``Rotation``). Also the
two shapes of path every stage uses: the closest point on a polyline and the minimum-jerk
time law."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(4, 4) pose from a rotation (3, 3) and a translation (3,) [m]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) pose: T_b_a from T_a_b."""
    R = T[:3, :3]
    return make_T(R.T, -R.T @ T[:3, 3])


def transform_points(T_a_b: np.ndarray, P_b: np.ndarray) -> np.ndarray:
    """P_a (N, 3) from P_b (N, 3)."""
    return P_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def xyzw_from_matrix(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw), qw >= 0, of a rotation matrix (3, 3)."""
    q = Rotation.from_matrix(R).as_quat()
    return -q if q[3] < 0 else q


def matrix_from_xyzw(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (qx, qy, qz, qw) (normalised here)."""
    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad], axis * angle, as UR's rx, ry, rz."""
    return Rotation.from_matrix(R).as_rotvec()


def matrix_from_rotvec(r: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(r, dtype=float)).as_matrix()


def _writable(a: np.ndarray) -> np.ndarray:
    """``a`` itself, or a copy where it is a read-only (broadcast) view: scipy's Rotation needs that."""
    return np.require(a, requirements=["C", "W"])


def rotvec_between(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors [rad] of ``R_a^T R_b`` for rotations (..., 3, 3) (broadcast):
    the turn from a to b in a's own frame, the log map of SO(3) at ``R_a`` (angle in [0, pi])."""
    R_a, R_b = np.broadcast_arrays(np.asarray(R_a, dtype=np.float64), np.asarray(R_b, dtype=np.float64))
    shape = R_a.shape[:-2]
    r = (Rotation.from_matrix(_writable(R_a.reshape(-1, 3, 3))).inv()
         * Rotation.from_matrix(_writable(R_b.reshape(-1, 3, 3)))).as_rotvec()
    return r.reshape(*shape, 3)


def local_rotation_means(R: np.ndarray, idx: np.ndarray, w: np.ndarray, iterations: int = 2) -> np.ndarray:
    """(N, 3, 3) for each n the weighted mean of the rotations ``R[idx[n]]`` (R (M, 3, 3),
    idx (N, W) indices, w (N, W) weights summing to 1; negative ones allowed, as a local
    polynomial fit has): ``ref @ exp(sum_k w[n, k] log(ref^T R[idx[n, k]]))``, a weighted
    fit in the tangent space of SO(3) at a reference ``ref`` that starts at ``R[n]`` (N == M)
    and is the previous estimate in each of ``iterations`` rounds. Quaternion components
    are never averaged."""
    rots = Rotation.from_matrix(_writable(np.asarray(R, dtype=np.float64)))
    idx = np.asarray(idx)
    n, width = idx.shape
    around = rots[idx.reshape(-1)]
    ref = rots
    for _ in range(iterations):
        rel = (ref[np.repeat(np.arange(n), width)].inv() * around).as_rotvec().reshape(n, width, 3)
        ref = ref * Rotation.from_rotvec(np.einsum("nk,nkd->nd", w, rel))
    return ref.as_matrix()


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a rotation matrix, in [0, pi]."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(T_a_b: np.ndarray, T_a_b_ref: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [rad]) between two poses of the same frame."""
    dt = float(np.linalg.norm(T_a_b[:3, 3] - T_a_b_ref[:3, 3]))
    return dt, rotation_angle(T_a_b[:3, :3].T @ T_a_b_ref[:3, :3])


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True if T is a finite (4, 4) proper rigid transform (orthonormal, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol))


def random_rotation(rng: np.random.Generator, max_angle: float | None = None) -> np.ndarray:
    """A random rotation (3, 3): uniform on SO(3), or about a uniform axis by an angle
    uniform in [0, max_angle] [rad]."""
    if max_angle is None:
        return Rotation.random(random_state=rng).as_matrix()
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * rng.uniform(0.0, max_angle)).as_matrix()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Rotation (3, 3) of an OpenCV-convention frame (z forward, y down) at ``eye``
    looking at ``target``; ``up`` is the world direction that appears upwards (-y)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def closest_on_polyline(X: np.ndarray, V: np.ndarray, brute_max: int = 64
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points X (n, d): the distance (n,) to the polyline through V (m, d) (d = 3 for
    positions; any d), and where the closest point lies: segment (n,) (from V[seg] to
    V[seg + 1]) and parameter tau (n,) in [0, 1] along it. Every segment is tried when V has
    at most ``brute_max`` vertices; otherwise those beside the 4 nearest vertices (k-d
    tree), which is exact unless a segment is long next to the vertex spacing around it."""
    V = np.asarray(V, dtype=np.float64)
    V = V.reshape(len(V), -1)
    X = np.asarray(X, dtype=np.float64).reshape(-1, V.shape[1])
    n = len(X)
    if len(V) == 1:
        return np.linalg.norm(X - V[0], axis=1), np.zeros(n, dtype=int), np.zeros(n)
    if len(V) <= brute_max:
        cand = np.broadcast_to(np.arange(len(V) - 1), (n, len(V) - 1))
    else:
        from scipy.spatial import cKDTree
        _, idx = cKDTree(V).query(X, k=4)
        cand = np.clip(np.concatenate([idx - 1, idx], axis=1), 0, len(V) - 2)
    A = V[cand]
    AB = V[cand + 1] - A
    L2 = np.maximum(np.einsum("ncd,ncd->nc", AB, AB), 1e-30)
    tau = np.clip(np.einsum("ncd,ncd->nc", X[:, None, :] - A, AB) / L2, 0.0, 1.0)
    dist = np.linalg.norm(X[:, None, :] - (A + tau[..., None] * AB), axis=2)
    j = dist.argmin(axis=1)
    rows = np.arange(n)
    return dist[rows, j], cand[rows, j], tau[rows, j]


def min_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk time law ``10 s^3 - 15 s^4 + 6 s^5`` of a time fraction s (clipped to
    [0, 1]): the fraction of the way covered, with zero velocity and acceleration at both ends."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return np.clip(s ** 3 * (10 - 15 * s + 6 * s ** 2), 0.0, 1.0)   # the clip: rounding near s = 1
