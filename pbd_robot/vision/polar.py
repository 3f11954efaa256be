"""The full search's fast check of circle candidates (:func:`polar_circles`): radial
profiles of the image around each Hough candidate, their differences kept to low angular
orders (the coherent part of an outline), and each direction's edge placed by a model of a
sphere's limb, free in sign; the candidates that have such an edge all round become coarse
outlines (:class:`~pbd_robot.vision.detect.Circle`) for the tracker's outline fit.

The steps are stated here in numpy (:func:`polar_circles_reference`, which the tests hold
the compiled check to); :func:`polar_circles` runs them compiled
(:mod:`pbd_robot.vision.polar_kernel`)."""

from __future__ import annotations

import functools
import sys
import time

import cv2
import numpy as np
from scipy.special import ndtr

from . import polar_kernel
from .detect import Circle, DetectorConfig, merge_duplicates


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


def most_coherent(image: np.ndarray, candidates: np.ndarray, n: int) -> np.ndarray:
    """The ``n`` circle candidates (M, 3: u, v, r [px]) whose edge is the most coherent
    around them (the F ratio of :func:`polar_circles`' first pass, no threshold), the
    most coherent first (Hough's own order, by votes, can put texture first)."""
    c = np.asarray(candidates, np.float64).reshape(-1, 3)
    if len(c) <= n:
        return c
    s = c[:, 2:3] * np.linspace(0.4, 1.6, 36)[None, :]
    low, high, _, _ = _polar_edges(image, c[:, 0], c[:, 1], s, 32, 3, 1)
    F = ((low ** 2).mean(axis=1) / np.maximum(high, 1e-6)).max(axis=1)
    return c[np.argsort(-F)[:n]]


def polar_circles_reference(image: np.ndarray, camera, candidates: np.ndarray,
                            config: DetectorConfig = DetectorConfig()) -> list[Circle]:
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
    top = np.argsort(-F)[: config.polar_max_circles]
    top = top[(F[top] >= config.polar_min_f) & (r[top] >= config.r_min_px * 0.7) & (r[top] <= config.r_max_px * 1.3)
              & (share[top] >= config.min_coverage)]
    if len(top) == 0:
        return []
    return _circles(camera, u[top], v[top], r[top], rms[top], share[top], F[top], n_angles)


_prepared = False


def prepare_polar(log=None) -> None:
    """Compile the polar check's kernels (:mod:`pbd_robot.vision.polar_kernel`) now, or
    load them from numba's disk cache, saying so on stderr (or to ``log``) when they are
    not cached yet. The tracker calls it when it is made; the first check would."""
    global _prepared
    if _prepared:
        return
    from .outline_kernel import is_cached
    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    from .compiled import sobel_magnitude_grid
    kernels = (polar_kernel.polar_wide, polar_kernel.polar_narrow, sobel_magnitude_grid)
    cached = all(is_cached(k) for k in kernels)
    t0 = time.perf_counter()
    if not cached:
        say("preparing the full search's polar check: compiling it once (a few seconds; cached afterwards) ...")
    u, v = np.meshgrid(np.arange(48.0), np.arange(48.0))
    disc = np.where(np.hypot(u - 24.0, v - 24.0) < 9.0, 200, 50).astype(np.uint8)
    _check(disc, np.array([[24.0, 24.0, 9.0]]), DetectorConfig())
    sobel_magnitude_grid(disc)          # hough_candidates' gradient
    _prepared = True
    if not cached:
        say(f"polar check ready ({time.perf_counter() - t0:.0f} s)")


@functools.cache
def _kernel_constants(limb_sigma: float) -> tuple:
    """The compiled check's read-only tables: per pass (wide: 32 directions, orders <= 3;
    narrow: 64, <= 4) the directions' cos and sin, the angular basis and the outline
    fit's basis (1, cos, sin, cos 2, sin 2); the limb model's angular basis (orders
    <= 6), its edge places, model bases and smooth profiles (as :func:`_limb_edges`)."""
    out = []
    for n_angles, order in ((32, 3), (64, 4)):
        theta = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
        fit_basis = np.stack([np.ones_like(theta), np.cos(theta), np.sin(theta), np.cos(2 * theta),
                              np.sin(2 * theta)], 1)
        out += [np.cos(theta), np.sin(theta), _angular_basis(n_angles, order).astype(np.float64), fit_basis]
    g, Q, smooth, _ = _limb_basis(tuple(np.round(np.arange(-4.0, 4.01, 0.5), 6)), round(limb_sigma, 3), 0.25, 64, 6)
    out += [_angular_basis(64, 6).astype(np.float64),
            np.ascontiguousarray(Q.transpose(1, 2, 0), np.float64).reshape(Q.shape[1], -1),   # (J, 3 G): 3 q + t
            g.astype(np.float64),
            smooth.astype(np.float64)]
    return tuple(out)


def _check(image: np.ndarray, c: np.ndarray, config: DetectorConfig) -> tuple[np.ndarray, np.ndarray]:
    """The compiled polar check of candidates c (M, 3) [px]: (u, v, r, rms, share, F) (N, 6)
    of the candidates that went through it all, and their F ratios as the ones that did."""
    cos_w, sin_w, B_w, basis_w, cos_n, sin_n, B_n, basis_n, B_limb, QJ, g, smooth = _kernel_constants(
        float(np.hypot(config.blur_px, _REMAP_SIGMA)))
    image = np.ascontiguousarray(image)
    t = np.linspace(0.4, 1.6, 36)
    first = np.empty((len(c), 4))
    polar_kernel.polar_wide(image, c, t, cos_w, sin_w, B_w, basis_w, first)
    F = first[:, 3]
    best = np.argsort(-F)[: 2 * config.polar_max_circles]
    best = best[F[best] >= config.polar_min_f]
    out = np.empty((len(best), 7))
    polar_kernel.polar_narrow(image, np.ascontiguousarray(first[best, :3]), t, cos_w, sin_w, B_w, basis_w,
                              config.r_min_px * 0.7, config.r_max_px * 1.3, cos_n, sin_n, B_n, basis_n,
                              B_limb, QJ, g, smooth, 0.25, out)
    return out[out[:, 6] > 0, :6]


def polar_circles(image: np.ndarray, camera, candidates: np.ndarray, config: DetectorConfig = DetectorConfig()
                  ) -> list[Circle]:
    """The circle candidates (M, 3: u, v, r [px], from :func:`hough_candidates`) that are
    outlines, each located to a fraction of a pixel (see :func:`polar_circles_reference`,
    the numpy statement of the same steps), compiled: about a tenth of the time, and
    without holding the interpreter (the two images of a pair in two threads at once)."""
    c = np.ascontiguousarray(np.asarray(candidates, np.float64).reshape(-1, 3))
    if len(c) == 0:
        return []
    prepare_polar()
    found = _check(image, c, config)
    u, v, r, rms, share, F = found.T
    top = np.argsort(-F)[: config.polar_max_circles]
    top = top[(F[top] >= config.polar_min_f) & (r[top] >= config.r_min_px * 0.7) & (r[top] <= config.r_max_px * 1.3)
              & (share[top] >= config.min_coverage)]
    return _circles(camera, u[top], v[top], r[top], rms[top], share[top], F[top], 64)


def _circles(camera, u, v, r, rms, share, F, n_angles: int) -> list[Circle]:
    """Circles of the outlines (u, v, r [px], the edges' RMS [px], the supporting share,
    the F ratio; (N,) each) that passed the check, duplicates merged."""
    if len(u) == 0:
        return []
    uv = np.column_stack([u, v])
    out = []
    for i, (uv_i, axis) in enumerate(zip(uv, camera.rays(uv))):          # the centre rays all at once
        n_edges = int(round(share[i] * n_angles))
        sigma = max(float(rms[i]), 0.05) * np.sqrt(2.0 / max(n_edges, 1)) / max(share[i], 0.3)
        out.append(Circle(uv=uv_i, radius_px=float(r[i]), axis=axis, alpha=float(r[i]) / camera.f_px,
                          sigma_px=float(sigma), rms_px=float(rms[i]), coverage=float(share[i]), n_edges=n_edges,
                          snr=float(np.sqrt(F[i]))))
    return merge_duplicates(out)
