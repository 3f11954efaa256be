"""The outline fit of one marker, compiled: the per-pixel work of
:mod:`pbd_robot.vision.outline_fit` (its model and its Gauss-Newton passes are described
there) as plain loops over a marker's ring of pixels, one marker after the other.

Numpy ran each pass as ~100 array operations over all markers at once, padded to the
longest ring; most of the time went to the calls and the padding, not the arithmetic.
Here a marker's passes run in one compiled function (numba, ``nogil``), in double
precision, each pass two sweeps over its pixels: the model's columns and their normal
equations, then the residual and the outline's Jacobian (variable projection in the
normal equations: with M = A W J', the projected J'WJ is J'WJ - 2 M'X + X'NX, X = N^-1 M).
Every marker stops on its own convergence. Each sweep is a few short loops over the
pixels one after the other rather than one long one: a pixel's chain of square root,
angle, table look-up and columns is long, and short loops let the processor work on
several pixels at once (a fifth less time than one loop).

The compiled code is cached on disk (beside this file or in the user's cache folder);
:func:`~pbd_robot.vision.outline_fit.prepare_outline_fit` compiles it up front, saying so,
when there is no cache yet.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import ndtr

from .compiled import dot, gram, jit, mat_mat, mat_vec, regularised, solve, solve_vec, tangent_basis, unit3

NB = 13                   # the model's coefficients: 9 shading, 3 background, the terminator
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_LIGHT_STEPS = 7          # Gauss-Newton steps of the light's direction per pass that fits it
HELD, PLAIN, LIT = 2, 0, 1   # a task's light: held (given), from the linear terms, fitted (see outline_fit)

_LIMB_T0, _LIMB_DT, _LIMB_N = -80.0, 0.01, 8801
_LIMB_CONV_T0 = -12.0     # the table is the numerical convolution above this, the asymptote below


def _limb_far(tf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, h') deep inside the outline, at t = -tf (tf >= 12): the asymptote of h."""
    return np.sqrt(tf) * (1.0 - 1.0 / (8.0 * tf * tf)), -0.5 / np.sqrt(tf)


def limb_table() -> np.ndarray:
    """(6, 8801) on t in [-80, 8], step 0.01: the blurred silhouette Phi(-t), h(t) = (sqrt(-t)+
    * unit Gaussian)(t) and h'(t) (by numerical convolution from t = -12 on, by its
    asymptote below), each followed by its forward differences (for interpolation)."""
    step = 0.0025
    y = np.arange(-60.0, 12.0, step)
    g = np.arange(-8.0, 8.0 + step / 2, step)
    kernel = np.exp(-0.5 * g ** 2)
    kernel /= kernel.sum()
    h = np.convolve(np.sqrt(np.maximum(-y, 0.0)), kernel, mode="same")
    t = _LIMB_T0 + _LIMB_DT * np.arange(_LIMB_N)
    near = t >= _LIMB_CONV_T0
    ht = np.interp(t, y, h)
    dht = np.gradient(ht, t)
    ht[~near], dht[~near] = _limb_far(-t[~near])
    edge = ndtr(-t)
    out = np.empty((6, _LIMB_N))
    for i, x in enumerate((edge, ht, dht)):
        out[2 * i] = x
        out[2 * i + 1] = np.diff(x, append=x[-1])
    return out


@jit
def _limb(t, tab):
    """(Phi(-t), h(t), h'(t)) interpolated in ``tab`` (:func:`limb_table`); h asymptotic below its start."""
    x = (t - _LIMB_T0) * (1.0 / _LIMB_DT)
    if x < 0.0:
        x = 0.0
    elif x > _LIMB_N - 1.0001:
        x = _LIMB_N - 1.0001
    i = int(x)
    w = x - i
    C = tab[0, i] + w * tab[1, i]
    if t < _LIMB_T0:
        tf = -t
        return C, math.sqrt(tf) * (1.0 - 1.0 / (8.0 * tf * tf)), -0.5 / math.sqrt(tf)
    return C, tab[2, i] + w * tab[3, i], tab[4, i] + w * tab[5, i]


@jit
def _angle(s, c):
    """atan2(s, c) for s >= 0: by its series where s / c < 0.1 (a ring's pixels, at most a
    few degrees from the centre ray; the error below 1e-14 rad), in less than half the time."""
    z = s / c if c > 0.0 else 1.0
    if z < 0.1:
        z2 = z * z
        return z * (1.0 - z2 * (1.0 / 3.0 - z2 * (0.2 - z2 * (1.0 / 7.0 - z2 * (1.0 / 9.0 - z2 * (1.0 / 11.0))))))
    return math.atan2(s, c)


_LOG2E = 1.4426950408889634
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10


@jit
def _gauss_slope(s, inv_sig, out, bits):
    """out[i] = -phi(t) inv_sig[i] with t = s[i] inv_sig[i] and phi the unit Gaussian (0
    beyond |t| = 12): the blurred edge's slope. exp by its own reduction (t^2 / 2 = k ln 2 +
    r) and series (within an ulp of math.exp, the slope within 4), in loops without calls
    that the compiler vectorises: half the time of math.exp. bits: int64 work, like s."""
    n = len(s)
    for i in range(n):
        t = s[i] * inv_sig[i]
        x = max(-0.5 * t * t, -72.0)
        k = math.floor(x * _LOG2E + 0.5)
        r = (x - k * _LN2_HI) - k * _LN2_LO
        p = 1.0 + r * (1.0 + r * (1.0 / 2 + r * (1.0 / 6 + r * (1.0 / 24 + r * (1.0 / 120 + r * (1.0 / 720 + r * (
            1.0 / 5040 + r * (1.0 / 40320 + r * (1.0 / 362880 + r * (1.0 / 3628800 + r * (1.0 / 39916800 + r * (
                1.0 / 479001600 + r * (1.0 / 6227020800)))))))))))))
        out[i] = p
        bits[i] = (np.int64(k) + 1023) << 52          # 2^k
    scale = bits.view(np.float64)
    for i in range(n):
        t = s[i] * inv_sig[i]
        out[i] = out[i] * scale[i] * (-inv_sig[i] / _SQRT_2PI) if abs(t) < 12.0 else 0.0


# the per-pixel quantities of a pass (rows of G, one column per pixel)
_C, _DC, _H, _DH, _Q1, _Q2, _NZ, _INV_SIG, _ROOTR, _ROOT1, _P1, _P2, _P3, _SIN, _G = range(15)


@jit
def _light_jacobian(G, c12, f1, f2, wts, Jl, Jlw):
    """d(model)/d(light) per pixel along the light's tangent directions f1, f2 into Jl (2, n)
    (and weighted into Jlw)."""
    for i in range(G.shape[1]):
        lit = c12 * G[_C, i] if G[_G, i] < 0.0 else 0.0
        q1, q2, nz = G[_Q1, i], G[_Q2, i], G[_NZ, i]
        Jl[0, i] = lit * (f1[0] * q1 + f1[1] * q2 + f1[2] * nz)
        Jl[1, i] = lit * (f2[0] * q1 + f2[1] * q2 + f2[2] * nz)
        Jlw[0, i] = Jl[0, i] * wts[i]
        Jlw[1, i] = Jl[1, i] * wts[i]


@jit
def _light_normal(A, Jl, Jlw, rhs_of):
    """(M (13, 2) = A W Jl', Jl W Jl' (2, 2), Jl W rhs_of (2,))."""
    M = np.empty((NB, 2))
    for a in range(NB):
        M[a, 0] = dot(A[a], Jlw[0])
        M[a, 1] = dot(A[a], Jlw[1])
    JJ = np.empty((2, 2))
    JJ[0, 0] = dot(Jlw[0], Jl[0])
    JJ[0, 1] = JJ[1, 0] = dot(Jlw[0], Jl[1])
    JJ[1, 1] = dot(Jlw[1], Jl[1])
    r = np.empty(2)
    r[0] = dot(Jlw[0], rhs_of)
    r[1] = dot(Jlw[1], rhs_of)
    return M, JJ, r


@jit
def _terminator(A, G, wts, d, lam, N, b):
    """The terminator's column C min(0, n.l) for the light ``lam`` (basis of q1, q2, nz)
    into A (and G) and the last row and column of the normal equations N, b."""
    last = NB - 1
    n = G.shape[1]
    for i in range(n):
        g = lam[0] * G[_Q1, i] + lam[1] * G[_Q2, i] + lam[2] * G[_NZ, i]
        G[_G, i] = g
        A[last, i] = G[_C, i] * min(g, 0.0)
    weighted = np.empty(n)
    for i in range(n):
        weighted[i] = A[last, i] * wts[i]
    for a in range(NB):
        N[a, last] = N[last, a] = dot(weighted, A[a])
    b[last] = dot(weighted, d)


@jit
def _fit_light(A, G, d, wts, coef, noise, N12, b12):
    """The light's direction (3,) unit, basis of (q1, q2, nz) (the surface normal's
    components along e1, e2 and towards the camera): Gauss-Newton on the model's residual
    with the outline held (A: the model's columns, the terminator's last, rewritten here;
    N12, b12: the normal equations of the others), from the linear terms of a fit without
    the quadratic terms, itself from the linear terms of the previous pass's coefficients
    ``coef`` (zeros on the first pass: no terminator).

    Taking l from the linear terms of the full fit (a fixed point) is not enough: where
    the sphere is in shadow the model is flat for whatever direction the terminator's
    term has (the linear terms cancel it there), so only the lit part pulls l, and the
    quadratic terms absorb part of that. In back light (a thin lit crescent) that left l
    20-30 degrees off (noise-free renders), and with a limb as bright as the background
    (dim light, frontal light on a bright background) the outline moved 0.1-0.4 px to
    make up for it, towards the side the light comes from."""
    n = G.shape[1]
    N = N12.copy()
    b = b12.copy()
    lam = coef[1:4].copy()
    norm = math.sqrt(lam[0] ** 2 + lam[1] ** 2 + lam[2] ** 2)
    lam = lam / norm if norm > 1e-9 else np.zeros(3)
    _terminator(A, G, wts, d, lam, N, b)
    sel = np.array([0, 1, 2, 3, 9, 10, 11, 12])
    Nr = regularised(N)
    sub = np.empty((8, 8))
    for a in range(8):
        for c in range(8):
            sub[a, c] = Nr[sel[a], sel[c]]
    sol = solve_vec(sub, b[sel])
    lam = sol[1:4].copy()
    norm = math.sqrt(lam[0] ** 2 + lam[1] ** 2 + lam[2] ** 2)
    if norm > 1e-9:
        lam /= norm
    else:
        lam[0], lam[1], lam[2] = 0.0, 0.0, 1.0
    Jl, Jlw = np.empty((2, n)), np.empty((2, n))
    for _ in range(_LIGHT_STEPS):
        _terminator(A, G, wts, d, lam, N, b)
        Nr = regularised(N)
        cf = solve_vec(Nr, b)
        f1, f2 = tangent_basis(lam)
        _light_jacobian(G, cf[NB - 1], f1, f2, wts, Jl, Jlw)
        # variable projection in the normal equations: with M = A W J', the projected
        # J'WJ is J'WJ - M' N^-1 M, and J'We (e orthogonal to A) is J'Wd - M' coef
        M, JJ, Jd = _light_normal(A, Jl, Jlw, d)
        NJ = JJ - mat_mat(M.T.copy(), solve(Nr, M))
        NJ[0, 0] += noise * noise
        NJ[1, 1] += noise * noise
        step = solve_vec(NJ, Jd - mat_vec(M.T.copy(), cf))
        norm = math.sqrt(step[0] ** 2 + step[1] ** 2)
        step *= min(1.0, 0.25 / max(norm, 1e-12))
        lam = unit3(lam + step[0] * f1 + step[1] * f2)
        if max(abs(step[0]), abs(step[1])) < 0.002:       # [rad]
            break
    return lam


@jit
def _light_step(A, G, e, wts, Ninv, c12, lam, noise, scale):
    """One Gauss-Newton step of the light's direction ``lam`` (basis of q1, q2, nz) on the
    residual ``e`` of a pass, the outline held (A, Ninv: that pass's columns and
    inverse normal matrix; c12 its terminator's coefficient; scale: the
    residual's sigma). Returns (the new direction (3,), its uncertainty [rad]: the larger
    axis of its covariance)."""
    if lam[0] ** 2 + lam[1] ** 2 + lam[2] ** 2 < 0.25:      # no light (a fit without shading)
        return np.full(3, np.nan), np.inf
    n = G.shape[1]
    f1, f2 = tangent_basis(lam)
    Jl, Jlw = np.empty((2, n)), np.empty((2, n))
    _light_jacobian(G, c12, f1, f2, wts, Jl, Jlw)
    M, JJ, Je = _light_normal(A, Jl, Jlw, e)
    NJ = JJ - mat_mat(M.T.copy(), mat_mat(Ninv, M))
    NJ[0, 0] += noise * noise
    NJ[1, 1] += noise * noise
    step = solve_vec(NJ, Je)
    norm = math.sqrt(step[0] ** 2 + step[1] ** 2)
    step *= min(1.0, 0.25 / max(norm, 1e-12))
    # the smaller eigenvalue of the symmetric 2 x 2 NJ
    m, dd = 0.5 * (NJ[0, 0] + NJ[1, 1]), 0.5 * (NJ[0, 0] - NJ[1, 1])
    eig = m - math.sqrt(dd * dd + NJ[0, 1] * NJ[0, 1])
    return unit3(lam + step[0] * f1 + step[1] * f2), scale / math.sqrt(max(eig, 1e-30))


@jit
def _in_basis(light, e1, e2, ax):
    out = np.empty(3)
    out[0] = light[0] * e1[0] + light[1] * e1[1] + light[2] * e1[2]
    out[1] = light[0] * e2[0] + light[1] * e2[1] + light[2] * e2[2]
    out[2] = -(light[0] * ax[0] + light[1] * ax[1] + light[2] * ax[2])
    return out


@jit
def _fit_one(U, d_sharp, d_blur, valid, x, y, sat, ax0, alpha0, f, noise, turn, light, mode, tab, sig0, passes,
             reweight_last, tol_px, fit_size, out_f, out_NJ, out_coef):
    """The fit of one marker on its ring (U (n, 3) unit rays, d grey levels sharp and
    blurred, valid weights, x, y pixel coordinates, sat 1 where saturated); see
    :func:`fit_markers` for the rest. Writes out_f (19,), out_NJ (3, 3), out_coef (13,)."""
    n = U.shape[0]
    npar = 3 if fit_size else 2
    ax = ax0.copy()
    alpha = alpha0
    r = alpha * f
    wts = valid.copy()
    e = np.zeros(n)
    s = np.zeros(n)
    coef = np.zeros(NB)
    lam = np.zeros(3)
    light_out = np.full(3, np.nan)
    light_sigma = np.inf
    scale = noise
    NJ = np.eye(npar)
    step_prev = np.zeros(npar)
    step = np.zeros(npar)
    damp = 1.0
    done = n < 12
    moving = turn[0] != 0.0 or turn[1] != 0.0 or turn[2] != 0.0
    A = np.empty((NB, n))           # the model's columns, one column of A per pixel
    G = np.empty((15, n))
    bits = np.empty(n, np.int64)
    J = np.empty((3, n))            # d(model)/d(parameter)
    Jw = np.empty((3, n))
    we = np.empty(n)
    last = len(passes) - 1
    passes_run = 0
    for it in range(len(passes)):
        if done:
            break
        passes_run += 1
        blur_extra = passes[it]
        d = d_blur if blur_extra > 0 else d_sharp
        sigma = math.hypot(sig0, blur_extra)
        e1, e2 = tangent_basis(ax)
        sa, ca = math.sin(alpha), math.cos(alpha)
        inv_sa = 1.0 / sa
        te1 = turn[0] * e1[0] + turn[1] * e1[1] + turn[2] * e1[2]
        te2 = turn[0] * e2[0] + turn[1] * e2[1] + turn[2] * e2[2]
        inv_sigma, rootr_sharp = 1.0 / sigma, math.sqrt(sigma / r)
        # the terminator's light: held, or on the first passes from the linear terms or
        # fitted (after the sweep, by _fit_light), else the last pass's
        lam_known = True
        if mode == HELD:
            lam = _in_basis(light, e1, e2, ax)
        elif it <= reweight_last:
            if mode == LIT:
                lam_known = False
            else:
                norm = math.sqrt(coef[1] ** 2 + coef[2] ** 2 + coef[3] ** 2)
                lam = coef[1:4] / max(norm, 1e-9)
        # sweep 1: the model's columns at each pixel
        for i in range(n):
            u0, u1, u2 = U[i, 0], U[i, 1], U[i, 2]
            p1 = e1[0] * u0 + e1[1] * u1 + e1[2] * u2
            p2 = e2[0] * u0 + e2[1] * u1 + e2[2] * u2
            p3 = ax[0] * u0 + ax[1] * u1 + ax[2] * u2
            sin_t = math.sqrt(p1 * p1 + p2 * p2)
            theta = _angle(sin_t, p3)
            inv_sig, rootr = inv_sigma, rootr_sharp
            if moving:
                # motion blur: the streak's length along this pixel's direction from the centre [px]
                along = (p1 * te1 + p2 * te2) / max(sin_t, 1e-12) * f
                sig = math.sqrt(sigma * sigma + along * along / 12.0)
                inv_sig, rootr = 1.0 / sig, math.sqrt(sig / r)
            si = (theta - alpha) * f                       # signed distance to the outline [px]
            s[i] = si
            G[_P1, i], G[_P2, i], G[_P3, i], G[_SIN, i] = p1, p2, p3, sin_t
            G[_INV_SIG, i], G[_ROOTR, i] = inv_sig, rootr
        for i in range(n):
            G[_C, i], G[_H, i], G[_DH, i] = _limb(s[i] * G[_INV_SIG, i], tab)
        for i in range(n):
            p1, p2, sin_t, rootr = G[_P1, i], G[_P2, i], G[_SIN, i], G[_ROOTR, i]
            C, h = G[_C, i], G[_H, i]
            dx, dy = p1 * inv_sa, p2 * inv_sa              # the background plane's coordinates (outline radii)
            rho_raw = sin_t * inv_sa
            rho = min(rho_raw, 1.0)
            inv = 1.0 / max(rho_raw, 1.0)                  # outside the outline q is held at its value on it
            q1, q2 = dx * inv, dy * inv
            root1 = math.sqrt(1.0 + rho)
            nz = rootr * root1 * h
            out = 1.0 - C
            A[0, i], A[1, i], A[2, i], A[3, i] = C, C * q1, C * q2, nz
            A[4, i], A[5, i], A[6, i] = C * rho * rho, C * (q1 * q1 - q2 * q2), C * q1 * q2
            A[7, i], A[8, i] = nz * q1, nz * q2
            A[9, i], A[10, i], A[11, i] = out, out * dx, out * dy
            if lam_known:
                # the terminator's column, its light known before the sweep
                g = lam[0] * q1 + lam[1] * q2 + lam[2] * nz
                G[_G, i] = g
                A[NB - 1, i] = C * min(g, 0.0)
            G[_Q1, i], G[_Q2, i], G[_NZ, i], G[_ROOT1, i] = q1, q2, nz, root1
        _gauss_slope(s, G[_INV_SIG], G[_DC], bits)
        # the normal equations of the 13 coefficients
        N = np.zeros((NB, NB))
        b = np.zeros(NB)
        if lam_known:
            gram(A, wts, NB, d, N, b)
        else:
            gram(A, wts, NB - 1, d, N, b)
            lam = _fit_light(A, G, d, wts, coef, noise, N, b)
            _terminator(A, G, wts, d, lam, N, b)
        Ninv = solve(regularised(N), np.eye(NB))
        coef = mat_vec(Ninv, b)
        if mode != HELD:
            light_out = lam[0] * e1 + lam[1] * e2 - lam[2] * ax
        # sweep 2: the residual and d(model)/d(parameter) per pixel, through s, q1, q2 and
        # rho for a tangent turn of the axis by delta_1, delta_2 (and alpha, when free)
        c = coef
        for i in range(n):
            model = 0.0
            for a in range(NB):
                model += c[a] * A[a, i]
            ei = d[i] - model
            e[i] = ei
            we[i] = wts[i] * ei
        for i in range(n):
            wi = wts[i]
            C, dC, h, dh = G[_C, i], G[_DC, i], G[_H, i], G[_DH, i]
            q1, q2, nz, inv_sig = G[_Q1, i], G[_Q2, i], G[_NZ, i], G[_INV_SIG, i]
            rootr, root1, g = G[_ROOTR, i], G[_ROOT1, i], G[_G, i]
            # (the plane's coordinates and rho again as in sweep 1: fewer rows to store)
            dx, dy = G[_P1, i] * inv_sa, G[_P2, i] * inv_sa
            rho_raw = G[_SIN, i] * inv_sa
            rho = min(rho_raw, 1.0)
            inside = 1.0 if rho_raw < 1.0 else 0.0
            # the model's jump across the outline (inside minus outside), its slope in nz and in q
            cs = (c[0] + c[1] * q1 + c[2] * q2 + c[4] * rho * rho + c[5] * (q1 * q1 - q2 * q2) + c[6] * q1 * q2
                  + c[12] * min(g, 0.0) - c[9] - c[10] * dx - c[11] * dy)
            in_shadow = c[12] * C if g < 0.0 else 0.0
            cn = c[3] + c[7] * q1 + c[8] * q2
            inv_sin = 1.0 / max(G[_SIN, i], 1e-9)
            dnz_ds = rootr * root1 * dh * inv_sig
            dnz_drho = rootr * h * 0.5 / root1
            # a tangent turn delta_i of the axis moves the signed distance by -f u_i (u: the
            # unit direction of the pixel from the centre), rho by -u_i w and q_i by -w
            # (w = p3 / sin(alpha) inside the outline, 0 outside)
            w = G[_P3, i] * inv_sa * inside
            dnz = dnz_ds * f + dnz_drho * w
            B = cs * dC * f + (cn + in_shadow * lam[2]) * dnz + C * (2.0 * c[4]) * rho * w
            S1 = C * (c[1] + 2.0 * c[5] * q1 + c[6] * q2) + nz * c[7] + in_shadow * lam[0]
            S2 = C * (c[2] + c[6] * q1 - 2.0 * c[5] * q2) + nz * c[8] + in_shadow * lam[1]
            J[0, i] = -(G[_P1, i] * inv_sin * B + w * S1)
            J[1, i] = -(G[_P2, i] * inv_sin * B + w * S2)
            if fit_size:
                k = -ca / sa * inside
                dq1, dq2, drho = q1 * k, q2 * k, rho * k
                dnz_a = -dnz_ds * f + dnz_drho * drho - 0.5 * nz / alpha
                J[2, i] = (-cs * dC * f + cn * dnz_a
                           + C * (c[1] * dq1 + c[2] * dq2 + c[4] * 2.0 * rho * drho
                                  + c[5] * 2.0 * (q1 * dq1 - q2 * dq2) + c[6] * (dq1 * q2 + q1 * dq2))
                           + nz * (c[7] * dq1 + c[8] * dq2)
                           + in_shadow * (lam[0] * dq1 + lam[1] * dq2 + lam[2] * dnz_a))
            for p in range(npar):
                Jw[p, i] = J[p, i] * wi
        JJ = np.empty((npar, npar))
        M = np.empty((NB, npar))
        Je = np.empty(npar)
        for p in range(npar):
            Je[p] = dot(Jw[p], e)
            for q in range(p, npar):
                JJ[p, q] = JJ[q, p] = dot(Jw[p], J[q])
            for a in range(NB):
                M[a, p] = dot(A[a], Jw[p])
        sw, swee = 0.0, dot(we, e)
        for i in range(n):
            sw += wts[i]
        # variable projection: only what the coefficients cannot absorb moves the outline
        # (with M = A W J' and X = N^-1 M, the projected J'WJ is J'WJ - 2 M'X + X'NX)
        X = mat_mat(Ninv, M)
        Xt = X.T.copy()
        NJ = JJ - 2.0 * mat_mat(M.T.copy(), X) + mat_mat(Xt, mat_mat(N, X))
        for p in range(npar):
            NJ[p, p] += 1e-12
        AWe = b - mat_vec(N, coef)
        step = solve_vec(NJ, Je - mat_vec(Xt, AWe))
        scale_pass = max(math.sqrt(swee / max(sw, 1.0)), 0.5 * noise * (sig0 / sigma))
        scale = scale_pass
        # the step: turn the axis, change the size; at most 0.3 radii at once
        step_px = math.sqrt(step[0] ** 2 + step[1] ** 2) * f
        step *= min(1.0, 0.3 * r / max(step_px, 1e-12))
        if it > reweight_last:
            # a step back against the previous one: the fit straddles a kink of the model
            # (the clamp at the outline, the terminator); halve its steps from then on
            back = 0.0
            for p in range(npar):
                back += step[p] * step_prev[p]
            if back < 0.0:
                damp *= 0.5
            step *= damp
        ax_pass = ax
        ax = unit3(ax + step[0] * e1 + step[1] * e2)
        if fit_size:
            alpha = min(max(alpha + step[2], 1e-4), 0.5)
            r = alpha * f
        step_prev = step
        biggest = 0.0
        for p in range(npar):
            biggest = max(biggest, abs(step[p]))
        if blur_extra <= 0 and it >= reweight_last:
            done = biggest * f < tol_px
        if blur_extra <= 0 and (done or it == last):
            # on the last pass: how well the light is known; a held light one step further
            new, light_sigma = _light_step(A, G, e, wts, Ninv, coef[NB - 1], lam, noise, scale_pass)
            if mode == HELD:
                light_out = new[0] * e1 + new[1] * e2 - new[2] * ax_pass
        if it <= reweight_last:
            # Tukey weights; reweighting on every pass would make the centre oscillate
            tukey = 4.685 * scale_pass
            for i in range(n):
                z = e[i] / tukey
                wts[i] = valid[i] * (1.0 - z * z) ** 2 if abs(e[i]) < tukey else 0.0
    # the figures of the fit: the background alone (a plane over the ring) against the model
    ssr_model = 0.0
    P = np.zeros((3, 3))
    Pd = np.zeros(3)
    xm, ym = 0.0, 0.0
    for i in range(n):
        xm += x[i]
        ym += y[i]
    xm, ym = xm / max(n, 1), ym / max(n, 1)
    inv_r = 1.0 / r
    s0, s1, s2, s11, s12, s22, sd0, sd1, sd2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        wi = wts[i]
        ssr_model += wi * e[i] * e[i]
        px, py = (x[i] - xm) * inv_r, (y[i] - ym) * inv_r
        wx, wy, wd = wi * px, wi * py, wi * d_sharp[i]
        s0 += wi
        s1 += wx
        s2 += wy
        s11 += wx * px
        s12 += wx * py
        s22 += wy * py
        sd0 += wd
        sd1 += wd * px
        sd2 += wd * py
    P[0, 0], P[0, 1], P[0, 2], P[1, 1], P[1, 2], P[2, 2] = s0 + 1e-9, s1, s2, s11 + 1e-9, s12, s22 + 1e-9
    P[1, 0], P[2, 0], P[2, 1] = s1, s2, s12
    Pd[0], Pd[1], Pd[2] = sd0, sd1, sd2
    cb = solve_vec(P, Pd)
    ssr_bg, disc, disc_sat, band, band_w = 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        eb = d_sharp[i] - cb[0] - cb[1] * (x[i] - xm) * inv_r - cb[2] * (y[i] - ym) * inv_r
        ssr_bg += wts[i] * eb * eb
        if s[i] < 0.0:
            disc += 1.0
            disc_sat += sat[i]
        if abs(s[i]) < 1.5:
            band += 1.0
            band_w += wts[i]
    out_f[0:3] = ax
    out_f[3] = alpha
    out_f[4] = scale
    out_f[5:5 + npar] = step
    out_f[8] = 1.0 if done else 0.0
    out_f[9:12] = light_out
    out_f[12] = light_sigma
    out_f[13] = ssr_model
    out_f[14] = ssr_bg
    out_f[15] = disc_sat / max(disc, 1.0)
    out_f[16] = band_w / max(band, 1.0)
    out_f[17] = band
    out_f[18] = passes_run
    out_NJ[:npar, :npar] = NJ
    out_coef[:] = coef


@jit
def fit_markers(U, d_sharp, d_blur, valid, x, y, sat, start, count, ring, axes, alphas, f, noise, turns, lights, mode,
                tab, sig0, passes, reweight_last, tol_px, fit_size):
    """The outline fit of each task t: the marker of ring ``ring[t]`` (its pixels
    ``start[ring] : start[ring] + count[ring]`` of the flat U (n, 3), d_sharp, d_blur, valid,
    x, y, sat), from its expected centre ray axes[t] (3,) and half-angle alphas[t] [rad],
    focal length f[t] [px], noise[t] [grey levels], turn over the exposure turns[t] (3,),
    light lights[t] (3,, camera frame) and mode[t] (HELD, PLAIN, LIT); ``passes`` the
    extra blur of each pass [px], the weights chosen on passes 0..reweight_last.
    Returns (out_f (T, 19): axis 0:3, alpha 3, residual sigma 4, last step 5:8, done 8,
    light (camera frame) 9:12, its uncertainty 12 [rad], chi-square of the model 13 and
    of the background plane alone 14, saturated share of the disc 15, share of the
    outline's band weighted in 16, pixels in that band 17, passes run 18; NJ (T, 3, 3) the outline's
    normal matrix; coef (T, 13) the model's coefficients)."""
    T = len(ring)
    out_f = np.zeros((T, 19))
    out_NJ = np.zeros((T, 3, 3))
    out_coef = np.zeros((T, NB))
    for t in range(T):
        k = ring[t]
        lo, hi = start[k], start[k] + count[k]
        _fit_one(U[lo:hi], d_sharp[lo:hi], d_blur[lo:hi], valid[lo:hi], x[lo:hi], y[lo:hi], sat[lo:hi], axes[t],
                 alphas[t], f[t], noise[t], turns[t], lights[t], mode[t], tab, sig0, passes, reweight_last, tol_px,
                 fit_size, out_f[t], out_NJ[t], out_coef[t])
    return out_f, out_NJ, out_coef


def warm_up() -> None:
    """Compile :func:`fit_markers` (or load it from numba's disk cache): a fit of a small
    synthetic disc with each light mode, the size held and free."""
    # a small bright disc (10 px across at f = 1000 px) on a darker background
    u, v = np.meshgrid(np.arange(-9.0, 10.0), np.arange(-9.0, 10.0))
    U = np.column_stack([u.ravel() / 1000.0, v.ravel() / 1000.0, np.ones(u.size)])
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    d = np.where(np.hypot(u, v).ravel() < 5.0, 200.0, 50.0)
    n = len(d)
    one, z = np.ones(n), np.zeros(n)
    for size in (False, True):
        fit_markers(U, d, d, one, u.ravel(), v.ravel(), z, np.zeros(1, np.int64), np.full(1, n, np.int64),
                    np.zeros(3, np.int64), np.tile([0.0002, 0.0, 1.0], (3, 1)), np.full(3, 0.005), np.full(3, 1000.0),
                    np.ones(3), np.zeros((3, 3)), np.tile([0.0, 0.0, -1.0], (3, 1)), np.array([HELD, PLAIN, LIT]),
                    limb_table(), 0.75, np.array([1.0, 0.0, 0.0]), 2, 0.02, size)


def is_cached(fn) -> bool:
    """Whether the compiled code of the numba function ``fn`` for its current source is on
    disk (numba's cache index; False when that cannot be told)."""
    try:
        return bool(fn._cache._cache_file._load_index())
    except Exception:
        return False
