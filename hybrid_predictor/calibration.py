"""Calibration of predicted covariances from the person's earlier predictions (online).

The predicted covariances of a ProMP learned from a few movements are too wide or too
narrow as a whole; :class:`CovarianceCalibrator` learns one scale of the predictive
covariance (eq. 12) from the normalised innovations of the finished movements.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import chi2

from hybrid_predictor.errors import PhaseEstimationError


class CovarianceCalibrator:
    """One scale of the predicted covariances, learned from earlier innovations (online).

    After each finished movement the caller hands over the squared Mahalanobis distances
    ``d_i^2 = e_i^T C_i^-1 e_i`` of the observed points against the UNSCALED predicted
    covariances ``C_i`` (``e_i`` the error of the predicted mean). A calibrated ``C``
    gives ``d^2 ~ chi^2(dof)``; the movement's scale is the one that puts the ``level``
    quantile of its ``d^2`` where the chi-square puts it::

        s_j = quantile(d^2, level) / chi2.ppf(level, dof)

    and the scale used for the next predictions is the geometric mean of the movements'
    scales shrunk towards ``prior_scale`` with ``prior_count`` pseudo-movements::

        log s = (prior_count log prior_scale + sum_j log s_j) / (prior_count + n)

    The ``level`` quantile is fitted, not the mean of ``d^2``: the errors of one movement
    are correlated over time (a missed end point shifts the whole remainder), so their
    distribution has heavy tails, and one scale cannot put both the 50 % and the 95 %
    fractions on target; the mean of ``d^2`` would be dominated by the tails. See
    :mod:`reach_eval.evaluation` for the level used.

    Parameters
    ----------
    level : float
        Quantile matched per movement, in (0, 1).
    prior_scale : float
        Scale before any movement (> 0; 1 = the model's own covariance).
    prior_count : float
        Worth of ``prior_scale`` in movements (> 0).
    dof : int
        Dimension of each point (3 for xyz).
    min_points : int
        Movements with fewer finite distances are ignored.

    Attributes
    ----------
    scales_ : list of float
        Per-movement scales ``s_j`` so far.

    """

    def __init__(self, level: float = 0.5, prior_scale: float = 1.0,
                 prior_count: float = 1.0, dof: int = 3, min_points: int = 5) -> None:
        """Check and store the rule's parameters."""
        for name, value in (('level', level), ('prior_scale', prior_scale),
                            ('prior_count', prior_count)):
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value)
                    and value > 0.0):
                msg = f'{name}: expected a finite positive number, got {value!r}'
                raise PhaseEstimationError(msg)
        if not level < 1.0:
            msg = f'level: expected a value in (0, 1), got {level!r}'
            raise PhaseEstimationError(msg)
        if not isinstance(dof, (int, np.integer)) or dof < 1:
            msg = f'dof: expected a positive integer, got {dof!r}'
            raise PhaseEstimationError(msg)
        if not isinstance(min_points, (int, np.integer)) or min_points < 1:
            msg = f'min_points: expected a positive integer, got {min_points!r}'
            raise PhaseEstimationError(msg)
        self.level = float(level)
        self.prior_scale = float(prior_scale)
        self.prior_count = float(prior_count)
        self.dof = int(dof)
        self.min_points = int(min_points)
        self._reference = float(chi2.ppf(self.level, self.dof))
        self.scales_: list[float] = []

    def add(self, mahalanobis_sq: ArrayLike) -> float | None:
        """Add one finished movement's squared distances; return its scale (None: ignored).

        Parameters
        ----------
        mahalanobis_sq : array_like
            ``d^2`` of its observed points against the unscaled predictions (any shape;
            non-finite values are dropped).

        """
        values = np.asarray(mahalanobis_sq, dtype=np.float64).reshape(-1)
        values = values[np.isfinite(values)]
        if values.size < self.min_points:
            return None
        if np.any(values < 0.0):
            msg = 'mahalanobis_sq: expected non-negative squared distances, got a negative one'
            raise PhaseEstimationError(msg)
        scale = max(float(np.quantile(values, self.level)) / self._reference, 1e-6)
        self.scales_.append(scale)
        return scale

    def scale(self) -> float:
        """Return the covariance scale for the next prediction."""
        logs = np.log(np.asarray(self.scales_, dtype=np.float64))
        total = self.prior_count * math.log(self.prior_scale) + float(np.sum(logs))
        return float(math.exp(total / (self.prior_count + logs.size)))
