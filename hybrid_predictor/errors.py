"""Domain error classes of the data-driven side (ProMPs, phase estimation).

Every class derives from :class:`ValueError`: an argument, a stored state or a learned
distribution is not what the code expects. Messages state what was expected and what was
found.
"""


class ProMPError(ValueError):
    """A ProMP argument (demonstration, phases, observations, state dict) is malformed."""


class ProMPNotFittedError(ProMPError):
    """A ProMP is used before it has a weight distribution (no demonstration, no seed)."""


class ProMPNumericalError(ProMPError):
    """A covariance that must be positive definite is not; the message says what to change."""


class PhaseEstimationError(ValueError):
    """An argument of the phase and duration estimator is malformed or out of range."""


class MinimumJerkError(ValueError):
    """A minimum-jerk argument (duration, boundary states) is malformed."""


class SegmentationError(ValueError):
    """A segmentation argument (sample, recording, configuration) is malformed."""


class TargetError(ValueError):
    """A target-inference argument (positions, models, prior, configuration) is malformed."""


class SeedingError(ValueError):
    """An argument of the composite-model seeding (posture, target, model) is malformed."""


class UnreachableTargetError(SeedingError):
    """A target wrist position lies outside what the arm model can reach within its limits."""


class PipelineError(ValueError):
    """A predictor-core argument (sample, configuration, person model, seeder) is malformed."""


class AssemblyError(ValueError):
    """Per-joint pose samples cannot be assembled as configured."""
