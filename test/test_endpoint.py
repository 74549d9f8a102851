"""Tests of the end-point estimators and the pinned end (reach_eval.endpoint)."""

import numpy as np
import pytest

from hybrid_predictor import minimum_jerk
from hybrid_predictor.errors import ProMPError
from hybrid_predictor.phase import PhaseEstimator
import reach_eval as evaluation
from reach_eval import endpoint
from reach_eval.errors import EvaluationError

ENDS = np.array([[0.30, 0.10, 0.05], [0.32, 0.11, 0.04], [0.31, 0.13, 0.06]])


def test_estimators_weigh_the_earlier_ends_as_documented():
    np.testing.assert_allclose(endpoint.estimate_end(ENDS, 'mean'), ENDS.mean(axis=0))
    np.testing.assert_allclose(endpoint.estimate_end(ENDS, 'last'), ENDS[-1])
    np.testing.assert_allclose(endpoint.estimate_end(ENDS, 'ewma', 1.0), ENDS.mean(axis=0))
    weights = np.array([0.25, 0.5, 1.0])
    np.testing.assert_allclose(endpoint.estimate_end(ENDS, 'ewma', 0.5),
                               weights @ ENDS / weights.sum())
    np.testing.assert_allclose(endpoint.estimate_end(ENDS, 'ewma', 1e-6), ENDS[-1], atol=1e-6)
    # One earlier end: every estimator returns it.
    for method in endpoint.END_ESTIMATORS:
        np.testing.assert_allclose(endpoint.estimate_end(ENDS[:1], method), ENDS[0])


def test_bad_estimator_inputs_raise_with_expected_and_got():
    with pytest.raises(EvaluationError, match='method: expected one of'):
        endpoint.estimate_end(ENDS, 'median')
    with pytest.raises(EvaluationError, match=r'decay: expected a value in \(0, 1\]'):
        endpoint.estimate_end(ENDS, 'ewma', 0.0)
    with pytest.raises(EvaluationError, match=r'expected shape \(n >= 1, D\)'):
        endpoint.estimate_end(np.zeros((0, 3)))
    with pytest.raises(EvaluationError, match='finite'):
        endpoint.estimate_end([[np.nan, 0.0, 0.0]])
    with pytest.raises(EvaluationError, match='at least one earlier path'):
        endpoint.spatial_offset([], np.zeros(3))


def test_spatial_offset_is_the_distance_from_the_nearest_point_of_each_path():
    line = np.stack([np.linspace(0.0, 0.3, 301), np.zeros(301), np.zeros(301)], axis=1)
    offset = endpoint.spatial_offset([line, line + [0.0, 0.01, 0.0]], [0.1, 0.02, 0.0])
    np.testing.assert_allclose(offset, [0.0, 0.015, 0.0], atol=1e-9)


def reach(start, end, duration_s=1.0, index=1):
    times = np.arange(0.0, duration_s + 1e-9, 0.01)
    zero = np.zeros(3)
    wrist = minimum_jerk.quintic(start, zero, zero, end, duration_s, times)
    joints = np.stack([np.zeros_like(wrist), 0.5 * wrist, wrist], axis=1)
    return evaluation.ReachTrial('S', 'R', 'F', index, times, joints)


def test_condition_end_pins_the_end_and_keeps_the_demonstration_count():
    first = reach(np.array([0.0, -0.2, 0.0]), np.array([0.3, 0.0, 0.1]))
    promp = evaluation.straight_line_seed(first, evaluation.OursConfig())
    promp = promp.update(first.t_s, first.flat_m)
    target = np.array([0.33, 0.02, 0.08])  # 3.6 cm from the learned end
    pinned = endpoint.condition_end(promp, target, evaluation.WRIST_DIMS, 0.001)
    end = pinned.mean_trajectory(np.ones(1))[0]
    np.testing.assert_allclose(end[list(evaluation.WRIST_DIMS)], target, atol=1e-3)
    assert np.linalg.norm(promp.mean_trajectory(np.ones(1))[0, 6:] - target) > 0.03
    before = promp.cov_blocks(np.ones(1))[0, 2]
    after = pinned.cov_blocks(np.ones(1))[0, 2]
    assert np.trace(after) < 0.1 * np.trace(before)
    # The minimum-jerk weight still counts the one stored demonstration: 1 / (1 + 1).
    estimator = PhaseEstimator(pinned, 0.0, minimum_jerk_kappa=1.0)
    assert estimator.minimum_jerk_weight() == pytest.approx(0.5)
    with pytest.raises(ProMPError, match='conditioned'):
        pinned.update(first.t_s, first.flat_m)
    with pytest.raises(EvaluationError, match='end_std_m'):
        endpoint.condition_end(promp, target, evaluation.WRIST_DIMS, 0.0)
    with pytest.raises(EvaluationError, match='one per dim'):
        endpoint.condition_end(promp, target[:2], evaluation.WRIST_DIMS, 0.001)


def test_end_study_ranks_the_estimators_on_drifting_and_on_steady_ends():
    start = np.array([0.0, -0.2, 0.0])
    drifting = [reach(start, np.array([0.3 + 0.01 * k, 0.0, 0.1]), index=k + 1)
                for k in range(5)]
    steady = [reach(start, np.array([0.3, 0.0, 0.1]), index=k + 1) for k in range(5)]
    study = endpoint.end_study({'drift': drifting}, groups={'all': ['S']})
    # Ends 1 cm further each time: the last end misses by 1 cm, the mean by more.
    assert study['last']['all']['mean_cm'] == pytest.approx(1.0, abs=1e-6)
    assert study['mean']['all']['mean_cm'] == pytest.approx(np.mean([1, 1.5, 2, 2.5]))
    assert study['last']['all']['mean_cm'] < study['ewma 0.5']['all']['mean_cm'] < (
        study['mean']['all']['mean_cm'])
    assert study['mean']['all']['n'] == 4 and set(study['mean']['all']['per_k']) == {2, 3, 4, 5}
    exact = endpoint.end_study({'steady': steady})
    assert max(row['all']['mean_cm'] for row in exact.values()) < 1e-9
