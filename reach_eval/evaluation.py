"""The paper's prediction experiment, offline (Sec. 5.2.2.1, Fig. 10).

Per subject, arm and task the trials run in recorded order, k = 1..5
(:mod:`reach_eval.trials`). For each fraction observed every method predicts the
remainder of the elbow and the wrist on its own time axis (steps of 10 ms after the cut to
its predicted end) and is scored (:mod:`reach_eval.scoring`); then ours updates its ProMP
with the whole trial (:mod:`reach_eval.ours`). The baselines (:mod:`reach_eval.baselines`)
run on k >= 2, trained on the earlier trials of the same sequence, except those that need
no history (:data:`reach_eval.results.NO_HISTORY`), which are the reference of ours at
k = 1.

Alternating targets: per subject and arm the trials alternate F1, A1, F2, A2, ...; the
target is inferred from the prefix by a :class:`hybrid_predictor.targets.TargetPosterior`
over the two tasks' current ProMPs; accuracy is the fraction of trials whose most likely
target is the true task at 10, 20, 30 %.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
import math

import numpy as np
from numpy.typing import NDArray

from hybrid_predictor.calibration import CovarianceCalibrator
from hybrid_predictor.promp import kl_divergence, ProMP
from hybrid_predictor.targets import TargetConfig, TargetPosterior
from reach_common.settings import check_settings, setting
from reach_eval.baselines import (
    constant_velocity, minimum_jerk_from_state, mp_promp_prediction, PointPrediction,
    template_prediction,
)
from reach_eval.errors import EvaluationError
from reach_eval.ours import (
    EndFunction, ours_end, OursConfig, predict_ours, SeedFunction, straight_line_seed,
)
from reach_eval.results import BASELINES, EvaluationResult, METHODS, NO_HISTORY, OURS
from reach_eval.scoring import mahalanobis_sq, score
from reach_eval.trials import POINTS, ReachTrial, SCORED_INDICES

DEFAULT_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
TARGET_FRACTIONS = (0.1, 0.2, 0.3)


@dataclass(frozen=True)
class EvaluationConfig:
    """Protocol settings (see the module docstring)."""

    fractions: tuple[float, ...] = setting(DEFAULT_FRACTIONS, 'Fractions of the reach window '
                                           'observed (the curves)', low=0.0, high=1.0,
                                           low_open=True, high_open=True)
    main_fraction: float = setting(0.3, 'Fraction of the pooled figures (Sec. 5.2.2.1), one '
                                   'of fractions', low=0.0, high=1.0, low_open=True,
                                   high_open=True)
    methods: tuple[str, ...] = setting(METHODS, 'Methods to run', choices=METHODS)
    dt_s: float = setting(0.01, 'Step of the predicted time axes', unit='s', low=0.0,
                          low_open=True)
    cv_n_last: int = setting(5, 'Samples of the constant-velocity fit', low=2)
    state_n_fit: int = setting(9, 'Samples of the velocity and acceleration fit at the cut '
                               '(minimum jerk)', low=1)
    coverage_level: float = setting(0.95, 'Probability of the coverage ellipsoids', low=0.0,
                                    high=1.0, low_open=True, high_open=True)
    target_fractions: tuple[float, ...] = setting(TARGET_FRACTIONS, 'Fractions of the '
                                                  'alternating-target accuracy', low=0.0,
                                                  high=1.0, low_open=True, high_open=True)
    # Wrist only: adding the elbow or the shoulder made the target inference worse.
    target_points: tuple[str, ...] = setting(('wrist',), 'Points the target posterior scores '
                                             '(start-aligned)', choices=POINTS)
    ours: OursConfig = field(default_factory=OursConfig)

    def __post_init__(self) -> None:
        """Check every setting; main_fraction must be one of the fractions."""
        check_settings(self, EvaluationError, 'evaluation.')
        if not self.fractions or not self.methods:
            msg = (f'evaluation.fractions, methods: expected non-empty tuples, got '
                   f'{self.fractions!r}, {self.methods!r}')
            raise EvaluationError(msg)
        if not any(math.isclose(self.main_fraction, f) for f in self.fractions):
            msg = (f'evaluation.main_fraction: expected one of fractions {self.fractions!r}, '
                   f'got {self.main_fraction!r}')
            raise EvaluationError(msg)


def _joint_pairs(trials: Sequence[ReachTrial]) -> list[tuple[NDArray[np.float64], ...]]:
    return [(t.t_s, t.joints_m[:, SCORED_INDICES]) for t in trials]


def predict_baseline(method: str, earlier: Sequence[ReachTrial], trial: ReachTrial, cut: int,
                     fraction: float, config: EvaluationConfig) -> PointPrediction:
    """Run one baseline on the prefix of ``trial`` (``earlier`` = trials k' < k)."""
    times = trial.t_s[:cut + 1]
    prefix = trial.joints_m[:cut + 1][:, SCORED_INDICES]
    cut_time = float(times[-1])
    true_remaining = trial.duration_s - cut_time
    if method == 'constant_velocity':
        return constant_velocity(times, prefix, trial.duration_s, n_last=config.cv_n_last,
                                 dt_s=config.dt_s)
    if method == 'minjerk_true_end':
        return minimum_jerk_from_state(times, prefix, trial.joints_m[-1][list(SCORED_INDICES)],
                                       true_remaining, n_fit=config.state_n_fit,
                                       dt_s=config.dt_s)
    if method == 'minjerk_known_target':
        from hybrid_predictor.seeding import DurationModel

        travel_m = float(np.linalg.norm(trial.joints_m[-1, 2] - trial.joints_m[0, 2]))
        remaining = max(DurationModel().duration_s(travel_m) - cut_time, config.dt_s)
        return minimum_jerk_from_state(times, prefix, trial.joints_m[-1][list(SCORED_INDICES)],
                                       remaining, n_fit=config.state_n_fit,
                                       dt_s=config.dt_s)
    if not earlier:
        msg = f'{method}: expected earlier trials (k >= 2), got none'
        raise EvaluationError(msg)
    if method == 'minjerk_mean_end':
        end = np.mean([t.joints_m[-1][list(SCORED_INDICES)] for t in earlier], axis=0)
        remaining = (1.0 - fraction) * float(np.mean([t.duration_s for t in earlier]))
        return minimum_jerk_from_state(times, prefix, end, remaining,
                                       n_fit=config.state_n_fit, dt_s=config.dt_s)
    if method == 'template':
        return template_prediction(_joint_pairs(earlier), cut_time, prefix[-1], fraction,
                                   dt_s=config.dt_s)
    if method == 'mp_promp':
        return mp_promp_prediction(_joint_pairs(earlier), cut_time, prefix[-1], fraction,
                                   dt_s=config.dt_s)
    msg = f'method: expected one of {BASELINES!r}, got {method!r}'
    raise EvaluationError(msg)


def evaluate_sequence(trials: Sequence[ReachTrial], seed_fn: SeedFunction,
                      config: EvaluationConfig, result: EvaluationResult, *,
                      end_fn: EndFunction | None = None) -> ProMP:
    """Run the protocol on one sequence (trials k = 1.. in order); append to ``result``.

    ``end_fn`` (diagnostics only) replaces ``config.ours.end_estimator``: it may read the
    current trial (oracle bounds), which ours never does.

    Returns
    -------
    ProMP
        The ProMP after the last update.

    """
    if not trials:
        msg = 'trials: expected at least one trial, got none'
        raise EvaluationError(msg)
    promp = seed_fn(trials[0], config.ours)
    meta = {'subject': trials[0].subject, 'side': trials[0].side, 'task': trials[0].task}
    ours = config.ours
    calibrators = {fraction: [CovarianceCalibrator(ours.calibration_level,
                                                   prior_scale=ours.calibration_prior_scale,
                                                   prior_count=ours.calibration_prior_count)
                              for _ in SCORED_INDICES] for fraction in config.fractions}
    for position, trial in enumerate(trials):
        earlier = trials[:position]
        end = (ours_end(earlier, config.ours) if end_fn is None
               else end_fn(earlier, trial))
        for fraction in config.fractions:
            cut = trial.cut_index(fraction)
            for method in config.methods:
                if method == OURS:
                    per_point = calibrators[fraction]
                    scale = [c.scale() if ours.calibrate else 1.0 for c in per_point]
                    prediction, _ = predict_ours(promp, trial, cut, ours, config.dt_s, scale,
                                                 end)
                    # Online: this trial's innovations calibrate the later trials only.
                    maha = mahalanobis_sq(prediction, trial.t_s[cut + 1:],
                                          trial.joints_m[cut + 1:][:, SCORED_INDICES])
                    for p, calibrator in enumerate(per_point):
                        if promp.n_demos_ > 0 or ours.calibrate_from_seed:
                            calibrator.add(scale[p] * maha[:, p])
                elif earlier or method in NO_HISTORY:
                    prediction = predict_baseline(method, earlier, trial, cut, fraction,
                                                  config)
                else:
                    continue
                record = dict(meta, k=trial.index, fraction=float(fraction), method=method,
                              predicted_end_s=prediction.end_time_s,
                              true_end_s=trial.duration_s)
                if method == OURS:
                    record['cov_scale'] = scale
                record.update(score(prediction, trial, cut, config.coverage_level))
                result.records.append(record)
        new = promp.update(trial.t_s, trial.flat_m)
        result.kl.append(dict(meta, update=trial.index, kl_nats=kl_divergence(new, promp),
                              n_weights=new.n_weights))
        promp = new
    return promp


class _PointsView:
    """A ProMP seen through some of its coordinates (the target posterior's model API)."""

    def __init__(self, promp: ProMP, dims: Sequence[int]) -> None:
        """Keep the ProMP and the coordinates to expose."""
        self.promp = promp
        self.dims = list(dims)
        self.duration_mean_s_ = promp.duration_mean_s_

    def log_marginal_likelihood(self, phases: NDArray[np.float64],
                                positions_m: NDArray[np.float64]) -> float:
        """Return the log density of the exposed coordinates (eq. 12)."""
        return self.promp.log_marginal_likelihood(phases, positions_m, dims=self.dims)

    def mean_trajectory(self, phases: NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the mean of the exposed coordinates, (n, len(dims)) m."""
        return self.promp.mean_trajectory(phases)[:, self.dims]


def alternating_targets(sequences: Mapping[tuple[str, str, str], Sequence[ReachTrial]],
                        seed_fn: SeedFunction, config: EvaluationConfig,
                        result: EvaluationResult) -> None:
    """Alternating-target variant: infer F vs A from the prefix; append to ``result``.

    Per subject and arm the trials run F1, A1, F2, A2, ...; each task's ProMP is seeded
    from its k = 1 trial (known targets, as in the paper's setup) and updated with its
    own trials as they are observed. Both tasks' current ProMPs score the prefix
    (:class:`TargetPosterior` over ``config.target_points``, uniform prior); candidate
    positions are the models' mean final wrist positions.

    The prefix is start-aligned (``TargetConfig.align_start``): the dataset recorded the
    tasks in separate blocks, so the absolute start posture would give the task away.
    """
    pairs = sorted({(s, side) for s, side, _ in sequences})
    target_config = TargetConfig(observed_points=tuple(config.target_points))
    dims = [3 * POINTS.index(p) + i for p in config.target_points for i in range(3)]
    for subject, side in pairs:
        tasks = [task for task in ('F', 'A') if (subject, side, task) in sequences]
        if len(tasks) != 2:
            continue
        seqs = {task: list(sequences[(subject, side, task)]) for task in tasks}
        models = {task: seed_fn(seqs[task][0], config.ours) for task in tasks}
        n = max(len(s) for s in seqs.values())
        for k in range(n):
            for task in tasks:
                if k >= len(seqs[task]):
                    continue
                trial = seqs[task][k]
                ends = [models[t].mean_trajectory(np.ones(1)).reshape(3, 3)[2] for t in tasks]
                for fraction in config.target_fractions:
                    posterior = TargetPosterior(np.array(ends),
                                                [_PointsView(models[t], dims) for t in tasks],
                                                config=target_config)
                    posterior.start(0.0)
                    for i in range(trial.cut_index(fraction) + 1):
                        joints = trial.joints_m[i]
                        posterior.add_sample(float(trial.t_s[i]), joints[0], joints[1],
                                             joints[2])
                    prob = posterior.probabilities()
                    truth = tasks.index(task)
                    result.targets.append({
                        'subject': subject, 'side': side, 'task': task, 'k': k + 1,
                        'fraction': float(fraction),
                        'correct': bool(int(np.argmax(prob)) == truth),
                        'probability': float(prob[truth])})
                models[task] = models[task].update(trial.t_s, trial.flat_m)


def evaluate(sequences: Mapping[tuple[str, str, str], Sequence[ReachTrial]],
             seed_fn: SeedFunction = straight_line_seed,
             config: EvaluationConfig | None = None, *, targets: bool = True,
             progress: Callable[[str], None] | None = None,
             end_fn: EndFunction | None = None) -> EvaluationResult:
    """Run the whole experiment on sequences of trials (see the module docstring).

    Parameters
    ----------
    sequences : mapping
        ``(subject, side, task) -> trials`` in recorded order (:func:`load_sequences`).
    seed_fn : SeedFunction
        Builds the k = 1 ProMP prior of a sequence.
    config : EvaluationConfig, optional
    targets : bool
        Also run the alternating-target variant.
    progress : callable, optional
        Called with a line of text after each sequence.
    end_fn : callable, optional
        Diagnostics only: the end ours pins (:func:`evaluate_sequence`).

    Returns
    -------
    EvaluationResult

    """
    config = EvaluationConfig() if config is None else config
    result = EvaluationResult(config=asdict(config),
                              seed=getattr(seed_fn, '__name__', type(seed_fn).__name__))
    for i, (key, trials) in enumerate(sorted(sequences.items())):
        evaluate_sequence(trials, seed_fn, config, result, end_fn=end_fn)
        if progress is not None:
            progress(f'[{i + 1}/{len(sequences)}] {" ".join(key)}: {len(trials)} trials')
    if targets:
        alternating_targets(sequences, seed_fn, config, result)
        if progress is not None:
            progress(f'alternating targets: {len(result.targets)} cases')
    return result
