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
neighbour, an occluder); saturated pixels are left out. All markers of both images are
fitted in one call of the compiled fit (:mod:`~pbd_robot.vision.outline_kernel`), each
marker on its own ring of pixels, stopping on its own convergence.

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

import sys
import time
from dataclasses import dataclass

import numpy as np

from .detect import Circle, DetectorConfig
from .outline_kernel import HELD, LIT, PLAIN, fit_markers, is_cached, limb_table, warm_up
from .outline_rings import Crops, gather_rings

_N_SHADE = 9
_PIXEL_SIGMA = 0.29    # a pixel's area as a Gaussian footprint (a 1-px box has sigma 0.29) [px]
#: means of the shading basis (1, q1, q2, nz, rho^2, q1^2 - q2^2, q1 q2, q1 nz, q2 nz) over
#: the disc and around the limb (rho = 0.9): contrast figures from the coefficients
_DISC_MEAN = np.array([1.0, 0, 0, 2.0 / 3.0, 0.5, 0, 0, 0, 0])
_LIMB_MEAN = np.array([1.0, 0, 0, np.sqrt(1 - 0.81), 0.81, 0, 0, 0, 0])
_LIMB_TABLE = limb_table()      # the blurred limb's tables (outline_kernel.limb_table)


#: a fit's light is passed on to the next fit of the marker (MarkerFit.light) only when
#: the fit determines it this well (the larger axis of its uncertainty [rad]) and the
#: marker (disc or limb) stands this far out of the noise [noise sigmas]: in dim light
#: (2-45 degrees) a light held from frame to frame keeps its error and biased the tool's
#: depth by up to 0.15 mm more than fitting it anew (twice) in every frame
_LIGHT_CARRY_RAD = np.deg2rad(2.5)
_LIGHT_CARRY_CONTRAST = 5.0
_LIGHT_AGREE_PX = 0.5     # the fit with the light fitted is kept when it ends this close to the other [px]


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


_prepared = False


def prepare_outline_fit(log=None) -> None:
    """Compile the outline fit's kernels now (about half a minute of CPU once per install
    and numba version, then loaded from numba's disk cache in well under a second),
    saying so on stderr (or to ``log``, a function of one string) when they are not
    cached yet. The first fit calls it; the tracker calls it when it is made."""
    global _prepared
    if _prepared:
        return
    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    cached = is_cached(fit_markers) and is_cached(gather_rings)
    t0 = time.perf_counter()
    if not cached:
        say("preparing the outline fit: compiling it once (about half a minute; cached afterwards) ...")
    warm_up()
    grid = np.zeros((24, 24, 2))
    grid.setflags(write=False)          # as RayLookup.grid()
    Crops([(np.zeros((24, 24), np.uint8), grid, np.array([[12.0, 12.0]]), np.array([6.0]), np.array([2.0]),
            np.array([2]), np.zeros((1, 3)))], 0.0)
    _prepared = True
    if not cached:
        say(f"outline fit ready ({time.perf_counter() - t0:.0f} s)")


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
                         coarse: bool = False, gate_px: float | None = None, pool=None) -> list[list[MarkerFit]]:
    """:func:`measure_markers` of several images at once (one compiled call for all their
    markers): ``jobs`` = [(image, camera, axes, alphas, noise[, strips[, turns[, lights]]]), ...]
    with ``turns`` (K, 3) how far each centre ray turns over the exposure (the unit ray's
    change, camera frame; zeros: no motion blur) and ``lights`` (K, 3) each marker's
    light direction from its previous fit (``MarkerFit.light``, camera frame; NaN rows:
    unknown); a list of fits per job. ``pool``: an executor (concurrent.futures) whose
    thread fits about half of the markers meanwhile (the compiled fit releases the GIL).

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
        # every other pixel where the outline is large; in the wide fit (coarse: a ring
        # twice as wide) from half that radius (the full search: 5 % less of its time),
        # one in four beyond fit_quarter_radius_px
        every = np.where(r > config.fit_sparse_radius_px / widen, 2, 1)
        if coarse:
            every[r > config.fit_quarter_radius_px] = 4
        prepared.append((image, camera.grid(), uv, r + margin, inner, every,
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
    prepare_outline_fit()
    crops = Crops(prepared, config.fit_coarse_blur_px if coarse else 0.0)
    lights = np.concatenate(light_all)
    held = np.all(np.isfinite(lights), axis=1)
    # one task per marker (its light held, or from the linear terms), and for each marker
    # without a held light the same fit with the light's direction fitted
    # (outline_kernel._fit_light), kept where both converge and end within a fraction of a
    # pixel of each other: further apart, the light took up an offset of the outline (a
    # start a pixel or more off, texture). All in one call.
    unheld = np.nonzero(~held)[0]
    ring, mode = np.arange(K), np.where(held, HELD, PLAIN)
    if config.fit_light and len(unheld):
        ring, mode = np.concatenate([ring, unheld]), np.concatenate([mode, np.full(len(unheld), LIT)])
    per_marker = (np.repeat(np.arange(len(jobs)), sizes), np.concatenate(ax_all), np.concatenate(al_all),
                  np.concatenate(uv_all), np.concatenate(f_all), np.concatenate(noise_all), np.concatenate(turns_all),
                  lights)
    fit_of, ok, uv = _fit(crops, [j[1] for j in jobs], ring, mode, *(x[ring] for x in per_marker), config=config,
                          fit_size=fit_size, gate_px=gate_px, widen=widen, coarse=coarse, pool=pool)
    task = np.arange(K)
    lit = np.arange(K, len(ring))
    if len(lit):
        agree = ok[unheld] & ok[lit] & (np.hypot(*(uv[lit] - uv[unheld]).T) < _LIGHT_AGREE_PX)
        task[unheld[agree]] = lit[agree]
    chosen = [fit_of(t) for t in task.tolist()]
    out, i = [], 0
    for n in sizes:
        out.append(chosen[i:i + n])
        i += n
    return out


def _project_all(cameras, cam_of, axes):
    uv = np.zeros((len(axes), 2))
    for c, cam in enumerate(cameras):
        sel = cam_of == c
        if sel.any():
            uv[sel] = cam.project(axes[sel] / axes[sel, 2:3])
    return uv


def _centre_trace(NJ: np.ndarray, npar: int) -> np.ndarray:
    """Per task, the trace of the centre's (first 2 x 2) block of the inverse of NJ[:, :npar,
    :npar] (npar 2 or 3), by cofactors (np.linalg.inv of a stack of small matrices costs
    more than the rest of the figures)."""
    m = NJ
    if npar == 2:
        return (m[:, 0, 0] + m[:, 1, 1]) / (m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0])
    det = (m[:, 0, 0] * (m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1])
           - m[:, 0, 1] * (m[:, 1, 0] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 0])
           + m[:, 0, 2] * (m[:, 1, 0] * m[:, 2, 1] - m[:, 1, 1] * m[:, 2, 0]))
    return (m[:, 1, 1] * m[:, 2, 2] - m[:, 1, 2] * m[:, 2, 1] + m[:, 0, 0] * m[:, 2, 2] - m[:, 0, 2] * m[:, 2, 0]) / det


def _fit(crops, cameras, ring, mode, cam_of, axes, alphas, uv0, f, noise, turns, lights, *, config, fit_size,
         gate_px, widen, coarse, pool=None):
    """The fit of each task t (ring ``ring[t]`` of ``crops``, light ``mode[t]``, from the
    expected outline axes[t], alphas[t], seen at uv0[t] [px]; the others per task too) by
    the compiled kernel, then its acceptance and figures. Returns (a function of t: task
    t's MarkerFit, converged (T,) bool, uv (T, 2) the fitted centres [px])."""
    count = crops.count[ring]
    margin = widen * np.maximum(config.fit_margin_px, config.fit_margin_rel * alphas * f)
    gate = margin if gate_px is None else np.full(len(ring), float(gate_px))
    sig0 = float(np.hypot(config.blur_px, _PIXEL_SIGMA))
    extra = config.fit_coarse_blur_px if coarse else 0.0
    passes = np.array(([extra] if extra > 0 else []) + [0.0] * config.fit_iterations)
    mode = mode.astype(np.int64)

    def args(tasks):
        c = np.ascontiguousarray
        return (crops.U, crops.d, crops.d_blurred, crops.valid, crops.x, crops.y, crops.saturated, crops.start,
                crops.count, ring[tasks].astype(np.int64), c(axes[tasks]), c(alphas[tasks]), c(f[tasks]),
                c(noise[tasks]), c(turns[tasks]), c(lights[tasks]), mode[tasks], _LIMB_TABLE, sig0, passes,
                2 if extra > 0 else 1, config.fit_tol_px, bool(fit_size))
    everything = np.arange(len(ring))
    if pool is None or len(ring) < 2:
        res, NJ, coef = fit_markers(*args(everything))
    else:
        # two halves of about equal work (pixels; a fit of the light costs about 1.6 times
        # one without), both halves' arguments made here before the other thread starts:
        # it then needs the GIL only to start the compiled fit, which releases it
        work = count * np.where(mode == LIT, 1.6, 1.0)
        half = np.zeros(len(ring), bool)
        load = [0.0, 0.0]
        for t in np.argsort(-work, kind="stable"):
            side = int(load[1] < load[0])
            half[t] = bool(side)
            load[side] += work[t]
        theirs_args, mine_args = args(everything[half]), args(everything[~half])
        other = pool.submit(fit_markers, *theirs_args)
        mine = fit_markers(*mine_args)
        theirs = other.result()
        res, NJ, coef = (np.empty((len(ring),) + a.shape[1:]) for a in mine)
        for out, a, b in zip((res, NJ, coef), mine, theirs):
            out[~half], out[half] = a, b
    axes, alphas, scale = res[:, 0:3], res[:, 3], res[:, 4]
    step, done, light_all, light_sigma = res[:, 5:8], res[:, 8] > 0, res[:, 9:12], res[:, 12]
    ssr_model, ssr_bg, saturated, coverage, n_band = res[:, 13], res[:, 14], res[:, 15], res[:, 16], res[:, 17]
    r = alphas * f
    uv = _project_all(cameras, cam_of, axes)
    # a fit still creeping by less than a few tolerances at the end is kept (noise can
    # keep a pass's step above the tolerance, not the outline's place)
    converged = (done | (np.abs(step).max(axis=1) * f < 5 * config.fit_tol_px)) & (count >= 12)
    # the background alone (a plane over the ring), against the sphere model: the signal
    snr = np.sqrt(np.maximum(ssr_bg - ssr_model, 0.0)) / np.maximum(scale, 1e-6)
    contrast = (coef[:, :_N_SHADE] @ _DISC_MEAN - coef[:, 9]) / noise
    limb = (coef[:, :_N_SHADE] @ _LIMB_MEAN - coef[:, 9]) / noise
    sigma_px = np.sqrt(np.maximum(0.5 * _centre_trace(NJ, 3 if fit_size else 2) * scale ** 2, 1e-12)) * f
    moved = np.hypot(*(uv - uv0).T)
    carry = ((np.einsum("ij,ij->i", light_all, light_all) > 0.25) & (light_sigma < _LIGHT_CARRY_RAD)
             & (np.maximum(np.abs(contrast), np.abs(limb)) >= _LIGHT_CARRY_CONTRAST))
    rms = scale / noise
    count_l, conv_l, moved_l, gate_l, r_l = count.tolist(), converged.tolist(), moved.tolist(), gate.tolist(), r.tolist()
    snr_l, con_l, limb_l, sat_l, cov_l = snr.tolist(), contrast.tolist(), limb.tolist(), saturated.tolist(), coverage.tolist()

    def fit_of(k: int) -> MarkerFit:
        reason, circle = "", None
        if count_l[k] < 12:
            reason = "outside the image"
        elif not conv_l[k]:
            reason = "the fit did not converge"
        elif moved_l[k] > gate_l[k]:
            reason = f"the outline is {moved_l[k]:.1f} px from where it was expected"
        elif not config.r_min_px * 0.7 <= r_l[k] <= config.r_max_px * 1.3:
            reason = f"outline radius {r_l[k]:.1f} px out of range"
        elif snr_l[k] < config.min_snr:
            reason = f"too faint (signal {snr_l[k]:.1f} x noise)"
        elif cov_l[k] < config.min_coverage:
            reason = f"only {cov_l[k] * 100:.0f} % of the outline fits"
        else:
            circle = Circle(uv=uv[k].copy(), radius_px=r_l[k], axis=axes[k].copy(), alpha=float(alphas[k]),
                            sigma_px=float(sigma_px[k]), rms_px=float(rms[k]), coverage=cov_l[k],
                            n_edges=int(n_band[k]), snr=snr_l[k], contrast=con_l[k], limb_contrast=limb_l[k],
                            saturated=sat_l[k])
        return MarkerFit(circle, snr_l[k], con_l[k], limb_l[k], sat_l[k], reason,
                         _unit(light_all[k]) if carry[k] else None)
    return fit_of, converged, uv
