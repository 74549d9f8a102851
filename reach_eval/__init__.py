"""Offline evaluation, apart from the realtime path (pure: no ROS).

The UE-ADL reader, the baselines, the paper's prediction experiment (Sec. 5.2.2.1), the
scoring of recorded online predictions and the dataset's IOC cases. Example::

    from reach_eval import evaluate, EvaluationConfig, load_sequences, summarise

    result = evaluate(load_sequences(subjects=['ADL003']), config=EvaluationConfig())
    print(summarise(result)['pooled_k2plus']['ours']['wrist'])
"""

from reach_eval.baselines import (
    constant_velocity, minimum_jerk_from_state, mp_promp_prediction, PointPrediction,
    template_prediction,
)
from reach_eval.endpoint import condition_end, END_ESTIMATORS, end_study, estimate_end
from reach_eval.errors import BaselineError, DatasetError, EvaluationError
from reach_eval.evaluation import (
    alternating_targets, DEFAULT_FRACTIONS, evaluate, evaluate_sequence, EvaluationConfig,
    predict_baseline,
)
from reach_eval.ioc_cases import trial_cases
from reach_eval.online_replay import replay_arm, ReplayedArm
from reach_eval.online_scoring import (
    accuracy, format_accuracy, load_trials, observed_reach, prediction_at, TrialTruth,
)
from reach_eval.ours import (
    CompositeSeed, ours_end, OursConfig, predict_ours, straight_line_seed, WRIST_DIMS,
)
from reach_eval.recordings import ObservedArm, pose_namespaces, RecordedPrediction
from reach_eval.results import (
    BASELINES, EvaluationResult, format_table, LABELS, METHODS, OURS, pooled, SCHEMA, subset,
    summarise,
)
from reach_eval.scoring import aligned_prediction, coverage, score
from reach_eval.trials import load_sequences, POINTS, reach_trial, ReachTrial, SCORED_POINTS
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects, Trial

__all__ = [
    'accuracy', 'aligned_prediction', 'alternating_targets', 'BaselineError', 'BASELINES',
    'CompositeSeed', 'condition_end', 'constant_velocity', 'coverage', 'DatasetError',
    'default_dataset_root', 'DEFAULT_FRACTIONS', 'END_ESTIMATORS', 'end_study', 'estimate_end',
    'evaluate', 'evaluate_sequence', 'EvaluationConfig', 'EvaluationError', 'EvaluationResult',
    'format_accuracy', 'format_table', 'LABELS', 'load_person', 'load_sequences',
    'load_subjects', 'load_trials', 'METHODS', 'minimum_jerk_from_state',
    'mp_promp_prediction', 'ObservedArm', 'observed_reach', 'OURS', 'ours_end', 'OursConfig',
    'PointPrediction', 'POINTS', 'pooled', 'pose_namespaces', 'predict_baseline',
    'predict_ours', 'prediction_at', 'reach_trial', 'ReachTrial', 'RecordedPrediction',
    'replay_arm', 'ReplayedArm', 'SCHEMA', 'score', 'SCORED_POINTS', 'straight_line_seed',
    'subset', 'summarise', 'template_prediction', 'Trial', 'trial_cases', 'TrialTruth',
    'WRIST_DIMS',
]
