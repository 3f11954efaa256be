"""The fast check of circle candidates (vision.polar.polar_circles) against the renderer's
ground truth, with the renderer's sensor noise and textured backgrounds.

polar_circles gives the full search its coarse outlines; the tracker then measures each
identified marker with the model fit, reading twice its usual margin around a coarse
outline (at least 7 px). So the bounds here: most markers found from a candidate a few
pixels and 15 % off, well within that reach, and no outline made of the background.
"""

import numpy as np
import pytest

from pbd_robot.sim.random_scenes import random_tool_pose
from pbd_robot.sim.stereo_rig import LIGHTING_CONDITIONS, Scene, default_rig, project_markers, render_view
from pbd_robot.tool import load_tool
from pbd_robot.tracker import Tracker
from pbd_robot.vision.camera import RayLookup
from pbd_robot.vision.detect import adapted_to_noise, estimate_noise
from pbd_robot.vision.polar import polar_circles


@pytest.fixture(scope="module")
def setup():
    rig, tool = default_rig(), load_tool()
    return rig, tool, RayLookup(rig.left), Tracker(rig, tool)._detector


def _run(setup, name: str, seed: int):
    """(true outlines (M, 3): centre u, v and radius [px] of the markers fully seen in the
    left image; what polar_circles returns from those outlines each moved 2 px in a random
    direction and scaled by 0.85-1.15, mixed with 20 candidates on the background)."""
    rig, tool, lookup, detector = setup
    rng = np.random.default_rng(100 + seed)
    scene = Scene(random_tool_pose(rng, 30.0, rig), tool, lighting=LIGHTING_CONDITIONS[name], background_seed=seed)
    image = render_view(rig, scene, 0, rng)
    truth = np.array([[*m.outline_center_px, m.radius_px] for m in project_markers(rig, scene)[0].values() if m.visible])
    start = truth.copy()
    angle = rng.uniform(0, 2 * np.pi, len(truth))
    start[:, :2] += 2.0 * np.column_stack([np.cos(angle), np.sin(angle)])
    start[:, 2] *= rng.uniform(0.85, 1.15, len(truth))
    background = []
    while len(background) < 20:
        q = np.array([rng.uniform(60, 1860), rng.uniform(60, 1020), rng.uniform(10, 25)])
        if np.all(np.hypot(*(truth[:, :2] - q[:2]).T) > 3 * (truth[:, 2] + q[2])):
            background.append(q)
    config = adapted_to_noise(detector, estimate_noise(image))
    return truth, polar_circles(image, lookup, np.vstack([start, background]), config)


@pytest.mark.parametrize("name", ["office", "dim", "frontal_bright_background"])
def test_outlines_from_candidates_a_few_pixels_off(setup, name):
    centre_err, radius_err, n_markers = [], [], 0
    for seed in range(3):
        truth, found = _run(setup, name, seed)
        n_markers += len(truth)
        for c in found:          # every outline found is a marker's, none the background's
            d = np.hypot(*(truth[:, :2] - c.uv).T)
            assert d.min() < 0.5 * truth[np.argmin(d), 2], (name, seed, c.uv, c.radius_px)
        for t in truth:
            d = [np.hypot(*(c.uv - t[:2])) for c in found]
            if d and min(d) < 0.5 * t[2]:
                j = int(np.argmin(d))
                centre_err.append(d[j])
                radius_err.append(found[j].radius_px - t[2])
    centre_err, radius_err = np.array(centre_err), np.array(radius_err)
    assert len(centre_err) >= 0.7 * n_markers, (len(centre_err), n_markers)
    # measured (these 3 scenes: median 0.1-0.7 px, office 1.2 px: a start 2 px off beside
    # a rod and a neighbour; from the Hough candidates of 15 random poses, markers fully
    # seen: median 0.31 px, 90th percentile 1.2 px, against 0.50 / 2.3 px with the
    # steepest difference alone, which a steep shading inside the limb pulls inwards by
    # up to 1.5 px, so the last pass places each edge by the model of a sphere's limb)
    assert np.median(centre_err) < 2.0, centre_err
    assert centre_err.max() < 5.0, centre_err
    assert np.abs(radius_err).max() < 3.5, radius_err
