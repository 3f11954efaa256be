"""Ray-casting renderer of the synthetic rig: per-pixel rays through the real lens model,
analytic primitives (spheres, finite cylinders, a plane), area anti-aliasing by
supersampling near edges, and the sensor (blur, gain, noise, 8 bits).

Pixel convention: OpenCV's, the centre of the top-left pixel is (0, 0); pixel (u, v)
covers [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]. Rays are directions ``(x, y, 1)`` in the
camera frame, ``(x, y)`` the undistorted normalized coordinates of the (sub)pixel, so a
hit at parameter ``t`` is the point ``t * (x, y, 1)`` and ``t`` is its depth [m].

Images are built in *radiance* units (1.0 = a white Lambertian surface lit head-on by a
unit light, before the sensor gain); :func:`sensor` turns radiance into grey levels.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import cv2
import numpy as np

from ..vision.camera import Camera

#: Subsamples per pixel side for edge pixels (SUPERSAMPLE**2 per pixel).
SUPERSAMPLE = 4

#: A pixel is also supersampled where its radiance differs from a neighbour's by more
#: than this (sharp specular highlights, shading discontinuities).
_VALUE_EDGE = 0.06

# ------------------------------------------------------------------------- ray maps


def camera_key(camera: Camera) -> tuple:
    """Hashable identity of a camera model (intrinsics, distortion, size)."""
    return (np.asarray(camera.K, np.float64).tobytes(), np.asarray(camera.dist, np.float64).tobytes(),
            int(camera.width), int(camera.height))


@lru_cache(maxsize=6)
def _ray_map_cached(key: tuple) -> np.ndarray:
    K = np.frombuffer(key[0]).reshape(3, 3)
    dist = np.frombuffer(key[1])
    width, height = key[2], key[3]
    camera = Camera(K, dist, width, height)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    xy = camera.normalized(np.column_stack([u.ravel(), v.ravel()]))
    xy = xy.reshape(height, width, 2)
    xy.setflags(write=False)
    return xy


def ray_map(camera: Camera) -> np.ndarray:
    """(H, W, 2) undistorted normalized coordinates (x/z, y/z) of every pixel centre,
    computed once per camera model with ``Camera.normalized`` (cached, read-only)."""
    return _ray_map_cached(camera_key(camera))


def interpolate_rays(xy_map: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Normalized coordinates (N, 2) at sub-pixel positions uv (N, 2) [px] by bilinear
    interpolation of ``xy_map`` (linear extrapolation beyond the image border)."""
    h, w = xy_map.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    i0 = np.clip(np.floor(u).astype(np.int64), 0, w - 2)
    j0 = np.clip(np.floor(v).astype(np.int64), 0, h - 2)
    fu = (u - i0)[:, None]
    fv = (v - j0)[:, None]
    flat = xy_map.reshape(-1, 2)
    idx = j0 * w + i0
    a, b = flat.take(idx, axis=0), flat.take(idx + 1, axis=0)
    c, d = flat.take(idx + w, axis=0), flat.take(idx + w + 1, axis=0)
    top = a + (b - a) * fu
    return top + ((c + (d - c) * fu) - top) * fv


def subsample_offsets(n: int = SUPERSAMPLE) -> np.ndarray:
    """(n*n, 2) offsets [px] of an n x n grid of subsamples, symmetric about the pixel centre."""
    o = (np.arange(n) + 0.5) / n - 0.5
    du, dv = np.meshgrid(o, o)
    return np.column_stack([du.ravel(), dv.ravel()])


# ------------------------------------------------------------------------- primitives
#
# Each intersector takes ray directions D (N, 3) from the camera centre and returns the
# depth t (N,) of the nearest hit (inf where the ray misses) and a function giving the
# unit outward normals (M, 3) at hit points P (M, 3) of selected rays.


@dataclass(frozen=True)
class Sphere:
    center: np.ndarray   # (3,) in the camera frame [m]
    radius: float        # [m]
    label: int
    albedo: float
    shiny: float = 1.0   # multiplies the light's specular strength

    def intersect(self, D: np.ndarray) -> np.ndarray:
        c = self.center
        a = np.einsum("ij,ij->i", D, D)
        b = D @ c
        disc = b * b - a * (c @ c - self.radius ** 2)
        with np.errstate(invalid="ignore"):
            t = (b - np.sqrt(disc)) / a
        t[~(disc >= 0) | (t <= 0)] = np.inf
        return t

    def normals(self, P: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        return (P - self.center) / self.radius


@dataclass(frozen=True)
class Cylinder:
    """Finite open cylinder from ``start`` along unit ``axis`` for ``length`` [m] (its ends
    are meant to be closed by spheres or buried in them)."""

    start: np.ndarray    # (3,) [m]
    axis: np.ndarray     # (3,) unit
    length: float        # [m]
    radius: float        # [m]
    label: int
    albedo: float
    shiny: float = 0.2

    def intersect(self, D: np.ndarray) -> np.ndarray:
        w, p0 = self.axis, self.start
        dw = D @ w
        Dp = D - dw[:, None] * w
        p0w = p0 @ w
        pp = p0 - p0w * w
        A = np.einsum("ij,ij->i", Dp, Dp)
        B = Dp @ pp
        C = pp @ pp - self.radius ** 2
        disc = B * B - A * C
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (B - np.sqrt(disc)) / A
        s = t * dw - p0w
        t[~(disc >= 0) | ~(A > 0) | (t <= 0) | ~(s >= 0) | ~(s <= self.length)] = np.inf
        return t

    def normals(self, P: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
        r = P - self.start
        r = r - (r @ self.axis)[:, None] * self.axis
        return r / np.linalg.norm(r, axis=1, keepdims=True)


@dataclass(frozen=True)
class Shading:
    """Light and ambient, in the frame of the camera being rendered.

    light : (3,) unit vector towards the light
    """

    light: np.ndarray
    intensity: float
    ambient: float
    specular: float
    shininess: float


def shade(normals: np.ndarray, D: np.ndarray, albedo: np.ndarray, shiny: np.ndarray, s: Shading) -> np.ndarray:
    """Radiance (N,) of surface points: Lambert + Blinn-Phong specular + ambient.

    normals : (N, 3) unit outward normals; D : (N, 3) ray directions (camera -> point);
    albedo, shiny : (N,) per point.
    """
    view = -D / np.linalg.norm(D, axis=1, keepdims=True)
    ndotl = normals @ s.light
    diffuse = np.maximum(ndotl, 0.0)
    half = view + s.light
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    ndoth = np.maximum(np.einsum("ij,ij->i", normals, half), 0.0)
    spec = np.where(ndotl > 0, ndoth ** s.shininess, 0.0)
    return albedo * (s.ambient + s.intensity * diffuse) + shiny * s.specular * s.intensity * spec


def cast(primitives: list, D: np.ndarray, s: Shading, uv: np.ndarray | None = None,
         boxes: list | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays D (N, 3) among ``primitives``.

    uv, boxes : optional (N, 2) pixel positions of the rays and, per primitive, a float
        pixel box (umin, vmin, umax, vmax) outside which it cannot be hit (None = test all).
    Returns (label (N,) int32, 0 = no hit; radiance (N,); depth t (N,) [m], inf = no hit).
    """
    n = len(D)
    label = np.zeros(n, np.int32)
    value = np.zeros(n)
    t = np.full(n, np.inf)
    which = np.full(n, -1)
    for k, prim in enumerate(primitives):
        box = boxes[k] if boxes is not None else None
        if box is None and boxes is not None:
            continue                       # not in this image
        if box is None or uv is None:
            sel = None
            tk = prim.intersect(D)
        else:
            sel = np.nonzero((uv[:, 0] >= box[0]) & (uv[:, 0] <= box[2]) & (uv[:, 1] >= box[1]) & (uv[:, 1] <= box[3]))[0]
            if len(sel) == 0:
                continue
            tk = prim.intersect(D[sel])
        if sel is None:
            closer = tk < t
            t[closer] = tk[closer]
            which[closer] = k
        else:
            closer = tk < t[sel]
            idx = sel[closer]
            t[idx] = tk[closer]
            which[idx] = k
    for k, prim in enumerate(primitives):
        sel = np.nonzero(which == k)[0]
        if len(sel) == 0:
            continue
        Dk = D[sel]
        P = t[sel, None] * Dk
        label[sel] = prim.label
        value[sel] = shade(prim.normals(P), Dk, np.full(len(sel), prim.albedo), np.full(len(sel), prim.shiny), s)
    return label, value, t


# ------------------------------------------------------------------- region renderer

#: evaluate(uv (N, 2) [px], D (N, 3) ray directions) -> (label (N,) int, radiance (N,))
Evaluate = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def clip_box(box: tuple[float, float, float, float], width: int, height: int, margin: float = 3.0):
    """Integer pixel box (u0, v0, u1, v1), end-exclusive, covering the float box
    (umin, vmin, umax, vmax) [px] plus ``margin``, clipped to the image; None if empty."""
    u0 = max(int(np.floor(box[0] - margin)), 0)
    v0 = max(int(np.floor(box[1] - margin)), 0)
    u1 = min(int(np.ceil(box[2] + margin)) + 1, width)
    v1 = min(int(np.ceil(box[3] + margin)) + 1, height)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


def _edges(label: np.ndarray, value: np.ndarray) -> np.ndarray:
    """(h, w) bool: pixels whose 3x3 neighbourhood holds another label (or a radiance
    jump larger than _VALUE_EDGE)."""
    L = np.pad(label, 1, mode="edge")
    V = np.pad(value, 1, mode="edge")
    h, w = label.shape
    edge = np.zeros((h, w), bool)
    for dv in (0, 1, 2):
        for du in (0, 1, 2):
            if du == 1 and dv == 1:
                continue
            edge |= L[dv:dv + h, du:du + w] != label
            edge |= np.abs(V[dv:dv + h, du:du + w] - value) > _VALUE_EDGE
    return edge


def render_region(image: np.ndarray, xy_map: np.ndarray, box: tuple[int, int, int, int],
                  evaluate: Evaluate, supersample: int = SUPERSAMPLE) -> np.ndarray:
    """Composite what ``evaluate`` sees over ``image`` (H, W) float radiance, in place,
    inside the integer pixel box (u0, v0, u1, v1); returns the (h, w) coverage [0..1].

    Every pixel is evaluated at its centre; pixels next to a label change (silhouettes,
    squares, occluder edges) are supersampled on a symmetric grid and given their area
    coverage, so an edge pixel = mean over subsamples of (surface radiance or background).
    """
    u0, v0, u1, v1 = box
    h, w = v1 - v0, u1 - u0
    uu, vv = np.meshgrid(np.arange(u0, u1, dtype=np.float64), np.arange(v0, v1, dtype=np.float64))
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    xy = xy_map[v0:v1, u0:u1].reshape(-1, 2)
    D = np.column_stack([xy, np.ones(len(xy))])
    label, value = evaluate(uv, D)
    label = label.reshape(h, w)
    value = value.reshape(h, w)
    bg = image[v0:v1, u0:u1]
    out = np.where(label > 0, value, bg)
    coverage = (label > 0).astype(np.float64)
    edge = _edges(label, value)
    jj, ii = np.nonzero(edge)
    if len(jj):
        offsets = subsample_offsets(supersample)
        m = len(offsets)
        centres = np.column_stack([ii + u0, jj + v0]).astype(np.float64)
        uv_s = (centres[:, None, :] + offsets[None, :, :]).reshape(-1, 2)
        xy_s = interpolate_rays(xy_map, uv_s)
        D_s = np.column_stack([xy_s, np.ones(len(xy_s))])
        lab_s, val_s = evaluate(uv_s, D_s)
        hit = (lab_s > 0).reshape(-1, m)
        val_s = np.where(hit, val_s.reshape(-1, m), 0.0)
        cov = hit.mean(axis=1)
        out[jj, ii] = val_s.mean(axis=1) + (1.0 - cov) * bg[jj, ii]
        coverage[jj, ii] = cov
    image[v0:v1, u0:u1] = out
    return coverage


# ---------------------------------------------------------------------- background


@lru_cache(maxsize=8)
def _texture_cached(seed: int, index: int, width: int, height: int) -> np.ndarray:
    rng = np.random.default_rng([seed, index])
    tex = np.full((height, width), 0.5, np.float32)
    # smooth blotches on two scales
    for cells, amp in ((240, 0.14), (60, 0.07), (8, 0.015)):   # cell size [px], amplitude
        gw, gh = max(width // cells, 2), max(height // cells, 2)
        low = rng.normal(0.0, amp, size=(gh, gw)).astype(np.float32)
        tex += cv2.resize(low, (width, height), interpolation=cv2.INTER_CUBIC)
    # clutter with edges: boxes, slanted polygons and lines of various greys
    scale = max(width, height)
    for _ in range(18):
        kind = rng.integers(3)
        grey = float(rng.uniform(0.15, 0.85))
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        if kind == 0:
            sx, sy = rng.uniform(0.03, 0.2, size=2) * scale
            ang = rng.uniform(0, np.pi)
            c, s = np.cos(ang), np.sin(ang)
            pts = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2 @ np.array([[c, s], [-s, c]])
        elif kind == 1:
            k = int(rng.integers(3, 6))
            ang = np.sort(rng.uniform(0, 2 * np.pi, size=k))
            rad = rng.uniform(0.02, 0.12, size=k) * scale
            pts = np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
        else:
            ang = rng.uniform(0, np.pi)
            length = rng.uniform(0.1, 0.5) * scale
            p = np.array([np.cos(ang), np.sin(ang)]) * length / 2
            thick = int(rng.integers(2, 9))
            a = (np.array([cx, cy]) - p) * 16
            b = (np.array([cx, cy]) + p) * 16
            cv2.line(tex, tuple(int(x) for x in a), tuple(int(x) for x in b), grey, thick, cv2.LINE_AA, 4)
            continue
        poly = ((pts + [cx, cy]) * 16).astype(np.int32)
        alpha = float(rng.uniform(0.5, 1.0))
        layer = tex.copy()
        cv2.fillPoly(layer, [poly], grey, cv2.LINE_AA, 4)
        tex = cv2.addWeighted(layer, alpha, tex, 1 - alpha, 0)
    tex = cv2.GaussianBlur(tex, (0, 0), 0.8)
    np.clip(tex, 0.03, 0.97, out=tex)
    tex.setflags(write=False)
    return tex


def background(seed: int | None, index: int, width: int, height: int) -> np.ndarray:
    """(H, W) float32 background texture in [0, 1] (read-only, cached): smooth random
    blotches plus straight-edged clutter, deterministic from (seed, camera index);
    ``seed=None`` gives a plain 0.5 background."""
    if seed is None:
        return np.full((height, width), 0.5, np.float32)
    return _texture_cached(int(seed), int(index), int(width), int(height))


def draw_soft_disc(image: np.ndarray, center_px: np.ndarray, radius_px: float, radiance: float,
                   softness_px: float = 1.0) -> None:
    """Blend a bright disc with a soft (erfc) edge of width ``softness_px`` into ``image``
    (H, W) radiance, in place (a stray reflection)."""
    from scipy.special import erfc
    h, w = image.shape
    reach = radius_px + 4.0 * softness_px + 1.0
    box = clip_box((center_px[0] - reach, center_px[1] - reach, center_px[0] + reach, center_px[1] + reach), w, h, 0)
    if box is None:
        return
    u0, v0, u1, v1 = box
    uu, vv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
    r = np.hypot(uu - center_px[0], vv - center_px[1])
    alpha = 0.5 * erfc((r - radius_px) / (np.sqrt(2.0) * softness_px))
    # a hot core a little brighter than the rim, as on a real specular reflection
    core = 1.0 + 0.25 * np.exp(-0.5 * (r / max(radius_px * 0.5, 0.5)) ** 2)
    patch = image[v0:v1, u0:u1]
    image[v0:v1, u0:u1] = patch * (1 - alpha) + radiance * core * alpha


# -------------------------------------------------------------------------- sensor


class OpenCVNormal:
    """Standard normal draws for :func:`sensor` where frames must come fast (the station's
    live view of the synthetic rig); the default everywhere else is ``rng`` itself.

    Each draw is a window, at an offset and upright or flipped as drawn from ``rng``, of
    a field of standard normals made once per process and shape (``cv2.randn``,
    ``FIELD_MARGIN`` px larger than the shape each way): the same distribution as
    ``rng``'s, independent between the pixels of a frame, and reproducible from the seed;
    only the noise of two frames is the same field shifted (one of 2 * 64**2 windows). A 1920x1080 draw costs a
    fraction of a millisecond instead of ~21 ms (numpy) or ~5 ms (``cv2.randn`` per
    frame). The arrays returned are read-only views of the field."""

    FIELD_MARGIN = 64

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def standard_normal(self, shape, dtype=np.float32) -> np.ndarray:
        if np.dtype(dtype) != np.float32:
            raise TypeError("OpenCVNormal draws float32 only")
        h, w = shape
        m = self.FIELD_MARGIN
        dv, du, flip = (int(x) for x in self.rng.integers(0, (m, m, 2)))
        out = _normal_field(h + m, w + m)[dv:dv + h, du:du + w]
        return out[::-1] if flip else out          # rows flipped: still contiguous along them


@lru_cache(maxsize=4)
def _normal_field(height: int, width: int) -> np.ndarray:
    """(height, width) float32 standard normals from OpenCV's generator, read-only."""
    out = np.empty((height, width), np.float32)
    cv2.setRNGSeed(0x5EED)
    cv2.randn(out, 0.0, 1.0)
    out.setflags(write=False)
    return out


def sensor(radiance: np.ndarray, rng: np.random.Generator | OpenCVNormal, gain: float, noise_sigma: float,
           blur_sigma: float, shot_noise: float = 0.0) -> np.ndarray:
    """8-bit image (H, W) uint8 from scene radiance (H, W): optical blur (Gaussian,
    ``blur_sigma`` [px], 0 = none), grey = 255 * gain * radiance, shot noise (variance
    ``shot_noise * grey``), read noise (``noise_sigma`` grey levels), rounding, clipping."""
    img = np.asarray(radiance, np.float32)
    if blur_sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma, borderType=cv2.BORDER_REFLECT)
    scale = 255.0 * gain
    if noise_sigma > 0:
        grey = rng.standard_normal(img.shape, dtype=np.float32)
        if grey.flags.writeable:
            grey *= np.float32(noise_sigma)
        else:                                           # a view of OpenCVNormal's field
            grey = grey * np.float32(noise_sigma)
        grey = cv2.scaleAdd(img, scale, grey)          # 255 * gain * radiance + read noise
    else:
        grey = img * np.float32(scale)
    if shot_noise > 0:
        signal = np.maximum(img * np.float32(scale * shot_noise), 0)
        grey += np.sqrt(signal) * rng.standard_normal(img.shape, dtype=np.float32)
    np.maximum(grey, 0, out=grey)
    return cv2.convertScaleAbs(grey)                   # round to nearest, saturate at 255
