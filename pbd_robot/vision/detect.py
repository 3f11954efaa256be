"""Marker detection in one image: circle Hough transform for candidates (as the paper),
then each candidate's outline refined to sub-pixel from its edge.

Refinement works on *viewing rays*, not pixels: a sphere's outline is the set of rays at a
constant angle ``alpha`` from the ray ``axis`` through the sphere's centre (a circular
cone), whatever the perspective and the lens distortion. Edge points found along radial
profiles are undistorted into unit rays u_i and the cone is fitted linearly
(u_i . w = 1, axis = w/|w|, cos alpha = 1/|w|) inside a RANSAC loop, so the fitted axis is
the exact direction of the sphere's centre, not the (biased) centre of the image ellipse,
and edges that belong to something else (a highlight, the tool body, a neighbouring
sphere, an occluder) are rejected as outliers.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.special import ndtr

from .camera import Camera


@dataclass(frozen=True)
class Circle:
    """A sphere's outline found in one image.

    uv : (2,) pixel where the sphere centre's ray meets the image (distortion applied) [px]
    radius_px : outline radius, ``alpha * f`` [px]
    axis : (3,) unit ray through the sphere's centre, camera frame
    alpha : cone half-angle [rad]; sphere distance = r / sin(alpha)
    sigma_px : 1-sigma uncertainty of the centre direction, as pixels at the image centre
    rms_px : RMS distance of inlier edge points from the fitted outline [px]
    coverage : fraction of the outline's circumference supported by inlier edge points
    n_edges : number of inlier edge points
    """

    uv: np.ndarray
    radius_px: float
    axis: np.ndarray
    alpha: float
    sigma_px: float
    rms_px: float
    coverage: float
    n_edges: int
    snr: float = float("nan")
    contrast: float = float("nan")
    limb_contrast: float = float("nan")
    saturated: float = 0.0


@dataclass(frozen=True)
class DetectorConfig:
    """Detection settings. Radii are outline radii in full-resolution pixels."""

    r_min_px: float = 5.0
    r_max_px: float = 40.0
    hough_scale: float = 0.5          # Hough runs on the image scaled by this (speed)
    hough_blur_sigma: float = 1.0     # smoothing before Hough, in scaled pixels (noise)
    hough_param1: float = 100.0       # Canny high threshold, upper bound (scaled down on dim images)
    hough_param2: float = 8.0         # accumulator threshold: low, refinement rejects the rest
    max_candidates: int = 120
    pre_blur_sigma: float = 0.5       # smoothing before edge profiles [px]
    min_coverage: float = 0.35        # fraction of the outline that must be seen
    max_rms_px: float = 0.6           # edge-fit RMS accepted
    ransac_tol_px: float = 0.35
    ransac_iterations: int = 64
    # the outline model fit (measure_markers)
    blur_px: float = 0.7              # optical blur of the lens and sensor, Gaussian sigma [px]
    fit_margin_px: float = 3.5        # the fit reads this far beyond the expected outline [px] ...
    fit_margin_rel: float = 0.2       # ... or this share of its radius, whichever is more
    fit_inside_px: float = 5.0        # ... and this far inside it [px] ...
    fit_inside_rel: float = 0.7       # ... or this share of its radius, whichever is more
    fit_sparse_radius_px: float = 14.0   # larger outlines: every other pixel (a checkerboard) is enough
    fit_coarse_blur_px: float = 1.2   # extra blur of the first pass when starting coarse [px]
    fit_iterations: int = 8           # passes at the sharp scale, at most
    fit_tol_px: float = 0.02          # converged when no step exceeds this [px]
    min_snr: float = 8.0              # a marker must explain the crop this much better than background [noise]


def estimate_noise(image: np.ndarray) -> float:
    """Standard deviation of the sensor noise [grey levels] (Immerkaer 1996: the image
    filtered by a kernel that cancels smooth structure, then the mean absolute response),
    from eight bands of 16 rows across the middle half of the image."""
    h, w = image.shape
    kernel = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    rows = np.linspace(h // 4, 3 * h // 4 - 16, 8).astype(int) if h >= 64 else [0]
    bands = [image[y:y + 16, w // 8: 7 * w // 8] for y in rows]
    resp = [np.abs(cv2.filter2D(b.astype(np.float32), -1, kernel)[1:-1, 1:-1]) for b in bands if b.shape[0] > 2]
    return float(np.sqrt(np.pi / 2) * np.mean([r.mean() for r in resp]) / 6.0)


def adapted_to_noise(config: DetectorConfig, noise: float) -> DetectorConfig:
    """Detection settings for an image with sensor noise ``noise`` [grey levels]: more
    smoothing and a wider inlier gate on noisy (dim) images, the sharpest settings on clean ones."""
    extra = max(0.0, noise - 2.0)
    return replace(config, pre_blur_sigma=min(2.0, config.pre_blur_sigma + 0.25 * extra),
                   hough_blur_sigma=min(2.5, config.hough_blur_sigma + 0.2 * extra),
                   ransac_tol_px=min(1.0, config.ransac_tol_px * (1.0 + 0.35 * extra)),
                   max_rms_px=min(1.0, config.max_rms_px * (1.0 + 0.2 * extra)))


def hough_candidates(image: np.ndarray, config: DetectorConfig = DetectorConfig(),
                     roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """Circle candidates (M, 3): centre u, v and radius in full-resolution pixels, by
    ``cv2.HoughCircles`` (HOUGH_GRADIENT) on the image scaled by ``config.hough_scale``,
    smoothed, with the Canny threshold scaled to the image's strongest edges. The accumulator threshold is low on purpose: every
    candidate is then checked against its edge by :func:`refine_circles`.
    ``roi`` = (x0, y0, x1, y1) restricts the search."""
    x0, y0 = 0, 0
    if roi is not None:
        x0, y0, x1, y1 = roi
        image = image[y0:y1, x0:x1]
    if image.size == 0:
        return np.zeros((0, 3))
    s = config.hough_scale
    small = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s != 1.0 else image
    if config.hough_blur_sigma > 0:
        small = cv2.GaussianBlur(small, (0, 0), config.hough_blur_sigma)
    # The Canny threshold follows the strongest edges of this image: a dim image has
    # weaker edges, not fewer spheres. (Sobel magnitude, as Canny inside HoughCircles.)
    gx = cv2.Sobel(small, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(small, cv2.CV_32F, 0, 1)
    strong = float(np.percentile(cv2.magnitude(gx, gy)[::2, ::2], 99.9))
    param1 = float(np.clip(0.4 * strong, 10.0, config.hough_param1))
    r_min = max(2, int(np.floor(config.r_min_px * s)))
    r_max = max(r_min + 1, int(np.ceil(config.r_max_px * s)))
    found = cv2.HoughCircles(small, cv2.HOUGH_GRADIENT, dp=1.0, minDist=max(3.0, r_min * 1.0),
                             param1=param1, param2=config.hough_param2,
                             minRadius=r_min, maxRadius=r_max)
    if found is None:
        return np.zeros((0, 3))
    c = found.reshape(-1, 3)[: config.max_candidates].astype(np.float64)
    # HoughCircles reports centres in the scaled image's pixel grid; map back to full
    # resolution with OpenCV's pixel-centre convention.
    c[:, :2] = (c[:, :2] + 0.5) / s - 0.5
    c[:, 2] /= s
    c[:, 0] += x0
    c[:, 1] += y0
    return c


def refine_circles(image: np.ndarray, camera: Camera, candidates: np.ndarray,
                   config: DetectorConfig = DetectorConfig(), wide_first: bool = True) -> list[Circle]:
    """Refine candidate circles (M, 3: u, v, r [px]) to sphere outlines; drop those whose
    edge does not support a circle. Duplicates (same outline) are merged. ``wide_first``:
    the candidates may be several pixels off (Hough); False for predicted outlines."""
    out: list[Circle] = []
    for u, v, r in np.asarray(candidates, dtype=np.float64).reshape(-1, 3):
        circle = _refine_one(image, camera, u, v, r, config, wide_first)
        if circle is not None:
            out.append(circle)
    return merge_duplicates(out)


def _smoothed_crop(image: np.ndarray, u: float, v: float, reach: float, sigma: float
                   ) -> tuple[np.ndarray, int, int]:
    """Float32 crop of ``image`` around (u, v), ``reach`` px each way, smoothed by a
    Gaussian of ``sigma`` px; returns (crop, x0, y0) with crop[y - y0, x - x0] ~ image[y, x]."""
    h, w = image.shape
    m = reach + 3.0 * sigma + 2.0
    x0, y0 = min(max(0, int(u - m)), w - 1), min(max(0, int(v - m)), h - 1)
    x1, y1 = max(min(w, int(u + m) + 2), x0 + 1), max(min(h, int(v + m) + 2), y0 + 1)
    crop = image[y0:y1, x0:x1].astype(np.float32)
    if sigma > 0:
        crop = cv2.GaussianBlur(crop, (0, 0), sigma)
    return crop, x0, y0


def detect_circles(image: np.ndarray, camera: Camera, config: DetectorConfig = DetectorConfig()) -> list[Circle]:
    """All sphere-like outlines in a grey 8-bit image: Hough candidates, then refinement."""
    return refine_circles(image, camera, hough_candidates(image, config), config)


# ---------------------------------------------------------------------------- refinement
def _edge_points(img: np.ndarray, u: float, v: float, s_min: float, s_max: float,
                 n_angles: int, floor: float | None = None, step: float = 0.5,
                 per_ray: int = 3, outermost: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Edge candidates along ``n_angles`` radial profiles from (u, v), at distances
    s_min..s_max [px]: up to ``per_ray`` local maxima of the intensity gradient per profile,
    each located to sub-sample precision by a parabola. Several per profile because the
    strongest edge is not always the outline: with light from the side the boundary
    between the lit and the dark half of a sphere (the terminator) can be stronger than
    the dark limb against the background. With ``outermost`` the per_ray peaks furthest
    out are kept instead of the strongest (the outline is the outermost edge of a sphere).
    Returns points (K, 2) [px], the profile index of each (K,), and the noise floor used
    (estimated here unless given)."""
    theta = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    s = np.arange(max(1.0, s_min), s_max + step / 2, step)
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    map_x = (u + s[None, :] * cos).astype(np.float32)
    map_y = (v + s[None, :] * sin).astype(np.float32)
    prof = cv2.remap(img, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    inside = np.isfinite(prof).all(axis=1)
    grad = np.nan_to_num(np.abs(prof[:, 2:] - prof[:, :-2]) / (2 * step), nan=0.0)   # (K, J-2) at s[1:-1]
    g0, g1, g2 = grad[:, :-2], grad[:, 1:-1], grad[:, 2:]                           # centre at s[2:-2]
    if floor is None:
        # Noise floor: what a flat, noisy patch gives (a low quantile over a wide window).
        floor = max(1.0, 3.0 * float(np.percentile(grad, 25)))
    # Outermost mode must not take a noise bump on the background for the outline: there an
    # edge must also be a fair share of the profile's strongest.
    rel = 0.3 if outermost else 0.1
    peak = (g1 >= g0) & (g1 > g2) & (g1 > floor) & (g1 > rel * grad.max(axis=1, keepdims=True)) & inside[:, None]
    kk, jj = np.nonzero(peak)
    if len(kk) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=int), floor
    strength = jj.astype(float) if outermost else g1[kk, jj]
    # Keep the per_ray strongest peaks of each profile.
    order = np.lexsort((-strength, kk))
    kk, jj, strength = kk[order], jj[order], strength[order]
    rank = np.arange(len(kk)) - np.searchsorted(kk, kk)
    sel = rank < per_ray
    kk, jj = kk[sel], jj[sel]
    a, b, c = g0[kk, jj], g1[kk, jj], g2[kk, jj]
    denom = a - 2 * b + c
    delta = np.clip(np.where(denom < 0, 0.5 * (a - c) / np.where(denom < 0, denom, -1.0), 0.0), -0.5, 0.5)
    s_edge = s[2:-2][jj] + delta * step
    pts = np.column_stack([u + s_edge * cos[kk, 0], v + s_edge * sin[kk, 0]])
    return pts, kk, floor


def _fit_cone(U: np.ndarray) -> np.ndarray | None:
    """w (3,) with U @ w ~= 1 (least squares) for unit rays U (K, 3)."""
    w, *_ = np.linalg.lstsq(U, np.ones(len(U)), rcond=None)
    return w if np.all(np.isfinite(w)) and np.linalg.norm(w) > 1.0 else None


def _cone_residuals_px(U: np.ndarray, w: np.ndarray, f_px: float) -> np.ndarray:
    """Signed angular distance of rays U from the cone w, as pixels (angle * f)."""
    norm = np.linalg.norm(w)
    axis, alpha = w / norm, np.arccos(min(1.0, 1.0 / norm))
    return (np.arccos(np.clip(U @ axis, -1.0, 1.0)) - alpha) * f_px


def _best_per_ray(res: np.ndarray, k: np.ndarray, tol: float) -> np.ndarray:
    """Mask of inliers (|res| < tol) keeping at most one point, the closest, per profile."""
    inl = np.abs(res) < tol
    if not inl.any():
        return inl
    idx = np.nonzero(inl)[0]
    order = idx[np.lexsort((np.abs(res[idx]), k[idx]))]
    first = np.ones(len(order), dtype=bool)
    first[1:] = k[order][1:] != k[order][:-1]
    out = np.zeros_like(inl)
    out[order[first]] = True
    return out


def _ransac_cone(U: np.ndarray, k: np.ndarray, n_angles: int, f: float, tol: float,
                 iterations: int, seed: int) -> np.ndarray | None:
    """Inlier mask of the outline cone among edge rays U (K, 3) on profiles k (K,).

    Minimal 3-ray cones from three different profiles, all hypotheses at once. The score
    counts profiles, not points, so several edges on one profile do not vote twice. The
    outline is the *outermost* well-supported cone: shading (a dark limb, the terminator
    of a side light) makes inner rings, never outer ones; so among the hypotheses with
    nearly the best support the widest cone wins (cos alpha = 1/|w|: the largest |w|).
    """
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(U), size=(iterations, 3))
    distinct = (k[idx[:, 0]] != k[idx[:, 1]]) & (k[idx[:, 0]] != k[idx[:, 2]]) & (k[idx[:, 1]] != k[idx[:, 2]])
    A = U[idx[distinct]]                                            # (H, 3, 3)
    if len(A) == 0:
        return None
    try:
        W = np.linalg.solve(A, np.ones((len(A), 3, 1)))[..., 0]      # (H, 3)
    except np.linalg.LinAlgError:                                   # a degenerate triple: drop those
        A = A[np.abs(np.linalg.det(A)) > 1e-15]
        if len(A) == 0:
            return None
        W = np.linalg.solve(A, np.ones((len(A), 3, 1)))[..., 0]
    norm = np.linalg.norm(W, axis=1)
    good = np.isfinite(norm) & (norm > 1.0)
    W, norm = W[good], norm[good]
    if len(W) == 0:
        return None
    alpha = np.arccos(np.minimum(1.0, 1.0 / norm))
    res = (np.arccos(np.clip(U @ (W / norm[:, None]).T, -1.0, 1.0)) - alpha[None, :]) * f   # (K, H)
    inl = np.abs(res) < tol
    cover = np.zeros((len(W), n_angles), dtype=bool)
    pts, hyp = np.nonzero(inl)
    cover[hyp, k[pts]] = True
    count = cover.sum(axis=1)
    if count.max() < 6:
        return None
    near_best = np.nonzero(count >= 0.85 * count.max())[0]
    h = near_best[np.argmax(norm[near_best])]
    return _best_per_ray(res[:, h], k, tol)


def _refine_one(image: np.ndarray, camera: Camera, u: float, v: float, r: float,
                config: DetectorConfig, wide_first: bool = True, rng_seed: int = 0) -> Circle | None:
    if not (config.r_min_px * 0.7 <= r <= config.r_max_px * 1.3):
        return None
    reach = 1.8 * r + 8.0
    img, x0, y0 = _smoothed_crop(image, u, v, reach, config.pre_blur_sigma)
    cu, cv = u, v
    f = camera.f_px
    tol = config.ransac_tol_px
    floor = None
    # A Hough candidate from the reduced image can be several pixels and 30 % in radius
    # off: the first pass searches wide, later passes narrow around the fitted outline.
    for attempt in range(0 if wide_first else 1, 4):
        # Pass 0 searches wide around the candidate and takes the strongest edges; later
        # passes search a narrow band around the fitted outline, reaching further out than
        # in, and take the outermost edges: shading makes rings inside a sphere's outline
        # (a dark limb), never outside it.
        if attempt == 0:
            lo, hi = 0.4 * r, 1.7 * r + 3.0
        else:
            lo, hi = r - max(2.0, 0.15 * r), r + max(3.0, 0.2 * r)
        n_angles = int(np.clip(np.round(2 * np.pi * r / 1.2), 24, 128))
        if np.hypot(u - cu, v - cv) + hi > reach:
            # the outline moved away from the smoothed crop's centre: crop again around it
            reach = max(reach, hi + 4.0)
            img, x0, y0 = _smoothed_crop(image, u, v, reach, config.pre_blur_sigma)
            cu, cv = u, v
        if attempt == 0:
            pts, k, floor = _edge_points(img, u - x0, v - y0, lo, hi, n_angles, floor, per_ray=4)
        else:
            # per profile the outermost and the strongest edge; the cone fit picks per profile
            p1, k1, floor = _edge_points(img, u - x0, v - y0, lo, hi, n_angles, floor, per_ray=1, outermost=True)
            p2, k2, _ = _edge_points(img, u - x0, v - y0, lo, hi, n_angles, floor, per_ray=1)
            pts, k = np.vstack([p1, p2]), np.concatenate([k1, k2])
        pts = pts + (x0, y0)
        if len(np.unique(k)) < max(8, (config.min_coverage if attempt else 0.25) * n_angles):
            return None
        U = camera.rays(pts)
        # RANSAC over minimal 3-ray cones (points from three different profiles), deterministic;
        # the score counts profiles, not points, so several edges on one profile do not vote twice.
        # one edge per profile after the first pass: most are inliers, few hypotheses do
        iterations = config.ransac_iterations if attempt == 0 else max(12, config.ransac_iterations // 4)
        best_inl = _ransac_cone(U, k, n_angles, f, tol, iterations, rng_seed)
        if best_inl is None:
            return None
        # Least squares on the inliers, then one re-selection with a noise-scaled gate.
        w = _fit_cone(U[best_inl])
        if w is None:
            return None
        res = _cone_residuals_px(U, w, f)
        rms = np.sqrt(np.mean(res[best_inl] ** 2))
        inl = _best_per_ray(res, k, max(0.35, min(tol, 3.0 * rms)))
        if inl.sum() < 6:
            return None
        w = _fit_cone(U[inl])
        if w is None:
            return None
        res = _cone_residuals_px(U[inl], w, f)
        # Most Hough candidates are not spheres: give up as soon as the outline is not supported.
        if len(np.unique(k[inl])) < (0.2 if attempt == 0 else config.min_coverage) * n_angles:
            return None
        norm = np.linalg.norm(w)
        axis = w / norm
        alpha = float(np.arccos(min(1.0, 1.0 / norm)))
        centre = camera.project(axis[None, :] / axis[2])[0]
        radius_px = alpha * f
        # Recentre the profiles on the fitted outline and measure again with a narrower
        # window (the Hough candidate at reduced scale is good to ~1-2 px only).
        moved = np.hypot(centre[0] - u, centre[1] - v) + abs(radius_px - r)
        u, v, r = centre[0], centre[1], radius_px
        if not (config.r_min_px * 0.7 <= r <= config.r_max_px * 1.3):
            return None
        if moved < 0.05 and attempt > 0:
            break
    n = int(inl.sum())
    rms = float(np.sqrt(np.mean(res ** 2)))
    coverage = len(np.unique(k[inl])) / n_angles
    if coverage < config.min_coverage or rms > config.max_rms_px:
        return None
    if not (config.r_min_px <= radius_px <= config.r_max_px):
        return None
    # Centre uncertainty of a circle fit from n points spread over the arc (~ sigma*sqrt(2/n)),
    # inflated when only part of the outline is seen.
    sigma = max(rms, 0.05) * np.sqrt(2.0 / n) / max(coverage, 0.3)
    return Circle(uv=centre, radius_px=float(radius_px), axis=axis, alpha=alpha, sigma_px=float(sigma),
                  rms_px=rms, coverage=float(coverage), n_edges=n)




# ------------------------------------------------------------------ the outline model fit
#
# Each marker's image is fitted with a model of it: inside the known-size sphere's exact
# silhouette (the cone of rays at angle alpha from the centre ray, whatever the
# perspective and the lens distortion) a smooth shading profile in the sphere's surface
# normal (Lambert under any directional light is linear in the normal; quadratic terms
# take the ambient fall-off and broad highlights, one more the terminator, Lambert's clamp
# at the light's direction found on the previous pass); outside, a background
# plane; the whole blurred by the optics and the pixel's area. Nothing constrains the sign
# of any contrast, so a bright disc on a dark background, a dark limb on a bright one and
# a back-lit crescent are the same fit. The blur is analytic: across the outline the
# silhouette becomes Phi(-s / sigma) (s: signed distance to the outline [px]) and the
# normal's steep rise at the limb, sqrt(1 - rho^2) ~ sqrt(-2 s / r), becomes
# sqrt(sigma / r) h(s / sigma) sqrt(1 + rho), with h the Gaussian blur of sqrt(-t)+
# (tabulated once). For a given outline the model is linear in its 12 intensity
# coefficients (weighted least squares); the outline (centre ray, and the size when it is
# free) follows by Gauss-Newton with variable projection, under Tukey weights that drop
# what the model does not describe (a sharp highlight, the rod carrying the sphere, a
# neighbour, an occluder); saturated pixels are left out. All markers of an image are
# fitted together, as flat arrays: no per-pixel Python.

_N_SHADE, _N_BG = 9, 3
_PIXEL_SIGMA = 0.29    # a pixel's area as a Gaussian footprint (a 1-px box has sigma 0.29) [px]
#: means of the shading basis (1, q1, q2, nz, rho^2, q1^2 - q2^2, q1 q2, q1 nz, q2 nz) over
#: the disc and around the limb (rho = 0.9): contrast figures from the coefficients
_DISC_MEAN = np.array([1.0, 0, 0, 2.0 / 3.0, 0.5, 0, 0, 0, 0])
_LIMB_MEAN = np.array([1.0, 0, 0, np.sqrt(1 - 0.81), 0.81, 0, 0, 0, 0])


_LIMB_T0, _LIMB_DT, _LIMB_N = -12.0, 0.01, 2001


def _limb_table() -> tuple[np.ndarray, np.ndarray]:
    """h(t) = (sqrt(-t)+ * unit Gaussian)(t) and h'(t) tabulated on t in [-12, 8], step 0.01."""
    step = 0.0025
    y = np.arange(-60.0, 12.0, step)
    g = np.arange(-8.0, 8.0 + step / 2, step)
    kernel = np.exp(-0.5 * g ** 2)
    kernel /= kernel.sum()
    h = np.convolve(np.sqrt(np.maximum(-y, 0.0)), kernel, mode="same")
    t = _LIMB_T0 + _LIMB_DT * np.arange(_LIMB_N)
    ht = np.interp(t, y, h)
    return ht, np.gradient(ht, t)


_LIMB_H, _LIMB_DH = _limb_table()


def _limb(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h(t), h'(t)): the blurred sqrt(-t)+ and its slope; asymptotic below the table."""
    x = (t - _LIMB_T0) / _LIMB_DT
    i = np.clip(x.astype(np.int64), 0, _LIMB_N - 2)
    w = np.clip(x - i, 0.0, 1.0)
    h = _LIMB_H[i] * (1 - w) + _LIMB_H[i + 1] * w
    dh = _LIMB_DH[i] * (1 - w) + _LIMB_DH[i + 1] * w
    far = t < _LIMB_T0
    if far.any():
        tf = -t[far]
        h[far] = np.sqrt(tf) * (1.0 - 1.0 / (8.0 * tf * tf))
        dh[far] = -0.5 / np.sqrt(tf)
    return h, dh


@dataclass(frozen=True)
class MarkerFit:
    """The model fit of one expected marker (see :func:`measure_markers`).

    circle : the outline (None when the fit was rejected, see ``reason``)
    snr : how much better the sphere model explains the crop than the background alone,
        as an amplitude in noise sigmas (square root of the drop of chi-square)
    contrast : mean of the disc minus the background [noise sigmas], signed
    limb_contrast : the disc near its limb (rho = 0.9) minus the background [noise sigmas]
    saturated : share of the disc's pixels at 255
    """

    circle: Circle | None
    snr: float
    contrast: float
    limb_contrast: float
    saturated: float
    reason: str = ""


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _tangent_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) each, orthogonal to the unit rays a (K, 3) and to each other."""
    ref = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = _unit(np.cross(a, ref))
    return e1, np.cross(a, e1)


class _Crops:
    """The pixels around each expected outline of one or more images, one row per outline
    (padded with zero weight): a ring from ``inner`` to ``reach`` [px] around the expected
    centre, clipped to the image, every other pixel (a checkerboard) where ``sparse``."""

    def __init__(self, jobs: list, extra_blur: float):
        rows = []
        for image, grid, uv, reach, inner, sparse, strips in jobs:
            H, W = image.shape
            for (u, v), m, m0, sp, strip in zip(uv, reach, inner, sparse, strips):
                x0, x1 = max(int(np.floor(u - m)), 0), min(int(np.ceil(u + m)) + 1, W)
                y0, y1 = max(int(np.floor(v - m)), 0), min(int(np.ceil(v + m)) + 1, H)
                if x1 - x0 < 3 or y1 - y0 < 3:
                    rows.append(None)
                    continue
                crop = image[y0:y1, x0:x1]
                yy, xx = np.mgrid[y0:y1, x0:x1]
                d2 = (xx - u) ** 2 + (yy - v) ** 2
                sel = (d2 <= m * m) & (d2 >= m0 * m0)
                if sp:
                    sel &= (xx + yy) % 2 == 0
                blurred = (cv2.GaussianBlur(crop.astype(np.float32), (0, 0), extra_blur, borderType=cv2.BORDER_REPLICATE)[sel]
                           if extra_blur > 0 else None)
                keep = np.ones(int(sel.sum()), bool)
                if strip[2] > 0:               # a strip to leave out: the rod that carries the sphere
                    ox, oy = xx[sel] - u, yy[sel] - v
                    keep = ~((ox * strip[0] + oy * strip[1] > 0) & (np.abs(ox * strip[1] - oy * strip[0]) < strip[2]))
                rows.append((crop[sel], blurred, xx[sel], yy[sel], grid[y0:y1, x0:x1][sel], keep))
        K = len(rows)
        n = max([len(q[0]) for q in rows if q is not None] + [1])
        self.d = np.zeros((K, n), np.float32)
        self.d_blurred = np.zeros((K, n), np.float32) if extra_blur > 0 else self.d
        self.x = np.zeros((K, n))
        self.y = np.zeros((K, n))
        xy = np.zeros((K, n, 2))
        self.valid = np.zeros((K, n), np.float32)
        self.present = np.zeros((K, n), bool)
        self.count = np.zeros(K, int)
        for k, q in enumerate(rows):
            if q is None:
                continue
            m = len(q[0])
            self.count[k] = m
            self.d[k, :m] = q[0]
            if extra_blur > 0:
                self.d_blurred[k, :m] = q[1]
            self.x[k, :m], self.y[k, :m], xy[k, :m] = q[2], q[3], q[4]
            self.present[k, :m] = True
        self.U = _unit(np.concatenate([xy, np.ones((K, n, 1))], axis=2))
        self.U[~self.present] = (0.0, 0.0, 1.0)
        self.saturated = self.present & (self.d >= 254.5)
        keep = np.zeros((K, n), bool)
        for k, q in enumerate(rows):
            if q is not None:
                keep[k, :len(q[5])] = q[5]
        self.valid = (self.present & keep & (self.d < 254.5) & (self.d > 0.5)).astype(np.float32)


def measure_markers(image: np.ndarray, camera, axes: np.ndarray, alphas: np.ndarray, noise: float,
                    config: DetectorConfig = DetectorConfig(), fit_size: bool = False, coarse: bool = False,
                    gate_px: float | None = None, strips: np.ndarray | None = None) -> list[MarkerFit]:
    """Fit the outline model (see above) to each expected marker of a grey uint8 image:
    the per-image measurement of the tracker, from expected outlines to measured ones.

    axes : (K, 3) expected centre rays (camera frame); alphas : (K,) expected outline
        half-angles [rad] (arcsin of the sphere's radius over its distance)
    noise : the image's noise sigma [grey levels] (:func:`estimate_noise`); the
        acceptance thresholds are in units of it
    fit_size : also fit alpha (a candidate of unknown distance); else it stays as given
    coarse : the expected outlines may be a few pixels off (a coarse pose, a candidate):
        read twice as far around them and start with a blurred pass
    gate_px : a fit ending further than this from where it started is rejected [px]
        (default: the margin read around the outline)
    strips : (K, 3) optional per marker (unit image direction dx, dy, half-width [px]):
        pixels from the centre along that direction within the half-width are left out
        (the rod that carries the sphere; half-width 0: none)
    camera : a :class:`~pbd_robot.vision.camera.RayLookup` (``f_px``, ``project``, ``grid()``)
    Only the pixels within a ring around each expected outline are read.
    """
    return measure_markers_many([(image, camera, axes, alphas, noise, strips)], config, fit_size, coarse, gate_px)[0]


def measure_markers_many(jobs: list, config: DetectorConfig = DetectorConfig(), fit_size: bool = False,
                         coarse: bool = False, gate_px: float | None = None) -> list[list[MarkerFit]]:
    """:func:`measure_markers` of several images at once (one set of array operations for
    all their markers): ``jobs`` = [(image, camera, axes, alphas, noise[, strips]), ...];
    a list of fits per job."""
    prepared, f_all, ax_all, al_all, uv_all, noise_all, sizes = [], [], [], [], [], [], []
    widen = 2.0 if coarse else 1.0
    for job in jobs:
        image, camera, axes, alphas, noise = job[:5]
        strips = job[5] if len(job) > 5 and job[5] is not None else np.zeros((len(axes), 3))
        axes = _unit(np.asarray(axes, np.float64).reshape(-1, 3))
        alphas = np.asarray(alphas, np.float64).reshape(-1)
        f = camera.f_px
        uv = camera.project(axes / axes[:, 2:3]) if len(axes) else np.zeros((0, 2))
        r = alphas * f
        margin = widen * np.maximum(config.fit_margin_px, config.fit_margin_rel * r)
        inner = np.maximum(0.0, r - widen * np.maximum(config.fit_inside_px, config.fit_inside_rel * r))
        prepared.append((image, camera.grid(), uv, r + margin, inner, r > config.fit_sparse_radius_px,
                         np.asarray(strips, float).reshape(-1, 3)))
        f_all.append(np.full(len(axes), f))
        ax_all.append(axes)
        al_all.append(alphas)
        uv_all.append(uv)
        noise_all.append(np.full(len(axes), max(float(noise), 0.3)))
        sizes.append(len(axes))
    K = sum(sizes)
    if K == 0:
        return [[] for _ in jobs]
    crops = _Crops(prepared, config.fit_coarse_blur_px if coarse else 0.0)
    f = np.concatenate(f_all)
    cam_of = np.repeat(np.arange(len(jobs)), sizes)
    fits = _fit(crops, [j[1] for j in jobs], cam_of, np.concatenate(ax_all), np.concatenate(al_all).copy(),
                np.concatenate(uv_all), f, np.concatenate(noise_all), config, fit_size, coarse, gate_px, widen)
    out, i = [], 0
    for n in sizes:
        out.append(fits[i:i + n])
        i += n
    return out


def _project_all(cameras, cam_of, axes):
    uv = np.zeros((len(axes), 2))
    for c, cam in enumerate(cameras):
        sel = cam_of == c
        if sel.any():
            uv[sel] = cam.project(axes[sel] / axes[sel, 2:3])
    return uv


def _fit(crops, cameras, cam_of, axes, alphas, uv, f, noise, config, fit_size, coarse, gate_px, widen):
    K, n = crops.d.shape
    U, X, Y = crops.U, crops.x, crops.y
    fk = f[:, None]
    r = alphas * f
    uv0 = uv.copy()
    margin = widen * np.maximum(config.fit_margin_px, config.fit_margin_rel * r)
    gate = margin if gate_px is None else np.full(K, float(gate_px))
    wts = crops.valid.copy()
    done = crops.count < 12
    nparam = 3 if fit_size else 2
    NB = _N_SHADE + _N_BG + 1
    NJ = np.tile(np.eye(nparam), (K, 1, 1))
    coef = np.zeros((K, NB))
    scale = noise.copy()
    sig0 = float(np.hypot(config.blur_px, _PIXEL_SIGMA))
    extra = config.fit_coarse_blur_px if coarse else 0.0
    passes = ([extra] if extra > 0 else []) + [0.0] * config.fit_iterations
    reweight = {0, 1} if extra <= 0 else {0, 1, 2}
    e = np.zeros((K, n), np.float32)
    s = np.zeros((K, n))
    eye_nb = np.eye(NB)
    for it, blur_extra in enumerate(passes):
        sigma = float(np.hypot(sig0, blur_extra))
        d = crops.d_blurred if blur_extra > 0 else crops.d
        e1, e2 = _tangent_basis(axes)
        p = U @ np.stack([e1, e2, axes], axis=2)                     # (K, n, 3)
        p1, p2, p3 = p[..., 0], p[..., 1], p[..., 2]
        sin_t = np.hypot(p1, p2)
        theta = np.arctan2(sin_t, p3)
        al = alphas[:, None]
        rk = r[:, None]
        s = (theta - al) * fk                                       # signed distance to the outline [px]
        t = s / sigma
        C = ndtr(-t)
        dC = np.exp(-0.5 * t * t) * (-1.0 / (np.sqrt(2 * np.pi) * sigma))
        sa = np.sin(al)
        rho_raw = sin_t / sa
        inside = rho_raw < 1.0
        rho = np.minimum(rho_raw, 1.0)
        shrink = np.where(inside, 1.0, 1.0 / np.maximum(rho_raw, 1e-12))
        q1, q2 = p1 / sa * shrink, p2 / sa * shrink
        h, dh = _limb(t)
        rootr = np.sqrt(sigma / rk)
        root1 = np.sqrt(1.0 + rho)
        nz = rootr * root1 * h
        dx, dy = (X - uv[:, :1]) / rk, (Y - uv[:, 1:]) / rk
        out = 1.0 - C
        # the terminator: Lambert's clamp max(0, n.l) = n.l - min(0, n.l), with the light's
        # direction l from the linear terms of the previous pass
        if it <= max(reweight):          # then held, like the weights: the model must stay put to converge
            lam = coef[:, 1:4] / np.maximum(np.linalg.norm(coef[:, 1:4], axis=1, keepdims=True), 1e-9)
        g = lam[:, :1] * q1 + lam[:, 1:2] * q2 + lam[:, 2:3] * nz
        shadow = np.minimum(g, 0.0)
        A = np.stack([C, C * q1, C * q2, nz, C * rho * rho, C * (q1 * q1 - q2 * q2), C * q1 * q2,
                      nz * q1, nz * q2, out, out * dx, out * dy, C * shadow], axis=2).astype(np.float32)   # (K, n, 13)
        Aw = A * wts[..., None]
        AwT = Aw.transpose(0, 2, 1)
        Nm = (AwT @ A).astype(np.float64)
        Nm += eye_nb * (1e-6 * np.trace(Nm, axis1=1, axis2=2) / NB + 1e-9)[:, None, None]
        coef = np.linalg.solve(Nm, (AwT @ d[..., None]).astype(np.float64))[..., 0]
        c = coef.astype(np.float32)
        e = d - (A @ c[..., None])[..., 0]
        # d(model)/d(parameter) per pixel: the chain through s, q1, q2 and rho for a tangent
        # turn of the axis by delta_1, delta_2 (and alpha, when free)
        cc = [coef[:, j:j + 1] for j in range(NB)]
        cs = cc[0] + cc[1] * q1 + cc[2] * q2 + cc[4] * rho * rho + cc[5] * (q1 * q1 - q2 * q2) + cc[6] * q1 * q2 \
            - cc[9] - cc[10] * dx - cc[11] * dy + cc[12] * shadow     # times dC
        in_shadow = (g < 0) * cc[12] * C                                # times dg
        cn = cc[3] + cc[7] * q1 + cc[8] * q2                          # times d nz
        sin_safe = np.maximum(sin_t, 1e-9)
        dnz_ds = rootr * root1 * dh / sigma
        dnz_drho = rootr * h * 0.5 / root1
        mask = inside.astype(np.float64)
        cols = []
        for pi, first in ((p1, True), (p2, False)):
            ds_i = -fk * pi / sin_safe
            dq = -p3 / sa * mask
            drho = -pi * p3 / (sin_safe * sa) * mask
            dq1, dq2 = (dq, 0.0) if first else (0.0, dq)
            dnz_i = dnz_ds * ds_i + dnz_drho * drho
            cols.append(cs * dC * ds_i + cn * dnz_i
                        + C * (cc[1] * dq1 + cc[2] * dq2 + cc[4] * 2 * rho * drho
                               + cc[5] * 2 * (q1 * dq1 - q2 * dq2) + cc[6] * (dq1 * q2 + q1 * dq2))
                        + nz * (cc[7] * dq1 + cc[8] * dq2)
                        + in_shadow * (lam[:, :1] * dq1 + lam[:, 1:2] * dq2 + lam[:, 2:3] * dnz_i))
        if fit_size:
            ca = np.cos(al)
            dq1, dq2 = -q1 * ca / sa * mask, -q2 * ca / sa * mask
            drho = -rho * ca / sa * mask
            dnz_a = -dnz_ds * fk + dnz_drho * drho - 0.5 * nz / al
            cols.append(-cs * dC * fk + cn * dnz_a
                        + C * (cc[1] * dq1 + cc[2] * dq2 + cc[4] * 2 * rho * drho
                               + cc[5] * 2 * (q1 * dq1 - q2 * dq2) + cc[6] * (dq1 * q2 + q1 * dq2))
                        + nz * (cc[7] * dq1 + cc[8] * dq2)
                        + in_shadow * (lam[:, :1] * dq1 + lam[:, 1:2] * dq2 + lam[:, 2:3] * dnz_a))
        J = np.stack(cols, axis=2).astype(np.float32)               # (K, n, nparam)
        # variable projection: only what the intensity coefficients cannot absorb moves the outline
        J = J - A @ np.linalg.solve(Nm, (AwT @ J).astype(np.float64)).astype(np.float32)
        Jw = J * wts[..., None]
        NJ = (Jw.transpose(0, 2, 1) @ J).astype(np.float64) + 1e-12 * np.eye(nparam)
        step = np.linalg.solve(NJ, (Jw.transpose(0, 2, 1) @ e[..., None]).astype(np.float64))[..., 0]
        scale = np.sqrt((wts * e * e).sum(axis=1) / np.maximum(wts.sum(axis=1), 1.0))
        scale = np.maximum(scale, 0.5 * noise * (sig0 / sigma))
        if it in reweight:      # Tukey weights; reweighting on every pass would make the centre oscillate
            tukey = 4.685 * scale[:, None]
            wts = crops.valid * np.where(np.abs(e) < tukey, (1.0 - (e / tukey) ** 2) ** 2, 0.0).astype(np.float32)
        # the step: turn the axis, change the size; at most 0.3 radii at once
        step_px = np.linalg.norm(step[:, :2], axis=1) * f
        step *= np.minimum(1.0, 0.3 * r / np.maximum(step_px, 1e-12))[:, None]
        step[done] = 0.0
        axes = _unit(axes + step[:, :1] * e1 + step[:, 1:2] * e2)
        if fit_size:
            alphas = np.clip(alphas + step[:, 2], 1e-4, 0.5)
            r = alphas * f
        uv = _project_all(cameras, cam_of, axes)
        if blur_extra <= 0 and it >= max(reweight):
            done |= np.abs(step).max(axis=1) * f < config.fit_tol_px
            if done.all():
                break
    # a fit still creeping by less than a few tolerances at the end is kept (noise can
    # keep a pass's step above the tolerance, not the outline's place)
    converged = (done | (np.abs(step).max(axis=1) * f < 5 * config.fit_tol_px)) & (crops.count >= 12)
    # the background alone (a plane over the crop), against the sphere model: the signal
    d = crops.d
    ssr_model = (wts * e * e).sum(axis=1)
    P = np.stack([np.ones_like(dx), dx, dy], axis=2)
    Pw = P * wts[..., None]
    cb = np.linalg.solve(Pw.transpose(0, 2, 1) @ P + 1e-9 * np.eye(3), Pw.transpose(0, 2, 1) @ d[..., None].astype(np.float64))
    eb = d - (P @ cb)[..., 0]
    ssr_bg = (wts * eb * eb).sum(axis=1)
    snr = np.sqrt(np.maximum(ssr_bg - ssr_model, 0.0)) / np.maximum(scale, 1e-6)
    contrast = (coef[:, :_N_SHADE] @ _DISC_MEAN - coef[:, 9]) / noise
    limb = (coef[:, :_N_SHADE] @ _LIMB_MEAN - coef[:, 9]) / noise
    disc = (s < 0) & crops.present
    saturated = (crops.saturated & disc).sum(axis=1) / np.maximum(disc.sum(axis=1), 1)
    band = (np.abs(s) < 1.5) & crops.present
    coverage = (wts * band).sum(axis=1) / np.maximum(band.sum(axis=1), 1)
    cov_c = np.linalg.inv(NJ)[:, :2, :2] * (scale ** 2)[:, None, None]
    sigma_px = np.sqrt(np.maximum(0.5 * np.trace(cov_c, axis1=1, axis2=2), 1e-12)) * f
    moved = np.hypot(*(uv - uv0).T)
    out = []
    for k in range(K):
        reason = ""
        if crops.count[k] < 12:
            reason = "outside the image"
        elif not converged[k]:
            reason = "the fit did not converge"
        elif moved[k] > gate[k]:
            reason = f"the outline is {moved[k]:.1f} px from where it was expected"
        elif not config.r_min_px * 0.7 <= r[k] <= config.r_max_px * 1.3:
            reason = f"outline radius {r[k]:.1f} px out of range"
        elif snr[k] < config.min_snr:
            reason = f"too faint (signal {snr[k]:.1f} x noise)"
        elif coverage[k] < config.min_coverage:
            reason = f"only {coverage[k] * 100:.0f} % of the outline fits"
        circle = None
        if not reason:
            circle = Circle(uv=uv[k].copy(), radius_px=float(r[k]), axis=axes[k].copy(), alpha=float(alphas[k]),
                            sigma_px=float(sigma_px[k]), rms_px=float(scale[k] / noise[k]), coverage=float(coverage[k]),
                            n_edges=int(band[k].sum()), snr=float(snr[k]), contrast=float(contrast[k]),
                            limb_contrast=float(limb[k]), saturated=float(saturated[k]))
        out.append(MarkerFit(circle, float(snr[k]), float(contrast[k]), float(limb[k]), float(saturated[k]), reason))
    return out


def merge_duplicates(circles: list[Circle]) -> list[Circle]:
    """Keep the best-supported of outlines that coincide (centre and radius within 1.5 px)."""
    circles = sorted(circles, key=lambda c: (c.sigma_px, c.rms_px))
    kept: list[Circle] = []
    for c in circles:
        if all(np.hypot(*(c.uv - k.uv)) > 1.5 or abs(c.radius_px - k.radius_px) > 1.5 for k in kept):
            kept.append(c)
    return kept
