"""Online phase and duration estimation for a ProMP, and prediction of the remaining motion.

Online, the fraction of the movement observed so far is unknown (the paper conditions on
"the first 30%", Sec. 5.2.2). Given the movement onset (from the caller's segmentation),
the samples since then and a learned ProMP, the total duration ``T`` is estimated on a
grid of candidates ``T_c`` around the ProMP's duration distribution::

    p(T_c | y_1..m) ∝ p(y_1..m | phases t_i / T_c) ** evidence_weight * N(T_c; mu_T, sd_T)

where the first factor is the prefix's marginal likelihood under the ProMP (eq. 12 with the
observation noise ``Sigma_y``; samples after a candidate's end sit at phase 1). The phase
now is ``elapsed / T``; the prediction of the remaining motion is the ProMP conditioned on
the prefix (at the MAP candidate's phases) and rolled out from now to the predicted end.

Incremental: per candidate the estimator keeps the sufficient statistics
``sum phi phi^T`` (K, K) and ``sum phi y^T`` (K, D_obs); a new sample adds a rank-one term,
and the likelihood of every candidate comes from one batched Cholesky of the (D*K)^2
posterior precision, so the cost per sample does not grow with the prefix length.

``evidence_weight`` (default 0.1) tempers the likelihood: it treats the 100 Hz samples as
independent given the weights, but the model error of a ProMP fitted on a few movements is
correlated over tens of samples, so the raw likelihood is overconfident. Weighting it by
0.1 counts about one independent sample per 10 (a 0.1 s correlation time at 100 Hz).
Measured on the UE-ADL dataset (160 leave-one-out cases, ProMP of the 4 other repetitions,
30% observed): the true duration lies within 2 posterior sd in 93% of the cases with 0.1,
in 82% with 1.0 (untempered, overconfident). Note also what the data allow: the duration
error after 30% is about that of the prior alone (mean absolute 0.11 s), after 50% it drops
to 0.09 s; the shape of a prefix says little about how long the slow approach to the
target will last.

Minimum-jerk completion (``minimum_jerk_kappa`` > 0): the predicted mean is the
moment-matched mixture of the conditioned ProMP's roll-out and a minimum-jerk completion
(Flash & Hogan) from the observed state now (last sample; velocity from a quadratic over
the last ``state_n_fit`` samples; zero acceleration) to the conditioned ProMP's end point
over the estimated remaining duration. The completion is a shape prior worth
``minimum_jerk_kappa`` demonstrations, so its weight is ``beta = kappa / (kappa + n)``
with ``n`` the ProMP's stored demonstrations: 1 for a bare seed (the shape is the
composite model's, which misses real reaches by more than minimum jerk does, see
:mod:`hybrid_predictor.seeding`), falling as the ProMP learns the person's shape. With
``minimum_jerk_rise`` r > 0 the weight also grows with the estimated phase ``phi = min(now /
T, 1)`` of the newest sample: ``beta = beta_0 + (1 - beta_0) phi^r``. Late in a reach what
is left is short and set by where the hand is and how fast it moves, which the completion
starts from and the conditioned ProMP only approximates (its mean at ``phi`` need not pass
through the newest sample, nor with its velocity). The covariance adds the spread of the
two members, ``beta (1 - beta) (m_mj - m_promp)^2``. Measured on UE-ADL (30 % observed,
:mod:`reach_eval.evaluation`): kappa = 1 chosen on ADL001-ADL004 (0.3, 0.6, 1, 2
tried: wrist DTW k >= 2 0.78, 0.76, 0.755, 0.76 cm against 0.82 cm without); the rise in
``reach_eval.evaluation.OursConfig``.

Calibration (:class:`CovarianceCalibrator`): the predicted covariances of a ProMP learned
from a few movements are too wide (about 0.9 of the observed points inside the nominal
50 % ellipsoids). The calibrator learns one scale of the predictive covariance from the
normalised innovations of the person's earlier predictions (online: the observed
remainder of each finished movement against what was predicted for it).
"""

from __future__ import annotations

from collections.abc import Sequence
import copy
from dataclasses import dataclass
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dtrtrs
from scipy.stats import chi2

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.minimum_jerk import quintic
from hybrid_predictor.promp import (
    add_observation_information, group_blocks, inverse_from_cholesky, ProMP,
)


@dataclass(frozen=True, eq=False)
class PhaseEstimate:
    """Posterior over the movement duration after the samples seen so far.

    Attributes
    ----------
    elapsed_s : float
        Time of the newest sample since the onset, s.
    durations_s : numpy.ndarray, shape (C,)
        Candidate durations, s.
    posterior : numpy.ndarray, shape (C,)
        Posterior probability of each candidate (sums to one).
    log_likelihood : numpy.ndarray, shape (C,)
        Untempered log marginal likelihood of the prefix per candidate.
    duration_map_s, duration_mean_s, duration_std_s : float
        MAP, posterior mean and posterior std of the duration, s.
    phase_map, phase_mean : float
        ``elapsed / T`` for the MAP and the posterior mean duration, clipped to [0, 1].
    remaining_s : float
        ``duration_mean_s - elapsed_s`` (may be negative once the movement overran).
    n_samples : int
        Samples used.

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
    times_s : numpy.ndarray, shape (n,)
        Time of each step since the onset, s, strictly increasing, all after the newest
        sample.
    phases : numpy.ndarray, shape (n,)
        Phase of each step under ``duration_s``.
    mean_m : numpy.ndarray, shape (n, D)
        Predicted mean positions (all ProMP coordinates), m.
    cov_blocks_m2 : numpy.ndarray, shape (n, D // g, g, g)
        Covariance of each point (``g`` = group size, 3 for xyz) per step, m^2.
    duration_s : float
        Predicted duration the steps run up to: the MAP candidate, or the posterior mean
        for a mixture prediction.
    conditioned : ProMP
        The ProMP conditioned on the prefix at the MAP candidate's phases.
    minimum_jerk_weight : float
        Weight ``beta`` of the minimum-jerk completion in ``mean_m`` (0: the ProMP alone).

    """

    times_s: NDArray[np.float64]
    phases: NDArray[np.float64]
    mean_m: NDArray[np.float64]
    cov_blocks_m2: NDArray[np.float64]
    duration_s: float
    conditioned: ProMP
    minimum_jerk_weight: float = 0.0


def checked_samples(times_s: ArrayLike, positions_m: ArrayLike, n_dims: int
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return samples as float64 (m,) times and (m, n_dims) positions, checked finite.

    For :meth:`PhaseEstimator.add_samples` and its batched form
    (:func:`hybrid_predictor.fast_path.add_samples_to_each`). ndarray methods, not the
    np.all wrappers: this runs for every estimator at every movement onset, on the
    samples before it was detected.
    """
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    positions = np.asarray(positions_m, dtype=np.float64)
    if positions.shape != (times.size, n_dims):
        msg = (f'positions_m: expected shape ({times.size}, {n_dims}), got '
               f'{positions.shape}')
        raise PhaseEstimationError(msg)
    if not (np.isfinite(times).all() and np.isfinite(positions).all()):
        msg = 'add_samples: expected finite times and positions, got NaN or Inf'
        raise PhaseEstimationError(msg)
    return times, positions


class PhaseEstimator:
    """Estimate duration and phase of one movement online and predict its remainder.

    Parameters
    ----------
    promp : ProMP
        Fitted ProMP of this person and task (duration distribution included).
    onset_time_s : float
        Movement onset on the caller's clock, s.
    dims : sequence of int, optional
        ProMP coordinates that are observed (columns of the samples); default all.
    n_candidates : int
        Number of candidate durations (>= 2).
    span_sd : float
        The grid spans ``mu_T +- span_sd * sd_T`` (clipped below at ``min_duration_s``).
    min_duration_s : float
        Shortest candidate, s.
    noise_std_m : float or sequence of float, optional
        Observation noise std per ProMP coordinate; default the ProMP's.
    evidence_weight : float
        Exponent of the likelihood (see the module docstring), in (0, 1].
    min_step_s : float
        Length of the predicted horizon once the movement has reached its predicted end
        (so that predicted times stay strictly increasing), s.
    minimum_jerk_kappa : float
        Worth of the minimum-jerk completion in demonstrations (>= 0; 0 = off, the
        default; see the module docstring).
    minimum_jerk_rise : float
        Exponent ``r`` of the completion weight's growth with the phase (>= 0; 0 = a
        constant weight, the default; see the module docstring).
    state_n_fit : int
        Newest samples of the velocity fit of the minimum-jerk completion (>= 3).

    """

    def __init__(self, promp: ProMP, onset_time_s: float, *,
                 dims: Sequence[int] | None = None, n_candidates: int = 15,
                 span_sd: float = 3.0, min_duration_s: float = 0.1,
                 noise_std_m: float | Sequence[float] | None = None,
                 evidence_weight: float = 0.1, min_step_s: float = 0.01,
                 minimum_jerk_kappa: float = 0.0, minimum_jerk_rise: float = 0.0,
                 state_n_fit: int = 9) -> None:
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
        if not isinstance(n_candidates, (int, np.integer)) or n_candidates < 2:
            msg = f'n_candidates: expected an integer >= 2, got {n_candidates!r}'
            raise PhaseEstimationError(msg)
        if not (isinstance(minimum_jerk_kappa, (int, float, np.floating))
                and math.isfinite(minimum_jerk_kappa) and minimum_jerk_kappa >= 0.0):
            msg = f'minimum_jerk_kappa: expected a finite value >= 0, got {minimum_jerk_kappa!r}'
            raise PhaseEstimationError(msg)
        if not (isinstance(minimum_jerk_rise, (int, float, np.floating))
                and math.isfinite(minimum_jerk_rise) and minimum_jerk_rise >= 0.0):
            msg = f'minimum_jerk_rise: expected a finite value >= 0, got {minimum_jerk_rise!r}'
            raise PhaseEstimationError(msg)
        if not isinstance(state_n_fit, (int, np.integer)) or state_n_fit < 3:
            msg = f'state_n_fit: expected an integer >= 3, got {state_n_fit!r}'
            raise PhaseEstimationError(msg)
        self.minimum_jerk_kappa = float(minimum_jerk_kappa)
        self.minimum_jerk_rise = float(minimum_jerk_rise)
        self.state_n_fit = int(state_n_fit)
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
        self._inv_var = 1.0 / self.noise_std_m ** 2
        self._reset_statistics()
        self._set_prior_information()
        self._logdet_noise_per_sample = float(np.sum(np.log(self.noise_std_m ** 2)))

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

    def restarted(self, onset_time_s: float) -> PhaseEstimator:
        """Return a copy with no sample, for a movement whose onset is ``onset_time_s``.

        The same ProMP, grid, prior and settings (shared: nothing changes them after the
        constructor), fresh per-sample statistics: what a new estimator with the same
        arguments would be, without the constructor's checks and set-up (the pipeline
        keeps one per model and restarts it at every movement's onset).
        """
        if not (isinstance(onset_time_s, (int, float, np.floating))
                and math.isfinite(onset_time_s)):
            msg = f'onset_time_s: expected a finite number, got {onset_time_s!r}'
            raise PhaseEstimationError(msg)
        new = copy.copy(self)
        new.onset_time_s = float(onset_time_s)
        new._reset_statistics()
        return new

    def _set_prior_information(self) -> None:
        """Store ``Sigma_w^-1``, ``Sigma_w^-1 mu_w`` and the likelihood's constant.

        :class:`hybrid_predictor.fast_path.FastPhaseEstimator` stores those of the
        observed coordinates' marginal instead.
        """
        precision, precision_mean = self.promp.weight_precision()
        self._precision = precision
        self._precision_mean = precision_mean
        # Constant part of the log-likelihood: log det Sigma_w + mu^T Sigma_w^-1 mu.
        sign, logdet_precision = np.linalg.slogdet(precision)
        self._const = -logdet_precision + float(self.promp.weight_mean_ @ precision_mean)

    @property
    def n_samples(self) -> int:
        """Number of samples added so far."""
        return self._n_samples

    def add_sample(self, time_s: float, position_m: ArrayLike) -> None:
        """Add one observed sample (absolute time on the onset's clock, observed coordinates).

        Parameters
        ----------
        time_s : float
            Sample time, s; not earlier than the previous sample.
        position_m : array_like, shape (len(dims),)
            Observed coordinates, m.

        """
        self.add_samples(np.array([time_s], dtype=np.float64),
                         np.asarray(position_m, dtype=np.float64).reshape(1, -1))

    def add_samples(self, times_s: ArrayLike, positions_m: ArrayLike) -> None:
        """Add several samples at once; see :meth:`add_sample`.

        Parameters
        ----------
        times_s : array_like, shape (m,)
            Non-decreasing sample times, s.
        positions_m : array_like, shape (m, len(dims))

        """
        times, positions = checked_samples(times_s, positions_m, self.dims.size)
        elapsed = times - self.onset_time_s
        if times.size == 0:
            return
        if elapsed[0] < self._elapsed_s or (elapsed[1:] < elapsed[:-1]).any():
            msg = (f'add_samples: expected non-decreasing times, got {times[0]!r} after '
                   f'{self._elapsed_s + self.onset_time_s!r}')
            raise PhaseEstimationError(msg)
        # Phases of every sample under every candidate, (C, m), finite (the times are, the
        # durations positive); the basis clips them to [0, 1].
        phases = elapsed[None, :] / self.durations_s[:, None]
        phi = self.promp._basis(phases.reshape(-1)).reshape(
            self.durations_s.size, times.size, self.promp.n_basis)
        self._gram += np.matmul(phi.transpose(0, 2, 1), phi)
        self._proj += np.matmul(phi.transpose(0, 2, 1), positions)
        self._weighted_sq += float((positions * positions * self._inv_var).sum())
        self._n_samples += times.size
        self._elapsed_s = float(elapsed[-1])
        if self.minimum_jerk_kappa > 0.0:
            keep = self.state_n_fit
            self._recent_t = np.concatenate([self._recent_t, elapsed])[-keep:]
            self._recent_y = np.concatenate([self._recent_y, positions])[-keep:]
        self._cache = None

    def _posterior_information(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return per candidate duration the posterior precision and information vector.

        Shared with :class:`hybrid_predictor.fast_path.FastPhaseEstimator`, which factors
        them differently.
        """
        if self._n_samples == 0:
            msg = 'estimate: expected at least one sample since the onset, got none'
            raise PhaseEstimationError(msg)
        n_cand = self.durations_s.size
        lam = np.broadcast_to(self._precision, (n_cand,) + self._precision.shape).copy()
        eta = np.broadcast_to(self._precision_mean, (n_cand, self._precision_mean.size)).copy()
        add_observation_information(lam, eta, self._gram, self._proj, self.dims,
                                    self._inv_var, self.promp.n_basis)
        return lam, eta

    def _evaluate(self) -> tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]]:
        """Return the estimate, and per candidate the Cholesky factor and L^-1 eta."""
        if self._cache is not None:
            return self._cache
        lam, eta = self._posterior_information()
        n_cand = self.durations_s.size
        try:
            lower = np.linalg.cholesky(lam)
        except np.linalg.LinAlgError as err:
            msg = ('estimate: the posterior precision is not positive definite; increase '
                   'noise_std_m or check the ProMP')
            raise PhaseEstimationError(msg) from err
        # numpy has no batched triangular solve; LAPACK trtrs per candidate is ~5 us each.
        whitened = np.empty_like(eta)
        for c in range(n_cand):
            whitened[c] = dtrtrs(lower[c], eta[c], lower=1)[0]
        return self._finish(lower, whitened)

    def _log_likelihood(self, lower: NDArray[np.float64],
                        whitened: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the prefix log-likelihood of the candidates whose factors are given.

        ``lower`` (n, S, S): Cholesky factors of their posterior precisions (lower
        triangle read); ``whitened`` (n, S): ``L^-1 eta``.
        """
        logdet_post = 2.0 * np.log(np.diagonal(lower, axis1=1, axis2=2)).sum(axis=1)
        quad = self._weighted_sq + self._const - np.einsum('ij,ij->i', whitened, whitened)
        n_obs = self._n_samples * self.dims.size
        # Equation (12) integrated over the prefix, via the matrix determinant lemma.
        return -0.5 * (n_obs * math.log(2.0 * math.pi)
                       + self._n_samples * self._logdet_noise_per_sample
                       + logdet_post + quad)

    def _finish(self, lower: NDArray[np.float64], whitened: NDArray[np.float64]
                ) -> tuple[PhaseEstimate, NDArray[np.float64], NDArray[np.float64]]:
        """Turn the per-candidate Cholesky factors and whitened vectors into the estimate.

        Shared by this estimator and :class:`hybrid_predictor.fast_path.FastPhaseEstimator`,
        which compute ``lower`` (posterior precision factors) and ``whitened`` differently.
        """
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

    def predict(self, n_steps: int = 100, group_size: int = 3, *, mixture: bool = False,
                min_weight: float = 1e-3) -> Prediction:
        """Predict the remaining motion from now to its predicted end.

        Parameters
        ----------
        n_steps : int
            Future steps, evenly spaced in time from just after the newest sample to the
            predicted end (``min_step_s`` long if that end has passed).
        group_size : int
            Coordinates per point for the covariance blocks (3 = xyz).
        mixture : bool
            False: the ProMP conditioned at the MAP duration, up to that duration. True: the
            moment-matched mixture over the candidates with posterior >= ``min_weight``
            (renormalised), each conditioned at its own phases and evaluated at the same
            times, up to the posterior mean duration; its covariance includes the spread
            of the candidates' means (timing uncertainty). Costs one (D*K)^3 inverse per
            candidate used.
        min_weight : float
            Smallest posterior weight of a candidate in the mixture.

        Returns
        -------
        Prediction
            ``conditioned`` is always the MAP candidate's conditioned ProMP.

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
            return self._blend(Prediction(times_s=times, phases=phases, mean_m=mean,
                                          cov_blocks_m2=blocks, duration_s=duration,
                                          conditioned=conditioned), now, group_size)
        if self.promp.n_dims % group_size:
            msg = f'group_size: expected a divisor of {self.promp.n_dims}, got {group_size}'
            raise PhaseEstimationError(msg)
        used = np.flatnonzero(estimate.posterior >= min(min_weight, estimate.posterior[best]))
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
        full = second - mean[:, :, None] * mean[:, None, :]
        return self._blend(Prediction(times_s=times, phases=phases, mean_m=mean,
                                      cov_blocks_m2=group_blocks(full, group_size),
                                      duration_s=duration, conditioned=conditioned),
                           now, group_size)

    def minimum_jerk_weight(self, phase: float = 0.0) -> float:
        """Return the completion's weight at ``phase`` of the newest sample (0 when off).

        ``beta_0 = kappa / (kappa + n_demos)``, plus ``(1 - beta_0) phase^r`` with
        ``r = minimum_jerk_rise`` > 0 (module docstring); ``phase`` is clipped to [0, 1].
        """
        if self.minimum_jerk_kappa <= 0.0:
            return 0.0
        n_demos = int(getattr(self.promp, 'demo_weights_', np.empty((0, 0))).shape[0])
        beta = self.minimum_jerk_kappa / (self.minimum_jerk_kappa + n_demos)
        if self.minimum_jerk_rise > 0.0:
            beta += (1.0 - beta) * min(max(float(phase), 0.0), 1.0) ** self.minimum_jerk_rise
        return beta

    def state_now(self, conditioned: ProMP, duration_s: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Position and velocity of every ProMP coordinate at the newest sample.

        Observed coordinates: the newest sample and the slope of a least-squares quadratic
        over the last ``state_n_fit`` samples (linear for two, zero for one). The others:
        the conditioned ProMP's mean and its time derivative at the current phase.

        Returns
        -------
        position_m, velocity_mps : numpy.ndarray, each shape (D,)

        """
        now = max(self._elapsed_s, 0.0)
        step = 1e-4
        z = np.clip(now / duration_s + np.array([-step, 0.0, step]), 0.0, 1.0)
        around = self._mean_at(conditioned, z)
        position = around[1].copy()
        if z[2] > z[0]:
            velocity = (around[2] - around[0]) / (float(z[2] - z[0]) * duration_s)
        else:
            # Past the end (all three phases clipped to 1) the mean is constant.
            velocity = np.zeros_like(position)
        if self._recent_t.size:
            position[self.dims] = self._recent_y[-1]
            if self._recent_t.size >= 2 and self._recent_t[-1] > self._recent_t[0]:
                velocity[self.dims] = self._recent_slope()
            else:
                velocity[self.dims] = 0.0
        return position, velocity

    @staticmethod
    def _mean_at(conditioned: ProMP, phases: NDArray[np.float64]) -> NDArray[np.float64]:
        """Mean of every coordinate at ``phases`` (:meth:`state_now`'s ProMP part)."""
        return conditioned.mean_trajectory(phases)

    def _recent_slope(self) -> NDArray[np.float64]:
        """Slope at the newest sample of a least-squares quadratic over the recent samples.

        Linear for two samples; the time is taken relative to the newest one.
        """
        t = self._recent_t - self._recent_t[-1]
        degree = 2 if t.size >= 3 else 1
        return np.polynomial.polynomial.polyfit(t, self._recent_y, degree)[1]

    def _blend(self, prediction: Prediction, now: float, group_size: int) -> Prediction:
        """Mix the ProMP roll-out with the minimum-jerk completion (module docstring)."""
        mean, blocks, beta = self.complete_minimum_jerk(
            prediction.times_s, prediction.mean_m, prediction.cov_blocks_m2,
            prediction.conditioned, prediction.duration_s, group_size)
        if beta <= 0.0:
            return prediction
        return Prediction(times_s=prediction.times_s, phases=prediction.phases, mean_m=mean,
                          cov_blocks_m2=blocks, duration_s=prediction.duration_s,
                          conditioned=prediction.conditioned, minimum_jerk_weight=beta)

    def complete_minimum_jerk(self, times_s: NDArray[np.float64], mean_m: NDArray[np.float64],
                              cov_blocks_m2: NDArray[np.float64], conditioned: ProMP,
                              duration_s: float, group_size: int = 3
                              ) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Mix a roll-out of ``conditioned`` with the minimum-jerk completion.

        For callers that roll the conditioned ProMP out on their own time axis (e.g. the
        pipeline's mixture over targets): the completion runs from the state at the newest
        sample (:meth:`state_now`) to ``conditioned``'s end point, arriving at the last of
        ``times_s`` (the predicted end); see the module docstring for the weight.

        Parameters
        ----------
        times_s : numpy.ndarray, shape (n,)
            Times of the roll-out since the onset, s, after the newest sample.
        mean_m : numpy.ndarray, shape (n, D)
        cov_blocks_m2 : numpy.ndarray, shape (n, D // g, g, g)
        conditioned : ProMP
            The ProMP conditioned on the prefix (``Prediction.conditioned``).
        duration_s : float
            The duration the roll-out's phases were computed with, s.
        group_size : int

        Returns
        -------
        mean_m, cov_blocks_m2 : numpy.ndarray
            The mixture (the inputs themselves when the weight is 0).
        beta : float
            Weight of the completion.

        """
        now = max(self._elapsed_s, 0.0)
        beta = self.minimum_jerk_weight(now / duration_s)
        if beta <= 0.0:
            return mean_m, cov_blocks_m2, 0.0
        position, velocity = self.state_now(conditioned, duration_s)
        end = self._end_of(conditioned)
        remaining = max(float(times_s[-1]) - now, self.min_step_s)
        completion = self._completion(position, velocity, end, remaining,
                                      np.asarray(times_s) - now)
        diff = completion - mean_m
        mean = (1.0 - beta) * mean_m + beta * completion
        grouped = diff.reshape(diff.shape[0], -1, group_size)
        spread = grouped[..., :, None] * grouped[..., None, :]
        blocks = cov_blocks_m2 + beta * (1.0 - beta) * spread
        return mean, blocks, beta

    @staticmethod
    def _end_of(conditioned: ProMP) -> NDArray[np.float64]:
        """Return the conditioned mean at phase 1, (D,) (a step of complete_minimum_jerk)."""
        return conditioned.mean_trajectory(np.ones(1))[0]

    @staticmethod
    def _completion(position: NDArray[np.float64], velocity: NDArray[np.float64],
                    end: NDArray[np.float64], remaining_s: float,
                    offsets_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the minimum-jerk completion from the state at rest at ``end``, (n, D)."""
        return quintic(position, velocity, np.zeros_like(position), end, remaining_s,
                       offsets_s)

    def _conditioned(self, lower: NDArray[np.float64],
                     whitened: NDArray[np.float64]) -> ProMP:
        mean_w = dtrtrs(lower, whitened, lower=1, trans=1)[0]
        return self.promp.with_weight_distribution(mean_w, inverse_from_cholesky(lower))

    def step(self, time_s: float, position_m: ArrayLike,
             n_steps: int = 100) -> tuple[PhaseEstimate, Prediction]:
        """Add one sample, then return the new estimate and prediction (the online loop)."""
        self.add_sample(time_s, position_m)
        prediction = self.predict(n_steps)
        return self.estimate(), prediction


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
    :mod:`reach_eval.evaluation` for the level used and what it gives.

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
