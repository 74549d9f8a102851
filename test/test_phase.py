"""Tests of the online phase and duration estimator (hybrid_predictor.phase)."""

import numpy as np
import pytest
from reference_phase import ReferencePhaseEstimator

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.marginal import observed_marginal
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP
from reach_eval.ue_adl import default_dataset_root, load_person

RATE_HZ = 100.0


def minimum_jerk(phases):
    """Minimum-jerk position profile 0 -> 1 over phase."""
    z = np.clip(phases, 0.0, 1.0)
    return 10 * z ** 3 - 15 * z ** 4 + 6 * z ** 5


def reach(duration_s, start_m, end_m, rng, noise_m=0.001):
    """Sample a reach of 6 coordinates at 100 Hz from onset (t = 0) to end."""
    times = np.arange(0.0, duration_s + 1e-9, 1.0 / RATE_HZ)
    profile = minimum_jerk(times / times[-1])[:, None]
    positions = start_m + (end_m - start_m) * profile
    return times, positions + noise_m * rng.normal(size=positions.shape)


START = np.array([0.0, -0.25, 0.0, 0.2, -0.25, 0.03])
END = np.array([0.1, -0.25, 0.1, 0.45, -0.25, 0.12])


@pytest.fixture(scope='module')
def synthetic_promp():
    rng = np.random.default_rng(0)
    demos = [reach(d, START + 0.005 * rng.normal(size=6), END + 0.005 * rng.normal(size=6),
                   rng) for d in (0.8, 0.9, 1.0, 1.1, 1.2)]
    return ProMP(6).fit([t for t, _ in demos], [y for _, y in demos])


def test_duration_is_found_on_time_scaled_synthetic_reaches(synthetic_promp):
    rng = np.random.default_rng(1)
    times, positions = reach(1.15, START, END, rng)
    onset = 12.0  # the caller's clock
    # The noise here is independent per sample, as the likelihood assumes: no tempering.
    estimator = PhaseEstimator(synthetic_promp, onset, evidence_weight=1.0)
    half = int(0.5 * times.size)
    estimator.add_samples(onset + times[:half], positions[:half])
    estimate = estimator.estimate()
    grid_step = np.diff(estimator.durations_s)[0]
    assert abs(estimate.duration_mean_s - 1.15) < grid_step
    assert estimate.phase_mean == pytest.approx(times[half - 1] / estimate.duration_mean_s)
    assert estimate.remaining_s == pytest.approx(estimate.duration_mean_s - times[half - 1])
    np.testing.assert_allclose(estimate.posterior.sum(), 1.0)
    # The prior alone says 1.0 s: the data moved the estimate.
    assert synthetic_promp.duration_mean_s_ == pytest.approx(1.0)


def test_incremental_statistics_equal_the_batch_likelihood(synthetic_promp):
    rng = np.random.default_rng(2)
    times, positions = reach(0.95, START, END, rng)
    n = 30
    one_by_one = PhaseEstimator(synthetic_promp, 0.0, n_candidates=5)
    for t, y in zip(times[:n], positions[:n]):
        one_by_one.add_sample(t, y)
    batch = PhaseEstimator(synthetic_promp, 0.0, n_candidates=5)
    batch.add_samples(times[:n], positions[:n])
    a, b = one_by_one.estimate(), batch.estimate()
    np.testing.assert_allclose(a.log_likelihood, b.log_likelihood, rtol=1e-10)
    for duration, log_lik in zip(a.durations_s, a.log_likelihood):
        direct = synthetic_promp.log_marginal_likelihood(times[:n] / duration, positions[:n])
        assert log_lik == pytest.approx(direct, rel=1e-9)


def test_prediction_is_the_conditioned_promp_rolled_out_to_the_end(synthetic_promp):
    rng = np.random.default_rng(3)
    times, positions = reach(1.0, START, END, rng)
    estimator = PhaseEstimator(synthetic_promp, 0.0, dims=[3, 4, 5], minimum_jerk_kappa=0.0)
    n = 35
    estimator.add_samples(times[:n], positions[:n, 3:])
    prediction = estimator.predict(n_steps=40)
    duration = prediction.duration_s
    assert prediction.times_s.shape == (40,)
    assert prediction.times_s[0] > times[n - 1] and np.all(np.diff(prediction.times_s) > 0)
    assert prediction.times_s[-1] == pytest.approx(duration)
    reference = synthetic_promp.condition_position(times[:n] / duration, positions[:n, 3:],
                                                   dims=[3, 4, 5])
    np.testing.assert_allclose(prediction.mean_m, reference.mean_trajectory(prediction.phases),
                               atol=1e-9)
    np.testing.assert_allclose(prediction.cov_blocks_m2, reference.cov_blocks(prediction.phases),
                               atol=1e-12)
    assert prediction.cov_blocks_m2.shape == (40, 2, 3, 3)
    assert np.all(np.linalg.eigvalsh(prediction.cov_blocks_m2) > 0.0)


def test_mixture_prediction_matches_per_candidate_conditioning(synthetic_promp):
    rng = np.random.default_rng(5)
    times, positions = reach(1.05, START, END, rng)
    estimator = PhaseEstimator(synthetic_promp, 0.0, n_candidates=7, minimum_jerk_kappa=0.0)
    n = 25
    estimator.add_samples(times[:n], positions[:n])
    estimate = estimator.estimate()
    prediction = estimator.predict(n_steps=20, mixture=True, min_weight=0.0)
    assert prediction.duration_s == pytest.approx(estimate.duration_mean_s)
    mean = np.zeros((20, 6))
    second = np.zeros((20, 6, 6))
    for duration, weight in zip(estimate.durations_s, estimate.posterior):
        member = synthetic_promp.condition_position(times[:n] / duration, positions[:n])
        phases = np.minimum(prediction.times_s / duration, 1.0)
        member_mean = member.mean_trajectory(phases)
        mean += weight * member_mean
        joint = member.cov_trajectory(phases).reshape(20, 6, 20, 6)
        second += weight * (np.einsum('tdte->tde', joint)
                            + member_mean[:, :, None] * member_mean[:, None, :])
    np.testing.assert_allclose(prediction.mean_m, mean, atol=1e-9)
    cov = second - mean[:, :, None] * mean[:, None, :]
    np.testing.assert_allclose(prediction.cov_blocks_m2[:, 1], cov[:, 3:, 3:], atol=1e-12)
    assert np.count_nonzero(estimate.posterior > 1e-3) >= 2  # a real mixture was tested


def test_prediction_after_the_predicted_end_stays_at_the_end(synthetic_promp):
    rng = np.random.default_rng(4)
    times, positions = reach(1.2, START, END, rng)
    estimator = PhaseEstimator(synthetic_promp, 0.0, span_sd=0.5)
    estimator.add_samples(times, positions)
    estimate = estimator.estimate()
    prediction = estimator.predict(n_steps=5)
    assert estimate.phase_map == 1.0
    assert np.all(np.diff(prediction.times_s) > 0) and prediction.times_s[0] > times[-1]
    np.testing.assert_array_equal(prediction.phases, 1.0)


def test_estimator_validation(synthetic_promp):
    with pytest.raises(PhaseEstimationError, match='expected a fitted ProMP'):
        PhaseEstimator(ProMP(6), 0.0)
    with pytest.raises(PhaseEstimationError, match=r'evidence_weight: expected a value in'):
        PhaseEstimator(synthetic_promp, 0.0, evidence_weight=2.0)
    estimator = PhaseEstimator(synthetic_promp, 0.0)
    with pytest.raises(PhaseEstimationError, match='expected at least one sample'):
        estimator.estimate()
    with pytest.raises(PhaseEstimationError, match=r'expected shape \(6,\), got \(3,\)'):
        estimator.add_sample(0.1, [0.0, 0.0, 0.0])
    estimator.add_sample(0.2, START)
    with pytest.raises(PhaseEstimationError, match='expected non-decreasing times'):
        estimator.add_sample(0.1, START)


# ---------------------------------------------------------------- real data (UE-ADL)

def onset_offset_index(wrist_m, t_s, threshold_m_s=0.05, min_run=10):
    """Movement onset/offset as in the dataset README (the caller's segmentation).

    First/last frame of wrist speed > 0.05 m/s, speed from a centred 5-frame moving
    average of the wrist position, runs of >= 10 frames.
    """
    kernel = np.ones(5) / 5.0
    smooth = np.stack([np.convolve(wrist_m[:, i], kernel, mode='same') for i in range(3)], 1)
    speed = np.linalg.norm(np.gradient(smooth, t_s, axis=0), axis=1)
    above = np.concatenate([[False], speed > threshold_m_s, [False]])
    edges = np.flatnonzero(np.diff(above.astype(int)))
    runs = [(a, b - 1) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_run]
    return runs[0][0], runs[-1][1]


@pytest.fixture(scope='module')
def adl003_forward_right():
    trials = [t for t in load_person('ADL003', default_dataset_root(), tasks=['F'], sides=['R'])]
    movements = []
    for trial in trials:
        first, last = onset_offset_index(trial.wrist_m, trial.t_s)
        joints = np.hstack([trial.elbow_m, trial.wrist_m])
        movements.append((trial.t_s[first:last + 1], joints[first:last + 1]))
    return trials, movements


def test_segmentation_helper_matches_the_dataset_readme(adl003_forward_right):
    trials, movements = adl003_forward_right
    # README per-trial table, ADL003 FR1..FR5: onset and offset in s.
    readme = [(0.62, 1.64), (0.49, 1.39), (0.62, 1.51), (0.64, 1.58), (0.48, 1.31)]
    assert [t.index for t in trials] == [1, 2, 3, 4, 5]
    for (times, _), (onset, offset) in zip(movements, readme):
        assert times[0] == pytest.approx(onset) and times[-1] == pytest.approx(offset)


@pytest.mark.parametrize('test_k', [5, 1, 2, 3, 4])
def test_real_trial_remaining_duration_and_wrist_path(adl003_forward_right, test_k):
    """ADL003 FR: ProMP of the other four repetitions, movement k observed for 30%.

    The brief's case is k = 5 with a ProMP of k = 1..4; the others are leave-one-out.
    Measured remaining-duration errors (s) for k = 5, 1, 2, 3, 4: +0.117, -0.118, +0.020,
    +0.045, -0.025; wrist RMSE ProMP / constant velocity (mm): 5.8 / 61.7, 10.0 / 101.9,
    4.3 / 63.7, 5.1 / 61.4, 7.9 / 70.3.

    Tolerance of the remaining duration: 0.15 s, about 2.5 standard deviations of this
    person's FR durations (0.83-1.02 s, sd 0.07 s over k = 1..5). k = 5 lasts 0.83 s,
    shorter than the other four, while its first 30% progresses like the others (0.29 of its
    path after 0.3 s against 0.27-0.34): it is short because of a quicker approach to the
    target in the slow tail below the 0.05 m/s offset threshold, which a 30% prefix cannot
    show. Such an end-time error costs little in position: the wrist moves about 1 cm in
    that time (checked below). Over all 160 leave-one-out cases of the dataset the tempered
    posterior covers the true duration within 2 sd in 93% of the cases.
    """
    _, movements = adl003_forward_right
    train = [m for k, m in enumerate(movements, start=1) if k != test_k]
    promp = ProMP(6).fit([t for t, _ in train], [y for _, y in train])
    times, joints = movements[test_k - 1]
    onset, duration = times[0], times[-1] - times[0]
    n_seen = int(round(0.3 * duration * RATE_HZ)) + 1
    # Tempered evidence (0.1: one independent sample per 10) and the ProMP alone.
    estimator = PhaseEstimator(promp, onset, n_candidates=15, evidence_weight=0.1,
                               minimum_jerk_kappa=0.0)
    for t, y in zip(times[:n_seen], joints[:n_seen]):
        estimator.add_sample(t, y)
    estimate = estimator.estimate()
    elapsed = times[n_seen - 1] - onset
    true_remaining = duration - elapsed
    error_s = estimate.remaining_s - true_remaining
    assert abs(error_s) < 0.15
    assert abs(estimate.duration_mean_s - duration) < 2.0 * estimate.duration_std_s + 0.05
    tail = joints[times >= times[-1] - abs(error_s), 3:]
    assert np.linalg.norm(tail[-1] - tail[0]) < 0.015  # measured 12 mm

    # Remaining wrist path, time-aligned with the recorded samples.
    prediction = estimator.predict()
    future = times[n_seen:] - onset
    predicted = prediction.conditioned.mean_trajectory(np.minimum(future / prediction.duration_s,
                                                                  1.0))[:, 3:]
    actual = joints[n_seen:, 3:]
    rmse_promp = np.sqrt(np.mean(np.sum((predicted - actual) ** 2, axis=1)))
    # Constant-velocity extrapolation from the last 50 ms.
    velocity = (joints[n_seen - 1, 3:] - joints[n_seen - 6, 3:]) / 0.05
    extrapolated = joints[n_seen - 1, 3:] + velocity * (future - elapsed)[:, None]
    rmse_cv = np.sqrt(np.mean(np.sum((extrapolated - actual) ** 2, axis=1)))
    assert rmse_promp < 0.25 * rmse_cv
    assert rmse_promp < 0.015


def test_minimum_jerk_completion_weight_and_exactness():
    # A bare seed (no demonstration) that is wrong in shape but right at the end: with
    # kappa > 0 the completion takes over (beta = 1), and on a true minimum-jerk reach
    # it continues from the observed state to the seed's end.
    rng = np.random.default_rng(4)
    times, truth = reach(1.0, START, END, rng, noise_m=0.0)
    line = START + (END - START) * np.linspace(0.0, 1.0, 101)[:, None]  # constant speed
    seed = ProMP.from_seed(line, 1.0, prior_std_m=0.03, end_std_m=0.002)
    cut = 30
    errors = {}
    for kappa in (0.0, 1.0):
        estimator = PhaseEstimator(seed, 0.0, minimum_jerk_kappa=kappa, minimum_jerk_rise=0.0)
        estimator.add_samples(times[:cut + 1], truth[:cut + 1])
        prediction = estimator.predict(50)
        expected = np.interp(prediction.times_s, times, np.arange(times.size))
        observed = np.stack([np.interp(expected, np.arange(times.size), truth[:, d])
                             for d in range(6)], axis=1)
        errors[kappa] = float(np.max(np.abs(prediction.mean_m - observed)))
        assert prediction.minimum_jerk_weight == kappa
    assert errors[1.0] < 0.5 * errors[0.0]
    # beta = kappa / (kappa + n): one demonstration halves it.
    learned = seed.update(times, truth)
    estimator = PhaseEstimator(learned, 0.0, minimum_jerk_rise=0.0)
    estimator.add_samples(times[:cut + 1], truth[:cut + 1])
    prediction = estimator.predict(20)
    assert prediction.minimum_jerk_weight == pytest.approx(0.5)
    plain = PhaseEstimator(learned, 0.0, minimum_jerk_kappa=0.0)
    plain.add_samples(times[:cut + 1], truth[:cut + 1])
    base = plain.predict(20)
    # The mixture's covariance is never smaller than the ProMP's.
    assert np.all(np.linalg.eigvalsh(prediction.cov_blocks_m2 - base.cov_blocks_m2) > -1e-12)
    with pytest.raises(PhaseEstimationError, match='minimum_jerk_kappa'):
        PhaseEstimator(learned, 0.0, minimum_jerk_kappa=-1.0)


def test_minimum_jerk_weight_rises_with_the_phase():
    """beta_0 + (1 - beta_0) phi^r: beta_0 at the onset, 1 at the end, constant for r = 0."""
    rng = np.random.default_rng(5)
    times, truth = reach(1.0, START, END, rng, noise_m=0.0)
    line = START + (END - START) * np.linspace(0.0, 1.0, 101)[:, None]
    learned = ProMP.from_seed(line, 1.0, prior_std_m=0.03).update(times, truth)
    rising = PhaseEstimator(learned, 0.0, minimum_jerk_kappa=1.0, minimum_jerk_rise=2.0)
    flat = PhaseEstimator(learned, 0.0, minimum_jerk_rise=0.0)
    phases = np.linspace(0.0, 1.0, 11)
    weights = [rising.minimum_jerk_weight(p) for p in phases]
    np.testing.assert_allclose(weights, 0.5 + 0.5 * phases ** 2, rtol=0, atol=1e-15)
    assert rising.minimum_jerk_weight(1.7) == 1.0 and rising.minimum_jerk_weight(-1.0) == 0.5
    assert {flat.minimum_jerk_weight(p) for p in phases} == {0.5}
    assert PhaseEstimator(learned, 0.0, minimum_jerk_kappa=0.0).minimum_jerk_weight(0.5) == 0.0
    # A prediction reports the weight at the phase of its newest sample under its duration.
    cut = 60
    for estimator in (rising, flat):
        estimator.add_samples(times[:cut + 1], truth[:cut + 1])
    prediction = rising.predict(20)
    phase = times[cut] / prediction.duration_s
    assert prediction.minimum_jerk_weight == pytest.approx(0.5 + 0.5 * phase ** 2, abs=1e-12)
    assert flat.predict(20).minimum_jerk_weight == 0.5
    # Later in the reach the completion from the observed state counts for more.
    assert prediction.minimum_jerk_weight > 0.6   # 0.68 at phase 0.6
    with pytest.raises(PhaseEstimationError, match='minimum_jerk_rise'):
        PhaseEstimator(learned, 0.0, minimum_jerk_rise=float('nan'))


ELBOW_WRIST = [3, 4, 5, 6, 7, 8]


@pytest.mark.parametrize('dims', [None, ELBOW_WRIST, [6, 7, 8, 0, 1, 2]])
def test_estimator_matches_the_reference(promp, reaches, dims):
    """Same likelihoods, posterior and 9-D conditioned weights for any observed dims."""
    t, x = reaches[2]
    x = x if dims is None else x[:, dims]
    options = dict(dims=dims, n_candidates=9, evidence_weight=0.1, minimum_jerk_kappa=0.0)
    slow = ReferencePhaseEstimator(promp, 0.0, **options)
    fast = PhaseEstimator(promp, 0.0, **options)
    slow.add_samples(t[:5], x[:5])
    fast.add_samples(t[:5], x[:5])
    for i in range(5, t.size // 2):
        slow.add_sample(t[i], x[i])
        fast.add_sample(t[i], x[i])
        if i % 15:
            continue
        a, b = slow.estimate(), fast.estimate()
        np.testing.assert_allclose(b.log_likelihood, a.log_likelihood, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b.posterior, a.posterior, rtol=1e-9, atol=1e-12)
        assert b.duration_map_s == a.duration_map_s and b.n_samples == a.n_samples
        conditioned, duration = fast.map_conditioned()
        reference = slow.predict(1).conditioned
        assert duration == a.duration_map_s
        np.testing.assert_allclose(conditioned.weight_mean_, reference.weight_mean_,
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(conditioned.weight_cov_, reference.weight_cov_,
                                   rtol=0, atol=1e-12)
        assert conditioned.weight_mean_.shape == (promp.n_weights,)
    # predict() (roll-out and the mixture over candidates) goes through the same pieces.
    for mixture in (False, True):
        a, b = slow.predict(30, mixture=mixture), fast.predict(30, mixture=mixture)
        np.testing.assert_allclose(b.mean_m, a.mean_m, rtol=0, atol=1e-10)
        np.testing.assert_allclose(b.cov_blocks_m2, a.cov_blocks_m2, rtol=0, atol=1e-12)


def test_marginal_conditioning_is_the_batch_conditioning_on_elbow_and_wrist(promp, reaches):
    """The 60-D posterior plus the shoulder regression is eq. 11 on 6 of the 9 coordinates."""
    t, x = reaches[2]
    half = t.size // 2
    fast = PhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=9)
    fast.add_samples(t[:half], x[:half, ELBOW_WRIST])
    conditioned, duration = fast.map_conditioned()
    batch = promp.condition_position(t[:half] / duration, x[:half, ELBOW_WRIST],
                                     dims=ELBOW_WRIST)
    np.testing.assert_allclose(conditioned.weight_mean_, batch.weight_mean_, rtol=0, atol=1e-9)
    np.testing.assert_allclose(conditioned.weight_cov_, batch.weight_cov_, rtol=0, atol=1e-12)
    # The unobserved shoulder comes from the regression on the elbow and wrist weights
    # (learned from two reaches here): it stays within 2 cm of the real shoulder over the
    # prefix (1.25 cm; the prior mean 0.84 cm), as close as the observed wrist (1.16 cm).
    mean = conditioned.mean_trajectory(t[:half] / duration)
    assert np.linalg.norm(mean[:, :3] - x[:half, :3], axis=1).max() < 0.02
    assert np.linalg.norm(mean[:, 6:] - x[:half, 6:], axis=1).max() < 0.02


def test_observed_marginal_is_cached_per_model_and_refreshed_by_a_refit(promp, reaches):
    first = observed_marginal(promp, ELBOW_WRIST)
    assert observed_marginal(promp, ELBOW_WRIST) is first
    cov = promp.weight_cov_[np.ix_(first.obs_index, first.obs_index)]
    np.testing.assert_allclose(first.precision @ cov, np.eye(cov.shape[0]), atol=1e-8)
    updated = promp.update(*reaches[2])
    other = observed_marginal(updated, ELBOW_WRIST)
    assert other is not first and not np.allclose(other.obs_mean, first.obs_mean)
    assert observed_marginal(promp, ELBOW_WRIST) is first


@pytest.mark.parametrize('dims', [None, ELBOW_WRIST])
def test_minimum_jerk_completion_matches_the_reference(promp, reaches, dims):
    """The per-sample add keeps the completion's recent state as add_samples does."""
    t, x = reaches[2]
    x = x if dims is None else x[:, dims]
    options = dict(dims=dims, n_candidates=9, minimum_jerk_kappa=1.0, minimum_jerk_rise=0.0)
    slow = ReferencePhaseEstimator(promp, 0.0, **options)
    batch, fast = PhaseEstimator(promp, 0.0, **options), PhaseEstimator(promp, 0.0, **options)
    half = t.size // 3
    slow.add_samples(t[:half], x[:half])
    batch.add_samples(t[:half], x[:half])
    for i in range(half):
        fast.add_sample(t[i], x[i])
    for got, want in zip(fast.recent_samples, batch.recent_samples):
        np.testing.assert_array_equal(got, want)
    conditioned, duration = fast.map_conditioned()
    times = np.linspace(t[half - 1] + 0.01, duration, 20)
    mean, blocks = conditioned.rollout(times / duration)
    a = slow.complete_minimum_jerk(times, mean, blocks, conditioned, duration)
    b = fast.complete_minimum_jerk(times, mean, blocks, conditioned, duration)
    assert a[2] == b[2] == 1.0 / (1.0 + promp.n_demos_)
    np.testing.assert_allclose(b[0], a[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[1], a[1], rtol=1e-10, atol=1e-15)
    assert not np.allclose(b[0], mean)   # the completion moved the mean


def test_add_sample_to_each_is_each_estimators_add_sample(promp, reaches):
    """Batched over estimators of other grids, onsets and completion settings: same state.

    (add_samples_to_each for a backlog, add_sample_to_each for one sample.)

    One estimator observes other coordinates (added on its own); those holding the same
    recent samples share them afterwards.
    """
    t, x = reaches[2]
    other = promp.update(*reaches[0])
    settings = [(promp, 0.0, ELBOW_WRIST, 9, 1.0), (other, 0.0, ELBOW_WRIST, 5, 1.0),
                (promp, -0.02, ELBOW_WRIST, 9, 0.0), (other, 0.0, [0, 1, 2, 6, 7, 8], 7, 1.0)]

    def make():
        return [PhaseEstimator(m, onset, dims=dims, n_candidates=n, minimum_jerk_kappa=k)
                for m, onset, dims, n, k in settings]

    batched, alone = make(), make()
    # A backlog first (as at a movement's first prediction), then sample by sample.
    PhaseEstimator.add_samples_to_each(batched[:3], t[:12], x[:12][:, ELBOW_WRIST])
    PhaseEstimator.add_samples_to_each(batched[3:], t[:12], x[:12][:, [0, 1, 2, 6, 7, 8]])
    for estimator in alone[:3]:
        estimator.add_samples(t[:12], x[:12][:, ELBOW_WRIST])
    alone[3].add_samples(t[:12], x[:12][:, [0, 1, 2, 6, 7, 8]])
    for a, b in zip(batched, alone):
        np.testing.assert_array_equal(a.estimate().log_likelihood, b.estimate().log_likelihood)
        np.testing.assert_array_equal(a.recent_samples[1], b.recent_samples[1])
    assert batched[0].recent_samples[0] is batched[1].recent_samples[0]
    for i in range(12, 40):
        PhaseEstimator.add_sample_to_each(batched[:3], t[i], x[i, ELBOW_WRIST])
        PhaseEstimator.add_sample_to_each(batched[3:], t[i], x[i, [0, 1, 2, 6, 7, 8]])
        for estimator in alone[:3]:
            estimator.add_sample(t[i], x[i, ELBOW_WRIST])
        alone[3].add_sample(t[i], x[i, [0, 1, 2, 6, 7, 8]])
    for a, b in zip(batched, alone):
        for got, want in zip(a.recent_samples, b.recent_samples):
            np.testing.assert_array_equal(got, want)
        assert (a.n_samples, a.elapsed_s) == (b.n_samples, b.elapsed_s)
        np.testing.assert_array_equal(a.estimate().log_likelihood, b.estimate().log_likelihood)
        np.testing.assert_array_equal(a.map_conditioned()[0].weight_cov_,
                                      b.map_conditioned()[0].weight_cov_)
    assert batched[0].recent_samples[0] is batched[1].recent_samples[0]   # shared, built once
    assert batched[2].recent_samples[0].size == 0   # no completion, no recent samples
    # Bad samples are refused before any estimator changes.
    mixed = [alone[0], alone[1]]
    with pytest.raises(PhaseEstimationError, match='non-decreasing'):
        PhaseEstimator.add_sample_to_each(mixed, t[5], x[5, ELBOW_WRIST])
    with pytest.raises(PhaseEstimationError, match='expected shape'):
        PhaseEstimator.add_sample_to_each(mixed, t[41], x[41])
    with pytest.raises(PhaseEstimationError, match='finite'):
        PhaseEstimator.add_sample_to_each(mixed, float('nan'), x[41, ELBOW_WRIST])
    with pytest.raises(PhaseEstimationError, match='non-decreasing'):
        PhaseEstimator.add_samples_to_each(mixed, t[41:39:-1], x[41:39:-1][:, ELBOW_WRIST])
    with pytest.raises(PhaseEstimationError, match='expected shape'):
        PhaseEstimator.add_samples_to_each(mixed, t[41:43], x[41:43])
    assert mixed[0].n_samples == mixed[1].n_samples == 40   # nothing half-added


def test_estimator_rejects_bad_samples(promp):
    fast = PhaseEstimator(promp, 0.0)
    fast.add_sample(0.5, np.zeros(9))
    with pytest.raises(PhaseEstimationError, match='non-decreasing'):
        fast.add_sample(0.4, np.zeros(9))
    with pytest.raises(PhaseEstimationError, match='NaN or Inf'):
        fast.add_sample(0.6, np.full(9, np.nan))
    with pytest.raises(PhaseEstimationError, match=r'shape \(9,\)'):
        fast.add_sample(0.6, np.zeros(3))


def test_log_likelihoods_of_several_means_are_their_estimators(promp, reaches):
    """One factorisation per candidate gives each mean's prefix likelihood (same cov)."""
    t, x = reaches[2]
    x = x[:, ELBOW_WRIST]
    rng = np.random.default_rng(3)
    others = [promp.with_weight_distribution(
        promp.weight_mean_ + 0.02 * rng.standard_normal(promp.n_weights), promp.weight_cov_)
        for _ in range(2)]
    shared = PhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=7)
    own = [PhaseEstimator(m, 0.0, dims=ELBOW_WRIST, n_candidates=7)
           for m in [promp] + others]
    n = t.size // 3
    for estimator in [shared] + own:
        estimator.add_samples(t[:n], x[:n])
    obs = observed_marginal(promp, ELBOW_WRIST).obs_index
    means = np.stack([m.weight_mean_[obs] for m in [promp] + others])
    result = shared.log_likelihoods(means)
    assert result.shape == (3, 7)
    for row, estimator in zip(result, own):
        np.testing.assert_allclose(row, estimator.estimate().log_likelihood, rtol=1e-10)
    with pytest.raises(PhaseEstimationError, match='at least one sample'):
        PhaseEstimator(promp, 0.0, dims=ELBOW_WRIST).log_likelihoods(means)


def test_map_climb_finds_the_grid_map_and_evaluates_all_after_a_catch_up(promp, reaches):
    """Between full evaluations the MAP is climbed to from the previous one (fewer potrf).

    On a real reach the climb's duration and conditioned weights are the full grid's on
    every sample; after several samples at once (a pruned target catching up) and on
    schedule, every candidate is evaluated again.
    """
    t, x = reaches[2]
    x = x[:, ELBOW_WRIST]
    full = PhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=9,
                          minimum_jerk_kappa=1.0)
    climbing = PhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=9,
                              minimum_jerk_kappa=1.0, map_full_every=10)
    factored = []
    original = climbing._factor
    climbing._factor = lambda info, candidates=None: (
        factored.append(9 if candidates is None else len(candidates))
        or original(info, candidates))
    for i in range(5, t.size - 6, 2):
        for estimator in (full, climbing):
            estimator.add_sample(t[i], x[i])
        expected, expected_s = full.map_conditioned()
        got, got_s = climbing.map_conditioned()
        assert got_s == expected_s
        np.testing.assert_allclose(got.weight_mean_, expected.weight_mean_, atol=1e-12)
        np.testing.assert_allclose(got.weight_cov_, expected.weight_cov_, atol=1e-15)
    # Every 10th sample is full (9 candidates), the others 3 to 5 (the first climbs from
    # the prior's mode).
    assert factored[0] < 9 and factored.count(9) <= len(factored) // 10 + 2
    assert sum(factored) < 0.5 * 9 * len(factored)
    factored.clear()
    climbing.add_samples(t[-3:], x[-3:])
    climbing.map_conditioned()
    assert factored == [9]
    with pytest.raises(PhaseEstimationError, match='map_full_every'):
        PhaseEstimator(promp, 0.0, map_full_every=0)


def test_restarted_estimator_is_a_new_one_and_leaves_its_template_alone(promp, reaches):
    """``restarted(onset)`` gives what the constructor would, and shares no statistics.

    The pipeline keeps one sample-free estimator per model and restarts it at every onset:
    a restarted copy of an estimator that has already seen a movement must predict like a
    new one (same MAP duration, conditioned weights and completion), and the samples added
    to one copy must not reach the template or another copy.
    """
    t, x = reaches[2]
    x = x[:, ELBOW_WRIST]
    onset = 12.5
    kwargs = dict(dims=ELBOW_WRIST, n_candidates=9, minimum_jerk_kappa=1.0,
                  map_full_every=10)
    template = PhaseEstimator(promp, 0.0, **kwargs)
    used = template.restarted(3.0)
    used.add_samples(3.0 + t[:40], x[:40])
    used.map_conditioned()
    for source in (template, used):
        restarted = source.restarted(onset)
        new = PhaseEstimator(promp, onset, **kwargs)
        assert restarted.n_samples == 0 and restarted.onset_time_s == onset
        for i in range(0, t.size - 5, 3):
            for estimator in (restarted, new):
                estimator.add_sample(onset + t[i], x[i])
            got, got_s = restarted.map_conditioned()
            expected, expected_s = new.map_conditioned()
            assert got_s == expected_s
            np.testing.assert_array_equal(got.weight_mean_, expected.weight_mean_)
            np.testing.assert_array_equal(got.weight_cov_, expected.weight_cov_)
        times = onset + np.linspace(t[i] + 0.01, t[-1], 20)
        mean, blocks = got.rollout(np.minimum((times - onset) / got_s, 1.0))
        np.testing.assert_array_equal(
            restarted.complete_minimum_jerk(times - onset, mean, blocks, got, got_s)[0],
            new.complete_minimum_jerk(times - onset, mean, blocks, expected, expected_s)[0])
    # The template's statistics are its own: it still estimates as a new estimator.
    fresh = PhaseEstimator(promp, 0.0, **kwargs)
    for estimator in (template, fresh):
        estimator.add_samples(t[:20], x[:20])
    np.testing.assert_array_equal(template.estimate().log_likelihood,
                                  fresh.estimate().log_likelihood)
    assert used.n_samples == 40
    with pytest.raises(PhaseEstimationError, match='onset_time_s'):
        template.restarted(float('nan'))
