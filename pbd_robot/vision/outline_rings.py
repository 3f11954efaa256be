"""The pixels the outline fit reads (:class:`Crops`): for each expected outline of one or
more images, a ring of pixels around it, gathered once into padded per-outline rows
(grey levels, their viewing rays, weights), so that
:mod:`pbd_robot.vision.outline_fit` works on whole arrays and never on the full image."""

from __future__ import annotations

import cv2
import numpy as np


def _unit_rows(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


class Crops:
    """The pixels around each expected outline of one or more images, one row per outline
    (padded with zero weight): a ring from ``inner`` to ``reach`` [px] around the expected
    centre, clipped to the image, every other pixel (a checkerboard) where ``sparse``; a
    strip along the rod that carries the sphere left out."""

    def __init__(self, jobs: list, extra_blur: float):
        # every outline's square around it at once (padded to the largest), masked to its ring
        J = len(jobs)
        sizes = [len(job[2]) for job in jobs]
        K = sum(sizes)
        job_of = np.repeat(np.arange(J), sizes)
        u, v = (np.concatenate([np.asarray(job[2], float).reshape(-1, 2)[:, i] for job in jobs]) for i in (0, 1))
        m = np.concatenate([np.asarray(job[3], float).reshape(-1) for job in jobs])
        m0 = np.concatenate([np.asarray(job[4], float).reshape(-1) for job in jobs])
        sparse = np.concatenate([np.asarray(job[5], bool).reshape(-1) for job in jobs])
        strip = np.concatenate([np.asarray(job[6], float).reshape(-1, 3) for job in jobs])
        HW = np.array([job[0].shape for job in jobs], int).reshape(-1, 2)[job_of]
        bx0, by0 = np.floor(u - m).astype(int), np.floor(v - m).astype(int)
        bx1, by1 = np.ceil(u + m).astype(int) + 1, np.ceil(v + m).astype(int) + 1
        x0, x1 = np.maximum(bx0, 0), np.minimum(bx1, HW[:, 1])
        y0, y1 = np.maximum(by0, 0), np.minimum(by1, HW[:, 0])
        usable = (x1 - x0 >= 3) & (y1 - y0 >= 3)
        S = int(max((bx1 - bx0).max(), (by1 - by0).max())) if K else 1
        xs = bx0[:, None] + np.arange(S)[None, :]                              # (K, S)
        ys = by0[:, None] + np.arange(S)[None, :]
        d2 = (xs[:, None, :] - u[:, None, None]) ** 2 + (ys[:, :, None] - v[:, None, None]) ** 2   # (K, S, S)
        sel = (d2 <= (m * m)[:, None, None]) & (d2 >= (m0 * m0)[:, None, None])
        sel &= ((xs >= x0[:, None]) & (xs < x1[:, None]))[:, None, :] & ((ys >= y0[:, None]) & (ys < y1[:, None]))[:, :, None]
        sel &= usable[:, None, None]
        sel &= ~sparse[:, None, None] | ((xs[:, None, :] + ys[:, :, None]) % 2 == 0)
        kk, iy, ix = np.nonzero(sel)
        xx, yy = xs[kk, ix], ys[kk, iy]
        self.count = np.bincount(kk, minlength=K).astype(int)
        n = max(int(self.count.max()) if K else 0, 1)
        col = np.arange(len(kk)) - np.repeat(np.cumsum(self.count) - self.count, self.count)
        jk = job_of[kk]
        vals = np.zeros(len(kk), np.float32)
        xy = np.zeros((len(kk), 2))
        for j, job in enumerate(jobs):
            at = jk == j
            flat = yy[at] * job[0].shape[1] + xx[at]
            vals[at] = job[0].reshape(-1)[flat]
            xy[at] = job[1].reshape(-1, 2)[flat]
        blurred = None
        if extra_blur > 0:
            blurred = np.zeros(len(kk), np.float32)
            ends = np.cumsum(self.count)
            for k in np.nonzero(self.count)[0]:
                at = slice(int(ends[k] - self.count[k]), int(ends[k]))
                crop = jobs[job_of[k]][0][y0[k]:y1[k], x0[k]:x1[k]].astype(np.float32)
                crop = cv2.GaussianBlur(crop, (0, 0), extra_blur, borderType=cv2.BORDER_REPLICATE)
                blurred[at] = crop[yy[at] - y0[k], xx[at] - x0[k]]
        # a strip to leave out: the rod that carries the sphere
        ox, oy = xx - u[kk], yy - v[kk]
        sk = strip[kk]
        keep = ~((sk[:, 2] > 0) & (ox * sk[:, 0] + oy * sk[:, 1] > 0) & (np.abs(ox * sk[:, 1] - oy * sk[:, 0]) < sk[:, 2]))

        def padded(values, dtype):
            out = np.zeros((K, n) + values.shape[1:], dtype)
            out[kk, col] = values
            return out
        self.present = np.zeros((K, n), bool)
        self.present[kk, col] = True
        self.d = padded(vals, np.float32)
        self.d_blurred = padded(blurred, np.float32) if extra_blur > 0 else self.d
        self.x, self.y = padded(xx, np.float32), padded(yy, np.float32)
        self.U = np.zeros((K, 3, n), np.float32)                              # the unit rays, (x, y, z) rows
        self.U[:, 2] = 1.0                                                     # (0, 0, 1) where padded
        self.U[kk, :, col] = _unit_rows(np.column_stack([xy, np.ones(len(kk))]))
        self.saturated = self.present & (self.d >= 254.5)
        kept = padded(keep, bool)
        self.valid = (kept & (self.d < 254.5) & (self.d > 0.5)).astype(np.float32)

    def take(self, rows: np.ndarray) -> "Crops":
        """These crops' rows ``rows`` only (their columns trimmed to the longest)."""
        out = object.__new__(Crops)
        out.count = self.count[rows]
        n = max(int(out.count.max()) if len(rows) else 0, 1)
        for name in ("present", "d", "d_blurred", "x", "y", "saturated", "valid"):
            setattr(out, name, getattr(self, name)[rows, :n])
        out.U = self.U[rows, :, :n]
        return out
