"""Data-driven, realtime side (Sec. 4.1-4.3): ProMPs, phase, segmentation, targets, the core.

Pure code: nothing here imports rclpy or a ROS message package. The classes' defaults are
the values the predictor node runs. Use it from Python::

    from hybrid_predictor import PhaseEstimator, PredictorCore, ProMP
"""

from hybrid_predictor.assembly import AssemblyConfig, SampleAssembler
from hybrid_predictor.calibration import CovarianceCalibrator
from hybrid_predictor.config import ModelConfig, PredictionConfig, PredictorConfig, SeedingConfig
from hybrid_predictor.core import PredictorCore, StepOutput
from hybrid_predictor.mixture import roll_out_targets, rollout_point_blocks
from hybrid_predictor.phase import PhaseEstimate, PhaseEstimator, Prediction
from hybrid_predictor.promp import ConvergenceMonitor, kl_divergence, ProMP
from hybrid_predictor.seeding import CompositeModelSeeder, DurationModel, Seed, SeedConfig
from hybrid_predictor.segmentation import (
    Movement, MovementCancelled, MovementEnded, MovementStarted, OnlineSegmenter, Posture,
    segment_recording, SegmentationConfig,
)
from hybrid_predictor.targets import TargetConfig, TargetPosterior, TargetSet

__all__ = [
    'AssemblyConfig', 'CompositeModelSeeder', 'ConvergenceMonitor', 'CovarianceCalibrator',
    'DurationModel', 'kl_divergence', 'ModelConfig', 'Movement', 'MovementCancelled',
    'MovementEnded', 'MovementStarted', 'OnlineSegmenter', 'PhaseEstimate', 'PhaseEstimator',
    'Posture', 'Prediction', 'PredictionConfig', 'PredictorConfig', 'PredictorCore', 'ProMP',
    'roll_out_targets', 'rollout_point_blocks', 'SampleAssembler', 'Seed', 'SeedConfig',
    'SeedingConfig', 'segment_recording', 'SegmentationConfig', 'StepOutput', 'TargetConfig',
    'TargetPosterior', 'TargetSet',
]
