"""Frames of the input messages: the world frame, one tracker frame and a static transform.

Poses are accepted in the world frame, or in one tracker frame whose pose in the world is
known (the ``input.frame_to_world`` parameter, or a ``/tf_static`` transform): points in it
are mapped to the world as ``p_world = R p + t``. Anything else raises
:class:`WrongFrameError` naming the frame and the frames accepted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from msg_adapters.checks import check_finite, float_array
from msg_adapters.errors import MessageError


class WrongFrameError(MessageError):
    """A message is in a frame that is neither the world frame nor the known tracker frame."""


class NonFiniteInputError(MessageError):
    """An input message holds NaN or Inf where a position or joint angle should be."""


def rotation_from_quaternion_xyzw(quaternion_xyzw: ArrayLike) -> NDArray[np.float64]:
    """Return the rotation matrix (3, 3) of a unit quaternion ``(x, y, z, w)`` (REP-103).

    Raises
    ------
    MessageError
        On another shape, a non-finite value or a norm far from 1 (more than 1e-3 off).
    """
    q = float_array(quaternion_xyzw, 'quaternion_xyzw')
    if q.shape != (4,):
        raise MessageError(f'expected a quaternion (x, y, z, w), got shape {q.shape}')
    check_finite(q, 'quaternion_xyzw')
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise MessageError(f'expected a unit quaternion (x, y, z, w), got norm {norm:.6g}')
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class FrameTransform:
    """Which frames an input may be in, and the tracker frame's pose in the world.

    Attributes
    ----------
    world_frame : str
        The world frame (the node's ``frame_id``); points in it pass unchanged.
    tracker_frame : str
        A second accepted frame; '' = none.
    rotation : numpy.ndarray, shape (3, 3)
        Orientation of the tracker frame in the world.
    translation_m : numpy.ndarray, shape (3,)
        Origin of the tracker frame in the world, m.
    """

    world_frame: str
    tracker_frame: str = ''
    rotation: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    translation_m: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_pose(cls, world_frame: str, tracker_frame: str,
                  pose_xyz_qxyzw: ArrayLike) -> FrameTransform:
        """Build it from the tracker frame's pose ``x, y, z (m), qx, qy, qz, qw`` in the world."""
        pose = float_array(pose_xyz_qxyzw, 'frame_to_world')
        if pose.shape != (7,):
            raise MessageError(f'expected frame_to_world as x, y, z, qx, qy, qz, qw (7 numbers), '
                               f'got {pose.size}')
        check_finite(pose, 'frame_to_world')
        return cls(world_frame, tracker_frame, rotation_from_quaternion_xyzw(pose[3:]),
                   pose[:3].copy())

    @property
    def accepted(self) -> str:
        """The accepted frames, for error messages."""
        if not self.tracker_frame:
            return repr(self.world_frame)
        return f'{self.world_frame!r} or {self.tracker_frame!r}'

    def to_world(self, frame_id: str, points_m: ArrayLike) -> NDArray[np.float64]:
        """Return points (..., 3) given in ``frame_id`` in the world frame, m.

        Raises
        ------
        WrongFrameError
            If ``frame_id`` is neither the world nor the tracker frame, naming it.
        """
        points = np.asarray(points_m, dtype=np.float64)
        if frame_id == self.world_frame:
            return points
        if self.tracker_frame and frame_id == self.tracker_frame:
            return points @ self.rotation.T + self.translation_m
        raise WrongFrameError(f'message in frame {frame_id!r}: expected {self.accepted} '
                              '(set input.tracker_frame and input.frame_to_world for another)')
