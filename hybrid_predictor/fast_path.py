"""The per-sample hot path of :class:`~hybrid_predictor.pipeline.PredictorCore`, made cheap.

Same numbers as the general code in :mod:`hybrid_predictor.promp` and
:mod:`hybrid_predictor.phase` (tests compare them to 1e-9), fewer operations:

- :class:`FastPhaseEstimator` adds one sample to the sufficient statistics with a handful
  of numpy calls (the general ``add_samples`` validates and reshapes, about 0.3 ms a call),
  factorises the candidates' posterior precisions with LAPACK ``potrf`` one by one (numpy's
  batched Cholesky copies and transposes every matrix: twice the time for 9 x 90 x 90),
  and hands out the MAP candidate's conditioned weight distribution without building a
  roll-out the caller does not use.
- :func:`rollout_point_blocks` evaluates only the 3x3 covariance blocks of each point
  (eq. 12 without ``Sigma_y``): 27 of the 81 entries of every step's 9x9 covariance, as one
  GEMM of the per-step basis outer products with the block-diagonal part of ``Sigma_w``.
  For 50 steps of a 9-D ProMP with 10 basis functions that is 0.14 MFLOP instead of 40.
- :func:`min_eigenvalue_below` tests ``C + tol I`` for positive definiteness by the
  pivots of its LDL^T factorisation, vectorised over all 3x3 blocks (instead of
  ``numpy.linalg.eigvalsh`` on each).

Pure: numpy and scipy's LAPACK wrappers only.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf, dtrtrs

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.phase import PhaseEstimate, PhaseEstimator
from hybrid_predictor.promp import inverse_from_cholesky, ProMP


class FastPhaseEstimator(PhaseEstimator):
    """:class:`PhaseEstimator` with a cheaper per-sample update and factorisation.

    Same constructor, same results. :meth:`map_conditioned` replaces ``predict(1)`` for
    callers that roll out on their own time grid.
    """

    def __init__(self, promp: ProMP, onset_time_s: float, **kwargs) -> None:
        """Set up as :class:`PhaseEstimator`."""
        super().__init__(promp, onset_time_s, **kwargs)
        self._inv_durations = 1.0 / self.durations_s

    def add_sample(self, time_s: float, position_m: ArrayLike) -> None:
        """Add one sample (see :meth:`PhaseEstimator.add_sample`), with few numpy calls."""
        y = np.asarray(position_m, dtype=np.float64).reshape(-1)
        t = float(time_s)
        if y.shape != (self.dims.size,):
            msg = f'position_m: expected shape ({self.dims.size},), got {y.shape}'
            raise PhaseEstimationError(msg)
        elapsed = t - self.onset_time_s
        if not (math.isfinite(elapsed) and math.isfinite(float(y.sum()))):
            msg = 'add_sample: expected a finite time and position, got NaN or Inf'
            raise PhaseEstimationError(msg)
        if elapsed < self._elapsed_s:
            msg = (f'add_samples: expected non-decreasing times, got {t!r} after '
                   f'{self._elapsed_s + self.onset_time_s!r}')
            raise PhaseEstimationError(msg)
        # The ProMP's own unchecked basis (clips the phases to [0, 1]), (C, K).
        phi = self.promp._basis(elapsed * self._inv_durations)
        self._gram += phi[:, :, None] * phi[:, None, :]
        self._proj += phi[:, :, None] * y
        self._weighted_sq += float(y * y @ self._inv_var)
        self._n_samples += 1
        self._elapsed_s = elapsed
        if self.minimum_jerk_kappa > 0.0:
            # The newest samples for the minimum-jerk completion's state (as add_samples).
            keep = self.state_n_fit - 1
            self._recent_t = np.append(self._recent_t[-keep:], elapsed)
            self._recent_y = np.concatenate([self._recent_y[-keep:], y[None, :]])
        self._cache = None

    def _evaluate(self) -> tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]]:
        """Return the estimate, per candidate the Cholesky factor and ``L^-1 eta``."""
        if self._cache is not None:
            return self._cache
        lam, eta = self._posterior_information()
        n_cand = self.durations_s.size
        lower = np.empty_like(lam)
        whitened = np.empty_like(eta)
        for c in range(n_cand):
            # lam[c] is symmetric: its C-order buffer is its own Fortran-order transpose,
            # so potrf on lam[c].T factorises without a copy; the upper factor of the
            # transpose is the lower factor of lam[c] (upper triangle left as garbage).
            factor, info = dpotrf(lam[c].T, lower=0, clean=0, overwrite_a=1)
            if info != 0:
                msg = ('estimate: the posterior precision is not positive definite; '
                       'increase noise_std_m or check the ProMP')
                raise PhaseEstimationError(msg)
            lower[c] = factor.T
            whitened[c] = dtrtrs(lower[c], eta[c], lower=1)[0]
        return self._finish(lower, whitened)

    def map_conditioned(self) -> tuple[ProMP, float]:
        """Return the ProMP conditioned at the MAP duration's phases, and that duration.

        The ``conditioned`` and ``duration_s`` of ``predict(n)`` (``mixture=False``)
        without its roll-out.
        """
        estimate, lower, whitened = self._evaluate()
        best = int(np.argmax(estimate.posterior))
        mean_w = dtrtrs(lower[best], whitened[best], lower=1, trans=1)[0]
        conditioned = self.promp.with_weight_distribution(
            mean_w, inverse_from_cholesky(lower[best]))
        return conditioned, estimate.duration_map_s


def block_diagonal_weight_cov(promp: ProMP, group_size: int = 3) -> NDArray[np.float64]:
    """Rearrange the point-diagonal blocks of ``Sigma_w`` for :func:`rollout_point_blocks`.

    Returns
    -------
    numpy.ndarray, shape (K*K, G*g*g)
        Entry ``[k*K + l, (j*g + a)*g + b]`` = ``Sigma_w[(j*g + a)*K + k, (j*g + b)*K + l]``.

    """
    d, k, g = promp.n_dims, promp.n_basis, group_size
    n_groups = d // g
    cov = promp.weight_cov_.reshape(n_groups, g, k, n_groups, g, k)
    index = np.arange(n_groups)
    blocks = cov[index, :, :, index, :, :]   # (G, g, K, g, K)
    return blocks.transpose(2, 4, 0, 1, 3).reshape(k * k, n_groups * g * g)


def rollout_point_blocks(promp: ProMP, phases: ArrayLike, group_size: int = 3
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mean and per-point covariance blocks at phases, as :meth:`ProMP.rollout` (eq. 12).

    Parameters
    ----------
    promp : ProMP
        A fitted (or conditioned) ProMP whose ``n_dims`` is a multiple of ``group_size``.
    phases : array_like, shape (n,)
        Phases; clipped to [0, 1] like :meth:`ProMP.basis`.
    group_size : int
        Coordinates per point (3 for xyz).

    Returns
    -------
    mean : numpy.ndarray, shape (n, D)
        m.
    blocks : numpy.ndarray, shape (n, D // group_size, group_size, group_size)
        m^2, without ``Sigma_y``.

    """
    if group_size < 1 or promp.n_dims % group_size:
        msg = f'group_size: expected a divisor of n_dims={promp.n_dims}, got {group_size}'
        raise PhaseEstimationError(msg)
    phi = promp.basis(phases)
    n, k = phi.shape
    mean = promp.mean_from_basis(phi)
    outer = (phi[:, :, None] * phi[:, None, :]).reshape(n, k * k)
    blocks = outer @ block_diagonal_weight_cov(promp, group_size)
    n_groups = promp.n_dims // group_size
    return mean, blocks.reshape(n, n_groups, group_size, group_size)


def min_eigenvalue_below(cov: NDArray[np.float64], tol: float) -> bool:
    """Return whether any symmetric 3x3 matrix in ``cov`` (..., 3, 3) has an eigenvalue < -tol.

    ``C + tol I`` is positive definite exactly when every eigenvalue of ``C`` exceeds
    ``-tol``; its LDL^T pivots decide that (all positive), vectorised over the matrices.
    ``tol`` must be > 0 and well above ``eps * trace(C)`` for the pivots to be accurate.
    """
    c = cov.reshape(-1, 9)
    xx, xy, xz, yy, yz, zz = c[:, 0], c[:, 1], c[:, 2], c[:, 4], c[:, 5], c[:, 8]
    with np.errstate(divide='ignore', invalid='ignore'):
        d1 = xx + tol
        l21, l31 = xy / d1, xz / d1
        d2 = yy + tol - l21 * xy
        l32 = (yz - l31 * xy) / d2
        d3 = zz + tol - l31 * xz - l32 * l32 * d2
        return not bool(np.all((d1 > 0.0) & (d2 > 0.0) & (d3 > 0.0)))
