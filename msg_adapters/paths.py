"""``nav_msgs/Path`` of a predicted mean: each pose stamped with its absolute time.

``prediction/wrist_path`` and ``prediction/elbow_path``: pose k at ``stamp + t_s[k]``,
position in metres, identity orientation. :func:`serialized_path_from_trajectory` gives the
same message as CDR bytes from a template (:mod:`msg_adapters.cdr`).
"""

from __future__ import annotations

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from numpy.typing import ArrayLike, NDArray
from std_msgs.msg import Header

from msg_adapters.cdr import double_sentinel, int_sentinel, serialized_template, stamp_ints
from msg_adapters.checks import (
    check_finite, check_frame_id, check_message_type, check_positions, check_step_times,
)
from msg_adapters.errors import MessageError, StampError
from msg_adapters.stamps import (
    MAX_STAMP_NS, nanoseconds_from_stamp, NS_PER_S, seconds_from_nanoseconds, stamp_from_seconds,
)


def _path_inputs(stamp_s: float, frame_id: str, t_s: ArrayLike, positions_m: ArrayLike
                 ) -> tuple[str, int, NDArray[np.float64], NDArray[np.int64]]:
    """Check the path arguments; return frame id, header stamp, positions, pose stamps (ns)."""
    frame_id = check_frame_id(frame_id)
    stamp_ns = nanoseconds_from_stamp(stamp_from_seconds(stamp_s))
    t = check_step_times(t_s, min_steps=0)
    positions = check_positions(positions_m)
    if positions.shape[0] != t.shape[0]:
        raise MessageError(
            f'expected positions_m of shape ({t.shape[0]}, 3) (one per t_s), got '
            f'{positions.shape}')
    pose_ns = stamp_ns + np.round(t * NS_PER_S).astype(np.int64)
    if pose_ns.size and int(pose_ns[-1]) > MAX_STAMP_NS:
        raise StampError(f'expected pose stamps below 2**31 s, got {int(pose_ns[-1])} ns')
    return frame_id, stamp_ns, positions, pose_ns


def _pose_stamped(frame_id: str, sec: int, nanosec: int, x: float, y: float,
                  z: float) -> PoseStamped:
    """Return a pose at (x, y, z) m, identity orientation, stamped ``sec``, ``nanosec``."""
    # Filling a default-constructed message costs half of building it from keyword
    # sub-messages.
    pose = PoseStamped()
    pose.header.frame_id = frame_id
    pose.header.stamp.sec, pose.header.stamp.nanosec = sec, nanosec
    point = pose.pose.position
    point.x, point.y, point.z = x, y, z
    pose.pose.orientation.w = 1.0
    return pose


def path_from_trajectory(stamp_s: float, frame_id: str, t_s: ArrayLike,
                         positions_m: ArrayLike) -> Path:
    """Build a ``nav_msgs/Path`` of a predicted mean with absolute future stamps.

    Parameters
    ----------
    stamp_s : float
        ``header.stamp`` (time of the newest observation used), s.
    frame_id : str
        World frame, for the path and every pose.
    t_s : array_like, shape (n,)
        Seconds after ``stamp_s``, >= 0, strictly increasing; pose k is stamped
        ``stamp_s + t_s[k]`` (added in integer ns).
    positions_m : array_like, shape (n, 3)
        Positions, m; orientations are identity. ``n = 0`` gives an empty path.
    """
    frame_id, _, positions, pose_ns = _path_inputs(stamp_s, frame_id, t_s, positions_m)
    header = Header(stamp=stamp_from_seconds(stamp_s), frame_id=frame_id)
    secs, nanosecs = np.divmod(pose_ns, NS_PER_S)
    return Path(header=header, poses=[
        _pose_stamped(frame_id, sec, nanosec, *xyz)
        for sec, nanosec, xyz in zip(secs.tolist(), nanosecs.tolist(), positions.tolist())])


def trajectory_from_path(msg: Path) -> tuple[float, str, NDArray[np.float64],
                                             NDArray[np.float64]]:
    """Read a ``nav_msgs/Path`` with absolute pose stamps (inverse of the builder).

    Returns ``(stamp_s, frame_id, t_s, positions_m)``: the header stamp, s; the header frame
    id; pose stamps minus the header stamp, s, shape (n,); positions, m, shape (n, 3).

    Raises
    ------
    MessageError
        On a pose in another frame (an empty pose frame id means the path's), stamps
        before the header stamp or not increasing, or non-finite positions.
    """
    check_message_type(msg, Path, 'nav_msgs/msg/Path')
    frame_id = check_frame_id(msg.header.frame_id)
    stamp_ns = nanoseconds_from_stamp(msg.header.stamp)
    n = len(msg.poses)
    offsets_ns = np.empty(n, dtype=np.int64)
    positions = np.empty((n, 3), dtype=np.float64)
    for k, pose in enumerate(msg.poses):
        if pose.header.frame_id not in ('', frame_id):
            raise MessageError(
                f'expected every pose in frame {frame_id!r}, got {pose.header.frame_id!r} at '
                f'pose {k}')
        offsets_ns[k] = nanoseconds_from_stamp(pose.header.stamp) - stamp_ns
        p = pose.pose.position
        positions[k] = (p.x, p.y, p.z)
    t = check_step_times(offsets_ns / NS_PER_S, name='pose stamps - header stamp (s)',
                         min_steps=0)
    check_finite(positions, 'pose positions')
    return seconds_from_nanoseconds(stamp_ns), frame_id, t, positions


def serialized_path_from_trajectory(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                    positions_m: ArrayLike) -> bytes:
    """Return the serialized ``nav_msgs/Path`` that :func:`path_from_trajectory` builds.

    Same parameters, checks and errors, for ``Publisher.publish``. Padding bytes may differ
    from rclpy's own serialization; the deserialized messages are equal.
    """
    frame_id, stamp_ns, positions, pose_ns = _path_inputs(stamp_s, frame_id, t_s, positions_m)
    n = positions.shape[0]

    def build():
        path = Path()
        path.header.frame_id = frame_id
        path.header.stamp.sec, path.header.stamp.nanosec = int_sentinel(0), int_sentinel(1)
        path.poses = [_pose_stamped(frame_id, int_sentinel(2 + 2 * k), int_sentinel(3 + 2 * k),
                                    *(double_sentinel(3 * k + i) for i in range(3)))
                      for k in range(n)]
        return path, 3 * n, 2 + 2 * n

    template = serialized_template(('path', frame_id, n), build)
    ints = stamp_ints(np.concatenate([[stamp_ns], pose_ns]))
    return template.fill(positions.reshape(-1), ints)
