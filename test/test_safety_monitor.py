"""reach_safety_monitor on the bundled bag: the speed scale drops before the hand arrives.

ADL003's right arm (all ten reaches) goes through the predictor core, predicting every
fifth sample (50 ms) within the reaches. A robot point 5 cm beyond FR2's end is in the path
of the reaches: in every reach whose observed wrist comes within the protective separation
distance of it, the speed scale must drop below 1 at least 200 ms before the wrist does
so. A point behind the person is in no path: the scale stays 1. Then the node itself over
DDS: the same assessments from real predictions, robot points from a PoseArray, bad input
dropped, scale 0 once the predictions stop.
"""

import json
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64
from threadpoolctl import threadpool_limits

from hybrid_predictor.core import PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry
from msg_adapters import point_cloud_from_distribution
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.inputs import pose_array_from_positions
from reach_ros.qos import DEFAULT_QOS, PREDICTION_QOS
from reach_ros.safety import assess_separation, SeparationConfig
from reach_tools.arm_report import default_bag_path
from reach_tools.ros_common import wait_until

NAMESPACE = '/adl003/right'
MIN_LEAD_S = 0.2


@pytest.fixture(scope='module')
def replayed():
    """Bag samples, trials and the core's predictions (every 5th sample in the reaches)."""
    topics = [f'{NAMESPACE}/{j}/pose' for j in ('shoulder', 'elbow', 'wrist')]
    streams = read_pose_bag(default_bag_path(), topics)
    stamps = streams[topics[0]].stamps_ns
    x = [streams[k].positions_m for k in topics]
    trials = [t for t in json.loads((default_bag_path() / 'trials.json').read_text())['trials']
              if t['namespace'] == NAMESPACE]
    within = np.zeros(stamps.size, dtype=bool)
    for trial in trials:
        within |= (stamps >= trial['first_stamp_ns']) & (stamps <= trial['last_stamp_ns'])
    core = PredictorCore('adl003', 'R', arm_params_from_anthropometry(
        1.8, 100.0, 'M', 0.3108, 0.2903))
    predictions = []
    with threadpool_limits(1):
        for i in range(stamps.size):
            out = core.push_sample(stamps[i] * 1e-9, x[0][i], x[1][i], x[2][i],
                                   predict=bool(within[i]) and i % 5 == 0)
            if out is not None:
                predictions.append((int(stamps[i]), out))
    core.close()
    fr2 = next(t for t in trials if t['name'] == 'FR2')
    wrist = x[2][(stamps >= fr2['first_stamp_ns']) & (stamps <= fr2['last_stamp_ns'])]
    direction = (wrist[-1] - wrist[0]) / np.linalg.norm(wrist[-1] - wrist[0])
    points = {'in_path': wrist[-1] + 0.05 * direction,
              'behind': x[0][0] + np.array([-0.6, -0.4, 0.0])}
    return stamps, x, trials, predictions, points


def test_scale_drops_before_the_wrist_enters_the_protective_distance(replayed):
    stamps, x, trials, predictions, points = replayed
    config = SeparationConfig()
    protective = config.protective_distance_m()
    scales = {name: np.array([assess_separation(o.t_s, o.means_m, o.covariances_m2,
                                                point[None], config).speed_scale
                              for _, o in predictions])
              for name, point in points.items()}
    at = np.array([s for s, _ in predictions])
    leads = {}
    for trial in trials:
        in_trial = (stamps >= trial['first_stamp_ns']) & (stamps <= trial['last_stamp_ns'])
        distance = np.linalg.norm(x[2][in_trial] - points['in_path'], axis=1)
        entered = np.flatnonzero(distance - config.arm_radius_m < protective)
        if not entered.size:
            continue
        enter_ns = stamps[in_trial][entered[0]]
        mine = (at >= trial['first_stamp_ns']) & (at <= trial['last_stamp_ns'])
        dropped = at[mine][scales['in_path'][mine] < 1.0]
        assert dropped.size, f'{trial["name"]}: the scale never dropped'
        leads[trial['name']] = (enter_ns - dropped[0]) * 1e-9
    print('speed scale dropped before the wrist entered the protective distance, ms: '
          + ', '.join(f'{k} {v * 1e3:.0f}' for k, v in leads.items()))
    assert len(leads) >= 5
    assert min(leads.values()) >= MIN_LEAD_S, leads
    assert np.all(scales['behind'] == 1.0)


def test_monitor_node_over_dds(replayed):
    from reach_ros.safety_monitor_node import SafetyMonitorNode
    _, _, _, predictions, points = replayed
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '-r', f'__ns:={NAMESPACE}',
                                      '-p', 'stale_after_s:=1.0'])
    node = SafetyMonitorNode(context=context)
    feeder = Node('feeder', context=context, namespace=NAMESPACE)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(feeder)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        received = {name: [] for name in ('min_separation', 'intrusion_probability',
                                          'speed_scale')}
        for name, values in received.items():
            feeder.create_subscription(Float64, f'safety/{name}',
                                       lambda msg, values=values: values.append(msg.data),
                                       QoSProfile(depth=1000,
                                                  reliability=DEFAULT_QOS.reliability))
        clouds = feeder.create_publisher(PointCloud2, 'prediction/distribution', PREDICTION_QOS)
        robot = feeder.create_publisher(type(pose_array_from_positions(0, 'w', np.zeros((1, 3)))),
                                        'robot/points', DEFAULT_QOS)
        assert wait_until(lambda: clouds.get_subscription_count()
                          and robot.get_subscription_count(), 10.0)
        robot.publish(pose_array_from_positions(0, 'map', points['in_path'][None]))
        robot.publish(pose_array_from_positions(0, 'world', points['in_path'][None]))
        assert wait_until(lambda: len(node.robot_points_m) == 1
                          and node.dropped['wrong_frame'] == 1, 10.0)
        # No prediction yet: the scale is 0 (fail-safe) until one comes.
        assert wait_until(lambda: received['speed_scale'][-1:] == [0.0], 5.0)
        time.sleep(0.2)
        start = len(received['speed_scale'])
        # Twenty predictions on either side of the first drop of the scale from 1.
        config = node.config.separation
        scales = [assess_separation(o.t_s, o.means_m, o.covariances_m2,
                                    points['in_path'][None], config).speed_scale
                  for _, o in predictions[:200]]
        first = next(i for i in range(1, len(scales)) if scales[i - 1] == 1.0 > scales[i])
        chosen = predictions[first - 20:first + 20]
        for i, (stamp_ns, out) in enumerate(chosen):
            clouds.publish(point_cloud_from_distribution(stamp_ns * 1e-9, 'world', out.t_s,
                                                         out.means_m, out.covariances_m2))
            assert wait_until(lambda: len(node.assessments) == i + 1, 10.0)
        assert wait_until(lambda: len(received['min_separation']) == len(chosen)
                          and len(received['speed_scale']) >= start + len(chosen), 10.0)
        # The last ones (the watchdog is quiet for stale_after_s after a prediction).
        got = received['speed_scale'][-len(chosen):]
        expected = [assess_separation(o.t_s, o.means_m, o.covariances_m2,
                                      points['in_path'][None], config) for _, o in chosen]
        np.testing.assert_allclose(got, [e.speed_scale for e in expected], atol=1e-9)
        np.testing.assert_allclose(received['min_separation'],
                                   [e.min_separation_m for e in expected], atol=1e-4)
        assert all(0.0 <= p <= 1.0 for p in received['intrusion_probability'])
        assert min(got) < 1.0 <= max(got)   # a reach through the robot point
        # No prediction for longer than stale_after_s: the scale falls to 0 (fail-safe).
        count = len(received['speed_scale'])
        assert wait_until(lambda: len(received['speed_scale']) > count
                          and received['speed_scale'][-1] == 0.0, 5.0)
    finally:
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
        feeder.destroy_node()
        rclpy.shutdown(context=context)
        thread.join(timeout=5.0)
