"""The new-target component and its evidence (hybrid_predictor.open_set), alone and in the core.

Real reaches of the bundled dataset: the first reach of a session is predicted from its
first samples with a covariance that covers it, and a reach to a target no earlier reach
went to moves the weight to the new-target component instead of a confident wrong target.
"""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from hybrid_predictor.config import PredictorConfig, SeedingConfig
from hybrid_predictor.core import PredictorCore, STATUS_UNSEEDED
from hybrid_predictor.minimum_jerk import normalised_profile
from hybrid_predictor.open_set import (
    direction_log_density, direction_offsets, end_point_log_densities, fit_habits,
    NewTargetConfig, NewTargetModel, open_set_posterior,
)
from hybrid_predictor.segmentation import SegmentationConfig
from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.ioc import reach_window
from reach_eval.ue_adl import load_person, load_subjects

CONFIG = NewTargetConfig()
# 95 % of a 3-D Gaussian lies within this Mahalanobis distance.
MAHALANOBIS_95 = math.sqrt(chi2.ppf(0.95, 3))


def arm_of(subject, side):
    info = load_subjects()[subject]
    return arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                         info.upper_arm_m[side], info.forearm_m[side])


def mahalanobis(x, mean, cov):
    d = x - mean
    return float(np.sqrt(d @ np.linalg.solve(cov, d)))


def straight_reach(length_m=0.3, duration_s=0.9, direction=(1.0, 0.0, 0.0)):
    """Return a minimum-jerk wrist reach (t (n,), wrist (n, 3)) from the origin, 100 Hz."""
    t = np.arange(int(duration_s * 100) + 1) / 100.0
    u = np.asarray(direction) / np.linalg.norm(direction)
    return t, normalised_profile(t / duration_s)[:, None] * length_m * u


def postures(wrist):
    """Shoulder, elbow, wrist (3, 3) with the wrist given."""
    return np.stack([[0.0, -0.2, 0.4], [0.05, -0.22, 0.12], wrist])


def test_habits_start_at_the_priors_and_follow_the_persons_reaches():
    habits = fit_habits(CONFIG, [], [], [])
    assert habits.length_m == CONFIG.population_length_m
    assert habits.length_std_m == CONFIG.population_length_std_m
    np.testing.assert_array_equal(habits.lift, CONFIG.lift_prior)
    assert habits.lift_scatter_rad == pytest.approx(
        math.hypot(CONFIG.lift_scatter_prior_rad, CONFIG.lift_between_rad))
    # Five straight reaches of 0.2 m: no lift, the length learned, the scatter shrinking.
    _, wrist = straight_reach(0.2)
    offsets = [direction_offsets(wrist)] * 5
    learned = fit_habits(CONFIG, [0.2] * 5, [1.0] * 5, offsets)
    np.testing.assert_allclose(offsets[0], 0.0, atol=1e-12)
    assert learned.length_m == pytest.approx(0.2)
    assert learned.length_std_m < habits.length_std_m
    assert np.linalg.norm(learned.lift) < np.linalg.norm(habits.lift) / 5.0
    # The scatter loses the uncertainty of the lift, never the floor across targets.
    assert learned.lift_scatter_rad == pytest.approx(
        math.hypot(CONFIG.lift_scatter_prior_rad, CONFIG.lift_between_rad / math.sqrt(6.0)))


def test_the_new_target_fit_finds_length_and_end_of_a_straight_reach():
    t, wrist = straight_reach(0.3, 0.9, (1.0, 1.0, 0.0))
    habits = fit_habits(CONFIG, [0.25], [1.0], [direction_offsets(wrist)])
    model = NewTargetModel(CONFIG, habits, 0.9, onset_speed_mps=0.05)
    start = postures(wrist[0])
    cut = 40                                           # about 45 % of the reach
    fit = model.fit(t[:cut + 1], wrist[:cut + 1], start, postures(wrist[cut]))
    end_mean, end_cov = fit.end_distribution()
    # The length prior (0.25 m) pulls the end short of 0.3 m; the covariance covers it.
    assert np.linalg.norm(end_mean - wrist[-1]) < 0.08
    assert mahalanobis(wrist[-1], end_mean, end_cov) < MAHALANOBIS_95
    times = np.linspace(t[cut] + 0.01, 1.2, 30)
    means, covs = fit.roll_out(times)
    assert means.shape == (30, 3, 3) and covs.shape == (30, 3, 3, 3)
    assert np.all(np.linalg.eigvalsh(covs) > 0.0)
    # The wrist starts from the newest sample and the elbow follows by its ratio.
    first = fit.roll_out(np.array([t[cut] + 1e-6]))[0][0]
    np.testing.assert_allclose(first[2], wrist[cut], atol=1e-4)
    np.testing.assert_allclose(means[-1, 1] - start[1], CONFIG.elbow_ratio
                               * (means[-1, 2] - wrist[cut]) + (postures(wrist[cut])[1]
                                                                - start[1]), atol=1e-12)


def test_known_or_new_is_decided_by_where_the_prefix_heads():
    end_mean = np.array([0.3, 0.0, 0.0])
    end_cov = 0.02 ** 2 * np.eye(3)
    start = np.zeros(3)
    near = np.array([[0.31, 0.0, 0.0]])
    far = np.array([[0.0, 0.3, 0.0]])
    prior, evidence = np.ones(1), np.ones(1)
    flat = np.zeros(2)
    for targets, expected_new in ((near, False), (far, True)):
        end_log = end_point_log_densities(end_mean, end_cov, targets, np.full(1, 0.03),
                                          start, 0.3)
        within, p_new = open_set_posterior(prior, evidence, end_log, flat, 4, 1.0)
        np.testing.assert_allclose(within, [1.0])
        assert (p_new > 0.9) if expected_new else (p_new < 0.1)
    # No known target: the new one is all; the prior alone gives alpha / (n + alpha).
    assert open_set_posterior(np.empty(0), np.empty(0), np.zeros(1), np.zeros(1), 0, 1.0)[1] == 1
    _, p_new = open_set_posterior(prior, evidence, np.zeros(2), flat, 4, 1.0)
    assert p_new == pytest.approx(0.2)


def test_a_displacement_within_the_noise_says_nothing_about_the_direction():
    uniform = -math.log(4.0 * math.pi)
    u = np.array([1.0, 0.0, 0.0])
    assert direction_log_density(np.zeros(3), u, 0.002, 0.25) == uniform
    tiny = direction_log_density(np.array([0.0, 1e-5, 0.0]), u, 0.002, 0.25)
    assert tiny == pytest.approx(uniform, abs=1e-3)
    along = direction_log_density(np.array([0.1, 0.0, 0.0]), u, 0.002, 0.25)
    across = direction_log_density(np.array([0.0, 0.1, 0.0]), u, 0.002, 0.25)
    assert along > uniform > across


def coverage(output, t_s, wrist_m):
    """Share of the samples (t (m,) s, wrist (m, 3)) inside the output's 95 % wrist ellipsoid.

    The prediction is read at the step nearest each sample's time (past the horizon: the
    last step).
    """
    times = output.stamp_s + output.t_s
    inside = []
    for t, wrist in zip(t_s, wrist_m):
        step = min(int(np.argmin(np.abs(times - t))), times.size - 1)
        inside.append(mahalanobis(wrist, output.means_m[step, 2],
                                  output.covariances_m2[step, 2]) < MAHALANOBIS_95)
    return float(np.mean(inside))


def real_reach(subject, name):
    trial = next(t for t in load_person(subject) if t.name == name)
    valid = trial.valid_mask
    t = trial.t_s[valid] - trial.t_s[valid][0]
    joints = np.stack([trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]],
                      axis=1)
    first, last = reach_window(t, joints[:, 2])
    return t, joints, first, last


def run_core(core, t, joints, offset_s=0.0):
    outputs = []
    for t_s, posture in zip(t + offset_s, joints):
        out = core.push_sample(float(t_s), *posture)
        if out is not None:
            outputs.append(out)
    return outputs


@pytest.mark.parametrize('subject, name', [('ADL003', 'FR1'), ('ADL005', 'FL1'),
                                           ('ADL007', 'FR1')])
def test_the_first_reach_of_a_session_is_predicted_early_and_covered(subject, name):
    t, joints, first, last = real_reach(subject, name)
    core = PredictorCore(subject.lower(), name[1], arm_of(subject, name[1]),
                         PredictorConfig(seeding=SeedingConfig(enabled=False)))
    try:
        outputs = run_core(core, t, joints)
    finally:
        core.close()
    onset = t[first]
    assert outputs, 'no prediction on the first reach'
    # Within 50 ms of the dataset's onset (0.05 m/s) plus one sample.
    assert outputs[0].stamp_s - onset <= 0.05 + 0.011
    assert all(o.target_probabilities.size == 0 and o.new_target_probability == 1.0
               and o.status == STATUS_UNSEEDED for o in outputs)
    # At 30 % of the reach the held prediction covers the rest of it and ends near its end.
    cut = onset + 0.3 * (t[last] - onset)
    held = [o for o in outputs if o.stamp_s <= cut][-1]
    rest = (t > held.stamp_s) & (t <= t[last])
    assert coverage(held, t[rest], joints[rest, 2]) >= 0.8
    assert np.linalg.norm(held.means_m[-1, 2] - joints[last, 2]) < 0.15
    assert SegmentationConfig().onset_speed_mps == 0.05


def test_a_reach_to_an_unseen_target_is_not_confidently_the_known_one():
    """Five forward reaches, then the first across reach: the new component takes over."""
    core = PredictorCore('adl003', 'R', arm_of('ADL003', 'R'),
                         PredictorConfig(seeding=SeedingConfig(enabled=False)))
    offset = 0.0
    try:
        for name in ('FR1', 'FR2', 'FR3', 'FR4', 'FR5'):
            t, joints, _, _ = real_reach('ADL003', name)
            run_core(core, t, joints, offset)
            offset += t[-1] + 2.0
        assert core.targets.n_targets == 1
        t, joints, first, last = real_reach('ADL003', 'AR1')
        outputs = run_core(core, t, joints, offset)
    finally:
        core.close()
    onset, end = offset + t[first], offset + t[last]
    at = {f: [o for o in outputs if o.stamp_s <= onset + f * (end - onset)][-1]
          for f in (0.1, 0.5)}
    # Early the known target is likely (the prior after five reaches to it), by half-way
    # the new target outweighs it and its end covers where the hand goes.
    assert at[0.1].new_target_probability < 0.5
    assert at[0.5].new_target_probability > 0.9
    # Its distribution is wide where the path may bend: it covers part of the rest of this
    # reach (measured 0.41; this across reach bends more than the direction scatter's prior
    # allows half-way; over all subjects such reaches are covered 0.7-1.0, docs/results.md).
    t_abs = offset + t
    rest = (t_abs > at[0.5].stamp_s) & (t <= t[last])
    assert coverage(at[0.5], t_abs[rest], joints[rest, 2]) >= 0.35
