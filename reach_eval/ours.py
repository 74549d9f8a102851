"""Ours, the hybrid predictor as the offline experiment runs it (paper Sec. 4, 5.2.2.1).

A 9-coordinate ProMP (shoulder, elbow, wrist, world frame) per subject, arm and task, seeded
at k = 1 (composite model to the trial's final wrist position as known target, Sec. 4.3.1,
or a stand-in), conditioned on the elbow and wrist prefix with the duration estimated online
by :class:`hybrid_predictor.phase.PhaseEstimator` (onset known, fraction observed not). Its
mean is mixed with a minimum-jerk completion to the ProMP's end, its covariance scaled by a
calibration learned online; after each trial the ProMP is updated with it (Sec. 4.3.2).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hybrid_predictor.minimum_jerk import quintic
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP
from reach_common.settings import check_settings, setting
from reach_eval.baselines import PointPrediction
from reach_eval.endpoint import condition_end, END_ESTIMATORS, estimate_end
from reach_eval.errors import EvaluationError
from reach_eval.trials import POINTS, ReachTrial, SCORED_INDICES, SCORED_POINTS
from reach_eval.ue_adl import default_dataset_root, load_subjects

# The wrist's ProMP coordinates (the known target of the seed is a wrist position).
WRIST_DIMS = (6, 7, 8)


@dataclass(frozen=True)
class OursConfig:
    """Hyperparameters of the hybrid predictor (ProMP and phase estimator).

    Defaults were tuned on ADL001-ADL004 only, keeping ADL005-ADL008 held out
    (``docs/tuning/evaluation.md``).
    """

    n_basis: int = setting(10, 'Basis functions per coordinate', low=1)
    prior_std_m: float = setting(0.03, 'Prior std around the seed, wide against its error '
                                 '(Sec. 4.3.1)', unit='m', low=0.0, low_open=True)
    prior_length_scale: float = setting(0.25, 'Correlation length of the prior over the basis '
                                        'centres', unit='phase', low=0.0, low_open=True)
    noise_std_m: float = setting(0.005, 'Observation noise std Sigma_y', unit='m', low=0.0,
                                 low_open=True)
    # Low: the seed mean must not linger once the person's reaches are learned.
    kappa_0: float = setting(0.1, 'Prior worth of the seed mean, in demonstrations',
                             low=0.0, low_open=True)
    prior_strength: float = setting(1.0, 'Prior worth of the seed covariance, in '
                                    'demonstrations', low=0.0, low_open=True)
    duration_prior_std_s: float = setting(0.15, 'Prior std of the duration', unit='s',
                                          low=0.0, low_open=True)
    evidence_weight: float = setting(1.0, "Tempering of the phase estimator's likelihood",
                                     low=0.0, low_open=True)
    n_candidates: int = setting(15, 'Candidate durations of the phase estimator', low=1)
    span_sd: float = setting(3.0, 'Candidate grid half-width', unit='duration sd', low=0.0,
                             low_open=True)
    mixture: bool = setting(False, 'Moment-matched mixture over durations instead of the MAP '
                            'duration')
    observed_points: tuple[str, ...] = setting(SCORED_POINTS, 'Distinct points of the prefix '
                                               'the ProMP is conditioned on', choices=POINTS)
    # The scatter of the final wrist position between repetitions.
    target_std_m: float = setting(0.01, "Std of the seed's wrist end around the known target "
                                  '(SeedConfig.target_std_m)', unit='m', low=0.0,
                                  low_open=True)
    minimum_jerk_kappa: float = setting(1.0, 'Worth of the minimum-jerk completion, in '
                                        'demonstrations (0: the ProMP alone)', low=0.0)
    # 2: the smallest rise that helps late in the reach without costing early.
    minimum_jerk_rise: float = setting(2.0, "Exponent r of the completion weight's rise "
                                       'beta_0 + (1 - beta_0) phi^r with the phase phi '
                                       '(0: constant)', low=0.0)
    calibrate: bool = setting(True, 'Scale the predicted covariances by a calibration '
                              "learned online from the sequence's earlier predictions")
    calibration_level: float = setting(0.5, 'Quantile of the covariance calibrator',
                                       low=0.0, high=1.0, low_open=True, high_open=True)
    calibration_prior_scale: float = setting(1.0, 'Calibration scale before any learned '
                                             'innovation', low=0.0, low_open=True)
    calibration_prior_count: float = setting(0.5, 'Worth of the prior scale, in trials',
                                             low=0.0)
    # Off: the bare seed's errors say little about those of a learned ProMP.
    calibrate_from_seed: bool = setting(False, 'Also learn the calibration from the '
                                        'predictions of the bare seed (k = 1)')
    end_estimator: str = setting('promp', "End of the wrist: the conditioned ProMP's, or "
                                 'pinned on an estimate from the earlier final wrist positions '
                                 '(reach_eval.endpoint, k >= 2)',
                                 choices=('promp',) + END_ESTIMATORS)
    end_decay: float = setting(0.3, "Decay of the 'ewma' end estimator", low=0.0, high=1.0,
                               low_open=True)
    end_std_m: float = setting(0.003, 'Std of the pinned end', unit='m', low=0.0,
                               low_open=True)

    def __post_init__(self) -> None:
        """Check every setting; the observed points must be distinct."""
        object.__setattr__(self, 'observed_points', tuple(self.observed_points))
        check_settings(self, EvaluationError, 'ours.')
        if not self.observed_points or len(set(self.observed_points)) != len(
                self.observed_points):
            msg = (f'ours.observed_points: expected distinct names among {POINTS}, got '
                   f'{self.observed_points!r}')
            raise EvaluationError(msg)

    def promp_kwargs(self) -> dict[str, Any]:
        """Return the ProMP constructor arguments."""
        return {'n_basis': self.n_basis, 'noise_std_m': self.noise_std_m,
                'prior_length_scale': self.prior_length_scale,
                'kappa_0': self.kappa_0, 'prior_strength': self.prior_strength,
                'duration_prior_std_s': self.duration_prior_std_s}


# (k = 1 trial: its start and final wrist position are the known task, config) -> ProMP prior.
SeedFunction = Callable[[ReachTrial, OursConfig], ProMP]


def straight_line_seed(trial: ReachTrial, config: OursConfig, duration_s: float = 1.3,
                       n_samples: int = 100) -> ProMP:
    """Stand-in seed: minimum-jerk straight lines to the known target, wide variance.

    Wrist straight to the trial's final wrist position, elbow half its displacement, shoulder
    still, over a fixed guess ``duration_s``; ``ProMP.from_seed`` with ``config.prior_std_m``.
    """
    start = trial.joints_m[0]
    shift = trial.joints_m[-1, 2] - start[2]
    end = start + np.stack([0.0 * shift, 0.5 * shift, shift])
    tau = np.linspace(0.0, duration_s, n_samples)
    zeros = np.zeros_like(start)
    path = quintic(start, zeros, zeros, end, duration_s, tau)
    options = dict(config.promp_kwargs(), end_std_m=config.target_std_m, end_dims=WRIST_DIMS)
    return ProMP.from_seed(path.reshape(n_samples, 9), duration_s,
                           prior_std_m=config.prior_std_m, **options)


class CompositeSeed:
    """Seed function of the composite model (Sec. 4.3.1, :mod:`hybrid_predictor.seeding`).

    One :class:`~hybrid_predictor.seeding.CompositeModelSeeder` per subject and arm, the arm
    from ``subjects.csv`` under ``root``; from the observed start posture to the known
    target, duration from the seeder's model (not the true one), default weights.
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
    cut : int
        Last prefix sample.
    dt_s : float
        Approximate step of the roll-out, s.
    cov_scale : float or sequence of float
        Covariance calibration scale, one for all or per scored point (elbow, wrist).
    end_m : numpy.ndarray, shape (3,), optional
        Final wrist position to pin the ProMP's end on first (``config.end_std_m``).

    Returns
    -------
    prediction : PointPrediction
        Elbow and wrist; ``cov_m2`` includes the observation noise, times ``cov_scale``.
    duration_s : float
        Estimated movement duration, s.

    """
    dims = [3 * POINTS.index(p) + i for p in config.observed_points for i in range(3)]
    if end_m is not None:
        promp = condition_end(promp, end_m, WRIST_DIMS, config.end_std_m)
    # The online core's estimator: the evaluation scores what ships.
    estimator = PhaseEstimator(promp, 0.0, dims=dims, n_candidates=config.n_candidates,
                               span_sd=config.span_sd, evidence_weight=config.evidence_weight,
                               minimum_jerk_kappa=config.minimum_jerk_kappa,
                               minimum_jerk_rise=config.minimum_jerk_rise)
    estimator.add_samples(trial.t_s[:cut + 1], trial.flat_m[:cut + 1][:, dims])
    estimate = estimator.estimate()
    duration = estimate.duration_mean_s if config.mixture else estimate.duration_map_s
    n_steps = max(1, int(round((duration - trial.t_s[cut]) / dt_s)))
    prediction = estimator.predict(n_steps, mixture=config.mixture)
    mean = prediction.mean_m.reshape(-1, 3, 3)[:, SCORED_INDICES]
    cov = prediction.cov_blocks_m2[:, SCORED_INDICES]
    noise = promp.noise_std_per_dim_m.reshape(3, 3)[SCORED_INDICES, :]
    scale = np.broadcast_to(np.asarray(cov_scale, dtype=np.float64), (len(SCORED_INDICES),))
    cov = scale[None, :, None, None] * (cov + noise[None, :, :, None] ** 2
                                        * np.eye(3)[None, None])
    return PointPrediction(prediction.times_s, mean, cov), float(prediction.duration_s)


# Diagnostics only (oracle bounds in bench/, never in ours): (earlier, current) -> pinned end.
EndFunction = Callable[[Sequence[ReachTrial], ReachTrial], NDArray[np.float64] | None]


def ours_end(earlier: Sequence[ReachTrial], config: OursConfig) -> NDArray[np.float64] | None:
    """Return the end ours pins (``config.end_estimator``) or None (the ProMP's own)."""
    if config.end_estimator == 'promp' or not earlier:
        return None
    ends = np.array([t.joints_m[-1, 2] for t in earlier])
    return estimate_end(ends, config.end_estimator, config.end_decay)
