"""Standard input messages -> the joint samples the predictor assembles into frames.

Every reader here returns what the ``shoulder/pose``, ``elbow/pose`` and ``wrist/pose``
topics give: a list of ``(joint, stamp in ns, position in the world frame (3,) m)``, joint
one of ``'shoulder'``, ``'elbow'``, ``'wrist'``, the stamp from the message's header. The
predictor node hands each to :class:`hybrid_predictor.assembly.SampleAssembler`, so every
input gets the same stamp matching and frame checks. The frame of the message is checked
(:class:`~msg_adapters.frames.FrameTransform`: world frame, or the tracker frame with its
static transform); a non-finite value raises
:class:`~msg_adapters.frames.NonFiniteInputError`; :func:`input_drop_reason` names the
count a node files a refused message under.

- ``geometry_msgs/PoseArray`` of a skeleton (:func:`joint_samples_from_pose_array`): one
  pose per joint, in the order of a parameter naming each (``'shoulder'``, ``'elbow'``,
  ``'wrist'`` are used, any other name is skipped), as ros2_prescyent takes a skeleton.
- ``sensor_msgs/JointState`` in the arm model's joints (:func:`joint_samples_from_joint_state`):
  ``q1``, ``q2``, ``q3`` (rad, :mod:`ioc_worker.arm_model`) and the shoulder as prismatic
  ``shoulder_x``, ``shoulder_y``, ``shoulder_z`` (m, in ``header.frame_id``; an empty
  frame id is the world frame), or a fixed shoulder position; elbow and wrist follow from
  the arm model's kinematics with the node's segment lengths, mirrored for a left arm.
- ``tf2_msgs/TFMessage`` (:func:`joint_samples_from_tf`): a transform per joint frame,
  whose parent must be an accepted frame; transforms of other child frames are skipped (a
  ``/tf`` topic carries a whole robot). On ``/tf_static``,
  :func:`frame_transform_from_tf` reads the tracker frame's pose in the world. The reader
  takes rclpy and rosbags messages alike and imports no ``tf2_msgs``.
"""

from __future__ import annotations

from typing import Any, Sequence

from geometry_msgs.msg import Point, Pose, PoseArray, Quaternion
import numpy as np
from numpy.typing import ArrayLike, NDArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Header

from ioc_worker.arm_model import forward_kinematics, world_from_model
from msg_adapters.checks import check_frame_id, check_message_type, float_array
from msg_adapters.errors import MessageError
from msg_adapters.frames import FrameTransform, NonFiniteInputError, WrongFrameError
from msg_adapters.stamps import nanoseconds_from_stamp, stamp_from_nanoseconds

JOINTS = ('shoulder', 'elbow', 'wrist')
ARM_JOINT_NAMES = ('q1', 'q2', 'q3')
SHOULDER_JOINT_NAMES = ('shoulder_x', 'shoulder_y', 'shoulder_z')
TF_TYPE = 'tf2_msgs/msg/TFMessage'

JointSample = tuple[str, int, NDArray[np.float64]]


def check_joint_order(joint_order: Sequence[str]) -> dict[str, int]:
    """Return the index of shoulder, elbow and wrist in a skeleton's joint names.

    Raises
    ------
    MessageError
        Unless each of the three appears exactly once.
    """
    names = list(joint_order)
    index = {}
    for joint in JOINTS:
        if names.count(joint) != 1:
            raise MessageError(f'expected {joint!r} exactly once in the skeleton joint order, '
                               f'got {names}')
        index[joint] = names.index(joint)
    return index


def _finite_position(values: ArrayLike, what: str) -> NDArray[np.float64]:
    position = float_array(values, what)
    if not np.isfinite(position).all():
        raise NonFiniteInputError(f'expected finite {what}, got {position.tolist()}')
    return position


def _header(msg: Any) -> tuple[int, str]:
    """Return (stamp ns, frame id) of a message's header."""
    return nanoseconds_from_stamp(msg.header.stamp), msg.header.frame_id


def joint_samples_from_pose_array(msg: PoseArray, joint_order: Sequence[str],
                                  frames: FrameTransform) -> list[JointSample]:
    """Read shoulder, elbow and wrist from a skeleton's ``geometry_msgs/PoseArray``.

    Parameters
    ----------
    msg : geometry_msgs.msg.PoseArray
        One pose per joint of ``joint_order``, positions in ``header.frame_id``, m.
    joint_order : sequence of str
        The name of each pose, in order (:func:`check_joint_order`).
    frames : FrameTransform
        The accepted frames.

    Raises
    ------
    MessageError
        Another type, another number of poses than ``joint_order`` names, a bad stamp;
        :class:`WrongFrameError`, :class:`NonFiniteInputError`.
    """
    check_message_type(msg, PoseArray, 'geometry_msgs/msg/PoseArray')
    index = check_joint_order(joint_order)
    stamp_ns, frame_id = _header(msg)
    if len(msg.poses) != len(joint_order):
        raise MessageError(f'expected a skeleton of {len(joint_order)} poses (input.'
                           f'skeleton_joints), got {len(msg.poses)}')
    points = []
    for joint in JOINTS:
        p = msg.poses[index[joint]].position
        points.append(_finite_position([p.x, p.y, p.z], f'{joint} position'))
    world = frames.to_world(frame_id, np.stack(points))
    return [(joint, stamp_ns, world[i]) for i, joint in enumerate(JOINTS)]


def joint_samples_from_joint_state(msg: JointState, lengths_m: tuple[float, float], side: str,
                                   frames: FrameTransform,
                                   shoulder_m: ArrayLike | None = None) -> list[JointSample]:
    """Read the arm from a ``sensor_msgs/JointState`` of ``q1..q3`` and the shoulder.

    The elbow and the wrist are the arm model's forward kinematics
    (:func:`ioc_worker.arm_model.forward_kinematics`, the function delta of Sec. 3.2.3) at
    the shoulder, mirrored for a left arm.

    Parameters
    ----------
    msg : sensor_msgs.msg.JointState
        ``name`` holds ``q1``, ``q2``, ``q3`` (rad) and, unless ``shoulder_m`` is given,
        ``shoulder_x``, ``shoulder_y``, ``shoulder_z`` (m); other joints are skipped.
    lengths_m : (float, float)
        Upper arm and forearm, m.
    side : {'R', 'L'}
    frames : FrameTransform
        The accepted frames; an empty ``header.frame_id`` is the world frame.
    shoulder_m : array_like, shape (3,), optional
        Fixed shoulder position, world frame, m, used when the message names no shoulder.

    Raises
    ------
    MessageError
        Another type, ``name`` and ``position`` of different lengths, a missing joint, a
        bad stamp; :class:`WrongFrameError`, :class:`NonFiniteInputError`.
    """
    check_message_type(msg, JointState, 'sensor_msgs/msg/JointState')
    stamp_ns, frame_id = _header(msg)
    names, positions = list(msg.name), list(msg.position)
    if len(names) != len(positions):
        raise MessageError(f'expected as many JointState names as positions, got '
                           f'{len(names)} and {len(positions)}')
    values = dict(zip(names, positions))
    missing = [n for n in ARM_JOINT_NAMES if n not in values]
    if missing:
        raise MessageError(f'expected JointState joints {list(ARM_JOINT_NAMES)}, missing '
                           f'{missing} (got {names})')
    q = _finite_position([values[n] for n in ARM_JOINT_NAMES], 'joint angles q1..q3')
    frame_id = frame_id or frames.world_frame
    if all(n in values for n in SHOULDER_JOINT_NAMES):
        shoulder = _finite_position([values[n] for n in SHOULDER_JOINT_NAMES],
                                    'shoulder_x, shoulder_y, shoulder_z')
    elif shoulder_m is not None:
        shoulder = frames.to_world(frames.world_frame, float_array(shoulder_m, 'shoulder_m'))
        frame_id = frames.world_frame
    else:
        raise MessageError(f'expected JointState joints {list(SHOULDER_JOINT_NAMES)} (or '
                           f'input.shoulder_position_m), got {names}')
    elbow, wrist = forward_kinematics(q, lengths_m)
    points = world_from_model(np.stack([np.zeros(3), elbow, wrist]), shoulder, side)
    world = frames.to_world(frame_id, points)
    return [(joint, stamp_ns, world[i]) for i, joint in enumerate(JOINTS)]


def _check_tf_message(msg: Any) -> None:
    module = type(msg).__module__ or ''
    if getattr(msg, '__msgtype__', None) != TF_TYPE and not module.startswith('tf2_msgs'):
        found = getattr(msg, '__msgtype__', type(msg).__name__)
        raise MessageError(f'expected a {TF_TYPE} message, got {found}')


def joint_samples_from_tf(msg: Any, joint_frames: Sequence[str],
                          frames: FrameTransform) -> list[JointSample]:
    """Read the joint frames' positions from a ``tf2_msgs/TFMessage`` (``/tf``).

    Parameters
    ----------
    msg : tf2_msgs/TFMessage
        An rclpy or rosbags message; each transform's ``child_frame_id`` names a frame,
        ``header.frame_id`` its parent, ``transform.translation`` its origin (m).
    joint_frames : sequence of str, length 3
        Child frame ids of shoulder, elbow and wrist.
    frames : FrameTransform
        The accepted parent frames.

    Returns
    -------
    list of (joint, stamp ns, position (3,))
        One per transform of a joint frame, each with its own stamp.

    Raises
    ------
    MessageError
        Another type or a bad stamp; :class:`WrongFrameError` (a joint frame's parent),
        :class:`NonFiniteInputError`.
    """
    _check_tf_message(msg)
    if len(joint_frames) != len(JOINTS):
        raise MessageError(f'expected 3 joint frames (shoulder, elbow, wrist), got '
                           f'{list(joint_frames)}')
    joint_of = dict(zip(joint_frames, JOINTS))
    out = []
    for transform in msg.transforms:
        joint = joint_of.get(transform.child_frame_id)
        if joint is None:
            continue
        stamp_ns, parent = _header(transform)
        t = transform.transform.translation
        position = _finite_position([t.x, t.y, t.z], f'translation of {transform.child_frame_id}')
        out.append((joint, stamp_ns, frames.to_world(parent, position)))
    return out


def frame_transform_from_tf(msg: Any, frames: FrameTransform) -> FrameTransform | None:
    """Return ``frames`` with the tracker frame's pose from a ``/tf_static`` message, or None.

    The message's transform whose parent is the world frame and whose child is
    ``frames.tracker_frame`` sets the pose; None if there is no such transform (or no
    tracker frame). Raises :class:`MessageError` on a non-finite or non-unit rotation.
    """
    _check_tf_message(msg)
    if not frames.tracker_frame:
        return None
    found = None
    for transform in msg.transforms:
        if (transform.child_frame_id == frames.tracker_frame
                and transform.header.frame_id == frames.world_frame):
            t, r = transform.transform.translation, transform.transform.rotation
            found = FrameTransform.from_pose(frames.world_frame, frames.tracker_frame,
                                             [t.x, t.y, t.z, r.x, r.y, r.z, r.w])
    return found


def input_drop_reason(error: MessageError, source: str) -> str:
    """Return the count a refused input message goes under.

    ``'wrong_frame'``, ``'non_finite'``, else ``'invalid_<source>'`` (e.g.
    ``'invalid_skeleton'``).
    """
    if isinstance(error, WrongFrameError):
        return 'wrong_frame'
    if isinstance(error, NonFiniteInputError):
        return 'non_finite'
    return f'invalid_{source}'


# --------------------------------------------------------------------------- builders


def pose_array_from_positions(stamp_ns: int, frame_id: str,
                              positions_m: ArrayLike) -> PoseArray:
    """Build a skeleton ``geometry_msgs/PoseArray``: one pose per row (m), identity rotation."""
    rows = float_array(positions_m, 'positions_m')
    if rows.ndim != 2 or rows.shape[1] != 3:
        raise MessageError(f'expected positions_m of shape (n, 3), got {rows.shape}')
    header = Header(stamp=stamp_from_nanoseconds(stamp_ns), frame_id=check_frame_id(frame_id))
    return PoseArray(header=header, poses=[
        Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(w=1.0))
        for x, y, z in rows.tolist()])


def joint_state_from_arm(stamp_ns: int, q_rad: ArrayLike, shoulder_m: ArrayLike | None,
                         frame_id: str = '') -> JointState:
    """Build a ``sensor_msgs/JointState`` of ``q1..q3`` (rad) and the shoulder (m)."""
    q = float_array(q_rad, 'q_rad').reshape(-1).tolist()
    if len(q) != 3:
        raise MessageError(f'expected 3 joint angles, got {len(q)}')
    names, positions = list(ARM_JOINT_NAMES), q
    if shoulder_m is not None:
        names += SHOULDER_JOINT_NAMES
        positions = q + float_array(shoulder_m, 'shoulder_m').reshape(3).tolist()
    header = Header(stamp=stamp_from_nanoseconds(stamp_ns), frame_id=frame_id)
    return JointState(header=header, name=names, position=positions)
