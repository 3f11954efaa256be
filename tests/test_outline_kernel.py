"""The outline fit's compiled kernel: its shortcuts for the per-pixel functions."""

import math

import numpy as np

from pbd_robot.vision.outline_kernel import _angle, _gauss


def test_angle_is_atan2():
    rng = np.random.default_rng(0)
    # a ring's pixels (a few degrees from the centre ray: the series), then far off and
    # behind (atan2 itself)
    theta = np.concatenate([rng.uniform(0.0, 0.0995, 2000), rng.uniform(0.1, math.pi, 200), [0.0, math.pi / 2]])
    length = rng.uniform(0.5, 2.0, len(theta))
    s, c = np.sin(theta) * length, np.cos(theta) * length
    got = np.array([_angle(a, b) for a, b in zip(s, c)])
    assert np.abs(got - np.arctan2(s, c)).max() < 1e-14


def test_gauss():
    t = np.linspace(-20.0, 20.0, 4001)
    got = np.array([_gauss(x) for x in t])
    assert np.allclose(got, np.exp(-0.5 * t * t), rtol=1e-15, atol=1e-31)
