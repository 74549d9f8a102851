"""Tests of the online phase and duration estimator (hybrid_predictor.phase)."""

import numpy as np
import pytest
from scipy.stats import chi2

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.phase import CovarianceCalibrator, PhaseEstimator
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
    estimator = PhaseEstimator(synthetic_promp, 0.0, dims=[3, 4, 5])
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
    estimator = PhaseEstimator(synthetic_promp, 0.0, n_candidates=7)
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
    with pytest.raises(PhaseEstimationError, match=r'expected shape \(1, 6\), got \(1, 3\)'):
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
    estimator = PhaseEstimator(promp, onset)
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
        estimator = PhaseEstimator(seed, 0.0, minimum_jerk_kappa=kappa, evidence_weight=1.0)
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
    estimator = PhaseEstimator(learned, 0.0, minimum_jerk_kappa=1.0)
    estimator.add_samples(times[:cut + 1], truth[:cut + 1])
    prediction = estimator.predict(20)
    assert prediction.minimum_jerk_weight == pytest.approx(0.5)
    plain = PhaseEstimator(learned, 0.0)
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
    flat = PhaseEstimator(learned, 0.0, minimum_jerk_kappa=1.0)
    phases = np.linspace(0.0, 1.0, 11)
    weights = [rising.minimum_jerk_weight(p) for p in phases]
    np.testing.assert_allclose(weights, 0.5 + 0.5 * phases ** 2, rtol=0, atol=1e-15)
    assert rising.minimum_jerk_weight(1.7) == 1.0 and rising.minimum_jerk_weight(-1.0) == 0.5
    assert {flat.minimum_jerk_weight(p) for p in phases} == {0.5}
    assert PhaseEstimator(learned, 0.0, minimum_jerk_rise=2.0).minimum_jerk_weight(0.5) == 0.0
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


def test_calibration_scale_moves_the_fraction_inside_towards_the_nominal_level():
    # Predictions whose covariance is 4x too wide (true errors 1 cm std, predicted 2 cm):
    # after a few movements the learned scale is near 1/4 and the fraction inside the
    # 50 % ellipsoid goes from about 0.98 to about 0.5, the 95 % one to about 0.95.
    rng = np.random.default_rng(5)
    true_std, predicted_cov = 0.01, (0.02 ** 2) * np.eye(3)
    calibrator = CovarianceCalibrator(level=0.5, prior_count=0.5)
    inside = []
    for _ in range(6):
        errors = true_std * rng.normal(size=(80, 3))
        scale = calibrator.scale()
        d2_scaled = np.sum(errors ** 2, axis=1) / (scale * predicted_cov[0, 0])
        inside.append((np.mean(d2_scaled <= chi2.ppf(0.5, 3)),
                       np.mean(d2_scaled <= chi2.ppf(0.95, 3))))
        calibrator.add(scale * d2_scaled)  # the unscaled distances
    assert calibrator.scale() == pytest.approx(0.25, rel=0.15)
    assert inside[0][0] > 0.9
    assert abs(np.mean([i[0] for i in inside[2:]]) - 0.5) < 0.08
    assert abs(np.mean([i[1] for i in inside[2:]]) - 0.95) < 0.04
    assert calibrator.add([1.0, 2.0]) is None  # too few points: ignored
    with pytest.raises(PhaseEstimationError, match='level'):
        CovarianceCalibrator(level=1.0)
    with pytest.raises(PhaseEstimationError, match='non-negative'):
        calibrator.add(-np.ones(10))
