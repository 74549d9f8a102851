"""The hot path gives the general code's numbers: fast phase estimator, roll-out, outputs."""

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.fast_path import (
    add_sample_to_each, add_samples_to_each, FastPhaseEstimator, min_eigenvalue_below,
    observed_marginal, roll_out_targets, rollout_point_blocks,
)
from hybrid_predictor.minimum_jerk import quintic, quintic_from_velocity
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.conversions import (
    distribution_from_point_cloud, marker_array_from_distribution, nanoseconds_from_stamp,
    path_from_trajectory, point_cloud_from_distribution, pose_sample_from_serialized,
    position_from_pose_stamped, serialized_marker_array_from_distribution,
    serialized_path_from_trajectory, serialized_point_cloud_from_distribution,
)
from msg_adapters.errors import MessageError, StampError
from reach_tools.arm_report import default_bag_path

JOINTS = ('shoulder', 'elbow', 'wrist')


@pytest.fixture(scope='module')
def reaches():
    """Return ADL003's first three right-arm reaches from the bundled bag: (t, (n, 9))."""
    topics = [f'/adl003/right/{j}/pose' for j in JOINTS]
    streams = read_pose_bag(default_bag_path(), topics)
    t = streams[topics[0]].stamps_ns * 1e-9
    x = np.concatenate([streams[k].positions_m for k in topics], axis=1)
    parts = np.split(np.arange(t.size), np.flatnonzero(np.diff(t) > 0.1) + 1)
    return [(t[p] - t[p[0]], x[p]) for p in parts[:3]]


@pytest.fixture(scope='module')
def promp(reaches):
    """Return a ProMP seeded by the first real reach (wide prior), updated by the second."""
    t0, x0 = reaches[0]
    model = ProMP.from_seed(x0[::4], float(t0[-1]), prior_std_m=0.1, n_basis=10,
                            noise_std_m=0.005)
    return model.update(*reaches[1])


ELBOW_WRIST = [3, 4, 5, 6, 7, 8]


@pytest.mark.parametrize('dims', [None, ELBOW_WRIST, [6, 7, 8, 0, 1, 2]])
def test_fast_estimator_matches_phase_estimator(promp, reaches, dims):
    """Same likelihoods, posterior and 9-D conditioned weights for any observed dims."""
    t, x = reaches[2]
    x = x if dims is None else x[:, dims]
    slow = PhaseEstimator(promp, 0.0, dims=dims, n_candidates=9, evidence_weight=0.1)
    fast = FastPhaseEstimator(promp, 0.0, dims=dims, n_candidates=9, evidence_weight=0.1)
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
    fast = FastPhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=9)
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


def test_minimum_jerk_from_state_is_the_baseline_quintic():
    rng = np.random.default_rng(5)
    start, velocity, end = rng.normal(size=(3, 9))
    elapsed = np.linspace(-0.1, 1.4, 40)
    expected = quintic(start, velocity, np.zeros(9), end, 1.2, elapsed)
    np.testing.assert_allclose(quintic_from_velocity(start, velocity, end, 1.2, elapsed),
                               expected, rtol=0, atol=1e-12)
    with pytest.raises(Exception, match='positive duration'):
        quintic_from_velocity(start, velocity, end, 0.0, elapsed)


@pytest.mark.parametrize('dims', [None, ELBOW_WRIST])
def test_fast_estimator_minimum_jerk_completion_matches(promp, reaches, dims):
    """The per-sample add keeps the completion's recent state as add_samples does."""
    t, x = reaches[2]
    x = x if dims is None else x[:, dims]
    slow = PhaseEstimator(promp, 0.0, dims=dims, n_candidates=9, minimum_jerk_kappa=1.0)
    fast = FastPhaseEstimator(promp, 0.0, dims=dims, n_candidates=9, minimum_jerk_kappa=1.0)
    half = t.size // 3
    slow.add_samples(t[:half], x[:half])
    for i in range(half):
        fast.add_sample(t[i], x[i])
    np.testing.assert_array_equal(fast._recent_t, slow._recent_t)
    np.testing.assert_array_equal(fast._recent_y, slow._recent_y)
    conditioned, duration = fast.map_conditioned()
    times = np.linspace(t[half - 1] + 0.01, duration, 20)
    mean, blocks = rollout_point_blocks(conditioned, times / duration)
    a = slow.complete_minimum_jerk(times, mean, blocks, conditioned, duration)
    b = fast.complete_minimum_jerk(times, mean, blocks, conditioned, duration)
    assert a[2] == b[2] == 1.0 / (1.0 + promp.n_demos_)
    np.testing.assert_allclose(b[0], a[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[1], a[1], rtol=1e-10, atol=1e-15)
    assert not np.allclose(b[0], mean)   # the completion moved the mean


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
    estimators = [FastPhaseEstimator(m, 0.0, dims=ELBOW_WRIST, n_candidates=9,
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
    estimators = [FastPhaseEstimator(m, 0.0, dims=ELBOW_WRIST, n_candidates=9,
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
        return [FastPhaseEstimator(m, onset, dims=dims, n_candidates=n, minimum_jerk_kappa=k)
                for m, onset, dims, n, k in settings]

    batched, alone = make(), make()
    # A backlog first (as at a movement's first prediction), then sample by sample.
    add_samples_to_each(batched[:3], t[:12], x[:12][:, ELBOW_WRIST])
    add_samples_to_each(batched[3:], t[:12], x[:12][:, [0, 1, 2, 6, 7, 8]])
    for estimator in alone[:3]:
        estimator.add_samples(t[:12], x[:12][:, ELBOW_WRIST])
    alone[3].add_samples(t[:12], x[:12][:, [0, 1, 2, 6, 7, 8]])
    for a, b in zip(batched, alone):
        np.testing.assert_array_equal(a._gram, b._gram)
        np.testing.assert_array_equal(a._recent_y, b._recent_y)
        assert a._weighted_sq == b._weighted_sq
    assert batched[0]._recent_t is batched[1]._recent_t
    for i in range(12, 40):
        add_sample_to_each(batched[:3], t[i], x[i, ELBOW_WRIST])
        add_sample_to_each(batched[3:], t[i], x[i, [0, 1, 2, 6, 7, 8]])
        for estimator in alone[:3]:
            estimator.add_sample(t[i], x[i, ELBOW_WRIST])
        alone[3].add_sample(t[i], x[i, [0, 1, 2, 6, 7, 8]])
    for a, b in zip(batched, alone):
        for name in ('_gram', '_proj', '_recent_t', '_recent_y'):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a._weighted_sq, a._n_samples, a._elapsed_s) == (
            b._weighted_sq, b._n_samples, b._elapsed_s)
        np.testing.assert_array_equal(a.estimate().log_likelihood, b.estimate().log_likelihood)
    assert batched[0]._recent_t is batched[1]._recent_t   # shared, built once
    assert batched[2]._recent_t.size == 0                  # no completion, no recent samples
    # Bad samples are refused before any estimator changes.
    mixed = [alone[0], alone[1]]
    with pytest.raises(PhaseEstimationError, match='non-decreasing'):
        add_sample_to_each(mixed, t[5], x[5, ELBOW_WRIST])
    with pytest.raises(PhaseEstimationError, match='expected shape'):
        add_sample_to_each(mixed, t[41], x[41])
    with pytest.raises(PhaseEstimationError, match='finite'):
        add_sample_to_each(mixed, float('nan'), x[41, ELBOW_WRIST])
    with pytest.raises(PhaseEstimationError, match='non-decreasing'):
        add_samples_to_each(mixed, t[41:39:-1], x[41:39:-1][:, ELBOW_WRIST])
    with pytest.raises(PhaseEstimationError, match='expected shape'):
        add_samples_to_each(mixed, t[41:43], x[41:43])
    assert mixed[0]._n_samples == mixed[1]._n_samples == 40   # nothing half-added


def test_fast_estimator_rejects_bad_samples(promp):
    fast = FastPhaseEstimator(promp, 0.0)
    fast.add_sample(0.5, np.zeros(9))
    with pytest.raises(Exception, match='non-decreasing'):
        fast.add_sample(0.4, np.zeros(9))
    with pytest.raises(Exception, match='NaN or Inf'):
        fast.add_sample(0.6, np.full(9, np.nan))
    with pytest.raises(Exception, match=r'shape \(9,\)'):
        fast.add_sample(0.6, np.zeros(3))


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


def _distribution(n=50, seed=1):
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(n, 3, 3))
    a = rng.normal(size=(n, 3, 3, 3))
    return means, a @ np.swapaxes(a, -1, -2) * 1e-3


def test_serialized_path_is_the_path_message():
    t = np.linspace(0.01, 0.8, 50)
    means, _ = _distribution()
    for stamp_s, frame in ((1797170229.061751, 'world'), (12.5, 'map_frame_x')):
        reference = path_from_trajectory(stamp_s, frame, t, means[:, 2])
        data = serialized_path_from_trajectory(stamp_s, frame, t, means[:, 2])
        assert deserialize_message(data, Path) == reference
        # Equal but for padding bytes, which rclpy's serializer leaves as they were.
        assert len(data) == len(serialize_message(reference))
    assert deserialize_message(serialized_path_from_trajectory(1.0, 'world', [], np.empty((0, 3))),
                               Path) == path_from_trajectory(1.0, 'world', [], np.empty((0, 3)))
    with pytest.raises(MessageError):
        serialized_path_from_trajectory(1.0, 'world', t, np.full((50, 3), np.nan))


def test_serialized_markers_are_the_marker_message():
    for n, stride in ((50, 10), (7, 3)):
        means, cov = _distribution(n, seed=n)
        # Round-tripped, so that the colours are float32 as on the wire.
        reference = deserialize_message(serialize_message(marker_array_from_distribution(
            1797170229.061751, 'world', means, cov, ellipsoid_stride=stride)), MarkerArray)
        data = serialized_marker_array_from_distribution(1797170229.061751, 'world', means,
                                                         cov, ellipsoid_stride=stride)
        decoded = deserialize_message(data, MarkerArray)
        assert len(decoded.markers) == len(reference.markers)
        for got, want in zip(decoded.markers, reference.markers):
            assert got.header == want.header and got.ns == want.ns and got.id == want.id
            assert got.points == want.points and got.color == want.color
            for a, b in ((got.pose.position, want.pose.position),
                         (got.pose.orientation, want.pose.orientation),
                         (got.scale, want.scale)):
                np.testing.assert_allclose([a.x, a.y, a.z, getattr(a, 'w', 0.0)],
                                           [b.x, b.y, b.z, getattr(b, 'w', 0.0)],
                                           rtol=0, atol=1e-12)


def test_serialized_point_cloud_is_the_distribution_message():
    t = np.linspace(0.01, 0.8, 50)
    means, cov = _distribution()
    for stamp_s, frame in ((1797170229.061751, 'world'), (12.5, 'map_frame_x')):
        reference = point_cloud_from_distribution(stamp_s, frame, t, means, cov)
        data = serialized_point_cloud_from_distribution(stamp_s, frame, t, means, cov)
        decoded = deserialize_message(data, PointCloud2)
        # Equal but for padding bytes, which rclpy's serializer leaves as they were.
        assert decoded == reference and len(data) == len(serialize_message(reference))
        _, _, got_t, got_means, got_cov, _ = distribution_from_point_cloud(decoded)
        np.testing.assert_allclose(got_means, means, rtol=0, atol=0)
        np.testing.assert_allclose(got_cov, cov, rtol=0, atol=0)
    bad = cov.copy()
    bad[3, 1] = -bad[3, 1]   # not PSD: nothing invalid goes on the wire
    with pytest.raises(MessageError, match='positive semi-definite'):
        serialized_point_cloud_from_distribution(1.0, 'world', t, means, bad)


def _pose(frame='world', sec=1797170229, nanosec=61751000, xyz=(0.1, -0.2, 1.3)):
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = xyz
    msg.pose.orientation.w = 1.0
    return msg


def test_pose_sample_from_serialized_reads_what_the_message_holds():
    for frame in ('world', 'w', 'map_frame_x', 'abcdefg'):   # every string padding
        msg = _pose(frame)
        stamp_ns, position, frame_id = pose_sample_from_serialized(serialize_message(msg))
        _, expected, _ = position_from_pose_stamped(msg)
        assert stamp_ns == nanoseconds_from_stamp(msg.header.stamp) and frame_id == frame
        np.testing.assert_array_equal(position, expected)
    with pytest.raises(MessageError, match='finite pose.position'):
        pose_sample_from_serialized(serialize_message(_pose(xyz=(0.0, np.nan, 0.0))))
    with pytest.raises(MessageError, match='frame_id'):
        pose_sample_from_serialized(serialize_message(_pose(frame='')))
    with pytest.raises(StampError, match='sec >= 0'):
        pose_sample_from_serialized(serialize_message(_pose(sec=-3)))
    data = serialize_message(_pose())
    for broken in (data[:40], b'\x00\x00' + data[2:], b'', 'text'):
        with pytest.raises(MessageError):
            pose_sample_from_serialized(broken)


def test_log_likelihoods_of_several_means_are_their_estimators(promp, reaches):
    """One factorisation per candidate gives each mean's prefix likelihood (same cov)."""
    t, x = reaches[2]
    x = x[:, ELBOW_WRIST]
    rng = np.random.default_rng(3)
    others = [promp.with_weight_distribution(
        promp.weight_mean_ + 0.02 * rng.standard_normal(promp.n_weights), promp.weight_cov_)
        for _ in range(2)]
    shared = FastPhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=7)
    own = [FastPhaseEstimator(m, 0.0, dims=ELBOW_WRIST, n_candidates=7)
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
        FastPhaseEstimator(promp, 0.0, dims=ELBOW_WRIST).log_likelihoods(means)


def test_map_climb_finds_the_grid_map_and_evaluates_all_after_a_catch_up(promp, reaches):
    """Between full evaluations the MAP is climbed to from the previous one (fewer potrf).

    On a real reach the climb's duration and conditioned weights are the full grid's on
    every sample; after several samples at once (a pruned target catching up) and on
    schedule, every candidate is evaluated again.
    """
    t, x = reaches[2]
    x = x[:, ELBOW_WRIST]
    full = FastPhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=9,
                              minimum_jerk_kappa=1.0)
    climbing = FastPhaseEstimator(promp, 0.0, dims=ELBOW_WRIST, n_candidates=9,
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
        FastPhaseEstimator(promp, 0.0, map_full_every=0)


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
    template = FastPhaseEstimator(promp, 0.0, **kwargs)
    used = template.restarted(3.0)
    used.add_samples(3.0 + t[:40], x[:40])
    used.map_conditioned()
    for source in (template, used):
        restarted = source.restarted(onset)
        new = FastPhaseEstimator(promp, onset, **kwargs)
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
        mean, blocks = rollout_point_blocks(got, np.minimum((times - onset) / got_s, 1.0))
        np.testing.assert_array_equal(
            restarted.complete_minimum_jerk(times - onset, mean, blocks, got, got_s)[0],
            new.complete_minimum_jerk(times - onset, mean, blocks, expected, expected_s)[0])
    assert template.n_samples == 0 and not np.any(template._gram)
    assert used.n_samples == 40
    with pytest.raises(PhaseEstimationError, match='onset_time_s'):
        template.restarted(float('nan'))
