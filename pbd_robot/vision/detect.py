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

The full search's fast check of Hough candidates (their coherent edge, located by a model
of a sphere's limb) is in :mod:`pbd_robot.vision.polar`; the tracker's measurement of an
expected marker, the model fit of its image, is in :mod:`pbd_robot.vision.outline_fit`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .camera import Camera
from .compiled import sobel_magnitude_grid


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
    hough_split_px: float = 16.0      # ... and for outlines larger than this on the image scaled by half that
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
    fit_sparse_radius_px: float = 14.0   # larger outlines: every other pixel (a checkerboard) is enough (coarse: half of it)
    fit_quarter_radius_px: float = math.inf  # the wide fit (coarse) reads one pixel in four of outlines larger than this
                                             # [px] (the tracker's first fit of the full search: 16)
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
    from eight bands of 16 rows across the middle half of the image (stacked into one
    image, filtered at once in integers (exact), each band's first and last row and
    column left out, as where the kernel reaches into the next band or the border)."""
    h, w = image.shape
    rows = np.linspace(h // 4, 3 * h // 4 - 16, 8).astype(int) if h >= 64 else [0]
    bands = [image[y:y + 16, w // 8: 7 * w // 8] for y in rows]
    bands = [b for b in bands if b.shape[0] > 2 and b.shape[1] > 2]
    if not bands:
        raise ValueError(f"an image of {w} x {h} px is too small to estimate its noise")
    bh = bands[0].shape[0]
    k = np.array([1, -2, 1], np.float32)        # the kernel [[1, -2, 1], [-2, 4, -2], [1, -2, 1]], separable
    resp = cv2.sepFilter2D(np.concatenate(bands), cv2.CV_16S, k, k)   # |response| <= 16 * 255
    total = sum(cv2.norm(resp[i * bh + 1:(i + 1) * bh - 1, 1:-1], cv2.NORM_L1) for i in range(len(bands)))
    mean_abs = total / (len(bands) * (bh - 2) * (resp.shape[1] - 2))
    return float(np.sqrt(np.pi / 2) * mean_abs / 6.0)


def adapted_to_noise(config: DetectorConfig, noise: float) -> DetectorConfig:
    """Detection settings for an image with sensor noise ``noise`` [grey levels]: more
    smoothing and a wider inlier gate on noisy (dim) images, the sharpest settings on clean ones."""
    extra = max(0.0, noise - 2.0)
    return replace(config, pre_blur_sigma=min(2.0, config.pre_blur_sigma + 0.25 * extra),
                   hough_blur_sigma=min(2.5, config.hough_blur_sigma + 0.2 * extra),
                   ransac_tol_px=min(1.0, config.ransac_tol_px * (1.0 + 0.35 * extra)),
                   max_rms_px=min(1.0, config.max_rms_px * (1.0 + 0.2 * extra)))


def hough_candidates(image: np.ndarray, config: DetectorConfig = DetectorConfig(),
                     roi: tuple[int, int, int, int] | None = None, scaled: np.ndarray | None = None) -> np.ndarray:
    """Circle candidates (M, 3): centre u, v and radius in full-resolution pixels, by
    ``cv2.HoughCircles`` (HOUGH_GRADIENT) on the image scaled by ``config.hough_scale``,
    smoothed, with the Canny threshold scaled to the image's strongest edges; outlines
    larger than ``config.hough_split_px`` on the image scaled by half as much again
    (half the candidates each). The accumulator threshold is low on purpose: every
    candidate is then checked against its edge by :func:`refine_circles`.
    ``roi`` = (x0, y0, x1, y1) restricts the search; ``scaled``: the whole image already
    scaled by ``config.hough_scale`` (INTER_AREA), cropped instead of scaling the crop
    (the same pixels where x0, y0 are multiples of 1 / hough_scale)."""
    x0, y0 = 0.0, 0.0
    s = config.hough_scale
    if roi is not None:
        if scaled is not None:
            sx0, sy0, sx1, sy1 = (math.floor(roi[0] * s), math.floor(roi[1] * s),
                                  math.ceil(roi[2] * s), math.ceil(roi[3] * s))
            scaled = scaled[sy0:sy1, sx0:sx1]
            x0, y0 = sx0 / s, sy0 / s
        else:
            x0, y0, x1, y1 = roi
            image = image[y0:y1, x0:x1]
    if (scaled if scaled is not None else image).size == 0:
        return np.zeros((0, 3))
    if scaled is not None:
        small = scaled
    else:
        small = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s != 1.0 else image
    split = config.hough_split_px
    if config.r_min_px < split < config.r_max_px and min(small.shape) >= 32:
        # The Hough transform's cost grows with the largest radius (each centre's radius
        # is voted over every edge within it): the large outlines on a coarser image,
        # where they still span >= 4 px and the noise is half as strong (less smoothing)
        n = config.max_candidates // 2
        coarse = cv2.resize(small, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
        c = np.vstack([_hough(small, s, config.r_min_px, split, config.hough_blur_sigma, config, n),
                       _hough(coarse, 0.5 * s, split, config.r_max_px, 0.7 * config.hough_blur_sigma, config,
                              config.max_candidates - n)])
    else:
        c = _hough(small, s, config.r_min_px, config.r_max_px, config.hough_blur_sigma, config, config.max_candidates)
    c[:, 0] += x0
    c[:, 1] += y0
    return c


def tool_regions(scaled: np.ndarray, scale: float, noise: float, reach_px: float, k_noise: float = 4.0,
                 k_texture: float = 8.0) -> list[tuple[int, int, int, int]]:
    """Boxes (x0, y0, x1, y1) [full-resolution px, multiples of the cell, 16 px at the
    default scale 0.5] of the image that may hold the tool, from ``scaled``, the grey image
    (uint8) scaled by ``scale`` (``DetectorConfig.hough_scale``): at half of that
    resolution (the noise averaged down as much) the absolute difference from a local
    background (a box blur as wide as an outline's reach; sign-free: bright discs, dark
    limbs, back light), above ``k_noise`` times the averaged sensor noise ``noise`` [grey
    levels] and ``k_texture`` times the background texture's mean difference (the part
    above the noise's), pooled onto cells of 4 x 4 map pixels, grown by ``reach_px`` [px],
    one box per connected region."""
    hh, hw = scaled.shape
    m = 0.5 * scale                                  # the map's scale against full resolution
    small = cv2.resize(scaled, (hw // 2, hh // 2), interpolation=cv2.INTER_AREA)
    k = 2 * int(np.ceil(reach_px * m)) + 1
    # (the box filter of the uint8 map straight to floats: half the time of blurring floats)
    d = cv2.absdiff(small.astype(np.float32), cv2.boxFilter(small, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REFLECT))
    noise_m = noise * m                              # averaged over (1 / m)^2 pixels
    texture = float(np.sqrt(max(float(d.mean()) ** 2 - (0.8 * noise_m) ** 2, 0.0)))
    mask = (d > max(k_noise * noise_m, k_texture * texture)).astype(np.uint8)
    # pooled: the largest of each 4 x 4 cell (outside the map counts as 0)
    cells = cv2.dilate(mask, np.ones((4, 4), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT,
                       borderValue=0)[::4, ::4]
    cell_px = 4.0 / m
    grow = 2 * int(np.ceil(reach_px / cell_px)) + 1
    cells = cv2.dilate(cells, cv2.getStructuringElement(cv2.MORPH_RECT, (grow, grow)))
    _, _, stats, _ = cv2.connectedComponentsWithStats(cells, connectivity=8)
    w, h = int(round(hw / scale)), int(round(hh / scale))
    return [(int(round(x * cell_px)), int(round(y * cell_px)), min(w, int(round((x + bw) * cell_px))),
             min(h, int(round((y + bh) * cell_px)))) for x, y, bw, bh, _ in stats[1:]]


def _hough(small: np.ndarray, s: float, r_min_px: float, r_max_px: float, blur_sigma: float,
           config: DetectorConfig, n: int) -> np.ndarray:
    """The ``n`` circles (M, 3: u, v, r in full-resolution pixels) of radii r_min_px ..
    r_max_px [full-resolution px] with the most votes in ``small``, the image scaled by ``s``."""
    if blur_sigma > 0:
        small = cv2.GaussianBlur(small, (0, 0), blur_sigma)
    # The Canny threshold follows the strongest edges of this image: a dim image has
    # weaker edges, not fewer spheres. (Sobel magnitude, as Canny inside HoughCircles,
    # at every other pixel.)
    mag = sobel_magnitude_grid(np.ascontiguousarray(small))
    k = int(0.999 * (mag.size - 1))
    strong = float(np.partition(mag, k)[k])          # the 99.9th percentile
    param1 = min(max(0.4 * strong, 10.0), config.hough_param1)      # (plain floats: this runs per region box)
    r_min = max(2, math.floor(r_min_px * s))
    r_max = max(r_min + 1, math.ceil(r_max_px * s))
    found = cv2.HoughCircles(small, cv2.HOUGH_GRADIENT, dp=1.0, minDist=max(3.0, r_min * 1.0),
                             param1=param1, param2=config.hough_param2,
                             minRadius=r_min, maxRadius=r_max)
    if found is None:
        return np.zeros((0, 3))
    c = found.reshape(-1, 3)[:n].astype(np.float64)
    # HoughCircles reports centres in the scaled image's pixel grid; map back to full
    # resolution with OpenCV's pixel-centre convention.
    c[:, :2] = (c[:, :2] + 0.5) / s - 0.5
    c[:, 2] /= s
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
    if len(circles) < 2:
        return list(circles)
    order = np.lexsort(([c.rms_px for c in circles], [c.sigma_px for c in circles]))   # by sigma, then RMS
    uv = np.array([circles[i].uv for i in order])
    r = np.array([circles[i].radius_px for i in order])
    same = (np.hypot(*(uv[:, None, :] - uv[None, :, :]).transpose(2, 0, 1)) <= 1.5) & (np.abs(r[:, None] - r[None, :]) <= 1.5)
    kept = np.zeros(len(order), bool)
    for i in range(len(order)):
        kept[i] = not (same[i] & kept).any()
    return [circles[i] for i in order[kept]]
