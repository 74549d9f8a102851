"""Tests of the composite-model seeding of ProMPs (seeding.py, paper Sec. 4.3.1).

Real data: UE-ADL trials seeded with the trial's observed start posture and its final
wrist position as the target, before any observation of the task (k = 1), compared with
the observed reach (onset to offset) and with a minimum-jerk straight line to the same
target over the same duration.
"""

import math

import numpy as np
import pytest

from hybrid_predictor.errors import SeedingError, UnreachableTargetError
from hybrid_predictor.minimum_jerk import normalised_profile
from hybrid_predictor.seeding import (
    CompositeModelSeeder, DurationModel, ik_candidates, inverse_kinematics, least_motion_elbow,
    reach_range_m, SeedConfig,
)
from ioc_worker.arm_model import (
    arm_params_from_anthropometry, forward_kinematics, within_limits,
)
from ioc_worker.dtw import averaged_dtw
from ioc_worker.gpr import posture_inputs, WeightGpr
from ioc_worker.ioc import reach_window, synthetic_observation
from ioc_worker.person_model import PersonModel
from reach_eval.ue_adl import load_person, load_subjects

# (subject, trial): right forward, right across, left forward.
REAL_TRIALS = (('ADL003', 'FR1'), ('ADL003', 'AR1'), ('ADL008', 'FL1'))
# Averaged DTW of the seed's wrist mean to the observed reach: measured 1.9-2.6 cm on these
# trials (mean 1.45 cm, range 0.5-3.3 cm over the first trials of all 8 subjects, both tasks and
# arms; bench_seeding.py). What remains is what the model lacks: trunk motion beyond the
# fitted lean, shoulder roll, the person's own timing. 3.5 cm is 1.3x the worst of the three.
SEED_DTW_BOUND_M = 0.035
# Seed over minimum-jerk averaged DTW, per trial: the target is at most 1.10 at k = 1
# (measured 0.90-0.95 here).
MIN_JERK_RATIO_BOUND = 1.10
# Averaged DTW of the seed's elbow mean to the observed elbow, elbow_swivel='least_motion'
# (measured 1.8 / 2.5 / 2.9 cm on these trials; the model's own elbow 1.9 / 9.4 / 3.3 cm).
ELBOW_DTW_BOUND_M = 0.04


@pytest.fixture(scope='module')
def arm():
    return arm_params_from_anthropometry(1.75, 75.0, 'M', 0.30, 0.27)


@pytest.fixture(scope='module')
def seeder(arm):
    return CompositeModelSeeder(arm)


def _posture(arm, q, shoulder=(0.1, -0.2, 1.3), side='R'):
    elbow, wrist = forward_kinematics(np.asarray(q, dtype=float), arm.lengths_m)
    mirror = np.array([1.0, -1.0 if side == 'L' else 1.0, 1.0])
    shoulder = np.asarray(shoulder, dtype=float)
    return shoulder, shoulder + elbow * mirror, shoulder + wrist * mirror


# ---------------------------------------------------------------- inverse kinematics

def test_ik_round_trip_to_1e_9_inside_limits(arm):
    rng = np.random.default_rng(7)
    q = rng.uniform(arm.q_min_rad, arm.q_max_rad, size=(300, 3))
    q[:, 2] = np.maximum(q[:, 2], 0.05)   # away from the straight arm (q1/q2 ambiguity)
    q[:, 1] = np.clip(q[:, 1], -1.0, 1.4)  # away from the q2 = pi/2 singularity
    _, wrists = forward_kinematics(q, arm.lengths_m)
    for q_true, p in zip(q, wrists):
        q_ik = inverse_kinematics(p, arm, q_reference_rad=q_true)
        assert np.all(within_limits(q_ik, arm))
        assert np.linalg.norm(forward_kinematics(q_ik, arm.lengths_m)[1] - p) < 1e-9
        # With the true posture as reference the IK returns it.
        np.testing.assert_allclose(q_ik, q_true, atol=1e-7)


def test_ik_candidates_all_reach_the_point_and_respect_limits(arm):
    rng = np.random.default_rng(3)
    q = rng.uniform(arm.q_min_rad, arm.q_max_rad, size=(100, 3))
    _, wrists = forward_kinematics(q, arm.lengths_m)
    counts = []
    for p in wrists:
        candidates = ik_candidates(p, arm)
        counts.append(len(candidates))
        assert len(candidates) >= 1
        assert np.all(within_limits(candidates, arm))
        reached = forward_kinematics(candidates, arm.lengths_m)[1]
        assert np.max(np.linalg.norm(reached - p, axis=1)) < 1e-9
    assert max(counts) >= 2  # both elbow branches occur inside the limits


def test_ik_prefers_the_branch_closest_to_the_reference(arm):
    # q1 in [120, 150] deg: the other elbow branch, described with q1 - pi and q3 > 0,
    # is inside the limits too.
    p = forward_kinematics(np.array([2.3, 0.5, 1.0]), arm.lengths_m)[1]
    candidates = ik_candidates(p, arm)
    assert len(candidates) == 2
    for reference in candidates:
        np.testing.assert_allclose(inverse_kinematics(p, arm, reference + 0.05), reference)


def test_ik_out_of_reach_and_outside_limits_raise(arm):
    l1, l2 = arm.lengths_m
    with pytest.raises(UnreachableTargetError, match='reaches'):
        inverse_kinematics([l1 + l2 + 0.01, 0.0, 0.0], arm)
    with pytest.raises(UnreachableTargetError, match='reaches'):
        inverse_kinematics([0.0, 0.0, 0.0], arm)
    # Straight up needs q1 = -90 deg or q2 = 180 deg: both outside the limits.
    with pytest.raises(UnreachableTargetError, match='joint limits'):
        inverse_kinematics([0.0, 0.0, l1 + l2 - 1e-3], arm)
    r_min, r_max = reach_range_m(arm)
    assert r_max == pytest.approx(l1 + l2)
    assert r_min == pytest.approx(math.sqrt(l1 ** 2 + l2 ** 2
                                            + 2 * l1 * l2 * math.cos(math.radians(150))))


# ---------------------------------------------------------------- seeder on synthetic data

def test_seed_reproduces_the_ocp_reach_it_came_from(arm, seeder):
    # An observation generated by the OCP with the default weights and a fixed shoulder is
    # reproduced by a seed with the same start, target and duration (and no shoulder lean).
    q_s, q_e = np.array([1.45, 0.05, 1.5]), np.array([1.55, 0.7, 0.8])
    obs = synthetic_observation(seeder.ocp, np.r_[q_s, np.zeros(6)], np.r_[q_e, np.zeros(6)],
                                0.9, SeedConfig().default_weights, shoulder_m=(0.1, -0.2, 1.3))
    first, last = obs['window']
    fixed = CompositeModelSeeder(arm, config=SeedConfig(shoulder_lean_ratio=0.0,
                                                        out_of_reach='raise'))
    seed = fixed.seed(obs['shoulder_m'][first], obs['elbow_m'][first], obs['wrist_m'][first],
                      obs['wrist_m'][last], 'R', duration_s=0.9)
    np.testing.assert_allclose(seed.q_start_rad, q_s, atol=1e-9)
    np.testing.assert_allclose(seed.q_end_rad, q_e, atol=1e-9)
    assert seed.duration_source == 'given'
    assert seed.positions_m.shape == (101, 9)
    np.testing.assert_allclose(seed.shoulder_m, np.broadcast_to([0.1, -0.2, 1.3], (101, 3)))
    truth = obs['wrist_true_m'][first:last + 1]
    assert averaged_dtw(seed.wrist_m, truth) < 2e-3
    mean = seed.promp.mean_trajectory(np.linspace(0.0, 1.0, 101))
    assert np.max(np.abs(mean - seed.positions_m)) < 5e-3  # K = 10 basis fit of the seed


def test_left_arm_seed_is_the_mirror_of_the_right(arm, seeder):
    q_s, q_e = np.array([1.4, 0.0, 1.5]), np.array([1.7, 0.6, 0.9])
    shoulder = np.array([0.0, 0.2, 1.3])
    right = _posture(arm, q_s, shoulder, 'R')
    left = _posture(arm, q_s, shoulder * [1, -1, 1], 'L')
    target_r = _posture(arm, q_e, shoulder, 'R')[2]
    target_l = target_r * [1, -1, 1]
    seed_r = seeder.seed(*right, target_r, 'R', duration_s=1.0)
    seed_l = seeder.seed(*left, target_l, 'left', duration_s=1.0)
    np.testing.assert_allclose(seed_l.q_start_rad, seed_r.q_start_rad, atol=1e-9)
    np.testing.assert_allclose(seed_l.q_end_rad, seed_r.q_end_rad, atol=1e-6)
    mirror = np.tile([1.0, -1.0, 1.0], 3)
    np.testing.assert_allclose(seed_l.positions_m, seed_r.positions_m * mirror, atol=1e-5)
    np.testing.assert_allclose(seed_l.wrist_m[-1], target_l, atol=1e-9)
    np.testing.assert_allclose(seed_l.wrist_m[0], left[2], atol=1e-12)


def test_out_of_reach_policies(arm):
    shoulder, elbow, wrist = _posture(arm, [1.4, 0.0, 1.5])
    reach = sum(arm.lengths_m)
    target = shoulder + np.array([reach * 1.1, 0.0, 0.0])
    raising = CompositeModelSeeder(arm, config=SeedConfig(shoulder_lean_ratio=0.0,
                                                          out_of_reach='raise'))
    with pytest.raises(UnreachableTargetError, match='out_of_reach'):
        raising.seed(shoulder, elbow, wrist, target, 'R', duration_s=1.0)
    clamping = CompositeModelSeeder(arm, config=SeedConfig(shoulder_lean_ratio=0.0,
                                                           out_of_reach='clamp'))
    clamped = clamping.seed(shoulder, elbow, wrist, target, 'R', duration_s=1.0)
    assert clamped.target_shortfall_m == pytest.approx(reach * 0.12, abs=1e-9)
    assert np.linalg.norm(clamped.wrist_m[-1] - shoulder) == pytest.approx(0.98 * reach)
    # 'lean' without the fitted lean ratio: the shoulder moves just far enough.
    leaning = CompositeModelSeeder(arm, config=SeedConfig(shoulder_lean_ratio=0.0))
    leaned = leaning.seed(shoulder, elbow, wrist, target, 'R', duration_s=1.0)
    assert leaned.target_shortfall_m == 0.0
    np.testing.assert_allclose(leaned.wrist_m[-1], target, atol=1e-9)
    np.testing.assert_allclose(leaned.shoulder_end_m, shoulder + [0.12 * reach, 0.0, 0.0])
    np.testing.assert_allclose(leaned.shoulder_m[[0, -1]], [shoulder, leaned.shoulder_end_m])
    # The default: the fitted lean (0.23 of the wrist travel) already brings it in reach.
    default = CompositeModelSeeder(arm).seed(shoulder, elbow, wrist, target, 'R',
                                             duration_s=1.0)
    np.testing.assert_allclose(default.shoulder_end_m - shoulder, 0.23 * (target - wrist))
    np.testing.assert_allclose(default.wrist_m[-1], target, atol=1e-9)


def test_duration_sources_and_weight_models(arm, seeder):
    shoulder, elbow, wrist = _posture(arm, [1.4, 0.0, 1.5])
    target = _posture(arm, [1.6, 0.7, 0.9])[2]
    travel = np.linalg.norm(target - wrist)
    seed = seeder.seed(shoulder, elbow, wrist, target, 'R')
    assert seed.duration_source == 'model'
    assert seed.duration_s == pytest.approx(0.497 + 1.793 * travel)
    np.testing.assert_allclose(seed.alpha, [0.0, 0.02, 0.98, 0.0, 0.0])
    assert seed.promp.prior_duration_s_ == pytest.approx(seed.duration_s)
    assert seed.t_s[-1] == pytest.approx(seed.duration_s)

    previous = seeder.seed(shoulder, elbow, wrist, target, 'R', previous_durations_s=[0.8, 1.0])
    assert (previous.duration_source, previous.duration_s) == ('previous', pytest.approx(0.9))

    # A GPR on a few TC-dominated IOC results: alpha* is its mean at (q_s, q_e) (eq. 9).
    rng = np.random.default_rng(0)
    x = np.hstack([rng.normal([1.4, 0.0, 1.5], 0.1, (4, 3)),
                   rng.normal([1.6, 0.7, 0.9], 0.1, (4, 3))])
    alpha = rng.dirichlet([1, 1, 8, 1, 1], size=4)
    gpr = WeightGpr(optimize=False).fit(x, alpha)
    modelled = seeder.seed(shoulder, elbow, wrist, target, 'R', person_model=gpr,
                           duration_s=0.9)
    np.testing.assert_allclose(
        modelled.alpha, gpr.predict(posture_inputs(modelled.q_start_rad,
                                                   modelled.q_end_rad))[0])
    assert np.argmax(modelled.alpha) == 2
    np.testing.assert_allclose(modelled.wrist_m[-1], target, atol=1e-9)
    assert (modelled.weight_spread_m, modelled.prior_std_m) == (0.0, 0.03)
    # A person at version 0 predicts the population.
    person = PersonModel.new('p1', gpr, *arm.lengths_m)
    personal = seeder.seed(shoulder, elbow, wrist, target, 'R', person_model=person,
                           duration_s=0.9)
    np.testing.assert_allclose(personal.alpha, modelled.alpha, atol=1e-9)

    # The GPR's predictive spread, through the OCP, widens the prior (in quadrature).
    spreading = CompositeModelSeeder(arm, config=SeedConfig(spread_samples=4))
    spread = spreading.seed(shoulder, elbow, wrist, target, 'R', person_model=gpr,
                            duration_s=0.9)
    np.testing.assert_allclose(spread.positions_m, modelled.positions_m, atol=1e-6)
    assert 1e-4 < spread.weight_spread_m < 0.05
    assert spread.prior_std_m == pytest.approx(math.hypot(0.03, spread.weight_spread_m))
    assert spread.promp.prior_std_m == pytest.approx(spread.prior_std_m)


def test_bad_arguments_raise(arm, seeder):
    shoulder, elbow, wrist = _posture(arm, [1.4, 0.0, 1.5])
    with pytest.raises(SeedingError, match='shape'):
        seeder.seed(shoulder, elbow, wrist[:2], wrist, 'R')
    with pytest.raises(SeedingError, match='side'):
        seeder.seed(shoulder, elbow, wrist, wrist, 'up')
    with pytest.raises(SeedingError, match='duration_s'):
        seeder.seed(shoulder, elbow, wrist, wrist + 0.1, 'R', duration_s=-1.0)
    with pytest.raises(SeedingError, match='person_model'):
        seeder.seed(shoulder, elbow, wrist, wrist + 0.1, 'R', person_model=object())
    with pytest.raises(SeedingError, match='out_of_reach'):
        SeedConfig(out_of_reach='ignore')
    with pytest.raises(SeedingError, match='elbow_swivel'):
        SeedConfig(elbow_swivel='free')
    with pytest.raises(SeedingError, match='default_weights'):
        SeedConfig(default_weights=(1.0, 0.0))
    with pytest.raises(SeedingError, match='prior_std_m'):
        SeedConfig(prior_std_m=0.0)
    with pytest.raises(SeedingError, match='min_duration_s'):
        DurationModel(min_duration_s=2.0, max_duration_s=1.0)
    np.testing.assert_allclose(normalised_profile([-1.0, 0.0, 0.5, 1.0, 2.0]),
                               [0.0, 0.0, 0.5, 1.0, 1.0])


def test_least_motion_elbow_is_the_nearest_point_of_the_elbow_circle():
    # Each elbow is turned about its shoulder-wrist axis: lengths and wrist unchanged, and
    # the result is the point of that circle nearest the reference (checked against 20000
    # points of the circle).
    rng = np.random.default_rng(3)
    shoulder = rng.normal(0.0, 0.1, (20, 3))
    elbow = shoulder + rng.normal(0.0, 1.0, (20, 3))
    wrist = elbow + rng.normal(0.0, 1.0, (20, 3))
    reference = rng.normal(0.0, 1.0, 3)
    turned = least_motion_elbow(shoulder, elbow, wrist, reference)
    np.testing.assert_allclose(np.linalg.norm(turned - shoulder, axis=1),
                               np.linalg.norm(elbow - shoulder, axis=1), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(wrist - turned, axis=1),
                               np.linalg.norm(wrist - elbow, axis=1), rtol=1e-12)
    angles = np.linspace(-math.pi, math.pi, 20000)
    for s, e, w, t in zip(shoulder, elbow, wrist, turned):
        axis = (w - s) / np.linalg.norm(w - s)
        arm_ = e - s
        circle = (s + np.cos(angles)[:, None] * arm_
                  + np.sin(angles)[:, None] * np.cross(axis, arm_)
                  + (1.0 - np.cos(angles))[:, None] * axis * (axis @ arm_))
        best = np.min(np.linalg.norm(circle - reference, axis=1))
        assert np.linalg.norm(t - reference) <= best + 1e-9
        assert np.linalg.norm(t - reference) > best - 1e-4
    # The reference on the axis (no nearest point): the elbow stays, nothing NaN.
    on_axis = least_motion_elbow(shoulder[:1], elbow[:1], wrist[:1],
                                 0.5 * (shoulder[0] + wrist[0]))
    np.testing.assert_allclose(on_axis, elbow[:1], atol=1e-12)


# ---------------------------------------------------------------- real UE-ADL reaches

@pytest.fixture(scope='module')
def real_seeds():
    """{(subject, trial): (seed, observed reach (n, 9), minimum-jerk wrist (n, 3))}."""
    infos = load_subjects()
    out = {}
    for subject, name in REAL_TRIALS:
        info = infos[subject]
        trial = next(t for t in load_person(subject) if t.name == name)
        valid = trial.valid_mask
        t_s = trial.t_s[valid]
        joints = [trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]]
        first, last = reach_window(t_s, joints[2])
        side = trial.side
        params = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                               info.upper_arm_m[side], info.forearm_m[side])
        seeder = CompositeModelSeeder(params)
        duration = t_s[last] - t_s[first]
        start = [j[first] for j in joints]
        seed = seeder.seed(*start, joints[2][last], side, duration_s=duration)
        observed = np.hstack([j[first:last + 1] for j in joints])
        s = normalised_profile(np.linspace(0.0, 1.0, len(observed)))[:, None]
        min_jerk = joints[2][first] + s * (joints[2][last] - joints[2][first])
        out[(subject, name)] = (seed, observed, min_jerk)
    return out


def test_real_seed_starts_at_the_observation_and_ends_at_the_target(real_seeds):
    for seed, observed, _ in real_seeds.values():
        mean = seed.promp.mean_trajectory(np.linspace(0.0, 1.0, 50))
        # Seed itself exact; the K = 10 ProMP mean within 1 cm of the target (measured
        # <= 0.1 mm).
        np.testing.assert_allclose(seed.positions_m[0], observed[0], atol=1e-9)
        np.testing.assert_allclose(seed.wrist_m[-1], observed[-1, 6:9], atol=1e-9)
        assert np.linalg.norm(mean[-1, 6:9] - observed[-1, 6:9]) < 0.01
        assert np.linalg.norm(mean[0] - observed[0]) < 0.01
        assert np.all(np.isfinite(seed.promp.cov_blocks(np.linspace(0, 1, 5))))


def test_real_seed_is_close_to_the_observed_reach_and_to_minimum_jerk(real_seeds):
    for key, (seed, observed, min_jerk) in real_seeds.items():
        mean = seed.promp.mean_trajectory(np.linspace(0.0, 1.0, len(observed)))
        seed_dtw = averaged_dtw(mean[:, 6:9], observed[:, 6:9])
        min_jerk_dtw = averaged_dtw(min_jerk, observed[:, 6:9])
        assert seed_dtw < SEED_DTW_BOUND_M, key
        assert seed_dtw / min_jerk_dtw <= MIN_JERK_RATIO_BOUND, key


def test_real_seed_elbow_keeps_its_swivel_nearer_than_the_model_elbow(real_seeds):
    # elbow_swivel='least_motion' against the model's own elbow, on the same trials:
    # averaged DTW of the seed's elbow mean to the observed elbow (ELBOW_DTW_BOUND_M).
    infos = load_subjects()
    for (subject, name), (seed, observed, _) in real_seeds.items():
        info = infos[subject]
        side = name[1]
        params = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                               info.upper_arm_m[side], info.forearm_m[side])
        model = CompositeModelSeeder(params, config=SeedConfig(elbow_swivel='model'))
        start = observed[0].reshape(3, 3)
        other = model.seed(*start, observed[-1, 6:9], side, duration_s=seed.duration_s)
        np.testing.assert_allclose(other.wrist_m, seed.wrist_m, atol=1e-12)
        phases = np.linspace(0.0, 1.0, len(observed))
        ours = averaged_dtw(seed.promp.mean_trajectory(phases)[:, 3:6], observed[:, 3:6])
        theirs = averaged_dtw(other.promp.mean_trajectory(phases)[:, 3:6], observed[:, 3:6])
        assert ours < ELBOW_DTW_BOUND_M, (subject, name, ours)
        assert ours < theirs, (subject, name, ours, theirs)


def test_real_seed_prior_is_tight_at_the_known_target_only(real_seeds):
    # SeedConfig.target_std_m (1 cm): the wrist's prior std at the end is about 1 cm, the
    # rest of the prior (and the elbow's end) keeps prior_std_m (3 cm).
    for seed, _, _ in real_seeds.values():
        std = np.sqrt(seed.promp.var_trajectory(np.array([0.0, 0.5, 1.0])))
        assert np.all(std[2, 6:9] < 0.012), std[2]
        assert np.all(std[2, 3:6] > 0.024) and np.all(std[1] > 0.024)
        assert seed.promp.end_dims == (6, 7, 8)
    with pytest.raises(SeedingError, match='target_std_m'):
        SeedConfig(target_std_m=-0.01)
