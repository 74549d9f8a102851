"""Tests of target discovery, assignment and the online target posterior (targets.py).

Real data: the UE-ADL trials segmented online; per subject and arm, forward (F) and
across (A) reaches go to two targets.
"""

import math

import numpy as np
import pytest

from hybrid_predictor.errors import TargetError
from hybrid_predictor.promp import ProMP
from hybrid_predictor.segmentation import segment_recording
from hybrid_predictor.targets import (
    combine_predictions, TargetConfig, TargetPosterior, TargetSet,
)
from reach_eval.ue_adl import load_person

SUBJECTS = tuple(f'ADL00{i}' for i in range(1, 9))
FRACTIONS = (0.1, 0.2, 0.3)
TASKS = ('F', 'A')


@pytest.fixture(scope='module')
def movements():
    """{(subject, side, task, k): Movement}, every trial segmented online."""
    out = {}
    for subject in SUBJECTS:
        for trial in load_person(subject):
            found = segment_recording(trial.t_s, trial.shoulder_m, trial.elbow_m,
                                      trial.wrist_m)
            assert len(found) == 1
            out[(subject, trial.side, trial.task, trial.index)] = found[0]
    return out


def test_clustering_end_points_gives_two_targets_per_arm(movements):
    for subject in SUBJECTS:
        for side in ('R', 'L'):
            targets = TargetSet()
            labels = {}
            # Recorded order per arm: the F block, then the A block.
            for task in TASKS:
                for k in range(1, 6):
                    end = movements[(subject, side, task, k)].end.wrist_m
                    labels[(task, k)] = targets.observe(end)
            assert targets.n_targets == 2, f'{subject} {side}: {targets.n_targets} targets'
            assert {labels[('F', k)] for k in range(1, 6)} == {0}
            assert {labels[('A', k)] for k in range(1, 6)} == {1}
            np.testing.assert_array_equal(targets.counts, [5, 5])
            assert not np.any(targets.known)
            # A discovered target is the mean of its end points.
            ends = np.array([movements[(subject, side, 'A', k)].end.wrist_m
                             for k in range(1, 6)])
            np.testing.assert_allclose(targets.positions_m[1], ends.mean(axis=0))
            np.testing.assert_allclose(targets.prior(), [0.5, 0.5])


def test_segmenter_assigns_targets_through_the_target_set(movements):
    trials = [t for t in load_person('ADL003') if t.side == 'R']
    targets = TargetSet()
    ids = []
    for trial in trials:
        found = segment_recording(trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m,
                                  assign_target=targets.observe)
        ids.append((trial.task, found[0].target_id))
    assert {i for task, i in ids if task == 'F'} == {0}
    assert {i for task, i in ids if task == 'A'} == {1}


def test_known_targets_do_not_move_and_unknown_end_points_are_reported():
    config = TargetConfig(discover=False)
    targets = TargetSet([[0.3, 0.0, 0.1], [0.3, 0.3, 0.1]], config)
    assert targets.observe([0.33, 0.02, 0.1]) == 0
    np.testing.assert_array_equal(targets.positions_m[0], [0.3, 0.0, 0.1])
    assert targets.observe([0.0, -0.5, 0.0]) is None
    assert targets.assign([0.3, 0.25, 0.1]) == 1
    np.testing.assert_array_equal(targets.counts, [1, 0])
    np.testing.assert_allclose(targets.prior(), [2 / 3, 1 / 3])
    # Re-publishing the targets (reordered, 1 cm off) keeps the counts.
    targets.set_known([[0.3, 0.31, 0.1], [0.31, 0.0, 0.1], [0.0, 0.5, 0.1]])
    np.testing.assert_array_equal(targets.counts, [0, 1, 0])
    # With discovery a far end point founds a new, discovered target.
    open_set = TargetSet([[0.3, 0.0, 0.1]])
    assert open_set.observe([0.0, 0.4, 0.0]) == 1
    np.testing.assert_array_equal(open_set.known, [True, False])


def alternating_inference(movements, subject, side, observed_points=('elbow', 'wrist')):
    """Return per trial of the order F1, A1, F2, A2, ... the true target's probability.

    At each fraction of FRACTIONS, with a ProMP per target fitted on the earlier trials
    (None without any).
    """
    order = [(task, k) for k in range(1, 6) for task in TASKS]
    ends = np.array([np.mean([movements[(subject, side, task, k)].end.wrist_m
                              for k in range(1, 6)], axis=0) for task in TASKS])
    results = []
    for i, (task, k) in enumerate(order):
        models = []
        for model_task in TASKS:
            demos = [movements[(subject, side, t, j)] for t, j in order[:i] if t == model_task]
            if demos:
                models.append(ProMP(3 * len(observed_points)).fit(
                    [d.t_s for d in demos], [d.positions(observed_points) for d in demos]))
            else:
                models.append(None)
        movement = movements[(subject, side, task, k)]
        posterior = TargetPosterior(ends, models)
        posterior.start(movement.t_onset_s)
        truth = TASKS.index(task)
        probabilities = []
        j = 0
        for fraction in FRACTIONS:
            until_s = movement.t_onset_s + fraction * movement.duration_s
            while j < movement.n_samples and movement.t_s[j] <= until_s + 1e-9:
                posterior.add_sample(movement.t_s[j], movement.shoulder_m[j],
                                     movement.elbow_m[j], movement.wrist_m[j])
                j += 1
            probabilities.append(posterior.probabilities()[truth])
        results.append((task, k, [m is not None for m in models], probabilities))
    return results


def test_promp_target_inference_on_alternating_real_trials(movements):
    with_models = []  # probability of the true target at 10, 20, 30 %
    mixed = []
    for subject in SUBJECTS:
        for side in ('R', 'L'):
            for task, k, has_model, probabilities in alternating_inference(
                    movements, subject, side):
                if all(has_model):
                    with_models.append(probabilities)
                elif any(has_model):
                    mixed.append(probabilities)
    with_models = np.array(with_models)
    assert with_models.shape == (8 * 2 * 8, 3)
    accuracy = np.mean(with_models > 0.5, axis=0)
    # Measured (ProMP(6) defaults, elbow + wrist): 0.52, 0.74, 0.95 at 10, 20, 30 %.
    assert accuracy[2] >= 0.90, f'accuracy at 10/20/30 %: {accuracy}'
    assert accuracy[1] >= 0.65
    # Honest near onset: at 10 % the posterior is still close to the (uniform) prior.
    assert np.median(np.abs(with_models[:, 0] - 0.5)) < 0.05
    assert np.max(np.abs(with_models[:, 0] - 0.5)) < 0.3
    # Trial A1: model for F only, geometric fallback for A (mixed scoring).
    mixed = np.array(mixed)
    assert mixed.shape == (16, 3)
    assert np.mean(mixed[:, 2] > 0.5) >= 0.8


def test_geometric_fallback_alone_on_real_trials(movements):
    hits = []
    for subject in SUBJECTS:
        for side in ('R', 'L'):
            ends = np.array([np.mean([movements[(subject, side, task, k)].end.wrist_m
                                      for k in range(1, 6)], axis=0) for task in TASKS])
            for task in TASKS:
                for k in range(1, 6):
                    movement = movements[(subject, side, task, k)]
                    posterior = TargetPosterior(ends)
                    posterior.start(movement.t_onset_s)
                    stop = movement.t_onset_s + 0.3 * movement.duration_s
                    for j in np.flatnonzero(movement.t_s <= stop + 1e-9):
                        probabilities = posterior.update(
                            movement.t_s[j], movement.shoulder_m[j], movement.elbow_m[j],
                            movement.wrist_m[j])
                    hits.append(probabilities[TASKS.index(task)] > 0.5)
    # Measured: 0.99 at 30 % (0.78 at 10 %, 0.96 at 20 %) with the true target positions.
    assert np.mean(hits) >= 0.95


def test_posterior_equals_prior_before_any_displacement():
    targets = np.array([[0.4, 0.0, 0.1], [0.3, 0.3, 0.1], [0.0, 0.4, 0.2]])
    posterior = TargetPosterior(targets, prior=[3, 1, 0])
    np.testing.assert_allclose(posterior.probabilities(), [0.75, 0.25, 0.0])
    posterior.start(0.0)
    start = np.array([0.0, 0.0, 0.0])
    np.testing.assert_allclose(posterior.update(0.0, start, start, start), [0.75, 0.25, 0.0])
    # A displacement of 1 mm (noise) barely moves it; 10 cm straight at target 1 overturns
    # the 3:1 prior (target 0 lies 44 deg off: score -2.1, odds 0.25 e^2.1 / 0.75 = 2.7).
    probabilities = posterior.update(0.01, start, start, start + [0.0, 0.001, 0.0])
    np.testing.assert_allclose(probabilities, [0.75, 0.25, 0.0], atol=0.03)
    direction = targets[1] / np.linalg.norm(targets[1])
    probabilities = posterior.update(0.3, start, start, start + 0.1 * direction)
    assert probabilities[1] == pytest.approx(0.73, abs=0.01)
    assert probabilities[2] == 0.0


def test_posterior_from_a_target_set_uses_its_counts_as_prior():
    targets = TargetSet()
    for end in ([0.3, 0.0, 0.1], [0.31, 0.0, 0.1], [0.3, 0.01, 0.1], [0.0, 0.3, 0.1]):
        targets.observe(end)
    posterior = TargetPosterior.from_target_set(targets)
    np.testing.assert_allclose(posterior.prior, [4 / 6, 2 / 6])
    np.testing.assert_allclose(posterior.targets_m, targets.positions_m)
    assert posterior.config is targets.config


def test_geometric_overshoot_penalises_a_nearer_target():
    targets = np.array([[0.1, 0.0, 0.0], [0.4, 0.0, 0.0]])
    posterior = TargetPosterior(targets)
    posterior.start(0.0)
    zero = np.zeros(3)
    posterior.update(0.0, zero, zero, zero)
    early = posterior.update(0.1, zero, zero, [0.05, 0.0, 0.0])
    np.testing.assert_allclose(early, [0.5, 0.5], atol=1e-9)
    late = posterior.update(0.5, zero, zero, [0.3, 0.0, 0.0])
    assert late[1] > 0.95


class LineModel:
    """A stand-in target model: Gaussian around a straight line, elbow + wrist."""

    def __init__(self, end_m, std_m=0.01):
        self.end_m = np.asarray(end_m, dtype=float)
        self.std_m = std_m
        self.duration_mean_s_ = 1.0

    def mean_trajectory(self, phases):
        return np.outer(np.asarray(phases), self.end_m)

    def log_marginal_likelihood(self, phases, positions_m):
        residual = positions_m - self.mean_trajectory(phases)
        return float(-0.5 * np.sum((residual / self.std_m) ** 2)
                     - residual.size * math.log(self.std_m * math.sqrt(2 * math.pi)))


def test_models_and_mixed_scoring_follow_the_evidence():
    ends = np.array([[0.3, 0.0, 0.0, 0.3, 0.0, 0.0], [0.0, 0.3, 0.0, 0.0, 0.3, 0.0]])
    targets = ends[:, 3:]
    zero = np.zeros(3)
    for models in ([LineModel(ends[0]), LineModel(ends[1])], [LineModel(ends[0]), None],
                   [None, LineModel(ends[1])]):
        posterior = TargetPosterior(targets, models)
        posterior.start(5.0)
        for step in range(31):
            phase = step / 100
            point = np.array([0.3 * phase, 0.0, 0.0])
            probabilities = posterior.update(5.0 + phase, zero, point, point)
        assert probabilities[0] > 0.9, models
    # Restarting forgets the previous movement.
    posterior.start(9.0)
    assert posterior.n_samples == 0
    np.testing.assert_allclose(posterior.probabilities(), [0.5, 0.5])


def test_combine_predictions_mixture_and_most_likely():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(2, 4, 2, 3))
    a = rng.normal(size=(2, 4, 2, 3, 3))
    covs = a @ np.swapaxes(a, -1, -2)
    mean, cov = combine_predictions([0.25, 0.75], means, covs)
    np.testing.assert_allclose(mean, 0.25 * means[0] + 0.75 * means[1])
    d = means[0] - means[1]
    expected = (0.25 * covs[0] + 0.75 * covs[1]
                + 0.25 * 0.75 * d[..., :, None] * d[..., None, :])
    np.testing.assert_allclose(cov, expected)
    mean, cov = combine_predictions([0.25, 0.75], means, covs, policy='most_likely')
    np.testing.assert_array_equal(mean, means[1])
    np.testing.assert_array_equal(cov, covs[1])
    with pytest.raises(TargetError, match='policy: expected one of mixture, most_likely'):
        combine_predictions([0.5, 0.5], means, covs, policy='max')
    with pytest.raises(TargetError, match='expected probabilities'):
        combine_predictions([1.0], means, covs)


@pytest.mark.parametrize('field, value', [
    ('cluster_radius_m', 0.0), ('evidence_weight', 1.5), ('prior_pseudo_count', -1.0),
    ('observed_points', ('hand',)), ('observed_points', ()), ('policy', 'best'),
    ('discover', 1), ('direction_noise_m', float('inf')),
])
def test_config_validation_states_expected_and_actual(field, value):
    with pytest.raises(TargetError, match=f'targets.{field}: expected'):
        TargetConfig(**{field: value})
    assert issubclass(TargetError, ValueError)


def test_bad_arguments_raise():
    with pytest.raises(TargetError, match=r'shape \(k, 3\)'):
        TargetSet([[0.0, 0.0]])
    with pytest.raises(TargetError, match='at least one target'):
        TargetPosterior(np.empty((0, 3)))
    with pytest.raises(TargetError, match='expected 2 entries'):
        TargetPosterior(np.zeros((2, 3)), models=[None])
    with pytest.raises(TargetError, match='log_marginal_likelihood'):
        TargetPosterior(np.zeros((2, 3)), models=[None, object()])
    with pytest.raises(TargetError, match='prior: expected 2 finite non-negative'):
        TargetPosterior(np.zeros((2, 3)), prior=[0.0, 0.0])
    with pytest.raises(TargetError, match='call start'):
        TargetPosterior(np.zeros((2, 3))).add_sample(0.0, np.zeros(3), np.zeros(3),
                                                     np.zeros(3))
    with pytest.raises(TargetError, match='expected a finite position'):
        TargetSet().observe([np.nan, 0.0, 0.0])
