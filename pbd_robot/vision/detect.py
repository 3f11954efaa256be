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

The tracker's measurement of an expected marker, the model fit of its image, is in
:mod:`pbd_robot.vision.outline_fit`.
"""

from __future__ import annotations

import functools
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
    fit_light: bool = True            # the outline fit also fits the light's direction (vision.outline_fit; ~3x its CPU time)
    # the polar check of circle candidates (polar_circles)
    polar_min_f: float = 6.0          # coherent edge energy over the incoherent rest, per angular degree of freedom
    polar_max_circles: int = 24       # candidates located precisely, the most coherent first
    polar_hough_param2: float = 8.0  # the accumulator threshold before the fast check (the thorough search: hough_param2)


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
    gx = np.ascontiguousarray(cv2.Sobel(small, cv2.CV_32F, 1, 0)[::2, ::2])
    gy = np.ascontiguousarray(cv2.Sobel(small, cv2.CV_32F, 0, 1)[::2, ::2])
    mag = cv2.magnitude(gx, gy).ravel()
    k = int(0.999 * (mag.size - 1))
    strong = float(np.partition(mag, k)[k])          # the 99.9th percentile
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


def merge_duplicates(circles: list[Circle]) -> list[Circle]:
    """Keep the best-supported of outlines that coincide (centre and radius within 1.5 px)."""
    circles = sorted(circles, key=lambda c: (c.sigma_px, c.rms_px))
    kept: list[Circle] = []
    for c in circles:
        if all(np.hypot(*(c.uv - k.uv)) > 1.5 or abs(c.radius_px - k.radius_px) > 1.5 for k in kept):
            kept.append(c)
    return kept


# ------------------------------------------------------------ the polar check of candidates
def _polar_edges(image: np.ndarray, u: np.ndarray, v: np.ndarray, s: np.ndarray, n_angles: int, order: int,
                 span: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Radial profiles of the image around each centre (u, v) (M,) at distances s (M, J)
    [px] along ``n_angles`` directions, their outward differences over +-``span`` samples
    (M, A, J - 2 span), those differences kept to angular orders <= ``order`` (the coherent
    part of an outline: its contrast and its distance vary smoothly around it, whatever
    the light), the noise variance of a difference (M, J - 2 span) from the orders above,
    and the profiles themselves (M, A, J)."""
    M, J = s.shape
    theta = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    cos, sin = np.cos(theta)[None, :, None], np.sin(theta)[None, :, None]
    mx = (u[:, None, None] + cos * s[:, None, :]).astype(np.float32).reshape(M * n_angles, J)
    my = (v[:, None, None] + sin * s[:, None, :]).astype(np.float32).reshape(M * n_angles, J)
    prof = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.reshape(M, n_angles, J).astype(np.float32)
    diff = prof[:, :, 2 * span:] - prof[:, :, :-2 * span]
    B = _angular_basis(n_angles, order)                       # (A, 2 order + 1), orthonormal columns
    low = B @ (B.T @ diff)
    high = ((diff - low) ** 2).sum(axis=1) / max(n_angles - B.shape[1], 1)
    return low, high, theta, prof


@functools.cache
def _angular_basis(n_angles: int, order: int) -> np.ndarray:
    """Orthonormal Fourier basis (A, 2 order + 1) of the angular orders <= order (cached: read only)."""
    theta = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    cols = [np.full(n_angles, 1.0 / np.sqrt(n_angles))]
    for k in range(1, order + 1):
        cols += [np.cos(k * theta) * np.sqrt(2.0 / n_angles), np.sin(k * theta) * np.sqrt(2.0 / n_angles)]
    basis = np.stack(cols, axis=1).astype(np.float32)
    basis.flags.writeable = False
    return basis


def _edge_radii(low: np.ndarray, s: np.ndarray, j0: np.ndarray | None, window: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate and direction the outline's edge in the coherent differences ``low``
    (M, A, J) at distances s (M, J) [px]: near sample j0 (M,), the strongest difference of
    the sign there within +-window samples; without j0, the outermost difference of
    either sign at least a quarter of the strongest of that direction (a dark limb makes an
    inner ring, never an outer one). To sub-sample by a parabola. Returns the edge
    distances (M, A) [px] and their strength (M, A)."""
    M, A, J = low.shape
    if j0 is None:
        mag = np.abs(low)
        lo = mag >= 0.25 * mag.max(axis=2, keepdims=True)
        lo[..., 1:-1] &= (mag[..., 1:-1] >= mag[..., :-2]) & (mag[..., 1:-1] >= mag[..., 2:])
        lo[..., 0] = lo[..., -1] = False
        jp = np.where(lo.any(axis=2), J - 1 - np.argmax(lo[..., ::-1], axis=2), J // 2)
        sign = np.sign(np.take_along_axis(low, jp[..., None], axis=2))
    else:
        jj = np.clip(j0[:, None] + np.arange(-window, window + 1)[None, :], 1, J - 2)
        sign = np.sign(np.take_along_axis(low, np.broadcast_to(j0[:, None, None], (M, A, 1)), axis=2))
        vals = np.take_along_axis(low, np.broadcast_to(jj[:, None, :], (M, A, jj.shape[1])), axis=2) * sign
        jp = jj[np.arange(M)[:, None], np.argmax(vals, axis=2)]
    jp = np.clip(jp, 1, J - 2)
    g0, g1, g2 = (np.take_along_axis(low, (jp + d)[..., None], axis=2)[..., 0] * sign[..., 0] for d in (-1, 0, 1))
    den = g0 - 2 * g1 + g2
    delta = np.clip(np.where(den < 0, 0.5 * (g0 - g2) / np.where(den < 0, den, -1.0), 0.0), -0.5, 0.5)
    step = s[:, 1:2] - s[:, :1]
    return np.take_along_axis(s, jp, axis=1) + delta * step, np.maximum(g1, 0.0)


#: a linear interpolation's footprint (cv2.remap) as a Gaussian [px], and a pixel's area
_REMAP_SIGMA = float(np.hypot(0.41, 0.29))


@functools.cache
def _blurred_root(step: float = 0.02, reach: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """h(t) = sqrt(-t)+ blurred by a unit Gaussian, tabulated on t in [-reach, reach]
    (grid (T,), values (T,)): the rise of a sphere's surface normal towards the viewer
    just inside its limb (sqrt of the depth inside the outline), as the optics blur it."""
    z = np.arange(-6.0, 6.0 + step / 2, step)
    kernel = np.exp(-0.5 * z * z)
    kernel /= kernel.sum()
    t = np.arange(-reach, reach + step / 2, step)
    y = np.arange(-reach - 6.0, reach + 6.0 + step / 2, step)
    h = np.convolve(np.sqrt(np.maximum(-y, 0.0)), kernel, mode="same")
    return t, np.interp(t, y, h)


@functools.cache
def _limb_basis(offsets: tuple, sigma: float, grid_step: float, n_angles: int, order: int):
    """For :func:`_limb_edges` (cached, read only): the edge places g (G,) [px], per model
    term an orthonormal basis of the models with the edge at each place (4, J, G), one
    of the smooth profiles without an edge (J, 3), and the angular low pass (A, A) of
    the orders <= order."""
    offsets = np.asarray(offsets)
    half = 0.5 * (offsets[-1] - offsets[0])
    g = np.arange(-0.5 * half, 0.5 * half + grid_step / 2, grid_step)          # (G,) edge places
    tt, hh = _blurred_root()
    t = (offsets[None, :] - g[:, None]) / sigma                                # (G, J)
    inside = ndtr(-t)
    root = np.sqrt(sigma) * np.interp(-t, -tt[::-1], hh[::-1])
    cols = np.stack([inside, root, 1.0 - inside], axis=2)                     # (G, J, 3)
    Q = np.ascontiguousarray(np.linalg.qr(cols)[0].transpose(2, 1, 0)).astype(np.float32)           # (4, J, G)
    smooth = np.linalg.qr(np.stack([np.ones_like(offsets), offsets, offsets ** 2], axis=1))[0].astype(np.float32)
    B = _angular_basis(n_angles, order)
    low_pass = (B @ B.T).astype(np.float32)
    for a in (g, Q, smooth, low_pass):
        a.flags.writeable = False
    return g, Q, smooth, low_pass


def _limb_edges(prof: np.ndarray, offsets: np.ndarray, sigma: float, order: int,
                grid_step: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate and direction the outline's place in the radial profiles ``prof``
    (M, A, J), sampled at ``offsets`` (J,) [px] from the current outline, by the model of
    a sphere's image across its limb: inside, a level, a slope and the blurred square-root
    rise of the surface normal; outside, the background's level; a blurred step between
    (all four free in sign: any light). The profiles are first kept to the angular
    orders <= ``order`` (the outline is coherent around the circle, the noise is
    not); the edge is where the model explains the most of a profile, over a grid of
    places ``grid_step`` apart within half the window, to a fraction of the grid by a
    parabola. Returns the edges (M, A) [px, from the current outline] and their weights
    (M, A): what the edge explains beyond a smooth profile (its contrast, as the
    root of that energy)."""
    M, A, J = prof.shape
    p = prof - prof.mean(axis=2, keepdims=True)
    g, Q, smooth, low_pass = _limb_basis(tuple(np.round(offsets, 6)), round(sigma, 3), grid_step, A, order)
    p = (low_pass @ p).reshape(M * A, J)
    energy = np.zeros((M * A, len(g)), np.float32)                             # (M A, G)
    for k in range(Q.shape[0]):
        part = p @ Q[k]
        energy += part * part
    e_smooth = ((p @ smooth) ** 2).sum(axis=1)
    best = np.clip(np.argmax(energy, axis=1), 1, len(g) - 2)
    e0, e1, e2 = (np.take_along_axis(energy, (best + d)[:, None], axis=1)[:, 0] for d in (-1, 0, 1))
    den = e0 - 2 * e1 + e2
    delta = np.clip(np.where(den < 0, 0.5 * (e0 - e2) / np.where(den < 0, den, -1.0), 0.0), -0.5, 0.5)
    edge = g[best] + delta * grid_step
    return edge.reshape(M, A), np.sqrt(np.maximum(e1 - e_smooth, 0.0)).reshape(M, A)


def _fit_outline(radius: np.ndarray, w: np.ndarray, theta: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The outline through edge distances (M, A) [px] of weights w (M, A) in directions
    theta (A,): e(theta) = rho + du cos + dv sin + the second order an ellipse adds, by
    weighted least squares, once more without the edges far off (a neighbour, the rod).
    Returns (du, dv, rho) (M, 3), the weighted RMS about the fit [px], and the share of
    directions whose edge supports it."""
    basis = np.stack([np.ones_like(theta), np.cos(theta), np.sin(theta), np.cos(2 * theta), np.sin(2 * theta)], 1)
    for _ in range(2):
        Bw = basis[None] * w[..., None]
        N = Bw.transpose(0, 2, 1) @ basis[None] + 1e-9 * np.eye(5)
        coef = np.linalg.solve(N, (Bw.transpose(0, 2, 1) @ radius[..., None]))[..., 0]
        res = radius - coef @ basis.T
        rms = np.sqrt((w * res ** 2).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-9))
        w = np.where(np.abs(res) < np.maximum(3.0 * rms, 0.5)[:, None], w, 0.0)
    share = (w > 0.25 * np.maximum(w.max(axis=1, keepdims=True), 1e-9)).mean(axis=1)
    return coef[:, [1, 2, 0]], rms, share


def polar_circles(image: np.ndarray, camera, candidates: np.ndarray, config: DetectorConfig = DetectorConfig()
                  ) -> list[Circle]:
    """The circle candidates (M, 3: u, v, r [px], from :func:`hough_candidates`) that are
    outlines, each located to a fraction of a pixel, all candidates at once: radial
    profiles around each, their outward differences kept to low angular orders (an
    outline is coherent around its circumference, texture and noise are not), the
    outline's edge in every direction, and a circle (with an ellipse's second order)
    through those edges. Twice wide (a candidate can be a few pixels off), then narrow
    about the fit with more directions. A candidate is kept when its coherent edge
    stands ``polar_min_f`` times above the incoherent rest (an F ratio, in the image's own
    noise and clutter) and supports most of the outline. ``camera``: a RayLookup (``rays``,
    ``f_px``). The result is a coarse outline (the ellipse's centre, ~0.1-0.5 px): the
    tracker measures the markers it identifies with the model fit."""
    c = np.asarray(candidates, np.float64).reshape(-1, 3)
    if len(c) == 0:
        return []
    u, v, r = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
    t = np.linspace(0.4, 1.6, 36)
    for it in range(2):
        s = r[:, None] * t[None, :]
        low, high, theta, _ = _polar_edges(image, u, v, s, 32, 3, 1)
        if it == 0:
            # only the most coherent candidates go on (most of Hough's are texture)
            F = ((low ** 2).mean(axis=1) / np.maximum(high, 1e-6)).max(axis=1)
            best = np.argsort(-F)[: 2 * config.polar_max_circles]
            best = best[F[best] >= config.polar_min_f]
            u, v, r, s, low = u[best], v[best], r[best], s[best], low[best]
            if len(u) == 0:
                return []
        radius, w = _edge_radii(low, s[:, 1:-1], None, 0)
        fit, _, _ = _fit_outline(radius, w, theta)
        ok = np.hypot(fit[:, 0], fit[:, 1]) < 0.6 * r
        u, v = np.where(ok, u + fit[:, 0], u), np.where(ok, v + fit[:, 1], v)
        r = np.where(ok, np.clip(fit[:, 2], 0.5 * r, 1.5 * r), r)
    keep = (r >= config.r_min_px * 0.7) & (r <= config.r_max_px * 1.3)
    u, v, r = u[keep], v[keep], r[keep]
    if len(u) == 0:
        return []
    # narrow, twice: +-3 px about the fitted outline, 0.5 px apart, differences over +-1 px
    # (the steepest difference, which a steep shading inside the limb can pull inwards by
    # up to 1.5 px); then once by the model of a sphere's limb (_limb_edges), +-4 px
    n_angles = 64
    for it in range(3):
        offsets = np.arange(-4.0, 4.01, 0.5) if it == 2 else np.arange(-3.0, 3.01, 0.5)
        s = r[:, None] + offsets[None, :]
        low, high, theta, prof = _polar_edges(image, u, v, s, n_angles, 4, 2)
        s_d = s[:, 2:-2]
        if it < 2:
            radius, w = _edge_radii(low, s_d, None, 0)
        else:
            edge, w = _limb_edges(prof, offsets, float(np.hypot(config.blur_px, _REMAP_SIGMA)), 6)
            radius = r[:, None] + edge
        fit, rms, share = _fit_outline(radius, w, theta)
        if it < 2:
            u_near, v_near, r_near, rms_near, share_near = u + fit[:, 0], v + fit[:, 1], np.maximum(fit[:, 2], 1.0), rms, share
            u, v, r = u_near, v_near, r_near
        else:
            # the limb model moves an outline a pixel or two at most: further, it is not a
            # sphere's limb (a streak of motion blur, a neighbour): the steepest difference stays
            u, v, r = u + fit[:, 0], v + fit[:, 1], np.maximum(fit[:, 2], 1.0)
            near = (np.hypot(u - u_near, v - v_near) < 0.15 * r_near + 1.0) & (np.abs(r - r_near) < 0.1 * r_near + 1.0)
            u, v, r = np.where(near, u, u_near), np.where(near, v, v_near), np.where(near, r, r_near)
            # the support of the outline as the steepest differences found it (the limb
            # model's weights, its edges' contrasts, vary more around an outline)
            rms, share = np.where(near, rms, rms_near), share_near
    # the coherence of the steepest differences at the outline or up to 1 px inside it
    # (shading steepens just inside a limb)
    j = np.round((r[:, None] - s_d[:, :1]) / 0.5).astype(int) + np.arange(-2, 1)[None, :]
    F = np.take_along_axis((low ** 2).mean(axis=1) / np.maximum(high, 1e-6), np.clip(j, 0, s_d.shape[1] - 1),
                           axis=1).max(axis=1)
    out = []
    f_px = camera.f_px
    for i in np.argsort(-F)[: config.polar_max_circles]:
        uv = np.array([u[i], v[i]])
        radius_px = float(r[i])
        if not (F[i] >= config.polar_min_f and config.r_min_px * 0.7 <= radius_px <= config.r_max_px * 1.3
                and share[i] >= config.min_coverage):
            continue
        n_edges = int(round(share[i] * n_angles))
        sigma = max(float(rms[i]), 0.05) * np.sqrt(2.0 / max(n_edges, 1)) / max(share[i], 0.3)
        out.append(Circle(uv=uv, radius_px=radius_px, axis=camera.rays(uv[None])[0], alpha=radius_px / f_px,
                          sigma_px=float(sigma), rms_px=float(rms[i]), coverage=float(share[i]), n_edges=n_edges,
                          snr=float(np.sqrt(F[i]))))
    return merge_duplicates(out)
