"""Batched roll-outs of conditioned ProMPs (hybrid_predictor.mixture)."""

import numpy as np
import pytest

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.mixture import min_eigenvalue_below, roll_out_targets, rollout_point_blocks
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP

ELBOW_WRIST = [3, 4, 5, 6, 7, 8]


def _one_by_one(estimators, conditioned, durations, times):
    """Roll out and complete target by target, as the pipeline did before batching."""
    means, blocks = [], []
    for estimator, model, duration in zip(estimators, conditioned, durations):
        mean, block = rollout_point_blocks(model, np.minimum(times / duration, 1.0))
        mean, block, _ = estimator.complete_minimum_jerk(times, mean, block, model, duration)
        means.append(mean)
        blocks.append(block)
    return np.stack(means), np.stack(blocks)


@pytest.mark.parametrize('observed_fraction', [0.3, 1.1])
def test_roll_out_targets_is_each_targets_roll_out_and_completion(
        promp, reaches, observed_fraction):
    """Batched over targets (own ProMPs, durations and completion weights): the same numbers.

    1.1: the newest sample is past the MAP end (the state's phases all clipped to 1).
    """
    t, x = reaches[2]
    other = promp.update(*reaches[0])
    t_short = t * 0.8
    models = [promp, other, promp.update(t_short, x)]
    kappas = [1.0, 2.0, 0.0]   # 0: that target keeps its roll-out
    rises = [2.0, 0.0, 1.0]    # the weight's growth with each target's own phase
    estimators = [PhaseEstimator(m, 0.0, dims=ELBOW_WRIST, n_candidates=9,
                                 minimum_jerk_kappa=k, minimum_jerk_rise=r)
                  for m, k, r in zip(models, kappas, rises)]
    n_obs = min(int(observed_fraction * t.size), t.size)
    for estimator in estimators:
        for i in range(n_obs):
            estimator.add_sample(t[i], x[i, ELBOW_WRIST])
    pairs = [e.map_conditioned() for e in estimators]
    conditioned = [c for c, _ in pairs]
    durations = [d for _, d in pairs]
    now = t[n_obs - 1]
    if observed_fraction > 1.0:
        durations = [0.9 * now, 0.8 * now, 0.95 * now]   # any duration; here all ended
    times = now + np.linspace(0.02, max(durations) - now + 0.3, 30)
    for count in (1, 2, 3):
        got = roll_out_targets(estimators[:count], conditioned[:count], durations[:count], times)
        want = _one_by_one(estimators[:count], conditioned[:count], durations[:count], times)
        np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-10, atol=1e-16)
    assert not np.allclose(got[0][0], rollout_point_blocks(
        conditioned[0], np.minimum(times / durations[0], 1.0))[0])   # completion applied
    # Past the end the ProMP's own (unobserved) coordinates hold still: velocity 0.
    if observed_fraction > 1.0:
        _, velocity = estimators[0].state_now(conditioned[0], durations[0])
        np.testing.assert_array_equal(velocity[:3], 0.0)


def test_roll_out_targets_of_different_bases_rolls_out_one_by_one(promp, reaches):
    """Targets whose ProMPs have different bases cannot share one basis evaluation."""
    t, x = reaches[2]
    coarse = ProMP.from_seed(x[::4], float(t[-1]), prior_std_m=0.1, n_basis=8,
                             noise_std_m=0.005)
    estimators = [PhaseEstimator(m, 0.0, dims=ELBOW_WRIST, n_candidates=9,
                                 minimum_jerk_kappa=1.0) for m in (promp, coarse)]
    for estimator in estimators:
        for i in range(t.size // 3):
            estimator.add_sample(t[i], x[i, ELBOW_WRIST])
    pairs = [e.map_conditioned() for e in estimators]
    times = t[t.size // 3] + np.linspace(0.01, 0.8, 25)
    got = roll_out_targets(estimators, [c for c, _ in pairs], [d for _, d in pairs], times)
    want = _one_by_one(estimators, [c for c, _ in pairs], [d for _, d in pairs], times)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    with pytest.raises(PhaseEstimationError, match='finite phases'):
        roll_out_targets(estimators[:1], [pairs[0][0]], [float('nan')], times)


def test_rollout_point_blocks_matches_rollout(promp, reaches):
    t, x = reaches[2]
    conditioned = promp.condition_position(t[:40] / t[-1], x[:40])
    phases = np.linspace(-0.1, 1.2, 50)
    for model in (promp, conditioned):
        mean, blocks = model.rollout(phases, 3)
        fast_mean, fast_blocks = rollout_point_blocks(model, phases)
        np.testing.assert_allclose(fast_mean, mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast_blocks, blocks, rtol=0, atol=1e-12)
        assert np.max(np.abs(blocks)) > 1e-6   # not trivially zero


def test_min_eigenvalue_below_matches_eigvalsh():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(500, 3, 3)) * 0.05
    cov = a @ np.swapaxes(a, -1, -2)
    assert not min_eigenvalue_below(cov, 1e-12)
    for shift in (1e-10, 1e-6, 1e-3):
        bad = cov.copy()
        w, v = np.linalg.eigh(bad[17])
        w[0] = -shift
        bad[17] = (v * w) @ v.T
        assert min_eigenvalue_below(bad, 1e-12) == (np.linalg.eigvalsh(bad).min() < -1e-12)
        assert min_eigenvalue_below(bad, 1e-12)
    # Positive semi-definite of rank 1 and 2 (covariances of a point held on a line or a
    # plane) at the cm scale of the roll-outs is not below (the leading minors would say
    # it is for about 1 in 4 of these rank-1 matrices); NaN is.
    u = rng.normal(size=(20000, 3, 2)) * 0.03
    assert not min_eigenvalue_below(u[:, :, :1] @ np.swapaxes(u[:, :, :1], -1, -2), 1e-12)
    assert not min_eigenvalue_below(u @ np.swapaxes(u, -1, -2), 1e-12)
    nan = cov.copy()
    nan[3, 1, 1] = np.nan
    assert min_eigenvalue_below(nan, 1e-12)
