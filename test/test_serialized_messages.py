"""The serialised message writers and readers give the messages themselves (msg_adapters)."""

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from msg_adapters import (
    distribution_from_point_cloud, marker_array_from_distribution, nanoseconds_from_stamp,
    path_from_trajectory, point_cloud_from_distribution, pose_sample_from_serialized,
    position_from_pose_stamped, serialized_marker_array_from_distribution,
    serialized_path_from_trajectory, serialized_point_cloud_from_distribution,
)
from msg_adapters.errors import MessageError, StampError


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
    with pytest.raises(MessageError, match='finite'):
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
        with pytest.raises(MessageError, match='expected (a little-endian CDR|serialized bytes)'):
            pose_sample_from_serialized(broken)


def test_templates_of_many_shapes_build_although_padding_holds_old_sentinels():
    """Serialized padding is uninitialised; it once held earlier templates' sentinels.

    Before the sentinels were drawn afresh per template, 10-31 of these 59 marker shapes
    failed in one process (a sentinel found twice); now every one builds and fills.
    """
    from msg_adapters.markers import serialized_marker_array_from_distribution
    for n_steps in range(1, 60):
        data = serialized_marker_array_from_distribution(
            1.0, 'world', np.zeros((n_steps, 3, 3)) + 0.1,
            np.broadcast_to(np.eye(3) * 0.01, (n_steps, 3, 3, 3)).copy())
        assert isinstance(data, bytes) and len(data) > 0
