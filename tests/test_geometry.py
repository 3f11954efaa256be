import numpy as np
from scipy.spatial.transform import Rotation

from pbd_robot.geometry import closest_on_polyline, min_jerk, quat_exp, quat_log, quat_mul, quat_mul_matrix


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


def test_quaternion_arithmetic_agrees_with_scipy():
    """quat_mul / quat_mul_matrix / quat_log / quat_exp against scipy's Rotation on random
    rotations, angles up to pi, and with the sign of q flipped (the same rotation)."""
    rng = np.random.default_rng(3)
    a, b = Rotation.random(200, random_state=rng), Rotation.random(200, random_state=rng)
    p, q = a.as_quat(), b.as_quat()
    np.testing.assert_allclose(np.abs(np.sum(quat_mul(p, q) * (a * b).as_quat(), axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_mul(p, q), np.einsum("nij,nj->ni", quat_mul_matrix(p), q), atol=1e-14)
    np.testing.assert_allclose(quat_log(q), b.as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(quat_log(-q), b.as_rotvec(), atol=1e-9)            # the shorter way round
    r = rng.normal(size=(200, 3))
    r *= (rng.uniform(0.0, np.pi, 200) / np.linalg.norm(r, axis=1))[:, None]
    np.testing.assert_allclose(Rotation.from_quat(quat_exp(r)).as_matrix(), Rotation.from_rotvec(r).as_matrix(),
                               atol=1e-12)
    np.testing.assert_allclose(quat_log(quat_exp(r)), r, atol=1e-9)
    assert np.all(quat_log(np.array([[0.0, 0.0, 0.0, 1.0]])) == 0.0)


def test_min_jerk_time_law():
    s = np.linspace(0.0, 1.0, 1001)
    x = min_jerk(s)
    assert x[0] == 0.0 and x[-1] == 1.0 and np.all(np.diff(x) >= 0)
    np.testing.assert_allclose(x + x[::-1], 1.0, atol=1e-12)                # symmetric about s = 1/2
    v = np.gradient(x, s)
    assert abs(v[0]) < 1e-3 and abs(v[-1]) < 1e-3 and abs(v[500] - 1.875) < 1e-3  # peak speed 15/8
    assert min_jerk(np.array([-0.5, 1.5])).tolist() == [0.0, 1.0]
