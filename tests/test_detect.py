"""The outline model fit (vision.outline_fit.measure_markers) against the renderer's ground truth."""

import numpy as np
import pytest

from pbd_robot.geometry import transform_points
from pbd_robot.sim.stereo_rig import LIGHTING_CONDITIONS, Lighting, Scene, default_rig, render_view
from pbd_robot.sim.random_scenes import random_tool_pose
from pbd_robot.tool import load_tool
from pbd_robot.vision.camera import RayLookup
from pbd_robot.vision.detect import estimate_noise
from pbd_robot.vision.outline_fit import measure_markers


@pytest.fixture(scope="module")
def setup():
    rig, tool = default_rig(), load_tool()
    T = random_tool_pose(np.random.default_rng(1), 20.0, rig)
    return rig, tool, T, RayLookup(rig.left)


def _fit(setup, lighting, seed, offset_px=1.5, **kw):
    """Left image of the tool in ``lighting``; every marker fitted from its true outline
    moved by offset_px in a random direction. Returns (fits, true centres (K, 2) [px], noise)."""
    rig, tool, T, lookup = setup
    rng = np.random.default_rng(seed)
    image = render_view(rig, Scene(T, tool, lighting=lighting, background_seed=0), 0, rng)
    P = transform_points(T, tool.P_tool)
    uv_true = rig.left.project(P)
    angle = rng.uniform(0, 2 * np.pi, len(P))
    start = uv_true + offset_px * np.column_stack([np.cos(angle), np.sin(angle)])
    noise = estimate_noise(image)
    alphas = np.arcsin(tool.radii_m / np.linalg.norm(P, axis=1))
    return measure_markers(image, lookup, lookup.rays(start), alphas, noise, **kw), uv_true, noise


@pytest.mark.parametrize("name, found, median_px, max_px", [("office", 5, 0.1, 0.2),
                                                            ("frontal_bright_background", 5, 0.12, 0.25),
                                                            ("backlit", 3, 0.6, 2.5)])
def test_centres_from_an_offset_start(setup, name, found, median_px, max_px):
    """Back light is the hardest: a thin lit crescent, the rest darker than the background
    (the pose, on ten outlines, stays within 0.5 mm: bench tracking)."""
    fits, uv_true, noise = _fit(setup, LIGHTING_CONDITIONS[name], seed=3)
    assert noise == pytest.approx(LIGHTING_CONDITIONS[name].noise_sigma, rel=0.25)
    err = [np.hypot(*(f.circle.uv - uv)) for f, uv in zip(fits, uv_true) if f.circle is not None]
    assert len(err) >= found, [f.reason for f in fits]
    assert np.median(err) < median_px and max(err) < max_px, err


def test_limb_contrast_has_its_sign(setup):
    dark_limb, _, _ = _fit(setup, LIGHTING_CONDITIONS["frontal_bright_background"], seed=4)
    bright, _, _ = _fit(setup, LIGHTING_CONDITIONS["office"], seed=4)
    back, _, _ = _fit(setup, LIGHTING_CONDITIONS["backlit"], seed=4)
    assert all(f.limb_contrast < -5 for f in dark_limb), [f.limb_contrast for f in dark_limb]
    assert all(f.limb_contrast > 10 and f.contrast > 10 for f in bright)
    assert np.median([f.contrast for f in back]) < -2       # a dark disc on a brighter background


def test_dim_markers_at_contrast_1_5(setup):
    """At 1.5x the noise the centres scatter, but without bias: the mean of several frames
    is within 0.5 px of the truth."""
    errs = []
    for seed in range(4):
        fits, uv_true, _ = _fit(setup, LIGHTING_CONDITIONS["dim_contrast1.5"], seed=10 + seed, offset_px=1.0)
        errs.append([f.circle.uv - uv if f.circle is not None else [np.nan, np.nan] for f, uv in zip(fits, uv_true)])
    errs = np.array(errs)
    assert np.mean(np.isfinite(errs[..., 0])) >= 0.8
    assert np.all(np.abs(np.nanmean(errs, axis=0)) < 0.5), np.nanmean(errs, axis=0)
    assert np.nanmax(np.hypot(errs[..., 0], errs[..., 1])) < 1.5


def test_saturated_and_absent_markers(setup):
    glare = Lighting(direction=(0.0, 0.0, -1.0), intensity=1.0, ambient=0.3, gain=2.5, noise_sigma=1.5)
    fits, _, _ = _fit(setup, glare, seed=5, offset_px=0.5)
    assert all(f.saturated > 0.3 for f in fits), [f.saturated for f in fits]
    rig, tool, T, lookup = setup
    rng = np.random.default_rng(6)
    away = np.eye(4)
    away[:3, 3] = (0.0, 0.0, 1000.0)
    empty = render_view(rig, Scene(away, tool, body=False, background_seed=0), 0, rng)
    P = transform_points(T, tool.P_tool)
    fits = measure_markers(empty, lookup, P / np.linalg.norm(P, axis=1, keepdims=True),
                           np.arcsin(tool.radii_m / np.linalg.norm(P, axis=1)), estimate_noise(empty))
    assert all(f.circle is None for f in fits), [(f.snr, f.reason) for f in fits]


@pytest.mark.parametrize("name, max_px, median_px", [("backlit", 0.3, 0.2), ("frontal_bright_background", 0.15, 0.1)])
def test_centres_without_bias_from_the_light(setup, name, max_px, median_px):
    """The terminator's light direction fitted (DetectorConfig.fit_light): mean centre error
    per marker over three frames from the true outline. Measured: back light 0.04-0.25 px
    (0.08-0.54 px with the direction from the linear terms alone), frontal light on a
    bright background 0.04-0.12 px (0.04-0.18 px)."""
    errs = []
    for seed in range(3):
        fits, uv_true, _ = _fit(setup, LIGHTING_CONDITIONS[name], seed=20 + seed, offset_px=0.0)
        errs.append([f.circle.uv - uv if f.circle is not None else [np.nan, np.nan] for f, uv in zip(fits, uv_true)])
    bias = np.hypot(*np.nanmean(np.array(errs), axis=0).T)
    assert np.max(bias) < max_px and np.median(bias) < median_px, bias


@pytest.mark.parametrize("name, max_px, max_deg", [("office", 0.15, 5.0), ("backlit", 0.4, 15.0)])
def test_light_carried_from_fit_to_fit(setup, name, max_px, max_deg):
    """A fit given the light a previous fit of the marker found (``MarkerFit.light``, as
    the tracker passes it on from frame to frame) fits the outline once with it and
    returns it a step further: frame by frame it stays near the renderer's light and the
    centres stay unbiased. Measured over frames 2-4: office, light 0.7-2 deg off, mean
    centre error per marker <= 0.11 px; back light 3-9.5 deg, <= 0.31 px (the fit that
    finds the light anew, from the true outline: <= 0.25 px)."""
    light_cam = LIGHTING_CONDITIONS[name].direction_cam
    lights, errs = None, []
    for seed in range(4):
        fits, uv_true, _ = _fit(setup, LIGHTING_CONDITIONS[name], seed=30 + seed, offset_px=0.3, lights=lights)
        assert all(f.light is not None and abs(np.linalg.norm(f.light) - 1) < 1e-6 for f in fits)
        if seed:
            angle = np.degrees(np.arccos(np.clip([f.light @ light_cam for f in fits], -1, 1)))
            assert np.all(angle < max_deg), angle
            errs.append([f.circle.uv - uv if f.circle is not None else [np.nan, np.nan] for f, uv in zip(fits, uv_true)])
        lights = np.array([f.light for f in fits])
    bias = np.hypot(*np.nanmean(np.array(errs), axis=0).T)
    assert np.all(np.isfinite(bias)) and np.max(bias) < max_px, bias


def test_uncertain_light_is_not_carried(setup):
    """In dim light the light's direction is known to 2-45 degrees only; held from frame
    to frame it kept its error and biased the depth (bench tracking), so a fit passes it
    on only where it determined it to within 2.5 degrees and the marker stands 5 noise
    sigmas out: at contrast 1.5 for none."""
    fits, _, _ = _fit(setup, LIGHTING_CONDITIONS["dim_contrast1.5"], seed=40, offset_px=0.3)
    assert all(f.light is None for f in fits), [f.light for f in fits]
    fits, _, _ = _fit(setup, LIGHTING_CONDITIONS["office"], seed=40, offset_px=0.3)
    assert all(f.light is not None for f in fits)


def test_size_fitted_when_free(setup):
    """fit_size: a candidate of unknown distance, started 8 % too large (1-2 px) and 1.5 px
    off, ends within half a pixel of the true radius and 0.7 px of the centre (size and
    shading trade off a little: the tracker measures with the size known)."""
    rig, tool, T, lookup = setup
    rng = np.random.default_rng(7)
    image = render_view(rig, Scene(T, tool, lighting=LIGHTING_CONDITIONS["office"], background_seed=0), 0, rng)
    P = transform_points(T, tool.P_tool)
    uv_true = rig.left.project(P)
    alphas = np.arcsin(tool.radii_m / np.linalg.norm(P, axis=1))
    angle = rng.uniform(0, 2 * np.pi, len(P))
    start = uv_true + 1.5 * np.column_stack([np.cos(angle), np.sin(angle)])
    fits = measure_markers(image, lookup, lookup.rays(start), 1.08 * alphas, estimate_noise(image), fit_size=True)
    r_true = alphas * rig.left.f_px
    assert 0.08 * r_true.min() > 0.8                          # the start is far off in size
    for f, uv, r in zip(fits, uv_true, r_true):
        assert f.circle is not None, f.reason
        assert np.hypot(*(f.circle.uv - uv)) < 0.7
        assert abs(f.circle.radius_px - r) < 0.55, (f.circle.radius_px, r)


def test_fits_the_same_in_a_second_thread(setup):
    """measure_markers_many with a pool: half of the markers fitted in its thread, the
    same fits as in one thread (each marker's fit is its own)."""
    from concurrent.futures import ThreadPoolExecutor

    from pbd_robot.vision.outline_fit import measure_markers_many
    rig, tool, T, lookup = setup
    rng = np.random.default_rng(8)
    image = render_view(rig, Scene(T, tool, lighting=LIGHTING_CONDITIONS["frontal"], background_seed=0), 0, rng)
    P = transform_points(T, tool.P_tool)
    start = rig.left.project(P) + rng.normal(0, 0.7, (len(P), 2))
    job = (image, lookup, lookup.rays(start), np.arcsin(tool.radii_m / np.linalg.norm(P, axis=1)), estimate_noise(image))
    alone = measure_markers_many([job, job])
    with ThreadPoolExecutor(max_workers=1) as pool:
        shared = measure_markers_many([job, job], pool=pool)
    for a, b in zip(sum(alone, []), sum(shared, [])):
        assert (a.circle is None) == (b.circle is None) and a.reason == b.reason
        if a.circle is not None:
            assert np.array_equal(a.circle.uv, b.circle.uv) and a.snr == b.snr


def test_rings_read_one_pixel_in_every():
    """gather_rings: all pixels of the ring, a checkerboard (every 2) or every other row
    and column (every 4), each within the ring."""
    from pbd_robot.vision.outline_rings import gather_rings
    H, W = 80, 90
    image = np.random.default_rng(0).integers(1, 255, (H, W)).astype(np.uint8)
    grid = np.zeros((H, W, 2))
    u, v, reach, inner = np.array([40.3]), np.array([38.7]), np.array([25.0]), np.array([9.0])
    got = {}
    for every in (1, 2, 4):
        count, U, d, x, y, valid = gather_rings(image, grid, u, v, reach, inner, np.array([every]), np.zeros((1, 3)))
        r2 = (x - u[0]) ** 2 + (y - v[0]) ** 2
        assert np.all((r2 <= reach[0] ** 2) & (r2 >= inner[0] ** 2)) and count[0] == len(x)
        assert np.array_equal(d, image[y.astype(int), x.astype(int)])
        if every == 2:
            assert np.all((x + y) % 2 == 0)
        if every == 4:
            assert np.all(x % 2 == 0) and np.all(y % 2 == 0)
        got[every] = len(x)
    assert got[1] == pytest.approx(np.pi * (25.0 ** 2 - 9.0 ** 2), rel=0.03)
    assert got[2] / got[1] == pytest.approx(0.5, rel=0.03) and got[4] / got[1] == pytest.approx(0.25, rel=0.05)


@pytest.mark.parametrize("name, max_px", [("office", 0.5), ("frontal_bright_background", 0.5), ("dim", 1.5)])
def test_wide_fit_without_the_light_on_a_quarter_of_the_pixels(setup, name, max_px):
    """The full search's first fit (coarse, without the light's direction) reads one pixel
    in four of the outlines larger than Tracker.ROUGH_QUARTER_RADIUS_PX: from starts
    2 px off it still brings them well within the narrow fit's reach (its margin: 3.5 px)."""
    from pbd_robot.tracker import Tracker
    from pbd_robot.vision.detect import DetectorConfig
    rig, tool, T, _ = setup
    config = DetectorConfig(fit_light=False, fit_quarter_radius_px=Tracker.ROUGH_QUARTER_RADIUS_PX)
    r_true = rig.left.f_px * tool.radii_m / np.linalg.norm(transform_points(T, tool.P_tool), axis=1)
    err = []
    for seed in (5, 6, 7):
        fits, uv_true, _ = _fit(setup, LIGHTING_CONDITIONS[name], seed=seed, offset_px=2.0, coarse=True, config=config)
        large = [(f, uv) for f, uv, r in zip(fits, uv_true, r_true) if r > config.fit_quarter_radius_px]
        assert len(large) >= 3 and all(f.circle is not None for f, _ in large), [f.reason for f, _ in large]
        err += [np.hypot(*(f.circle.uv - uv)) for f, uv in large]
    assert max(err) < max_px, err
