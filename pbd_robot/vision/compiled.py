"""Small numerical kernels compiled with numba, for the outline fit
(:mod:`pbd_robot.vision.outline_kernel`) and the full search's polar check
(:mod:`pbd_robot.vision.polar_kernel`): the decorator that compiles and caches them,
plain-loop linear algebra for the fits' small systems (at most 13 x 13), which compiles
far quicker than numba's LAPACK wrappers and needs no BLAS, and the Hough stage's gradient
magnitude at every other pixel."""

from __future__ import annotations

import math

import numba
import numpy as np

#: reassociation and fused multiply-adds (sums in any order), no assumptions about NaN or inf
_FAST = {"reassoc", "contract"}


def jit(fn):
    """numba.njit, cached on disk where a cache folder is writable (else compiled per process)."""
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FAST)(fn)
    except RuntimeError:            # numba: "cannot cache function ...: no locator available"
        return numba.njit(cache=False, nogil=True, error_model="numpy", fastmath=_FAST)(fn)


@jit
def tangent_basis(a):
    """Two unit vectors orthogonal to the unit vector a (3,) and to each other."""
    x, y, z = a[0], a[1], a[2]
    e1 = np.empty(3)
    if abs(x) < 0.9:
        e1[0], e1[1], e1[2] = 0.0, z, -y
    else:
        e1[0], e1[1], e1[2] = -z, 0.0, x
    e1 /= math.sqrt(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)
    e2 = np.empty(3)
    e2[0] = y * e1[2] - z * e1[1]
    e2[1] = z * e1[0] - x * e1[2]
    e2[2] = x * e1[1] - y * e1[0]
    return e1, e2


@jit
def unit3(v):
    """v (3,) over its length."""
    return v / math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)


@jit
def regularised(N):
    """N + (1e-6 trace / size + 1e-9) I (a copy)."""
    out = N.copy()
    k = N.shape[0]
    eps = 1e-6 * np.trace(N) / k + 1e-9
    for a in range(k):
        out[a, a] += eps
    return out


@jit
def solve(A, B):
    """X with A X = B: A (m, m), B (m, k); Gaussian elimination with partial pivoting."""
    m, k = B.shape
    M = A.copy()
    X = B.copy()
    for col in range(m):
        piv = col
        for row in range(col + 1, m):
            if abs(M[row, col]) > abs(M[piv, col]):
                piv = row
        if piv != col:
            for j in range(m):
                M[col, j], M[piv, j] = M[piv, j], M[col, j]
            for j in range(k):
                X[col, j], X[piv, j] = X[piv, j], X[col, j]
        inv = 1.0 / M[col, col]
        for row in range(col + 1, m):
            fac = M[row, col] * inv
            if fac != 0.0:
                for j in range(col, m):
                    M[row, j] -= fac * M[col, j]
                for j in range(k):
                    X[row, j] -= fac * X[col, j]
    for col in range(m - 1, -1, -1):
        for j in range(k):
            acc = X[col, j]
            for i in range(col + 1, m):
                acc -= M[col, i] * X[i, j]
            X[col, j] = acc / M[col, col]
    return X


@jit
def solve_vec(A, b):
    """x with A x = b (see :func:`solve`)."""
    return solve(A, b.reshape(-1, 1))[:, 0]


@jit
def mat_mat(A, B):
    """A @ B for small 2-D arrays (plain loops: no BLAS to compile)."""
    m, k = A.shape
    n = B.shape[1]
    out = np.zeros((m, n))
    for i in range(m):
        for j in range(n):
            acc = 0.0
            for l in range(k):
                acc += A[i, l] * B[l, j]
            out[i, j] = acc
    return out


@jit
def mat_vec(A, x):
    """A @ x for a small 2-D A and 1-D x."""
    m, k = A.shape
    out = np.zeros(m)
    for i in range(m):
        acc = 0.0
        for l in range(k):
            acc += A[i, l] * x[l]
        out[i] = acc
    return out


@jit
def dot(x, y):
    """x . y of two 1-D arrays."""
    acc = 0.0
    for i in range(len(x)):
        acc += x[i] * y[i]
    return acc


@jit
def gram(A, w, rows, d, N, b):
    """The weighted normal equations of the rows of A (k, n) for a, c < rows: N[a, c] =
    sum_i w_i A[a, i] A[c, i] (symmetric) and b[a] = sum_i w_i A[a, i] d_i (the pixels' sums
    as dot products, each row weighted once)."""
    weighted = np.empty(A.shape[1])
    for a in range(rows):
        for i in range(A.shape[1]):
            weighted[i] = A[a, i] * w[i]
        b[a] = dot(weighted, d)
        for c in range(a, rows):
            N[a, c] = dot(weighted, A[c])
            N[c, a] = N[a, c]


@jit
def sobel_magnitude_grid(image):
    """The Sobel gradient's magnitude (3 x 3, as cv2.Sobel with BORDER_REFLECT_101 and
    cv2.magnitude, float32) of a uint8 image (H, W) at every other row and column (from
    0): ((H + 1) // 2, (W + 1) // 2), flattened; a quarter of the work of the whole."""
    H, W = image.shape
    out = np.empty(((H + 1) // 2) * ((W + 1) // 2), np.float32)
    i = 0
    for y in range(0, H, 2):
        ya = y - 1 if y > 0 else min(1, H - 1)
        yb = y + 1 if y < H - 1 else max(H - 2, 0)
        for x in range(0, W, 2):
            xa = x - 1 if x > 0 else min(1, W - 1)
            xb = x + 1 if x < W - 1 else max(W - 2, 0)
            gx = (np.int32(image[ya, xb]) - np.int32(image[ya, xa]) + 2 * (np.int32(image[y, xb]) - np.int32(image[y, xa]))
                  + np.int32(image[yb, xb]) - np.int32(image[yb, xa]))
            gy = (np.int32(image[yb, xa]) - np.int32(image[ya, xa]) + 2 * (np.int32(image[yb, x]) - np.int32(image[ya, x]))
                  + np.int32(image[yb, xb]) - np.int32(image[ya, xb]))
            out[i] = np.sqrt(np.float32(gx * gx + gy * gy))
            i += 1
    return out
