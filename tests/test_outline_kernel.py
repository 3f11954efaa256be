"""The outline fit's compiled kernel and its figures: shortcuts checked against the plain ways."""

import math

import numpy as np

from pbd_robot.vision.outline_fit import _centre_trace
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


def test_centre_trace_is_that_of_the_inverse():
    rng = np.random.default_rng(1)
    for npar in (2, 3):
        B = rng.normal(size=(50, npar, npar))
        NJ = np.zeros((50, 3, 3))
        NJ[:, :npar, :npar] = B @ B.transpose(0, 2, 1) + 0.1 * np.eye(npar)
        want = np.trace(np.linalg.inv(NJ[:, :npar, :npar])[:, :2, :2], axis1=1, axis2=2)
        assert np.allclose(_centre_trace(NJ, npar), want, rtol=1e-9)
