"""Predictor core: segmentation, target inference, phase, roll-out and learning (Sec. 4.3).

:class:`PredictorCore` is the ROS-free part of the predictor node: one time-assembled
sample (shoulder, elbow, wrist, world frame) per :meth:`PredictorCore.push_sample`; between
calls :meth:`PredictorCore.pop_events` yields ``converged/1`` events.

Per sample
    :class:`~hybrid_predictor.segmentation.OnlineSegmenter`; during a movement each target's
    :class:`~hybrid_predictor.phase.PhaseEstimator` (``prediction.phase_observed_points``)
    gives phase and duration. Target posterior: ``prediction.target_prior`` times each
    target's tempered prefix likelihood over its duration grid (``target_evidence =
    'phase'``) or :class:`~hybrid_predictor.targets.TargetPosterior` (``'posterior'``). Used
    targets are conditioned and rolled out on ``prediction.n_steps`` steps to the predicted
    end (mean and 3x3 covariance per point).

Open set (``open_set.*``, :mod:`hybrid_predictor.open_set`)
    Every prediction also holds a *new-target* component: a minimum-jerk reach fitted to
    the prefix with the person's own reach length, duration ratio and early lift. Known
    against new is weighed by each target's end-point and path evidence under a
    Dirichlet-process prior (``StepOutput.new_target_probability``); the known targets
    share the rest by their prefix likelihood times their end-point evidence. With no
    target yet (the first reach of a session) the new-target component alone predicts.

Target policy (``targets.policy``)
    ``'mixture'``: targets with posterior >= ``prediction.min_target_probability`` (at most
    ``max_mixture_targets``, the best always in, renormalised) rolled out on ONE time grid
    ending at their probability-weighted mean end (an earlier end holds its posture) and
    moment-matched (:func:`~hybrid_predictor.targets.combine_predictions`), so the
    covariance covers every likely target while ambiguous. ``'most_likely'``: the argmax
    alone (cheaper, overconfident while ambiguous).

Seeding (Sec. 4.3.1)
    A target gets its ProMP at the :class:`MovementEnded` that discovers it or, if known, at
    the first :class:`MovementStarted` (the start posture is needed). First a *fallback*
    prior: a minimum-jerk wrist line from the start posture to the target, shoulder and
    elbow moving by ``seeding.fallback_*_ratio`` of it, duration from previous movements or
    the distance model. Meanwhile the composite-model seed runs on the ``executor``
    (default one thread) and is polled without waiting (``Future.done``); a ready seed
    replaces the prior, the stored movements are replayed onto it (Sec. 4.3.2) and the
    monitor rebuilt. A running movement keeps its models. A failed seed is counted
    (``seed_failed:<error class>``) and the fallback stays.

Learning (Sec. 4.3.2-4.3.3)
    At each :class:`MovementEnded` the end wrist is assigned to a target
    (``TargetSet.observe``), the movement updates its ProMP and the
    :class:`~hybrid_predictor.promp.ConvergenceMonitor` checks convergence; once converged
    with a final prior (seeded, or seeding off or failed) one
    :class:`~ioc_worker.converged.ConvergedMovement` is queued (re-armed when it unconverges).

Output
    During a movement a :class:`StepOutput` per sample: ``'predicting'`` (used targets
    seeded), ``'predicting_unseeded'``, or ``'fallback'`` (failed or invalid prediction: the
    newest posture held with ``prediction.fallback_std_m``). Between movements None, or with
    ``prediction.publish_resting`` a ``'resting'`` hold for ``resting_horizon_s``. No target
    known and the open set off: None, counted ``no_target``. Outputs are validated (finite,
    increasing times, PSD covariances); failures count as ``fallback:<reason>``.

Resets
    A backwards stamp calls :meth:`PredictorCore.reset` (``reset:time_backwards``), a gap
    resets the segmenter (``reset:gap``); both keep targets, models and pending seeds.
    Non-finite samples (``dropped_nonfinite``) and duplicate stamps (``duplicates``) drop.

Threads: call every method from one thread. The seed executor touches only the seeder
(under a lock); with a :class:`concurrent.futures.ProcessPoolExecutor` and the default
seeder the seeds run in a worker process (:mod:`hybrid_predictor.seed_worker`), as a seed
holds the GIL. Run with ``OPENBLAS_NUM_THREADS=1`` (small Cholesky factorisations slow down
with more threads).

Coalescing: ``push_sample(..., predict=False)`` learns without predicting (``coalesced``);
:meth:`PredictorCore.predict_latest` then predicts on the newest sample.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
import dataclasses
from dataclasses import dataclass, field
import functools
import math
import pickle
import threading
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.config import POINTS, PredictorConfig
from hybrid_predictor.errors import (
    PhaseEstimationError, PipelineError, ProMPError, TargetError,
)
from hybrid_predictor.evidence import logsumexp, onset_log_density
from hybrid_predictor.marginal import observed_marginal
from hybrid_predictor.minimum_jerk import normalised_profile
from hybrid_predictor.mixture import min_eigenvalue_below, roll_out_targets
from hybrid_predictor.open_set import (
    direction_log_density, direction_offsets, DirectionTable, end_point_log_densities,
    fit_habits, NewTargetModel, open_set_posterior, path_angle_rad,
)
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ConvergenceMonitor, ProMP
from hybrid_predictor.seed_worker import prepare_worker_seeder, seed_in_worker
from hybrid_predictor.seeding import CompositeModelSeeder, SeedConfig
from hybrid_predictor.segmentation import (
    Movement, MovementCancelled, MovementEnded, MovementStarted, OnlineSegmenter, Posture,
    SegmenterReset,
)
from hybrid_predictor.targets import combine_predictions, TargetPosterior, TargetSet
from ioc_worker.arm_model import ArmParams, observe_joint_angles
from ioc_worker.converged import converged_movement_from_mean, ConvergedMovement
from ioc_worker.errors import ArmModelError, ConvergedError

STATUS_PREDICTING = 'predicting'
STATUS_UNSEEDED = 'predicting_unseeded'
STATUS_FALLBACK = 'fallback'
STATUS_RESTING = 'resting'
# Bound of the cache of sample-free phase estimators (stale ones are pruned anyway).
_MAX_ESTIMATOR_TEMPLATES = 256
# Prefix samples (evenly spread, first and newest included) of the new-target fit.
_OPEN_SET_SAMPLES = 25
# Reaches whose length and duration ratio the new-target component's priors average.
_MAX_REMEMBERED_REACHES = 100


@dataclass(frozen=True, eq=False)
class StepOutput:
    """Prediction after one sample (what the node publishes).

    Attributes
    ----------
    person_id : str
    stamp_s : float
        Newest sample used, s.
    t_s : numpy.ndarray, shape (n_steps,)
        After ``stamp_s``, s, strictly increasing, > 0.
    means_m : numpy.ndarray, shape (n_steps, 3, 3)
        (shoulder, elbow, wrist) xyz, world frame, m.
    covariances_m2 : numpy.ndarray, shape (n_steps, 3, 3, 3)
        Per point, m^2.
    target_probabilities : numpy.ndarray, shape (k,)
        Posterior (the prior when resting); empty without targets.
    most_likely_target : int or None
    phase, duration_s, movement_id : float, float, int or None
        Phase in [0, 1], predicted duration (s), movement number; None when resting.
    model_version : int or None
        Person model that seeded the best target; None = default weights or unseeded.
    status : str
        ``'predicting'``, ``'predicting_unseeded'``, ``'fallback'`` or ``'resting'``.
    new_target_probability : float
        Weight of the new-target component (:mod:`hybrid_predictor.open_set`); the known
        targets share the rest by ``target_probabilities``.

    """

    person_id: str
    stamp_s: float
    t_s: NDArray[np.float64]
    means_m: NDArray[np.float64]
    covariances_m2: NDArray[np.float64]
    target_probabilities: NDArray[np.float64]
    most_likely_target: int | None
    phase: float | None
    duration_s: float | None
    movement_id: int | None
    model_version: int | None
    status: str
    new_target_probability: float = 0.0

    @property
    def wrist_m(self) -> NDArray[np.float64]:
        """Predicted wrist mean, (n_steps, 3) m."""
        return self.means_m[:, 2]


# ------------------------------------------------------------------------------ internals


class _ObservedModel:
    """A 9-D ProMP seen through the target posterior's ``observed_points``."""

    def __init__(self, promp: ProMP, dims: NDArray[np.int64]) -> None:
        self.promp = promp
        self.dims = [int(d) for d in dims]
        self.duration_mean_s_ = promp.duration_mean_s_

    def log_marginal_likelihood(self, phases: ArrayLike, positions_m: ArrayLike) -> float:
        return self.promp.log_marginal_likelihood(phases, positions_m, dims=self.dims)

    def mean_trajectory(self, phases: ArrayLike) -> NDArray[np.float64]:
        return self.promp.mean_trajectory(phases)[:, self.dims]


@dataclass(eq=False)
class _TargetState:
    """Learned model of one (person, target) and its seeding state."""

    target_id: int
    promp: ProMP
    monitor: ConvergenceMonitor
    start: Posture
    times_s: list[NDArray[np.float64]] = field(default_factory=list)
    positions_m: list[NDArray[np.float64]] = field(default_factory=list)
    seeded: bool = False
    seed_version: int | None = None
    pending_version: int | None = None
    future: Future | None = None
    seed_error: str | None = None
    converged_sent: bool = False
    # End wrist positions of its reaches (the end scatter of the open-set evidence), m, and
    # their RMS angles (scaled to the travel's start) from its mean path, rad.
    ends_m: deque = field(default_factory=lambda: deque(maxlen=_MAX_REMEMBERED_REACHES))
    path_angles_rad: deque = field(default_factory=lambda: deque(
        maxlen=_MAX_REMEMBERED_REACHES))

    @property
    def final_prior(self) -> bool:
        return self.seeded or self.seed_error is not None or self.future is None


@dataclass(eq=False)
class _Running:
    """Transient state of the running movement."""

    movement_id: int
    onset_s: float
    posterior: TargetPosterior | None
    models: list[ProMP]
    prior: NDArray[np.float64] | None
    seeded: list[bool]
    versions: list[int | None]
    times_s: list[float] = field(default_factory=list)
    positions_m: list[NDArray[np.float64]] = field(default_factory=list)
    # Target evidence models: ``models``, or their means under a pooled covariance
    # (``prediction.target_evidence_covariance``) estimated on ``evidence_grid``'s grid.
    evidence_models: list[ProMP] = field(default_factory=list)
    evidence_grid: ProMP | None = None
    # Phase estimators by target (-1: evidence_grid's), caught up with samples when used.
    estimators: dict[int, PhaseEstimator] = field(default_factory=dict)
    synced: dict[int, int] = field(default_factory=dict)
    onset_log_density: dict[int, float] = field(default_factory=dict)
    pruned: set[int] = field(default_factory=set)
    # Targets rolled out on the previous sample (synced together on the next).
    last_used: list[int] = field(default_factory=list)
    # Pooled evidence: observed weight means (J, S), duration log priors on the grid (J, C).
    evidence_means: NDArray[np.float64] | None = None
    evidence_log_priors: NDArray[np.float64] | None = None
    # The new-target component (None: open_set off), the targets' positions (k, 3) m and
    # end scatters (k,) m at the onset.
    new_target: NewTargetModel | None = None
    target_positions_m: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 3)))
    target_std_m: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    path_scatter_rad: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))


class _InlineFailure(PipelineError):
    """Internal marker: a prediction step produced an unusable result."""


@functools.lru_cache(maxsize=1024)
def _spread_rows(n: int) -> tuple[int, ...]:
    """Return at most ``_OPEN_SET_SAMPLES`` evenly spread rows of ``n``, first and last in."""
    return tuple(np.linspace(0.0, n - 1, min(n, _OPEN_SET_SAMPLES)).round().astype(int).tolist())


def _stack(shoulder: NDArray, elbow: NDArray, wrist: NDArray) -> NDArray[np.float64]:
    return np.concatenate([shoulder, elbow, wrist], axis=-1)


class PredictorCore:
    """Online predictor of one person's arm (see the module docstring).

    Parameters
    ----------
    person_id : str
    side : {'R', 'L'}
    arm_params : ArmParams
        For seeding and the converged postures.
    config : PredictorConfig, optional
    targets : TargetSet or array_like of shape (k, 3), optional
        Known targets (world frame, m); default none (all discovered).
    seeder : object with ``seed(...)`` like :class:`CompositeModelSeeder`, optional
        Default: a :class:`CompositeModelSeeder` built on the executor at the first seed.
    executor : concurrent.futures.Executor, optional
        Runs the seeds; default one thread owned (and closed) by the core.

    """

    def __init__(self, person_id: str, side: str, arm_params: ArmParams,
                 config: PredictorConfig | None = None, targets: Any = None,
                 seeder: Any = None, executor: Executor | None = None) -> None:
        """Check the arguments and start resting, with no learned model."""
        if not isinstance(person_id, str) or not person_id:
            msg = f'person_id: expected a non-empty str, got {person_id!r}'
            raise PipelineError(msg)
        if side not in ('R', 'L'):
            msg = f"side: expected 'R' or 'L', got {side!r}"
            raise PipelineError(msg)
        if not isinstance(arm_params, ArmParams):
            msg = f'arm_params: expected ArmParams, got {type(arm_params).__name__}'
            raise PipelineError(msg)
        self.config = PredictorConfig() if config is None else config
        if not isinstance(self.config, PredictorConfig):
            msg = f'config: expected a PredictorConfig, got {type(self.config).__name__}'
            raise PipelineError(msg)
        if seeder is not None and not callable(getattr(seeder, 'seed', None)):
            msg = f'seeder: expected an object with seed(...), got {type(seeder).__name__}'
            raise PipelineError(msg)
        if executor is not None and not isinstance(executor, Executor):
            msg = f'executor: expected a concurrent.futures.Executor, got {executor!r}'
            raise PipelineError(msg)
        self.person_id = person_id
        self.side = side
        self.arm_params = arm_params
        if isinstance(targets, TargetSet):
            self.targets = targets
        else:
            try:
                self.targets = TargetSet(targets, self.config.targets)
            except TargetError as err:
                raise PipelineError(f'targets: {err}') from err
        self._observed_dims = np.concatenate([
            np.arange(3) + 3 * POINTS.index(p) for p in self.targets.config.observed_points])
        self._phase_dims = np.concatenate([
            np.arange(3) + 3 * POINTS.index(p)
            for p in self.config.prediction.phase_observed_points])
        self._seeder = seeder
        self._seeder_lock = threading.Lock()
        self._owns_executor = executor is None
        self._executor = executor
        self._closed = False
        self._pending_targets: NDArray[np.float64] | None = None
        self._snapshot_targets()
        self.segmenter = OnlineSegmenter(self.config.segmentation)
        self.person_model: Any = None
        self._states: dict[int, _TargetState] = {}
        self._running: _Running | None = None
        self._next_movement_id = 0
        self._last_t: float | None = None
        self._last_posture: NDArray[np.float64] | None = None
        self._events: list[ConvergedMovement] = []
        self._stats: Counter[str] = Counter()
        self._evidence_cache: tuple[tuple[int, ...], list[ProMP], ProMP,
                                    list[ProMP]] | None = None
        # Sample-free phase estimators per (model, shared), restarted at each onset.
        self._estimator_templates: dict[tuple[int, bool],
                                        tuple[ProMP, PhaseEstimator]] = {}
        self._noise_m = self.config.promp.noise_std_m
        # See _evidence_setup_for.
        self._evidence_setup: tuple[ProMP, NDArray[np.float64], NDArray[np.float64]] | None = None
        # The person's reach lengths (m) and durations over the duration model's (open set).
        self._reach_lengths: deque[float] = deque(maxlen=_MAX_REMEMBERED_REACHES)
        self._duration_ratios: deque[float] = deque(maxlen=_MAX_REMEMBERED_REACHES)
        self._direction_offsets: deque[NDArray[np.float64]] = deque(
            maxlen=_MAX_REMEMBERED_REACHES)
        self._n_reaches = 0
        # Per target model: its mean wrist path's directions by distance (open set).
        self._direction_tables: dict[int, tuple[ProMP, DirectionTable]] = {}
        # Roll-out steps as fractions of the horizon, (n_steps,).
        n_steps = self.config.prediction.n_steps
        self._steps = np.arange(1, n_steps + 1) / n_steps

    # ------------------------------------------------------------------ public API

    @property
    def stats(self) -> dict[str, int]:
        """Return a copy of the counters (samples, drops, resets, fallbacks, seeds, events)."""
        return dict(self._stats)

    @property
    def in_movement(self) -> bool:
        """Return whether a movement is running."""
        return self._running is not None

    @property
    def model_version(self) -> int | None:
        """Return the newest accepted person model's version; None = default weights."""
        return None if self.person_model is None else int(self.person_model.version)

    def target_promp(self, target_id: int) -> ProMP | None:
        """Return the current learned ProMP of a target (None if it has none yet)."""
        state = self._states.get(int(target_id))
        return None if state is None else state.promp

    def target_seeded(self, target_id: int) -> bool:
        """Return whether a target's ProMP prior is the composite-model seed."""
        state = self._states.get(int(target_id))
        return state is not None and state.seeded

    def pending_seeds(self) -> int:
        """Return the number of seeds submitted and not yet applied or failed."""
        return sum(1 for s in self._states.values()
                   if s.future is not None and not s.seeded and s.seed_error is None)

    def pop_events(self) -> list[ConvergedMovement]:
        """Return and forget the queued converged movements, oldest first."""
        events, self._events = self._events, []
        return events

    def set_person_model(self, model: Any) -> bool:
        """Accept a newer person model for future seeds; return whether it is used."""
        version = getattr(model, 'version', None)
        if (not isinstance(version, (int, np.integer)) or isinstance(version, bool)
                or not callable(getattr(model, 'predict', None))):
            msg = (f'model: expected a PersonModel (integer version, predict), got '
                   f'{type(model).__name__}')
            raise PipelineError(msg)
        owner = getattr(model, 'person_id', self.person_id)
        if owner != self.person_id:
            msg = f'model: expected person {self.person_id!r}, got {owner!r}'
            raise PipelineError(msg)
        if self.person_model is not None and int(version) <= int(self.person_model.version):
            self._stats['person_model_ignored'] += 1
            return False
        self.person_model = model
        self._stats['person_model_accepted'] += 1
        return True

    def set_targets(self, positions_m: ArrayLike) -> None:
        """Replace the candidate targets by known ones (e.g. a ``targets`` message).

        A new target within ``targets.cluster_radius_m`` of an old one inherits its model;
        during a movement the change waits for its end, cancel or reset.
        """
        positions = np.asarray(positions_m, dtype=np.float64)
        if positions.ndim == 1 and positions.size == 0:
            positions = positions.reshape(0, 3)
        if positions.ndim != 2 or positions.shape[1] != 3 or not np.all(np.isfinite(positions)):
            msg = f'positions_m: expected finite positions of shape (k, 3), got {positions.shape}'
            raise PipelineError(msg)
        self._pending_targets = positions.copy()
        if self._running is None:
            self._apply_targets()

    def _apply_targets(self) -> None:
        positions, self._pending_targets = self._pending_targets, None
        self._sync_targets()
        old = self.targets.positions_m
        self.targets.set_known(positions)
        self._remap_states(old)
        self._stats['targets_set'] += 1

    def _remap_states(self, old: NDArray[np.float64]) -> None:
        radius = self.targets.config.cluster_radius_m
        states: dict[int, _TargetState] = {}
        taken: set[int] = set()
        for j, point in enumerate(self.targets.positions_m):
            if not old.shape[0]:
                break
            distances = np.linalg.norm(old - point, axis=1)
            i = int(np.argmin(distances))
            if distances[i] <= radius and i in self._states and i not in taken:
                taken.add(i)
                state = self._states[i]
                state.target_id = j
                states[j] = state
        self._states = states
        self._snapshot_targets()

    def _snapshot_targets(self) -> None:
        self._target_snapshot = (self.targets.positions_m, self.targets.known)

    def _sync_targets(self) -> None:
        """Remap the models if the TargetSet was replaced behind the core's back."""
        old, old_known = self._target_snapshot
        known = self.targets.known
        if (old.shape[0] == self.targets.n_targets and np.array_equal(known, old_known)
                and np.array_equal(self.targets.positions_m[known], old[old_known])):
            return
        self._remap_states(old)
        self._stats['targets_replaced_externally'] += 1

    def reset(self, reason: str = 'manual') -> None:
        """Drop the transient state (segmenter, movement, phase); keep the learned models."""
        self.segmenter.reset(reason=reason)
        self._drop_movement()
        self._last_t = None
        self._stats[f'reset:{reason}'] += 1

    def warm_up_seeder(self) -> Future | None:
        """Build the default seeder in an injected process pool's worker now.

        Only with a :class:`~concurrent.futures.ProcessPoolExecutor` and the default seeder
        (else returns None): the OCP set-up then happens at start-up. Returns the future.
        """
        if (self._seeder is not None or self._closed or not self.config.seeding.enabled
                or not isinstance(self._executor, ProcessPoolExecutor)):
            return None
        return self._executor.submit(prepare_worker_seeder, self.arm_params,
                                     self._seed_config())

    def close(self) -> None:
        """Stop requesting seeds; shut down an owned executor (pending seeds are cancelled)."""
        self._closed = True
        if self._owns_executor and self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    def __enter__(self) -> PredictorCore:
        """Return self (``with PredictorCore(...) as core``)."""
        return self

    def __exit__(self, *exc_info: Any) -> None:
        """Close the owned executor."""
        self.close()

    def push_sample(self, t_s: float, shoulder_m: ArrayLike, elbow_m: ArrayLike,
                    wrist_m: ArrayLike, predict: bool = True) -> StepOutput | None:
        """Process one time-assembled sample; return the prediction, or None.

        Parameters
        ----------
        t_s : float
            Acquisition stamp, s.
        shoulder_m, elbow_m, wrist_m : array_like, shape (3,)
            World frame, m; a non-finite value drops the sample.
        predict : bool
            False: learn only and return None (module docstring, coalescing).

        Returns
        -------
        StepOutput or None
            See the module docstring (Output).

        """
        self._stats['samples'] += 1
        try:
            t = float(t_s)
            posture = np.array([shoulder_m, elbow_m, wrist_m], dtype=np.float64)
        except (TypeError, ValueError) as err:
            msg = f'push_sample: expected a float stamp and three (3,) positions, got {err}'
            raise PipelineError(msg) from err
        if posture.shape != (3, 3):
            msg = f'push_sample: expected three positions of shape (3,), got {posture.shape}'
            raise PipelineError(msg)
        if not (math.isfinite(t) and math.isfinite(float(posture.sum()))):
            self._stats['dropped_nonfinite'] += 1
            return None
        if self._last_t is not None:
            if t == self._last_t:
                self._stats['duplicates'] += 1
                return None
            if t < self._last_t:
                self.reset('time_backwards')
        self._last_t = t
        self._last_posture = posture
        self._poll_seeds()
        for event in self.segmenter.push(t, posture[0], posture[1], posture[2]):
            self._handle(event, t)
        running = self._running
        if running is not None and (not running.times_s or t > running.times_s[-1]):
            self._add_sample(running, t, posture.reshape(9))
        if not predict:
            self._stats['coalesced'] += 1
            return None
        return self.predict_latest()

    def predict_latest(self) -> StepOutput | None:
        """Return the prediction for the newest accepted sample (as ``push_sample``)."""
        if self._last_t is None:
            return None
        t = self._last_t
        running = self._running
        if running is None:
            return self._resting(t) if self.config.prediction.publish_resting else None
        if not running.models and running.new_target is None:
            self._stats['no_target'] += 1
            return None
        return self._predict(running, t)

    # ------------------------------------------------------------------ events

    def _handle(self, event: Any, t: float) -> None:
        if isinstance(event, SegmenterReset):
            self._drop_movement()
            self._stats[f'reset:{event.reason}'] += 1
        elif isinstance(event, MovementStarted):
            self._start_movement(event)
        elif isinstance(event, MovementEnded):
            self._drop_movement()
            self._stats['movements_ended'] += 1
            self._learn(event.movement, t)
        elif isinstance(event, MovementCancelled):
            self._drop_movement()
            self._stats['movements_cancelled'] += 1

    def _drop_movement(self) -> None:
        self._running = None
        if self._pending_targets is not None:
            self._apply_targets()

    def _start_movement(self, event: MovementStarted) -> None:
        self._stats['movements_started'] += 1
        self._sync_targets()
        for index in range(self.targets.n_targets):
            if index not in self._states:
                self._new_target(index, event.start)
        k = self.targets.n_targets
        models = [self._states[i].promp for i in range(k)]
        posterior = None
        if k and self.config.prediction.target_evidence == 'posterior':
            observed = [_ObservedModel(m, self._observed_dims) for m in models]
            posterior = TargetPosterior.from_target_set(self.targets, observed)
            posterior.start(event.t_onset_s)
        prior = None
        if k:
            prior = (self.targets.prior() if self.config.prediction.target_prior == 'counts'
                     else np.full(k, 1.0 / k))
        evidence_models, evidence_grid = self._evidence_models(models)
        running = _Running(
            movement_id=self._next_movement_id, onset_s=float(event.t_onset_s),
            posterior=posterior, models=models, prior=prior,
            evidence_models=evidence_models, evidence_grid=evidence_grid,
            seeded=[self._states[i].seeded for i in range(k)],
            versions=[self._states[i].seed_version for i in range(k)])
        self._next_movement_id += 1
        if self.config.open_set.enabled:
            running.new_target = self._new_target_model()
            running.target_positions_m = self.targets.positions_m[:k].copy()
            running.target_std_m = np.array([self._target_scatter(self._states[i])
                                             for i in range(k)])
            running.path_scatter_rad = np.array([self._path_scatter(self._states[i])
                                                 for i in range(k)])
        self._running = running
        positions = _stack(event.shoulder_m, event.elbow_m, event.wrist_m)
        for t, y in zip(event.t_s.tolist(), positions):
            self._add_sample(running, t, y)

    def _evidence_models(self, models: list[ProMP]) -> tuple[list[ProMP], ProMP | None]:
        """Return the models of the target evidence and their shared grid's model.

        ``'own'`` (or one target): the models, no grid. ``'pooled'``: their means under the
        pooled covariance, plus a grid model spanning every target's duration range.
        """
        if self.config.prediction.target_evidence_covariance == 'own' or len(models) < 2:
            return list(models), None
        key = tuple(id(m) for m in models)
        if self._evidence_cache is None or self._evidence_cache[0] != key:
            # Weighted by inverse-Wishart degrees of freedom (prior strength + demos).
            dof = np.array([m.prior_strength + m.demo_weights_.shape[0] for m in models],
                           float)
            pooled = np.einsum('i,ijk->jk', dof / dof.sum(),
                               np.stack([m.weight_cov_ for m in models]))
            pooled = 0.5 * (pooled + pooled.T)
            evidence = [m.with_weight_distribution(m.weight_mean_, pooled) for m in models]
            # A duration distribution whose grid is the union of the targets' grids (mean
            # +- span_sd = 3 std, at least min_duration_s = 0.1 s).
            step = self.config.prediction.min_horizon_s
            lows = [max(0.1, m.duration_mean_s_ - 3.0 * m.duration_std_s_) for m in models]
            highs = [max(m.duration_mean_s_ + 3.0 * m.duration_std_s_, low + step)
                     for m, low in zip(models, lows)]
            low, high = min(lows), max(highs)
            grid = evidence[0].with_weight_distribution(evidence[0].weight_mean_, pooled)
            grid.duration_mean_s_ = 0.5 * (low + high)
            grid.duration_std_s_ = (high - low) / 6.0
            # (the cache keeps the models alive, so their ids stay theirs)
            self._evidence_cache = (key, evidence, grid, list(models))
        return list(self._evidence_cache[1]), self._evidence_cache[2]

    def _add_sample(self, running: _Running, t: float, y: NDArray[np.float64]) -> None:
        running.times_s.append(t)
        running.positions_m.append(y)
        if running.posterior is not None:
            running.posterior.add_sample(t, y[0:3], y[3:6], y[6:9])

    def _estimator(self, running: _Running, index: int) -> PhaseEstimator:
        """Return target ``index``'s phase estimator, given every sample so far.

        ``index`` -1: the pooled evidence's shared estimator.
        """
        estimator = running.estimators.get(index)
        if estimator is None:
            estimator = self._new_estimator(running, index)
            start = 0
        else:
            start = running.synced[index]
        n = len(running.times_s)
        if n - start == 1:
            estimator.add_sample(running.times_s[-1], running.positions_m[-1][self._phase_dims])
        elif n > start:
            estimator.add_samples(np.asarray(running.times_s[start:]),
                                  np.asarray(running.positions_m[start:])[:, self._phase_dims])
        running.synced[index] = n
        return estimator

    def _new_estimator(self, running: _Running, index: int) -> PhaseEstimator:
        """Start target ``index``'s (-1: the pooled evidence's) estimator, no samples yet."""
        model = running.evidence_grid if index < 0 else running.models[index]
        estimator = self._estimator_template(model, index < 0).restarted(running.onset_s)
        running.estimators[index] = estimator
        running.synced[index] = 0
        return estimator

    def _sync_estimators(self, running: _Running) -> None:
        """Give the newest sample to the likely-used estimators in one batch; others catch up."""
        if len(running.models) < 2:
            return
        n = len(running.times_s)
        # First prediction of a movement: every target.
        rolled = running.last_used or range(len(running.models))
        wanted = list(dict.fromkeys(self._evidence_indices(running) + [
            index for index in rolled if index not in running.pruned]))
        new = [index for index in wanted if index not in running.estimators]
        if len(new) >= 2:
            # The onset backlog to all of them at once.
            estimators = [self._new_estimator(running, index) for index in new]
            if n == 1:
                PhaseEstimator.add_sample_to_each(
                    estimators, running.times_s[0], running.positions_m[0][self._phase_dims])
            else:
                PhaseEstimator.add_samples_to_each(
                    estimators, np.asarray(running.times_s),
                    np.asarray(running.positions_m)[:, self._phase_dims])
            for index in new:
                running.synced[index] = n
        behind = [index for index in wanted if running.synced.get(index) == n - 1]
        if len(behind) < 2:
            return
        PhaseEstimator.add_sample_to_each([running.estimators[index] for index in behind],
                                          running.times_s[-1],
                                          running.positions_m[-1][self._phase_dims])
        for index in behind:
            running.synced[index] = n

    def _estimator_template(self, model: ProMP, shared: bool) -> PhaseEstimator:
        """Return ``model``'s sample-free phase estimator, restarted per movement.

        ``shared``: the pooled evidence's (own candidate grid).
        """
        key = (id(model), shared)
        cached = self._estimator_templates.get(key)
        if cached is not None and cached[0] is model:
            return cached[1]
        cfg = self.config.prediction
        template = PhaseEstimator(
            model, 0.0, dims=self._phase_dims,
            n_candidates=cfg.target_evidence_candidates if shared else cfg.n_phase_candidates,
            evidence_weight=cfg.phase_evidence_weight,
            min_step_s=cfg.min_horizon_s, minimum_jerk_kappa=float(cfg.minimum_jerk_kappa),
            minimum_jerk_rise=float(cfg.minimum_jerk_rise),
            map_full_every=cfg.phase_map_full_every)
        if len(self._estimator_templates) >= _MAX_ESTIMATOR_TEMPLATES:
            self._estimator_templates.clear()   # (a backstop: _prepare_estimation prunes)
        self._estimator_templates[key] = (model, template)
        return template

    # ------------------------------------------------------------------ models

    def _new_target(self, index: int, start: Posture) -> _TargetState:
        target = self.targets.positions_m[index]
        promp = self._fallback_promp(start, target, [])
        monitor = ConvergenceMonitor(self.config.promp.kl_threshold,
                                     self.config.promp.kl_n_consecutive)
        monitor.push(promp)
        state = _TargetState(target_id=index, promp=promp, monitor=monitor, start=start)
        self._states[index] = state
        self._prepare_estimation(promp)
        if self.config.seeding.enabled:
            self._request_seed(state, target)
        return state

    def _fallback_promp(self, start: Posture, target_m: NDArray[np.float64],
                        durations_s: list[float]) -> ProMP:
        cfg = self.config.seeding
        displacement = target_m - start.wrist_m
        if durations_s and cfg.use_previous_durations:
            duration = float(np.mean(durations_s))
        else:
            duration = cfg.duration.duration_s(float(np.linalg.norm(displacement)))
        s = normalised_profile(np.linspace(0.0, 1.0, cfg.fallback_n_samples))[:, None]
        line = _stack(start.shoulder_m + cfg.fallback_shoulder_ratio * s * displacement,
                      start.elbow_m + cfg.fallback_elbow_ratio * s * displacement,
                      start.wrist_m + s * displacement)
        return ProMP.from_seed(line, duration, prior_std_m=cfg.fallback_prior_std_m,
                               n_basis=self.config.promp.n_basis,
                               noise_std_m=self.config.promp.noise_std_m,
                               kappa_0=self.config.promp.kappa_0)

    def _request_seed(self, state: _TargetState, target_m: NDArray[np.float64]) -> None:
        if self._closed:
            self._stats['seed_skipped:closed'] += 1
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix='seed')
        durations = None
        if self.config.seeding.use_previous_durations and state.times_s:
            durations = [float(t[-1] - t[0]) for t in state.times_s]
        start = state.start
        person_model = self.person_model
        version = None if person_model is None else int(person_model.version)
        try:
            if self._seeder is None and isinstance(self._executor, ProcessPoolExecutor):
                state.future = self._executor.submit(
                    seed_in_worker, self.arm_params, self._seed_config(), start,
                    target_m.copy(), self.side, person_model, durations)
            else:
                state.future = self._executor.submit(
                    self._seed_task(start, target_m.copy(), person_model, durations))
        except (RuntimeError, pickle.PicklingError) as err:
            # Executor shut down or unpicklable person model: keep the fallback prior.
            state.seed_error = f'{type(err).__name__}: {err}'
            self._stats['seed_failed:executor'] += 1
            return
        state.seed_version = None
        state.pending_version = version
        self._stats['seeds_requested'] += 1

    def _seed_task(self, start: Posture, target_m: NDArray[np.float64], person_model: Any,
                   durations: list[float] | None) -> Callable[[], Any]:
        def run() -> Any:
            with self._seeder_lock:
                if self._seeder is None:
                    self._seeder = CompositeModelSeeder(self.arm_params,
                                                        config=self._seed_config())
                return self._seeder.seed(start.shoulder_m, start.elbow_m, start.wrist_m,
                                         target_m, self.side, person_model=person_model,
                                         previous_durations_s=durations)
        return run

    def _seed_config(self) -> SeedConfig:
        """``seeding.seed`` with ``promp.kappa_0`` unless its ``promp_options`` set one."""
        seed = self.config.seeding.seed
        if any(name == 'kappa_0' for name, _ in seed.promp_options):
            return seed
        options = seed.promp_options + (('kappa_0', self.config.promp.kappa_0),)
        return dataclasses.replace(seed, promp_options=options)

    def _poll_seeds(self) -> None:
        for state in self._states.values():
            future = state.future
            if future is None or state.seeded or state.seed_error is not None:
                continue
            if not future.done():
                continue
            if future.cancelled():
                state.seed_error = 'cancelled'
                self._stats['seed_failed:cancelled'] += 1
                continue
            error = future.exception()
            if error is not None:
                state.seed_error = f'{type(error).__name__}: {error}'
                self._stats[f'seed_failed:{type(error).__name__}'] += 1
                continue
            self._apply_seed(state, future.result())

    def _apply_seed(self, state: _TargetState, seed: Any) -> None:
        promp = getattr(seed, 'promp', None)
        if (not isinstance(promp, ProMP) or promp.n_dims != 9
                or not np.all(np.isfinite(promp.weight_mean_))):
            state.seed_error = 'invalid seed'
            self._stats['seed_failed:invalid'] += 1
            return
        monitor = ConvergenceMonitor(self.config.promp.kl_threshold,
                                     self.config.promp.kl_n_consecutive)
        monitor.push(promp)
        try:
            for times, positions in zip(state.times_s, state.positions_m):
                promp = promp.update(times, positions)
                monitor.push(promp)
        except ProMPError as err:
            state.seed_error = f'{type(err).__name__}: {err}'
            self._stats['seed_failed:replay'] += 1
            return
        state.promp = promp
        self._prepare_estimation(promp)
        state.monitor = monitor
        state.seeded = True
        self._release_movements(state)
        state.seed_version = state.pending_version
        state.converged_sent = False
        self._stats['seeds_applied'] += 1

    def _prepare_estimation(self, promp: ProMP) -> None:
        """Build a changed model's estimator now, not at a movement's first prediction.

        Templates of models no target holds are dropped.
        """
        try:
            self._estimator_template(promp, False)   # (its observed_marginal too)
        except PhaseEstimationError:
            pass   # raised again, and handled, where the estimator is built
        keep = {(id(state.promp), False) for state in self._states.values()}
        keep.add((id(promp), False))
        # The pooled evidence models change with it: prepare their estimator too.
        k = self.targets.n_targets
        if (self.config.prediction.target_evidence_covariance == 'pooled' and k >= 2
                and all(i in self._states for i in range(k))):
            evidence, grid = self._evidence_models([self._states[i].promp for i in range(k)])
            keep.add((id(grid), True))
            try:
                template = self._estimator_template(grid, True)
                self._evidence_setup_for(evidence, grid, template.durations_s)
            except PhaseEstimationError:
                pass
        self._estimator_templates = {key: value for key, value
                                     in self._estimator_templates.items() if key in keep}

    @staticmethod
    def _release_movements(state: _TargetState) -> None:
        """Forget a target's raw movements (kept for a seed replay) once its prior is final."""
        if state.final_prior and state.times_s:
            state.times_s.clear()
            state.positions_m.clear()

    def _new_target_model(self) -> NewTargetModel:
        """Return the new-target component of a movement, from the person's reaches so far."""
        cfg = self.config.open_set
        habits = fit_habits(cfg, self._reach_lengths, self._duration_ratios,
                            self._direction_offsets)
        duration = habits.duration_ratio * self.config.seeding.duration.duration_s(
            habits.length_m)
        return NewTargetModel(cfg, habits, duration, self.config.segmentation.backdate_speed_mps)

    def _target_scatter(self, state: _TargetState) -> float:
        """RMS distance per axis of a target's end points from their mean, with a prior, m.

        The prior (``open_set.target_std_m``) is worth one end point.
        """
        prior = self.config.open_set.target_std_m
        ends = np.asarray(state.ends_m).reshape(-1, 3)
        if ends.shape[0] < 2:
            return prior
        scatter = float(((ends - ends.mean(axis=0)) ** 2).sum()) / 3.0
        return math.sqrt((prior ** 2 + scatter) / ends.shape[0])

    def _path_scatter(self, state: _TargetState) -> float:
        """Angular scatter of reaches around a target's mean path at their start, rad.

        The prior (``open_set.path_scatter_rad``) is worth one reach.
        """
        prior = self.config.open_set.path_scatter_rad
        angles = np.asarray(state.path_angles_rad, dtype=np.float64)
        return math.sqrt((prior ** 2 + float(angles @ angles)) / (1.0 + angles.size))

    def _learn(self, movement: Movement, t: float) -> None:
        self._sync_targets()
        length = float(np.linalg.norm(movement.end.wrist_m - movement.start.wrist_m))
        self._reach_lengths.append(length)
        self._n_reaches += 1
        offsets = direction_offsets(movement.wrist_m)
        if offsets is not None:
            self._direction_offsets.append(offsets)
        self._duration_ratios.append(
            movement.duration_s / self.config.seeding.duration.duration_s(length))
        index = self.targets.observe(movement.end.wrist_m)
        self._snapshot_targets()
        if index is None:
            self._stats['movements_unassigned'] += 1
            return
        state = self._states.get(index)
        if state is None:
            state = self._new_target(index, movement.start)
        state.ends_m.append(movement.end.wrist_m.copy())
        if state.promp.n_demos_:
            # (against the mean path learned before this reach; a prior line has no lift)
            state.path_angles_rad.append(path_angle_rad(
                movement.wrist_m, self._direction_table(state.promp),
                self.config.open_set.lift_decay))
        times = movement.t_s - movement.t_onset_s
        positions = _stack(movement.shoulder_m, movement.elbow_m, movement.wrist_m)
        try:
            promp = state.promp.update(times, positions)
        except ProMPError as err:
            self._stats[f'update_failed:{type(err).__name__}'] += 1
            return
        state.times_s.append(times)
        state.positions_m.append(positions)
        state.promp = promp
        self._prepare_estimation(promp)
        self._stats['updates'] += 1
        self._release_movements(state)
        try:
            converged = state.monitor.push(promp)
        except ProMPError as err:
            self._stats[f'kl_failed:{type(err).__name__}'] += 1
            return
        if not converged:
            state.converged_sent = False
        elif state.final_prior and not state.converged_sent:
            event = self._converged_event(state, t)
            if event is not None:
                state.converged_sent = True
                self._events.append(event)
                self._stats['converged_events'] += 1

    def _converged_event(self, state: _TargetState, t: float) -> ConvergedMovement | None:
        promp = state.promp
        times, mean = promp.mean_duration_trajectory(self.config.promp.converged_n_samples)
        ends = mean[[0, -1]]
        try:
            q = observe_joint_angles(ends[:, 0:3], ends[:, 3:6], ends[:, 6:9],
                                     side=self.side).q_rad
            return converged_movement_from_mean(
                self.person_id, state.target_id, q[0], q[1], times, mean, promp.n_demos_,
                float(state.monitor.kl_history_[-1]), float(t),
                duration_s=float(promp.duration_mean_s_))
        except (ArmModelError, ConvergedError):
            self._stats['converged_invalid'] += 1
            return None

    # ------------------------------------------------------------------ prediction

    def _predict(self, running: _Running, t: float) -> StepOutput:
        cfg = self.config.prediction
        k = len(running.models)
        probs = np.empty(0)
        if k:
            try:
                self._sync_estimators(running)
                if running.posterior is not None:
                    probs = running.posterior.probabilities()
                else:
                    probs = self._phase_probabilities(running)
            except (PhaseEstimationError, ProMPError, TargetError,
                    np.linalg.LinAlgError) as err:
                probs = running.prior
                self._stats[f'fallback:target_{type(err).__name__}'] += 1
        p_new, new_fit = 0.0, None
        if running.new_target is not None:
            try:
                probs, p_new, new_fit = self._open_set(running, probs)
            except (FloatingPointError, ValueError, np.linalg.LinAlgError) as err:
                self._stats[f'fallback:open_set_{type(err).__name__}'] += 1
        best = int(probs.argmax()) if k else None
        try:
            if k and not math.isfinite(float(probs.sum())):
                raise _InlineFailure('probabilities')
            if not k and new_fit is None:
                raise _InlineFailure('open_set')
            used = self._used_targets(probs, best) if k else []
            running.last_used = used
            use_new = new_fit is not None and (not used
                                               or p_new >= cfg.min_target_probability)
            weights = probs[used] / probs[used].sum() if used else np.empty(0)
            if use_new:
                weights = np.append((1.0 - p_new) * weights, p_new if used else 1.0)
            conditioned, durations = [], []
            for index in used:
                promp, duration_map = self._estimator(running, index).map_conditioned()
                conditioned.append(promp)
                durations.append(duration_map)
            if use_new:
                durations.append(new_fit.duration_s)
            elapsed = t - running.onset_s
            duration = float(weights @ np.asarray(durations))
            end = max(duration, elapsed + cfg.min_horizon_s)
            horizon = end - elapsed
            if not (math.isfinite(horizon) and horizon > 0.0):
                raise _InlineFailure('times')
            # Strictly increasing, positive and finite, as horizon > 0.
            offsets = horizon * self._steps
            times = elapsed + offsets
            parts_mean, parts_cov = [], []
            if used:
                # Roll-outs and minimum-jerk completions, batched over the targets.
                means, covs = roll_out_targets([self._estimator(running, i) for i in used],
                                               conditioned, durations[:len(used)], times)
                parts_mean.append(means.reshape(len(used), cfg.n_steps, 3, 3))
                parts_cov.append(covs)
            if use_new:
                mean_new, cov_new = new_fit.roll_out(times)
                parts_mean.append(mean_new[None])
                parts_cov.append(cov_new[None])
            means = np.concatenate(parts_mean)
            covs = np.concatenate(parts_cov)
            if means.shape[0] == 1:
                # One component: skip combine_predictions (its m m^T round trip loses digits).
                mean, cov = means[0], covs[0]
            else:
                mean, cov = combine_predictions(weights, means, covs, 'mixture')
            cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
            reason = self._invalid(mean, cov)
            if reason is not None:
                raise _InlineFailure(reason)
        except (_InlineFailure, PhaseEstimationError, ProMPError, TargetError,
                np.linalg.LinAlgError, FloatingPointError) as err:
            reason = str(err) if isinstance(err, _InlineFailure) else type(err).__name__
            return self._fallback(running, t, probs, best, reason, p_new)
        seeded = bool(used) and all(running.seeded[i] for i in used)
        self._stats['predictions'] += 1
        return StepOutput(
            person_id=self.person_id, stamp_s=t, t_s=offsets, means_m=mean,
            covariances_m2=cov, target_probabilities=probs, most_likely_target=best,
            phase=float(min(max(elapsed / end, 0.0), 1.0)), duration_s=float(end),
            movement_id=running.movement_id,
            model_version=None if best is None else running.versions[best],
            status=STATUS_PREDICTING if seeded else STATUS_UNSEEDED,
            new_target_probability=float(p_new))

    def _open_set(self, running: _Running, probs: NDArray[np.float64]
                  ) -> tuple[NDArray[np.float64], float, Any]:
        """Return the known targets' probabilities, P(new) and the new-target fit.

        Direction evidence and the Dirichlet-process prior of :mod:`hybrid_predictor.open_set`.
        """
        cfg = self.config.open_set
        # The fit treats the prefix as one observation, so evenly spread samples serve.
        rows = _spread_rows(len(running.times_s))
        positions = np.array([running.positions_m[i] for i in rows])
        start, now = positions[0].reshape(3, 3), positions[-1].reshape(3, 3)
        times = running.times_s
        elapsed = np.array([times[i] for i in rows]) - running.onset_s
        fit = running.new_target.fit(elapsed, positions[:, 6:9], start, now)
        k = len(running.models)
        end_mean, end_cov = fit.end_distribution()
        end_log = end_point_log_densities(end_mean, end_cov, running.target_positions_m,
                                          running.target_std_m, start[2],
                                          running.new_target.length_m)
        # The path evidence: the displacement's direction against each known target's own
        # mean path at the same distance; a new target's is uniform.
        delta = now[2] - start[2]
        distance = float(np.linalg.norm(delta))
        decay = math.exp(-cfg.lift_decay * min(distance / running.new_target.length_m, 1.0))
        path_log = np.array([
            direction_log_density(delta, self._direction_table(model).direction(distance),
                                  cfg.position_noise_m, float(scatter) * decay)
            for model, scatter in zip(running.models, running.path_scatter_rad)]
            + [-math.log(4.0 * math.pi)])
        # A target given by the user counts as one reach to it.
        n_reaches = max(self._n_reaches, k)
        prior = running.prior if k else np.empty(0)
        within, p_new = open_set_posterior(prior, probs, end_log, path_log, n_reaches,
                                           cfg.concentration)
        return within, p_new, fit

    def _direction_table(self, model: ProMP) -> DirectionTable:
        """Directions of ``model``'s mean wrist path by distance from its start (cached)."""
        cached = self._direction_tables.get(id(model))
        if cached is not None and cached[0] is model:
            return cached[1]
        table = DirectionTable(model.mean_trajectory(np.linspace(0.0, 1.0, 101))[:, 6:9])
        if len(self._direction_tables) >= _MAX_ESTIMATOR_TEMPLATES:
            self._direction_tables.clear()
        self._direction_tables[id(model)] = (model, table)
        return table

    def _phase_probabilities(self, running: _Running) -> NDArray[np.float64]:
        if len(running.models) == 1:
            # One candidate: posterior 1 whatever the evidence.
            return np.ones(1)
        if self._in_onset_window(running):
            # Only onset samples: no evidence, the posterior is the prior.
            return running.prior.copy()
        weight = self.config.prediction.target_evidence_weight
        scores = [-math.inf] * len(running.models)
        estimated = self._estimated_targets(running)
        if len(estimated) == 1 and running.pruned:
            # The others are pruned and unchecked now: the survivor takes it all.
            post = np.zeros(len(scores))
            post[estimated[0]] = 1.0
            return post
        if running.evidence_grid is None:
            for index in estimated:
                estimator = self._estimator(running, index)
                log_lik = estimator.estimate().log_likelihood - self._onset_log_density(
                    running, index, estimator, None)
                scores[index] = logsumexp(weight * log_lik + estimator.normalised_log_prior)
        else:
            # Pooled: one factorisation per candidate serves every target.
            shared = self._estimator(running, -1)
            if running.evidence_means is None:
                _, running.evidence_means, running.evidence_log_priors = (
                    self._evidence_setup_for(running.evidence_models, running.evidence_grid,
                                             shared.durations_s))
            log_liks = shared.log_likelihoods(running.evidence_means[estimated])
            onsets = np.array([
                self._onset_log_density(running, index, shared,
                                        float(running.evidence_models[index].duration_mean_s_))
                for index in estimated])
            # Per target the log-sum-exp over the grid, all rows at once.
            values = (weight * (log_liks - onsets[:, None])
                      + running.evidence_log_priors[estimated])
            tops = values.max(axis=1)
            sums = np.exp(values - tops[:, None]).sum(axis=1)
            for index, top, total in zip(estimated, tops.tolist(), sums.tolist()):
                scores[index] = top + math.log(total)
        # Prior times evidence, normalised; a non-finite score gets 0.
        log_post = []
        for prior, score in zip(running.prior.tolist(), scores):
            value = (math.log(prior) if prior > 0.0 else -math.inf) + score
            log_post.append(value if math.isfinite(value) else -math.inf)
        top = max(log_post)
        if top == -math.inf:
            return running.prior.copy()
        post = np.array([math.exp(value - top) for value in log_post])
        post /= post.sum()
        self._prune(running, post)
        return post

    def _evidence_setup_for(self, models: list[ProMP], grid: ProMP,
                            durations_s: NDArray[np.float64]
                            ) -> tuple[ProMP, NDArray[np.float64], NDArray[np.float64]]:
        """Return (grid, observed weight means (J, S), normalised duration log priors (J, C)).

        Cached until the models change.
        """
        setup = self._evidence_setup
        if setup is None or setup[0] is not grid:
            obs = observed_marginal(grid, self._phase_dims).obs_index
            means = np.stack([m.weight_mean_[obs] for m in models])
            durations = np.array([m.duration_mean_s_ for m in models])
            stds = np.array([m.duration_std_s_ for m in models])
            log_priors = -0.5 * ((durations_s[None, :] - durations[:, None])
                                 / stds[:, None]) ** 2
            norms = np.array([logsumexp(row) for row in log_priors])
            setup = (grid, means, log_priors - norms[:, None])
            self._evidence_setup = setup
        return setup

    def _estimated_targets(self, running: _Running) -> list[int]:
        """Return the targets this sample estimates: the unpruned, and pruned on check."""
        every = self.config.prediction.target_prune_check_every
        n_samples = len(running.times_s)
        return [i for i in range(len(running.models))
                if i not in running.pruned or (n_samples + i) % every == 0]

    def _in_onset_window(self, running: _Running) -> bool:
        """Return whether every sample so far is in the onset window (the evidence is 0)."""
        window = self.config.prediction.target_onset_window_s
        return window > 0.0 and running.times_s[-1] - running.onset_s < window

    def _evidence_indices(self, running: _Running) -> list[int]:
        """Return the estimators (-1: the pooled one) this sample's target evidence uses."""
        if (running.posterior is not None or len(running.models) == 1
                or self._in_onset_window(running)):
            return []
        estimated = self._estimated_targets(running)
        if len(estimated) == 1 and running.pruned:
            return []
        return [-1] if running.evidence_grid is not None else estimated

    def _prune(self, running: _Running, post: NDArray[np.float64]) -> None:
        """Prune the targets below ``target_prune_probability``; restore risen ones."""
        threshold = self.config.prediction.target_prune_probability
        if threshold <= 0.0:
            return
        best = int(post.argmax())
        for index in range(post.size):
            if post[index] < threshold and index != best:
                if index not in running.pruned:
                    running.pruned.add(index)
                    self._stats['targets_pruned'] += 1
            elif index in running.pruned:
                running.pruned.discard(index)
                self._stats['targets_restored'] += 1

    def _onset_log_density(self, running: _Running, index: int,
                           estimator: PhaseEstimator, duration_s: float | None) -> float:
        """Return the onset samples' log density under target ``index`` (0 when off).

        ``estimator``: observed coordinates and noise; ``duration_s``: phases of the onset
        samples (None: the candidates' median). Cached once the onset window is complete.
        """
        window = self.config.prediction.target_onset_window_s
        if window <= 0.0:
            return 0.0
        cached = running.onset_log_density.get(index)
        if cached is not None:
            return cached
        if duration_s is None:
            duration_s = float(np.median(estimator.durations_s))
        elapsed = np.asarray(running.times_s) - running.onset_s
        n_onset = max(int(np.searchsorted(elapsed, window, side='left')), 1)
        positions = np.asarray(running.positions_m[:n_onset])[:, estimator.dims]
        value = onset_log_density(running.evidence_models[index], elapsed[:n_onset], positions,
                                  estimator.dims, estimator.noise_std_m, duration_s)
        if n_onset < elapsed.size:
            running.onset_log_density[index] = value
        return value

    def _used_targets(self, probs: NDArray[np.float64], best: int) -> list[int]:
        if self.targets.config.policy == 'most_likely' or probs.size == 1:
            return [best]
        cfg = self.config.prediction
        order = [int(i) for i in np.argsort(-probs, kind='stable')]
        # (> 0: pruned targets stay out even with min_target_probability = 0)
        used = [i for i in order if probs[i] >= cfg.min_target_probability and probs[i] > 0]
        used = used[:cfg.max_mixture_targets]
        return used if best in used else [best] + used[:cfg.max_mixture_targets - 1]

    def _invalid(self, mean: NDArray[np.float64], cov: NDArray[np.float64]) -> str | None:
        if not (math.isfinite(float(mean.sum())) and math.isfinite(float(cov.sum()))):
            return 'nonfinite'
        limit = self.config.prediction.max_abs_position_m
        if float(mean.max()) > limit or float(mean.min()) < -limit:
            return 'out_of_range'
        if min_eigenvalue_below(cov, 1e-12):
            return 'covariance'
        return None

    def _hold(self, t: float, horizon_s: float, std_m: float
              ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        n = self.config.prediction.n_steps
        offsets = horizon_s * np.arange(1, n + 1) / n
        means = np.broadcast_to(self._last_posture, (n, 3, 3)).copy()
        covs = np.broadcast_to(std_m ** 2 * np.eye(3), (n, 3, 3, 3)).copy()
        return offsets, means, covs

    def _fallback(self, running: _Running, t: float, probs: NDArray[np.float64],
                  best: int | None, reason: str, p_new: float = 0.0) -> StepOutput:
        cfg = self.config.prediction
        self._stats[f'fallback:{reason}'] += 1
        elapsed = t - running.onset_s
        duration = (float(running.models[best].duration_mean_s_) if best is not None
                    else math.nan)
        if not math.isfinite(duration):
            duration = elapsed
        horizon = max(duration - elapsed, cfg.min_horizon_s)
        offsets, means, covs = self._hold(t, horizon, cfg.fallback_std_m)
        if probs.size and not np.all(np.isfinite(probs)):
            probs = np.full(probs.shape, 1.0 / probs.size)
        return StepOutput(
            person_id=self.person_id, stamp_s=t, t_s=offsets, means_m=means,
            covariances_m2=covs, target_probabilities=probs, most_likely_target=best,
            phase=float(min(max(elapsed / (elapsed + horizon), 0.0), 1.0)),
            duration_s=float(elapsed + horizon), movement_id=running.movement_id,
            model_version=None if best is None else running.versions[best],
            status=STATUS_FALLBACK,
            new_target_probability=float(p_new) if math.isfinite(p_new) else 0.0)

    def _resting(self, t: float) -> StepOutput:
        cfg = self.config.prediction
        offsets, means, covs = self._hold(t, cfg.resting_horizon_s, self._noise_m)
        k = self.targets.n_targets
        probs = self.targets.prior() if k else np.empty(0)
        return StepOutput(
            person_id=self.person_id, stamp_s=t, t_s=offsets, means_m=means,
            covariances_m2=covs, target_probabilities=probs,
            most_likely_target=int(np.argmax(probs)) if k else None, phase=None,
            duration_s=None, movement_id=None, model_version=self.model_version,
            status=STATUS_RESTING)
