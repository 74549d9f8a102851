"""Target evidence at a movement's onset: the marginal density of the onset samples (eq. 12).

The pooled target evidence conditions each target's prefix likelihood on the first
samples of the movement (``prediction.target_onset_window_s``): their density under the
target's ProMP is divided out.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf, dtrtrs

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.marginal import observed_weight_indices
from hybrid_predictor.promp import ProMP


def onset_log_density(promp: ProMP, elapsed_s: ArrayLike, positions_m: ArrayLike,
                      dims: ArrayLike, noise_std_m: ArrayLike, duration_s: float) -> float:
    """``log N(y | H mu_w, H Sigma_w H^T + Sigma_y)`` of a few onset samples (eq. 12).

    The marginal of the observed coordinates ``dims`` of the ProMP at the phases
    ``elapsed_s / duration_s``, evaluated in observation space: O((m * len(dims))^3),
    cheaper than the information form of :meth:`ProMP.log_marginal_likelihood` for the
    handful of samples of an onset window. One duration for all candidates: the onset
    sits near phase 0 for each. The observations are ordered coordinate-major, so that
    ``H = I (x) Phi`` and ``H Sigma_w H^T`` is two matrix products without transposes
    (13 samples of 6 coordinates at 250 Hz: 0.1 instead of 0.37 ms).
    """
    elapsed = np.asarray(elapsed_s, dtype=np.float64)
    phi = promp.basis_unchecked(elapsed / duration_s)   # (m, K), phases clipped to [0, 1]
    k = promp.n_basis
    obs, span = observed_weight_indices(dims, k)
    n_dims = obs.size // k
    cov_w = (promp.weight_cov_[span, span] if span is not None
             else promp.weight_cov_[np.ix_(obs, obs)])
    y = np.asarray(positions_m, dtype=np.float64)
    m = y.shape[0]
    # residual[(a, i)] = y_ia - phi_i . mu_a
    residual = (y.T - promp.weight_mean_[obs].reshape(n_dims, k) @ phi.T).reshape(-1)
    # (H Sigma H^T)[(a, i), (b, j)] = sum_kl phi_ik Sigma[(a, k), (b, l)] phi_jl
    right = (cov_w.reshape(n_dims * k * n_dims, k) @ phi.T).reshape(n_dims, k, n_dims * m)
    cov = (phi @ right).reshape(n_dims * m, n_dims * m)
    # (its diagonal through a view of the contiguous buffer: cheaper than cov.flat)
    cov.reshape(-1)[::n_dims * m + 1] += np.repeat(
        np.asarray(noise_std_m, dtype=np.float64) ** 2, m)
    # cov is symmetric: its transpose is the same matrix in Fortran order (no copy for
    # LAPACK); U^T U = cov, so U^T white = residual.
    upper, info = dpotrf(cov.T, lower=0, clean=0, overwrite_a=1)
    if info != 0:
        msg = 'onset_log_density: the onset covariance is not positive definite'
        raise PhaseEstimationError(msg)
    white = dtrtrs(upper, residual, lower=0, trans=1)[0]
    return float(-0.5 * (white @ white) - np.log(np.diagonal(upper)).sum()
                 - 0.5 * residual.size * math.log(2.0 * math.pi))


def logsumexp(values: NDArray[np.float64]) -> float:
    """Return the log of the sum of ``exp(values)``, computed without overflow."""
    top = float(np.max(values))
    return top + math.log(float(np.sum(np.exp(values - top))))
