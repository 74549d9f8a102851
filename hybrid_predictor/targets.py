"""Reach targets: known or discovered candidates, assignment, and the online target posterior.

Candidates
    :class:`TargetSet` holds target positions (world frame, m) and past-movement counts.
    Targets are *known* (configuration or the ``targets`` topic,
    :meth:`TargetSet.set_known`; they never move) or *discovered* by leader clustering of
    end points: within ``cluster_radius_m`` of the nearest target an end point joins it
    (a discovered target is the mean of its end points), otherwise it founds a new one, or
    is *unknown* (``None``) with ``discover = False``. Order matters only for clusters
    closer than about two radii.

Posterior while a movement unfolds
    :class:`TargetPosterior`: a prior (counts smoothed by ``prior_pseudo_count``) times the
    evidence since the onset:

    - with a model (``log_marginal_likelihood(phases, positions_m)``, e.g. a ProMP over
      ``observed_points``): ``evidence_weight * log p(prefix | model)`` at phases elapsed /
      ``duration_mean_s_`` (clipped to 1); ``align_start`` moves the prefix's first sample
      onto the model's mean start (only the displacement says where a movement goes);
    - without: a von Mises-Fisher-like score of the wrist displacement ``d`` against the
      unit direction ``u`` to the target, ``kappa * (cos(angle(d, u)) - 1)`` with
      ``kappa = 1 / (direction_noise_m**2 / |d|**2 + path_angle_sd_rad**2)`` (a short
      displacement's direction is noise), minus ``0.5 * (overshoot / overshoot_sd_m)**2``
      for progress beyond the target along ``u``.

    The two scores differ in scale: if only some targets have a model, all use the
    geometric score and the model targets share their group's weight by relative model
    evidence (score minus the log-mean-exp). Near the onset every score tends to 0.

Published policy
    ``'mixture'``: moment matching (:func:`combine_predictions`) with the posterior weights,
    so the one Gaussian per step covers every likely target while ambiguous.
    ``'most_likely'``: the argmax target (overconfident while ambiguous).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.errors import TargetError
from reach_common.settings import check_settings, setting

POLICIES = ('mixture', 'most_likely')
_POINTS = ('shoulder', 'elbow', 'wrist')


class TargetModel(Protocol):
    """What :class:`TargetPosterior` needs of a target's model (the ProMP API)."""

    def log_marginal_likelihood(self, phases: ArrayLike, positions_m: ArrayLike) -> float:
        """Return the log density of positions (m, D) observed at phases (m,)."""


@dataclass(frozen=True)
class TargetConfig:
    """Target discovery, the :class:`TargetPosterior` and the policy (``targets.*``)."""

    # One target's end points lie within a few cm, targets tens of cm apart.
    cluster_radius_m: float = setting(0.08, 'Assignment and clustering radius around a target',
                                      unit='m', low=0.0, low_open=True)
    discover: bool = setting(True, 'Found new targets from end points away from every target')
    prior_pseudo_count: float = setting(1.0, "Dirichlet pseudo-count added to every target's "
                                             'count for the prior', low=0.0, low_open=True)
    # 100 Hz samples are far from independent given a ProMP fitted on a few movements.
    evidence_weight: float = setting(0.1, "Tempering of the models' log-likelihood", low=0.0,
                                     low_open=True, high=1.0)
    default_duration_s: float = setting(1.0, 'Phase scale of a model without duration_mean_s_',
                                        unit='s', low=0.0, low_open=True)
    align_start: bool = setting(True, "Translate the prefix onto the model's mean start before "
                                      'scoring')
    direction_noise_m: float = setting(0.01, 'Noise of the wrist displacement in the geometric '
                                             'score', unit='m', low=0.0, low_open=True)
    path_angle_sd_rad: float = setting(0.35, 'Spread of the displacement direction around the '
                                             'target direction', unit='rad', low=0.0,
                                       low_open=True)
    overshoot_sd_m: float = setting(0.05, 'Scale of the penalty for progress beyond a target',
                                    unit='m', low=0.0, low_open=True)
    observed_points: tuple[str, ...] = setting(('elbow', 'wrist'), 'Points stacked, in this '
                                                                   "order, into a model's "
                                                                   'observation vector',
                                               choices=_POINTS)
    policy: str = setting('mixture', 'Published policy: moment-matched mixture or the '
                                     'most likely target', choices=POLICIES)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`TargetError` naming the first bad one."""
        check_settings(self, TargetError, 'targets.')
        points = self.observed_points
        if not points or len(set(points)) != len(points):
            msg = (f'targets.observed_points: expected a non-empty tuple of distinct names, '
                   f'got {points!r}')
            raise TargetError(msg)


def _as_positions(positions_m: ArrayLike, name: str) -> NDArray[np.float64]:
    positions = np.asarray(positions_m, dtype=np.float64)
    if positions.ndim == 1 and positions.size == 0:
        positions = positions.reshape(0, 3)
    if positions.ndim != 2 or positions.shape[1] != 3 or not np.all(np.isfinite(positions)):
        msg = f'{name}: expected finite positions of shape (k, 3), got shape {positions.shape}'
        raise TargetError(msg)
    return positions.copy()


def _as_point(point_m: ArrayLike, name: str) -> NDArray[np.float64]:
    point = np.asarray(point_m, dtype=np.float64)
    # A sum is cheaper than isfinite + all; NaN and inf propagate through it.
    if point.shape != (3,) or not math.isfinite(float(point.sum())):
        msg = f'{name}: expected a finite position of shape (3,), got {point!r}'
        raise TargetError(msg)
    return point


class TargetSet:
    """Candidate targets with past-movement counts; known or discovered online.

    ``positions_m`` (k, 3): known targets (world frame, m); default none.
    """

    def __init__(self, positions_m: ArrayLike | None = None,
                 config: TargetConfig | None = None) -> None:
        """Start with the known targets (count 0 each)."""
        self.config = TargetConfig() if config is None else config
        known = _as_positions(np.empty((0, 3)) if positions_m is None else positions_m,
                              'positions_m')
        self._positions = known
        self._sums = known.copy()
        self._counts = np.zeros(known.shape[0], dtype=np.int64)
        self._known = np.ones(known.shape[0], dtype=bool)

    @property
    def n_targets(self) -> int:
        """Return the number of candidate targets."""
        return int(self._positions.shape[0])

    @property
    def positions_m(self) -> NDArray[np.float64]:
        """Return a copy of the target positions, (k, 3) m."""
        return self._positions.copy()

    @property
    def counts(self) -> NDArray[np.int64]:
        """Return a copy of the movements assigned to each target, (k,)."""
        return self._counts.copy()

    @property
    def known(self) -> NDArray[np.bool_]:
        """Return which targets are known rather than discovered, (k,) bool."""
        return self._known.copy()

    def set_known(self, positions_m: ArrayLike) -> None:
        """Replace all targets by known ones (e.g. a new ``targets`` message).

        A new target inherits the counts of old ones within ``cluster_radius_m`` (the prior
        survives a re-publication).
        """
        new = _as_positions(positions_m, 'positions_m')
        counts = np.zeros(new.shape[0], dtype=np.int64)
        if self.n_targets and new.shape[0]:
            distances = np.linalg.norm(self._positions[:, None, :] - new[None, :, :], axis=2)
            nearest = np.argmin(distances, axis=1)
            for old, j in enumerate(nearest):
                if distances[old, j] <= self.config.cluster_radius_m:
                    counts[j] += self._counts[old]
        self._positions = new
        self._sums = new.copy()
        self._counts = counts
        self._known = np.ones(new.shape[0], dtype=bool)

    def nearest(self, point_m: ArrayLike) -> tuple[int | None, float]:
        """Return the nearest target within ``cluster_radius_m`` (or None) and its distance."""
        point = _as_point(point_m, 'point_m')
        if not self.n_targets:
            return None, math.inf
        distances = np.linalg.norm(self._positions - point, axis=1)
        index = int(np.argmin(distances))
        distance = float(distances[index])
        return (index if distance <= self.config.cluster_radius_m else None), distance

    def assign(self, point_m: ArrayLike) -> int | None:
        """Return an end point's target (nearest within radius, or None); no change."""
        return self.nearest(point_m)[0]

    def observe(self, point_m: ArrayLike) -> int | None:
        """Record a movement's end point; return its target (new if discovered) or None.

        Usable as the segmenter's ``assign_target``.
        """
        point = _as_point(point_m, 'point_m')
        index, _ = self.nearest(point)
        if index is None:
            if not self.config.discover:
                return None
            self._positions = np.vstack([self._positions, point])
            self._sums = np.vstack([self._sums, np.zeros(3)])
            self._counts = np.append(self._counts, 0)
            self._known = np.append(self._known, False)
            index = self.n_targets - 1
        self._counts[index] += 1
        if not self._known[index]:
            self._sums[index] += point
            self._positions[index] = self._sums[index] / self._counts[index]
        return index

    def prior(self) -> NDArray[np.float64]:
        """Return the prior ``(counts + pseudo_count) / sum``, (k,)."""
        weights = self._counts + self.config.prior_pseudo_count
        return weights / weights.sum()


def _logsumexp(values: NDArray[np.float64]) -> float:
    top = float(np.max(values))
    return top + math.log(float(np.sum(np.exp(values - top))))


class TargetPosterior:
    """Posterior over candidate targets from the samples of the running movement.

    Parameters
    ----------
    targets_m : array_like, shape (k, 3)
        World frame, m.
    models : sequence of (TargetModel or None), length k, optional
        None (default for all): the geometric score.
    prior : array_like, shape (k,), optional
        Probabilities or counts; default uniform.
    config : TargetConfig, optional

    """

    def __init__(self, targets_m: ArrayLike, models: Sequence[Any] | None = None,
                 prior: ArrayLike | None = None, config: TargetConfig | None = None) -> None:
        """Check the targets, models and prior; no movement is running yet."""
        self.config = TargetConfig() if config is None else config
        self.targets_m = _as_positions(targets_m, 'targets_m')
        k = self.targets_m.shape[0]
        if k == 0:
            msg = 'targets_m: expected at least one target, got none'
            raise TargetError(msg)
        self.models = [None] * k if models is None else list(models)
        if len(self.models) != k:
            msg = f'models: expected {k} entries (one per target), got {len(self.models)}'
            raise TargetError(msg)
        for index, model in enumerate(self.models):
            if model is not None and not callable(getattr(model, 'log_marginal_likelihood',
                                                          None)):
                msg = (f'models[{index}]: expected None or an object with '
                       f'log_marginal_likelihood(phases, positions_m), got '
                       f'{type(model).__name__}')
                raise TargetError(msg)
        weights = np.ones(k) if prior is None else np.asarray(prior, dtype=np.float64)
        if (weights.shape != (k,) or not np.all(np.isfinite(weights)) or np.any(weights < 0)
                or weights.sum() <= 0.0):
            msg = (f'prior: expected {k} finite non-negative weights with a positive sum, '
                   f'got {weights!r}')
            raise TargetError(msg)
        self.prior = weights / weights.sum()
        with np.errstate(divide='ignore'):
            # log(0) = -inf: a target with prior 0 stays at probability 0.
            self._log_prior = np.log(self.prior)
        self._has_model = np.array([m is not None for m in self.models])
        self._durations_s = np.array([
            float(getattr(m, 'duration_mean_s_', self.config.default_duration_s))
            if m is not None else self.config.default_duration_s for m in self.models])
        self._starts = [self._model_start(m) for m in self.models]
        self._onset_s: float | None = None
        self._times: list[float] = []
        self._observations: list[NDArray[np.float64]] = []
        self._wrists: list[NDArray[np.float64]] = []
        self._direction = np.zeros((k, 3))
        self._distance_m = np.zeros(k)
        self._cache: NDArray[np.float64] | None = None

    @classmethod
    def from_target_set(cls, targets: TargetSet, models: Sequence[Any] | None = None
                        ) -> TargetPosterior:
        """Build a posterior over a :class:`TargetSet`: its positions, its prior, its config."""
        return cls(targets.positions_m, models, targets.prior(), targets.config)

    def _model_start(self, model: Any) -> NDArray[np.float64] | None:
        if model is None or not self.config.align_start:
            return None
        mean_trajectory = getattr(model, 'mean_trajectory', None)
        if not callable(mean_trajectory):
            return None
        return np.asarray(mean_trajectory(np.zeros(1)), dtype=np.float64).reshape(-1)

    @property
    def n_targets(self) -> int:
        """Return the number of candidate targets."""
        return int(self.targets_m.shape[0])

    @property
    def n_samples(self) -> int:
        """Return the number of samples of the running movement."""
        return len(self._times)

    def start(self, t_onset_s: float) -> None:
        """Begin a movement at its (backdated) onset; forget the previous one."""
        if not math.isfinite(float(t_onset_s)):
            msg = f't_onset_s: expected a finite time, got {t_onset_s!r}'
            raise TargetError(msg)
        self._onset_s = float(t_onset_s)
        self._times, self._observations, self._wrists = [], [], []
        self._cache = None

    def add_sample(self, t_s: float, shoulder_m: ArrayLike, elbow_m: ArrayLike,
                   wrist_m: ArrayLike) -> None:
        """Add one sample of the running movement (joint positions, m)."""
        if self._onset_s is None:
            msg = 'add_sample: expected a running movement, got none; call start() first'
            raise TargetError(msg)
        joints = {'shoulder': _as_point(shoulder_m, 'shoulder_m'),
                  'elbow': _as_point(elbow_m, 'elbow_m'),
                  'wrist': _as_point(wrist_m, 'wrist_m')}
        self._times.append(float(t_s))
        self._observations.append(np.concatenate([joints[p]
                                                  for p in self.config.observed_points]))
        self._wrists.append(joints['wrist'])
        if len(self._wrists) == 1:
            # Start-to-target directions and distances, fixed per movement.
            to_target = self.targets_m - joints['wrist']
            self._distance_m = np.linalg.norm(to_target, axis=1)
            self._direction = to_target / np.maximum(self._distance_m, 1e-9)[:, None]
        self._cache = None

    def update(self, t_s: float, shoulder_m: ArrayLike, elbow_m: ArrayLike,
               wrist_m: ArrayLike) -> NDArray[np.float64]:
        """Add a sample and return the posterior probabilities, (k,)."""
        self.add_sample(t_s, shoulder_m, elbow_m, wrist_m)
        return self.probabilities()

    def scores(self) -> NDArray[np.float64]:
        """Return each target's evidence score (log-likelihood + a constant), (k,)."""
        k = self.n_targets
        if not self._times:
            return np.zeros(k)
        if not np.any(self._has_model):
            return self._geometric_scores()
        model_scores = self._model_scores()
        if np.all(self._has_model):
            return model_scores
        geometric = self._geometric_scores()
        # Mixed: see the module docstring.
        inside = model_scores[self._has_model]
        relative = inside - (_logsumexp(inside) - math.log(inside.size))
        out = geometric.copy()
        out[self._has_model] += relative
        return out

    def probabilities(self) -> NDArray[np.float64]:
        """Return the posterior over the targets, (k,)."""
        if self._cache is None:
            log_post = self._log_prior + self.scores()
            finite = np.isfinite(log_post)
            posterior = np.zeros(self.n_targets)
            if np.any(finite):
                posterior[finite] = np.exp(log_post[finite] - np.max(log_post[finite]))
            self._cache = posterior / posterior.sum()
        return self._cache.copy()

    def most_likely(self) -> int:
        """Return the index of the most probable target."""
        return int(np.argmax(self.probabilities()))

    def _model_scores(self) -> NDArray[np.float64]:
        elapsed = np.asarray(self._times) - self._onset_s
        observations = np.asarray(self._observations)
        scores = np.zeros(self.n_targets)
        for index, model in enumerate(self.models):
            if model is None:
                continue
            phases = np.clip(elapsed / self._durations_s[index], 0.0, 1.0)
            positions = observations
            start = self._starts[index]
            if start is not None:
                if start.shape != observations[0].shape:
                    msg = (f'models[{index}]: expected a mean start of {observations.shape[1]} '
                           f'coordinates (observed_points), got {start.shape[0]}')
                    raise TargetError(msg)
                positions = observations - observations[0] + start
            log_lik = float(model.log_marginal_likelihood(phases, positions))
            scores[index] = self.config.evidence_weight * log_lik
        return scores

    def _geometric_scores(self) -> NDArray[np.float64]:
        cfg = self.config
        displacement = self._wrists[-1] - self._wrists[0]
        length = math.sqrt(float(displacement @ displacement))
        if length <= 0.0:
            return np.zeros(self.n_targets)
        kappa = 1.0 / ((cfg.direction_noise_m / length) ** 2 + cfg.path_angle_sd_rad ** 2)
        progress = self._direction @ displacement
        cosine = progress / length
        overshoot = np.maximum(progress - self._distance_m, 0.0)
        return kappa * (cosine - 1.0) - 0.5 * (overshoot / cfg.overshoot_sd_m) ** 2


def combine_predictions(probabilities: ArrayLike, means: ArrayLike, covariances: ArrayLike,
                        policy: str = 'mixture'
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Combine per-target predictions into the published one (see the module docstring).

    ``probabilities`` (k,), ``means`` (k, ..., d) m, ``covariances`` (k, ..., d, d) m^2;
    returns mean (..., d) and covariance (..., d, d).
    """
    weights = np.asarray(probabilities, dtype=np.float64)
    mu = np.asarray(means, dtype=np.float64)
    cov = np.asarray(covariances, dtype=np.float64)
    if weights.ndim != 1 or mu.shape[0] != weights.shape[0] or cov.shape != (
            mu.shape + mu.shape[-1:]):
        msg = (f'combine_predictions: expected probabilities (k,), means (k, ..., d) and '
               f'covariances (k, ..., d, d), got {weights.shape}, {mu.shape}, {cov.shape}')
        raise TargetError(msg)
    if policy == 'most_likely':
        best = int(np.argmax(weights))
        return mu[best].copy(), cov[best].copy()
    if policy != 'mixture':
        msg = f'policy: expected one of {", ".join(POLICIES)}, got {policy!r}'
        raise TargetError(msg)
    weights = weights / weights.sum()
    # A loop over the few targets (cheaper than np.tensordot's set-up).
    mean = weights[0] * mu[0]
    for weight, member in zip(weights[1:], mu[1:]):
        mean += weight * member
    spread = mu - mean
    second = cov + spread[..., :, None] * spread[..., None, :]
    covariance = weights[0] * second[0]
    for weight, member in zip(weights[1:], second[1:]):
        covariance += weight * member
    return mean, covariance
