"""The outline fit's compiled kernel and its figures: shortcuts checked against the plain ways."""

import math

import numpy as np

from pbd_robot.vision.outline_fit import _centre_trace
from pbd_robot.vision.outline_kernel import _angle, _gauss_slope


def test_angle_is_atan2():
    rng = np.random.default_rng(0)
    # a ring's pixels (a few degrees from the centre ray: the series), then far off and
    # behind (atan2 itself)
    theta = np.concatenate([rng.uniform(0.0, 0.0995, 2000), rng.uniform(0.1, math.pi, 200), [0.0, math.pi / 2]])
    length = rng.uniform(0.5, 2.0, len(theta))
    s, c = np.sin(theta) * length, np.cos(theta) * length
    got = np.array([_angle(a, b) for a, b in zip(s, c)])
    assert np.abs(got - np.arctan2(s, c)).max() < 1e-14


def test_gauss_slope_is_that_of_math_exp():
    # the blurred edge's slope -phi(s / sigma) / sigma at a ring's distances (s [px]) for
    # the sharp and the coarse blur and a streak's; 0 beyond 12 sigma
    s = np.concatenate([np.linspace(-40.0, 12.0, 20001), [0.0, -1e-300, 5e-324]])
    for sigma in (0.76, 1.42, 3.0):
        inv_sig = np.full(len(s), 1.0 / sigma)
        got = np.empty(len(s))
        _gauss_slope(s, inv_sig, got, np.empty(len(s), np.int64))
        t = s * inv_sig
        want = np.array([math.exp(-0.5 * x * x) * (-inv_sig[0] / math.sqrt(2.0 * math.pi)) if abs(x) < 12.0 else 0.0
                         for x in t])
        assert np.array_equal(got == 0.0, want == 0.0)
        assert np.all(np.abs(got - want) <= 4.0 * np.spacing(np.abs(want)))     # a few roundings apart


def test_centre_trace_is_that_of_the_inverse():
    rng = np.random.default_rng(1)
    for npar in (2, 3):
        B = rng.normal(size=(50, npar, npar))
        NJ = np.zeros((50, 3, 3))
        NJ[:, :npar, :npar] = B @ B.transpose(0, 2, 1) + 0.1 * np.eye(npar)
        want = np.trace(np.linalg.inv(NJ[:, :npar, :npar])[:, :2, :2], axis1=1, axis2=2)
        assert np.allclose(_centre_trace(NJ, npar), want, rtol=1e-9)
