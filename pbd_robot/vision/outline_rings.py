"""The pixels the outline fit reads (:class:`Crops`): for each expected outline of one or
more images, a ring of pixels around it, gathered once into flat arrays (grey
levels, their viewing rays, weights), so that
:mod:`pbd_robot.vision.outline_fit` works on whole arrays and never on the full image."""

from __future__ import annotations

import math

import cv2
import numpy as np

from .compiled import jit


class Crops:
    """The pixels around each expected outline of one or more images: a ring from ``inner``
    to ``reach`` [px] around the expected centre, clipped to the image, one pixel in
    ``every`` (1: all; 2: a checkerboard; 4: every other row and column); a strip along
    the rod that carries the sphere left out (weight 0). Flat arrays, the rings one after the other: ring k is
    ``start[k] : start[k] + count[k]`` of ``U`` (n, 3) the pixels' unit rays (camera
    frame), ``d`` their grey levels (``d_blurred``: blurred by ``extra_blur`` [px]),
    ``x``, ``y`` their pixel coordinates, ``valid`` 1 where read (0: saturated, black,
    on the rod), ``saturated`` 1 at 255."""

    def __init__(self, jobs: list, extra_blur: float):
        parts, rings = [], []
        for image, grid, uv, reach, inner, every, strip in jobs:
            uv = np.asarray(uv, np.float64).reshape(-1, 2)
            ring = (np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]),
                    np.asarray(reach, np.float64).reshape(-1), np.asarray(inner, np.float64).reshape(-1))
            parts.append(gather_rings(np.ascontiguousarray(image), grid, *ring,
                                      np.asarray(every, np.int64).reshape(-1),
                                      np.ascontiguousarray(np.asarray(strip, np.float64).reshape(-1, 3))))
            rings.append(ring)
        count, U, d, x, y, valid = (np.concatenate([p[i] for p in parts]) for i in range(6))
        self.count = count
        self.start = (np.cumsum(count) - count).astype(np.int64)
        self.U, self.d, self.x, self.y, self.valid = U, d, x, y, valid
        self.saturated = (d >= 254.5).astype(np.float64)
        self.d_blurred = d
        if extra_blur > 0:
            # the first pass of a coarse fit reads the image blurred: each ring's square of it
            self.d_blurred = d.copy()
            k = 0
            for (image, *_), (u, v, reach, _inner) in zip(jobs, rings):
                H, W = image.shape
                for i in range(len(u)):
                    lo, n = self.start[k], self.count[k]
                    k += 1
                    if n == 0:
                        continue
                    x0, y0 = max(int(np.floor(u[i] - reach[i])), 0), max(int(np.floor(v[i] - reach[i])), 0)
                    x1, y1 = min(int(np.ceil(u[i] + reach[i])) + 1, W), min(int(np.ceil(v[i] + reach[i])) + 1, H)
                    crop = cv2.GaussianBlur(image[y0:y1, x0:x1].astype(np.float32), (0, 0), extra_blur,
                                            borderType=cv2.BORDER_REPLICATE)
                    xi, yi = x[lo:lo + n].astype(np.intp), y[lo:lo + n].astype(np.intp)
                    self.d_blurred[lo:lo + n] = crop[yi - y0, xi - x0]


@jit
def gather_rings(image, grid, u, v, reach, inner, every, strip):
    """The rings of one image (see :class:`Crops`): per ring k the pixels whose centre is
    within reach[k] and at least inner[k] from (u[k], v[k]) [px], one in every[k] (1, 2:
    those with x + y even, 4: those with x and y even), row by row. Returns (count (K,),
    U (n, 3), d, x, y, valid (n,))."""
    H, W = image.shape
    K = len(u)
    cap = 0
    for k in range(K):
        cap += (2 * int(math.ceil(reach[k])) + 3) ** 2
    U = np.empty((cap, 3))
    d, x, y, valid = np.empty(cap), np.empty(cap), np.empty(cap), np.empty(cap)
    count = np.zeros(K, np.int64)
    n = 0
    for k in range(K):
        m, m0 = reach[k], inner[k]
        bx0, by0 = int(math.floor(u[k] - m)), int(math.floor(v[k] - m))
        bx1, by1 = int(math.ceil(u[k] + m)) + 1, int(math.ceil(v[k] + m)) + 1
        x0, x1, y0, y1 = max(bx0, 0), min(bx1, W), max(by0, 0), min(by1, H)
        if x1 - x0 < 3 or y1 - y0 < 3:
            continue
        sx, sy, half = strip[k, 0], strip[k, 1], strip[k, 2]
        start = n
        e = every[k]
        for yy in range(y0, y1):
            if e == 4 and yy % 2 != 0:
                continue
            oy = yy - v[k]
            for xx in range(x0, x1):
                if (e == 2 and (xx + yy) % 2 != 0) or (e == 4 and xx % 2 != 0):
                    continue
                ox = xx - u[k]
                r2 = ox * ox + oy * oy
                if r2 > m * m or r2 < m0 * m0:
                    continue
                g = image[yy, xx]
                gx, gy = grid[yy, xx, 0], grid[yy, xx, 1]
                norm = math.sqrt(gx * gx + gy * gy + 1.0)
                U[n, 0], U[n, 1], U[n, 2] = gx / norm, gy / norm, 1.0 / norm
                d[n], x[n], y[n] = g, xx, yy
                # the strip to leave out: the rod that carries the sphere
                on_rod = half > 0 and ox * sx + oy * sy > 0 and abs(ox * sy - oy * sx) < half
                valid[n] = 0.0 if on_rod or g >= 255 or g < 1 else 1.0
                n += 1
        count[k] = n - start
    return count, U[:n].copy(), d[:n].copy(), x[:n].copy(), y[:n].copy(), valid[:n].copy()
