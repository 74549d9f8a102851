"""DTW distances against a brute-force dynamic programme."""

import numpy as np
import pytest

from ioc_worker.dtw import averaged_dtw, dtw_distance, dtw_path, time_aligned_rmse


def brute_force_dtw(a, b):
    """Compute DTW with squared Euclidean local cost; return (distance, path)."""
    n, m = len(a), len(b)
    cost = np.full((n + 1, m + 1), np.inf)
    cost[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            local = np.sum((a[i - 1] - b[j - 1]) ** 2)
            cost[i, j] = local + min(cost[i - 1, j], cost[i, j - 1], cost[i - 1, j - 1])
    i, j, path = n, m, [(n - 1, m - 1)]
    while (i, j) != (1, 1):
        steps = {(i - 1, j - 1): cost[i - 1, j - 1], (i - 1, j): cost[i - 1, j],
                 (i, j - 1): cost[i, j - 1]}
        i, j = min(steps, key=steps.get)
        path.append((i - 1, j - 1))
    return np.sqrt(cost[n, m]), np.array(path[::-1])


def test_dtw_matches_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.normal(size=(rng.integers(5, 30), 3))
        b = rng.normal(size=(rng.integers(5, 30), 3))
        expected, _ = brute_force_dtw(a, b)
        assert dtw_distance(a, b) == pytest.approx(expected, rel=1e-12)
        got = dtw_path(a, b)
        # Same cost along the returned path (ties may pick another optimal path).
        got_cost = np.sum((a[got[:, 0]] - b[got[:, 1]]) ** 2)
        assert np.sqrt(got_cost) == pytest.approx(expected, rel=1e-12)
        assert tuple(got[0]) == (0, 0) and tuple(got[-1]) == (len(a) - 1, len(b) - 1)


def test_time_warped_copy_has_zero_distance_but_positive_rmse():
    t = np.linspace(0, 1, 101)
    s = 10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5
    a = np.stack([s, 0.5 * s, np.zeros_like(s)], axis=1)
    # Same path, different timing: DTW matches it, a time-aligned error does not.
    warped = np.stack([s ** 1.5, 0.5 * s ** 1.5, np.zeros_like(s)], axis=1)
    assert averaged_dtw(a, warped) < 0.01
    assert time_aligned_rmse(a, warped) > 0.03
    shifted = a + [0.0, 0.0, 0.02]
    assert averaged_dtw(a, shifted) == pytest.approx(0.02, abs=1e-12)
    assert time_aligned_rmse(a, shifted) == pytest.approx(0.02, abs=1e-12)


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match='finite'):
        dtw_distance(np.array([[0.0, np.nan]]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match='same dims'):
        dtw_distance(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match='same shape'):
        time_aligned_rmse(np.zeros((3, 2)), np.zeros((4, 2)))
