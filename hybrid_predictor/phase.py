"""Online phase and duration estimation for a ProMP, and prediction of the remaining motion.

The observed fraction of the movement is unknown online (the paper conditions on "the
first 30%", Sec. 5.2.2). From the onset (caller's segmentation), the samples since and a
learned ProMP, the duration is estimated on a grid of candidates ``T_c``::

    p(T_c | y_1..m) ∝ p(y_1..m | phases t_i / T_c) ** evidence_weight * N(T_c; mu_T, sd_T)

the first factor being the prefix's marginal likelihood (eq. 11 integrated over the
weights, eq. 12 with ``Sigma_y``; samples past a candidate's end sit at phase 1). The
prediction is the ProMP conditioned on the prefix at the MAP candidate's phases, rolled
out to the predicted end (eq. 12).

Per candidate the statistics ``G_c = sum phi phi^T`` (K, K) and ``sum phi y^T`` (K, D_obs)
are kept, so the observed weights' precision is ``Lambda_c = Sigma_OO^-1 + diag(r) (x) G_c``
(prior from :mod:`hybrid_predictor.marginal`); one ``potrf`` per candidate on a matrix
bordered by the information vector yields factor and whitened information: the cost per
sample does not grow with the prefix.

Minimum-jerk completion (``minimum_jerk_kappa`` > 0): the mean is the moment-matched
mixture of the roll-out and a minimum-jerk completion (Flash & Hogan) from the observed
state (last sample, velocity of a quadratic over ``state_n_fit`` samples, zero
acceleration) to the conditioned end point. Its weight is ``beta_0 = kappa / (kappa + n)``
(a shape prior worth kappa of the n stored demonstrations), raised with the phase
``phi = min(now / T, 1)`` to ``beta_0 + (1 - beta_0) phi^r`` (``minimum_jerk_rise`` r > 0:
late in a reach the hand's state decides the rest); the covariance adds
``beta (1 - beta) (m_mj - m_promp)^2``.
"""

from __future__ import annotations

from collections.abc import Sequence
import copy
from dataclasses import dataclass
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf, dpotri, dtrtrs

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.marginal import observed_marginal
from hybrid_predictor.minimum_jerk import quintic_from_velocity
from hybrid_predictor.promp import group_blocks, ProMP


@dataclass(frozen=True, eq=False)
class PhaseEstimate:
    """Posterior over the movement duration after the samples seen so far.

    Attributes
    ----------
    elapsed_s : float
        Newest sample since the onset, s.
    durations_s, posterior, log_likelihood : numpy.ndarray, shape (C,)
        Candidates (s), their posterior (sums to one), untempered prefix log-likelihood.
    duration_map_s, duration_mean_s, duration_std_s : float
        s.
    phase_map, phase_mean : float
        ``elapsed / T`` for the MAP and mean duration, clipped to [0, 1].
    remaining_s : float
        ``duration_mean_s - elapsed_s`` (negative once the movement overran).
    n_samples : int

    """

    elapsed_s: float
    durations_s: NDArray[np.float64]
    posterior: NDArray[np.float64]
    log_likelihood: NDArray[np.float64]
    duration_map_s: float
    duration_mean_s: float
    duration_std_s: float
    phase_map: float
    phase_mean: float
    remaining_s: float
    n_samples: int


@dataclass(frozen=True, eq=False)
class Prediction:
    """Predicted remaining motion, from just after the newest sample to the predicted end.

    Attributes
    ----------
    times_s, phases : numpy.ndarray, shape (n,)
        Since the onset, s, strictly increasing, after the newest sample; phases under
        ``duration_s``.
    mean_m : numpy.ndarray, shape (n, D)
    cov_blocks_m2 : numpy.ndarray, shape (n, D // g, g, g)
        Per point (g = 3 for xyz), m^2.
    duration_s : float
        The MAP candidate, or the posterior mean for a mixture prediction, s.
    conditioned : ProMP
        Conditioned at the MAP candidate's phases.
    minimum_jerk_weight : float
        ``beta`` of the completion in ``mean_m`` (0: the ProMP alone).

    """

    times_s: NDArray[np.float64]
    phases: NDArray[np.float64]
    mean_m: NDArray[np.float64]
    cov_blocks_m2: NDArray[np.float64]
    duration_s: float
    conditioned: ProMP
    minimum_jerk_weight: float = 0.0


def _checked_samples(times_s: ArrayLike, positions_m: ArrayLike, n_dims: int
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return samples as float64 (m,) times and (m, n_dims) positions, checked finite."""
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    positions = np.asarray(positions_m, dtype=np.float64)
    if positions.shape != (times.size, n_dims):
        msg = (f'positions_m: expected shape ({times.size}, {n_dims}), got '
               f'{positions.shape}')
        raise PhaseEstimationError(msg)
    # ndarray methods, not the np.all wrappers: this runs for every estimator at an onset.
    if not (np.isfinite(times).all() and np.isfinite(positions).all()):
        msg = 'add_samples: expected finite times and positions, got NaN or Inf'
        raise PhaseEstimationError(msg)
    return times, positions


def _same(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Return whether two arrays are one object or hold the same shape and values."""
    return a is b or (a.shape == b.shape and bool(np.array_equal(a, b)))


def _slope_at_last(t: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return the slope at the newest sample of the least-squares quadratic (linear for two).

    Time is scaled to [-1, 0] for conditioning; the slope is the middle cofactor row of the
    normal equations applied to the moments of ``y``.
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


class PhaseEstimator:
    """Estimate duration and phase of one movement online and predict its remainder.

    Defaults are the predictor node's (``PredictionConfig``).

    Parameters
    ----------
    promp : ProMP
        Fitted, with its duration distribution.
    onset_time_s : float
        On the caller's clock, s.
    dims : sequence of int, optional
        Observed ProMP coordinates (the samples' columns); default all.
    n_candidates, span_sd, min_duration_s : int, float, float
        Grid of >= 2 durations over ``mu_T +- span_sd * sd_T``, at least ``min_duration_s`` s.
    noise_std_m : float or sequence of float, optional
        Per ProMP coordinate, m; default the ProMP's.
    evidence_weight : float
        Likelihood exponent, in (0, 1].
    min_step_s : float
        Horizon once the predicted end has passed (times stay increasing), s.
    minimum_jerk_kappa, minimum_jerk_rise : float
        Completion worth in demonstrations and phase exponent r (>= 0; kappa 0 = off).
    state_n_fit : int
        Samples of the completion's velocity fit (>= 3).
    map_full_every : int
        :meth:`map_conditioned` evaluates all candidates every this many samples and
        hill-climbs in between (1: always all).

    Attributes
    ----------
    durations_s, log_prior, normalised_log_prior : numpy.ndarray, shape (C,)
        Candidates (s) and their log prior, unnormalised and normalised over the grid.

    """

    def __init__(self, promp: ProMP, onset_time_s: float, *,
                 dims: Sequence[int] | None = None, n_candidates: int = 9,
                 span_sd: float = 3.0, min_duration_s: float = 0.1,
                 noise_std_m: float | Sequence[float] | None = None,
                 evidence_weight: float = 1.0, min_step_s: float = 0.05,
                 minimum_jerk_kappa: float = 1.0, minimum_jerk_rise: float = 2.0,
                 state_n_fit: int = 9, map_full_every: int = 10) -> None:
        """Set up the candidate grid and empty sufficient statistics."""
        if not isinstance(promp, ProMP) or not hasattr(promp, 'weight_mean_'):
            msg = f'promp: expected a fitted ProMP, got {type(promp).__name__}'
            raise PhaseEstimationError(msg)
        for name, value in (('onset_time_s', onset_time_s), ('span_sd', span_sd),
                            ('min_duration_s', min_duration_s),
                            ('evidence_weight', evidence_weight), ('min_step_s', min_step_s)):
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value)):
                msg = f'{name}: expected a finite number, got {value!r}'
                raise PhaseEstimationError(msg)
        if not (0.0 < evidence_weight <= 1.0):
            msg = f'evidence_weight: expected a value in (0, 1], got {evidence_weight!r}'
            raise PhaseEstimationError(msg)
        if span_sd <= 0.0 or min_duration_s <= 0.0 or min_step_s <= 0.0:
            msg = (f'span_sd, min_duration_s, min_step_s: expected positive values, got '
                   f'{span_sd!r}, {min_duration_s!r}, {min_step_s!r}')
            raise PhaseEstimationError(msg)
        for name, value, low in (('n_candidates', n_candidates, 2),
                                 ('state_n_fit', state_n_fit, 3),
                                 ('map_full_every', map_full_every, 1)):
            if not isinstance(value, (int, np.integer)) or value < low:
                msg = f'{name}: expected an integer >= {low}, got {value!r}'
                raise PhaseEstimationError(msg)
        for name, value in (('minimum_jerk_kappa', minimum_jerk_kappa),
                            ('minimum_jerk_rise', minimum_jerk_rise)):
            if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value)
                    and value >= 0.0):
                msg = f'{name}: expected a finite value >= 0, got {value!r}'
                raise PhaseEstimationError(msg)
        self.minimum_jerk_kappa = float(minimum_jerk_kappa)
        self.minimum_jerk_rise = float(minimum_jerk_rise)
        self.state_n_fit = int(state_n_fit)
        self.map_full_every = int(map_full_every)
        self.promp = promp
        self.onset_time_s = float(onset_time_s)
        self.dims = (np.arange(promp.n_dims) if dims is None
                     else np.asarray(dims, dtype=np.int64).reshape(-1))
        if (self.dims.size == 0 or np.any(self.dims < 0) or np.any(self.dims >= promp.n_dims)
                or np.unique(self.dims).size != self.dims.size):
            msg = f'dims: expected distinct indices in [0, {promp.n_dims}), got {dims!r}'
            raise PhaseEstimationError(msg)
        noise = (promp.noise_std_per_dim_m if noise_std_m is None
                 else np.broadcast_to(np.asarray(noise_std_m, dtype=np.float64),
                                      (promp.n_dims,)))
        if not (np.all(np.isfinite(noise)) and np.all(noise > 0.0)):
            msg = f'noise_std_m: expected positive finite values, got {noise_std_m!r}'
            raise PhaseEstimationError(msg)
        self.noise_std_m = np.array(noise[self.dims], dtype=np.float64)
        self.evidence_weight = float(evidence_weight)
        self.min_step_s = float(min_step_s)
        mu_t, sd_t = promp.duration_mean_s_, promp.duration_std_s_
        low = max(min_duration_s, mu_t - span_sd * sd_t)
        high = max(mu_t + span_sd * sd_t, low + min_step_s)
        self.durations_s = np.linspace(low, high, int(n_candidates))
        self.log_prior = -0.5 * ((self.durations_s - mu_t) / sd_t) ** 2
        top = float(np.max(self.log_prior))
        self.normalised_log_prior = self.log_prior - (
            top + math.log(float(np.sum(np.exp(self.log_prior - top)))))
        self._inv_durations = 1.0 / self.durations_s
        self._inv_var = 1.0 / self.noise_std_m ** 2
        self._logdet_noise_per_sample = float(np.sum(np.log(self.noise_std_m ** 2)))
        self._marginal = observed_marginal(promp, self.dims)
        self._phi_end = promp.basis_unchecked(np.ones(1))
        self._reset_statistics()

    def _reset_statistics(self) -> None:
        """Empty the per-sample state (the constructor's, and :meth:`restarted`'s)."""
        k = self.promp.n_basis
        self._gram = np.zeros((self.durations_s.size, k, k))
        self._proj = np.zeros((self.durations_s.size, k, self.dims.size))
        self._weighted_sq = 0.0
        self._n_samples = 0
        self._elapsed_s = -math.inf
        # The newest samples (elapsed times, observed coordinates) for the state at "now".
        self._recent_t = np.empty(0)
        self._recent_y = np.empty((0, self.dims.size))
        self._cache: tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]] | None = None
        self._map_index: int | None = None
        self._map_full_at = self._map_seen = 0

    def restarted(self, onset_time_s: float) -> PhaseEstimator:
        """Return a fresh copy for a movement with onset ``onset_time_s`` (no set-up cost).

        ProMP, grid and settings are shared (never changed after construction).
        """
        if not (isinstance(onset_time_s, (int, float, np.floating))
                and math.isfinite(onset_time_s)):
            msg = f'onset_time_s: expected a finite number, got {onset_time_s!r}'
            raise PhaseEstimationError(msg)
        new = copy.copy(self)
        new.onset_time_s = float(onset_time_s)
        new._reset_statistics()
        return new

    @property
    def n_samples(self) -> int:
        """Number of samples added so far."""
        return self._n_samples

    @property
    def elapsed_s(self) -> float:
        """Time of the newest sample since the onset, s (0 before the first sample)."""
        return max(self._elapsed_s, 0.0)

    @property
    def recent_samples(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return the newest ``state_n_fit`` samples, (m,) s and (m, len(dims)) m; empty if off."""
        return self._recent_t, self._recent_y

    def add_sample(self, time_s: float, position_m: ArrayLike) -> None:
        """Add one sample: ``time_s`` on the onset's clock (non-decreasing), (len(dims),) m."""
        y, elapsed = self._checked_sample(time_s, position_m)
        phi = self.promp.basis_unchecked(elapsed * self._inv_durations)   # (C, K)
        self._gram += phi[:, :, None] * phi[:, None, :]
        self._proj += phi[:, :, None] * y
        self._weighted_sq += float(y * y @ self._inv_var)
        self._n_samples += 1
        self._elapsed_s = elapsed
        if self.minimum_jerk_kappa > 0.0:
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

    def add_samples(self, times_s: ArrayLike, positions_m: ArrayLike) -> None:
        """Add samples (m,) s, non-decreasing, and (m, len(dims)) m; see :meth:`add_sample`."""
        self._add_backlog([self], times_s, positions_m)

    @classmethod
    def add_sample_to_each(cls, estimators: Sequence[PhaseEstimator], time_s: float,
                           position_m: ArrayLike) -> None:
        """Add one sample to several estimators: ``e.add_sample(time_s, position_m)`` for each.

        Batched for estimators sharing basis and observed coordinates (one movement's
        targets): one basis evaluation, shared recent-sample arrays (replaced, never written
        in place). Every estimator is checked before any changes.
        """
        batched = cls._batchable(estimators, lambda e: e.add_sample(time_s, position_m))
        if not batched:
            return
        checked = [e._checked_sample(time_s, position_m) for e in batched]
        y = checked[0][0]
        elapsed = [value for _, value in checked]
        phi = batched[0].promp.basis_unchecked(np.concatenate(
            [value * e._inv_durations for e, value in zip(batched, elapsed)]))
        y_sq = y * y
        cls._add_statistics(batched, phi[:, :, None] * phi[:, None, :], phi[:, :, None] * y,
                            lambda inv_var: float(y_sq @ inv_var), elapsed, 1)
        # First keeper's recent samples before and after: (keep, old t, old y, new t, new y).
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

    @classmethod
    def add_samples_to_each(cls, estimators: Sequence[PhaseEstimator], times_s: ArrayLike,
                            positions_m: ArrayLike) -> None:
        """Add several samples to several estimators: ``e.add_samples(...)`` for each.

        As :meth:`add_sample_to_each`, for the backlog before a movement was detected.
        """
        batched = cls._batchable(estimators, lambda e: e.add_samples(times_s, positions_m))
        if batched:
            cls._add_backlog(batched, times_s, positions_m)

    @classmethod
    def _add_backlog(cls, batched: Sequence[PhaseEstimator], times_s: ArrayLike,
                     positions_m: ArrayLike) -> None:
        """Add samples to estimators of one basis and observed coordinates (all checked)."""
        first = batched[0]
        times, positions = _checked_samples(times_s, positions_m, first.dims.size)
        if times.size == 0:
            return
        elapsed = [times - e.onset_time_s for e in batched]
        for estimator, values in zip(batched, elapsed):
            if values[0] < estimator._elapsed_s or (values[1:] < values[:-1]).any():
                msg = (f'add_samples: expected non-decreasing times, got {times[0]!r} after '
                       f'{estimator._elapsed_s + estimator.onset_time_s!r}')
                raise PhaseEstimationError(msg)
        # Phases of every sample under every candidate, (sum C, m); the basis clips them.
        phases = np.concatenate([values[None, :] / e.durations_s[:, None]
                                 for e, values in zip(batched, elapsed)])
        k = first.promp.n_basis
        phi = first.promp.basis_unchecked(phases.reshape(-1)).reshape(
            phases.shape[0], times.size, k)
        phi_t = phi.transpose(0, 2, 1)
        squares = positions * positions
        cls._add_statistics(batched, np.matmul(phi_t, phi), np.matmul(phi_t, positions),
                            lambda inv_var: float((squares * inv_var).sum()),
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

    @staticmethod
    def _batchable(estimators: Sequence[PhaseEstimator], alone: Any) -> list[PhaseEstimator]:
        """Return the estimators that share the first one's basis and observed coordinates.

        The others, or a lone batchable one (then the list is empty), go to ``alone``.
        """
        if not estimators:
            return []
        first = estimators[0]
        k, width, dims = first.promp.n_basis, first.promp.basis_width, first.dims
        batched = [first]
        for estimator in estimators[1:]:
            if (estimator.promp.n_basis == k and estimator.promp.basis_width == width
                    and _same(estimator.dims, dims)):
                batched.append(estimator)
            else:
                alone(estimator)
        if len(batched) == 1:
            alone(first)
            return []
        return batched

    @staticmethod
    def _add_statistics(batched: Sequence[PhaseEstimator], gram: NDArray[np.float64],
                        proj: NDArray[np.float64], weighted_sq: Any,
                        elapsed_s: Sequence[float], n_added: int) -> None:
        """Add stacked per-candidate Gram and projection updates to each one's statistics.

        ``gram``/``proj`` stack every estimator's candidates; ``weighted_sq(inv_var)`` gives
        the samples' weighted square; ``elapsed_s``: each one's newest time.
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

    def _evaluate(self) -> tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]]:
        """Return the estimate, per candidate the Cholesky factor and ``L^-1 eta``.

        Factors of ``Lambda_c`` (module docstring), upper triangle garbage.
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

        ``prior_information`` (J, S): ``Sigma_OO^-1 mu_j`` of J means. Returns (C, S + J,
        S + J) holding ``L_c`` in the lower triangle and ``(L_c^-1 eta_jc)^T`` in the last
        J rows, garbage elsewhere; ``candidates``: these indices only (None: all).
        """
        marginal = self._marginal
        gram, proj = self._gram, self._proj
        if candidates is not None:
            gram, proj = gram[candidates], proj[candidates]
        n_cand, k = gram.shape[0], self.promp.n_basis
        size = marginal.precision.shape[0]
        n_rows = prior_information.shape[0]
        n = size + n_rows
        # Bordered [[Lambda_c, .], [eta_c^T, s I]]: potrf's last rows are (L^-1 eta)^T, no
        # triangular solve; s = 1e300 keeps the (unused) last pivots positive.
        bordered = np.empty((n_cand, n, n))
        if n_rows == 1:
            bordered[...] = marginal.bordered_prior
        else:
            bordered[...] = 0.0
            bordered[:, :size, :size] = marginal.precision
            bordered[:, size:, size:] = 1e300 * np.eye(n_rows)
        # Gram matrices onto the diagonal K x K blocks via a strided view (C, dims, K, K).
        step = bordered.itemsize
        diagonal_blocks = np.ndarray(
            (n_cand, self.dims.size, k, k), dtype=np.float64, buffer=bordered,
            strides=(n * n * step, k * (n + 1) * step, n * step, step))
        diagonal_blocks += self._inv_var[:, None, None] * gram[:, None]
        data = (proj * self._inv_var).transpose(0, 2, 1).reshape(n_cand, size)
        bordered[:, size:, :size] = prior_information[None, :, :] + data[:, None, :]
        for c in range(n_cand):
            # The transpose is Fortran order: upper potrf in place; U read in C order = L.
            column_major = bordered[c].T
            factor, info = dpotrf(column_major, lower=0, clean=0, overwrite_a=1)
            if info != 0 and info <= size:
                msg = ('estimate: the posterior precision is not positive definite; '
                       'increase noise_std_m or check the ProMP')
                raise PhaseEstimationError(msg)
            if factor is not column_major:   # not in place: copy back
                bordered[c] = factor.T
        return bordered

    def _log_likelihood(self, lower: NDArray[np.float64],
                        whitened: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the prefix log-likelihood of the candidates whose factors are given.

        ``lower`` (n, S, S): precision factors; ``whitened`` (n, S): ``L^-1 eta``.
        """
        logdet_post = 2.0 * np.log(np.diagonal(lower, axis1=1, axis2=2)).sum(axis=1)
        quad = (self._weighted_sq + self._marginal.const
                - np.einsum('ij,ij->i', whitened, whitened))
        n_obs = self._n_samples * self.dims.size
        # Eq. 12 integrated over the prefix (matrix determinant lemma).
        return -0.5 * (n_obs * math.log(2.0 * math.pi)
                       + self._n_samples * self._logdet_noise_per_sample
                       + logdet_post + quad)

    def _finish(self, lower: NDArray[np.float64], whitened: NDArray[np.float64]
                ) -> tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]]:
        """Turn the per-candidate Cholesky factors and whitened vectors into the estimate."""
        log_lik = self._log_likelihood(lower, whitened)
        log_post = self.evidence_weight * log_lik + self.log_prior
        best = int(np.argmax(log_post))
        post = np.exp(log_post - log_post[best])
        post /= post.sum()
        durations = self.durations_s
        t_mean = float(post @ durations)
        spread = durations - t_mean
        t_std = math.sqrt(max(float(post @ (spread * spread)), 0.0))
        elapsed = max(self._elapsed_s, 0.0)
        t_best = float(durations[best])
        estimate = PhaseEstimate(
            elapsed_s=self._elapsed_s, durations_s=durations, posterior=post,
            log_likelihood=log_lik, duration_map_s=t_best,
            duration_mean_s=t_mean, duration_std_s=t_std,
            phase_map=min(elapsed / t_best, 1.0),
            phase_mean=min(elapsed / t_mean, 1.0), remaining_s=t_mean - self._elapsed_s,
            n_samples=self._n_samples)
        self._cache = (estimate, lower, whitened)
        return self._cache

    def estimate(self) -> PhaseEstimate:
        """Return the posterior over the duration given all samples so far."""
        return self._evaluate()[0]

    def log_likelihoods(self, observed_means: ArrayLike) -> NDArray[np.float64]:
        """Return the prefix log-likelihood per mean and candidate duration, (J, C).

        As ``estimate().log_likelihood`` for each row of ``observed_means`` (J, S, in the
        order ``observed_marginal(...).obs_index``) under this estimator's covariance: one
        factorisation per candidate for models differing only in their means.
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

        As ``predict(n)`` (``mixture=False``) without the roll-out. Between full
        evaluations (every ``map_full_every`` samples, or after several new samples) it
        hill-climbs from the prior's mode or the previous MAP: exact for a unimodal grid.
        """
        # Several samples since the last MAP (a catching-up estimator): it may have moved far.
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
            # Early on the posterior is near the prior: climb from its mode.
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

        One candidate's factors; hidden weights via :mod:`hybrid_predictor.marginal`.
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

    def predict(self, n_steps: int = 100, group_size: int = 3, *, mixture: bool = False,
                min_weight: float = 1e-3) -> Prediction:
        """Predict the remaining motion from now to its predicted end.

        Parameters
        ----------
        n_steps : int
            Steps evenly spaced in time to the predicted end (``min_step_s`` if passed).
        group_size : int
            Coordinates per point of the covariance blocks.
        mixture : bool
            False: conditioned at the MAP duration, up to it. True: moment-matched mixture
            of the candidates with posterior >= ``min_weight`` (renormalised), up to the
            mean duration; the covariance includes the timing spread.
        min_weight : float

        Returns
        -------
        Prediction
            ``conditioned`` is always the MAP candidate's.

        """
        if not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            msg = f'n_steps: expected a positive integer, got {n_steps!r}'
            raise PhaseEstimationError(msg)
        estimate, lower, whitened = self._evaluate()
        best = int(np.argmax(estimate.posterior))
        conditioned = self._conditioned(lower[best], whitened[best])
        duration = estimate.duration_mean_s if mixture else estimate.duration_map_s
        now = max(estimate.elapsed_s, 0.0)
        end = max(duration, now + self.min_step_s)
        times = now + (end - now) * np.arange(1, n_steps + 1) / n_steps
        phases = np.minimum(times / duration, 1.0)
        if not mixture:
            mean, blocks = conditioned.rollout(phases, group_size)
        else:
            if self.promp.n_dims % group_size:
                msg = f'group_size: expected a divisor of {self.promp.n_dims}, got {group_size}'
                raise PhaseEstimationError(msg)
            used = np.flatnonzero(estimate.posterior
                                  >= min(min_weight, estimate.posterior[best]))
            weights = estimate.posterior[used] / estimate.posterior[used].sum()
            mean = np.zeros((n_steps, self.promp.n_dims))
            second = np.zeros((n_steps, self.promp.n_dims, self.promp.n_dims))
            for c, weight in zip(used, weights):
                member = (conditioned if c == best
                          else self._conditioned(lower[c], whitened[c]))
                phi = self.promp.basis(np.minimum(times / self.durations_s[c], 1.0))
                member_mean = member.mean_from_basis(phi)
                mean += weight * member_mean
                second += weight * (member.cov_blocks_from_basis(phi)
                                    + member_mean[:, :, None] * member_mean[:, None, :])
            blocks = group_blocks(second - mean[:, :, None] * mean[:, None, :], group_size)
        mean, blocks, beta = self.complete_minimum_jerk(times, mean, blocks, conditioned,
                                                        duration, group_size)
        return Prediction(times_s=times, phases=phases, mean_m=mean, cov_blocks_m2=blocks,
                          duration_s=duration, conditioned=conditioned,
                          minimum_jerk_weight=beta)

    def minimum_jerk_weight(self, phase: float = 0.0) -> float:
        """Return the completion's weight at ``phase`` of the newest sample (0 when off).

        See the module docstring; ``phase`` is clipped to [0, 1].
        """
        if self.minimum_jerk_kappa <= 0.0:
            return 0.0
        n_demos = int(getattr(self.promp, 'demo_weights_', np.empty((0, 0))).shape[0])
        beta = self.minimum_jerk_kappa / (self.minimum_jerk_kappa + n_demos)
        if self.minimum_jerk_rise > 0.0:
            beta += (1.0 - beta) * min(max(float(phase), 0.0), 1.0) ** self.minimum_jerk_rise
        return beta

    def observed_state(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """Return the newest observed position and fitted velocity, (len(dims),); None if empty.

        Velocity: quadratic fit slope (linear for two samples, zero for one or no time span).
        """
        return self.observed_states([self])[0]

    @staticmethod
    def observed_states(estimators: Sequence[PhaseEstimator]
                        ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]] | None]:
        """Return :meth:`observed_state` of each, fitted once for those sharing samples."""
        states: list[tuple[NDArray[np.float64], NDArray[np.float64]] | None] = []
        shared: tuple[PhaseEstimator, Any] | None = None
        for estimator in estimators:
            recent_t, recent_y = estimator._recent_t, estimator._recent_y
            if not recent_t.size:
                states.append(None)
                continue
            if shared is not None:
                other = shared[0]
                if (_same(other.dims, estimator.dims) and _same(other._recent_t, recent_t)
                        and _same(other._recent_y, recent_y)):
                    states.append(shared[1])
                    continue
            if recent_t.size >= 2 and recent_t[-1] > recent_t[0]:
                velocity = _slope_at_last(recent_t, recent_y)
            else:
                velocity = np.zeros(estimator.dims.size)
            shared = (estimator, (recent_y[-1], velocity))
            states.append(shared[1])
        return states

    def state_now(self, conditioned: ProMP, duration_s: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return position and velocity, each (D,), of every coordinate at the newest sample.

        Observed coordinates from :meth:`observed_state`, others from the conditioned mean.
        """
        now = max(self._elapsed_s, 0.0)
        step = 1e-4
        z = np.clip(now / duration_s + np.array([-step, 0.0, step]), 0.0, 1.0)
        around = conditioned.mean_from_basis(conditioned.basis_unchecked(z))
        position = around[1].copy()
        if z[2] > z[0]:
            velocity = (around[2] - around[0]) / (float(z[2] - z[0]) * duration_s)
        else:
            # Past the end (all three phases clipped to 1) the mean is constant.
            velocity = np.zeros_like(position)
        observed = self.observed_state()
        if observed is not None:
            position[self.dims], velocity[self.dims] = observed
        return position, velocity

    def complete_minimum_jerk(self, times_s: NDArray[np.float64], mean_m: NDArray[np.float64],
                              cov_blocks_m2: NDArray[np.float64], conditioned: ProMP,
                              duration_s: float, group_size: int = 3
                              ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Mix a roll-out of ``conditioned`` with the minimum-jerk completion.

        From :meth:`state_now` to ``conditioned``'s end, arriving at ``times_s[-1]`` (n,) s;
        ``mean_m`` (n, D), ``cov_blocks_m2`` (n, D // g, g, g), ``duration_s`` the
        roll-out's. Returns the mixture (the inputs when beta is 0) and beta.
        """
        now = max(self._elapsed_s, 0.0)
        beta = self.minimum_jerk_weight(now / duration_s)
        if beta <= 0.0:
            return mean_m, cov_blocks_m2, 0.0
        position, velocity = self.state_now(conditioned, duration_s)
        end = conditioned.mean_from_basis(self._phi_end)[0]
        remaining = max(float(times_s[-1]) - now, self.min_step_s)
        completion = quintic_from_velocity(position, velocity, end, remaining,
                                           np.asarray(times_s) - now)
        diff = completion - mean_m
        mean = (1.0 - beta) * mean_m + beta * completion
        grouped = diff.reshape(diff.shape[0], -1, group_size)
        spread = grouped[..., :, None] * grouped[..., None, :]
        blocks = cov_blocks_m2 + beta * (1.0 - beta) * spread
        return mean, blocks, beta

    def step(self, time_s: float, position_m: ArrayLike,
             n_steps: int = 100) -> tuple[PhaseEstimate, Prediction]:
        """Add one sample, then return the new estimate and prediction (the online loop)."""
        self.add_sample(time_s, position_m)
        prediction = self.predict(n_steps)
        return self.estimate(), prediction
