import numpy as np

from pbd_robot.geometry import closest_on_polyline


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
