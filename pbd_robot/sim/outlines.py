"""Exact outlines in a synthetic image: a sphere's outline through the lens model, polygon
area and centroid, half-plane clipping, and pixel boxes around ray-cast primitives."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..vision.camera import Camera
from . import render as _r


def _circle_points(center: np.ndarray, normal: np.ndarray, radius: float, n: int) -> np.ndarray:
    """(n, 3) points on a circle in 3-D."""
    a = np.cross(normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return center + radius * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)


def sphere_outline(camera: Camera, center_c: np.ndarray, radius: float, n: int = 256) -> np.ndarray:
    """(n, 2) exact outline [px] of a sphere (centre (3,) in the camera frame [m]) in the
    image: the forward projection (distortion applied) of the circle where the cone of
    rays from the camera centre touches the sphere. Counter-clockwise in the image
    (u right, v down) is not guaranteed; use the absolute area."""
    L2 = float(center_c @ center_c)
    if L2 <= radius ** 2 or center_c[2] <= 0:
        raise InputError("sphere_outline: the sphere contains or is behind the camera centre")
    c_touch = center_c * (1.0 - radius ** 2 / L2)
    rho = radius * np.sqrt(L2 - radius ** 2) / np.sqrt(L2)
    return camera.project(_circle_points(c_touch, center_c / np.sqrt(L2), rho, n))


def polygon_area_centroid(poly: np.ndarray) -> tuple[float, np.ndarray]:
    """(|area|, centroid (2,)) of a simple polygon (n, 2) (shoelace formula)."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2.0
    cx = ((x + xn) * cross).sum() / (6.0 * a)
    cy = ((y + yn) * cross).sum() / (6.0 * a)
    return abs(a), np.array([cx, cy])


def _clip_halfplane(poly: np.ndarray, n: np.ndarray, s: float) -> np.ndarray:
    """Part of polygon (k, 2) with (p . n) >= s (Sutherland-Hodgman, one edge)."""
    d = poly @ n - s
    out = []
    k = len(poly)
    for i in range(k):
        j = (i + 1) % k
        if d[i] >= 0:
            out.append(poly[i])
        if (d[i] >= 0) != (d[j] >= 0):
            t = d[i] / (d[i] - d[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.array(out) if out else np.zeros((0, 2))


def _outline_bbox(points: np.ndarray) -> tuple[float, float, float, float]:
    return float(points[:, 0].min()), float(points[:, 1].min()), float(points[:, 0].max()), float(points[:, 1].max())


def _primitive_bbox(camera: Camera, prim) -> tuple[float, float, float, float] | None:
    """Float pixel box around a primitive's image (generous: polygons are inscribed)."""
    if isinstance(prim, _r.Sphere):
        if prim.center[2] <= prim.radius:
            return None
        pts = sphere_outline(camera, prim.center, prim.radius * 1.03, 32)
    else:
        ends = [prim.start, prim.start + prim.length * prim.axis]
        if min(e[2] for e in ends) <= prim.radius:
            return None
        pts = camera.project(np.vstack([_circle_points(e, prim.axis, prim.radius * 1.1, 16) for e in ends]))
    return _outline_bbox(pts)


def _union(boxes):
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    b = np.array(boxes)
    return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()), float(b[:, 3].max())
