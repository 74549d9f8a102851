"""The per-sample hot path of :class:`~hybrid_predictor.pipeline.PredictorCore`, made cheap.

Same numbers as the general code in :mod:`hybrid_predictor.promp` and
:mod:`hybrid_predictor.phase` (tests compare them to 1e-9), fewer operations:

- :class:`FastPhaseEstimator` adds one sample to the sufficient statistics with a handful
  of numpy calls (the general ``add_samples`` validates and reshapes, about 0.3 ms a call),
  builds every candidate's posterior precision with one broadcast add (one basis shared by
  all coordinates and a diagonal ``Sigma_y``: ``H^T R^-1 H = diag(r) (x) G_c``, ``G_c`` the
  candidate's K x K Gram matrix), factorises them with LAPACK ``potrf`` in place, one by
  one (numpy's batched Cholesky copies and transposes every matrix), and hands out the MAP
  candidate's conditioned weight distribution without building a roll-out the caller does
  not use.
- Observing a subset of the coordinates (``dims``, e.g. elbow and wrist: 6 of 9), the
  prefix likelihood (eq. 12 integrated over the prefix) depends only on the MARGINAL prior
  of the observed coordinates' weights ``w_O ~ N(mu_O, Sigma_OO)``, so the estimator
  factorises the (len(dims) K)^2 posterior precision of ``w_O`` (60 x 60 instead of
  90 x 90, a third of the ``potrf`` cost). The weights of the unobserved coordinates
  follow exactly by Gaussian regression on ``w_O`` (the observations are conditionally
  independent of ``w_S`` given ``w_O``)::

      w_S | w_O ~ N(mu_S + A (w_O - mu_O), Sigma_S|O),
      A = Sigma_SO Sigma_OO^-1,   Sigma_S|O = Sigma_SS - A Sigma_OS

  so the conditioned 9-D distribution (eq. 11 with ``H`` on the observed coordinates only)
  is ``mean = [m_O, mu_S + A (m_O - mu_O)]``, ``cov = [[C_O, C_O A^T], [A C_O,
  Sigma_S|O + A C_O A^T]]``: one extra small product, only for the MAP candidate.
  :class:`~hybrid_predictor.phase.PhaseEstimator` with the same ``dims`` gives the same
  numbers the general way (90 x 90 posterior, tests to 1e-9).
- :func:`rollout_point_blocks` evaluates only the 3x3 covariance blocks of each point
  (eq. 12 without ``Sigma_y``): 27 of the 81 entries of every step's 9x9 covariance, as one
  GEMM of the per-step basis outer products with the block-diagonal part of ``Sigma_w``.
  For 50 steps of a 9-D ProMP with 10 basis functions that is 0.14 MFLOP instead of 40.
  :func:`roll_out_targets` does it, and the minimum-jerk completion, for all the targets
  of a mixture at once: one basis evaluation, one product per quantity, the observed
  state fitted once (two targets: 0.71 -> 0.51 ms on this 2-core machine), and
  :func:`add_sample_to_each` gives one sample to all the estimators of a movement (its
  targets' and the pooled evidence's) with one basis evaluation over all their grids.
- :func:`min_eigenvalue_below` tests ``C + tol I`` for positive definiteness by the
  pivots of its LDL^T factorisation, vectorised over all 3x3 blocks (instead of
  ``numpy.linalg.eigvalsh`` on each).
- The minimum-jerk completion (:meth:`FastPhaseEstimator.complete_minimum_jerk`) fits the
  state's velocity in closed form (normal equations of the scaled quadratic, instead of
  ``numpy.polynomial.polynomial.polyfit``) and evaluates the quintic as one product of
  the time powers with its coefficients.

Pure: numpy and scipy's LAPACK wrappers only.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any, Sequence
import weakref

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dpotrf, dpotri, dtrtrs

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.minimum_jerk import quintic_from_velocity
from hybrid_predictor.phase import checked_samples, PhaseEstimate, PhaseEstimator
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
        precision starts from (:meth:`FastPhaseEstimator._evaluate`).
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
        # All observed: the ProMP's own cached precision, as PhaseEstimator uses it.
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


class FastPhaseEstimator(PhaseEstimator):
    """:class:`PhaseEstimator` with a cheaper per-sample update and factorisation.

    Same constructor, same results (for any ``dims``; see the module docstring for how a
    subset of observed coordinates is handled). :meth:`map_conditioned` replaces
    ``predict(1)`` for callers that roll out on their own time grid.
    """

    def __init__(self, promp: ProMP, onset_time_s: float, *, map_full_every: int = 1,
                 **kwargs) -> None:
        """Set up as :class:`PhaseEstimator`, plus the observed coordinates' marginal.

        ``map_full_every``: :meth:`map_conditioned` evaluates every candidate duration on
        every ``map_full_every``-th sample; in between it climbs to a neighbouring
        candidate while that is more probable, on its first call from the prior's mode
        (1: always every candidate).
        """
        if not isinstance(map_full_every, (int, np.integer)) or map_full_every < 1:
            msg = f'map_full_every: expected a positive integer, got {map_full_every!r}'
            raise PhaseEstimationError(msg)
        super().__init__(promp, onset_time_s, **kwargs)
        self.map_full_every = int(map_full_every)
        self._inv_durations = 1.0 / self.durations_s
        top = float(np.max(self.log_prior))
        #: ``log_prior`` normalised over the grid (the pipeline's target evidence).
        self.normalised_log_prior = self.log_prior - (
            top + math.log(float(np.sum(np.exp(self.log_prior - top)))))
        # Phase 1 (the conditioned end point) and the step of the state's derivative.
        self._phi_end = promp._basis(np.ones(1))

    def _reset_statistics(self) -> None:
        """As :meth:`PhaseEstimator._reset_statistics`, and forget the MAP climb's state."""
        super()._reset_statistics()
        self._map_index: int | None = None
        self._map_full_at = self._map_seen = 0

    def _set_prior_information(self) -> None:
        """Use the observed coordinates' marginal (cached per ProMP, no 90-D work)."""
        self._marginal = observed_marginal(self.promp, self.dims)
        self._const = self._marginal.const

    def add_sample(self, time_s: float, position_m: ArrayLike) -> None:
        """Add one sample (see :meth:`PhaseEstimator.add_sample`), with few numpy calls."""
        y, elapsed = self._checked_sample(time_s, position_m)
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
            self._recent_t = np.concatenate([self._recent_t[-keep:], np.array([elapsed])])
            self._recent_y = np.concatenate([self._recent_y[-keep:], y[None, :]])
        self._cache = None

    def _checked_sample(self, time_s: float, position_m: ArrayLike
                        ) -> tuple[NDArray[np.float64], float]:
        """Return one sample's position (float64) and time since the onset, checked."""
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
        return y, elapsed

    def _evaluate(self) -> tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]]:
        """Return the estimate, per candidate the Cholesky factor and ``L^-1 eta``.

        The factors are of the observed weights' posterior precision
        ``Lambda_c = Sigma_OO^-1 + diag(r) (x) G_c`` (eq. 11 in information form), lower
        triangle valid, upper triangle garbage.
        """
        if self._cache is not None:
            return self._cache
        if self._n_samples == 0:
            msg = 'estimate: expected at least one sample since the onset, got none'
            raise PhaseEstimationError(msg)
        size = self._marginal.precision.shape[0]
        bordered = self._factor(self._marginal.precision_mean[None, :])
        return self._finish(bordered[:, :size, :size], bordered[:, size, :size])

    def _factor(self, prior_information: NDArray[np.float64],
                candidates: NDArray[np.int64] | None = None) -> NDArray[np.float64]:
        """Factorise every candidate's posterior precision, bordered by information rows.

        ``prior_information`` (J, S): prior information vectors ``Sigma_OO^-1 mu_j`` of J
        means under this estimator's prior covariance (one: its own). Returns (C, S + J,
        S + J) whose lower triangle holds ``L_c`` (``L_c L_c^T = Lambda_c``) and, in the
        last J rows, ``(L_c^-1 eta_jc)^T``; the rest is garbage. ``candidates``: only
        these candidate durations (indices), in this order (None: all).
        """
        marginal = self._marginal
        gram, proj = self._gram, self._proj
        if candidates is not None:
            gram, proj = gram[candidates], proj[candidates]
        n_cand, k = gram.shape[0], self.promp.n_basis
        size = marginal.precision.shape[0]
        n_rows = prior_information.shape[0]
        n = size + n_rows
        # Per candidate the bordered matrix [[Lambda_c, .], [eta_c^T, s I]] (lower
        # triangle; C order): its Cholesky factor's last rows are (L^-1 eta_jc)^T, so one
        # potrf gives the factor and the whitened information vectors without a
        # triangular solve. s = 1e300 keeps the last pivots positive whatever |L^-1 eta|^2
        # is; they are unused.
        bordered = np.empty((n_cand, n, n))
        if n_rows == 1:
            bordered[...] = marginal.bordered_prior
        else:
            bordered[...] = 0.0
            bordered[:, :size, :size] = marginal.precision
            bordered[:, size:, size:] = 1e300 * np.eye(n_rows)
        # Lambda_c = Sigma_OO^-1 + diag(r) (x) G_c: the Gram matrices go onto the diagonal
        # K x K blocks, all at once through a strided view of them, (C, len(dims), K, K).
        # (numpy.ndarray on the buffer is as_strided without its Python set-up, 5 us.)
        step = bordered.itemsize
        diagonal_blocks = np.ndarray(
            (n_cand, self.dims.size, k, k), dtype=np.float64, buffer=bordered,
            strides=(n * n * step, k * (n + 1) * step, n * step, step))
        diagonal_blocks += self._inv_var[:, None, None] * gram[:, None]
        data = (proj * self._inv_var).transpose(0, 2, 1).reshape(n_cand, size)
        bordered[:, size:, :size] = prior_information[None, :, :] + data[:, None, :]
        for c in range(n_cand):
            # bordered[c] is symmetric where it matters: its C-order buffer read in Fortran
            # order is its transpose, whose upper triangle is the lower one here, so potrf
            # on bordered[c].T factorises in place; the upper factor U read in C order is
            # the lower factor L = U^T (upper triangle left as garbage).
            column_major = bordered[c].T
            factor, info = dpotrf(column_major, lower=0, clean=0, overwrite_a=1)
            if info != 0 and info <= size:
                msg = ('estimate: the posterior precision is not positive definite; '
                       'increase noise_std_m or check the ProMP')
                raise PhaseEstimationError(msg)
            if factor is not column_major:   # not in place (never seen): copy back
                bordered[c] = factor.T
        return bordered

    def log_likelihoods(self, observed_means: ArrayLike) -> NDArray[np.float64]:
        """Return the prefix log-likelihood per mean and candidate duration, (J, C).

        Eq. 12 integrated over the prefix, as ``estimate().log_likelihood``, for each row
        of ``observed_means`` (J, S: the observed weights' means, in this estimator's
        observed order ``observed_marginal(...).obs_index``) under this estimator's prior
        covariance. For models that share one covariance and differ in their means (the
        pipeline's pooled target evidence) this is one factorisation per candidate for all
        of them, on this estimator's candidate grid.
        """
        if self._n_samples == 0:
            msg = 'log_likelihoods: expected at least one sample since the onset, got none'
            raise PhaseEstimationError(msg)
        marginal = self._marginal
        means = np.asarray(observed_means, dtype=np.float64)
        information = means @ marginal.precision
        logdet_precision = float(marginal.obs_mean @ marginal.precision_mean) - marginal.const
        const = -logdet_precision + np.einsum('js,js->j', means, information)
        bordered = self._factor(information)
        size = marginal.precision.shape[0]
        logdet_post = 2.0 * np.log(np.diagonal(bordered[:, :size, :size], axis1=1,
                                               axis2=2)).sum(axis=1)
        whitened = bordered[:, size:, :size]
        quad = (self._weighted_sq + const[:, None]
                - np.einsum('cjs,cjs->jc', whitened, whitened))
        n_obs = self._n_samples * self.dims.size
        return -0.5 * (n_obs * math.log(2.0 * math.pi)
                       + self._n_samples * self._logdet_noise_per_sample
                       + logdet_post[None, :] + quad)

    def map_conditioned(self) -> tuple[ProMP, float]:
        """Return the ProMP conditioned at the MAP duration's phases, and that duration.

        The ``conditioned`` and ``duration_s`` of ``predict(n)`` (``mixture=False``)
        without its roll-out. Between full evaluations (``map_full_every``) the MAP is
        found by climbing over neighbouring candidates, a third of the factorisations:
        on the first call from the prior's mode, then from the previous MAP. It is the
        grid's MAP whenever the posterior over the grid has one mode or the MAP stays in
        the previous one's (on the bundled bag's stream at 250 Hz: every one of 2833
        samples). Every candidate is evaluated on every ``map_full_every``-th sample and
        when several samples came since the previous call.
        """
        # Full on schedule, and when more than one sample came since the last MAP (a
        # pruned target's estimator catching up): the old MAP may be far from the new.
        first = self._map_index is None
        full_due = not first and (self._n_samples - self._map_full_at >= self.map_full_every
                                  or self._n_samples - self._map_seen > 1)
        self._map_seen = self._n_samples
        if self._cache is not None or full_due or (first and self.map_full_every == 1):
            estimate, lower, whitened = self._evaluate()
            best = int(np.argmax(estimate.posterior))
            self._map_index, self._map_full_at = best, self._n_samples
            return self._conditioned(lower[best], whitened[best]), estimate.duration_map_s
        if first:
            # The first samples of a movement say little about its duration: the posterior
            # is near the prior, a Gaussian in the duration, whose mode starts the climb.
            self._map_index, self._map_full_at = int(np.argmax(self.log_prior)), self._n_samples
        best, lower, whitened = self._climb(self._map_index)
        self._map_index = best
        return self._conditioned(lower, whitened), float(self.durations_s[best])

    def _climb(self, start: int) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
        """Return the local MAP candidate from ``start``, its factor and ``L^-1 eta``."""
        size = self._marginal.precision.shape[0]
        n_cand = self.durations_s.size
        known: dict[int, tuple[float, NDArray[np.float64], NDArray[np.float64]]] = {}

        def evaluate(indices: list[int]) -> None:
            todo = [i for i in indices if 0 <= i < n_cand and i not in known]
            if not todo:
                return
            chosen = np.asarray(todo)
            bordered = self._factor(self._marginal.precision_mean[None, :], chosen)
            lower, whitened = bordered[:, :size, :size], bordered[:, size, :size]
            log_post = (self.evidence_weight * self._log_likelihood(lower, whitened)
                        + self.log_prior[chosen])
            for j, i in enumerate(todo):
                known[i] = (float(log_post[j]), lower[j], whitened[j])

        best = start
        evaluate([best - 1, best, best + 1])
        while True:
            # Move only to a strictly more probable neighbour (ties stay put).
            step = max((i for i in (best - 1, best + 1) if i in known),
                       key=lambda i: known[i][0], default=best)
            if known[step][0] <= known[best][0]:
                return best, known[best][1], known[best][2]
            best = step
            evaluate([best - 1, best + 1])

    def _conditioned(self, lower: NDArray[np.float64],
                     whitened: NDArray[np.float64]) -> ProMP:
        """Return the ProMP conditioned on the prefix, all coordinates (eq. 11).

        ``lower`` and ``whitened`` of one candidate from :meth:`_evaluate`; the unobserved
        coordinates' weights by the regression of the module docstring.
        """
        upper = lower.T   # Fortran-contiguous view: Lambda = U^T U with U = L^T
        mean_obs = dtrtrs(upper, whitened, lower=0, trans=0)[0]
        inverse, info = dpotri(upper, lower=0)
        if info != 0:
            msg = 'conditioning: the posterior precision is singular; check the ProMP'
            raise PhaseEstimationError(msg)
        # potri fills the upper triangle only.
        cov_obs = np.where(self._marginal.upper, inverse, inverse.T)
        marginal = self._marginal
        if marginal.hidden_index.size == 0:
            if marginal.natural_order:
                return self.promp.with_weight_distribution(mean_obs, cov_obs)
            order = np.argsort(marginal.obs_index)
            return self.promp.with_weight_distribution(mean_obs[order],
                                                       cov_obs[np.ix_(order, order)])
        a = marginal.regression
        mean_hidden = marginal.hidden_mean + a @ (mean_obs - marginal.obs_mean)
        cov_obs_hidden = cov_obs @ a.T
        cov_hidden = marginal.residual_cov + a @ cov_obs_hidden
        n_weights = self.promp.n_weights
        mean = np.empty(n_weights)
        cov = np.empty((n_weights, n_weights))
        if marginal.natural_order:
            h = marginal.hidden_index.size
            mean[:h], mean[h:] = mean_hidden, mean_obs
            cov[:h, :h] = cov_hidden
            cov[h:, h:] = cov_obs
            cov[h:, :h] = cov_obs_hidden
            cov[:h, h:] = cov_obs_hidden.T
        else:
            obs, hidden = marginal.obs_index, marginal.hidden_index
            mean[obs], mean[hidden] = mean_obs, mean_hidden
            cov[np.ix_(obs, obs)] = cov_obs
            cov[np.ix_(hidden, hidden)] = cov_hidden
            cov[np.ix_(obs, hidden)] = cov_obs_hidden
            cov[np.ix_(hidden, obs)] = cov_obs_hidden.T
        return self.promp.with_weight_distribution(mean, cov)

    @staticmethod
    def _mean_at(conditioned: ProMP, phases: NDArray[np.float64]) -> NDArray[np.float64]:
        """As :meth:`PhaseEstimator._mean_at`, on the ProMP's unchecked basis."""
        return conditioned.mean_from_basis(conditioned._basis(phases))

    def _recent_slope(self) -> NDArray[np.float64]:
        """As :meth:`PhaseEstimator._recent_slope`, in closed form (:func:`_slope_at_last`)."""
        return _slope_at_last(self._recent_t, self._recent_y)

    def _end_of(self, conditioned: ProMP) -> NDArray[np.float64]:
        """As :meth:`PhaseEstimator._end_of`, on the basis at phase 1 computed once."""
        return conditioned.mean_from_basis(self._phi_end)[0]

    @staticmethod
    def _completion(position: NDArray[np.float64], velocity: NDArray[np.float64],
                    end: NDArray[np.float64], remaining_s: float,
                    offsets_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """As :meth:`PhaseEstimator._completion`, in closed form (quintic_from_velocity)."""
        return quintic_from_velocity(position, velocity, end, remaining_s, offsets_s)


def add_sample_to_each(estimators: Sequence[FastPhaseEstimator], time_s: float,
                       position_m: ArrayLike) -> None:
    """Add one sample to several estimators: ``e.add_sample(time_s, position_m)`` for each.

    The same numbers, batched for estimators of one basis observing the same coordinates
    (the targets of one movement and their pooled evidence): one basis evaluation over all
    their candidate grids, one product each for the Gram and projection updates, one
    weighted square, and the recent samples of the minimum-jerk state built once and
    shared by the estimators that held the same ones (they are replaced on every add,
    never written in place). Other estimators get their own :meth:`add_sample`.
    """
    batched = _batchable(estimators, lambda e: e.add_sample(time_s, position_m))
    if not batched:
        return
    first = batched[0]
    # Every estimator's checks before any of them changes.
    checked = [e._checked_sample(time_s, position_m) for e in batched]
    y = checked[0][0]
    elapsed = [value for _, value in checked]
    phi = first.promp._basis(np.concatenate(
        [value * e._inv_durations for e, value in zip(batched, elapsed)]))
    gram = phi[:, :, None] * phi[:, None, :]
    proj = phi[:, :, None] * y
    y_sq = y * y
    _add_statistics(batched, gram, proj, lambda inv_var: float(y_sq @ inv_var), elapsed, 1)
    # The recent samples before this one of the first estimator that keeps them, and
    # after: (keep, old t, old y, new t, new y).
    recent: tuple[int, Any, Any, Any, Any] | None = None
    for estimator, value in zip(batched, elapsed):
        if estimator.minimum_jerk_kappa > 0.0:
            keep = estimator.state_n_fit - 1
            old_t, old_y = estimator._recent_t, estimator._recent_y
            if (recent is not None and recent[0] == keep and value == recent[3][-1]
                    and _same(old_t, recent[1]) and _same(old_y, recent[2])):
                estimator._recent_t, estimator._recent_y = recent[3], recent[4]
            else:
                new_t = np.concatenate([old_t[-keep:], np.array([value])])
                new_y = np.concatenate([old_y[-keep:], y[None, :]])
                estimator._recent_t, estimator._recent_y = new_t, new_y
                if recent is None:
                    recent = (keep, old_t, old_y, new_t, new_y)


def add_samples_to_each(estimators: Sequence[FastPhaseEstimator], times_s: ArrayLike,
                        positions_m: ArrayLike) -> None:
    """Add several samples to several estimators: ``e.add_samples(...)`` for each.

    As :func:`add_sample_to_each`, for the samples before a movement was detected that
    every new estimator of the movement takes at its first prediction: one validation,
    one basis evaluation and one product each for the Gram and projection updates over
    all the estimators' candidate grids; the same numbers as their own ``add_samples``.
    """
    batched = _batchable(estimators, lambda e: e.add_samples(times_s, positions_m))
    if not batched:
        return
    first = batched[0]
    times, positions = checked_samples(times_s, positions_m, first.dims.size)
    if times.size == 0:
        return
    elapsed = [times - e.onset_time_s for e in batched]
    for estimator, values in zip(batched, elapsed):
        if values[0] < estimator._elapsed_s or (values[1:] < values[:-1]).any():
            msg = (f'add_samples: expected non-decreasing times, got {times[0]!r} after '
                   f'{estimator._elapsed_s + estimator.onset_time_s!r}')
            raise PhaseEstimationError(msg)
    # Phases of every sample under every candidate of every estimator, (sum C, m).
    phases = np.concatenate([values[None, :] / e.durations_s[:, None]
                             for e, values in zip(batched, elapsed)])
    k = first.promp.n_basis
    phi = first.promp._basis(phases.reshape(-1)).reshape(phases.shape[0], times.size, k)
    phi_t = phi.transpose(0, 2, 1)
    gram = np.matmul(phi_t, phi)
    proj = np.matmul(phi_t, positions)
    squares = positions * positions
    _add_statistics(batched, gram, proj, lambda inv_var: float((squares * inv_var).sum()),
                    [float(values[-1]) for values in elapsed], times.size)
    recent: tuple[int, Any, Any, Any, Any] | None = None
    for estimator, values in zip(batched, elapsed):
        if estimator.minimum_jerk_kappa > 0.0:
            keep = estimator.state_n_fit
            old_t, old_y = estimator._recent_t, estimator._recent_y
            if (recent is not None and recent[0] == keep and _same(values, recent[4])
                    and _same(old_t, recent[1]) and _same(old_y, recent[2])):
                estimator._recent_t, estimator._recent_y = recent[3]
            else:
                new = (np.concatenate([old_t, values])[-keep:],
                       np.concatenate([old_y, positions])[-keep:])
                estimator._recent_t, estimator._recent_y = new
                if recent is None:
                    recent = (keep, old_t, old_y, new, values)


def _add_statistics(batched: Sequence[FastPhaseEstimator], gram: NDArray[np.float64],
                    proj: NDArray[np.float64], weighted_sq: Any, elapsed_s: Sequence[float],
                    n_added: int) -> None:
    """Add stacked per-candidate Gram and projection updates to each estimator's statistics.

    ``gram`` and ``proj`` hold every estimator's candidates in turn; ``weighted_sq`` gives
    the weighted square of the samples for an inverse noise variance (computed once for
    all estimators that share the first one's); ``elapsed_s``: each one's newest time.
    """
    first_inv_var = batched[0]._inv_var
    shared_sq = weighted_sq(first_inv_var)
    start = 0
    for estimator, value in zip(batched, elapsed_s):
        stop = start + estimator.durations_s.size
        estimator._gram += gram[start:stop]
        estimator._proj += proj[start:stop]
        start = stop
        inv_var = estimator._inv_var
        estimator._weighted_sq += (shared_sq if _same(inv_var, first_inv_var)
                                   else weighted_sq(inv_var))
        estimator._n_samples += n_added
        estimator._elapsed_s = value
        estimator._cache = None


def _batchable(estimators: Sequence[FastPhaseEstimator],
               alone: Any) -> list[FastPhaseEstimator]:
    """Return the estimators that share the first one's basis and observed coordinates.

    Each other estimator is handed to ``alone`` (its own add). A single batchable
    estimator is handed to ``alone`` too (nothing to share), and the list is then empty.
    """
    if not estimators:
        return []
    first = estimators[0]
    k, width, dims = first.promp.n_basis, first.promp._inv_width, first.dims
    batched = [first]
    for estimator in estimators[1:]:
        if (estimator.promp.n_basis == k and estimator.promp._inv_width == width
                and _same(estimator.dims, dims)):
            batched.append(estimator)
        else:
            alone(estimator)
    if len(batched) == 1:
        alone(first)
        return []
    return batched


def _same(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Return whether two arrays are one object or hold the same shape and values."""
    return a is b or (a.shape == b.shape and bool(np.array_equal(a, b)))


def _slope_at_last(t: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Slope at the newest sample of the least-squares quadratic (linear for two samples).

    The fit of :meth:`PhaseEstimator._recent_slope` (``polyfit`` in time relative to the newest
    sample), solved by the normal equations of the time scaled to [-1, 0], which keeps
    them well conditioned (``polyfit`` scales its columns the same way); the slope is the
    middle row of their inverse (cofactors) times the moments of ``y``, i.e. one weight per
    sample (``c10 + c11 s + c12 s^2``) times ``y``. The moments of the few (state_n_fit)
    scaled times are summed in Python floats: fewer numpy calls than their arrays.
    """
    if t.size < 3:
        return (y[-1] - y[0]) / (t[-1] - t[0])
    newest = float(t[-1])
    scale = newest - float(t[0])
    s = [(x - newest) / scale for x in t.tolist()]
    s2 = [x * x for x in s]
    m0, m1, m2 = float(len(s)), math.fsum(s), math.fsum(s2)
    m3 = math.fsum([a * b for a, b in zip(s, s2)])
    m4 = math.fsum([x * x for x in s2])
    # Middle row of the inverse of [[m0, m1, m2], [m1, m2, m3], [m2, m3, m4]] (symmetric).
    c10, c11, c12 = -(m1 * m4 - m2 * m3), m0 * m4 - m2 * m2, -(m0 * m3 - m1 * m2)
    det = m0 * (m2 * m4 - m3 * m3) + m1 * c10 + m2 * (m1 * m3 - m2 * m2)
    norm = det * scale
    weights = np.array([(c10 + c11 * a + c12 * b) / norm for a, b in zip(s, s2)])
    return weights @ y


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


# Rows: the t^3, t^4, t^5 coefficients (times T^3, T^4, T^5) of the rest-to-rest part of a
# quintic from [d, -v T] (quintic_from_velocity).
_QUINTIC_FROM_GAPS = np.array([[10.0, -4.0], [-15.0, 7.0], [6.0, -3.0]])


def roll_out_targets(estimators: Sequence[FastPhaseEstimator], conditioned: Sequence[ProMP],
                     durations_s: Sequence[float], times_s: NDArray[np.float64],
                     group_size: int = 3) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Roll out and complete several targets' conditioned ProMPs on one time grid, batched.

    For each target j the same numbers as :func:`rollout_point_blocks` at the phases
    ``min(times_s / durations_s[j], 1)`` followed by
    ``estimators[j].complete_minimum_jerk(times_s, ...)`` (eq. 12 and the minimum-jerk
    completion), with one basis evaluation for every target's roll-out, state and end point,
    one product each for the means, the covariance blocks and the quintics, and the observed
    state (newest sample, fitted velocity) computed once when the estimators hold the same
    recent samples (the targets of one movement). This is the pipeline's mixture over
    targets: about a hundred numpy calls per target become about a hundred in all.

    Parameters
    ----------
    estimators : sequence of FastPhaseEstimator
        Per target, the estimator whose MAP gave ``conditioned[j]`` (its samples give the
        completion's start state, its ProMP the completion's weight).
    conditioned : sequence of ProMP
        Per target, the ProMP conditioned on the prefix; one basis (``n_basis``, width) and
        ``n_dims`` for all (else they are rolled out one by one, same numbers).
    durations_s : sequence of float
        Per target, the duration of its roll-out's phases, s.
    times_s : numpy.ndarray, shape (n,)
        Times since the onset, s, after the newest sample.
    group_size : int
        Coordinates per point (3 for xyz).

    Returns
    -------
    means_m : numpy.ndarray, shape (J, n, D)
    blocks_m2 : numpy.ndarray, shape (J, n, D // group_size, group_size, group_size)

    """
    first = conditioned[0]
    d, k, g = first.n_dims, first.n_basis, group_size
    n_targets, n = len(conditioned), times_s.size
    if any((c.n_dims, c.n_basis, c._inv_width) != (d, k, first._inv_width)
           for c in conditioned[1:]):
        return _roll_out_one_by_one(estimators, conditioned, durations_s, times_s, g)
    if g < 1 or d % g:
        msg = f'group_size: expected a divisor of n_dims={d}, got {g}'
        raise PhaseEstimationError(msg)
    durations = np.array([float(x) for x in durations_s])
    nows = np.array([max(e._elapsed_s, 0.0) for e in estimators])
    # Per target: the n roll-out phases, the state's three (now and +-1e-4, as
    # PhaseEstimator.state_now) and the end (phase 1); _basis clips them to [0, 1].
    state_step = 1e-4
    phases = np.empty((n_targets, n + 4))
    phases[:, :n] = times_s[None, :] / durations[:, None]
    if not math.isfinite(float(phases[:, :n].sum())):
        msg = 'roll-out: expected finite phases, got NaN or Inf (check the durations)'
        raise PhaseEstimationError(msg)
    around = np.minimum(np.maximum(
        (nows / durations)[:, None] + np.array([-state_step, 0.0, state_step]), 0.0), 1.0)
    phases[:, n:n + 3] = around
    phases[:, n + 3] = 1.0
    phi = first._basis(phases.reshape(-1)).reshape(n_targets, n + 4, k)
    weights = np.array([c.weight_mean_ for c in conditioned]).reshape(n_targets, d, k)
    points = phi @ weights.transpose(0, 2, 1)                        # (J, n + 4, D)
    mean = points[:, :n]
    # The point-diagonal blocks of every target's Sigma_w (block_diagonal_weight_cov).
    n_groups = d // g
    index = np.arange(n_groups)
    cov = np.array([c.weight_cov_ for c in conditioned]).reshape(
        n_targets, n_groups, g, k, n_groups, g, k)
    block_cov = cov[:, index, :, :, index, :, :]                     # (G, J, g, K, g, K)
    block_cov = block_cov.transpose(1, 3, 5, 0, 2, 4).reshape(
        n_targets, k * k, n_groups * g * g)
    rolled = phi[:, :n]
    outer = (rolled[:, :, :, None] * rolled[:, :, None, :]).reshape(n_targets, n, k * k)
    blocks = (outer @ block_cov).reshape(n_targets, n, n_groups, g, g)
    beta_list = [e.minimum_jerk_weight(float(now / duration))
                 for e, now, duration in zip(estimators, nows, durations)]
    if max(beta_list) <= 0.0:
        return mean, blocks
    # The completion's start state (PhaseEstimator.state_now) and end (phase 1).
    position = points[:, n + 1].copy()
    span = around[:, 2] - around[:, 0]
    ended = span <= 0.0
    divisor = np.where(ended, 1.0, span) * durations
    velocity = (points[:, n + 2] - points[:, n]) / divisor[:, None]
    # Past the end (all three phases clipped to 1) the mean is constant: velocity 0 (not
    # the last bits of one GEMM row against another over a tiny span).
    velocity[ended] = 0.0
    shared = None
    for j, estimator in enumerate(estimators):
        observed = _observed_state(estimator, shared)
        if observed is not None:
            shared = (estimator, observed)
            position[j, estimator.dims], velocity[j, estimator.dims] = observed
    end = points[:, n + 3]
    # Minimum-jerk quintics (quintic_from_velocity), each from its target's state to its
    # end point at the last roll-out time.
    remaining = [max(float(times_s[-1]) - float(now), e.min_step_s)
                 for now, e in zip(nows, estimators)]
    for value in remaining:
        if not (value > 0.0 and math.isfinite(value)):
            msg = f'duration_s: expected a finite positive duration, got {value!r}'
            raise PhaseEstimationError(msg)
    big_t = np.array(remaining)[:, None]
    tau = np.minimum(np.maximum(times_s[None, :] - nows[:, None], 0.0), big_t)
    coeffs = np.empty((n_targets, 6, d))
    coeffs[:, 0], coeffs[:, 1], coeffs[:, 2] = position, velocity, 0.0
    # [d, -v T] with d = end - p - v T: the quintic's last three coefficients times T^3..5.
    gaps = np.empty((n_targets, 2, d))
    np.multiply(velocity, big_t, out=gaps[:, 1])
    np.subtract(end - position, gaps[:, 1], out=gaps[:, 0])
    gaps[:, 1] *= -1.0
    t_powers = np.array([[t ** 3, t ** 4, t ** 5] for t in remaining])
    coeffs[:, 3:] = (_QUINTIC_FROM_GAPS @ gaps) / t_powers[:, :, None]
    # The powers 1, tau, ..., tau^5 by successive products (as numpy.vander).
    powers = np.empty((n_targets, n, 6))
    powers[..., 0] = 1.0
    powers[..., 1] = tau
    for p in range(2, 6):
        np.multiply(powers[..., p - 1], tau, out=powers[..., p])
    completion = powers @ coeffs                                     # (J, n, D)
    if min(beta_list) <= 0.0:
        # A target without the completion keeps its roll-out (diff 0, weight 0).
        off = np.array([b <= 0.0 for b in beta_list])
        completion[off] = mean[off]
    beta = np.array(beta_list)[:, None, None]
    diff = (completion - mean).reshape(n_targets, n, n_groups, g)
    mixed = (1.0 - beta) * mean + beta * completion
    spread = diff[..., :, None] * diff[..., None, :]
    blocks = blocks + (beta * (1.0 - beta))[..., None, None] * spread
    return mixed, blocks


def _observed_state(estimator: FastPhaseEstimator,
                    shared: tuple[FastPhaseEstimator, tuple[Any, Any]] | None
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Newest observed position and its fitted velocity (PhaseEstimator.state_now's part).

    None without samples (the ProMP's state stands). ``shared``: an estimator and its
    result, reused when this one holds the same recent samples of the same coordinates.
    """
    recent_t, recent_y = estimator._recent_t, estimator._recent_y
    if not recent_t.size:
        return None
    if shared is not None:
        other = shared[0]
        if (_same(other.dims, estimator.dims) and _same(other._recent_t, recent_t)
                and _same(other._recent_y, recent_y)):
            return shared[1]
    position = recent_y[-1]
    if recent_t.size >= 2 and recent_t[-1] > recent_t[0]:
        velocity = estimator._recent_slope()
    else:
        velocity = np.zeros(estimator.dims.size)
    return position, velocity


def _roll_out_one_by_one(estimators: Sequence[FastPhaseEstimator], conditioned: Sequence[ProMP],
                         durations_s: Sequence[float], times_s: NDArray[np.float64],
                         group_size: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`roll_out_targets` for ProMPs of different bases: one target at a time."""
    means, blocks = [], []
    for estimator, promp, duration in zip(estimators, conditioned, durations_s):
        mean, block = rollout_point_blocks(promp, np.minimum(times_s / duration, 1.0),
                                           group_size)
        mean, block, _ = estimator.complete_minimum_jerk(times_s, mean, block, promp,
                                                         duration, group_size)
        means.append(mean)
        blocks.append(block)
    return np.stack(means), np.stack(blocks)


def min_eigenvalue_below(cov: NDArray[np.float64], tol: float) -> bool:
    """Return whether any symmetric 3x3 matrix in ``cov`` (..., 3, 3) has an eigenvalue < -tol.

    ``C + tol I`` is positive definite exactly when every eigenvalue of ``C`` exceeds
    ``-tol``; its LDL^T pivots decide that (all positive), vectorised over the matrices.
    ``tol`` must be > 0 and well above ``eps * trace(C)`` for the pivots to be accurate
    (unlike the leading minors, which are not for a rank-deficient ``C`` at the cm scale:
    ``tol^2 trace`` drowns in the ``eps |C|^3`` of the determinant). Each pivot is tested
    before it divides, so no division by a non-positive one (nor ``np.errstate``, 10 us
    here) is needed. NaN counts as below.
    """
    c = cov.reshape(-1, 9)
    xx, xy, xz, yy, yz, zz = c[:, 0], c[:, 1], c[:, 2], c[:, 4], c[:, 5], c[:, 8]
    d1 = xx + tol
    if not d1.min() > 0.0:
        return True
    l21, l31 = xy / d1, xz / d1
    d2 = yy + tol - l21 * xy
    if not d2.min() > 0.0:
        return True
    l32 = (yz - l31 * xy) / d2
    d3 = zz + tol - l31 * xz - l32 * l32 * d2
    return not d3.min() > 0.0
