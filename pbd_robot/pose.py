"""Tool pose from marker centres: the paper's sphere fit and Arun/Kabsch rotation."""

from __future__ import annotations

import math

import numpy as np

from .errors import TrackingError
from .geometry import make_T
from .vision.compiled import jit, solve_vec


def fit_sphere(P: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere through points P (N, 3), N >= 4 not coplanar (paper eq. 1-3).

    The paper linearises |p_i - c|^2 = r^2 by subtracting one equation from the others;
    here every equation keeps its weight instead: |p_i|^2 = 2 p_i . c + k with
    k = r^2 - |c|^2, linear in (c, k), solved by SVD (lstsq) on centred points, so no
    single point's noise dominates. Returns (centre (3,), radius) in the points' frame and unit.
    """
    P = np.asarray(P, dtype=np.float64)
    if len(P) < 4:
        raise TrackingError(f"a sphere fit needs at least 4 points, got {len(P)}")
    mean = P.mean(axis=0)
    Q = P - mean
    A = np.column_stack([2.0 * Q, np.ones(len(Q))])
    if np.linalg.svd(Q, compute_uv=False)[-1] < 1e-9 * max(1.0, np.abs(Q).max()):
        raise TrackingError("sphere fit: the points are coplanar")
    sol = np.linalg.lstsq(A, np.sum(Q ** 2, axis=1), rcond=None)[0]
    center = sol[:3] + mean
    radius = float(np.sqrt(max(sol[3] + sol[:3] @ sol[:3], 0.0)))
    return center, radius


def kabsch(P_a: np.ndarray, P_b: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid T_b_a (4, 4) minimising sum w_i |T_b_a p_a_i - p_b_i|^2 (Arun 1987), with the
    reflection fix (det = +1). P_a, P_b : (N, 3) corresponding points, N >= 3 not collinear."""
    P_a = np.asarray(P_a, dtype=np.float64)
    P_b = np.asarray(P_b, dtype=np.float64)
    w = np.ones(len(P_a)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ca, cb = w @ P_a, w @ P_b
    H = (P_a - ca).T @ ((P_b - cb) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return make_T(R, cb - R @ ca)


# ------------------------------------------------------------------ identification
def identify_markers(P_cam: np.ndarray, radii_m: np.ndarray, tool_P: np.ndarray, tool_radii: np.ndarray,
                     exclusive: list[tuple[int, int]] | None = None, distance_tol_m: float = 2.0e-3,
                     compatible=None, min_markers: int = 3) -> dict[int, int]:
    """Which candidate 3-D point is which marker, by size and by the tool's geometry.

    P_cam : (M, 3) candidate sphere centres [m]; radii_m : (M,) their implied radii [m]
    tool_P : (K, 3) marker centres in the tool frame; tool_radii : (K,)
    exclusive : per candidate a key pair (left circle, right circle); two candidates
        sharing a circle cannot both be markers
    compatible : ``compatible(r_est, r_marker) -> bool array``, which sizes can be which
        marker (default: within 1.2 mm)
    Returns {marker index k: candidate index m} with the most markers (>= min_markers)
    whose pairwise distances all match the tool's within ``distance_tol_m``; ties go to
    the smallest distance error. Empty if none. A reflection or a stray circle would have
    to match the sizes *and* every distance to the other markers to be taken.
    """
    M, K = len(P_cam), len(tool_P)
    if M < min_markers:
        return {}
    D_tool = np.linalg.norm(tool_P[:, None] - tool_P[None], axis=-1)
    D_cand = np.linalg.norm(P_cam[:, None] - P_cam[None], axis=-1)
    if compatible is None:
        compatible = lambda r, rk: np.abs(r - rk) < 1.2e-3  # noqa: E731
    options = [np.nonzero(compatible(radii_m, tool_radii[k]))[0] for k in range(K)]
    keys = exclusive or [(m, -1 - m) for m in range(M)]
    best: tuple[int, float, dict] = (0, np.inf, {})

    def search(k: int, chosen: dict[int, int], err: float) -> None:
        nonlocal best
        n = len(chosen)
        if n + (K - k) < max(min_markers, best[0]):
            return                                    # cannot beat the best any more
        if k == K:
            if n == 3 and min_markers <= 3:
                # Three points always fit some triangle's distances within the tolerance
                # more easily than four: also ask for one common size bias (a dim image
                # makes every outline small alike; a stray circle has a size of its own).
                ratio = np.array([radii_m[m] / tool_radii[kk] for kk, m in chosen.items()])
                if ratio.max() / ratio.min() > 1.15:
                    return
            if n > best[0] or (n == best[0] and err < best[1]):
                best = (n, err, dict(chosen))
            return
        used_l = {keys[m][0] for m in chosen.values()}
        used_r = {keys[m][1] for m in chosen.values()}
        for m in options[k]:
            if keys[m][0] in used_l or keys[m][1] in used_r:
                continue
            e = 0.0
            ok = True
            for kk, mm in chosen.items():
                d = abs(D_cand[m, mm] - D_tool[k, kk])
                if d > distance_tol_m:
                    ok = False
                    break
                e += d * d
            if ok:
                chosen[k] = m
                search(k + 1, chosen, err + e)
                del chosen[k]
        search(k + 1, chosen, err)                     # marker k not seen

    search(0, {}, 0.0)
    return best[2] if best[0] >= min_markers else {}


def paper_pose(P_cam: np.ndarray, tool_P: np.ndarray) -> np.ndarray:
    """The paper's pose (section 3.3): the centre of the imaginary sphere by the linear
    sphere fit, the rotation by Arun's method about it; the tip follows from the tool's
    geometry. P_cam, tool_P : (N, 3) corresponding marker centres, N >= 4. Returns T_cam_tool."""
    S_cam, _ = fit_sphere(P_cam)
    S_tool, _ = fit_sphere(tool_P)
    A = tool_P - S_tool
    B = P_cam - S_cam
    U, _, Vt = np.linalg.svd(A.T @ B)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return make_T(R, S_cam - R @ S_tool)


# ------------------------------------------------------------------ refinement
def refine_pose(T_cam_tool: np.ndarray, observations: list[tuple[int, int, np.ndarray, float]],
                tool_P: np.ndarray, T_cams_cam: list[np.ndarray], f_px: list[float],
                iterations: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Refine T_cam_tool by minimising the reprojection error of the sphere centres.

    observations : (camera index, marker index, measured centre ray (3,) in that camera's
        frame, sigma [px]) — the ray is the axis of the sphere's outline cone (exact
        under perspective and distortion, see vision.detect)
    T_cams_cam : per camera, the pose of the left camera frame in that camera's frame
        (identity for the left camera)
    Gauss-Newton on a left-multiplied se(3) increment; returns (T_cam_tool, residuals
    (2 * len(observations),) in pixels, unweighted).
    """
    n = len(observations)
    cams = np.array([o[0] for o in observations], dtype=np.intp)
    P_tool = np.ascontiguousarray(tool_P[np.array([o[1] for o in observations], dtype=np.intp)], dtype=np.float64)
    axes = np.array([o[2] for o in observations], dtype=np.float64).reshape(n, 3)
    meas = axes[:, :2] / axes[:, 2:3]
    w = np.array([1.0 / o[3] for o in observations], dtype=np.float64)
    T_c = np.asarray(T_cams_cam, dtype=np.float64)[cams]
    fc = np.asarray(f_px, dtype=np.float64)[cams]
    T = np.array(T_cam_tool, dtype=np.float64)
    res = np.empty(2 * n)
    _refine_pose_kernel(T, P_tool, meas, w, T_c, fc, iterations, res)
    return T, res


@jit
def _refine_pose_kernel(T, P_tool, meas, w, T_c, fc, iterations, res):
    """:func:`refine_pose`'s Gauss-Newton in place on T (4, 4); ``res`` (2 n,) the
    final residuals [px]. Observation i: the tool point P_tool[i] seen by the camera at
    T_c[i] (the left camera frame in it) with focal length fc[i], measured at meas[i]
    (x / z), weight w[i] [1 / px]."""
    n = P_tool.shape[0]
    J = np.empty((2 * n, 6))
    rw = np.empty(2 * n)
    P, Pc, A = np.empty(3), np.empty(3), np.empty((2, 3))
    done = False
    for it in range(iterations + 1):
        last = done or it == iterations         # only the residuals at the final pose
        for i in range(n):
            for a in range(3):
                P[a] = T[a, 0] * P_tool[i, 0] + T[a, 1] * P_tool[i, 1] + T[a, 2] * P_tool[i, 2] + T[a, 3]
            for a in range(3):
                Pc[a] = T_c[i, a, 0] * P[0] + T_c[i, a, 1] * P[1] + T_c[i, a, 2] * P[2] + T_c[i, a, 3]
            x, y, z = Pc[0], Pc[1], Pc[2]
            res[2 * i] = (x / z - meas[i, 0]) * fc[i]
            res[2 * i + 1] = (y / z - meas[i, 1]) * fc[i]
            if last:
                continue
            # d(projection)/d(Pc) times the camera's rotation: (2, 3)
            s = fc[i] * w[i]
            for b in range(3):
                A[0, b] = s * (T_c[i, 0, b] / z - x / (z * z) * T_c[i, 2, b])
                A[1, b] = s * (T_c[i, 1, b] / z - y / (z * z) * T_c[i, 2, b])
            # P' = exp(dw) P + dv in the left camera frame: dP/d(dw) = -[P]x, dP/d(dv) = I
            for r in range(2):
                J[2 * i + r, 0] = -A[r, 1] * P[2] + A[r, 2] * P[1]
                J[2 * i + r, 1] = A[r, 0] * P[2] - A[r, 2] * P[0]
                J[2 * i + r, 2] = -A[r, 0] * P[1] + A[r, 1] * P[0]
                J[2 * i + r, 3] = A[r, 0]
                J[2 * i + r, 4] = A[r, 1]
                J[2 * i + r, 5] = A[r, 2]
                rw[2 * i + r] = res[2 * i + r] * w[i]
        if last:
            break
        H = np.zeros((6, 6))
        g = np.zeros(6)
        for a in range(6):
            for r in range(2 * n):
                g[a] -= J[r, a] * rw[r]
            for b in range(a, 6):
                acc = 0.0
                for r in range(2 * n):
                    acc += J[r, a] * J[r, b]
                H[a, b] = acc
                H[b, a] = acc
            H[a, a] += 1e-9
        d = solve_vec(H, g)
        # T <- exp(d[:3]) T + d[3:]
        th = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        W = np.zeros((3, 3))
        W[0, 1], W[0, 2], W[1, 2] = -d[2], d[1], -d[0]
        W[1, 0], W[2, 0], W[2, 1] = d[2], -d[1], d[0]
        if th < 1e-12:
            c1, c2 = 1.0, 0.0
        else:
            c1, c2 = math.sin(th) / th, (1.0 - math.cos(th)) / th ** 2
        R = np.empty((3, 3))
        for a in range(3):
            for b in range(3):
                R[a, b] = (1.0 if a == b else 0.0) + c1 * W[a, b] + c2 * (W[a, 0] * W[0, b] + W[a, 1] * W[1, b]
                                                                          + W[a, 2] * W[2, b])
        T_new = np.empty((3, 4))
        for a in range(3):
            for b in range(4):
                T_new[a, b] = R[a, 0] * T[0, b] + R[a, 1] * T[1, b] + R[a, 2] * T[2, b]
            T_new[a, 3] += d[3 + a]
        for a in range(3):
            for b in range(4):
                T[a, b] = T_new[a, b]
        done = th < 1e-10 and math.sqrt(d[3] ** 2 + d[4] ** 2 + d[5] ** 2) < 1e-10
