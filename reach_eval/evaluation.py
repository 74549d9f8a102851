"""Offline reproduction of the paper's prediction experiment (Sec. 5.2.2.1, Fig. 10).

Protocol (per subject, arm and task, trials in recorded order, k = 1..5):

1. The reach window of a trial is onset..offset of :func:`ioc_worker.ioc.reach_window`
   (wrist speed > 0.05 m/s, the dataset README's definition); rows with a missing joint
   are dropped first. Times are re-zeroed at the onset.
2. For a fraction ``f`` (0.3 for the pooled figures, 0.1..0.9 for the curves) the cut is
   sample ``c = round(f * (n - 1))`` of the window; the prefix is samples ``0..c``, the
   observed remainder is ``c + 1 .. n - 1`` (up to the offset).
3. Every method predicts the remainder of the elbow and the wrist on its own time axis
   (steps of 10 ms after the cut to its predicted end). Errors per trial and point:

   - averaged DTW (:func:`ioc_worker.dtw.averaged_dtw`): mean distance of the DTW-matched
     points between the predicted and the observed remainder, cm;
   - time-aligned RMSE: the prediction is linearly interpolated at the observed
     remainder's times; beyond the predicted end the last predicted point is held (and a
     prediction that ends late is cut at the observed offset), cm;
   - ellipsoid coverage (methods with a covariance): the fraction of observed remainder
     points inside the predicted 95 % ellipsoid at the same time (chi-square, 3 dof), the
     predicted covariance being the movement's plus the observation noise ``Sigma_y``.

   Pooled figures are means over trials of the per-trial values.
4. Ours then updates its ProMP with the whole trial (onset..offset, Sec. 4.3.2).

Ours ("hybrid"): a 9-coordinate ProMP (shoulder, elbow, wrist, world frame) per subject,
arm and task, seeded at k = 1 by a pluggable seed function (the composite model with the
trial's final wrist position as the known target, Sec. 4.3.1, or a stand-in; the prior is
tightened to 1 cm at the wrist's end, ``OursConfig.target_std_m``), conditioned on the
prefix of elbow and wrist with the duration estimated online by
:class:`hybrid_predictor.phase.PhaseEstimator` (run as the online core's
:class:`~hybrid_predictor.fast_path.FastPhaseEstimator`; the onset is known, the fraction
observed is not given to it); its mean is mixed with a minimum-jerk completion from the observed
state to the ProMP's end point, weight ``1 / (1 + n)`` after ``n`` learned trials
(``OursConfig.minimum_jerk_kappa``), rising to 1 with the square of the estimated phase
(``OursConfig.minimum_jerk_rise``); its covariance is scaled by a calibration learned
online from the sequence's earlier predictions (:class:`~hybrid_predictor.phase.
CovarianceCalibrator`, one per scored point and fraction).

Baselines (k >= 2, trained on the earlier trials of the same sequence): see
:mod:`reach_eval.baselines`. ``constant_velocity`` runs over the true remaining
duration; ``minjerk_mean_end``: from the state at the cut to the mean end point of the
earlier trials over their mean remaining duration ``(1 - f) * mean duration``;
``template``; ``mp_promp``; ``minjerk_true_end``: to the true end point over the true
remaining duration (an oracle); ``minjerk_known_target``: to the known target (the
final wrist position, what the seed of ours is told; the elbow's true end point as well)
over the remaining duration of the seeder's duration model ``T(d)`` of the wrist travel
(what ours knows at k = 1). The last two also run at k = 1, where they are the reference
of ours.

Alternating targets: per subject and arm the trials alternate F1, A1, F2, A2, ...; the
target is inferred from the prefix by a :class:`hybrid_predictor.targets.TargetPosterior`
over the two tasks' current ProMPs (each updated with its own earlier trials); accuracy is
the fraction of trials whose most likely target is the true task at 10, 20, 30 %.

Calibration of the protocol against the issue author's reference figures (8 subjects, 32
sequences, k = 2..5 pooled, wrist, 30 %): minimum jerk to the mean earlier end point
0.86 cm averaged DTW / 1.33 cm RMSE (reference 0.82 / 1.41), template 1.05 cm (1.05),
movement_primitives ProMP 1.23 cm (1.22), minimum jerk told the true end point 0.59 cm
(0.58). Choices that mattered: zero acceleration at the cut for minimum jerk (with the
fitted acceleration 0.95 / 0.56 cm), the template translated onto the observed point at
the cut, the library ProMP conditioned with a 1 mm observation std.

Measured with the composite-model seed (``reach_evaluate``, all 8 subjects, 30 %, k =
2..5): ours wrist 0.73 cm DTW / 1.13 cm RMSE, elbow 0.59 / 1.09 cm, 95 % coverage 0.89 /
0.91, inside the 50 % ellipsoids 0.62 / 0.69; on the held-out ADL005-ADL008 wrist 0.71 /
1.13 cm, elbow 0.56 / 1.05 cm, coverage 0.92 / 0.92. Per k the wrist error is 0.83 cm at
k = 2 (one trial learned) and 0.68-0.72 cm for k = 3..5. Before the completion's weight
rose with the phase (``OursConfig.minimum_jerk_rise`` 0): wrist 0.737 / 1.125 cm, elbow
0.584 / 1.077 cm at 30 %; the rise matters later in the reach, wrist DTW at 40, 50, 60,
70, 80, 90 % 0.690, 0.621, 0.591, 0.559, 0.497, 0.412 -> 0.680, 0.604, 0.573, 0.530,
0.466, 0.376 cm (minimum jerk to the mean earlier end: 0.750, 0.645, 0.575, 0.520, 0.495,
0.500), unchanged at 10 and 20 % (0.90, 0.81). At k = 1 (seed only) wrist 0.57
cm against 0.68 cm for minimum jerk to the same target over the duration model's
remaining time; elbow 1.49 cm. Before the seed's elbow took the least-motion swivel
(``SeedConfig.elbow_swivel``; the model's own elbow): wrist 0.733 / 1.125 cm (with it 0.737 /
1.125), elbow 0.63 / 1.13 cm, k = 1 wrist 0.55 cm and elbow 2.34 cm. Alternating targets
(k >= 2) right at 10/20/30 %: 56/92/99 %. Before the known end, the minimum-jerk mixture
and the calibration (issue 5): wrist 0.79 / 1.20 cm, elbow 0.64 / 1.16 cm, coverage 0.98
/ 0.99, inside 50 % 0.89 / 0.90, k = 1 wrist 0.86 cm.

Where the remaining error comes from (issue 5's end-point study,
``bench/bench_evaluation_endpoint.py``, k = 2..5, 30 %, wrist; ADL001-ADL004 /
ADL005-ADL008, default 0.755 / 0.711 cm): the end point. Pinned on the true final wrist
position (an oracle, std 1 mm, ``evaluate(end_fn=...)``) ours falls to 0.455 / 0.516 cm
(per k on ADL001-ADL004 0.48, 0.44, 0.56, 0.33), while the true duration changes nothing.
The repetitions' final wrist positions scatter like independent draws around a
per-sequence mean (sd 0.4-0.9 cm per axis; no drift, no bias of the k-th end along,
across or above the reach direction), so no estimator of :mod:`reach_eval.endpoint`
beats the plain mean of the earlier ends on both halves (distance from the true end 1.12
/ 0.93 cm; the best on ADL001-ADL004, ewma with decay 0.3, 1.08 / 0.96), and no quantity
of the prefix tried predicts the draw (start posture, shoulder, position, velocity and
heading at the cut, the timing-free offset from the earlier paths; linear fits on
ADL001-ADL004, also a ridge regression on the whole prefix, gain nothing on
ADL005-ADL008). Pinning ours' end on these estimates (``OursConfig.end_estimator``, std 3
/ 10 mm): mean 0.758 / 0.753 and 0.702 / 0.704 cm, ewma (decay 0.3) 0.740 / 0.746 and
0.709 / 0.705, ewma 0.5 (3 mm) 0.743 and 0.705, last 0.744 / 0.741 and 0.733 / 0.711. A
bound, not a predictor: pinned on the mean of the sequence's four OTHER trials' ends
(later ones included, std 1 mm) ours gives 0.698 / 0.688 cm (k = 2: 0.71 / 0.80), so the
issue's 0.70 cm is what a predictor that knew each sequence's mean end exactly would
reach. At k = 2 the only end seen is the seed's target (the first trial's end, 1.38 cm
from the second's on ADL001-ADL004), hence 0.84 cm there. A protocol observation, not a
change: two of the 160 reach windows (ADL001 FR1, ADL002 FL1, both first trials, so both
seeds' targets) span a second movement after a pause (onset of the first speed run to the
offset of the last, the dataset README's definition; ADL002 FL1 2.69 s where its reach
lasts 0.70 s); cut to the movement around the speed peak (runs less than 0.2 s apart
merged; measured with a throw-away script) ours gives 0.732 instead of 0.755 cm on
ADL001-ADL004 (k = 2 0.74 instead of 0.83), none of ADL005-ADL008 is affected.
The calibration cannot put both levels on target: the errors of a trial are correlated
over its remainder (a missed end shifts all of it), so a scale that puts 50 % of the
points inside the 50 % ellipsoids leaves 0.82-0.86 inside the 95 % ones.

Pure code: numpy, scipy (no ROS). Plots and files: :mod:`reach_tools.evaluate`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from hybrid_predictor.fast_path import FastPhaseEstimator
from hybrid_predictor.minimum_jerk import quintic
from hybrid_predictor.phase import CovarianceCalibrator
from hybrid_predictor.promp import kl_divergence, ProMP
from hybrid_predictor.targets import TargetConfig, TargetPosterior
from ioc_worker.dtw import averaged_dtw
from ioc_worker.ioc import reach_window
from reach_eval.baselines import (
    constant_velocity, minimum_jerk_from_state, mp_promp_prediction, PointPrediction,
    template_prediction,
)
from reach_eval.endpoint import condition_end, END_ESTIMATORS, estimate_end
from reach_eval.errors import EvaluationError
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects, Trial

POINTS = ('shoulder', 'elbow', 'wrist')
# Points whose prediction is scored (indices into POINTS).
SCORED_POINTS = ('elbow', 'wrist')
_SCORED = (1, 2)
# The wrist's ProMP coordinates (the known target of the seed is a wrist position).
WRIST_DIMS = (6, 7, 8)
OURS = 'ours'
BASELINES = ('constant_velocity', 'minjerk_mean_end', 'template', 'mp_promp',
             'minjerk_true_end', 'minjerk_known_target')
# Baselines that need no earlier trial (they also run at k = 1).
_NO_HISTORY = ('constant_velocity', 'minjerk_true_end', 'minjerk_known_target')
METHODS = (OURS,) + BASELINES
DEFAULT_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
TARGET_FRACTIONS = (0.1, 0.2, 0.3)
SCHEMA = 'reach_evaluation/1'
# Nominal levels of the calibration curve of the predicted ellipsoids.
CALIBRATION_LEVELS = (0.5, 0.68, 0.8, 0.9, 0.95, 0.99)


@dataclass(frozen=True, eq=False)
class ReachTrial:
    """The reach window of one trial (onset..offset), times from the onset.

    Attributes
    ----------
    subject, side, task : str
    index : int
        Repetition k in recorded order (1-based).
    t_s : numpy.ndarray, shape (n,)
        Times since the onset, s (0 first, strictly increasing).
    joints_m : numpy.ndarray, shape (n, 3, 3)
        Shoulder, elbow, wrist positions per sample, world frame, m.

    """

    subject: str
    side: str
    task: str
    index: int
    t_s: NDArray[np.float64]
    joints_m: NDArray[np.float64]

    @property
    def duration_s(self) -> float:
        """Onset-to-offset duration, s."""
        return float(self.t_s[-1])

    @property
    def flat_m(self) -> NDArray[np.float64]:
        """Positions as ProMP coordinates (shoulder xyz, elbow xyz, wrist xyz), (n, 9) m."""
        return self.joints_m.reshape(self.t_s.size, 9)

    def cut_index(self, fraction: float) -> int:
        """Return the last prefix sample for ``fraction`` of the window observed."""
        if not 0.0 < fraction < 1.0:
            msg = f'fraction: expected a value in (0, 1), got {fraction!r}'
            raise EvaluationError(msg)
        n = self.t_s.size
        return int(min(max(round(fraction * (n - 1)), 2), n - 2))


def reach_trial(trial: Trial, index: int | None = None) -> ReachTrial:
    """Cut a dataset trial to its reach window (rows with a missing joint dropped first)."""
    valid = trial.valid_mask
    t = trial.t_s[valid]
    joints = np.stack([trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]],
                      axis=1)
    first, last = reach_window(t, joints[:, 2])
    if last - first < 10:
        msg = f'{trial.subject} {trial.name}: expected a reach window of >= 10 samples'
        raise EvaluationError(msg)
    return ReachTrial(trial.subject, trial.side, trial.task,
                      trial.index if index is None else index,
                      t[first:last + 1] - t[first], joints[first:last + 1].copy())


def load_sequences(root: Path | str | None = None, subjects: Iterable[str] | None = None
                   ) -> dict[tuple[str, str, str], list[ReachTrial]]:
    """Load the UE-ADL trials as sequences per (subject, side, task) in recorded order.

    Returns
    -------
    dict
        ``(subject, side, task) -> [ReachTrial k = 1, 2, ...]``.

    """
    root = default_dataset_root() if root is None else Path(root)
    names = list(load_subjects(root)) if subjects is None else list(subjects)
    sequences: dict[tuple[str, str, str], list[ReachTrial]] = {}
    for subject in names:
        for trial in load_person(subject, root):
            key = (subject, trial.side, trial.task)
            seq = sequences.setdefault(key, [])
            seq.append(reach_trial(trial, len(seq) + 1))
    return sequences


# ----------------------------------------------------------------------------- ours


@dataclass(frozen=True)
class OursConfig:
    """Hyperparameters of the hybrid predictor (ProMP and phase estimator).

    Defaults tuned on subjects ADL001-ADL004 only (30 % observed, k = 2..5, wrist and
    elbow averaged DTW and RMSE, stand-in seed), one setting at a time from the ProMP
    module's defaults: ``kappa_0`` 1 -> 0.1 (the seed mean must not linger: wrist DTW
    1.37 -> 1.15 cm), ``prior_std_m`` 0.1 -> 0.03 (0.99 cm at 0.05), ``evidence_weight``
    0.1 -> 1.0 (0.85 cm), observing elbow and wrist only (0.81 cm; with the shoulder
    0.85 cm, wrist only 0.82 cm but the elbow 0.93 cm). Left at their defaults after a
    trial: ``n_basis`` (8 and 14 no better), ``noise_std_m`` (3, 8, 10, 20 mm no better),
    ``prior_strength`` (0.2, 0.3 no better), ``prior_length_scale`` (0.5 worse),
    ``duration_prior_std_s`` (0.3 no better), ``mixture`` (no better).

    Issue 5 (composite seed, chosen on ADL001-ADL004, reported on all and on
    ADL005-ADL008 in the module docstring): ``target_std_m`` 0.01 (not tuned: the
    scatter of the final wrist position between repetitions, 1.0 cm), k = 1 wrist DTW
    0.73 -> 0.63 cm on ADL001-ADL004; ``minimum_jerk_kappa`` 1 (0.3, 0.6, 1, 2: wrist
    DTW k >= 2 0.78, 0.76, 0.755, 0.76 cm, 0.82 without; k = 1 0.56 cm); calibration
    level 0.5 with ``calibration_prior_count`` 0.5 and no innovations of the bare seed,
    the setting with the smallest ``|in50 - 0.5|`` summed over elbow and wrist whose 95 %
    coverage stayed within 0.85-0.99 (counts 0.5 and 1, with and without the seed, prior
    scales 0.3, 0.4, 1: a population prior scale of 0.3-0.4 puts the 50 % fraction on
    0.47-0.51 but the 95 % coverage to 0.78-0.82).

    Issue 5, end point and the other ideas (wrist DTW on ADL001-ADL004, k >= 2, default
    0.755 cm; ``bench/bench_evaluation_endpoint.py --parts ours,knobs``; the figures on
    ADL005-ADL008 and the bounds in the module docstring): ``end_estimator`` kept at
    ``'promp'``: pinning the end (mean, ewma 0.3 / 0.5, last; 3 and 10 mm) gives
    0.740-0.758 cm, the best (ewma 0.3, 3 mm, 0.740, paired t 1.4 over 64 trials) puts
    the wrist's 95 % coverage to 0.84, below the issue's 0.85; the best within it (last,
    10 mm, 0.741, t 2.2) changes ADL005-ADL008 by 0.000 cm (0.711). One at a time:
    ``kappa_0`` 0.03 / 0.3 0.762 / 0.752 (k = 2 0.86 / 0.82; elbow 0.613 / 0.720),
    ``prior_std_m`` 0.02 / 0.045 0.756 / 0.764, ``prior_strength`` 0.5 / 2 0.761 / 0.749,
    ``prior_length_scale`` 0.15 / 0.4 0.770 / 0.764, ``duration_prior_std_s`` 0.1 / 0.2 /
    0.25 / 0.35 0.767 / 0.745 / 0.739 / 0.750 (a bumpy optimum), ``evidence_weight`` 0.3
    / 0.5 0.786 / 0.765, ``mixture`` 0.760, ``minimum_jerk_kappa`` 0.5 / 2 0.763 /
    0.759. With a throw-away variant of :func:`predict_ours` (not kept): a constant
    minimum-jerk weight 0 / 0.3 / 0.5 / 0.7 / 1 0.816 / 0.753 / 0.746 / 0.769 / 0.843 cm
    (k = 2, one trial learned, weight 0.5 by default: 0.96 / 0.83 / 0.83 / 0.90 / 1.05);
    the weight along the remainder ``w(s)``, s = 0 at the cut, 1 at the end, times
    2 (1 - s), 2 s, 3 (1 - s)^2: 0.758 / 0.774 / 0.762; the completion's acceleration at
    the cut fitted / half fitted / the ProMP's instead of zero 0.808 / 0.777 / 0.754; its
    velocity fit over 5 / 15 / 25 samples instead of 9 0.755 / 0.767 / 0.783; the
    predicted duration times 0.9 / 1.1 0.762 / 0.752; the duration prior from the median
    of the seed's and the demonstrations' durations 0.748. The best two together
    (ewma 0.3 at 3 mm, ``duration_prior_std_s`` 0.25): 0.724 cm on ADL001-ADL004 but
    0.714 on ADL005-ADL008 (default 0.711), RMSE 1.13 -> 1.18: not adopted.

    Attributes
    ----------
    n_basis : int
        Basis functions per coordinate.
    prior_std_m : float
        Prior std around the seed, m (Sec. 4.3.1: wide relative to the seed's error).
    prior_length_scale : float
        Correlation length of the prior over the basis centres, phase units.
    noise_std_m : float
        Observation noise std ``Sigma_y``, m.
    kappa_0, prior_strength : float
        Prior worth of the seed mean and covariance, in demonstrations.
    duration_prior_std_s : float
        Prior std of the duration, s.
    evidence_weight : float
        Tempering of the phase estimator's likelihood.
    n_candidates : int
        Candidate durations of the phase estimator.
    span_sd : float
        Candidate grid half-width in duration sd.
    mixture : bool
        Moment-matched mixture over durations instead of the MAP duration.
    observed_points : tuple of str
        Points of the prefix the ProMP is conditioned on.
    target_std_m : float or None
        The seed's wrist end is known to within this std (the known target,
        ``SeedConfig.target_std_m``), m; None: as wide as the rest of the prior.
    minimum_jerk_kappa : float
        Worth of the minimum-jerk completion in demonstrations
        (:class:`~hybrid_predictor.phase.PhaseEstimator`); 0 = the ProMP alone.
    minimum_jerk_rise : float
        Growth of the completion's weight with the estimated phase ``phi`` at the cut,
        ``beta_0 + (1 - beta_0) phi^r`` (0 = constant). 2, chosen on ADL001-ADL004 at 10,
        30, 50, 70, 90 % observed (wrist DTW, k >= 2): constant 0.944 / 0.763 / 0.657 /
        0.565 / 0.391 cm; r = 0.5, 0.75, 1, 1.5, 2, 3: 1.044 / 0.767 / 0.627 / 0.523 /
        0.353, 0.989 / 0.756 / 0.629 / 0.525 / 0.353, 0.966 / 0.753 / 0.631 / 0.527 /
        0.354, 0.950 / 0.754 / 0.636 / 0.532 / 0.355, 0.945 / 0.757 / 0.641 / 0.537 /
        0.357, 0.944 / 0.761 / 0.648 / 0.545 / 0.359; weight 1 throughout 1.477 / 0.848 /
        0.629 / 0.520 / 0.351. The smaller r, the more they gain late and lose early; 2 is
        the smallest that costs nothing at 10 %. Elbow DTW at 30 % 0.617 -> 0.618.
    calibrate : bool
        Scale the predicted covariances by a :class:`~hybrid_predictor.phase.
        CovarianceCalibrator` learned from the sequence's earlier predictions (one per
        scored point and fraction observed; online: each trial's innovations are added
        after it was predicted and observed).
    calibration_level : float
        Quantile of the calibrator.
    calibration_prior_scale : float
        Scale before any learned innovation.
    calibration_prior_count : float
        Worth of ``calibration_prior_scale`` in trials.
    calibrate_from_seed : bool
        Also learn the scale from the predictions of the bare seed (k = 1). Off: the
        seed's errors (elbow 2.9 cm averaged DTW at k = 1, the model has no shoulder roll)
        say little about those of a ProMP learned from the person's reaches.
    end_estimator : str
        ``'promp'``: the wrist's end is the conditioned ProMP's (the default); one of
        :data:`reach_eval.endpoint.END_ESTIMATORS`: before the prefix, the ProMP is
        conditioned at phase 1 on that estimate from the earlier trials' final wrist
        positions (:func:`~reach_eval.endpoint.condition_end`; k >= 2 only).
    end_decay : float
        Decay of the ``'ewma'`` end estimator.
    end_std_m : float
        Std of the pinned end, m.

    """

    n_basis: int = 10
    prior_std_m: float = 0.03
    prior_length_scale: float = 0.25
    noise_std_m: float = 0.005
    kappa_0: float = 0.1
    prior_strength: float = 1.0
    duration_prior_std_s: float = 0.15
    evidence_weight: float = 1.0
    n_candidates: int = 15
    span_sd: float = 3.0
    mixture: bool = False
    observed_points: tuple[str, ...] = SCORED_POINTS
    target_std_m: float | None = 0.01
    minimum_jerk_kappa: float = 1.0
    minimum_jerk_rise: float = 2.0
    calibrate: bool = True
    calibration_level: float = 0.5
    calibration_prior_scale: float = 1.0
    calibration_prior_count: float = 0.5
    calibrate_from_seed: bool = False
    end_estimator: str = 'promp'
    end_decay: float = 0.3
    end_std_m: float = 0.003

    def __post_init__(self) -> None:
        """Check the observed points and the end estimator (the ProMP checks the numbers)."""
        if self.end_estimator not in ('promp',) + END_ESTIMATORS:
            msg = (f"end_estimator: expected one of {('promp',) + END_ESTIMATORS!r}, got "
                   f'{self.end_estimator!r}')
            raise EvaluationError(msg)
        if not 0.0 < self.end_decay <= 1.0:
            msg = f'end_decay: expected a value in (0, 1], got {self.end_decay!r}'
            raise EvaluationError(msg)
        if not (math.isfinite(self.end_std_m) and self.end_std_m > 0.0):
            msg = f'end_std_m: expected a finite positive std, got {self.end_std_m!r}'
            raise EvaluationError(msg)
        points = tuple(self.observed_points)
        unknown = [p for p in points if p not in POINTS]
        if not points or len(set(points)) != len(points) or unknown:
            msg = (f'observed_points: expected distinct names among {POINTS}, got '
                   f'{self.observed_points!r}')
            raise EvaluationError(msg)
        object.__setattr__(self, 'observed_points', points)

    def promp_kwargs(self) -> dict[str, Any]:
        """Return the ProMP constructor arguments."""
        return {'n_basis': self.n_basis, 'noise_std_m': self.noise_std_m,
                'prior_length_scale': self.prior_length_scale,
                'kappa_0': self.kappa_0, 'prior_strength': self.prior_strength,
                'duration_prior_std_s': self.duration_prior_std_s}


@dataclass(frozen=True)
class EvaluationConfig:
    """Protocol settings (see the module docstring).

    Attributes
    ----------
    fractions : tuple of float
        Fractions of the window observed (the curve).
    main_fraction : float
        Fraction of the pooled figures (0.3, Sec. 5.2.2.1); must be in ``fractions``.
    methods : tuple of str
        Methods to run (subset of :data:`METHODS`).
    dt_s : float
        Step of the predicted time axes, s.
    cv_n_last : int
        Samples of the constant-velocity fit.
    state_n_fit : int
        Samples of the velocity/acceleration fit at the cut (minimum jerk).
    coverage_level : float
        Probability of the coverage ellipsoids.
    target_fractions : tuple of float
        Fractions of the alternating-target accuracy.
    target_points : tuple of str
        Points the target posterior scores (start-aligned). Wrist only by default: on
        ADL001-ADL004 (k >= 2) right at 10/20/30 %: wrist 38/83/98 %, elbow + wrist
        38/78/95 %, all three 31/72/92 %.
    ours : OursConfig

    """

    fractions: tuple[float, ...] = DEFAULT_FRACTIONS
    main_fraction: float = 0.3
    methods: tuple[str, ...] = METHODS
    dt_s: float = 0.01
    cv_n_last: int = 5
    state_n_fit: int = 9
    coverage_level: float = 0.95
    target_fractions: tuple[float, ...] = TARGET_FRACTIONS
    target_points: tuple[str, ...] = ('wrist',)
    ours: OursConfig = field(default_factory=OursConfig)

    def __post_init__(self) -> None:
        """Check the fractions and the method names."""
        if not self.fractions or any(not 0.0 < f < 1.0 for f in self.fractions):
            msg = f'fractions: expected values in (0, 1), got {self.fractions!r}'
            raise EvaluationError(msg)
        if not any(math.isclose(self.main_fraction, f) for f in self.fractions):
            msg = (f'main_fraction: expected one of fractions {self.fractions!r}, got '
                   f'{self.main_fraction!r}')
            raise EvaluationError(msg)
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            msg = f'methods: expected a non-empty subset of {METHODS!r}, got {self.methods!r}'
            raise EvaluationError(msg)
        if not 0.0 < self.coverage_level < 1.0:
            msg = f'coverage_level: expected a value in (0, 1), got {self.coverage_level!r}'
            raise EvaluationError(msg)


# A seed function: the k = 1 trial of a sequence (its start and final wrist position are
# the known task) and the hyperparameters -> a fitted 9-coordinate ProMP prior.
SeedFunction = Callable[[ReachTrial, OursConfig], ProMP]


def straight_line_seed(trial: ReachTrial, config: OursConfig, duration_s: float = 1.3,
                       n_samples: int = 100) -> ProMP:
    """Stand-in seed: minimum-jerk straight lines to the known target, wide variance.

    The wrist moves on a straight minimum-jerk path from its start to the trial's final
    wrist position (the known target); the elbow follows half of the wrist's displacement,
    the shoulder stays; ``duration_s`` is a fixed guess of the reach duration (the
    UE-ADL reaches last 1.0-1.8 s). No person data besides the start and the target.

    Returns
    -------
    ProMP
        ``ProMP.from_seed`` with ``config.prior_std_m``.

    """
    start = trial.joints_m[0]
    shift = trial.joints_m[-1, 2] - start[2]
    end = start + np.stack([0.0 * shift, 0.5 * shift, shift])
    tau = np.linspace(0.0, duration_s, n_samples)
    zeros = np.zeros_like(start)
    path = quintic(start, zeros, zeros, end, duration_s, tau)
    options = config.promp_kwargs()
    if config.target_std_m is not None:
        options.update(end_std_m=config.target_std_m, end_dims=WRIST_DIMS)
    return ProMP.from_seed(path.reshape(n_samples, 9), duration_s,
                           prior_std_m=config.prior_std_m, **options)


class CompositeSeed:
    """Seed function of the composite model (Sec. 4.3.1, :mod:`hybrid_predictor.seeding`).

    Per subject and arm a :class:`~hybrid_predictor.seeding.CompositeModelSeeder` with the
    arm built from the participant sheet (height, mass, gender, measured segment lengths);
    the seed starts at the trial's observed start posture and ends at the known target
    (the trial's final wrist position); the duration comes from the seeder's duration
    model (the true duration is not given); no person model (default weights).

    Parameters
    ----------
    root : pathlib.Path or str, optional
        Dataset folder (for ``subjects.csv``).

    """

    __name__ = 'composite_model_seed'

    def __init__(self, root: Path | str | None = None) -> None:
        """Read the participant sheet; seeders are built on first use."""
        self.infos = load_subjects(default_dataset_root() if root is None else Path(root))
        self._seeders: dict[tuple[str, str, OursConfig], Any] = {}

    def __call__(self, trial: ReachTrial, config: OursConfig) -> ProMP:
        """Return the seeded 9-coordinate ProMP prior for the sequence of ``trial``."""
        from hybrid_predictor.seeding import CompositeModelSeeder, SeedConfig
        from ioc_worker.arm_model import arm_params_from_anthropometry

        key = (trial.subject, trial.side, config)
        if key not in self._seeders:
            if trial.subject not in self.infos:
                msg = f'subject {trial.subject!r}: expected one of {", ".join(self.infos)}'
                raise EvaluationError(msg)
            info = self.infos[trial.subject]
            arm = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                                info.upper_arm_m[trial.side],
                                                info.forearm_m[trial.side])
            options = config.promp_kwargs()
            options.pop('n_basis')
            seed_config = SeedConfig(prior_std_m=config.prior_std_m, n_basis=config.n_basis,
                                     promp_options=tuple(sorted(options.items())),
                                     target_std_m=config.target_std_m)
            self._seeders[key] = CompositeModelSeeder(arm, config=seed_config)
        start = trial.joints_m[0]
        seed = self._seeders[key].seed(start[0], start[1], start[2], trial.joints_m[-1, 2],
                                       trial.side)
        return seed.promp


def predict_ours(promp: ProMP, trial: ReachTrial, cut: int, config: OursConfig,
                 dt_s: float = 0.01, cov_scale: float | Sequence[float] = 1.0,
                 end_m: NDArray[np.float64] | None = None
                 ) -> tuple[PointPrediction, float]:
    """Predict the remaining elbow and wrist motion with the phase-estimated ProMP.

    Parameters
    ----------
    promp : ProMP
        The sequence's current 9-coordinate ProMP.
    trial : ReachTrial
    cut : int
        Last prefix sample.
    config : OursConfig
    dt_s : float
        Approximate step of the roll-out, s.
    cov_scale : float or sequence of float
        Calibration scale of the predicted covariance (movement and noise), one for all
        or one per scored point (elbow, wrist).
    end_m : numpy.ndarray, shape (3,), optional
        Final wrist position to pin the ProMP's end on (std ``config.end_std_m``) before
        the prefix is added; None: the ProMP's own end.

    Returns
    -------
    prediction : PointPrediction
        Elbow and wrist, ``cov_m2`` including the observation noise, times ``cov_scale``.
    duration_s : float
        Estimated duration of the movement, s.

    """
    dims = [3 * POINTS.index(p) + i for p in config.observed_points for i in range(3)]
    if end_m is not None:
        promp = condition_end(promp, end_m, WRIST_DIMS, config.end_std_m)
    # The online core's estimator (same results as PhaseEstimator to ~1e-13 m, half the
    # cost per sample; bench/bench_prediction.py): the evaluation scores what ships.
    estimator = FastPhaseEstimator(promp, 0.0, dims=dims, n_candidates=config.n_candidates,
                                   span_sd=config.span_sd,
                                   evidence_weight=config.evidence_weight,
                                   minimum_jerk_kappa=config.minimum_jerk_kappa,
                                   minimum_jerk_rise=config.minimum_jerk_rise)
    estimator.add_samples(trial.t_s[:cut + 1], trial.flat_m[:cut + 1][:, dims])
    estimate = estimator.estimate()
    duration = estimate.duration_mean_s if config.mixture else estimate.duration_map_s
    n_steps = max(1, int(round((duration - trial.t_s[cut]) / dt_s)))
    prediction = estimator.predict(n_steps, mixture=config.mixture)
    mean = prediction.mean_m.reshape(-1, 3, 3)[:, _SCORED]
    cov = prediction.cov_blocks_m2[:, _SCORED]
    noise = promp.noise_std_per_dim_m.reshape(3, 3)[_SCORED, :]
    scale = np.broadcast_to(np.asarray(cov_scale, dtype=np.float64), (len(_SCORED),))
    cov = scale[None, :, None, None] * (cov + noise[None, :, :, None] ** 2
                                        * np.eye(3)[None, None])
    return PointPrediction(prediction.times_s, mean, cov), float(prediction.duration_s)


# ----------------------------------------------------------------------------- metrics


def aligned_prediction(prediction: PointPrediction, times_s: NDArray[np.float64]
                       ) -> NDArray[np.float64]:
    """Interpolate a prediction's mean at ``times_s``; hold its ends outside its axis.

    Returns
    -------
    numpy.ndarray, shape (len(times_s), P, 3)

    """
    flat = prediction.mean_m.reshape(prediction.times_s.size, -1)
    out = np.stack([np.interp(times_s, prediction.times_s, flat[:, j])
                    for j in range(flat.shape[1])], axis=1)
    return out.reshape((times_s.size,) + prediction.mean_m.shape[1:])


def mahalanobis_sq(prediction: PointPrediction, times_s: NDArray[np.float64],
                   observed_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Squared Mahalanobis distances of observed points from a prediction, (T, P).

    The covariance at an observed time is that of the first predicted step not before it
    (the last step beyond the predicted end); the mean is interpolated as for the RMSE.
    """
    if prediction.cov_m2 is None:
        msg = 'coverage: expected a prediction with a covariance, got None'
        raise EvaluationError(msg)
    index = np.clip(np.searchsorted(prediction.times_s, times_s), 0,
                    prediction.times_s.size - 1)
    diff = observed_m - aligned_prediction(prediction, times_s)
    cov = prediction.cov_m2[index]
    return np.einsum('tpi,tpi->tp', diff, np.linalg.solve(cov, diff[..., None])[..., 0])


def coverage(prediction: PointPrediction, times_s: NDArray[np.float64],
             observed_m: NDArray[np.float64],
             level: float | Sequence[float] = 0.95) -> NDArray[np.float64]:
    """Fraction of observed points inside the predicted ``level`` ellipsoids, per point.

    The covariance at an observed time is that of the first predicted step not before it
    (the last step beyond the predicted end); the mean is interpolated as for the RMSE.

    Returns
    -------
    numpy.ndarray, shape (P,) for one level, (len(level), P) for several

    """
    maha = mahalanobis_sq(prediction, times_s, observed_m)
    levels = np.atleast_1d(np.asarray(level, dtype=np.float64))
    inside = maha[None] <= chi2.ppf(levels, 3)[:, None, None]
    fractions = np.mean(inside, axis=1)
    return fractions[0] if np.ndim(level) == 0 else fractions


def score(prediction: PointPrediction, trial: ReachTrial, cut: int,
          level: float = 0.95) -> dict[str, Any]:
    """Errors of one prediction of the elbow and wrist against the observed remainder.

    Returns
    -------
    dict
        ``dtw_cm``, ``rmse_cm`` (one value per scored point), ``coverage`` at ``level``
        (or None) and, with a covariance, ``calibration``: level -> coverage per point
        at :data:`CALIBRATION_LEVELS`.

    """
    times = trial.t_s[cut + 1:]
    observed = trial.joints_m[cut + 1:][:, _SCORED]
    aligned = aligned_prediction(prediction, times)
    dtw = [100.0 * averaged_dtw(prediction.mean_m[:, p], observed[:, p])
           for p in range(len(_SCORED))]
    rmse = [100.0 * float(np.sqrt(np.mean(np.sum((aligned[:, p] - observed[:, p]) ** 2,
                                                 axis=1)))) for p in range(len(_SCORED))]
    out: dict[str, Any] = {'dtw_cm': dtw, 'rmse_cm': rmse, 'coverage': None}
    if prediction.cov_m2 is not None:
        out['coverage'] = [float(c) for c in coverage(prediction, times, observed, level)]
        table = coverage(prediction, times, observed, CALIBRATION_LEVELS)
        out['calibration'] = {str(q): [float(c) for c in row]
                              for q, row in zip(CALIBRATION_LEVELS, table)}
    return out


def _joint_pairs(trials: Sequence[ReachTrial]) -> list[tuple[NDArray[np.float64], ...]]:
    return [(t.t_s, t.joints_m[:, _SCORED]) for t in trials]


def predict_baseline(method: str, earlier: Sequence[ReachTrial], trial: ReachTrial, cut: int,
                     fraction: float, config: EvaluationConfig) -> PointPrediction:
    """Run one baseline on the prefix of ``trial`` (``earlier`` = trials k' < k)."""
    times = trial.t_s[:cut + 1]
    prefix = trial.joints_m[:cut + 1][:, _SCORED]
    cut_time = float(times[-1])
    true_remaining = trial.duration_s - cut_time
    if method == 'constant_velocity':
        return constant_velocity(times, prefix, trial.duration_s, n_last=config.cv_n_last,
                                 dt_s=config.dt_s)
    if method == 'minjerk_true_end':
        return minimum_jerk_from_state(times, prefix, trial.joints_m[-1][list(_SCORED)],
                                       true_remaining, n_fit=config.state_n_fit,
                                       dt_s=config.dt_s)
    if method == 'minjerk_known_target':
        from hybrid_predictor.seeding import DurationModel

        travel_m = float(np.linalg.norm(trial.joints_m[-1, 2] - trial.joints_m[0, 2]))
        remaining = max(DurationModel().duration_s(travel_m) - cut_time, config.dt_s)
        return minimum_jerk_from_state(times, prefix, trial.joints_m[-1][list(_SCORED)],
                                       remaining, n_fit=config.state_n_fit,
                                       dt_s=config.dt_s)
    if not earlier:
        msg = f'{method}: expected earlier trials (k >= 2), got none'
        raise EvaluationError(msg)
    if method == 'minjerk_mean_end':
        end = np.mean([t.joints_m[-1][list(_SCORED)] for t in earlier], axis=0)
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


# ----------------------------------------------------------------------------- protocol


@dataclass
class EvaluationResult:
    """Everything the experiment measured (JSON-serialisable through :meth:`to_dict`).

    Attributes
    ----------
    records : list of dict
        One per (method, sequence, k, fraction): subject, side, task, k, fraction, method,
        ``dtw_cm`` / ``rmse_cm`` per scored point, ``coverage`` (or None),
        ``predicted_end_s``, ``true_end_s``.
    kl : list of dict
        Per sequence and update i (trial i added): ``KL(new || previous)`` nats.
    targets : list of dict
        Alternating variant: subject, side, task, k, fraction, correct, probability.
    config : dict
    seed : str
        Name of the seed function.

    """

    records: list[dict[str, Any]] = field(default_factory=list)
    kl: list[dict[str, Any]] = field(default_factory=list)
    targets: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    seed: str = ''

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON document (schema ``reach_evaluation/1``)."""
        return {'schema': SCHEMA, 'seed': self.seed, 'config': self.config,
                'scored_points': list(SCORED_POINTS), 'records': self.records,
                'kl': self.kl, 'targets': self.targets, 'summary': summarise(self)}


# Diagnostics only (the bounds of the module docstring; reach_evaluate never sets one):
# (earlier trials, current trial) -> the final wrist position ours pins its end on.
EndFunction = Callable[[Sequence[ReachTrial], ReachTrial], NDArray[np.float64] | None]


def ours_end(earlier: Sequence[ReachTrial], config: OursConfig) -> NDArray[np.float64] | None:
    """Return the end ours pins (``config.end_estimator``) or None (the ProMP's own)."""
    if config.end_estimator == 'promp' or not earlier:
        return None
    ends = np.array([t.joints_m[-1, 2] for t in earlier])
    return estimate_end(ends, config.end_estimator, config.end_decay)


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
                              for _ in _SCORED] for fraction in config.fractions}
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
                                          trial.joints_m[cut + 1:][:, _SCORED])
                    for p, calibrator in enumerate(per_point):
                        if promp.n_demos_ > 0 or ours.calibrate_from_seed:
                            calibrator.add(scale[p] * maha[:, p])
                elif earlier or method in _NO_HISTORY:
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
    tasks in separate blocks, so the absolute start posture would give the task away
    (without alignment 67 % right at 10 % on ADL001-ADL004, where the aligned prefix is
    right in only 31-38 %: the first 10 % of the reach says little about its direction).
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


# ----------------------------------------------------------------------------- summary


def subset(result: EvaluationResult, subjects: Iterable[str]) -> EvaluationResult:
    """Return the part of ``result`` that belongs to ``subjects`` (same config and seed)."""
    keep = set(subjects)
    return EvaluationResult(
        records=[r for r in result.records if r['subject'] in keep],
        kl=[r for r in result.kl if r['subject'] in keep],
        targets=[r for r in result.targets if r['subject'] in keep],
        config=result.config, seed=result.seed)


def calibration_curve(records: Sequence[Mapping[str, Any]], method: str = OURS,
                      ks: Iterable[int] = (2, 3, 4, 5), fraction: float = 0.3
                      ) -> dict[str, list[float | None]]:
    """Mean empirical coverage per nominal level (:data:`CALIBRATION_LEVELS`) per point."""
    ks = set(ks)
    rows = [r for r in records if r['method'] == method and r['k'] in ks
            and math.isclose(r['fraction'], fraction) and r.get('calibration')]
    return {point: [_mean(r['calibration'][str(q)][p] for r in rows)
                    for q in CALIBRATION_LEVELS] for p, point in enumerate(SCORED_POINTS)}


def _mean(values: Iterable[float]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def pooled(records: Sequence[Mapping[str, Any]], method: str, fraction: float,
           ks: Iterable[int]) -> dict[str, Any]:
    """Pooled means over the matching records: per scored point DTW, RMSE, coverage, n.

    ``inside_50`` is the mean fraction of observed points inside the predicted 50 %
    ellipsoids (None without a covariance): 0.5 when calibrated.
    """
    ks = set(ks)
    rows = [r for r in records if r['method'] == method and r['k'] in ks
            and math.isclose(r['fraction'], fraction)]
    out: dict[str, Any] = {'n': len(rows)}
    for p, point in enumerate(SCORED_POINTS):
        out[point] = {
            'dtw_cm': _mean(r['dtw_cm'][p] for r in rows),
            'rmse_cm': _mean(r['rmse_cm'][p] for r in rows),
            'coverage': _mean(r['coverage'][p] if r['coverage'] else None for r in rows),
            'inside_50': _mean(r['calibration']['0.5'][p] if r.get('calibration') else None
                               for r in rows)}
    return out


def summarise(result: EvaluationResult) -> dict[str, Any]:
    """Return the pooled figures: table (k = 2..5), k = 1, per k, curves, targets, KL."""
    cfg = result.config
    main = cfg.get('main_fraction', 0.3)
    methods = [m for m in METHODS if any(r['method'] == m for r in result.records)]
    ks = sorted({r['k'] for r in result.records})
    later = [k for k in ks if k >= 2]
    summary: dict[str, Any] = {
        'main_fraction': main,
        'pooled_k2plus': {m: pooled(result.records, m, main, later) for m in methods},
        'k1': {m: pooled(result.records, m, main, [1]) for m in (OURS,) + _NO_HISTORY[1:]
               if m in methods},
        'per_k': {m: {str(k): pooled(result.records, m, main, [k]) for k in ks}
                  for m in methods},
        'per_fraction': {m: {str(f): pooled(result.records, m, f, later)
                             for f in cfg.get('fractions', [main])} for m in methods},
        'calibration': {'levels': list(CALIBRATION_LEVELS),
                        **calibration_curve(result.records, OURS, later, main)},
        'subjects': sorted({r['subject'] for r in result.records}),
    }
    if result.targets:
        summary['target_accuracy'] = {}
        for fraction in sorted({t['fraction'] for t in result.targets}):
            for label, keep in (('k1', lambda k: k == 1), ('k2plus', lambda k: k >= 2)):
                rows = [t for t in result.targets
                        if math.isclose(t['fraction'], fraction) and keep(t['k'])]
                if rows:
                    summary['target_accuracy'].setdefault(label, {})[str(fraction)] = {
                        'accuracy': float(np.mean([t['correct'] for t in rows])),
                        'n': len(rows)}
    if result.kl:
        updates = sorted({r['update'] for r in result.kl})
        summary['kl_per_update'] = {str(u): _mean(r['kl_nats'] for r in result.kl
                                                  if r['update'] == u) for u in updates}
    return summary


def format_table(summary: Mapping[str, Any]) -> str:
    """Format the pooled table (k >= 2, the main fraction) as markdown."""
    lines = [f'Pooled over trials k >= 2, {int(round(100 * summary["main_fraction"]))} % '
             'observed (cm; cov = fraction inside the 95 % ellipsoids, in50 = inside the '
             '50 % ones)', '',
             '| method | n | wrist DTW | wrist RMSE | elbow DTW | elbow RMSE | wrist cov | '
             'elbow cov | wrist in50 | elbow in50 |', '|---|---|---|---|---|---|---|---|---|---|']

    def cell(value: float | None, digits: int = 2) -> str:
        return '-' if value is None else f'{value:.{digits}f}'

    for method, row in summary['pooled_k2plus'].items():
        w, e = row['wrist'], row['elbow']
        lines.append(f'| {method} | {row["n"]} | {cell(w["dtw_cm"])} | {cell(w["rmse_cm"])} | '
                     f'{cell(e["dtw_cm"])} | {cell(e["rmse_cm"])} | '
                     f'{cell(w["coverage"])} | {cell(e["coverage"])} | '
                     f'{cell(w.get("inside_50"))} | {cell(e.get("inside_50"))} |')
    if summary.get('k1'):
        lines += ['', 'k = 1 (ours from the seed only; minimum jerk to the true end over the '
                  'true remaining duration, and to the known target over the duration '
                  "model's):", '']
        for method, row in summary['k1'].items():
            w, e = row['wrist'], row['elbow']
            lines.append(f'- {method}: wrist DTW {cell(w["dtw_cm"])}, RMSE '
                         f'{cell(w["rmse_cm"])}; elbow DTW {cell(e["dtw_cm"])}, RMSE '
                         f'{cell(e["rmse_cm"])} (n = {row["n"]})')
    if summary.get('target_accuracy'):
        lines += ['', 'Alternating targets, right target (most likely):', '']
        for label, rows in summary['target_accuracy'].items():
            text = ', '.join(f'{int(round(100 * float(f)))} %: {100 * r["accuracy"]:.1f} % '
                             f'(n = {r["n"]})' for f, r in rows.items())
            lines.append(f'- {label}: {text}')
    return '\n'.join(lines)
