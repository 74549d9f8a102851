"""Settings of the predictor core: the parameter groups ``promp``, ``seeding``, ``prediction``.

:class:`PredictorConfig` bundles them with the segmentation and target settings; the
predictor node builds it from its parameters, a Python user from keyword arguments.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Any

import numpy as np

from hybrid_predictor.errors import PipelineError
from hybrid_predictor.seeding import DurationModel, SeedConfig
from hybrid_predictor.segmentation import SegmentationConfig
from hybrid_predictor.targets import TargetConfig

POINTS = ('shoulder', 'elbow', 'wrist')


def _positive(value: Any, name: str, integer: bool = False) -> None:
    ok = (isinstance(value, (int, np.integer)) if integer
          else isinstance(value, (int, float, np.floating)) and math.isfinite(value))
    if isinstance(value, bool) or not ok or value <= 0:
        kind = 'a positive integer' if integer else 'a finite positive number'
        msg = f'{name}: expected {kind}, got {value!r}'
        raise PipelineError(msg)


def _at_least_two(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 2:
        msg = f'{name}: expected an integer >= 2, got {value!r}'
        raise PipelineError(msg)


@dataclass(frozen=True)
class ModelConfig:
    """ProMP learning and convergence (ROS parameters ``promp.<name>``).

    Attributes
    ----------
    n_basis : int
        Basis functions per coordinate of the fallback prior (the seed's come from
        ``seeding.seed``).
    noise_std_m : float
        Observation noise of the fallback prior's ProMP, m.
    kappa_0 : float
        Worth of the prior mean (fallback line or composite seed) in demonstrations
        (:class:`~hybrid_predictor.promp.ProMP`; handed to the default seeder through
        ``seeding.seed.promp_options`` unless that sets its own). 0.1 as in the offline
        evaluation (``OursConfig``): with 1 the ProMP of a target learned from one reach
        is halfway between that reach and the seed.
    kl_threshold : float
        KL per weight between successive posteriors below which an update counts as
        converged, nats (:class:`~hybrid_predictor.promp.ConvergenceMonitor`).
    kl_n_consecutive : int
        Consecutive updates below the threshold for convergence.
    converged_n_samples : int
        Samples of the converged mean in a ``ConvergedMovement`` (>= 2).

    """

    n_basis: int = 10
    noise_std_m: float = 0.005
    kappa_0: float = 0.1
    kl_threshold: float = 0.01
    kl_n_consecutive: int = 3
    converged_n_samples: int = 100

    def __post_init__(self) -> None:
        """Check every parameter; raise :class:`PipelineError` naming the first bad one."""
        _positive(self.n_basis, 'promp.n_basis', integer=True)
        _positive(self.noise_std_m, 'promp.noise_std_m')
        _positive(self.kappa_0, 'promp.kappa_0')
        _positive(self.kl_threshold, 'promp.kl_threshold')
        _positive(self.kl_n_consecutive, 'promp.kl_n_consecutive', integer=True)
        _at_least_two(self.converged_n_samples, 'promp.converged_n_samples')
        if self.n_basis < 2:
            msg = f'promp.n_basis: expected >= 2, got {self.n_basis}'
            raise PipelineError(msg)


@dataclass(frozen=True)
class SeedingConfig:
    """Seeding of a new target's ProMP and its fallback prior (``seeding.<name>``).

    Attributes
    ----------
    enabled : bool
        Request composite-model seeds; False keeps the fallback prior for good.
    fallback_prior_std_m : float
        Prior std of the fallback ProMP around the minimum-jerk line, m (as the seed's,
        see ``seed``).
    fallback_shoulder_ratio, fallback_elbow_ratio : float
        Shoulder and elbow displacement of the fallback over the wrist displacement (0.23
        is the seeder's fitted shoulder lean; the elbow about halfway).
    fallback_n_samples : int
        Samples of the fallback line handed to ``ProMP.from_seed`` (>= 2).
    duration : DurationModel
        Fallback duration from the reach distance when the target has no movement yet.
    use_previous_durations : bool
        Seed and fallback durations = mean of the target's previous movements, if any.
    seed : SeedConfig
        Configuration of the default :class:`CompositeModelSeeder` (unused when a seeder
        is injected). Its ``prior_std_m`` is 0.03 here (the seeder's own default 0.1),
        the setting of the offline evaluation (``OursConfig``). Why it matters online:
        targets are compared by their ProMPs' prefix evidence, and the NIW posterior
        covariance after n reaches is ``(Sigma_0 + S) / (1 + n)``, so with a 10 cm prior a
        target learned from one reach stays about 7 cm wide while one learned from five
        is about 4 cm wide; the wide model pays an Occam factor (its log-determinant in
        the directions the prefix fixes) of tens of nats, more than a 30 % prefix
        separates forward from across reaches. A newly discovered target then lost the
        posterior to the old one (ADL003 R: P(across) 0.05 at 30 % of its second reach;
        bundled bag, across reaches k >= 2: mean P(true) 0.51, wrist DTW 6.1 cm). With
        3 cm (about the spread of repetitions plus the seed's error) P(true) is 0.96 and
        the DTW 1.2 cm (``bench/bench_online_accuracy.py``).

    """

    enabled: bool = True
    fallback_prior_std_m: float = 0.03
    fallback_shoulder_ratio: float = 0.23
    fallback_elbow_ratio: float = 0.5
    fallback_n_samples: int = 51
    duration: DurationModel = field(default_factory=DurationModel)
    use_previous_durations: bool = True
    seed: SeedConfig = field(default_factory=SeedConfig)

    def __post_init__(self) -> None:
        """Check every parameter; raise :class:`PipelineError` naming the first bad one."""
        for name in ('enabled', 'use_previous_durations'):
            if not isinstance(getattr(self, name), bool):
                msg = f'seeding.{name}: expected a bool, got {getattr(self, name)!r}'
                raise PipelineError(msg)
        _positive(self.fallback_prior_std_m, 'seeding.fallback_prior_std_m')
        for name in ('fallback_shoulder_ratio', 'fallback_elbow_ratio'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                msg = f'seeding.{name}: expected a number in [0, 1], got {value!r}'
                raise PipelineError(msg)
        _at_least_two(self.fallback_n_samples, 'seeding.fallback_n_samples')
        if not isinstance(self.duration, DurationModel):
            msg = f'seeding.duration: expected a DurationModel, got {self.duration!r}'
            raise PipelineError(msg)
        if not isinstance(self.seed, SeedConfig):
            msg = f'seeding.seed: expected a SeedConfig, got {type(self.seed).__name__}'
            raise PipelineError(msg)


@dataclass(frozen=True)
class PredictionConfig:
    """Online prediction (ROS parameters ``prediction.<name>``).

    Attributes
    ----------
    n_steps : int
        Future steps of every output, evenly spaced from just after the newest sample to
        the predicted end.
    target_evidence : {'phase', 'posterior'}
        Evidence of the targets. ``'phase'`` (default): each target's prefix likelihood
        under its ProMP (absolute positions of ``phase_observed_points``), marginalised over
        the phase estimator's duration grid with the grid's normalised duration prior,
        tempered by ``target_evidence_weight``; the estimators are the ones the roll-out
        uses, so every target is estimated on every sample. ``'posterior'``:
        :class:`TargetPosterior` (start-aligned prefix of ``targets.observed_points`` at
        the model's mean duration, tempered by ``targets.evidence_weight``).
    target_evidence_weight : float
        Tempering of the ``'phase'`` evidence, in (0, 1]; 1 (default) = the untempered
        posterior. Measured on all 8 UE-ADL subjects (the bundled bag and a bag of ADL001,
        002, 004, 005, 006, 007; ``bench/bench_online_accuracy.py --passes 2``, 128 + 160
        reaches with k >= 2 in pass 1 + 2), 0.5 -> 0.75 -> 1: wrist DTW at 30 % 0.814 ->
        0.769 -> 0.744 cm in pass 1, 0.538 -> 0.495 -> 0.481 in pass 2; at 30 % the most
        likely target was wrong in 1 of the 288 reaches with 0.5 (pass 2) and in none with
        0.75 or 1, P(true target) 0.986 -> 0.992 -> 0.995 in pass 1, log loss 0.016 ->
        0.009 -> 0.006. At 10 and 20 % the log loss fell with the weight too (10 %, pass 2:
        0.246 -> 0.194 -> 0.165), the Brier score as well except at 20 % in pass 1 (0.028,
        0.027, 0.028), with the same wrong counts (10 of 128 at 10 %, pass 1). The
        tempering was 0.5 before the pooled covariance and the onset window: then 1 was
        overconfident (P = 0.99 on the wrong target for the second across reach of ADL003 R
        in pass 2). On the bundled bag alone wrist DTW at 30 % stays 0.61 cm (pass 1).
    target_prior : {'uniform', 'counts'}
        Prior over the targets of the ``'phase'`` evidence at each movement onset.
        ``'uniform'`` (default); ``'counts'``: past movements per target
        (:meth:`TargetSet.prior`), which favours the target reached most so far: when a
        person turns to a newly discovered target it starts at 1 : 5 after five reaches
        to the old one. Measured (``bench/bench_online_accuracy.py``, wrist DTW at 30 %,
        k >= 2, pooled; 'counts' / 'uniform'): bundled bag 0.77 / 0.67 cm, ADL001, 002,
        004, 005 1.65 / 1.56 cm (P(true) < 0.5 in 5 / 4 of 64 reaches).
    target_onset_window_s : float
        The ``'phase'`` evidence is conditional on the onset posture: each target's prefix
        log-likelihood minus that of the samples in the first ``target_onset_window_s``
        after onset (:func:`onset_log_density`), i.e. log p(rest of the prefix | onset
        samples, target). Where the arm starts is not evidence of where it goes (tasks
        recorded in blocks share a start posture with the previous block's target); 0 =
        absolute evidence. Measured (``bench/bench_online_accuracy.py``, wrist DTW at 30 %,
        k >= 2, pooled, ours / baseline; 0 -> 0.01 -> 0.05 s): bundled bag 0.63 -> 0.62 ->
        0.62 cm (0.76); ADL001, 002, 004, 005 1.40 -> 1.20 -> 1.16 cm (0.96; P(true) < 0.5
        in 4 -> 2 -> 1 of 64 reaches).
    target_evidence_covariance : {'pooled', 'own'}
        Covariance of the models whose likelihood is the ``'phase'`` target evidence.
        ``'own'``: each target's ProMP as learned. ``'pooled'`` (default): each target's
        mean weights under one covariance, the targets' posterior covariances averaged
        with their inverse-Wishart degrees of freedom (prior strength + demonstrations)
        as weights, as linear discriminant analysis pools class covariances. A target
        learned from one reach has a wide covariance dominated by the prior; with its own
        covariance it pays that width in the evidence against a target learned from
        five (a larger Occam factor), and the prefix of its next reach was ascribed to
        the old target. The roll-out always uses each target's own model. Measured
        (``bench/bench_online_accuracy.py``, 30 %, k >= 2, pooled over trials, ours /
        baseline, cm; own -> pooled): ADL001, 002, 004, 005 wrist DTW 1.08 -> 0.95 (0.96),
        RMSE 1.45 -> 1.32 (1.46), elbow DTW 0.79 -> 0.76 (0.76), P(true target) < 0.5 in
        1 -> 0 of 64 reaches (ADL001 FL2 0.29 -> 0.60, FR2 0.63 -> 0.80, FR3 0.61 ->
        0.83, ADL004 FR2 0.59 -> 0.69); the bundled bag unchanged (wrist DTW 0.61, elbow
        0.59). Chosen looking at the ADL001 trials of that bag, so it is no clean
        hold-out for this choice. Cost: with one covariance for all targets, one
        factorisation per candidate duration gives every target's evidence
        (:meth:`~hybrid_predictor.fast_path.PhaseEstimator.log_likelihoods`, the
        targets' information vectors as extra rows of one bordered Cholesky), on one grid
        spanning the targets' candidate ranges, each with its own duration prior on it.
        ``bench/bench_node_latency.py --role core``, 'own' -> one evidence estimator per
        target -> the shared one: samples with two targets mixed 2.35 -> 3.27 -> 2.8 ms
        median, p99 of all 2.49 -> 3.34 -> 2.95-3.22 ms (median 1.3 ms throughout); the
        errors above are the same with both pooled variants. Taking the evidence model's
        MAP duration for the roll-out instead (one factorisation instead of nine) was
        cheaper but worse on the bundled bag (elbow DTW 0.59 -> 0.63 cm).
    target_evidence_candidates : int
        Candidate durations of the pooled evidence's shared grid (>= 2; the roll-out's
        estimators keep ``n_phase_candidates``): the evidence sums over them, so a coarse
        grid serves. Measured with one evidence estimator per target, 5 against 9: the
        same errors on both bags to the reported digit, p99 of the core 3.34 -> 3.19-3.40
        ms (within the run-to-run spread); 3: wrist DTW 0.95 -> 0.94 cm on ADL001, 002,
        004, 005, 0.61 -> 0.62 on the bundled bag.
    min_target_probability : float
        Targets below this posterior are left out of the mixture, in [0, 1).
    target_prune_probability : float
        With the ``'phase'`` evidence, a target whose posterior falls below this (and is
        not the most likely) is pruned: its probability counts as 0 and its phase
        estimate (a Cholesky factor per candidate duration, most of a target's per-sample
        cost) is skipped, except on every ``target_prune_check_every``-th sample, when it
        is estimated again and comes back if it has risen above the threshold (the
        evidence is not monotone: a movement that is none of the targets, e.g. settling
        after a reach, can turn it round). In [0, min_target_probability], 0 = never.
    target_prune_check_every : int
        Samples between two estimates of a pruned target (staggered over the targets).
    max_mixture_targets : int
        Most targets rolled out per sample (cost bound; the most likely first).
    n_phase_candidates : int
        Candidate durations of the phase estimator. Its batched Cholesky (one 90x90 per
        candidate and target) is most of the per-sample cost; 9 instead of the estimator's
        15 cut it by 40 % with the same errors on ADL003 R (mean wrist RMSE at 30 % 2.9 /
        1.0 cm against 3.0 / 1.0 cm, first / second pass).
    phase_map_full_every : int
        A target's roll-out needs only the MAP candidate duration. Its estimator evaluates
        every candidate on every N-th sample; in between it climbs to a more probable
        neighbour, from the prior's mode on the first sample of a movement and from the
        previous MAP after, 3-5 factorisations instead of ``n_phase_candidates``
        (:meth:`~hybrid_predictor.fast_path.PhaseEstimator.map_conditioned`). 1 =
        every candidate on every sample. On the bundled bag's ADL003 R stream (at 250 and
        at 100 Hz) the predictions are those of 1 to the last bit, and the online errors
        on both bags to the reported digit; the core's median 1.26 -> 1.14 ms.
    phase_evidence_weight : float
        Tempering of the phase estimator's likelihood (over its candidate durations), in
        (0, 1]. 1 (untempered) as chosen offline on ADL001-ADL004 (``OursConfig.
        evidence_weight``); measured online (``bench/bench_online_accuracy.py``, 30 %,
        k >= 2, pooled wrist / elbow DTW, cm; 0.1 -> 0.3 -> 1): bundled bag 0.62 / 0.70 ->
        0.62 / 0.65 -> 0.61 / 0.59 (baseline 0.76 / 0.56); ADL001, 002, 004, 005 1.15 /
        0.92 -> 1.11 / 0.85 -> 1.08 / 0.79 (baseline 0.96 / 0.76).
    phase_observed_points : tuple of str
        Points whose coordinates the phase estimator observes (its likelihood, the
        ``'phase'`` target evidence and the conditioning, eq. 11); the others are
        predicted from the conditioned weights of these (exact Gaussian regression of
        their weights on the observed ones, :mod:`hybrid_predictor.fast_path`).
        ``('elbow', 'wrist')`` (default), as the offline evaluation's
        ``OursConfig.observed_points``: the estimator factorises 60 x 60 instead of
        90 x 90 posterior precisions, and the shoulder, which moves little, adds mostly
        marker noise to the evidence. Measured (``bench/bench_online_accuracy.py``, 30 %
        observed, k >= 2, pooled, cm; elbow and wrist / all three observed): bundled bag
        wrist DTW 0.63 / 0.67, elbow DTW 0.70 / 0.70, shoulder RMSE 0.67 / 0.51 (holding
        the shoulder where it is: 3.76); ADL001, 002, 004, 005 wrist DTW 1.40 / 1.56,
        elbow DTW 0.99 / 1.04, shoulder RMSE 0.98 / 0.73 (held: 3.47). The unobserved
        shoulder is a little worse, the scored points better. Per-sample cost during
        movements 1.85 / 2.41 ms median (``bench/bench_pipeline.py --only-base``, fed
        interleaved in one process).
    minimum_jerk_kappa : float
        Worth of the minimum-jerk completion in demonstrations (>= 0, 0 = off): each
        target's roll-out is mixed with a minimum-jerk completion from the observed state
        to its conditioned end, weight ``kappa / (kappa + n_demos)``
        (:meth:`~hybrid_predictor.phase.PhaseEstimator.complete_minimum_jerk`; 1 as chosen
        offline).
    minimum_jerk_rise : float
        Growth of that weight with the estimated phase ``phi`` of the newest sample (>= 0,
        0 = constant): ``beta_0 + (1 - beta_0) phi^r`` (2 as chosen offline,
        ``reach_eval.evaluation.OursConfig``).
    min_horizon_s : float
        Horizon once the predicted end has passed (keeps times strictly increasing), s.
    fallback_std_m : float
        Std of each coordinate of a ``'fallback'`` output, m.
    publish_resting : bool
        Return a ``'resting'`` output between movements instead of None.
    resting_horizon_s : float
        Horizon of a resting output, s.
    max_abs_position_m : float
        Predicted coordinates beyond this are invalid (fallback), m.

    """

    n_steps: int = 50
    target_evidence: str = 'phase'
    target_evidence_weight: float = 1.0
    target_prior: str = 'uniform'
    target_onset_window_s: float = 0.05
    min_target_probability: float = 0.01
    target_evidence_covariance: str = 'pooled'
    target_evidence_candidates: int = 5
    target_prune_probability: float = 1e-4
    target_prune_check_every: int = 10
    max_mixture_targets: int = 3
    n_phase_candidates: int = 9
    phase_map_full_every: int = 10
    phase_evidence_weight: float = 1.0
    phase_observed_points: tuple[str, ...] = ('elbow', 'wrist')
    minimum_jerk_kappa: float = 1.0
    minimum_jerk_rise: float = 2.0
    min_horizon_s: float = 0.05
    fallback_std_m: float = 0.1
    publish_resting: bool = False
    resting_horizon_s: float = 0.5
    max_abs_position_m: float = 100.0

    def __post_init__(self) -> None:
        """Check every parameter; raise :class:`PipelineError` naming the first bad one."""
        for name in ('n_steps', 'max_mixture_targets', 'target_prune_check_every',
                     'phase_map_full_every'):
            _positive(getattr(self, name), f'prediction.{name}', integer=True)
        for name in ('n_phase_candidates', 'target_evidence_candidates'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 2:
                msg = f'prediction.{name}: expected an integer >= 2, got {value!r}'
                raise PipelineError(msg)
        if self.target_evidence not in ('phase', 'posterior'):
            msg = (f"prediction.target_evidence: expected 'phase' or 'posterior', got "
                   f'{self.target_evidence!r}')
            raise PipelineError(msg)
        if self.target_evidence_covariance not in ('own', 'pooled'):
            msg = (f"prediction.target_evidence_covariance: expected 'own' or 'pooled', got "
                   f'{self.target_evidence_covariance!r}')
            raise PipelineError(msg)
        if self.target_prior not in ('uniform', 'counts'):
            msg = (f"prediction.target_prior: expected 'uniform' or 'counts', got "
                   f'{self.target_prior!r}')
            raise PipelineError(msg)
        for name in ('phase_evidence_weight', 'target_evidence_weight', 'min_horizon_s',
                     'fallback_std_m', 'resting_horizon_s', 'max_abs_position_m'):
            _positive(getattr(self, name), f'prediction.{name}')
        window = self.target_onset_window_s
        if (isinstance(window, bool) or not isinstance(window, (int, float))
                or not math.isfinite(window) or window < 0.0):
            msg = (f'prediction.target_onset_window_s: expected a finite value >= 0, got '
                   f'{window!r}')
            raise PipelineError(msg)
        for name in ('phase_evidence_weight', 'target_evidence_weight'):
            if getattr(self, name) > 1.0:
                msg = (f'prediction.{name}: expected a value in (0, 1], got '
                       f'{getattr(self, name)}')
                raise PipelineError(msg)
        points = self.phase_observed_points
        if (not isinstance(points, tuple) or not points or len(set(points)) != len(points)
                or any(p not in POINTS for p in points)):
            msg = (f'prediction.phase_observed_points: expected a non-empty tuple of distinct '
                   f'names among {POINTS}, got {points!r}')
            raise PipelineError(msg)
        for name in ('minimum_jerk_kappa', 'minimum_jerk_rise'):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value < 0.0):
                msg = f'prediction.{name}: expected a finite value >= 0, got {value!r}'
                raise PipelineError(msg)
        p = self.min_target_probability
        if not (isinstance(p, (int, float)) and 0.0 <= p < 1.0):
            msg = f'prediction.min_target_probability: expected a value in [0, 1), got {p!r}'
            raise PipelineError(msg)
        q = self.target_prune_probability
        if not (isinstance(q, (int, float)) and not isinstance(q, bool)
                and 0.0 <= q <= max(p, 0.0)):
            msg = (f'prediction.target_prune_probability: expected a value in [0, '
                   f'min_target_probability = {p}], got {q!r}')
            raise PipelineError(msg)
        if not isinstance(self.publish_resting, bool):
            msg = f'prediction.publish_resting: expected a bool, got {self.publish_resting!r}'
            raise PipelineError(msg)


@dataclass(frozen=True)
class PredictorConfig:
    """All parameters of :class:`PredictorCore`, one nested config per parameter group.

    Attributes
    ----------
    segmentation : SegmentationConfig
        Movement onset and end detection (``segmentation.*``).
    targets : TargetConfig
        Target discovery, the TargetPosterior's evidence and the policy (``targets.*``).
    promp : ModelConfig
        Fallback ProMP and convergence (``promp.*``).
    seeding : SeedingConfig
        Composite-model seeds and their fallback (``seeding.*``).
    prediction : PredictionConfig
        Roll-out, mixture, validation and resting output (``prediction.*``).

    """

    segmentation: SegmentationConfig = field(default_factory=SegmentationConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    promp: ModelConfig = field(default_factory=ModelConfig)
    seeding: SeedingConfig = field(default_factory=SeedingConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)

    def __post_init__(self) -> None:
        """Check the type of every group."""
        for name, kind in (('segmentation', SegmentationConfig), ('targets', TargetConfig),
                           ('promp', ModelConfig), ('seeding', SeedingConfig),
                           ('prediction', PredictionConfig)):
            if not isinstance(getattr(self, name), kind):
                msg = (f'{name}: expected a {kind.__name__}, got '
                       f'{type(getattr(self, name)).__name__}')
                raise PipelineError(msg)
