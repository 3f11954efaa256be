"""The polar check of circle candidates (:func:`pbd_robot.vision.polar.polar_circles`),
compiled: one candidate after the other in plain loops (numba, ``nogil``, so the two
images of a pair are checked at the same time in two threads), the same steps as the
numpy reference in :mod:`pbd_robot.vision.polar` (:func:`~pbd_robot.vision.polar.polar_circles_reference`):

- radial profiles sampled as ``cv2.remap`` samples a grey uint8 image (INTER_LINEAR,
  BORDER_REPLICATE: bilinear, rounded to a grey level), so both read the same numbers;
- their outward differences kept to low angular orders, the F ratio of that coherent
  part over the incoherent rest;
- per direction the outermost strong edge, or the edge of a model of a sphere's limb;
- the outline through those edges by weighted least squares.

Numpy ran each of these steps as a few array operations over all candidates, ~10 ms per
1080p image for a hundred Hough candidates, holding the interpreter most of that time;
here about a tenth of it, and none held.

The compiled code is cached on disk; :func:`prepare_polar` compiles it up front.
"""

from __future__ import annotations

import math

import numpy as np

from .compiled import dot, jit, solve_vec

@jit
def _profiles(image, u, v, s, cos, sin, prof):
    """prof[a, j] = the image at (u, v) + s[j] (cos[a], sin[a]), as cv2.remap samples a
    uint8 image with INTER_LINEAR and BORDER_REPLICATE (OpenCV 5: bilinear, rounded to a
    grey level; here in double precision, not single: one sample in ~10^4 a grey level
    apart). Per direction the places first, then the samples (without the border's
    clamping when the whole ray lies inside): half the time of one loop doing both."""
    H, W = image.shape
    J = s.shape[0]
    fx, fy = np.empty(J), np.empty(J)
    xi, yi = np.empty(J, np.int64), np.empty(J, np.int64)
    for a in range(cos.shape[0]):
        ca, sa = cos[a], sin[a]
        inside = True
        for j in range(J):
            x, y = np.float64(np.float32(u + ca * s[j])), np.float64(np.float32(v + sa * s[j]))
            xf, yf = math.floor(x), math.floor(y)
            fx[j], fy[j] = x - xf, y - yf
            xi[j], yi[j] = int(xf), int(yf)
            inside &= (xi[j] >= 0) & (yi[j] >= 0) & (xi[j] < W - 1) & (yi[j] < H - 1)
        if inside:
            for j in range(J):
                x0, y0 = xi[j], yi[j]
                top = image[y0, x0] * (1.0 - fx[j]) + image[y0, x0 + 1] * fx[j]
                bottom = image[y0 + 1, x0] * (1.0 - fx[j]) + image[y0 + 1, x0 + 1] * fx[j]
                prof[a, j] = np.rint(top * (1.0 - fy[j]) + bottom * fy[j])
        else:
            for j in range(J):
                xa, xb = min(max(xi[j], 0), W - 1), min(max(xi[j] + 1, 0), W - 1)
                ya, yb = min(max(yi[j], 0), H - 1), min(max(yi[j] + 1, 0), H - 1)
                top = image[ya, xa] * (1.0 - fx[j]) + image[ya, xb] * fx[j]
                bottom = image[yb, xa] * (1.0 - fx[j]) + image[yb, xb] * fx[j]
                prof[a, j] = np.rint(top * (1.0 - fy[j]) + bottom * fy[j])


@jit
def _low_orders(X, B, out):
    """out = B B' X: the columns of X (A, J) kept to the span of B's orthonormal columns
    (A, K), the low angular orders. With many directions and few samples (the narrow
    passes: 64 x 9 or 17) as dot products over the directions (long, contiguous: about
    half the time), else along the rows."""
    A, J = X.shape
    K = B.shape[1]
    if A >= 3 * J:
        Xt, Bt = X.T.copy(), B.T.copy()
        coef_t = np.empty((J, K))
        for j in range(J):
            for k in range(K):
                coef_t[j, k] = dot(Bt[k], Xt[j])
        for a in range(A):
            for j in range(J):
                out[a, j] = dot(B[a], coef_t[j])
        return
    coef = np.zeros((K, J))
    for k in range(K):
        for a in range(A):
            b = B[a, k]
            for j in range(J):
                coef[k, j] += b * X[a, j]
    for a in range(A):
        for j in range(J):
            out[a, j] = 0.0
        for k in range(K):
            b = B[a, k]
            for j in range(J):
                out[a, j] += b * coef[k, j]


@jit
def _coherent(prof, span, B, low, high):
    """Outward differences over +-span samples of prof (A, J), kept to the angular orders
    of the orthonormal basis B (A, K): low (A, J - 2 span); the incoherent rest's variance
    per difference, high (J - 2 span,)."""
    A, J = prof.shape
    K = B.shape[1]
    n = J - 2 * span
    diff = np.empty((A, n))
    for a in range(A):
        for j in range(n):
            diff[a, j] = prof[a, j + 2 * span] - prof[a, j]
    _low_orders(diff, B, low)
    for j in range(n):
        high[j] = 0.0
    for a in range(A):
        for j in range(n):
            d = diff[a, j] - low[a, j]
            high[j] += d * d
    for j in range(n):
        high[j] /= max(A - K, 1)


@jit
def _coherence(low, high, j):
    """The F ratio at difference j: the coherent energy per direction over the rest's."""
    A = low.shape[0]
    acc = 0.0
    for a in range(A):
        acc += low[a, j] * low[a, j]
    return acc / A / max(high[j], 1e-6)


@jit
def _coherence_of(prof, span, B, j):
    """The F ratio of :func:`_coherence` at difference j of the profiles prof (A, J),
    computing that difference only."""
    A = prof.shape[0]
    K = B.shape[1]
    diff = np.empty(A)
    for a in range(A):
        diff[a] = prof[a, j + 2 * span] - prof[a, j]
    coef = np.zeros(K)
    for k in range(K):
        for a in range(A):
            coef[k] += B[a, k] * diff[a]
    e_low, e_high = 0.0, 0.0
    for a in range(A):
        acc = 0.0
        for k in range(K):
            acc += B[a, k] * coef[k]
        e_low += acc * acc
        d = diff[a] - acc
        e_high += d * d
    return e_low / A / max(e_high / max(A - K, 1), 1e-6)


@jit
def _outermost_edges(low, s_d, radius, w):
    """Per direction the outermost local maximum of |low| (A, J) at least a quarter of that
    direction's strongest (the middle sample without one), to sub-sample by a parabola in
    the difference of that sign: its distance radius (A,) [px, s_d (J,)] and its strength w (A,)."""
    A, J = low.shape
    step = s_d[1] - s_d[0]
    for a in range(A):
        top = 0.0
        for j in range(J):
            top = max(top, abs(low[a, j]))
        jp = J // 2
        for j in range(J - 2, 0, -1):
            m = abs(low[a, j])
            if m >= 0.25 * top and m >= abs(low[a, j - 1]) and m >= abs(low[a, j + 1]):
                jp = j
                break
        sign = np.sign(low[a, jp])
        jp = min(max(jp, 1), J - 2)
        g0, g1, g2 = low[a, jp - 1] * sign, low[a, jp] * sign, low[a, jp + 1] * sign
        den = g0 - 2.0 * g1 + g2
        delta = min(max(0.5 * (g0 - g2) / den, -0.5), 0.5) if den < 0 else 0.0
        radius[a] = s_d[jp] + delta * step
        w[a] = max(g1, 0.0)


@jit
def _fit_outline(radius, w_in, basis):
    """(du, dv, rho, rms, share) of the outline e(theta) = rho + du cos + dv sin + the second
    order through edge distances radius (A,) of weights w_in (A,): weighted least squares
    (basis (A, 5): 1, cos, sin, cos 2, sin 2), once more without the edges beyond
    max(3 rms, 0.5 px); share: the directions whose weight is over a quarter of the most."""
    A = radius.shape[0]
    w = w_in.copy()
    coef = np.zeros(5)
    rms = 0.0
    for _ in range(2):
        N = np.zeros((5, 5))
        rhs = np.zeros(5)
        for a in range(A):
            for i in range(5):
                bw = basis[a, i] * w[a]
                rhs[i] += bw * radius[a]
                for k in range(5):
                    N[i, k] += bw * basis[a, k]
        for i in range(5):
            N[i, i] += 1e-9
        coef = solve_vec(N, rhs)
        sw, swr = 0.0, 0.0
        res = np.empty(A)
        for a in range(A):
            e = 0.0
            for i in range(5):
                e += coef[i] * basis[a, i]
            res[a] = radius[a] - e
            sw += w[a]
            swr += w[a] * res[a] * res[a]
        rms = math.sqrt(swr / max(sw, 1e-9))
        gate = max(3.0 * rms, 0.5)
        for a in range(A):
            if not abs(res[a]) < gate:
                w[a] = 0.0
    top = 0.0
    for a in range(A):
        top = max(top, w[a])
    top = 0.25 * max(top, 1e-9)
    count = 0
    for a in range(A):
        count += w[a] > top
    return coef[1], coef[2], coef[0], rms, count / A


@jit
def _limb_edges(prof, B, QJ, g, smooth, grid_step, edge, wt):
    """Per direction the outline's place in the profiles prof (A, J) by the model of a
    sphere's limb (see polar._limb_edges): the profiles less their mean, kept to the
    angular orders of B (A, K); per direction the edge place of g (G,) whose model basis
    (three terms, QJ (J, 3 G): column 3 q + t, term t of place q) explains the most, to a
    fraction of grid_step by a parabola: edge (A,) [px from the current outline], and what
    it explains beyond the smooth profiles ``smooth`` (J, 3): wt (A,)."""
    A, J = prof.shape
    G = g.shape[0]
    n = QJ.shape[1]
    p = np.empty((A, J))
    for a in range(A):
        m = 0.0
        for j in range(J):
            m += prof[a, j]
        m /= J
        for j in range(J):
            p[a, j] = prof[a, j] - m
    low = np.empty((A, J))
    _low_orders(p, B, low)
    energy = np.empty(G)
    part = np.empty(n)
    for a in range(A):
        pl = low[a]
        for k in range(n):
            part[k] = 0.0
        for j in range(J):          # all places' projections at once (contiguous, vectorised)
            pj = pl[j]
            for k in range(n):
                part[k] += pj * QJ[j, k]
        for q in range(G):
            energy[q] = part[3 * q] ** 2 + part[3 * q + 1] ** 2 + part[3 * q + 2] ** 2
        e_smooth = 0.0
        for t in range(smooth.shape[1]):
            acc = 0.0
            for j in range(J):
                acc += pl[j] * smooth[j, t]
            e_smooth += acc * acc
        best = 0
        for q in range(1, G):
            if energy[q] > energy[best]:
                best = q
        best = min(max(best, 1), G - 2)
        e0, e1, e2 = energy[best - 1], energy[best], energy[best + 1]
        den = e0 - 2.0 * e1 + e2
        delta = min(max(0.5 * (e0 - e2) / den, -0.5), 0.5) if den < 0 else 0.0
        edge[a] = g[best] + delta * grid_step
        wt[a] = math.sqrt(max(e1 - e_smooth, 0.0))


@jit
def _wide_step(image, u, v, r, t, cos, sin, B, basis):
    """One wide pass about candidate (u, v, r) [px]: profiles at r t, their coherent
    differences, the outermost edges, the outline through them. Returns (u, v, r) moved
    (unless the fit's centre moved by 0.6 r or more) and the largest F ratio."""
    J = t.shape[0]
    A = cos.shape[0]
    s = r * t
    prof = np.empty((A, J))
    _profiles(image, u, v, s, cos, sin, prof)
    low = np.empty((A, J - 2))
    high = np.empty(J - 2)
    _coherent(prof, 1, B, low, high)
    F = 0.0
    for j in range(J - 2):
        F = max(F, _coherence(low, high, j))
    radius, w = np.empty(A), np.empty(A)
    _outermost_edges(low, s[1:-1], radius, w)
    du, dv, rho, _, _ = _fit_outline(radius, w, basis)
    if math.hypot(du, dv) < 0.6 * r:
        return u + du, v + dv, min(max(rho, 0.5 * r), 1.5 * r), F
    return u, v, r, F


@jit
def polar_wide(image, c, t, cos, sin, B, basis, out):
    """The first wide pass of every candidate c (M, 3: u, v, r [px]): out (M, 4) its moved
    (u, v, r) and its largest F ratio (the polar check keeps the most coherent)."""
    for i in range(c.shape[0]):
        u, v, r, F = _wide_step(image, c[i, 0], c[i, 1], c[i, 2], t, cos, sin, B, basis)
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = u, v, r, F


@jit
def polar_narrow(image, c, t, cos_w, sin_w, B_w, basis_w, r_lo, r_hi, cos_n, sin_n, B_n, basis_n,
                 B_limb, QJ, g, smooth, grid_step, out):
    """The rest of the polar check of candidates c (M, 3) from :func:`polar_wide`: the
    second wide pass; twice narrow (+-3 px about the outline, the outermost edges), once
    by the limb model (+-4 px; kept where it moves the outline a pixel or two at most).
    out (M, 7): u, v, r [px], the RMS of the edges about the outline [px], the share of
    directions supporting it, the F ratio at the outline or up to 1 px inside, and 1 where
    the wide passes' radius lay within r_lo..r_hi (else 0: not looked at further)."""
    A = cos_n.shape[0]
    narrow = np.arange(-3.0, 3.01, 0.5)
    wide = np.arange(-4.0, 4.01, 0.5)
    for i in range(c.shape[0]):
        u, v, r, _ = _wide_step(image, c[i, 0], c[i, 1], c[i, 2], t, cos_w, sin_w, B_w, basis_w)
        out[i, :] = 0.0
        if not (r >= r_lo and r <= r_hi):
            continue
        u_near, v_near, r_near, rms_near, share_near = u, v, r, 0.0, 0.0
        radius, w = np.empty(A), np.empty(A)
        for it in range(2):
            J = narrow.shape[0]
            s = r + narrow
            prof = np.empty((A, J))
            _profiles(image, u, v, s, cos_n, sin_n, prof)
            low = np.empty((A, J - 4))
            high = np.empty(J - 4)
            _coherent(prof, 2, B_n, low, high)
            _outermost_edges(low, s[2:-2], radius, w)
            du, dv, rho, rms_near, share_near = _fit_outline(radius, w, basis_n)
            u, v, r = u + du, v + dv, max(rho, 1.0)
            u_near, v_near, r_near = u, v, r
        J = wide.shape[0]
        s = r + wide
        prof = np.empty((A, J))
        _profiles(image, u, v, s, cos_n, sin_n, prof)
        edge = np.empty(A)
        _limb_edges(prof, B_limb, QJ, g, smooth, grid_step, edge, w)
        for a in range(A):
            radius[a] = r + edge[a]
        du, dv, rho, rms, _ = _fit_outline(radius, w, basis_n)
        u2, v2, r2 = u + du, v + dv, max(rho, 1.0)
        if math.hypot(u2 - u_near, v2 - v_near) < 0.15 * r_near + 1.0 and abs(r2 - r_near) < 0.1 * r_near + 1.0:
            u, v, r = u2, v2, r2
        else:
            u, v, r, rms = u_near, v_near, r_near, rms_near
        # the coherence at the outline or up to 1 px inside it
        s0 = s[2]
        F = 0.0
        jr = int(np.rint((r - s0) / 0.5))
        for d in range(-2, 1):
            j = min(max(jr + d, 0), J - 5)
            F = max(F, _coherence_of(prof, 2, B_n, j))
        out[i, 0], out[i, 1], out[i, 2], out[i, 3], out[i, 4], out[i, 5], out[i, 6] = u, v, r, rms, share_near, F, 1.0
