"""Standard input messages on real data: skeleton PoseArray, JointState, TF (via rosbags).

Each adapter must give back the joint samples of the bundled bag's PoseStamped topics:
the same stamps, the world positions (through a tracker frame and its static transform
where one is used), the frame named in the error when it is not accepted, and bad values
refused with the reason a node counts.
"""

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, Writer

from ioc_worker.arm_model import forward_kinematics, observe_joint_angles, world_from_model
from msg_adapters.bag_io import jazzy_typestore, read_pose_bag
from msg_adapters.errors import MessageError
from msg_adapters.frames import FrameTransform, rotation_from_quaternion_xyzw
from msg_adapters.inputs import (
    frame_transform_from_tf, input_drop_reason, joint_samples_from_joint_state,
    joint_samples_from_pose_array, joint_samples_from_tf, joint_state_from_arm,
    pose_array_from_positions,
)
from reach_tools.arm_report import default_bag_path

JOINTS = ('shoulder', 'elbow', 'wrist')
# A tracker frame turned 90 deg about z and shifted: its pose in the world.
TRACKER_POSE = (1.0, -0.5, 0.2, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4))


def bag_arm(namespace, n=400):
    """Return the first n frames of one arm of the bundled bag: stamps (n,), points (n, 3, 3)."""
    topics = [f'{namespace}/{j}/pose' for j in JOINTS]
    streams = read_pose_bag(default_bag_path(), topics)
    stamps = streams[topics[0]].stamps_ns[:n]
    for topic in topics:
        assert np.array_equal(streams[topic].stamps_ns[:n], stamps)
    return stamps, np.stack([streams[t].positions_m[:n] for t in topics], axis=1)


@pytest.fixture(scope='module')
def right_arm():
    return bag_arm('/adl003/right')


@pytest.fixture(scope='module')
def tracker():
    return FrameTransform.from_pose('world', 'mocap', TRACKER_POSE)


def in_tracker_frame(points_m, frames):
    """World points seen from the tracker frame (the inverse of its transform)."""
    return (points_m - frames.translation_m) @ frames.rotation


def test_skeleton_pose_array_gives_the_bag_samples(right_arm, tracker):
    stamps, points = right_arm
    order = ('pelvis', 'wrist', 'shoulder', 'head', 'elbow')
    for i in range(0, len(stamps), 7):
        seen = in_tracker_frame(points[i], tracker)
        rows = np.array([[0.0, 0.0, 1.0], seen[2], seen[0], [0.0, 0.0, 1.7], seen[1]])
        msg = pose_array_from_positions(int(stamps[i]), 'mocap', rows)
        samples = joint_samples_from_pose_array(msg, order, tracker)
        assert [s[0] for s in samples] == list(JOINTS)
        assert all(s[1] == stamps[i] for s in samples)
        np.testing.assert_allclose(np.stack([s[2] for s in samples]), points[i], atol=1e-12)
    world = pose_array_from_positions(10**9, 'world', points[0])
    assert np.array_equal(np.stack([s[2] for s in joint_samples_from_pose_array(
        world, JOINTS, tracker)]), points[0])
    camera = pose_array_from_positions(10**9, 'camera', points[0])
    with pytest.raises(MessageError, match="frame 'camera': expected 'world' or 'mocap'") as err:
        joint_samples_from_pose_array(camera, JOINTS, tracker)
    assert input_drop_reason(err.value, 'skeleton') == 'wrong_frame'
    bad = points[0].copy()
    bad[2, 1] = np.nan
    with pytest.raises(MessageError, match='expected finite wrist position') as err:
        joint_samples_from_pose_array(pose_array_from_positions(10**9, 'world', bad), JOINTS,
                                      tracker)
    assert input_drop_reason(err.value, 'skeleton') == 'non_finite'
    with pytest.raises(MessageError, match='skeleton of 5 poses') as err:
        joint_samples_from_pose_array(world, order, tracker)
    assert input_drop_reason(err.value, 'skeleton') == 'invalid_skeleton'
    with pytest.raises(MessageError, match="expected 'elbow' exactly once"):
        joint_samples_from_pose_array(world, ('shoulder', 'wrist', 'x'), tracker)


@pytest.mark.parametrize('side', ['R', 'L'])
def test_joint_state_gives_the_arm_of_the_bag(side, tracker):
    stamps, points = bag_arm('/adl003/right' if side == 'R' else '/adl003/left')
    observed = observe_joint_angles(points[:, 0], points[:, 1], points[:, 2], side=side)
    lengths = (float(np.median(observed.upper_arm_m)), float(np.median(observed.forearm_m)))
    errors = []
    for i in range(0, len(stamps), 5):
        msg = joint_state_from_arm(int(stamps[i]), observed.q_rad[i],
                                   in_tracker_frame(points[i, 0], tracker), 'mocap')
        # The tracker frame is turned: q are angles about its axes, so drawn in it.
        samples = joint_samples_from_joint_state(msg, lengths, side, tracker)
        got = np.stack([s[2] for s in samples])
        assert all(s[1] == stamps[i] for s in samples)
        np.testing.assert_allclose(got[0], points[i, 0], atol=1e-12)
        world = joint_samples_from_joint_state(
            joint_state_from_arm(int(stamps[i]), observed.q_rad[i], points[i, 0]),
            lengths, side, tracker)
        elbow, wrist = forward_kinematics(observed.q_rad[i], lengths)
        expected = world_from_model(np.stack([elbow, wrist]), points[i, 0], side)
        np.testing.assert_allclose(np.stack([s[2] for s in world])[1:], expected, atol=1e-12)
        errors.append(np.linalg.norm(np.stack([s[2] for s in world])[2] - points[i, 2]))
    # The model's fixed lengths against the observed arm: centimetres, not more.
    assert np.median(errors) < 0.03, np.median(errors)
    fixed = joint_state_from_arm(10**9, observed.q_rad[0], None)
    at = joint_samples_from_joint_state(fixed, lengths, side, tracker, shoulder_m=points[0, 0])
    np.testing.assert_allclose(at[0][2], points[0, 0])
    with pytest.raises(MessageError, match=r"expected JointState joints \['shoulder_x'"):
        joint_samples_from_joint_state(fixed, lengths, side, tracker)
    with pytest.raises(MessageError, match='finite joint angles') as err:
        joint_samples_from_joint_state(joint_state_from_arm(10**9, [0.1, np.inf, 0.2],
                                                            points[0, 0]),
                                       lengths, side, tracker)
    assert input_drop_reason(err.value, 'joint_states') == 'non_finite'
    with pytest.raises(MessageError, match="frame 'base_link': expected 'world' or 'mocap'"):
        joint_samples_from_joint_state(
            joint_state_from_arm(10**9, observed.q_rad[0], points[0, 0], 'base_link'),
            lengths, side, tracker)


def test_tf_through_a_bag_written_with_tf_frames(tmp_path, right_arm, tracker):
    """A bag of /tf (the arm's joint frames and a robot's) and /tf_static, read by rosbags."""
    stamps, points = right_arm
    store = jazzy_typestore()
    types = store.types
    tf_type = 'tf2_msgs/msg/TFMessage'
    frames = ('adl003/right/shoulder', 'adl003/right/elbow', 'adl003/right/wrist')

    def transform(stamp_ns, parent, child, xyz, xyzw=(0.0, 0.0, 0.0, 1.0)):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        return types['geometry_msgs/msg/TransformStamped'](
            header=types['std_msgs/msg/Header'](
                stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
                frame_id=parent),
            child_frame_id=child,
            transform=types['geometry_msgs/msg/Transform'](
                translation=types['geometry_msgs/msg/Vector3'](*map(float, xyz)),
                rotation=types['geometry_msgs/msg/Quaternion'](*map(float, xyzw))))

    bag = tmp_path / 'tf_bag'
    with Writer(bag, version=9) as writer:
        tf = writer.add_connection('/tf', tf_type, typestore=store)
        static = writer.add_connection('/tf_static', tf_type, typestore=store)
        message = types[tf_type]
        writer.write(static, int(stamps[0]), store.serialize_cdr(message(transforms=[
            transform(stamps[0], 'world', 'mocap', TRACKER_POSE[:3], TRACKER_POSE[3:])]),
            tf_type))
        for i, stamp in enumerate(stamps.tolist()):
            seen = in_tracker_frame(points[i], tracker)
            items = [transform(stamp, 'world', 'robot/base', (0.5, 0.0, 0.0))]
            # The shoulder in the world, elbow and wrist from the tracker.
            items += [transform(stamp, 'world', frames[0], points[i, 0]),
                      transform(stamp, 'mocap', frames[1], seen[1]),
                      transform(stamp, 'mocap', frames[2], seen[2])]
            writer.write(tf, stamp, store.serialize_cdr(message(transforms=items), tf_type))

    known = FrameTransform('world', 'mocap')
    got = {j: [] for j in JOINTS}
    with Reader(bag) as reader:
        for connection, _, data in reader.messages():
            msg = store.deserialize_cdr(data, connection.msgtype)
            if connection.topic == '/tf_static':
                known = frame_transform_from_tf(msg, known)
                continue
            for joint, stamp_ns, position in joint_samples_from_tf(msg, frames, known):
                got[joint].append((stamp_ns, position))
    np.testing.assert_allclose(known.rotation, rotation_from_quaternion_xyzw(TRACKER_POSE[3:]))
    for k, joint in enumerate(JOINTS):
        assert [s for s, _ in got[joint]] == stamps.tolist()
        np.testing.assert_allclose(np.stack([p for _, p in got[joint]]), points[:, k],
                                   atol=1e-12)
    wrong = types[tf_type](transforms=[transform(stamps[0], 'camera', frames[2], (0, 0, 0))])
    with pytest.raises(MessageError, match="frame 'camera': expected 'world' or 'mocap'"):
        joint_samples_from_tf(wrong, frames, known)
    with pytest.raises(MessageError, match='expected a tf2_msgs/msg/TFMessage message'):
        joint_samples_from_tf(pose_array_from_positions(10**9, 'world', points[0]), frames, known)
