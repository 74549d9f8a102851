"""``geometry_msgs/PoseStamped``: one tracked point's position sample, in and out.

The readers take rclpy messages, rosbags messages (from a bag, :mod:`msg_adapters.bag_io`)
and, for the realtime path, the serialized CDR bytes of a raw subscription.
"""

from __future__ import annotations

import struct

from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
import numpy as np
from numpy.typing import ArrayLike, NDArray
from std_msgs.msg import Header

from msg_adapters.checks import check_finite, check_frame_id, check_message_type, float_array
from msg_adapters.errors import MessageError, StampError
from msg_adapters.stamps import NS_PER_S, seconds_from_stamp, stamp_from_seconds


def position_from_pose_stamped(msg: PoseStamped) -> tuple[float, NDArray[np.float64], str]:
    """Read one position sample from a ``geometry_msgs/PoseStamped``.

    Returns
    -------
    t_s : float
        Header stamp, s.
    position_m : numpy.ndarray, shape (3,), float64
        Position, m.
    frame_id : str
        Header frame id.

    Raises
    ------
    MessageError
        On another message type, an empty frame id, a bad stamp or a non-finite position.
    """
    check_message_type(msg, PoseStamped, 'geometry_msgs/msg/PoseStamped')
    frame_id = check_frame_id(msg.header.frame_id)
    t_s = seconds_from_stamp(msg.header.stamp)
    p = msg.pose.position
    position = np.array([p.x, p.y, p.z], dtype=np.float64)
    check_finite(position, 'pose.position')
    return t_s, position, frame_id


# CDR (XCDR1, little endian) of geometry_msgs/PoseStamped: a 4-byte encapsulation header,
# then header.stamp (int32 sec, uint32 nanosec), header.frame_id (uint32 length with the
# NUL, the bytes), padding to 8 (counted from the end of the encapsulation header), then
# pose.position x, y, z and pose.orientation x, y, z, w (doubles).
_CDR_LE = b'\x00\x01'
_POSE_HEAD = struct.Struct('<iII')
_POSE_POSITION = struct.Struct('<3d')


def pose_sample_from_serialized(data: bytes) -> tuple[int, NDArray[np.float64], str]:
    """Read one position sample from a SERIALIZED ``geometry_msgs/PoseStamped``.

    :func:`position_from_pose_stamped` with the stamp in integer ns, the same checks, and
    straight from the CDR bytes of a raw subscription (``create_subscription(...,
    raw=True)``): building the rclpy message costs more than the rest of the sample's path.

    Raises
    ------
    MessageError
        Not little-endian CDR of a PoseStamped (truncated, bad string), an empty frame id,
        a bad stamp (:class:`StampError`) or a non-finite position.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f'expected serialized bytes, got {type(data).__name__}')
    if len(data) < 16 + 56 or bytes(data[:2]) != _CDR_LE:
        raise MessageError(f'expected a little-endian CDR PoseStamped, got {len(data)} bytes '
                           f'starting {bytes(data[:4])!r}')
    sec, nanosec, length = _POSE_HEAD.unpack_from(data, 4)
    end = 16 + length
    body = 4 + -(-(end - 4) // 8) * 8
    if length < 1 or body + 56 > len(data) or data[end - 1] != 0:
        raise MessageError(f'expected a PoseStamped, got {len(data)} bytes with a frame id '
                           f'of {length} bytes')
    try:
        frame_id = bytes(data[16:end - 1]).decode('utf-8')
    except UnicodeDecodeError as err:
        raise MessageError(f'expected a UTF-8 frame_id, got {err}') from err
    check_frame_id(frame_id)
    if sec < 0:
        raise StampError(f'expected stamp.sec >= 0, got {sec}')
    if nanosec >= NS_PER_S:
        raise StampError(f'expected stamp.nanosec < {NS_PER_S}, got {nanosec}')
    position = np.array(_POSE_POSITION.unpack_from(data, body), dtype=np.float64)
    check_finite(position, 'pose.position')
    return sec * NS_PER_S + nanosec, position, frame_id


def pose_stamped_from_position(t_s: float, position_m: ArrayLike, frame_id: str) -> PoseStamped:
    """Build a ``geometry_msgs/PoseStamped`` at a position with identity orientation.

    Parameters
    ----------
    t_s : float
        Header stamp, s.
    position_m : array_like, shape (3,)
        Position, m.
    frame_id : str
        Header frame id.
    """
    position = float_array(position_m, 'position_m')
    if position.shape != (3,):
        raise MessageError(f'expected position_m of shape (3,), got {position.shape}')
    check_finite(position, 'position_m')
    header = Header(stamp=stamp_from_seconds(t_s), frame_id=check_frame_id(frame_id))
    x, y, z = position.tolist()
    return PoseStamped(header=header, pose=Pose(position=Point(x=x, y=y, z=z),
                                                orientation=Quaternion(w=1.0)))
