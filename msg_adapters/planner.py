"""Prediction outputs a planner reads without this package: standard trajectory messages.

- ``prediction/trajectory``: ``trajectory_msgs/MultiDOFJointTrajectory``, joints
  ``shoulder``, ``elbow``, ``wrist``; one point per predicted step, ``time_from_start`` the
  step's time after ``header.stamp`` (the prediction's stamp, so a point's absolute time is
  ``header.stamp + time_from_start``), each joint's ``transforms`` entry the predicted mean
  position in ``header.frame_id`` (the world frame), identity rotation.
- ``prediction/joint_trajectory``: ``trajectory_msgs/JointTrajectory`` of the arm model's
  ``q1``, ``q2``, ``q3`` (rad, :mod:`ioc_worker.arm_model`): per step the observation
  transform of the predicted mean (Sec. 3.2.3), a left arm mirrored into the right-arm
  model; ``header.frame_id`` the world frame (the model's axes at the shoulder).
- ``prediction/elbow_wrist_covariance``: ``sensor_msgs/PointCloud2``, one point per step:
  ``t`` (FLOAT32, s after ``header.stamp``) and the upper triangle, row by row, of the 6x6
  covariance of (elbow x, y, z, wrist x, y, z) as FLOAT64 fields ``c00``, ``c01``, ...,
  ``c55`` (m^2, 21 fields, offsets 8, 16, ...; ``point_step`` 176). The 3x3 blocks on its
  diagonal are those of ``prediction/distribution``; the off-diagonal block is the
  elbow-wrist cross-covariance that the distribution's per-point layout cannot hold.
"""

from __future__ import annotations

from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Quaternion, Transform, Vector3
import numpy as np
from numpy.typing import ArrayLike, NDArray
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from trajectory_msgs.msg import (
    JointTrajectory, JointTrajectoryPoint, MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint,
)

from ioc_worker.arm_model import observe_joint_angles
from msg_adapters.cdr import double_sentinel, int_sentinel, serialized_template, stamp_ints
from msg_adapters.checks import (
    check_finite, check_frame_id, check_message_type, check_step_times, float_array,
    POINT_NAMES,
)
from msg_adapters.errors import MessageError, PointCloudLayoutError
from msg_adapters.stamps import (
    nanoseconds_from_seconds, NS_PER_S, seconds_from_stamp, stamp_from_seconds,
)

ARM_JOINT_NAMES = ('q1', 'q2', 'q3')
_UPPER = [(i, j) for i in range(6) for j in range(i, 6)]
COVARIANCE_FIELDS = ('t',) + tuple(f'c{i}{j}' for i, j in _UPPER)
COVARIANCE_POINT_STEP = 8 + 8 * len(_UPPER)
COVARIANCE_DTYPE = np.dtype({
    'names': list(COVARIANCE_FIELDS),
    'formats': ['<f4'] + ['<f8'] * len(_UPPER),
    'offsets': [0] + [8 + 8 * i for i in range(len(_UPPER))],
    'itemsize': COVARIANCE_POINT_STEP,
})


def _duration(t_s: float) -> Duration:
    sec, nanosec = divmod(int(round(t_s * NS_PER_S)), NS_PER_S)
    return Duration(sec=sec, nanosec=nanosec)


def _seconds(duration: Duration) -> float:
    return duration.sec + duration.nanosec / NS_PER_S


def _check_means(t_s: ArrayLike, means_m: ArrayLike) -> tuple[NDArray, NDArray]:
    t = check_step_times(t_s)
    means = float_array(means_m, 'means_m')
    if means.shape != (t.size, 3, 3):
        raise MessageError(f'expected means_m of shape ({t.size}, 3, 3), got {means.shape}')
    check_finite(means, 'means_m')
    return t, means


def multi_dof_trajectory_from_prediction(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                         means_m: ArrayLike) -> MultiDOFJointTrajectory:
    """Build ``prediction/trajectory`` from step times (n,) s and means (n, 3, 3) m."""
    t, means = _check_means(t_s, means_m)
    header = Header(stamp=stamp_from_seconds(stamp_s), frame_id=check_frame_id(frame_id))
    identity = Quaternion(w=1.0)
    points = [MultiDOFJointTrajectoryPoint(
        transforms=[Transform(translation=Vector3(x=x, y=y, z=z), rotation=identity)
                    for x, y, z in step.tolist()],
        time_from_start=_duration(float(tk))) for tk, step in zip(t, means)]
    return MultiDOFJointTrajectory(header=header, joint_names=list(POINT_NAMES),
                                   points=points)


def _template_ints(stamp_s: float, t: NDArray[np.float64]) -> NDArray[np.int64]:
    """Stamp (sec, nanosec) then every step's time_from_start (sec, nanosec)."""
    steps = np.rint(t * NS_PER_S).astype(np.int64)
    return np.concatenate([stamp_ints(np.array([nanoseconds_from_seconds(stamp_s)])),
                           stamp_ints(steps)])


def _sentinel_header(frame_id: str) -> Header:
    return Header(stamp=Time(sec=int_sentinel(0), nanosec=int_sentinel(1)),
                  frame_id=check_frame_id(frame_id))


def _sentinel_duration(k: int) -> Duration:
    return Duration(sec=int_sentinel(2 + 2 * k), nanosec=int_sentinel(3 + 2 * k))


def serialized_multi_dof_trajectory_from_prediction(stamp_s: float, frame_id: str,
                                                    t_s: ArrayLike, means_m: ArrayLike) -> bytes:
    """Return the CDR bytes of :func:`multi_dof_trajectory_from_prediction`'s message.

    The same message (and checks), for ``Publisher.publish``: from a template per frame id
    and step count (:mod:`msg_adapters.cdr`), far cheaper than building the message.
    """
    t, means = _check_means(t_s, means_m)
    n = t.size

    def build():
        identity = Quaternion(w=1.0)
        points = [MultiDOFJointTrajectoryPoint(
            transforms=[Transform(translation=Vector3(
                x=double_sentinel(9 * k + 3 * j), y=double_sentinel(9 * k + 3 * j + 1),
                z=double_sentinel(9 * k + 3 * j + 2)), rotation=identity) for j in range(3)],
            time_from_start=_sentinel_duration(k)) for k in range(n)]
        msg = MultiDOFJointTrajectory(header=_sentinel_header(frame_id),
                                      joint_names=list(POINT_NAMES), points=points)
        return msg, 9 * n, 2 + 2 * n

    template = serialized_template(('multi_dof_trajectory', frame_id, n), build)
    return template.fill(means.reshape(-1), _template_ints(stamp_s, t))


def serialized_joint_trajectory_from_prediction(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                                means_m: ArrayLike, side: str) -> bytes:
    """Return the CDR bytes of :func:`joint_trajectory_from_prediction`'s message."""
    t, means = _check_means(t_s, means_m)
    q = joint_angles_from_means(means, side)
    n = t.size

    def build():
        points = [JointTrajectoryPoint(
            positions=[double_sentinel(3 * k + j) for j in range(3)],
            time_from_start=_sentinel_duration(k)) for k in range(n)]
        msg = JointTrajectory(header=_sentinel_header(frame_id),
                              joint_names=list(ARM_JOINT_NAMES), points=points)
        return msg, 3 * n, 2 + 2 * n

    template = serialized_template(('joint_trajectory', frame_id, n), build)
    return template.fill(q.reshape(-1), _template_ints(stamp_s, t))


def prediction_from_multi_dof_trajectory(
        msg: MultiDOFJointTrajectory) -> tuple[float, str, NDArray[np.float64],
                                               NDArray[np.float64]]:
    """Read ``prediction/trajectory``: (stamp s, frame id, t (n,) s, means (n, 3, 3) m)."""
    check_message_type(msg, MultiDOFJointTrajectory,
                       'trajectory_msgs/msg/MultiDOFJointTrajectory')
    if list(msg.joint_names) != list(POINT_NAMES):
        raise MessageError(f'expected joints {list(POINT_NAMES)}, got {list(msg.joint_names)}')
    t = np.array([_seconds(p.time_from_start) for p in msg.points])
    means = np.array([[[tr.translation.x, tr.translation.y, tr.translation.z]
                       for tr in p.transforms] for p in msg.points]).reshape(-1, 3, 3)
    return seconds_from_stamp(msg.header.stamp), msg.header.frame_id, t, means


def joint_angles_from_means(means_m: ArrayLike, side: str) -> NDArray[np.float64]:
    """Return the arm model's q1..q3 (n, 3) rad of predicted means (n, 3, 3) m."""
    means = float_array(means_m, 'means_m')
    return observe_joint_angles(means[:, 0], means[:, 1], means[:, 2], side=side).q_rad


def joint_trajectory_from_prediction(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                     means_m: ArrayLike, side: str) -> JointTrajectory:
    """Build ``prediction/joint_trajectory``: q1..q3 of each step's mean (module docstring)."""
    t, means = _check_means(t_s, means_m)
    q = joint_angles_from_means(means, side)
    header = Header(stamp=stamp_from_seconds(stamp_s), frame_id=check_frame_id(frame_id))
    points = [JointTrajectoryPoint(positions=row, time_from_start=_duration(float(tk)))
              for tk, row in zip(t, q.tolist())]
    return JointTrajectory(header=header, joint_names=list(ARM_JOINT_NAMES), points=points)


def angles_from_joint_trajectory(
        msg: JointTrajectory) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Read ``prediction/joint_trajectory``: (stamp s, t (n,) s, q (n, 3) rad)."""
    check_message_type(msg, JointTrajectory, 'trajectory_msgs/msg/JointTrajectory')
    if list(msg.joint_names) != list(ARM_JOINT_NAMES):
        raise MessageError(f'expected joints {list(ARM_JOINT_NAMES)}, got '
                           f'{list(msg.joint_names)}')
    t = np.array([_seconds(p.time_from_start) for p in msg.points])
    q = np.array([list(p.positions) for p in msg.points], dtype=np.float64).reshape(-1, 3)
    return seconds_from_stamp(msg.header.stamp), t, q


def _covariance_fields() -> list[PointField]:
    return [PointField(name=name, offset=COVARIANCE_DTYPE.fields[name][1],
                       datatype=PointField.FLOAT32 if name == 't' else PointField.FLOAT64,
                       count=1) for name in COVARIANCE_FIELDS]


def point_cloud_from_elbow_wrist_covariance(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                            covariances_m2: ArrayLike) -> PointCloud2:
    """Build ``prediction/elbow_wrist_covariance`` from t (n,) s and (n, 6, 6) m^2."""
    t = check_step_times(t_s)
    cov = float_array(covariances_m2, 'covariances_m2')
    if cov.shape != (t.size, 6, 6):
        raise MessageError(f'expected covariances of shape ({t.size}, 6, 6), got {cov.shape}')
    check_finite(cov, 'covariances_m2')
    if not np.allclose(cov, np.swapaxes(cov, 1, 2), rtol=0.0,
                       atol=1e-12 + 1e-9 * float(np.abs(cov).max())):
        raise MessageError('expected symmetric elbow-wrist covariances')
    records = np.zeros(t.size, dtype=COVARIANCE_DTYPE)
    records['t'] = t
    for i, j in _UPPER:
        records[f'c{i}{j}'] = cov[:, i, j]
    msg = PointCloud2(
        header=Header(stamp=stamp_from_seconds(stamp_s), frame_id=check_frame_id(frame_id)),
        height=1, width=t.size, fields=_covariance_fields(), is_bigendian=False,
        point_step=COVARIANCE_POINT_STEP, row_step=COVARIANCE_POINT_STEP * t.size,
        is_dense=True)
    msg.data = records.tobytes()
    return msg


def elbow_wrist_covariance_from_point_cloud(
        msg: PointCloud2) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Read ``prediction/elbow_wrist_covariance``: (stamp s, t (n,) s, (n, 6, 6) m^2)."""
    check_message_type(msg, PointCloud2, 'sensor_msgs/msg/PointCloud2')
    fields = [(f.name, f.offset, f.datatype) for f in msg.fields]
    expected = [(f.name, f.offset, f.datatype) for f in _covariance_fields()]
    if fields != expected or msg.point_step != COVARIANCE_POINT_STEP:
        raise PointCloudLayoutError('expected the elbow-wrist covariance layout (t, c00 .. '
                                    f'c55), got fields {[f[0] for f in fields]}')
    data = bytes(msg.data)
    if len(data) != msg.width * msg.height * COVARIANCE_POINT_STEP:
        raise PointCloudLayoutError(f'expected {msg.width * COVARIANCE_POINT_STEP} bytes, got '
                                    f'{len(data)}')
    records = np.frombuffer(data, dtype=COVARIANCE_DTYPE)
    cov = np.empty((records.size, 6, 6))
    for i, j in _UPPER:
        cov[:, i, j] = cov[:, j, i] = records[f'c{i}{j}']
    return seconds_from_stamp(msg.header.stamp), records['t'].astype(np.float64), cov
