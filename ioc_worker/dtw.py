"""Dynamic time warping distances between trajectories (paper Sec. 3.2.3, eq. 8).

The IOC upper level compares relative end-effector trajectories with DTW (eq. 8); the
paper's reported error is the DTW distance averaged over the matched points. Both use
dtaidistance's C implementation: ``dtw_ndim.distance_fast`` for the distance (local cost:
squared Euclidean distance, result: square root of the summed cost along the optimal
path) and ``warping_paths_fast`` for the optimal path itself.
"""

from __future__ import annotations

from dtaidistance import dtw, dtw_ndim
import numpy as np


def _as_series(values: np.ndarray, what: str) -> np.ndarray:
    series = np.ascontiguousarray(values, dtype=np.float64)
    if series.ndim == 1:
        series = np.ascontiguousarray(series[:, None])
    if series.ndim != 2 or series.shape[0] < 1:
        msg = f'{what}: expected an array of shape (n, dims) with n >= 1, got {series.shape}'
        raise ValueError(msg)
    if not np.all(np.isfinite(series)):
        msg = f'{what}: expected finite values, got NaN or Inf'
        raise ValueError(msg)
    return series


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Return the DTW distance D(a, b) of eq. 8 (C implementation).

    Parameters
    ----------
    a, b : array_like, shape (n, dims) and (m, dims)

    Returns
    -------
    float
        ``sqrt(sum over the optimal warping path of |a_i - b_j|^2)``, in the unit of the
        inputs.
    """
    series_a, series_b = _as_series(a, 'a'), _as_series(b, 'b')
    if series_a.shape[1] != series_b.shape[1]:
        msg = f'a and b must have the same dims, got {series_a.shape} and {series_b.shape}'
        raise ValueError(msg)
    return float(dtw_ndim.distance_fast(series_a, series_b))


def dtw_path(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the optimal warping path as an (n_pairs, 2) array of index pairs (i, j)."""
    series_a, series_b = _as_series(a, 'a'), _as_series(b, 'b')
    if series_a.shape[1] != series_b.shape[1]:
        msg = f'a and b must have the same dims, got {series_a.shape} and {series_b.shape}'
        raise ValueError(msg)
    _, paths = dtw_ndim.warping_paths_fast(series_a, series_b)
    return np.asarray(dtw.best_path(paths), dtype=np.int64)


def averaged_dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Return the mean Euclidean distance between the points matched by DTW.

    This is the per-point averaged DTW error used for reporting (cm in the paper's
    figures when the inputs are converted to cm; here in the unit of the inputs).
    """
    path = dtw_path(a, b)
    series_a, series_b = _as_series(a, 'a'), _as_series(b, 'b')
    return float(np.mean(np.linalg.norm(series_a[path[:, 0]] - series_b[path[:, 1]],
                                        axis=1)))


def time_aligned_rmse(a: np.ndarray, b: np.ndarray) -> float:
    """Return the RMS Euclidean distance of two trajectories sampled at the same times."""
    series_a, series_b = _as_series(a, 'a'), _as_series(b, 'b')
    if series_a.shape != series_b.shape:
        msg = f'a and b must have the same shape, got {series_a.shape} and {series_b.shape}'
        raise ValueError(msg)
    return float(np.sqrt(np.mean(np.sum((series_a - series_b) ** 2, axis=1))))
