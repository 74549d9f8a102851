"""Message adapters: round trips, the fixed PointCloud2 layout byte by byte, rejections.

Pure message construction: no rclpy node or context is created.
"""

import json
import math
import struct
import subprocess
import sys

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import String
from visualization_msgs.msg import Marker

from ioc_worker.converged import converged_movement_from_mean, ConvergedMovement
from ioc_worker.errors import ConvergedError
from ioc_worker.gpr import WeightGpr
from ioc_worker.person_model import PersonModel
import msg_adapters as ma
from msg_adapters import json_messages as jm
from msg_adapters.bag_io import jazzy_typestore
from msg_adapters.errors import (
    JsonMessageError, MessageError, PointCloudLayoutError, SchemaVersionError, StampError,
)

EXPECTED_LAYOUT = [  # (name, datatype, offset) of architecture.md, offsets documented here
    ('t', PointField.FLOAT32, 0), ('point', PointField.UINT8, 4),
    ('x', PointField.FLOAT64, 8), ('y', PointField.FLOAT64, 16), ('z', PointField.FLOAT64, 24),
    ('cxx', PointField.FLOAT64, 32), ('cxy', PointField.FLOAT64, 40),
    ('cxz', PointField.FLOAT64, 48), ('cyy', PointField.FLOAT64, 56),
    ('cyz', PointField.FLOAT64, 64), ('czz', PointField.FLOAT64, 72),
]


def random_distribution(rng, n_steps=100, n_points=3):
    t_s = np.cumsum(rng.uniform(0.005, 0.02, n_steps))
    means = rng.normal(0.0, 0.5, (n_steps, n_points, 3))
    factors = rng.normal(0.0, 0.05, (n_steps, n_points, 3, 3))
    cov = factors @ np.swapaxes(factors, -1, -2) + 1e-6 * np.eye(3)
    return t_s, means, cov


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture
def cloud(rng):
    t_s, means, cov = random_distribution(rng)
    return ma.point_cloud_from_distribution(1_700_000_000.25, 'world', t_s, means, cov)


# --------------------------------------------------------------------------- stamps


def test_stamps_round_trip_without_float_drift(rng):
    for t_s in [0.0, 1.5, 1_700_000_000.123456789, 2.0**31 - 1e-6]:
        back = ma.seconds_from_stamp(ma.stamp_from_seconds(t_s))
        assert back == pytest.approx(t_s, abs=5e-10)
    epoch_s = 1_700_000_000.0 + rng.uniform(0.0, 1e6, 1000)
    back = np.array([ma.seconds_from_stamp(ma.stamp_from_seconds(t)) for t in epoch_s])
    np.testing.assert_array_equal(back, epoch_s)  # epoch floats are coarser than 1 ns
    stamp = ma.stamp_from_seconds(0.9999999999)
    assert (stamp.sec, stamp.nanosec) == (1, 0)  # rounding carries into sec
    t_ns = 1_700_000_000_123_456_789
    stamp = ma.stamp_from_nanoseconds(t_ns)
    assert (stamp.sec, stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert ma.nanoseconds_from_stamp(stamp) == t_ns
    assert ma.nanoseconds_from_seconds(1.1) == 1_100_000_000


def test_stamps_rejected():
    for bad in [float('nan'), float('inf'), -1.0, 2.0**31, True, '1.0']:
        with pytest.raises(StampError, match='expected'):
            ma.stamp_from_seconds(bad)
    with pytest.raises(StampError, match='integer number of ns'):
        ma.stamp_from_nanoseconds(1.0)
    with pytest.raises(StampError, match='nanosec < 1000000000'):
        ma.seconds_from_stamp(Time(sec=1, nanosec=1_000_000_000))
    with pytest.raises(StampError, match='sec >= 0'):
        ma.nanoseconds_from_stamp(Time(sec=-1, nanosec=0))


# --------------------------------------------------------------------------- poses


def test_pose_stamped_round_trip():
    msg = ma.pose_stamped_from_position(1_700_000_000.5, [0.1, -0.2, 1.3], 'world')
    assert isinstance(msg, PoseStamped)
    assert msg.pose.orientation.w == 1.0
    t_s, position, frame_id = ma.position_from_pose_stamped(msg)
    assert t_s == 1_700_000_000.5 and frame_id == 'world'
    np.testing.assert_array_equal(position, [0.1, -0.2, 1.3])


def test_pose_stamped_rejected():
    msg = ma.pose_stamped_from_position(1.0, [0.0, 0.0, 0.0], 'world')
    msg.pose.position.y = float('nan')
    with pytest.raises(MessageError, match='finite pose.position'):
        ma.position_from_pose_stamped(msg)
    msg = ma.pose_stamped_from_position(1.0, [0.0, 0.0, 0.0], 'world')
    msg.header.frame_id = ''
    with pytest.raises(MessageError, match='non-empty frame_id'):
        ma.position_from_pose_stamped(msg)
    with pytest.raises(MessageError, match='PoseStamped'):
        ma.position_from_pose_stamped(String())
    with pytest.raises(MessageError, match=r'shape \(3,\)'):
        ma.pose_stamped_from_position(1.0, [0.0, 0.0], 'world')
    with pytest.raises(MessageError, match='finite position_m'):
        ma.pose_stamped_from_position(1.0, [0.0, np.inf, 0.0], 'world')


# --------------------------------------------------------------------------- PointCloud2


def test_distribution_round_trip_is_exact(rng):
    t_s, means, cov = random_distribution(rng)
    msg = ma.point_cloud_from_distribution(1_700_000_000.25, 'world', t_s, means, cov)
    stamp_s, frame_id, t_back, means_back, cov_back, points = (
        ma.distribution_from_point_cloud(msg))
    assert stamp_s == 1_700_000_000.25 and frame_id == 'world' and points == (0, 1, 2)
    np.testing.assert_allclose(t_back, t_s, rtol=0, atol=1e-6)  # FLOAT32 t
    np.testing.assert_array_equal(t_back, t_s.astype(np.float32))
    np.testing.assert_array_equal(means_back, means)
    np.testing.assert_array_equal(cov_back, cov)
    assert all(a.flags.writeable and a.flags.c_contiguous for a in (t_back, means_back, cov_back))
    # A subset of points, means in ProMP rollout form (n_steps, n_points * 3).
    msg = ma.point_cloud_from_distribution(5.0, 'map', t_s[:4], means[:4, 1:].reshape(4, 6),
                                           cov[:4, 1:], points=(1, 2))
    _, frame_id, _, means_back, cov_back, points = ma.distribution_from_point_cloud(msg)
    assert frame_id == 'map' and points == (1, 2) and msg.width == 8
    np.testing.assert_array_equal(means_back, means[:4, 1:])
    np.testing.assert_array_equal(cov_back, cov[:4, 1:])
    # One step, one point.
    msg = ma.point_cloud_from_distribution(5.0, 'map', [0.0], means[:1, 2:], cov[:1, 2:], (2,))
    assert ma.distribution_from_point_cloud(msg)[5] == (2,)


def test_distribution_from_a_rosbags_message(cloud):
    """A cloud as rosbags deserialises it from a bag is read like a live one."""
    store = jazzy_typestore()
    types = {name: store.types[f'{package}/msg/{name}'] for package, name in [
        ('sensor_msgs', 'PointCloud2'), ('sensor_msgs', 'PointField'), ('std_msgs', 'Header'),
        ('builtin_interfaces', 'Time')]}
    header = types['Header'](stamp=types['Time'](sec=cloud.header.stamp.sec,
                                                 nanosec=cloud.header.stamp.nanosec),
                             frame_id=cloud.header.frame_id)
    stored = types['PointCloud2'](
        header=header, height=cloud.height, width=cloud.width,
        fields=[types['PointField'](name=f.name, offset=f.offset, datatype=f.datatype,
                                    count=f.count) for f in cloud.fields],
        is_bigendian=cloud.is_bigendian, point_step=cloud.point_step,
        row_step=cloud.row_step, data=np.frombuffer(bytes(cloud.data), np.uint8),
        is_dense=cloud.is_dense)
    stored = store.deserialize_cdr(store.serialize_cdr(stored, 'sensor_msgs/msg/PointCloud2'),
                                   'sensor_msgs/msg/PointCloud2')
    live = ma.distribution_from_point_cloud(cloud)
    for a, b in zip(ma.distribution_from_point_cloud(stored), live):
        np.testing.assert_array_equal(a, b)


def test_distribution_layout_byte_by_byte(rng):
    t_s, means, cov = random_distribution(rng, n_steps=3, n_points=3)
    msg = ma.point_cloud_from_distribution(12.5, 'world', t_s, means, cov)
    assert [(f.name, f.datatype, f.offset, f.count) for f in msg.fields] == [
        (name, datatype, offset, 1) for name, datatype, offset in EXPECTED_LAYOUT]
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 9, 80, 720)
    assert msg.is_bigendian is False and msg.is_dense is True
    assert len(msg.data) == 720
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 500_000_000)
    data = bytes(msg.data)
    for k in range(3):
        for j in range(3):
            record = data[80 * (3 * k + j):80 * (3 * k + j + 1)]
            assert struct.unpack_from('<f', record, 0)[0] == np.float32(t_s[k])
            assert record[4] == j
            assert record[5:8] == b'\x00\x00\x00'  # documented zero padding
            x, y, z, cxx, cxy, cxz, cyy, cyz, czz = struct.unpack_from('<9d', record, 8)
            assert (x, y, z) == tuple(means[k, j])
            c = cov[k, j]
            assert (cxx, cxy, cxz, cyy, cyz, czz) == (c[0, 0], c[0, 1], c[0, 2], c[1, 1],
                                                      c[1, 2], c[2, 2])


def test_distribution_encoder_refuses_bad_arrays(rng):
    t_s, means, cov = random_distribution(rng, n_steps=5)
    enc = ma.point_cloud_from_distribution
    bad = means.copy()
    bad[2, 1, 0] = np.nan
    with pytest.raises(MessageError, match=r'finite means_m, got nan at index \(2, 1, 0\)'):
        enc(1.0, 'world', t_s, bad, cov)
    bad = cov.copy()
    bad[1, 0, 2, 2] = np.inf
    with pytest.raises(MessageError, match='finite covariances_m2'):
        enc(1.0, 'world', t_s, means, bad)
    bad = cov.copy()
    bad[3, 2, 0, 1] += 1e-3
    with pytest.raises(MessageError, match=r'symmetric covariances_m2.*at \(3, 2\)'):
        enc(1.0, 'world', t_s, means, bad)
    bad = cov.copy()
    bad[4, 0] = np.diag([1e-2, 1e-2, -1e-4])
    with pytest.raises(MessageError, match=r'positive semi-definite.*-0.0001 m\^2 at \(4, 0\)'):
        enc(1.0, 'world', t_s, means, bad)
    bad = cov.copy()
    bad[0, 0] = [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]  # diagonal > 0, not PSD
    with pytest.raises(MessageError, match='positive semi-definite'):
        enc(1.0, 'world', t_s, means, bad)
    with pytest.raises(MessageError, match='strictly increasing t_s'):
        enc(1.0, 'world', t_s[[0, 2, 1, 3, 4]], means, cov)
    with pytest.raises(MessageError, match=r'strictly increasing t_s \(as float32\)'):
        enc(1.0, 'world', 100.0 + np.arange(5) * 1e-7, means, cov)
    with pytest.raises(MessageError, match='t_s >= 0'):
        enc(1.0, 'world', t_s - 1.0, means, cov)
    with pytest.raises(MessageError, match=r'means_m of shape \(5, 3, 3\)'):
        enc(1.0, 'world', t_s, means[:, :2], cov)
    with pytest.raises(MessageError, match=r'covariances_m2 of shape \(5, 3, 3, 3\)'):
        enc(1.0, 'world', t_s, means, cov[:4])
    with pytest.raises(MessageError, match='distinct ids'):
        enc(1.0, 'world', t_s, means, cov, points=(0, 0, 1))
    with pytest.raises(MessageError, match='distinct ids'):
        enc(1.0, 'world', t_s, means, cov, points=(0, 1, 3))
    with pytest.raises(MessageError, match='at least 1 step'):
        enc(1.0, 'world', [], means[:0], cov[:0])
    with pytest.raises(MessageError, match='frame_id'):
        enc(1.0, '', t_s, means, cov)
    with pytest.raises(StampError, match='finite stamp'):
        enc(float('nan'), 'world', t_s, means, cov)
    # Round-off asymmetry and tiny negative eigenvalues of a rank-deficient PSD pass.
    v = rng.normal(size=(5, 3, 3, 1))
    rank_one = v @ np.swapaxes(v, -1, -2)
    rank_one[..., 0, 1] *= 1.0 + 1e-14
    enc(1.0, 'world', t_s, means, rank_one)
    # The documented tolerance: eigenvalues down to -1e-9 * trace pass, below fail.
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    for factor, passes in [(0.5, True), (2.0, False)]:
        eigenvalues = np.array([0.3, 0.1, -factor * ma.COVARIANCE_REL_TOL * 0.4])
        eigenvalues[2] = -factor * ma.COVARIANCE_REL_TOL * eigenvalues.sum()
        near = cov.copy()
        near[2, 1] = rotation @ np.diag(eigenvalues) @ rotation.T
        near[2, 1] = 0.5 * (near[2, 1] + near[2, 1].T)
        if passes:
            enc(1.0, 'world', t_s, means, near)
        else:
            with pytest.raises(MessageError, match='positive semi-definite'):
                enc(1.0, 'world', t_s, means, near)


def test_distribution_decoder_rejects_other_layouts(cloud):
    def mutated(change):
        msg = PointCloud2(header=cloud.header, height=cloud.height, width=cloud.width,
                          fields=[PointField(name=f.name, offset=f.offset,
                                             datatype=f.datatype, count=f.count)
                                  for f in cloud.fields],
                          is_bigendian=cloud.is_bigendian, point_step=cloud.point_step,
                          row_step=cloud.row_step, data=cloud.data, is_dense=cloud.is_dense)
        change(msg)
        return msg

    def swap_xy(msg):
        msg.fields[2].name, msg.fields[3].name = 'y', 'x'

    cases = [
        (swap_xy, r"expected fields \['t', 'point', 'x', 'y'"),
        (lambda m: m.fields.pop(), 'expected fields'),
        (lambda m: setattr(m.fields[0], 'datatype', PointField.FLOAT64),
         "field 't' of datatype FLOAT32, got FLOAT64"),
        (lambda m: setattr(m.fields[1], 'datatype', PointField.UINT16),
         "field 'point' of datatype UINT8, got UINT16"),
        (lambda m: setattr(m.fields[4], 'offset', 25), "field 'z' at offset 24, got 25"),
        (lambda m: setattr(m.fields[5], 'count', 2), "field 'cxx' with count 1, got 2"),
        (lambda m: setattr(m, 'is_bigendian', True), 'little-endian'),
        (lambda m: setattr(m, 'point_step', 77), 'point_step 80, got 77'),
        (lambda m: setattr(m, 'row_step', 80), 'row_step 24000'),
        (lambda m: setattr(m, 'height', 2), 'height 1, got 2'),
        (lambda m: setattr(m, 'data', bytes(m.data)[:-1]), '24000 data bytes .* got 23999'),
        (lambda m: setattr(m, 'is_dense', False), 'is_dense True'),
    ]
    for change, match in cases:
        with pytest.raises(PointCloudLayoutError, match=match):
            ma.distribution_from_point_cloud(mutated(change))
    with pytest.raises(PointCloudLayoutError, match='width >= 1'):
        ma.distribution_from_point_cloud(mutated(lambda m: (setattr(m, 'width', 0),
                                                            setattr(m, 'row_step', 0),
                                                            setattr(m, 'data', b''))))
    with pytest.raises(PointCloudLayoutError, match='PointCloud2 message, got String'):
        ma.distribution_from_point_cloud(String())
    ma.distribution_from_point_cloud(mutated(lambda m: None))  # the copy itself is valid


def test_distribution_decoder_rejects_bad_values(cloud):
    records = np.frombuffer(bytes(cloud.data), dtype=ma.DISTRIBUTION_DTYPE).copy()

    def with_records(change):
        changed = records.copy()
        change(changed)
        msg = ma.point_cloud_from_distribution(1.0, 'world', [0.0], np.zeros((1, 1, 3)),
                                               np.zeros((1, 1, 3, 3)), (0,))
        msg.header = cloud.header
        msg.width, msg.row_step = cloud.width, cloud.row_step
        msg.data = changed.tobytes()
        return msg

    def set_field(name, index, value):
        def change(r):
            r[name][index] = value
        return change

    def swap_steps(r):
        r[:6] = np.concatenate([r[3:6], r[:3]])

    cases = [
        (set_field('x', 7, np.nan), "got nan in field 'x' of point 7"),
        (set_field('cyz', 0, np.inf), "got inf in field 'cyz' of point 0"),
        (set_field('t', 5, np.nan), 'finite t'),
        (swap_steps, 'strictly increasing t'),
        (set_field('t', 4, 123.0), r'one t per step .* at step 1'),
        (set_field('point', 4, 0), r'every step to list points \[0, 1, 2\], got \[0, 0, 2\]'),
        (set_field('point', 0, 7), 'distinct point ids per step'),
        (set_field('point', 2, 0), r'every step to list points \[0, 1\], got \[0, 0\] at step 1'),
        (set_field('cxx', 3, -1.0), 'positive semi-definite'),
    ]
    for change, match in cases:
        with pytest.raises(MessageError, match=match):
            ma.distribution_from_point_cloud(with_records(change))
    # Shifting every t back so that t[0] < 0 is rejected too.
    with pytest.raises(MessageError, match='t >= 0'):
        ma.distribution_from_point_cloud(with_records(
            lambda r: r.__setitem__('t', r['t'] - 10.0)))
    ma.distribution_from_point_cloud(with_records(lambda r: None))


def test_path_round_trip_with_absolute_stamps(rng):
    t_s = np.cumsum(rng.uniform(0.005, 0.02, 60))
    positions = rng.normal(size=(60, 3))
    stamp_s = 1_700_000_000.125
    msg = ma.path_from_trajectory(stamp_s, 'world', t_s, positions)
    assert msg.header.frame_id == 'world' and len(msg.poses) == 60
    assert all(p.header.frame_id == 'world' for p in msg.poses)
    pose_ns = ma.nanoseconds_from_stamp(msg.poses[10].header.stamp)
    assert pose_ns == ma.nanoseconds_from_seconds(stamp_s) + round(t_s[10] * 1e9)
    stamp_back, frame_id, t_back, positions_back = ma.trajectory_from_path(msg)
    assert stamp_back == stamp_s and frame_id == 'world'
    np.testing.assert_allclose(t_back, t_s, rtol=0, atol=1e-9)  # whole ns
    np.testing.assert_array_equal(positions_back, positions)
    empty = ma.path_from_trajectory(stamp_s, 'world', [], np.empty((0, 3)))
    assert ma.trajectory_from_path(empty)[2].shape == (0,)


def test_path_rejected(rng):
    t_s = np.array([0.0, 0.1, 0.2])
    positions = rng.normal(size=(3, 3))
    with pytest.raises(MessageError, match=r'positions_m of shape \(3, 3\)'):
        ma.path_from_trajectory(1.0, 'world', t_s, positions[:2])
    with pytest.raises(MessageError, match='strictly increasing t_s'):
        ma.path_from_trajectory(1.0, 'world', t_s[::-1], positions)
    bad = positions.copy()
    bad[1, 1] = np.nan
    with pytest.raises(MessageError, match='finite positions_m'):
        ma.path_from_trajectory(1.0, 'world', t_s, bad)
    msg = ma.path_from_trajectory(1.0, 'world', t_s, positions)
    msg.poses[2].header.frame_id = 'map'
    with pytest.raises(MessageError, match="frame 'world', got 'map' at pose 2"):
        ma.trajectory_from_path(msg)
    msg = ma.path_from_trajectory(1.0, 'world', t_s, positions)
    msg.poses[0].header.stamp = Time(sec=0, nanosec=500_000_000)
    with pytest.raises(MessageError, match='header stamp'):
        ma.trajectory_from_path(msg)


# --------------------------------------------------------------------------- markers


def rotation_from_quaternion(x, y, z, w):
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_chi2_quantile():
    assert ma.chi2_3_quantile(0.95) == pytest.approx(ma.CHI2_3_95, rel=1e-10)
    assert ma.chi2_3_quantile(0.5) == pytest.approx(2.365973884375338, rel=1e-10)
    with pytest.raises(MessageError, match=r'probability in \(0, 1\)'):
        ma.chi2_3_quantile(1.0)


def test_quaternion_from_rotation_matrix_all_branches(rng):
    for _ in range(200):
        q, r = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        quat = ma.quaternion_from_rotation_matrix(q)
        assert np.linalg.norm(quat) == pytest.approx(1.0) and quat[3] >= 0.0
        np.testing.assert_allclose(rotation_from_quaternion(*quat), q, atol=1e-12)
    for angle_axis in np.eye(3):  # 180 degree turns: w = 0, the x, y, z branches
        rot = 2.0 * np.outer(angle_axis, angle_axis) - np.eye(3)
        np.testing.assert_allclose(
            rotation_from_quaternion(*ma.quaternion_from_rotation_matrix(rot)), rot,
            atol=1e-12)


def test_marker_array_lines_and_ellipsoids(rng):
    t_s, means, cov = random_distribution(rng, n_steps=25)
    markers = ma.marker_array_from_distribution(3.0, 'world', means, cov,
                                                ellipsoid_stride=10).markers
    assert markers[0].action == Marker.DELETEALL
    lines = [m for m in markers if m.type == Marker.LINE_STRIP]
    spheres = [m for m in markers if m.type == Marker.SPHERE]
    assert [(m.ns, m.id) for m in lines] == [('prediction/mean', j) for j in range(3)]
    assert [(m.ns, m.id) for m in spheres] == [
        (f'prediction/covariance/{name}', k) for name in ('shoulder', 'elbow', 'wrist')
        for k in (0, 10, 20, 24)]
    assert all(m.header.frame_id == 'world' and m.header.stamp.sec == 3 for m in markers)
    for j, line in enumerate(lines):
        np.testing.assert_array_equal([[p.x, p.y, p.z] for p in line.points], means[:, j])
    chi2 = 7.814727903251178
    for sphere in spheres:
        j, k = ('shoulder', 'elbow', 'wrist').index(sphere.ns.split('/')[-1]), sphere.id
        o = sphere.pose.orientation
        rot = rotation_from_quaternion(o.x, o.y, o.z, o.w)
        semi_axes = np.array([sphere.scale.x, sphere.scale.y, sphere.scale.z]) / 2.0
        # The ellipsoid R diag(a^2) R^T is the chi2-scaled covariance ...
        np.testing.assert_allclose(rot @ np.diag(semi_axes**2) @ rot.T, chi2 * cov[k, j],
                                   atol=1e-12)
        # ... and the quaternion's axes are the eigenvectors (up to sign).
        eigenvalues, eigenvectors = np.linalg.eigh(cov[k, j])
        np.testing.assert_allclose(np.abs(np.sum(rot * eigenvectors, axis=0)), 1.0,
                                   atol=1e-9)
        np.testing.assert_allclose(semi_axes, np.sqrt(chi2 * eigenvalues), rtol=1e-12)
        np.testing.assert_array_equal(
            [sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z],
            means[k, j])
    no_clear = ma.marker_array_from_distribution(3.0, 'world', means[:, :1], cov[:, :1],
                                                 points=(2,), delete_all=False,
                                                 ellipsoid_stride=100, namespace='p1')
    assert [(m.ns, m.id) for m in no_clear.markers] == [
        ('p1/mean', 2), ('p1/covariance/wrist', 0), ('p1/covariance/wrist', 24)]
    assert ma.delete_all_marker_array().markers[0].action == Marker.DELETEALL


def test_marker_array_rejected(rng):
    t_s, means, cov = random_distribution(rng, n_steps=4)
    with pytest.raises(MessageError, match='ellipsoid_stride'):
        ma.marker_array_from_distribution(3.0, 'world', means, cov, ellipsoid_stride=0)
    bad = cov.copy()
    bad[0, 0, 1, 1] = -1.0
    with pytest.raises(MessageError, match='positive semi-definite'):
        ma.marker_array_from_distribution(3.0, 'world', means, bad)
    diameters, _ = ma.ellipsoid_from_covariance(np.zeros((3, 3)))
    np.testing.assert_array_equal(diameters, ma.MIN_ELLIPSOID_DIAMETER_M)


# --------------------------------------------------------------------------- converged/1


def converged(rng, n=40):
    t_s = np.linspace(0.0, 1.2, n)
    return ConvergedMovement(
        person_id='subject_01', target_id=2, q_start_rad=[1.6, 0.1, 0.4],
        q_end_rad=[1.9, 0.5, 1.3], duration_s=1.2, t_s=t_s,
        shoulder_m=rng.normal(size=(n, 3)), elbow_m=rng.normal(size=(n, 3)),
        wrist_m=rng.normal(size=(n, 3)), n_observations=35, kl_last=0.0021,
        stamp_s=1_700_000_000.5)


def test_converged_round_trip(rng):
    movement = converged(rng)
    msg = jm.string_from_converged(movement)
    assert isinstance(msg, String)
    data = json.loads(msg.data)
    assert data['schema'] == 'converged/1'
    assert sorted(data) == sorted(['schema', 'person_id', 'target_id', 'q_start', 'q_end',
                                   'duration_s', 'samples', 'n_observations', 'kl_last',
                                   'stamp'])
    assert sorted(data['samples']) == ['elbow', 'shoulder', 't', 'wrist']
    back = jm.converged_from_string(msg)
    for name in ('t_s', 'shoulder_m', 'elbow_m', 'wrist_m', 'q_start_rad', 'q_end_rad'):
        np.testing.assert_array_equal(getattr(back, name), getattr(movement, name))
    for name in ('person_id', 'target_id', 'duration_s', 'n_observations', 'kl_last',
                 'stamp_s'):
        assert getattr(back, name) == getattr(movement, name)
    assert jm.converged_from_json(msg.data.encode('utf-8')).person_id == 'subject_01'
    # From a ProMP rollout of the stacked shoulder, elbow and wrist (n, 9).
    mean = np.hstack([movement.shoulder_m, movement.elbow_m, movement.wrist_m])
    built = converged_movement_from_mean('subject_01', 2, [1.6, 0.1, 0.4], [1.9, 0.5, 1.3],
                                         movement.t_s, mean, 35, 0.0021, 1_700_000_000.5)
    assert jm.json_from_converged(built) == msg.data  # duration_s = t[-1] - t[0] = 1.2
    with pytest.raises(ConvergedError, match=r'mean_m of shape \(n, 9\)'):
        converged_movement_from_mean('p', 0, [0] * 3, [0] * 3, movement.t_s, mean[:, :6], 1,
                                     0.0, 0.0)


def test_converged_rejected(rng):
    good = converged(rng).to_dict()

    def text(change):
        data = json.loads(json.dumps(good))
        change(data)
        return json.dumps(data, separators=(',', ':'))

    def drop(key):
        return lambda d: d.pop(key)

    def put(key, value):
        return lambda d: d.__setitem__(key, value)

    def put_sample(key, value):
        return lambda d: d['samples'].__setitem__(key, value)

    cases = [
        (put('schema', 'converged/3'), SchemaVersionError,
         "unsupported schema version .converged/3.: this code reads 'converged/2' or "
         "'converged/1' only"),
        (put('schema', 'converged/0'), SchemaVersionError, 'unsupported schema version'),
        (put('schema', 'person_model/1'), JsonMessageError, "expected schema 'converged/2'"),
        (drop('schema'), JsonMessageError, "expected key 'schema'"),
        (drop('kl_last'), JsonMessageError, r"missing key\(s\) \['kl_last'\]"),
        (lambda d: d['samples'].pop('elbow'), JsonMessageError, 'samples.elbow'),
        (put('extra', 1), JsonMessageError, r"unknown key\(s\) \['extra'\]"),
        (put('target_id', '2'), JsonMessageError, 'target_id of JSON type integer, got string'),
        (put('target_id', 1.0), JsonMessageError, 'target_id of JSON type integer, got number'),
        (put('n_observations', True), JsonMessageError, 'integer, got boolean'),
        (put('duration_s', None), JsonMessageError, 'duration_s of JSON type number, got null'),
        (put('duration_s', 0.0), JsonMessageError, 'duration_s > 0'),
        (put('kl_last', -1e-3), JsonMessageError, 'kl_last >= 0'),
        (put('q_start', [1.0, 2.0]), JsonMessageError, 'q_start as 3 finite numbers'),
        (put('q_end', [1.0, 'a', 2.0]), JsonMessageError, r'q_end\[1\] of JSON type number'),
        (put('person_id', '../etc'), JsonMessageError, 'person_id of 1-64 characters'),
        (put('samples', []), JsonMessageError, 'samples of JSON type object, got array'),
        (put_sample('t', good['samples']['t'][::-1]), JsonMessageError,
         'strictly increasing samples.t'),
        (put_sample('wrist', good['samples']['wrist'][:-1]), JsonMessageError,
         r'samples.wrist of shape \(40, 3\)'),
        (put_sample('elbow', [[1.0, 2.0]] * 40), JsonMessageError,
         r'samples.elbow\[0\] as an array of 3 numbers, got an array of 2'),
        (put_sample('t', [0.0]), JsonMessageError, 'at least 2 samples'),
    ]
    for change, error, match in cases:
        with pytest.raises(error, match=match):
            jm.converged_from_json(text(change))
    valid = text(lambda d: None)
    with pytest.raises(JsonMessageError, match='JSON constant NaN'):
        jm.converged_from_json(valid.replace('"kl_last":0.0021', '"kl_last":NaN'))
    with pytest.raises(JsonMessageError, match='JSON constant -Infinity'):
        jm.converged_from_json(valid.replace('"duration_s":1.2', '"duration_s":-Infinity'))
    with pytest.raises(JsonMessageError, match='finite kl_last'):
        jm.converged_from_json(valid.replace('"kl_last":0.0021', '"kl_last":1e999'))
    marked = text(lambda d: d['samples']['wrist'][3].__setitem__(1, 12345.678))
    with pytest.raises(JsonMessageError, match=r'finite samples.wrist, got inf at index \(3, 1\)'):
        jm.converged_from_json(marked.replace('12345.678', '1e999'))
    with pytest.raises(JsonMessageError, match='at most 1000000 bytes, got 1000001'):
        jm.converged_from_json(' ' * 1_000_001)
    with pytest.raises(JsonMessageError, match='valid JSON'):
        jm.converged_from_json(valid[:-1])
    with pytest.raises(JsonMessageError, match='UTF-8'):
        jm.converged_from_json(b'\xff\xfe')
    with pytest.raises(JsonMessageError, match='UTF-8'):
        jm.converged_from_json(valid.encode('utf-16'))
    with pytest.raises(JsonMessageError, match='nesting depth'):
        jm.converged_from_json('[' * 100_000 + ']' * 100_000)
    multibyte = valid[:-1] + ' ' * (999_999 - len(valid)) + '\u00e9}'  # 1e6 characters
    assert len(multibyte) == 1_000_000
    with pytest.raises(JsonMessageError, match='at most 1000000 bytes, got 1000001'):
        jm.converged_from_json(multibyte)
    with pytest.raises(JsonMessageError, match="'stamp' twice"):
        jm.converged_from_json(valid[:-1] + ',"stamp":1.0}')
    with pytest.raises(JsonMessageError, match='JSON object, got array'):
        jm.converged_from_json('[]')
    with pytest.raises(JsonMessageError, match='str or bytes'):
        jm.converged_from_json(None)
    with pytest.raises(JsonMessageError, match='std_msgs/String'):
        jm.converged_from_string(valid)
    with pytest.raises(JsonMessageError, match='at most 1000000 bytes'):
        jm.json_from_converged(converged(rng, n=9_000))
    assert isinstance(JsonMessageError('x'), MessageError)  # one class to catch
    assert issubclass(MessageError, ValueError)


def test_drop_reason_names_the_kind_of_bad_json(rng):
    good = converged(rng).to_dict()
    cases = [
        (' ' * 1_000_001, 'oversized', 'at most 1000000 bytes'),
        (b' ' * 1_000_001, 'oversized', 'at most 1000000 bytes'),
        (json.dumps({**good, 'schema': 'converged/0'}), 'schema_version', "'converged/0'"),
        (json.dumps({**good, 'extra': 1}), 'unknown_fields', r"\['extra'\]"),
        (json.dumps({**good, 'samples': {**good['samples'], 'hand': []}}), 'unknown_fields',
         'samples.hand'),
        ('{"schema": "converged/1", "person_id": 3', 'invalid_message', 'valid JSON'),
        (json.dumps({k: v for k, v in good.items() if k != 'kl_last'}), 'invalid_message',
         'missing key.*kl_last'),
    ]
    for text, reason, message in cases:
        with pytest.raises(JsonMessageError, match=message) as info:
            jm.converged_from_json(text)
        assert jm.drop_reason(info.value) == reason, text[:80]


# --------------------------------------------------------------------------- person_model/1


@pytest.fixture(scope='module')
def person_model():
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(1.2, 2.3, 4), rng.uniform(-0.2, 0.9, 4),
                         rng.uniform(0.3, 2.0, 4)] * 2)
    alpha = rng.dirichlet(np.ones(5), 4)
    population = WeightGpr(optimize=False).fit(x, alpha)
    model = PersonModel.new('subject_01', population, 0.30, 0.27, stamp=100.0)
    return model.update(x[0, :3], x[0, 3:], alpha[0], stamp=101.0)


def test_person_model_round_trip(person_model):
    msg = jm.string_from_person_model(person_model)
    assert json.loads(msg.data)['schema'] == 'person_model/2'
    back = jm.person_model_from_string(msg)
    assert (back.person_id, back.version, back.stamp) == ('subject_01', 1, 101.0)
    q_start, q_end = [1.7, 0.3, 1.0], [1.9, 0.4, 1.5]
    np.testing.assert_allclose(back.predict(q_start, q_end),
                               person_model.predict(q_start, q_end), rtol=0, atol=1e-12)
    content = jm.person_model_dict_from_json(msg.data)
    assert (content['person_id'], content['version']) == ('subject_01', 1)


def test_person_model_rejected(person_model):
    data = person_model.to_dict()
    with pytest.raises(SchemaVersionError, match="'person_model/3'"):
        jm.person_model_from_json(json.dumps({**data, 'schema': 'person_model/3'}))
    with pytest.raises(JsonMessageError, match="expected schema 'person_model/2'"):
        jm.person_model_dict_from_json(json.dumps({**data, 'schema': 'converged/1'}))
    with pytest.raises(JsonMessageError, match='invalid person_model/2: .*version >= 0'):
        jm.person_model_from_json(json.dumps({**data, 'version': -1}))
    with pytest.raises(JsonMessageError, match='invalid person_model/2'):
        jm.person_model_dict_from_json(json.dumps({**data, 'person_id': 5}))
    with pytest.raises(JsonMessageError, match='JSON constant NaN'):
        jm.person_model_from_json(json.dumps(data).replace('"stamp": 101.0', '"stamp": NaN'))
    with pytest.raises(JsonMessageError, match='at most 5000000 bytes'):
        jm.person_model_from_json(' ' * 5_000_001)
    with pytest.raises(JsonMessageError, match='PersonModel'):
        jm.json_from_person_model(data)


# --------------------------------------------------------------------------- prediction/info


def test_prediction_info_round_trip_and_rejections():
    info = jm.PredictionInfo(person_id='subject_01', movement_id=4, phase=0.42,
                             target_probabilities=(0.25, 0.75), model_version=3,
                             status='predicting', stamp_s=1_700_000_000.5)
    msg = jm.string_from_prediction_info(info)
    data = json.loads(msg.data)
    assert data == {'schema': 'prediction_info/1', 'person_id': 'subject_01',
                    'movement_id': 4, 'phase': 0.42, 'target_probabilities': [0.25, 0.75],
                    'model_version': 3, 'status': 'predicting', 'stamp': 1_700_000_000.5}
    assert jm.prediction_info_from_string(msg) == info
    idle = jm.PredictionInfo('subject_01', None, None, (), None, 'idle', 0.0)
    assert jm.prediction_info_from_json(jm.json_from_prediction_info(idle)) == idle
    with pytest.raises(JsonMessageError, match=r'phase in \[0, 1\]'):
        jm.PredictionInfo('p', 1, 1.5, (1.0,), None, 'predicting', 0.0)
    with pytest.raises(JsonMessageError, match='summing to 1'):
        jm.PredictionInfo('p', 1, 0.5, (0.5, 0.6), None, 'predicting', 0.0)
    with pytest.raises(JsonMessageError, match='finite target_probabilities'):
        jm.PredictionInfo('p', 1, 0.5, (math.nan,), None, 'predicting', 0.0)
    with pytest.raises(JsonMessageError, match='status matching'):
        jm.PredictionInfo('p', 1, 0.5, (), None, 'Predicting!', 0.0)
    with pytest.raises(JsonMessageError, match='movement_id of JSON type integer or null'):
        jm.prediction_info_from_json(json.dumps({**data, 'movement_id': 'four'}))
    with pytest.raises(SchemaVersionError, match='prediction_info/2'):
        jm.prediction_info_from_json(json.dumps({**data, 'schema': 'prediction_info/2'}))


def test_the_public_names_import_from_the_package():
    for name in ma.__all__:
        assert getattr(ma, name) is not None, name
    assert {'point_cloud_from_distribution', 'distribution_from_point_cloud',
            'string_from_converged', 'converged_from_string', 'read_pose_bag',
            'MessageError'} <= set(ma.__all__)


def test_adapters_import_no_rclpy_node():
    """msg_adapters use message classes only: no rclpy node, executor or context."""
    script = ('import sys\n'
              'import msg_adapters\n'
              'print(sorted(m for m in sys.modules if m.startswith("rclpy")))\n')
    result = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                            check=False)
    assert result.returncode == 0, result.stderr
    loaded = result.stdout.strip().splitlines()[-1]
    assert 'rclpy.node' not in loaded and 'rclpy.executors' not in loaded, loaded
