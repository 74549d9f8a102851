"""Planner outputs of real predictions: trajectories, joint trajectory, occupancy, covariance.

The predictions come from the predictor core on ADL003's right arm in the bundled bag.
The occupancy probabilities are checked against plain Monte Carlo of the same Gaussian
(many independent draws): within 0.02, with an elbow-wrist cross-covariance and without.
"""

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from scipy.linalg import sqrtm
from threadpoolctl import threadpool_limits
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory

from hybrid_predictor.core import PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry, observe_joint_angles
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.errors import MessageError
from msg_adapters.occupancy import (
    occupancy_from_distribution, occupancy_from_point_cloud, point_cloud_from_occupancy,
    step_occupancy,
)
from msg_adapters.planner import (
    angles_from_joint_trajectory, elbow_wrist_covariance_from_point_cloud,
    joint_trajectory_from_prediction, multi_dof_trajectory_from_prediction,
    point_cloud_from_elbow_wrist_covariance, prediction_from_multi_dof_trajectory,
    serialized_joint_trajectory_from_prediction, serialized_multi_dof_trajectory_from_prediction,
)
from reach_tools.arm_report import default_bag_path

RADIUS_M, VOXEL_M = 0.06, 0.04
REFERENCE_DRAWS = 20_000


@pytest.fixture(scope='module')
def predictions():
    """Two real predictions of FR2 (uncertain early, confident later), core defaults."""
    namespace = '/adl003/right'
    topics = [f'{namespace}/{j}/pose' for j in ('shoulder', 'elbow', 'wrist')]
    streams = read_pose_bag(default_bag_path(), topics)
    t = streams[topics[0]].stamps_ns * 1e-9
    x = [streams[k].positions_m for k in topics]
    core = PredictorCore('adl003', 'R', arm_params_from_anthropometry(
        1.8, 100.0, 'M', 0.3108, 0.2903))
    outputs = []
    with threadpool_limits(1):
        for i in range(501):
            out = core.push_sample(t[i], x[0][i], x[1][i], x[2][i], predict=i in (420, 500))
            if out is not None:
                outputs.append(out)
    core.close()
    assert [o.status for o in outputs] == ['predicting_unseeded'] * 2
    return outputs


def correlated(cov, rho=0.9):
    """Return a 6x6 elbow-wrist covariance of these blocks, correlated by rho."""
    se, sw = np.real(sqrtm(cov[1])), np.real(sqrtm(cov[2]))
    out = np.zeros((6, 6))
    out[:3, :3], out[3:, 3:] = cov[1], cov[2]
    out[:3, 3:] = rho * se @ sw
    out[3:, :3] = out[:3, 3:].T
    return out


def monte_carlo(mean, cov, joint, voxels, rng):
    """Plain Monte Carlo of the arm's capsules at voxel centres (the reference)."""
    shoulder = rng.multivariate_normal(mean[0], cov[0], REFERENCE_DRAWS)
    elbow_wrist = rng.multivariate_normal(mean[1:].reshape(6), joint, REFERENCE_DRAWS)
    elbow, wrist = elbow_wrist[:, :3], elbow_wrist[:, 3:]
    centres = (voxels + 0.5) * VOXEL_M
    inside = np.zeros((len(centres), REFERENCE_DRAWS), dtype=bool)
    for a, b in ((shoulder, elbow), (elbow, wrist)):
        ab = b - a
        for rows in np.array_split(np.arange(len(centres)), max(1, len(centres) // 64)):
            av = centres[rows, None, :] - a[None]                       # (v, n, 3)
            u = np.clip((av * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
            inside[rows] |= ((av - u[..., None] * ab) ** 2).sum(-1) < RADIUS_M ** 2
    return inside.mean(axis=1)


def test_occupancy_matches_monte_carlo_with_and_without_cross_covariance(predictions):
    rng = np.random.default_rng(11)
    worst = {True: 0.0, False: 0.0}
    ignored = 0.0
    for out in predictions:
        for k in (0, out.t_s.size - 1):
            mean, cov = out.means_m[k], out.covariances_m2[k]
            joint = correlated(cov)
            voxels, prob = step_occupancy(mean, cov, RADIUS_M, VOXEL_M, 2048, joint)
            uncertain = (prob > 0.0) & (prob < 1.0)
            reference = monte_carlo(mean, cov, joint, voxels, rng)
            worst[True] = max(worst[True], float(np.abs(prob - reference).max()))
            assert uncertain.sum() > 10
            if k:
                continue
            # The first step with independent blocks: its own Monte Carlo ...
            plain, plain_prob = step_occupancy(mean, cov, RADIUS_M, VOXEL_M, 2048)
            blocks = np.zeros((6, 6))
            blocks[:3, :3], blocks[3:, 3:] = cov[1], cov[2]
            plain_reference = monte_carlo(mean, cov, blocks, plain, rng)
            worst[False] = max(worst[False], float(np.abs(plain_prob - plain_reference).max()))
            # ... and what leaving out the cross-covariance would have cost.
            lookup = {tuple(v): p for v, p in zip(plain.tolist(), plain_prob.tolist())}
            ignored = max(ignored, max(abs(lookup.get(tuple(v), 0.0) - r)
                                       for v, r in zip(voxels.tolist(), reference.tolist())))
    print(f'occupancy vs Monte Carlo: max |error| {worst[True]:.4f} with cross-covariance, '
          f'{worst[False]:.4f} without; ignoring it: {ignored:.3f}')
    assert worst[True] < 0.02 and worst[False] < 0.02
    assert ignored > 0.02


def test_occupancy_cloud_round_trip_and_thresholds(predictions):
    out = predictions[0]
    occupancy = occupancy_from_distribution(out.t_s, out.means_m, out.covariances_m2,
                                            RADIUS_M, VOXEL_M, 0.3, 256, step_stride=5)
    assert occupancy.probability.size > 20
    assert np.all(occupancy.probability >= 0.3) and np.all(occupancy.probability <= 1.0)
    assert np.all((occupancy.t_first_s >= out.t_s[0]) & (occupancy.t_first_s <= out.t_s[-1]))
    # The voxels under the predicted wrist: occupied from the first step, and later.
    first = {}
    for k in (0, out.t_s.size - 1):
        at = np.floor(out.means_m[k, 2] / VOXEL_M)
        index = np.flatnonzero((np.floor(occupancy.centres_m / VOXEL_M) == at).all(axis=1))
        assert index.size == 1
        first[k] = occupancy.t_first_s[index[0]]
    assert first[0] == out.t_s[0] and first[out.t_s.size - 1] > out.t_s[0]
    msg = point_cloud_from_occupancy(out.stamp_s, 'world', occupancy)
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'probability', 't_first']
    stamp, frame, back = occupancy_from_point_cloud(msg)
    assert (frame, stamp) == ('world', pytest.approx(out.stamp_s, abs=1e-9))
    np.testing.assert_allclose(back.centres_m, occupancy.centres_m, atol=1e-6)
    np.testing.assert_allclose(back.probability, occupancy.probability, atol=1e-6)
    msg.fields[3].name = 'p'
    with pytest.raises(MessageError, match='expected the occupancy layout'):
        occupancy_from_point_cloud(msg)


def test_trajectories_and_covariance_messages(predictions):
    out = predictions[0]
    msg = multi_dof_trajectory_from_prediction(out.stamp_s, 'world', out.t_s, out.means_m)
    assert list(msg.joint_names) == ['shoulder', 'elbow', 'wrist'] and len(msg.points) == 50
    stamp, frame, t, means = prediction_from_multi_dof_trajectory(msg)
    np.testing.assert_allclose(t, out.t_s, atol=1e-9)
    np.testing.assert_array_equal(means, out.means_m)
    # The serialized form the node publishes is this message (CDR padding aside).
    again = prediction_from_multi_dof_trajectory(deserialize_message(
        serialized_multi_dof_trajectory_from_prediction(out.stamp_s, 'world', out.t_s,
                                                        out.means_m), MultiDOFJointTrajectory))
    assert again[:2] == (stamp, frame)
    np.testing.assert_array_equal(again[2], t)
    np.testing.assert_array_equal(again[3], means)
    joints = joint_trajectory_from_prediction(out.stamp_s, 'world', out.t_s, out.means_m, 'R')
    _, t_q, q = angles_from_joint_trajectory(joints)
    expected = observe_joint_angles(out.means_m[:, 0], out.means_m[:, 1], out.means_m[:, 2],
                                    side='R').q_rad
    np.testing.assert_allclose(q, expected)
    np.testing.assert_allclose(t_q, out.t_s, atol=1e-9)
    again = angles_from_joint_trajectory(deserialize_message(
        serialized_joint_trajectory_from_prediction(out.stamp_s, 'world', out.t_s,
                                                    out.means_m, 'R'), JointTrajectory))
    np.testing.assert_array_equal(again[2], q)
    np.testing.assert_array_equal(again[1], t_q)
    assert np.all(np.abs(np.diff(q, axis=0)) < 0.2)   # a smooth reach, no branch jumps
    joint = np.stack([correlated(c) for c in out.covariances_m2])
    cloud = point_cloud_from_elbow_wrist_covariance(out.stamp_s, 'world', out.t_s, joint)
    assert cloud.point_step == 176 and cloud.width == 50
    _, t_c, back = elbow_wrist_covariance_from_point_cloud(cloud)
    np.testing.assert_allclose(back, joint, rtol=0, atol=0)
    np.testing.assert_allclose(t_c, out.t_s, atol=1e-6)
    with pytest.raises(MessageError, match='expected means_m of shape'):
        multi_dof_trajectory_from_prediction(out.stamp_s, 'world', out.t_s, out.means_m[:, :2])
