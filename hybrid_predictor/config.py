"""Settings of the predictor core: the parameter groups ``promp``, ``seeding``, ``prediction``.

:class:`PredictorConfig` bundles them with the segmentation and target settings; the
predictor node builds it from its parameters, a Python user from keyword arguments.
"""

from __future__ import annotations

from dataclasses import dataclass

from hybrid_predictor.errors import PipelineError
from hybrid_predictor.open_set import NewTargetConfig
from hybrid_predictor.seeding import DurationModel, SeedConfig
from hybrid_predictor.segmentation import SegmentationConfig
from hybrid_predictor.targets import TargetConfig
from reach_common.settings import check_settings, setting

POINTS = ('shoulder', 'elbow', 'wrist')


@dataclass(frozen=True)
class ModelConfig:
    """ProMP learning and convergence (paper Sec. 4.3.2-4.3.3; parameters ``promp.*``)."""

    n_basis: int = setting(10, 'Basis functions per coordinate of the fallback ProMP', low=2)
    noise_std_m: float = setting(0.005, "Observation noise std of the fallback prior's ProMP",
                                 unit='m', low=0.0, low_open=True)
    # 0.1: with 1 the ProMP of a target learned from one reach is halfway to the seed.
    kappa_0: float = setting(0.1, 'Worth of the prior mean (fallback line or seed) in '
                                  'demonstrations', low=0.0, low_open=True)
    kl_threshold: float = setting(0.01, 'KL per weight between successive posteriors that '
                                        'counts as converged', unit='nat',
                                  low=0.0, low_open=True)
    kl_n_consecutive: int = setting(3, 'Consecutive updates below kl_threshold for '
                                       'convergence', low=1)
    converged_n_samples: int = setting(100, 'Samples of the converged mean sent to the IOC '
                                            'worker', low=2)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`PipelineError` naming the first bad one."""
        check_settings(self, PipelineError, 'promp.')


@dataclass(frozen=True)
class SeedingConfig:
    """Seeding of a new target's ProMP (Sec. 4.3.1) and its fallback prior (``seeding.*``).

    Until a seed arrives (or with seeding off) a target's ProMP is centred on a
    minimum-jerk line from the start posture to the target.
    """

    enabled: bool = setting(True, 'Request composite-model seeds; false keeps the fallback '
                                  'prior for good')
    fallback_prior_std_m: float = setting(0.03, 'Prior std of the fallback ProMP around its '
                                                'line', unit='m', low=0.0, low_open=True)
    # 0.23 is the seeder's fitted shoulder lean (SeedConfig.shoulder_lean_ratio).
    fallback_shoulder_ratio: float = setting(0.23, 'Shoulder over wrist displacement of the '
                                                   'fallback', low=0.0, high=1.0)
    fallback_elbow_ratio: float = setting(0.5, 'Elbow over wrist displacement of the '
                                               'fallback', low=0.0, high=1.0)
    fallback_n_samples: int = setting(51, 'Samples of the fallback line handed to '
                                          'ProMP.from_seed', low=2)
    duration: DurationModel = setting(description='Fallback duration from the reach distance '
                                                  'while the target has no movement',
                                      default_factory=DurationModel)
    use_previous_durations: bool = setting(True, 'Seed and fallback durations = mean of the '
                                                 "target's previous movements, if any")
    seed: SeedConfig = setting(description='Default composite-model seeder (unused with an '
                                           'injected seeder)', default_factory=SeedConfig)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`PipelineError` naming the first bad one."""
        check_settings(self, PipelineError, 'seeding.')


@dataclass(frozen=True)
class PredictionConfig:
    """Online prediction: target evidence, phase estimation and roll-out (``prediction.*``).

    The ``'phase'`` target evidence is each target's prefix likelihood under its ProMP
    (eq. 11, absolute positions of ``phase_observed_points``), marginalised over the phase
    estimator's duration grid with its normalised duration prior and conditioned on the
    samples of the first ``target_onset_window_s`` after onset; ``'posterior'`` is
    :class:`~hybrid_predictor.targets.TargetPosterior` (``targets.*``). With ``'pooled'``
    covariance every target's mean weights share one covariance, the targets' posterior
    covariances averaged with their inverse-Wishart degrees of freedom as weights (as linear
    discriminant analysis pools class covariances); the roll-out always uses each target's
    own model. Each target's roll-out (eq. 12) is mixed with a minimum-jerk completion of
    weight ``beta_0 + (1 - beta_0) phi^r``, ``beta_0 = kappa / (kappa + n_demos)``.
    """

    n_steps: int = setting(50, 'Future steps of every output, up to the predicted end', low=1)
    target_evidence: str = setting('phase', 'Target evidence: prefix likelihood over the '
                                            "phase estimator's durations, or TargetPosterior",
                                   choices=('phase', 'posterior'))
    target_evidence_weight: float = setting(1.0, "Tempering of the 'phase' evidence (1: "
                                                 'untempered)', low=0.0, low_open=True,
                                            high=1.0)
    # Uniform: by counts a newly discovered target starts far behind an old one.
    target_prior: str = setting('uniform', 'Prior over the targets at each onset: uniform '
                                           'or past movements per target',
                                choices=('uniform', 'counts'))
    # Where the arm starts is not evidence of where it goes.
    target_onset_window_s: float = setting(0.05, "Time after onset whose samples the 'phase' "
                                                 'evidence is conditioned on (0: none)',
                                           unit='s', low=0.0)
    min_target_probability: float = setting(0.01, 'Targets below this posterior are left out '
                                                  'of the mixture', low=0.0, high=1.0,
                                            high_open=True)
    # Pooled: a target learned from one reach does not pay its wide prior in the evidence.
    target_evidence_covariance: str = setting('pooled', "Covariance of the 'phase' evidence "
                                                        'models: one for all targets or each '
                                                        "target's own", choices=('pooled', 'own'))
    # The evidence sums over the grid, so a coarse one serves.
    target_evidence_candidates: int = setting(5, 'Candidate durations of the pooled '
                                                 "evidence's shared grid", low=2)
    target_prune_probability: float = setting(1e-4, 'Posterior below which a less likely '
                                                    'target is pruned (0: never; <= '
                                                    'min_target_probability)',
                                              low=0.0)
    target_prune_check_every: int = setting(10, 'Samples between two estimates of a pruned '
                                                'target', low=1)
    max_mixture_targets: int = setting(3, 'Most targets rolled out per sample, the most '
                                          'likely first', low=1)
    # Its batched Cholesky per candidate is most of the per-sample cost; 9 serve.
    n_phase_candidates: int = setting(9, 'Candidate durations of the phase estimator', low=2)
    phase_map_full_every: int = setting(10, 'Samples between evaluations of all candidate '
                                            'durations (in between: MAP hill climb)', low=1)
    phase_evidence_weight: float = setting(1.0, "Tempering of the phase estimator's "
                                                'likelihood (1: untempered)', low=0.0,
                                           low_open=True, high=1.0)
    # The shoulder moves little and adds mostly marker noise to the evidence.
    phase_observed_points: tuple[str, ...] = setting(
        ('elbow', 'wrist'), 'Points the phase estimator observes (eq. 11); the others are '
                            'regressed on them', choices=POINTS)
    minimum_jerk_kappa: float = setting(1.0, 'Worth kappa of the minimum-jerk completion in '
                                             'demonstrations (0: off)', low=0.0)
    minimum_jerk_rise: float = setting(2.0, 'Exponent r of the growth of the completion '
                                            'weight with the phase (0: constant)', low=0.0)
    min_horizon_s: float = setting(0.05, 'Horizon once the predicted end has passed', unit='s',
                                   low=0.0, low_open=True)
    fallback_std_m: float = setting(0.1, "Std of each coordinate of a 'fallback' output",
                                    unit='m', low=0.0, low_open=True)
    publish_resting: bool = setting(False, "Return a 'resting' output between movements "
                                           'instead of None')
    resting_horizon_s: float = setting(0.5, 'Horizon of a resting output', unit='s', low=0.0,
                                       low_open=True)
    max_abs_position_m: float = setting(100.0, 'Predicted coordinates beyond this make the '
                                               'output a fallback', unit='m', low=0.0,
                                        low_open=True)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`PipelineError` naming the first bad one."""
        check_settings(self, PipelineError, 'prediction.')
        points = self.phase_observed_points
        if not points or len(set(points)) != len(points):
            msg = (f'prediction.phase_observed_points: expected a non-empty tuple of distinct '
                   f'names, got {points!r}')
            raise PipelineError(msg)
        if self.target_prune_probability > self.min_target_probability:
            msg = (f'prediction.target_prune_probability: expected <= min_target_probability '
                   f'({self.min_target_probability}), got {self.target_prune_probability!r}')
            raise PipelineError(msg)


@dataclass(frozen=True)
class PredictorConfig:
    """All settings of :class:`~hybrid_predictor.core.PredictorCore`, one per parameter group."""

    segmentation: SegmentationConfig = setting(description='Movement onset and end detection',
                                               default_factory=SegmentationConfig)
    targets: TargetConfig = setting(description="Target discovery, the TargetPosterior's "
                                                'evidence and the policy',
                                    default_factory=TargetConfig)
    promp: ModelConfig = setting(description='Fallback ProMP and convergence',
                                 default_factory=ModelConfig)
    seeding: SeedingConfig = setting(description='Composite-model seeds and their fallback',
                                     default_factory=SeedingConfig)
    prediction: PredictionConfig = setting(description='Roll-out, mixture, validation and '
                                                       'resting output',
                                           default_factory=PredictionConfig)
    open_set: NewTargetConfig = setting(description='The new-target component and the '
                                                    'direction evidence',
                                        default_factory=NewTargetConfig)

    def __post_init__(self) -> None:
        """Check the type of every group; raise :class:`PipelineError` naming a bad one."""
        check_settings(self, PipelineError)
