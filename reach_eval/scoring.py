"""Errors of one predicted remainder against the observed one (paper Sec. 5.2.2.1).

Per trial and scored point (elbow, wrist), cm:

- averaged DTW (:func:`ioc_worker.dtw.averaged_dtw`): mean distance of the DTW-matched
  points between the predicted and the observed remainder;
- time-aligned RMSE: the prediction is linearly interpolated at the observed remainder's
  times; beyond the predicted end the last predicted point is held (and a prediction that
  ends late is cut at the observed offset);
- ellipsoid coverage (methods with a covariance): the fraction of observed remainder points
  inside the predicted 95 % ellipsoid at the same time (chi-square, 3 dof).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from ioc_worker.dtw import averaged_dtw
from reach_eval.baselines import PointPrediction
from reach_eval.errors import EvaluationError
from reach_eval.trials import ReachTrial, SCORED_INDICES

# Nominal levels of the calibration curve of the predicted ellipsoids.
CALIBRATION_LEVELS = (0.5, 0.68, 0.8, 0.9, 0.95, 0.99)


def aligned_prediction(prediction: PointPrediction, times_s: NDArray[np.float64]
                       ) -> NDArray[np.float64]:
    """Interpolate a prediction's mean at ``times_s``; hold its ends outside its axis.

    Returns
    -------
    numpy.ndarray, shape (len(times_s), P, 3)

    """
    flat = prediction.mean_m.reshape(prediction.times_s.size, -1)
    out = np.stack([np.interp(times_s, prediction.times_s, flat[:, j])
                    for j in range(flat.shape[1])], axis=1)
    return out.reshape((times_s.size,) + prediction.mean_m.shape[1:])


def mahalanobis_sq(prediction: PointPrediction, times_s: NDArray[np.float64],
                   observed_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Squared Mahalanobis distances of observed points from a prediction, (T, P).

    The covariance at an observed time is that of the first predicted step not before it
    (the last step beyond the predicted end); the mean is interpolated as for the RMSE.
    """
    if prediction.cov_m2 is None:
        msg = 'coverage: expected a prediction with a covariance, got None'
        raise EvaluationError(msg)
    index = np.clip(np.searchsorted(prediction.times_s, times_s), 0,
                    prediction.times_s.size - 1)
    diff = observed_m - aligned_prediction(prediction, times_s)
    cov = prediction.cov_m2[index]
    return np.einsum('tpi,tpi->tp', diff, np.linalg.solve(cov, diff[..., None])[..., 0])


def coverage(prediction: PointPrediction, times_s: NDArray[np.float64],
             observed_m: NDArray[np.float64],
             level: float | Sequence[float] = 0.95) -> NDArray[np.float64]:
    """Fraction of observed points inside the predicted ``level`` ellipsoids, per point.

    The covariance at an observed time is that of the first predicted step not before it
    (the last step beyond the predicted end); the mean is interpolated as for the RMSE.

    Returns
    -------
    numpy.ndarray, shape (P,) for one level, (len(level), P) for several

    """
    maha = mahalanobis_sq(prediction, times_s, observed_m)
    levels = np.atleast_1d(np.asarray(level, dtype=np.float64))
    inside = maha[None] <= chi2.ppf(levels, 3)[:, None, None]
    fractions = np.mean(inside, axis=1)
    return fractions[0] if np.ndim(level) == 0 else fractions


def score(prediction: PointPrediction, trial: ReachTrial, cut: int,
          level: float = 0.95) -> dict[str, Any]:
    """Errors of one prediction of the elbow and wrist against the observed remainder.

    Returns
    -------
    dict
        ``dtw_cm``, ``rmse_cm`` (one value per scored point), ``coverage`` at ``level``
        (or None) and, with a covariance, ``calibration``: level -> coverage per point
        at :data:`CALIBRATION_LEVELS`.

    """
    times = trial.t_s[cut + 1:]
    observed = trial.joints_m[cut + 1:][:, SCORED_INDICES]
    aligned = aligned_prediction(prediction, times)
    dtw = [100.0 * averaged_dtw(prediction.mean_m[:, p], observed[:, p])
           for p in range(len(SCORED_INDICES))]
    rmse = [100.0 * float(np.sqrt(np.mean(np.sum((aligned[:, p] - observed[:, p]) ** 2,
                                                 axis=1)))) for p in range(len(SCORED_INDICES))]
    out: dict[str, Any] = {'dtw_cm': dtw, 'rmse_cm': rmse, 'coverage': None}
    if prediction.cov_m2 is not None:
        out['coverage'] = [float(c) for c in coverage(prediction, times, observed, level)]
        table = coverage(prediction, times, observed, CALIBRATION_LEVELS)
        out['calibration'] = {str(q): [float(c) for c in row]
                              for q, row in zip(CALIBRATION_LEVELS, table)}
    return out
