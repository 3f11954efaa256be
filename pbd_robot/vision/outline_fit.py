"""The outline model fit: from a marker's expected outline to the measured one.

Each marker's image is fitted with a model of it: inside the known-size sphere's exact
silhouette (the cone of rays at angle alpha from the centre ray, whatever the
perspective and the lens distortion) a smooth shading profile in the sphere's surface
normal (Lambert under any directional light is linear in the normal; quadratic terms
take the ambient fall-off and broad highlights, one more the terminator, Lambert's clamp
at the light's direction found on the previous pass); outside, a background
plane; the whole blurred by the optics and the pixel's area. Nothing constrains the sign
of any contrast, so a bright disc on a dark background, a dark limb on a bright one and
a back-lit crescent are the same fit. The blur is analytic: across the outline the
silhouette becomes Phi(-s / sigma) (s: signed distance to the outline [px]) and the
normal's steep rise at the limb, sqrt(1 - rho^2) ~ sqrt(-2 s / r), becomes
sqrt(sigma / r) h(s / sigma) sqrt(1 + rho), with h the Gaussian blur of sqrt(-t)+
(tabulated once). For a given outline the model is linear in its 12 intensity
coefficients (weighted least squares); the outline (centre ray, and the size when it is
free) follows by Gauss-Newton with variable projection, under Tukey weights that drop
what the model does not describe (a sharp highlight, the rod carrying the sphere, a
neighbour, an occluder); saturated pixels are left out. All markers of an image are
fitted together, as flat arrays: no per-pixel Python.

The terminator needs the light's direction. Taken from the linear terms of the fit, it
can be 20-30 degrees off where little of the sphere is lit (back light) or the limb is
as bright as the background, and the outline then moves up to 0.4 px to make up for it
(a depth bias of 0.3-0.4 mm on the rig). So the fit runs twice from the same start
(``DetectorConfig.fit_light``; about three times the CPU time of one fit):
once so, once with the direction fitted by Gauss-Newton on the first passes (the
outline held, :func:`_fit_light`); the second is kept where both converge within half a
pixel of each other (further apart, the fitted direction took up an offset of the
outline instead: a start a pixel or more off, background texture).

The light does not change between frames. A fit returns each marker's light (camera
frame, ``MarkerFit.light``) when it determines it to within 2.5 degrees and the
marker stands 5 noise sigmas out of the background (disc or limb), and the next
fit of that marker given it (the tracker passes it on with the previous pose) runs
once, the terminator held at it, and returns it one Gauss-Newton step further from its
converged outline; frame by frame the two settle together. Where the light is less
certain (dim light, noise) it is not passed on and the marker is fitted twice again.

A marker moving during the exposure is a streak: when the job gives how far its centre
ray turns over the exposure, the blur across the outline at each pixel widens by that
streak's component along the pixel's direction from the centre (a box of length L as a
Gaussian of its variance L^2 / 12); without it a streak's limbs, lit unequally, pulled
the centre along the motion by up to a fifth of the streak.

The rings of pixels read around each expected outline are gathered by
:class:`~pbd_robot.vision.outline_rings.Crops`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from .detect import Circle, DetectorConfig
from .outline_rings import Crops

_N_SHADE, _N_BG = 9, 3
_SQRT_2PI = math.sqrt(2.0 * math.pi)
_PIXEL_SIGMA = 0.29    # a pixel's area as a Gaussian footprint (a 1-px box has sigma 0.29) [px]
#: means of the shading basis (1, q1, q2, nz, rho^2, q1^2 - q2^2, q1 q2, q1 nz, q2 nz) over
#: the disc and around the limb (rho = 0.9): contrast figures from the coefficients
_DISC_MEAN = np.array([1.0, 0, 0, 2.0 / 3.0, 0.5, 0, 0, 0, 0])
_LIMB_MEAN = np.array([1.0, 0, 0, np.sqrt(1 - 0.81), 0.81, 0, 0, 0, 0])


_LIMB_T0, _LIMB_DT, _LIMB_N = -80.0, 0.01, 8801
_LIMB_CONV_T0 = -12.0     # the table is the numerical convolution above this, the asymptote below


def _limb_far(tf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, h') deep inside the outline, at t = -tf (tf >= 12): the asymptote of h."""
    return np.sqrt(tf) * (1.0 - 1.0 / (8.0 * tf * tf)), -0.5 / np.sqrt(tf)


def _limb_table() -> tuple[np.ndarray, np.ndarray]:
    """h(t) = (sqrt(-t)+ * unit Gaussian)(t) and h'(t) tabulated on t in [-80, 8], step
    0.01 (by numerical convolution from t = -12 on, by its asymptote below)."""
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
    return ht, dht


_LIMB_H, _LIMB_DH = (x.astype(np.float32) for x in _limb_table())
_LIMB_H_STEP, _LIMB_DH_STEP = np.diff(_LIMB_H, append=_LIMB_H[-1]), np.diff(_LIMB_DH, append=_LIMB_DH[-1])
#: the blurred silhouette Phi(-t) on the same grid (interpolated to ~3e-6; 1 and 0 beyond its ends)
_EDGE = ndtr(-(_LIMB_T0 + _LIMB_DT * np.arange(_LIMB_N))).astype(np.float32)
_EDGE_STEP = np.diff(_EDGE, append=_EDGE[-1])


def _limb(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi(-t), h(t), h'(t)): the blurred silhouette, the blurred sqrt(-t)+ and its
    slope, interpolated in their tables (one index for the three); h asymptotic below."""
    x = (t - _LIMB_T0) * (1.0 / _LIMB_DT)
    np.clip(x, 0.0, _LIMB_N - 1.0001, out=x)
    w, i = np.modf(x)
    i = i.astype(np.intp)
    C = _EDGE[i] + w * _EDGE_STEP[i]
    h = _LIMB_H[i] + w * _LIMB_H_STEP[i]
    dh = _LIMB_DH[i] + w * _LIMB_DH_STEP[i]
    if t.min() < _LIMB_T0:
        far = t < _LIMB_T0
        h[far], dh[far] = _limb_far(-t[far])
    return C, h, dh


@dataclass(frozen=True)
class MarkerFit:
    """The model fit of one expected marker (see :func:`measure_markers`).

    circle : the outline (None when the fit was rejected, see ``reason``)
    snr : how much better the sphere model explains the crop than the background alone,
        as an amplitude in noise sigmas (square root of the drop of chi-square)
    contrast : mean of the disc minus the background [noise sigmas], signed
    limb_contrast : the disc near its limb (rho = 0.9) minus the background [noise sigmas]
    saturated : share of the disc's pixels at 255
    light : (3,) unit direction towards the light at this marker (camera frame) for the
        terminator of the next fit of it: a fit given it holds it and returns it updated
        by one Gauss-Newton step (see :func:`measure_markers_many`); None when this fit
        did not determine it to within 2.5 degrees or the marker is fainter than 5 noise
        sigmas
    """

    circle: Circle | None
    snr: float
    contrast: float
    limb_contrast: float
    saturated: float
    reason: str = ""
    light: np.ndarray | None = None


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _tangent_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) each, orthogonal to the unit rays a (K, 3) and to each other."""
    x, y, z = a[:, 0], a[:, 1], a[:, 2]
    o = np.zeros_like(x)
    # a x (1, 0, 0) where a is far from the x axis, else a x (0, 1, 0)
    e1 = _unit(np.where((np.abs(x) < 0.9)[:, None], np.stack([o, z, -y], axis=1), np.stack([-z, o, x], axis=1)))
    u, v, w = e1[:, 0], e1[:, 1], e1[:, 2]
    return e1, np.stack([y * w - z * v, z * u - x * w, x * v - y * u], axis=1)


def _light_in_camera(lam: np.ndarray, e1: np.ndarray, e2: np.ndarray, ax: np.ndarray) -> np.ndarray:
    """A light direction (K, 3) from the basis of (q1, q2, nz) (the surface normal's
    components along e1, e2 and towards the camera, -ax) into the camera frame."""
    return lam[:, :1] * e1 + lam[:, 1:2] * e2 - lam[:, 2:3] * ax


def _light_in_basis(light: np.ndarray, e1: np.ndarray, e2: np.ndarray, ax: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_light_in_camera`."""
    return np.stack([(light * e1).sum(axis=1), (light * e2).sum(axis=1), -(light * ax).sum(axis=1)], axis=1)


def measure_markers(image: np.ndarray, camera, axes: np.ndarray, alphas: np.ndarray, noise: float,
                    config: DetectorConfig = DetectorConfig(), fit_size: bool = False, coarse: bool = False,
                    gate_px: float | None = None, strips: np.ndarray | None = None,
                    lights: np.ndarray | None = None) -> list[MarkerFit]:
    """Fit the outline model (see above) to each expected marker of a grey uint8 image:
    the per-image measurement of the tracker, from expected outlines to measured ones.

    axes : (K, 3) expected centre rays (camera frame); alphas : (K,) expected outline
        half-angles [rad] (arcsin of the sphere's radius over its distance)
    noise : the image's noise sigma [grey levels] (:func:`estimate_noise`); the
        acceptance thresholds are in units of it
    fit_size : also fit alpha (a candidate of unknown distance); else it stays as given
    coarse : the expected outlines may be a few pixels off (a coarse pose, a candidate):
        read twice as far around them and start with a blurred pass
    gate_px : a fit ending further than this from where it started is rejected [px]
        (default: the margin read around the outline)
    strips : (K, 3) optional per marker (unit image direction dx, dy, half-width [px]):
        pixels from the centre along that direction within the half-width are left out
        (the rod that carries the sphere; half-width 0: none)
    lights : (K, 3) optional per marker the light's direction of a previous fit of it
        (``MarkerFit.light``; NaN rows: unknown): held, the outline fitted once
    camera : a :class:`~pbd_robot.vision.camera.RayLookup` (``f_px``, ``project``, ``grid()``)
    Only the pixels within a ring around each expected outline are read.
    """
    return measure_markers_many([(image, camera, axes, alphas, noise, strips, None, lights)], config, fit_size, coarse,
                                gate_px)[0]


def measure_markers_many(jobs: list, config: DetectorConfig = DetectorConfig(), fit_size: bool = False,
                         coarse: bool = False, gate_px: float | None = None) -> list[list[MarkerFit]]:
    """:func:`measure_markers` of several images at once (one set of array operations for
    all their markers): ``jobs`` = [(image, camera, axes, alphas, noise[, strips[, turns[, lights]]]), ...]
    with ``turns`` (K, 3) how far each centre ray turns over the exposure (the unit ray's
    change, camera frame; zeros: no motion blur) and ``lights`` (K, 3) each marker's
    light direction from its previous fit (``MarkerFit.light``, camera frame; NaN rows:
    unknown); a list of fits per job.

    A marker whose light is given is fitted once, the terminator held at that light, and
    its fit returns the light one Gauss-Newton step further (the outline held where this
    fit put it): the light does not change between frames, so frame by frame the two
    settle together, as the outline and the light do over the passes of the fit that
    finds both. The others are fitted twice (``DetectorConfig.fit_light``, see above)."""
    prepared, f_all, ax_all, al_all, uv_all, noise_all, sizes, turns_all, light_all = [], [], [], [], [], [], [], [], []
    widen = 2.0 if coarse else 1.0
    for job in jobs:
        image, camera, axes, alphas, noise = job[:5]
        strips = job[5] if len(job) > 5 and job[5] is not None else np.zeros((len(axes), 3))
        axes = _unit(np.asarray(axes, np.float64).reshape(-1, 3))
        alphas = np.asarray(alphas, np.float64).reshape(-1)
        f = camera.f_px
        uv = camera.project(axes / axes[:, 2:3]) if len(axes) else np.zeros((0, 2))
        r = alphas * f
        margin = widen * np.maximum(config.fit_margin_px, config.fit_margin_rel * r)
        inner = np.maximum(0.0, r - widen * np.maximum(config.fit_inside_px, config.fit_inside_rel * r))
        prepared.append((image, camera.grid(), uv, r + margin, inner, r > config.fit_sparse_radius_px,
                         np.asarray(strips, float).reshape(-1, 3)))
        f_all.append(np.full(len(axes), f))
        ax_all.append(axes)
        turns_all.append(np.zeros((len(axes), 3)) if len(job) < 7 or job[6] is None
                         else np.asarray(job[6], np.float64).reshape(-1, 3))
        light_all.append(np.full((len(axes), 3), np.nan) if len(job) < 8 or job[7] is None
                         else np.asarray(job[7], np.float64).reshape(-1, 3))
        al_all.append(alphas)
        uv_all.append(uv)
        noise_all.append(np.full(len(axes), max(float(noise), 0.3)))
        sizes.append(len(axes))
    K = sum(sizes)
    if K == 0:
        return [[] for _ in jobs]
    crops = Crops(prepared, config.fit_coarse_blur_px if coarse else 0.0)
    cameras = [j[1] for j in jobs]
    per_marker = (np.repeat(np.arange(len(jobs)), sizes), np.concatenate(ax_all), np.concatenate(al_all),
                  np.concatenate(uv_all), np.concatenate(f_all), np.concatenate(noise_all), np.concatenate(turns_all))
    lights = np.concatenate(light_all)
    held = np.all(np.isfinite(lights), axis=1)
    fits: list = [None] * K

    def fit(rows, **kw):
        cam_of, axes, alphas, uv0, f, noise, turns = (x[rows] for x in per_marker)
        return _fit(crops.take(rows) if len(rows) < K else crops, cameras, cam_of, axes, alphas, uv0, f, noise,
                    config, fit_size, coarse, gate_px, widen, turns, **kw)
    rows = np.nonzero(held)[0]
    if len(rows):
        for k, a in zip(rows, fit(rows, light=lights[rows])[0]):
            fits[k] = a
    rows = np.nonzero(~held)[0]
    if len(rows):
        plain, ok, uv_a = fit(rows)
        # the same fit with the light's direction fitted (see _fit_light), kept where both
        # converge and end within a fraction of a pixel of each other: further apart, the
        # light took up an offset of the outline (a start a pixel or more off, texture)
        if config.fit_light:
            lit, ok_l, uv_l = fit(rows, fit_light=True)
            agree = ok & ok_l & (np.hypot(*(uv_l - uv_a).T) < _LIGHT_AGREE_PX)
            plain = [b if use else a for a, b, use in zip(plain, lit, agree)]
        for k, a in zip(rows, plain):
            fits[k] = a
    out, i = [], 0
    for n in sizes:
        out.append(fits[i:i + n])
        i += n
    return out


def _project_all(cameras, cam_of, axes):
    uv = np.zeros((len(axes), 2))
    for c, cam in enumerate(cameras):
        sel = cam_of == c
        if sel.any():
            uv[sel] = cam.project(axes[sel] / axes[sel, 2:3])
    return uv


_LIGHT_STEPS = 7          # Gauss-Newton steps of the light's direction per pass that fits it
#: a fit's light is passed on to the next fit of the marker (MarkerFit.light) only when
#: the fit determines it this well (the larger axis of its uncertainty [rad]) and the
#: marker (disc or limb) stands this far out of the noise [noise sigmas]: in dim light
#: (2-45 degrees) a light held from frame to frame keeps its error and biased the tool's
#: depth by up to 0.15 mm more than fitting it anew (twice) in every frame
_LIGHT_CARRY_RAD = np.deg2rad(2.5)
_LIGHT_CARRY_CONTRAST = 5.0
_LIGHT_AGREE_PX = 0.5     # the fit with the light fitted is kept when it ends this close to the other [px]


def _fit_light(A, C, q1, q2, nz, d, wts, coef, noise, steps=_LIGHT_STEPS):
    """The light's direction per marker, (K, 3) unit, in the basis of (q1, q2, nz) (the
    surface normal's components along e1, e2 and towards the camera): Gauss-Newton on
    the model's residual with the outline held (A: the model's columns, the last, the
    terminator's, is overwritten; C the silhouette), from the linear terms of a fit
    without the quadratic terms, itself from the linear terms of the previous pass's
    coefficients ``coef`` (zeros on the first pass: no terminator).

    Taking l from the linear terms of the full fit (a fixed point) is not enough: where
    the sphere is in shadow the model is flat for whatever direction the terminator's
    term has (the linear terms cancel it there), so only the lit part pulls l, and the
    quadratic terms absorb part of that. In back light (a thin lit crescent) that left l
    20-30 degrees off (noise-free renders), and with a limb as bright as the background
    (dim light, frontal light on a bright background) the outline moved 0.1-0.4 px to
    make up for it, towards the side the light comes from."""
    K, NB = A.shape[0], A.shape[1]
    A12 = A[:, :NB - 1]
    Aw = A12 * wts[:, None, :]
    N0 = (Aw @ A12.transpose(0, 2, 1)).astype(np.float64)
    b0 = (Aw @ d[..., None]).astype(np.float64)[..., 0]
    N = np.empty((K, NB, NB))
    N[:, :NB - 1, :NB - 1] = N0
    b = np.empty((K, NB))
    b[:, :NB - 1] = b0

    def normal(lam):
        l32 = lam.astype(np.float32)
        g = l32[:, :1] * q1 + l32[:, 1:2] * q2 + l32[:, 2:3] * nz
        A[:, NB - 1] = C * np.minimum(g, 0.0)
        aw = A[:, NB - 1] * wts
        N[:, :NB - 1, NB - 1] = N[:, NB - 1, :NB - 1] = (A12 @ aw[..., None])[..., 0]
        N[:, NB - 1, NB - 1] = (aw * A[:, NB - 1]).sum(axis=1)
        b[:, NB - 1] = (aw * d).sum(axis=1)
        return g, N + np.eye(NB) * (1e-6 * np.trace(N, axis1=1, axis2=2) / NB + 1e-9)[:, None, None]

    def unit_or_camera(x):
        norm = np.linalg.norm(x, axis=1, keepdims=True)
        return np.where(norm > 1e-9, x / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0])
    # the start: l from the linear terms of the previous pass's fit (none on the first),
    # then once more from a fit without the quadratic terms
    lam = np.asarray(coef, np.float64)[:, 1:4]
    lam = np.where(np.linalg.norm(lam, axis=1, keepdims=True) > 1e-9, unit_or_camera(lam), 0.0)
    g, Nreg = normal(lam)
    sel = [0, 1, 2, 3, 9, 10, 11, 12]
    lam = unit_or_camera(np.linalg.solve(Nreg[:, sel][:, :, sel], b[:, sel, None])[:, 1:4, 0])
    for _ in range(steps):
        g, Nreg = normal(lam)
        coef = np.linalg.solve(Nreg, b[..., None])[..., 0]
        f1, f2 = (x.astype(np.float32) for x in _tangent_basis(lam))
        lit = (coef[:, NB - 1:].astype(np.float32) * C) * (g < 0)
        J = np.stack([lit * (fi[:, :1] * q1 + fi[:, 1:2] * q2 + fi[:, 2:3] * nz) for fi in (f1, f2)], axis=1)
        Jw = J * wts[:, None, :]
        # variable projection, as for the outline, in the normal equations: with M = A W J',
        # the projected J'WJ is J'WJ - M' N^-1 M, and J'We (e, the residual, is orthogonal
        # to A) is J'Wd - M' coef
        M = (A @ Jw.transpose(0, 2, 1)).astype(np.float64)                 # (K, 13, 2)
        NJ = (Jw @ J.transpose(0, 2, 1)).astype(np.float64) - M.transpose(0, 2, 1) @ np.linalg.solve(Nreg, M)
        NJ += np.eye(2) * (noise ** 2)[:, None, None]
        rhs = (Jw @ d[..., None]).astype(np.float64)[..., 0] - (M.transpose(0, 2, 1) @ coef[..., None])[..., 0]
        step = np.linalg.solve(NJ, rhs[..., None])[..., 0]
        step *= np.minimum(1.0, 0.25 / np.maximum(np.linalg.norm(step, axis=1), 1e-12))[:, None]
        lam = _unit(lam + step[:, :1] * f1 + step[:, 1:] * f2)
        if np.abs(step).max() < 0.002:       # [rad]
            break
    return lam.astype(np.float32)


def _light_step(Aw, Ninv, c, C, q1, q2, nz, g, e, wts, lam, noise, scale):
    """One Gauss-Newton step of the light's direction ``lam`` (K, 3) (basis of (q1, q2,
    nz)) on the residual ``e`` of a pass of :func:`_fit`, the outline held: the step of
    :func:`_fit_light` from the model that pass built (Aw: its columns weighted, Ninv: its
    normal matrix's inverse, c: its coefficients, g: n.l; scale: the residual's sigma). Returns
    the new direction (K, 3) and the direction's uncertainty (K,) [rad] (the larger
    axis of its covariance)."""
    f1, f2 = (x.astype(np.float32) for x in _tangent_basis(lam.astype(np.float64)))
    lit = (c[:, _N_SHADE + _N_BG:] * C) * (g < 0)
    J = np.stack([lit * (fi[:, :1] * q1 + fi[:, 1:2] * q2 + fi[:, 2:3] * nz) for fi in (f1, f2)], axis=1)
    Jw = J * wts[:, None, :]
    M = (Aw @ J.transpose(0, 2, 1)).astype(np.float64)                     # (K, 13, 2)
    NJ = (Jw @ J.transpose(0, 2, 1)).astype(np.float64) - M.transpose(0, 2, 1) @ (Ninv @ M)
    NJ += np.eye(2) * (noise ** 2)[:, None, None]
    step = np.linalg.solve(NJ, (Jw @ e[..., None]).astype(np.float64))[..., 0]
    step *= np.minimum(1.0, 0.25 / np.maximum(np.linalg.norm(step, axis=1), 1e-12))[:, None]
    sigma = scale / np.sqrt(np.maximum(np.linalg.eigvalsh(NJ)[:, 0], 1e-30))
    return _unit(lam + step[:, :1] * f1 + step[:, 1:] * f2), sigma


def _fit(crops, cameras, cam_of, axes, alphas, uv, f, noise, config, fit_size, coarse, gate_px, widen, turns=None,
         fit_light=False, light=None):
    K, n_all = crops.d.shape
    axes, alphas = axes.copy(), alphas.copy()
    r_all = alphas * f
    blurred_motion = turns is not None and bool(np.any(turns))
    uv0 = uv.copy()
    margin = widen * np.maximum(config.fit_margin_px, config.fit_margin_rel * r_all)
    gate = margin if gate_px is None else np.full(K, float(gate_px))
    wts_all = crops.valid.copy()
    done = crops.count < 12
    nparam = 3 if fit_size else 2
    NB = _N_SHADE + _N_BG + 1
    NJ_all = np.tile(np.eye(nparam), (K, 1, 1))
    coef_all = np.zeros((K, NB))
    lam_all = np.zeros((K, 3))
    light_all = np.full((K, 3), np.nan)         # the light for the next fit (camera frame)
    light_sigma = np.full(K, np.inf)            # its uncertainty [rad]
    scale_all = noise.copy()
    sig0 = float(np.hypot(config.blur_px, _PIXEL_SIGMA))
    extra = config.fit_coarse_blur_px if coarse else 0.0
    passes = ([extra] if extra > 0 else []) + [0.0] * config.fit_iterations
    reweight = {0, 1} if extra <= 0 else {0, 1, 2}
    e_all = np.zeros((K, n_all), np.float32)
    s_all = np.zeros((K, n_all), np.float32)
    step_all = np.zeros((K, nparam))
    damp = np.ones(K)
    eye_nb = np.eye(NB)
    for it, blur_extra in enumerate(passes):
        # only the markers still moving, and only as many pixel columns as they have
        ia = np.nonzero(~done)[0]
        if len(ia) == 0:
            break
        n = int(crops.count[ia].max())
        rows = slice(None) if len(ia) == K else ia       # all: views, not copies
        U = crops.U[rows, :, :n]
        d = (crops.d_blurred if blur_extra > 0 else crops.d)[rows, :n]
        valid, wts, coef, lam = crops.valid[rows, :n], wts_all[rows, :n], coef_all[rows], lam_all[rows]
        noise_a = noise[rows]
        ax, alphas_a, r = axes[rows], alphas[rows], r_all[rows].copy()
        sigma = float(np.hypot(sig0, blur_extra))
        e1, e2 = _tangent_basis(ax)
        # the per-pixel work in single precision (a pixel's place to ~1e-4 px)
        fk = f[ia, None].astype(np.float32)
        p = np.stack([e1, e2, ax], axis=1).astype(np.float32) @ U   # (K, 3, n)
        p1, p2, p3 = p[:, 0], p[:, 1], p[:, 2]
        sin_t = np.sqrt(p1 * p1 + p2 * p2)
        theta = np.arctan2(sin_t, p3)
        sig = sigma
        if blurred_motion:
            # motion blur: the streak's length along this pixel's direction from the centre [px]
            tk = turns[ia]
            along = (p1 * (tk * e1).sum(axis=1, keepdims=True).astype(np.float32)
                     + p2 * (tk * e2).sum(axis=1, keepdims=True).astype(np.float32)) / np.maximum(sin_t, 1e-12) * fk
            sig = np.sqrt(sigma * sigma + along * along / 12.0)
        al = alphas_a[:, None].astype(np.float32)
        rk = r[:, None].astype(np.float32)
        s = (theta - al) * fk                                       # signed distance to the outline [px]
        t = s / sig
        C, h, dh = _limb(t)
        dC = np.exp(-0.5 * t * t) * (-1.0 / (_SQRT_2PI * sig))
        sa = np.sin(al)
        inv_sa = 1.0 / sa
        dxy = p[:, :2] * inv_sa[:, :, None]       # the background plane's coordinates (outline radii)
        rho_raw = sin_t * inv_sa
        inside = rho_raw < 1.0
        rho = np.minimum(rho_raw, 1.0)
        inv = 1.0 / np.maximum(rho_raw, 1.0)     # outside the outline q is held at its value on the outline
        # the model's functions of the place: (1, q1, q2, rho^2, q1^2 - q2^2, q1 q2, the
        # terminator's min(0, n.l)) inside, times the silhouette; (1, dx, dy) outside
        basis = np.empty((len(ia), 10, n), np.float32)
        basis[:, 0] = 1.0
        basis[:, 7] = 1.0
        q = np.multiply(dxy, inv[:, None], out=basis[:, 1:3])
        q1, q2 = q[:, 0], q[:, 1]
        np.multiply(rho, rho, out=basis[:, 3])
        np.subtract(q1 * q1, q2 * q2, out=basis[:, 4])
        np.multiply(q1, q2, out=basis[:, 5])
        basis[:, 8:10] = dxy
        rootr = np.sqrt(sig / rk)
        root1 = np.sqrt(1.0 + rho)
        nz = rootr * root1 * h
        out = 1.0 - C
        # A's columns: C (1, q1, q2), nz, C (rho^2, q1^2 - q2^2, q1 q2), nz (q1, q2), (1 - C) (1, dx, dy), C min(0, n.l)
        A = np.empty((len(ia), NB, n), np.float32)                  # (K, 13, n)
        np.multiply(C[:, None], basis[:, 0:3], out=A[:, 0:3])
        A[:, 3] = nz
        np.multiply(C[:, None], basis[:, 3:6], out=A[:, 4:7])
        np.multiply(nz[:, None], q, out=A[:, 7:9])
        np.multiply(out[:, None], basis[:, 7:10], out=A[:, 9:12])
        # the terminator: Lambert's clamp max(0, n.l) = n.l - min(0, n.l), the light's
        # direction l from the linear terms of the previous pass or (fit_light) fitted,
        # the outline held (see _fit_light), on the first passes; then held like the
        # weights: the model must stay put to converge
        if light is not None:
            lam = _light_in_basis(light[ia], e1, e2, ax).astype(np.float32)
        elif it <= max(reweight):
            if fit_light:
                lam = _fit_light(A, C, q1, q2, nz, d, wts, coef, noise_a)
            else:
                lam = (coef[:, 1:4] / np.maximum(np.linalg.norm(coef[:, 1:4], axis=1, keepdims=True), 1e-9)).astype(np.float32)
        g = (lam[:, None, :2] @ q)[:, 0] + lam[:, 2:3] * nz
        shadow = np.minimum(g, 0.0, out=basis[:, 6])
        np.multiply(C, shadow, out=A[:, 12])
        Aw = A * wts[:, None, :]
        Nm = (Aw @ A.transpose(0, 2, 1)).astype(np.float64)
        Nm += eye_nb * (1e-6 * np.trace(Nm, axis1=1, axis2=2) / NB + 1e-9)[:, None, None]
        Ninv = np.linalg.inv(Nm)
        coef = (Ninv @ (Aw @ d[..., None]).astype(np.float64))[..., 0]
        c = coef.astype(np.float32)
        e = d - (c[:, None, :] @ A)[:, 0, :]
        if light is None:
            light_all[ia] = _light_in_camera(lam, e1, e2, ax)
        wts_pass, ax_pass = wts, ax
        # d(model)/d(parameter) per pixel: the chain through s, q1, q2 and rho for a tangent
        # turn of the axis by delta_1, delta_2 (and alpha, when free): the model's jump
        # across the outline (inside minus outside, times dC), its slope in nz and in q
        cs = (np.concatenate([c[:, [0, 1, 2, 4, 5, 6, 12]], -c[:, 9:12]], axis=1)[:, None, :] @ basis)[:, 0]
        in_shadow = (g < 0) * (c[:, 12:13] * C)                         # times dg
        cn = (c[:, None, [3, 7, 8]] @ basis[:, 0:3])[:, 0]              # times d nz
        sin_safe = np.maximum(sin_t, 1e-9)
        dnz_ds = rootr * root1 * dh / sig
        dnz_drho = rootr * h * 0.5 / root1
        mask = inside.astype(np.float32)
        # A tangent turn delta_i of the axis moves a pixel's signed distance by
        # ds = -f u_i (u: the unit direction of the pixel from the centre), its rho by
        # -u_i w and its q_i by -w (w = p3 / sin(alpha) inside the outline, 0 outside);
        # the derivative of the model is then -(u_i B + w S_i), B and S_i gathered below.
        w = p3 * inv_sa * mask
        dnz = dnz_ds * fk + dnz_drho * w                             # -d nz / (u_i d delta_i)
        B = cs * dC * fk + (cn + in_shadow * lam[:, 2:3]) * dnz + C * (2 * c[:, 4:5]) * rho * w
        # S_i = d(model)/d q_i: C (c1 + 2 c5 q1 + c6 q2, c2 + c6 q1 - 2 c5 q2) + nz (c7, c8) + in_shadow l_i
        dq = np.stack([c[:, [1, 5, 6]] * np.float32([1, 2, 1]), c[:, [2, 6, 5]] * np.float32([1, 1, -2])], axis=1)
        S = C[:, None] * (dq @ basis[:, 0:3]) + nz[:, None] * c[:, 7:9, None] + in_shadow[:, None] * lam[:, :2, None]
        J = -(p[:, :2] / sin_safe[:, None] * B[:, None] + w[:, None] * S)
        if fit_size:
            cc = [c[:, j:j + 1] for j in range(NB)]
            ca = np.cos(al)
            dq1, dq2 = -q1 * ca / sa * mask, -q2 * ca / sa * mask
            drho = -rho * ca / sa * mask
            dnz_a = -dnz_ds * fk + dnz_drho * drho - 0.5 * nz / al
            size = (-cs * dC * fk + cn * dnz_a
                    + C * (cc[1] * dq1 + cc[2] * dq2 + cc[4] * 2 * rho * drho
                           + cc[5] * 2 * (q1 * dq1 - q2 * dq2) + cc[6] * (dq1 * q2 + q1 * dq2))
                    + nz * (cc[7] * dq1 + cc[8] * dq2)
                    + in_shadow * (lam[:, :1] * dq1 + lam[:, 1:2] * dq2 + lam[:, 2:3] * dnz_a))
            J = np.concatenate([J, size[:, None]], axis=1)
        J = J.astype(np.float32, copy=False)                        # (K, nparam, n)
        # variable projection: only what the intensity coefficients cannot absorb moves the outline
        J = J - (Ninv @ (Aw @ J.transpose(0, 2, 1)).astype(np.float64)).astype(np.float32).transpose(0, 2, 1) @ A
        Jw = J * wts[:, None, :]
        NJ = (Jw @ J.transpose(0, 2, 1)).astype(np.float64) + 1e-12 * np.eye(nparam)
        step = np.linalg.solve(NJ, (Jw @ e[..., None]).astype(np.float64))[..., 0]
        scale = np.sqrt((wts * e * e).sum(axis=1) / np.maximum(wts.sum(axis=1), 1.0))
        scale = np.maximum(scale, 0.5 * noise_a * (sig0 / sigma))
        scale_pass = scale
        if it in reweight:      # Tukey weights; reweighting on every pass would make the centre oscillate
            tukey = 4.685 * scale[:, None]
            wts = valid * np.where(np.abs(e) < tukey, (1.0 - (e / tukey) ** 2) ** 2, 0.0).astype(np.float32)
        # the step: turn the axis, change the size; at most 0.3 radii at once
        step_px = np.linalg.norm(step[:, :2], axis=1) * fk[:, 0]
        step *= np.minimum(1.0, 0.3 * r / np.maximum(step_px, 1e-12))[:, None]
        if it > max(reweight):
            # a step back against the previous one: the fit straddles a kink of the model
            # (the clamp at the outline, the terminator); halve its steps from then on
            damp[ia] *= np.where((step * step_all[ia]).sum(axis=1) < 0, 0.5, 1.0)
            step *= damp[ia, None]
        ax = _unit(ax + step[:, :1] * e1 + step[:, 1:2] * e2)
        if fit_size:
            alphas_a = np.clip(alphas_a + step[:, 2], 1e-4, 0.5)
            r_all[ia] = alphas_a * fk[:, 0]
            alphas[ia] = alphas_a
        axes[ia] = ax
        coef_all[ia], lam_all[ia], scale_all[ia], NJ_all[ia], step_all[ia] = coef, lam, scale, NJ, step
        wts_all[ia, :n], e_all[ia, :n], s_all[ia, :n] = wts, e, s
        if blur_extra <= 0 and it >= max(reweight):
            done[ia] |= np.abs(step).max(axis=1) * fk[:, 0] < config.fit_tol_px
        if blur_extra <= 0:
            # on each marker's last pass: how well the light is known; a held light one step further
            j = np.nonzero(done[ia] | (it == len(passes) - 1))[0]
            if len(j):
                new, light_sigma[ia[j]] = _light_step(Aw[j], Ninv[j], c[j], C[j], q1[j], q2[j], nz[j], g[j], e[j],
                                                      wts_pass[j], lam[j], noise_a[j], scale_pass[j])
                if light is not None:
                    light_all[ia[j]] = _light_in_camera(new, e1[j], e2[j], ax_pass[j])
    # a fit still creeping by less than a few tolerances at the end is kept (noise can
    # keep a pass's step above the tolerance, not the outline's place)
    step, wts, e, s, coef, scale, NJ, r = step_all, wts_all, e_all, s_all, coef_all, scale_all, NJ_all, r_all
    uv = _project_all(cameras, cam_of, axes)
    converged = (done | (np.abs(step).max(axis=1) * f < 5 * config.fit_tol_px)) & (crops.count >= 12)
    # the background alone (a plane over the crop), against the sphere model: the signal
    d = crops.d
    inv_r = (1.0 / r[:, None]).astype(np.float32)
    dx, dy = (crops.x - uv[:, :1].astype(np.float32)) * inv_r, (crops.y - uv[:, 1:].astype(np.float32)) * inv_r
    ssr_model = (wts * e * e).sum(axis=1)
    P = np.stack([np.ones_like(dx), dx, dy], axis=1)                     # (K, 3, n)
    Pw = P * wts[:, None, :]
    cb = np.linalg.solve((Pw @ P.transpose(0, 2, 1)).astype(np.float64) + 1e-9 * np.eye(3),
                         (Pw @ d[..., None]).astype(np.float64)).astype(np.float32)
    eb = d - (cb.transpose(0, 2, 1) @ P)[:, 0, :]
    ssr_bg = (wts * eb * eb).sum(axis=1)
    snr = np.sqrt(np.maximum(ssr_bg - ssr_model, 0.0)) / np.maximum(scale, 1e-6)
    contrast = (coef[:, :_N_SHADE] @ _DISC_MEAN - coef[:, 9]) / noise
    limb = (coef[:, :_N_SHADE] @ _LIMB_MEAN - coef[:, 9]) / noise
    disc = (s < 0) & crops.present
    saturated = (crops.saturated & disc).sum(axis=1) / np.maximum(disc.sum(axis=1), 1)
    band = (np.abs(s) < 1.5) & crops.present
    coverage = (wts * band).sum(axis=1) / np.maximum(band.sum(axis=1), 1)
    cov_c = np.linalg.inv(NJ)[:, :2, :2] * (scale ** 2)[:, None, None]
    sigma_px = np.sqrt(np.maximum(0.5 * np.trace(cov_c, axis1=1, axis2=2), 1e-12)) * f
    moved = np.hypot(*(uv - uv0).T)
    carry = ((np.linalg.norm(np.nan_to_num(light_all), axis=1) > 0.5) & (light_sigma < _LIGHT_CARRY_RAD)
             & (np.maximum(np.abs(contrast), np.abs(limb)) >= _LIGHT_CARRY_CONTRAST))
    out = []
    for k in range(K):
        reason = ""
        if crops.count[k] < 12:
            reason = "outside the image"
        elif not converged[k]:
            reason = "the fit did not converge"
        elif moved[k] > gate[k]:
            reason = f"the outline is {moved[k]:.1f} px from where it was expected"
        elif not config.r_min_px * 0.7 <= r[k] <= config.r_max_px * 1.3:
            reason = f"outline radius {r[k]:.1f} px out of range"
        elif snr[k] < config.min_snr:
            reason = f"too faint (signal {snr[k]:.1f} x noise)"
        elif coverage[k] < config.min_coverage:
            reason = f"only {coverage[k] * 100:.0f} % of the outline fits"
        circle = None
        if not reason:
            circle = Circle(uv=uv[k].copy(), radius_px=float(r[k]), axis=axes[k].copy(), alpha=float(alphas[k]),
                            sigma_px=float(sigma_px[k]), rms_px=float(scale[k] / noise[k]), coverage=float(coverage[k]),
                            n_edges=int(band[k].sum()), snr=float(snr[k]), contrast=float(contrast[k]),
                            limb_contrast=float(limb[k]), saturated=float(saturated[k]))
        out.append(MarkerFit(circle, float(snr[k]), float(contrast[k]), float(limb[k]), float(saturated[k]), reason,
                             _unit(light_all[k]) if carry[k] else None))
    return out, converged, uv
