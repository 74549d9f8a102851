"""Tests of the ProMP core (hybrid_predictor.promp): learning, conditioning, KL, convergence."""

import json

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from hybrid_predictor.errors import ProMPError, ProMPNotFittedError
from hybrid_predictor.promp import (
    ConvergenceMonitor, kl_divergence, normalized_basis, ProMP,
)

TIMES = np.linspace(0.0, 0.9, 91)
PHASES = np.linspace(0.0, 1.0, 91)
# Smooth reaching-like shape of 6 coordinates (elbow xyz, wrist xyz), m.
BASE = np.stack([0.3 * np.sin(0.5 * np.pi * PHASES * (1.0 + 0.1 * i)) for i in range(6)], 1)


def synthetic_demos(n_demos, seed, spread_m=0.01):
    """Demonstrations: BASE plus a random offset and a random bump per coordinate."""
    rng = np.random.default_rng(seed)
    bump = np.sin(np.pi * PHASES)[:, None]
    demos = []
    for _ in range(n_demos):
        duration = 0.9 * rng.uniform(0.9, 1.1)
        y = BASE + spread_m * (rng.normal(size=6) + rng.normal(size=6) * bump)
        demos.append((PHASES * duration, y))
    return [d[0] for d in demos], [d[1] for d in demos]


@pytest.fixture(scope='module')
def fitted():
    times, positions = synthetic_demos(5, seed=0)
    return ProMP(6).fit(times, positions)


def test_basis_rows_sum_to_one_and_clip():
    phi = normalized_basis(np.array([-0.5, 0.0, 0.37, 1.0, 2.0]), 8, 0.1)
    assert phi.shape == (5, 8)
    np.testing.assert_allclose(phi.sum(axis=1), 1.0, atol=1e-15)
    assert np.all(phi > 0.0)
    np.testing.assert_array_equal(phi[0], phi[1])  # clipped to phase 0
    np.testing.assert_array_equal(phi[3], phi[4])  # clipped to phase 1
    # A narrow basis is still normalised (no underflow to 0/0).
    narrow = normalized_basis(np.linspace(0, 1, 50), 10, 1.0 / 9.0 / 20.0)
    np.testing.assert_allclose(narrow.sum(axis=1), 1.0, atol=1e-12)
    with pytest.raises(ProMPError, match='width: expected a finite basis width'):
        normalized_basis([0.5], 10, 1e-4)


def test_fit_recovers_mean_and_covariance_of_the_weights():
    """Trajectories drawn from a known weight Gaussian give it back (weak prior, many demos)."""
    rng = np.random.default_rng(3)
    n_dims, n_basis = 2, 6
    model = ProMP(n_dims, n_basis=n_basis, prior_strength=1e-3, kappa_0=1e-3)
    d = n_dims * n_basis
    mean = rng.normal(scale=0.1, size=d)
    factor = rng.normal(scale=0.02, size=(d, d))
    cov = factor @ factor.T + 1e-4 * np.eye(d)
    weights = rng.multivariate_normal(mean, cov, size=3000)
    phi = model.basis(PHASES)
    positions = [phi @ w.reshape(n_dims, n_basis).T for w in weights]
    model.fit([TIMES] * len(positions), positions)
    np.testing.assert_allclose(model.weight_mean_, mean, atol=4.0 * np.sqrt(cov.max() / 3000))
    rel = np.linalg.norm(model.weight_cov_ - cov) / np.linalg.norm(cov)
    assert rel < 0.08
    np.testing.assert_allclose(model.duration_mean_s_, 0.9, atol=1e-9)


@pytest.mark.parametrize('n_demos', [1, 2, 3, 4, 5])
def test_few_demonstrations_give_positive_definite_covariance(n_demos):
    times, positions = synthetic_demos(n_demos, seed=n_demos)
    model = ProMP(6).fit(times, positions)
    np.linalg.cholesky(model.weight_cov_)
    assert np.linalg.eigvalsh(model.weight_cov_).min() > 0.0
    assert model.duration_std_s_ > 0.0
    blocks = model.cov_blocks(PHASES)
    assert blocks.shape == (91, 2, 3, 3)
    assert np.all(np.linalg.eigvalsh(blocks) > 0.0)


def test_nine_coordinates_with_shoulder_and_partial_observation():
    rng = np.random.default_rng(8)
    base = np.hstack([BASE[:, :3] * 0.1, BASE])  # shoulder moves a little
    # The whole arm shifts together from one movement to the next: cross-correlated.
    demos = [base + 0.03 * rng.normal() + 0.002 * rng.normal(size=9) for _ in range(5)]
    model = ProMP(9).fit([TIMES] * 5, demos)
    assert model.weight_cov_.shape == (90, 90)
    assert model.cov_blocks(PHASES).shape == (91, 3, 3, 3)
    # Observing the wrist only also moves the (correlated) elbow and shoulder predictions.
    conditioned = model.condition_position(PHASES[:20], demos[0][:20, 6:] + 0.02,
                                           dims=[6, 7, 8])
    shift = conditioned.mean_trajectory(PHASES) - model.mean_trajectory(PHASES)
    wrist_shift = demos[0][:20, 6:] + 0.02 - model.mean_trajectory(PHASES[:20])[:, 6:]
    # The unobserved coordinates follow a good part of the wrist's offset, with its sign.
    ratio = shift[:20, :6].mean(axis=0) / wrist_shift.mean()
    assert np.all(ratio > 0.3) and np.all(ratio < 1.1)
    with pytest.raises(ProMPError, match='group_size: expected a divisor of n_dims=9'):
        model.cov_blocks(PHASES, group_size=2)


def test_demonstration_weights_reproduce_the_demonstration():
    model = ProMP(6, n_basis=15)
    times, positions = synthetic_demos(1, seed=1)
    weights, duration = model.weights_from_demo(times[0], positions[0])
    assert duration == pytest.approx(times[0][-1])
    phi = model.basis(PHASES)
    rebuilt = phi @ weights.reshape(6, 15).T
    assert np.max(np.abs(rebuilt - positions[0])) < 1e-3


def test_from_seed_is_a_wide_prior_around_the_seed():
    model = ProMP.from_seed(BASE, 0.8, prior_std_m=0.1, kappa_0=1.0)
    assert model.n_demos_ == 0
    # 10 basis functions approximate BASE to about 1 mm.
    assert np.max(np.abs(model.mean_trajectory(PHASES) - BASE)) < 2e-3
    std = np.sqrt(model.var_trajectory(PHASES))
    np.testing.assert_allclose(std, 0.1, rtol=0.1)
    assert model.duration_mean_s_ == 0.8
    assert model.duration_std_s_ == pytest.approx(model.duration_prior_std_s)
    # One demonstration pulls the mean half way (kappa_0 = 1) and keeps the variance wide.
    times, positions = synthetic_demos(1, seed=2, spread_m=0.0)
    shifted = positions[0] + 0.02
    updated = model.update(times[0], shifted)
    np.testing.assert_allclose(updated.mean_trajectory(PHASES), BASE + 0.01, atol=2e-3)
    assert np.all(np.sqrt(updated.var_trajectory(PHASES)) > 0.05)


def test_update_returns_a_new_promp_equal_to_refitting(fitted):
    times, positions = synthetic_demos(6, seed=0)
    before = fitted.weight_mean_.copy()
    grown = fitted.update(times[5], positions[5])
    assert grown is not fitted and grown.n_demos_ == 6 and fitted.n_demos_ == 5
    np.testing.assert_array_equal(fitted.weight_mean_, before)
    refit = ProMP(6).fit(times, positions)
    np.testing.assert_allclose(grown.weight_mean_, refit.weight_mean_, atol=1e-12)
    np.testing.assert_allclose(grown.weight_cov_, refit.weight_cov_, atol=1e-15)
    assert grown.duration_mean_s_ == pytest.approx(refit.duration_mean_s_)


def test_conditioning_on_the_mean_returns_the_mean_and_shrinks_variance(fitted):
    observed = np.linspace(0.0, 0.3, 28)
    conditioned = fitted.condition_position(observed, fitted.mean_trajectory(observed))
    np.testing.assert_allclose(conditioned.weight_mean_, fitted.weight_mean_, atol=1e-12)
    before = fitted.var_trajectory(observed)
    after = conditioned.var_trajectory(observed)
    assert np.all(after < 0.2 * before)
    assert np.all(conditioned.var_trajectory(PHASES) <= fitted.var_trajectory(PHASES) + 1e-15)
    assert conditioned.conditioned_
    with pytest.raises(ProMPError, match='expected a learned ProMP'):
        conditioned.update(TIMES, BASE)


@pytest.mark.parametrize('method', ['information', 'standard'])
@pytest.mark.parametrize('dims', [None, [3, 4, 5]])
def test_conditioning_matches_dense_gaussian_conditioning(fitted, method, dims):
    """Condition the joint trajectory Gaussian (observed + future) directly, densely."""
    rng = np.random.default_rng(5)
    observed = np.linspace(0.0, 0.35, 12)
    future = np.linspace(0.35, 1.0, 15)
    obs_dims = np.arange(6) if dims is None else np.array(dims)
    values = fitted.mean_trajectory(observed)[:, obs_dims] + rng.normal(0.0, 0.01, (12, 3 if
                                                                                    dims else 6))
    noise = 0.004
    conditioned = fitted.condition_position(observed, values, dims=dims, noise_std_m=noise,
                                            method=method)
    # Joint Gaussian of [observed coordinates; all future coordinates], dense.
    psi_obs = fitted.trajectory_basis(observed).reshape(12, 6, -1)[:, obs_dims].reshape(
        12 * obs_dims.size, -1)
    psi_fut = fitted.trajectory_basis(future)
    cov_w, mean_w = fitted.weight_cov_, fitted.weight_mean_
    s_oo = psi_obs @ cov_w @ psi_obs.T + noise ** 2 * np.eye(psi_obs.shape[0])
    s_fo = psi_fut @ cov_w @ psi_obs.T
    s_ff = psi_fut @ cov_w @ psi_fut.T
    gain = np.linalg.solve(s_oo, s_fo.T).T
    mean_dense = psi_fut @ mean_w + gain @ (values.reshape(-1) - psi_obs @ mean_w)
    cov_dense = s_ff - gain @ s_fo.T
    np.testing.assert_allclose(conditioned.mean_trajectory(future).reshape(-1), mean_dense,
                               rtol=0.0, atol=1e-8)
    np.testing.assert_allclose(conditioned.cov_trajectory(future), cov_dense, rtol=0.0,
                               atol=1e-8)


def test_cov_blocks_are_the_diagonal_blocks_of_the_joint_covariance(fitted):
    phases = np.linspace(0.1, 0.9, 7)
    joint = fitted.cov_trajectory(phases)
    blocks = fitted.cov_blocks(phases)
    for t in range(7):
        for j in range(2):
            s = slice(6 * t + 3 * j, 6 * t + 3 * j + 3)
            np.testing.assert_allclose(blocks[t, j], joint[s, s], atol=1e-15)
    mean, rolled = fitted.rollout(phases)
    np.testing.assert_array_equal(rolled, blocks)
    np.testing.assert_array_equal(mean, fitted.mean_trajectory(phases))


def test_log_marginal_likelihood_matches_dense_density(fitted):
    observed = np.linspace(0.0, 0.4, 10)
    values = fitted.mean_trajectory(observed) + 0.003
    psi = fitted.trajectory_basis(observed)
    cov = psi @ fitted.weight_cov_ @ psi.T + 0.005 ** 2 * np.eye(60)
    dense = multivariate_normal(psi @ fitted.weight_mean_, cov).logpdf(values.reshape(-1))
    assert fitted.log_marginal_likelihood(observed, values) == pytest.approx(dense, abs=1e-7)


def test_mean_trajectory_agrees_with_movement_primitives():
    """Sanity check against an independent ProMP (EM, other basis): loose tolerance."""
    movement_primitives = pytest.importorskip('movement_primitives.promp')
    times, positions = synthetic_demos(5, seed=4)
    ours = ProMP(6).fit(times, positions)
    theirs = movement_primitives.ProMP(n_dims=6, n_weights_per_dim=10)
    grid = np.linspace(0.0, 1.0, 91)
    theirs.imitate(np.array([grid.copy() for _ in positions]), np.array(positions))
    difference = np.abs(theirs.mean_trajectory(grid.copy()) - ours.mean_trajectory(grid))
    assert difference.max() < 0.005  # 5 mm on a 0.3 m movement
    assert np.abs(ours.mean_trajectory(grid) - np.mean(positions, axis=0)).max() < 0.003


def test_samples_follow_the_distribution(fitted):
    rng = np.random.default_rng(7)
    phases = np.linspace(0.0, 1.0, 11)
    samples = fitted.sample_trajectories(phases, 4000, rng)
    assert samples.shape == (4000, 11, 6)
    np.testing.assert_allclose(samples.mean(axis=0), fitted.mean_trajectory(phases), atol=2e-3)
    np.testing.assert_allclose(samples.var(axis=0), fitted.var_trajectory(phases), rtol=0.1)
    again = fitted.sample_trajectories(phases, 3, np.random.default_rng(7))
    np.testing.assert_allclose(again, samples[:3], rtol=0.0, atol=1e-15)


def test_kl_divergence_zero_positive_and_closed_form():
    p = ProMP(1, n_basis=2).from_weight_distribution([0.1, -0.2], np.diag([0.04, 0.09]))
    q = ProMP(1, n_basis=2).from_weight_distribution([0.3, -0.2], np.diag([0.01, 0.09]))
    assert kl_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    # Independent coordinates: the sum of 1-D closed forms
    # KL = ln(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2.
    expected = np.log(0.1 / 0.2) + (0.04 + 0.2 ** 2) / (2 * 0.01) - 0.5
    assert kl_divergence(p, q) == pytest.approx(expected, rel=1e-12)
    assert kl_divergence(q, p) > 0.0 and kl_divergence(q, p) != pytest.approx(expected)


def _stream_fires(seed, walk_step_m, n_demos=20):
    """Feed demonstrations to a ConvergenceMonitor; return the demo count when it fires."""
    rng = np.random.default_rng(seed)
    monitor = ConvergenceMonitor()
    bump = np.sin(np.pi * PHASES)[:, None]
    walk = np.zeros(6)
    promp = None
    for i in range(n_demos):
        walk = walk + walk_step_m * rng.normal(size=6)
        y = BASE + walk + 0.01 * (rng.normal(size=6) + rng.normal(size=6) * bump)
        times = PHASES * rng.uniform(0.8, 1.0)
        promp = ProMP(6).fit([times], [y]) if promp is None else promp.update(times, y)
        if monitor.push(promp):
            return i + 1, monitor
    return None, monitor


def test_convergence_rule_fires_on_stationary_not_on_wandering_stream():
    fired, monitor = _stream_fires(seed=0, walk_step_m=0.0)
    assert fired is not None and fired <= 16
    assert len(monitor.kl_history_) == fired - 1
    assert monitor.kl_history_[0] > monitor.kl_history_[-1]
    # The behaviour wanders by 5 cm per movement (a random walk): never stable in 20.
    fired, monitor = _stream_fires(seed=0, walk_step_m=0.05)
    assert fired is None
    assert len(monitor.kl_history_) == 19


def test_convergence_monitor_json_round_trip(fitted):
    monitor = ConvergenceMonitor(threshold=0.02, n_consecutive=2)
    times, positions = synthetic_demos(8, seed=11)
    promp = ProMP(6).fit(times[:1], positions[:1])
    monitor.push(promp)
    for t, y in zip(times[1:5], positions[1:5]):
        promp = promp.update(t, y)
        monitor.push(promp)
    state = json.loads(json.dumps(monitor.to_dict()))
    restored = ConvergenceMonitor.from_dict(state, previous=ProMP.from_dict(promp.to_dict()))
    for t, y in zip(times[5:], positions[5:]):
        promp = promp.update(t, y)
        assert restored.push(promp) == monitor.push(promp)
    np.testing.assert_allclose(restored.kl_history_, monitor.kl_history_, rtol=1e-9)
    with pytest.raises(ProMPError, match='expected schema'):
        ConvergenceMonitor.from_dict({'schema': 'promp/1'})


def test_mean_duration_trajectory_for_the_ioc(fitted):
    times, positions = fitted.mean_duration_trajectory(50)
    assert times.shape == (50,) and positions.shape == (50, 6)
    assert times[0] == 0.0 and times[-1] == pytest.approx(fitted.duration_mean_s_)
    np.testing.assert_allclose(positions, fitted.mean_trajectory(np.linspace(0, 1, 50)))


def test_json_round_trip(fitted):
    text = json.dumps(fitted.to_dict())
    restored = ProMP.from_dict(json.loads(text))
    np.testing.assert_allclose(restored.weight_mean_, fitted.weight_mean_, atol=1e-15)
    np.testing.assert_allclose(restored.weight_cov_, fitted.weight_cov_, atol=1e-15)
    seeded = ProMP.from_seed(BASE, 0.8, n_basis=8)
    restored = ProMP.from_dict(json.loads(json.dumps(seeded.to_dict())))
    np.testing.assert_allclose(restored.weight_mean_, seeded.weight_mean_, atol=1e-15)
    assert restored.duration_mean_s_ == 0.8 and restored.n_basis == 8
    conditioned = fitted.condition_position([0.0, 0.1], BASE[:2])
    restored = ProMP.from_dict(json.loads(json.dumps(conditioned.to_dict())))
    np.testing.assert_allclose(restored.weight_cov_, conditioned.weight_cov_, atol=1e-15)
    assert restored.conditioned_
    with pytest.raises(ProMPError, match="expected schema 'promp/1'"):
        ProMP.from_dict({'schema': 'promp/0'})


def test_validation_messages():
    with pytest.raises(ProMPNotFittedError, match='expected a fitted weight distribution'):
        ProMP(6).mean_trajectory([0.5])
    with pytest.raises(ProMPError, match='expected at least one demonstration or a seed'):
        ProMP(6).fit([], [])
    with pytest.raises(ProMPError, match=r'expected shape \(91, 6\), got \(91, 5\)'):
        ProMP(6).fit([TIMES], [BASE[:, :5]])
    with pytest.raises(ProMPError, match='strictly increasing'):
        ProMP(6).fit([TIMES[::-1]], [BASE])
    with pytest.raises(ProMPError, match='n_basis: expected an integer >= 2'):
        ProMP(6, n_basis=1)
    with pytest.raises(ProMPError, match='prior_std_m: expected a finite positive'):
        ProMP(6, prior_std_m=-1.0)
    model = ProMP(6).fit(*synthetic_demos(2, seed=9))
    with pytest.raises(ProMPError, match=r'dims: expected distinct indices in \[0, 6\)'):
        model.condition_position([0.1], [[0.0]], dims=[6])
    with pytest.raises(ProMPError, match="method: expected 'information' or 'standard'"):
        model.condition_position([0.1], BASE[:1], method='kalman')


def test_known_end_tightens_the_prior_there_only_and_survives_json():
    model = ProMP.from_seed(BASE, 0.8, prior_std_m=0.05, end_std_m=0.005, end_dims=[3, 4, 5])
    std = np.sqrt(model.var_trajectory(np.array([0.0, 0.5, 1.0])))
    # Wrist-like coordinates 3..5: about 5 mm at the end (the known end), wide elsewhere.
    assert np.all(std[2, 3:] < 0.007) and np.all(std[0, 3:] > 0.04)
    np.testing.assert_allclose(std[:, :3], 0.05, rtol=0.1)  # the others untouched
    # The mean is the seed's (conditioning on its own end moves nothing).
    plain = ProMP.from_seed(BASE, 0.8, prior_std_m=0.05)
    np.testing.assert_allclose(model.weight_mean_, plain.weight_mean_)
    # The prefix no longer drags the known end: condition both on an offset prefix.
    offset = BASE[:60] + 0.03
    seed_end = plain.mean_trajectory(np.ones(1))[0, 3:]
    end_known = model.condition_position(PHASES[:60], offset).mean_trajectory(np.ones(1))
    end_free = plain.condition_position(PHASES[:60], offset).mean_trajectory(np.ones(1))
    shift_known = np.abs(end_known[0, 3:] - seed_end)
    shift_free = np.abs(end_free[0, 3:] - seed_end)
    assert np.all(shift_free > 0.005) and np.all(shift_known < 0.5 * shift_free)
    back = ProMP.from_dict(json.loads(json.dumps(model.to_dict())))
    np.testing.assert_allclose(back.weight_cov_, model.weight_cov_)
    assert back.end_dims == (3, 4, 5) and back.end_std_m == 0.005
    # States written before end_std_m existed still load.
    state = plain.to_dict()
    for key in ('end_std_m', 'end_dims'):
        del state['hyperparameters'][key]
    assert ProMP.from_dict(state).end_std_m is None
    with pytest.raises(ProMPError, match='end_std_m'):
        ProMP(6, end_std_m=0.0)
    with pytest.raises(ProMPError, match='end_dims'):
        ProMP(6, end_dims=[6])
