"""The hot path gives the general code's numbers: fast phase estimator, roll-out, outputs."""

from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import MarkerArray

from hybrid_predictor.fast_path import (
    FastPhaseEstimator, min_eigenvalue_below, rollout_point_blocks,
)
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.conversions import (
    marker_array_from_distribution, path_from_trajectory,
    serialized_marker_array_from_distribution, serialized_path_from_trajectory,
)
from msg_adapters.errors import MessageError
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


def test_fast_estimator_matches_phase_estimator(promp, reaches):
    t, x = reaches[2]
    slow = PhaseEstimator(promp, 0.0, n_candidates=9, evidence_weight=0.1)
    fast = FastPhaseEstimator(promp, 0.0, n_candidates=9, evidence_weight=0.1)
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


def test_fast_estimator_minimum_jerk_completion_matches(promp, reaches):
    """The per-sample add keeps the completion's recent state as add_samples does."""
    t, x = reaches[2]
    slow = PhaseEstimator(promp, 0.0, n_candidates=9, minimum_jerk_kappa=1.0)
    fast = FastPhaseEstimator(promp, 0.0, n_candidates=9, minimum_jerk_kappa=1.0)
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
    np.testing.assert_allclose(b[1], a[1], rtol=0, atol=1e-15)
    assert not np.allclose(b[0], mean)   # the completion moved the mean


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
