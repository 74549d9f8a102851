"""The prior weight distribution of a ProMP split into observed and unobserved coordinates.

Observing a subset ``dims`` of the coordinates (e.g. elbow and wrist: 6 of 9), the prefix
likelihood (eq. 11 integrated over the weights with eq. 12's prior) depends only on the
marginal prior of the observed coordinates' weights ``w_O ~ N(mu_O, Sigma_OO)``. The
weights of the unobserved coordinates follow by Gaussian regression on ``w_O`` (the
observations are conditionally independent of ``w_S`` given ``w_O``)::

    w_S | w_O ~ N(mu_S + A (w_O - mu_O), Sigma_S|O),
    A = Sigma_SO Sigma_OO^-1,   Sigma_S|O = Sigma_SS - A Sigma_OS

so the conditioned distribution of all weights is ``mean = [m_O, mu_S + A (m_O - mu_O)]``,
``cov = [[C_O, C_O A^T], [A C_O, Sigma_S|O + A C_O A^T]]``
(:meth:`hybrid_predictor.phase.PhaseEstimator.map_conditioned`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any
import weakref

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.promp import ProMP


@dataclass(frozen=True, eq=False)
class ObservedMarginal:
    """The prior weight distribution split into observed (O) and unobserved (S) weights.

    Attributes
    ----------
    obs_index : numpy.ndarray of int, shape (len(dims) * K,)
        Weight indices of the observed coordinates, in the order of ``dims``.
    hidden_index : numpy.ndarray of int, shape ((D - len(dims)) * K,)
        Weight indices of the other coordinates, ascending.
    precision : numpy.ndarray, shape (n_O, n_O)
        ``Sigma_OO^-1`` (symmetrised).
    precision_mean : numpy.ndarray, shape (n_O,)
        ``Sigma_OO^-1 mu_O``.
    const : float
        ``log det Sigma_OO + mu_O^T Sigma_OO^-1 mu_O`` (the likelihood's constant).
    obs_mean, hidden_mean : numpy.ndarray
        ``mu_O`` and ``mu_S``.
    regression : numpy.ndarray, shape (n_S, n_O)
        ``A = Sigma_SO Sigma_OO^-1``.
    residual_cov : numpy.ndarray, shape (n_S, n_S)
        ``Sigma_S|O = Sigma_SS - A Sigma_OS`` (symmetrised).
    natural_order : bool
        ``obs_index`` is ascending and follows ``hidden_index`` (or there is no S), so the
        full weight vector is ``[w_S, w_O]`` and the blocks are written with slices.
    bordered_prior : numpy.ndarray, shape (n_O + 1, n_O + 1)
        ``[[Sigma_OO^-1, 0], [0, 1e300]]``, what every candidate's bordered posterior
        precision starts from (``PhaseEstimator._factor``).
    upper : numpy.ndarray of bool, shape (n_O, n_O)
        Mask of the upper triangle (to mirror ``potri``'s output).

    """

    obs_index: NDArray[np.int64]
    hidden_index: NDArray[np.int64]
    precision: NDArray[np.float64]
    precision_mean: NDArray[np.float64]
    const: float
    obs_mean: NDArray[np.float64]
    hidden_mean: NDArray[np.float64]
    regression: NDArray[np.float64]
    residual_cov: NDArray[np.float64]
    natural_order: bool
    bordered_prior: NDArray[np.float64]
    upper: NDArray[np.bool_]


# Per ProMP object: (weight_mean_, weight_cov_) it was computed from, and one marginal per
# dims. Weak keys: conditioned copies (ProMP.with_weight_distribution) never inherit it.
_MARGINALS: weakref.WeakKeyDictionary[ProMP, tuple[Any, Any, dict]] = weakref.WeakKeyDictionary()


def observed_marginal(promp: ProMP, dims: ArrayLike) -> ObservedMarginal:
    """Return the split of ``promp``'s weight distribution for observed ``dims`` (cached).

    The cache is keyed by the ProMP object and checked against the identity of its
    ``weight_mean_`` and ``weight_cov_`` arrays (a refit replaces them).

    Parameters
    ----------
    promp : ProMP
        Fitted.
    dims : array_like of int
        Distinct observed coordinates.

    Raises
    ------
    PhaseEstimationError
        ``Sigma_OO`` is not positive definite.

    """
    key = tuple(int(d) for d in np.asarray(dims).reshape(-1))
    entry = _MARGINALS.get(promp)
    if entry is None or entry[0] is not promp.weight_mean_ or entry[1] is not promp.weight_cov_:
        entry = (promp.weight_mean_, promp.weight_cov_, {})
        _MARGINALS[promp] = entry
    cached = entry[2].get(key)
    if cached is None:
        cached = _split(promp, np.asarray(key, dtype=np.int64))
        entry[2][key] = cached
    return cached


# Per (dims, n_basis): the observed weight indices and their slice when contiguous.
_OBSERVED_WEIGHTS: dict[tuple[bytes, int], tuple[NDArray[np.int64], slice | None]] = {}


def observed_weight_indices(dims: ArrayLike, n_basis: int
                            ) -> tuple[NDArray[np.int64], slice | None]:
    """Return the weight indices of coordinates ``dims`` (in that order), and their slice.

    Weight ``d * K + k`` belongs to coordinate ``d`` and basis function ``k``; the slice
    is None unless the indices are one ascending run. Cached per ``(dims, n_basis)``.
    """
    indices = np.asarray(dims, dtype=np.int64).reshape(-1)
    key = (indices.tobytes(), int(n_basis))   # (a cheaper key than a tuple of ints)
    cached = _OBSERVED_WEIGHTS.get(key)
    if cached is None:
        obs = (indices[:, None] * key[1] + np.arange(key[1])[None, :]).reshape(-1)
        obs.flags.writeable = False   # shared by every caller
        contiguous = bool(np.all(np.diff(obs) == 1))
        cached = (obs, slice(int(obs[0]), int(obs[-1]) + 1) if contiguous else None)
        _OBSERVED_WEIGHTS[key] = cached
    return cached


def _split(promp: ProMP, dims: NDArray[np.int64]) -> ObservedMarginal:
    obs, run = observed_weight_indices(dims, promp.n_basis)
    hidden = np.setdiff1d(np.arange(promp.n_weights), obs)
    mean, cov = promp.weight_mean_, promp.weight_cov_
    # One ascending run of weights (run), after every hidden one.
    natural = run is not None and (hidden.size == 0 or int(obs[0]) == hidden.size)
    if hidden.size == 0 and np.array_equal(obs, np.arange(promp.n_weights)):
        # All observed: the ProMP's own cached precision.
        precision, precision_mean = promp.weight_precision()
    else:
        try:
            factor = cho_factor(cov[np.ix_(obs, obs)], lower=True, check_finite=False)
        except np.linalg.LinAlgError as err:
            msg = ('observed_marginal: the prior covariance of the observed weights is not '
                   'positive definite; check the ProMP')
            raise PhaseEstimationError(msg) from err
        precision = cho_solve(factor, np.eye(obs.size), check_finite=False)
        precision = 0.5 * (precision + precision.T)
        precision_mean = precision @ mean[obs]
    _, logdet_precision = np.linalg.slogdet(precision)
    const = -logdet_precision + float(mean[obs] @ precision_mean)
    if hidden.size:
        # A = Sigma_SO Sigma_OO^-1; Sigma_S|O = Sigma_SS - A Sigma_OS (Schur complement).
        regression = cov[np.ix_(hidden, obs)] @ precision
        residual = cov[np.ix_(hidden, hidden)] - regression @ cov[np.ix_(obs, hidden)]
        residual = 0.5 * (residual + residual.T)
    else:
        regression = np.empty((0, obs.size))
        residual = np.empty((0, 0))
    bordered = np.zeros((obs.size + 1, obs.size + 1))
    bordered[:obs.size, :obs.size] = precision
    bordered[obs.size, obs.size] = 1e300
    return ObservedMarginal(
        obs_index=obs, hidden_index=hidden, precision=precision,
        precision_mean=precision_mean, const=const, obs_mean=mean[obs].copy(),
        hidden_mean=mean[hidden].copy(), regression=regression, residual_cov=residual,
        natural_order=natural, bordered_prior=bordered,
        upper=np.triu(np.ones((obs.size, obs.size), dtype=bool)))
