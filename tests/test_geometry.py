import math

import numpy as np
from scipy.spatial.transform import Rotation

from pbd_robot.geometry import (closest_on_polyline, local_rotation_means, min_jerk, random_rotation, rotation_angle,
                               rotvec_between)


def test_closest_on_polyline_exact_on_a_square_and_both_search_paths_agree():
    # a unit square, points off each side: the distance, segment and parameter are known
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], dtype=float)
    X = np.array([[0.25, -0.1, 0.0], [1.2, 0.5, 0.0], [0.5, 1.0, 0.3], [-0.5, -0.5, 0.0]])
    d, seg, tau = closest_on_polyline(X, V)
    np.testing.assert_allclose(d, [0.1, 0.2, 0.3, np.sqrt(0.5)])
    assert list(seg[:3]) == [0, 1, 2] and np.allclose(tau[:3], [0.25, 0.5, 0.5])
    np.testing.assert_allclose((V[seg] + tau[:, None] * (V[seg + 1] - V[seg]))[3], [0, 0, 0], atol=1e-12)
    # a dense helix (k-d tree candidates) against trying every segment
    rng = np.random.default_rng(0)
    s = np.linspace(0, 4 * np.pi, 2000)
    H = np.stack([0.1 * np.cos(s), 0.1 * np.sin(s), 0.01 * s], 1)
    Y = H[rng.integers(0, len(H), 300)] + rng.normal(0, 2e-3, (300, 3))
    fast = closest_on_polyline(Y, H)
    full = closest_on_polyline(Y, H, brute_max=len(H))
    np.testing.assert_allclose(fast[0], full[0], atol=1e-12)
    assert np.all(fast[0] <= np.linalg.norm(Y[:, None] - H[None], axis=2).min(axis=1) + 1e-15)


def test_rotvec_between_is_the_turn_from_a_to_b_in_as_frame():
    rng = np.random.default_rng(3)
    R_a = np.stack([random_rotation(rng) for _ in range(20)])
    r = rng.normal(size=(20, 3))
    r *= (rng.uniform(0.0, np.pi - 1e-3, 20) / np.linalg.norm(r, axis=1))[:, None]      # angles below pi
    R_b = R_a @ Rotation.from_rotvec(r).as_matrix()
    np.testing.assert_allclose(rotvec_between(R_a, R_b), r, atol=1e-9)
    assert rotvec_between(R_a[:, None], R_b[None]).shape == (20, 20, 3)               # broadcasting


def test_local_rotation_means_recover_the_true_rotation_from_noisy_samples():
    """Weights of a plain mean over 41 samples, 1 deg noise per axis about a true rotation
    near pi (where quaternion signs flip): the mean is within 4 sigma / sqrt(41) of it."""
    rng = np.random.default_rng(4)
    R_true = Rotation.from_rotvec([0.0, 0.0, math.pi - 0.01]).as_matrix()
    sigma = math.radians(1.0)
    R = R_true @ Rotation.from_rotvec(rng.normal(scale=sigma, size=(41, 3))).as_matrix()
    idx = np.broadcast_to(np.arange(41), (41, 41))
    w = np.full((41, 41), 1.0 / 41)
    means = local_rotation_means(R, idx, w)
    errors = [rotation_angle(R_true.T @ m) for m in means]
    assert max(errors) < 4 * sigma * math.sqrt(3) / math.sqrt(41), max(errors)
    # a constant is reproduced exactly whatever the weights (they sum to 1, one negative)
    w2 = np.tile([1.5, -0.5] + [0.0] * 39, (41, 1))
    same = local_rotation_means(np.repeat(R_true[None], 41, axis=0), idx, w2)
    np.testing.assert_allclose(same, np.repeat(R_true[None], 41, axis=0), atol=1e-12)


def test_min_jerk_time_law():
    s = np.linspace(0.0, 1.0, 1001)
    x = min_jerk(s)
    assert x[0] == 0.0 and x[-1] == 1.0 and np.all(np.diff(x) >= 0)
    np.testing.assert_allclose(x + x[::-1], 1.0, atol=1e-12)                # symmetric about s = 1/2
    v = np.gradient(x, s)
    assert abs(v[0]) < 1e-3 and abs(v[-1]) < 1e-3 and abs(v[500] - 1.875) < 1e-3  # peak speed 15/8
    assert min_jerk(np.array([-0.5, 1.5])).tolist() == [0.0, 1.0]
