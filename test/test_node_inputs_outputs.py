"""The predictor node over DDS with the standard inputs and the planner outputs.

ADL003's right arm (FR1-FR3 of the bundled bag) goes in as a skeleton PoseArray in a
tracker frame with its static transform; the node must predict as from the pose topics,
publish the trajectories and the occupancy, send any converged movement as ``converged/2``
of its arm, drop a wrong frame and a non-finite skeleton by reason, and ignore the other
arm's model. The left arm
(FL1) goes in as JointState (q1..q3 and the shoulder). ``input.source tf`` without
``tf2_msgs`` must say so.
"""

import json
import threading

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory

from ioc_worker.arm_model import observe_joint_angles
from ioc_worker.gpr import WeightGpr
from ioc_worker.person_model import PersonModel
from msg_adapters import distribution_from_point_cloud
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.frames import FrameTransform
from msg_adapters.inputs import joint_state_from_arm, pose_array_from_positions
from msg_adapters.json_messages import converged_from_string, string_from_person_model
from msg_adapters.occupancy import occupancy_from_point_cloud
from msg_adapters.planner import (
    angles_from_joint_trajectory, prediction_from_multi_dof_trajectory,
)
from reach_ros.predictor_node import PredictorNode
from reach_ros.qos import CONVERGED_QOS, INPUT_QOS, models_qos
from reach_tools.arm_report import default_bag_path
from reach_tools.ros_common import wait_until

JOINTS = ('shoulder', 'elbow', 'wrist')
TRACKER_POSE = [1.0, -0.5, 0.2, 0.0, 0.0, float(np.sin(np.pi / 8)), float(np.cos(np.pi / 8))]
DEEP = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)


def bag_frames(namespace, first_ns, last_ns):
    topics = [f'{namespace}/{j}/pose' for j in JOINTS]
    streams = read_pose_bag(default_bag_path(), topics)
    stamps = streams[topics[0]].stamps_ns
    keep = (stamps >= first_ns) & (stamps <= last_ns)
    return stamps[keep], np.stack([streams[t].positions_m[keep] for t in topics], axis=1)


def start(namespace, parameters):
    context = rclpy.Context()
    args = ['--ros-args', '-r', f'__ns:={namespace}', '-p', 'diagnostics.period_s:=0.2',
            '-p', 'coalesce.max_messages:=0']
    for item in parameters:
        args += ['-p', item]
    rclpy.init(context=context, args=args)
    node = PredictorNode(context=context)
    feeder = Node('feeder', context=context, namespace=namespace)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(feeder)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()

    def stop():
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
        feeder.destroy_node()
        rclpy.shutdown(context=context)
        thread.join(timeout=5.0)
    return node, feeder, stop


def feed(publisher, node, messages, source, lag=20):
    for i, msg in enumerate(messages):
        publisher.publish(msg)
        if i % 20 == 19:
            wait_until(lambda: node.received[source] >= i + 1 - lag, 5.0)
    # Sensor-data QoS (best effort): a stalled machine may lose a few.
    assert wait_until(lambda: node.received[source] >= 0.95 * len(messages), 10.0)


def test_skeleton_in_a_tracker_frame_and_the_planner_outputs():
    node, feeder, stop = start('/adl003/right', [
        'input.source:=skeleton', 'input.skeleton_joints:=[head, wrist, elbow, shoulder]',
        'input.tracker_frame:=mocap', f'input.frame_to_world:={TRACKER_POSE}',
        'occupancy.min_period_s:=0.0', 'occupancy.n_samples:=256', 'occupancy.step_stride:=5',
        'occupancy.max_evaluations:=200000', 'occupancy.thread_nice:=0',
        'promp.kl_threshold:=1000.0', 'promp.kl_n_consecutive:=1'])
    try:
        clouds, trajectories, joint_trajectories, occupancies, converged = [], [], [], [], []
        feeder.create_subscription(PointCloud2, 'prediction/distribution', clouds.append, DEEP)
        feeder.create_subscription(MultiDOFJointTrajectory, 'prediction/trajectory',
                                   trajectories.append, DEEP)
        feeder.create_subscription(JointTrajectory, 'prediction/joint_trajectory',
                                   joint_trajectories.append, DEEP)
        feeder.create_subscription(PointCloud2, 'prediction/occupancy', occupancies.append,
                                   DEEP)
        feeder.create_subscription(String, 'converged', converged.append, CONVERGED_QOS)
        publisher = feeder.create_publisher(
            type(pose_array_from_positions(0, 'w', np.zeros((1, 3)))), 'skeleton', INPUT_QOS)
        models = feeder.create_publisher(String, 'models', models_qos(16))
        assert wait_until(lambda: publisher.get_subscription_count()
                          and models.get_subscription_count(), 10.0)
        frames = FrameTransform.from_pose('world', 'mocap', TRACKER_POSE)
        stamps, points = bag_frames('/adl003/right', 1609459200000000000, 1609459214210000000)
        seen = (points - frames.translation_m) @ frames.rotation
        head = np.array([0.0, 0.0, 1.7])
        messages = [pose_array_from_positions(int(s), 'mocap', [head, p[2], p[1], p[0]])
                    for s, p in zip(stamps, seen)]
        # Bad input first: a wrong frame, a non-finite joint, a skeleton too short.
        publisher.publish(pose_array_from_positions(int(stamps[0]) - 10**9, 'camera', seen[0]
                                                    .tolist() + [head.tolist()]))
        bad = np.array([head, seen[0, 2], seen[0, 1], seen[0, 0]])
        bad[1, 0] = np.inf
        publisher.publish(pose_array_from_positions(int(stamps[0]) - 10**9, 'mocap', bad))
        publisher.publish(pose_array_from_positions(int(stamps[0]) - 10**9, 'mocap', bad[:2]))
        # The other arm's model is not this node's.
        population = WeightGpr().fit(np.empty((0, 6)), np.empty((0, 5)))
        models.publish(string_from_person_model(PersonModel.new(
            'adl003', population, 0.3, 0.28, stamp=1.0, side='L')))
        assert wait_until(lambda: node.dropped['wrong_frame'] == 1
                          and node.dropped['non_finite'] == 1
                          and node.dropped['invalid_skeleton'] == 1
                          and node.dropped['other_arm'] == 1, 10.0), dict(node.dropped)
        feed(publisher, node, messages, 'skeleton')
        assert wait_until(lambda: node.core.stats.get('movements_ended', 0) >= 3, 60.0)
        assert wait_until(lambda: len(clouds) == node.n_predictions > 50, 10.0)
        # Predicted in the world frame, from poses given in the tracker frame.
        _, frame_id, _, means, _, _ = distribution_from_point_cloud(clouds[-1])
        assert frame_id == 'world'
        assert np.linalg.norm(means[0, 0] - points[-1, 0]) < 0.1
        # Trajectories with the paths (every prediction here), the occupancy on its thread.
        assert wait_until(lambda: len(trajectories) == len(joint_trajectories)
                          == node.planner_outputs.trajectories_published > 50, 10.0)
        stamp, frame_id, t, traj_means = prediction_from_multi_dof_trajectory(trajectories[-1])
        assert frame_id == 'world' and t.size == 50 and np.all(np.diff(t) > 0)
        _, t_q, q = angles_from_joint_trajectory(joint_trajectories[-1])
        expected = observe_joint_angles(traj_means[:, 0], traj_means[:, 1], traj_means[:, 2],
                                        side='R').q_rad
        np.testing.assert_allclose(q, expected, atol=1e-9)
        # One at a time on a low-priority thread: a few clouds over the three reaches.
        assert wait_until(lambda: len(occupancies) >= 2
                          and not node.planner_outputs.occupancy_running, 30.0)
        assert len(occupancies) == node.planner_outputs.occupancy_published
        _, frame_id, occupancy = occupancy_from_point_cloud(occupancies[-1])
        assert frame_id == 'world' and occupancy.probability.size > 10
        assert np.all(occupancy.probability >= node.config.occupancy.threshold)
        assert node.planner_outputs.errors == 0
        # A converged movement of the target is converged/2 of this arm (whether the ProMP
        # converges within these reaches depends on the seeding's timing here; the round
        # trip test waits for it).
        for msg in converged:
            movement = converged_from_string(msg)
            assert json.loads(msg.data)['schema'] == 'converged/2'
            assert movement.side == 'R' and movement.person_id == 'adl003'
            assert movement.anthropometry == node.config.arm.anthropometry()
    finally:
        stop()


def test_joint_states_of_the_left_arm_and_tf_without_tf2_msgs():
    node, feeder, stop = start('/adl003/left', ['input.source:=joint_states',
                                                'occupancy.enabled:=false'])
    try:
        clouds = []
        feeder.create_subscription(PointCloud2, 'prediction/distribution', clouds.append, DEEP)
        publisher = feeder.create_publisher(JointState, 'joint_states', INPUT_QOS)
        assert wait_until(lambda: publisher.get_subscription_count(), 10.0)
        stamps, points = bag_frames('/adl003/left', 1609459227240000000, 1609459230220000000)
        q = observe_joint_angles(points[:, 0], points[:, 1], points[:, 2], side='L').q_rad
        publisher.publish(joint_state_from_arm(int(stamps[0]) - 10**9, [0.1, 0.2, float('nan')],
                                               points[0, 0]))
        assert wait_until(lambda: node.dropped['non_finite'] == 1, 10.0)
        feed(publisher, node, [joint_state_from_arm(int(s), a, p[0])
                               for s, a, p in zip(stamps, q, points)], 'joint_states')
        assert wait_until(lambda: node.core.stats.get('movements_ended', 0) >= 1, 30.0)
        assert wait_until(lambda: len(clouds) == node.n_predictions > 20, 10.0)
        # The left arm drawn by the arm model with the node's lengths: the predicted
        # wrist of the first prediction starts within centimetres of the observed one.
        _, _, _, means, _, _ = distribution_from_point_cloud(clouds[-1])
        assert np.linalg.norm(means[0, 0] - points[-1, 0]) < 0.05
        assert node.dropped.get('implausible_arm', 0) == 0
    finally:
        stop()
    node, _, stop = start('/adl003/left', ['input.source:=tf'])
    try:
        try:
            import tf2_msgs  # noqa: F401
        except ImportError:
            assert node.input_unavailable.startswith('input.source tf needs tf2_msgs')
        else:
            pytest.skip('tf2_msgs is importable: TF is tested through rosbags in test_inputs')
    finally:
        stop()
