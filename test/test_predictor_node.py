"""The predictor node in-process over DDS: real poses in, distributions out, bad input."""

import json
import subprocess
import sys
import threading

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msg_adapters import distribution_from_point_cloud, pose_stamped_from_position
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.json_messages import prediction_info_from_string
from reach_ros.predictor_node import PredictorNode
from reach_ros.qos import POSE_QOS, PREDICTION_QOS
from reach_tools.arm_report import default_bag_path
from reach_tools.ros_common import wait_until as ros_wait_until

NAMESPACE = '/adl003/right'
JOINTS = ('shoulder', 'elbow', 'wrist')


def wait_until(condition, timeout_s=30.0):
    return ros_wait_until(condition, timeout_s)


def feed_first_two_reaches(publishers, node, lag):
    """Publish FR1 and FR2 of ADL003's right arm (348 + 391 frames); return the frame count.

    Every 20 frames it waits until the node has received all but ``lag`` of the messages.
    """
    streams = read_pose_bag(default_bag_path(),
                            topics=[f'{NAMESPACE}/{j}/pose' for j in JOINTS])
    n = 348 + 391
    for i in range(n):
        for joint in JOINTS:
            stream = streams[f'{NAMESPACE}/{joint}/pose']
            publishers[joint].publish(pose_stamped_from_position(
                stream.stamps_ns[i] * 1e-9, stream.positions_m[i], 'world'))
        if i % 20 == 19:
            wait_until(lambda: sum(node.received.values()) >= 3 * (i + 1) - lag, 5.0)
    return n


@pytest.fixture()
def ros(request):
    # The feeder below publishes far faster than real time; coalescing (the default)
    # would then predict only on the newest of each burst.
    # request.param: coalesce.max_messages, or (it, secondary.min_period_s)
    coalesce, min_period = (getattr(request, 'param', 0), 0.0)
    if isinstance(coalesce, tuple):
        coalesce, min_period = coalesce
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '-r', f'__ns:={NAMESPACE}',
                                      '-p', 'diagnostics.period_s:=0.2',
                                      '-p', f'coalesce.max_messages:={coalesce}',
                                      '-p', f'secondary.min_period_s:={min_period}'])
    node = PredictorNode(context=context)
    feeder = Node('feeder', context=context, namespace=NAMESPACE)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    executor.add_node(feeder)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    yield node, feeder
    executor.shutdown(timeout_sec=5.0)
    node.destroy_node()
    feeder.destroy_node()
    rclpy.shutdown(context=context)
    thread.join(timeout=5.0)


@pytest.mark.parametrize('ros', [(0, 0.0), (0, 0.02)], indirect=True,
                         ids=['paths_every_prediction', 'paths_at_50_hz'])
def test_real_reach_gives_finite_distributions_and_bad_input_is_dropped(ros):
    node, feeder = ros
    min_period = node.config.secondary.min_period_s
    publishers = {j: feeder.create_publisher(PoseStamped, f'{j}/pose', POSE_QOS)
                  for j in JOINTS}
    clouds, infos, diagnostics = [], [], []
    feeder.create_subscription(PointCloud2, 'prediction/distribution', clouds.append,
                               QoSProfile(depth=1000, reliability=PREDICTION_QOS.reliability))
    feeder.create_subscription(String, 'prediction/info', infos.append, 1000)
    feeder.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    # The secondary topics, published after each distribution, one per executor event.
    wrist_paths, elbow_paths, markers = [], [], []
    deep = QoSProfile(depth=1000, reliability=PREDICTION_QOS.reliability)
    feeder.create_subscription(Path, 'prediction/wrist_path', wrist_paths.append, deep)
    feeder.create_subscription(Path, 'prediction/elbow_path', elbow_paths.append, deep)
    feeder.create_subscription(MarkerArray, 'prediction/markers', markers.append, deep)
    models = feeder.create_publisher(String, 'models', QoSProfile(
        depth=16, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    assert wait_until(lambda: all(p.get_subscription_count() for p in publishers.values())
                      and models.get_subscription_count()
                      and node.distribution_pub.get_subscription_count()
                      and node.info_pub.get_subscription_count())

    # Bad input first: NaN, wrong frame, a malformed model message.
    publishers['wrist'].publish(pose_stamped_from_position(1.0, [0.0, 0.0, 0.0], 'world'))
    bad = pose_stamped_from_position(1.0, [0.0, 0.0, 0.0], 'world')
    bad.pose.position.x = float('nan')
    publishers['elbow'].publish(bad)
    publishers['shoulder'].publish(pose_stamped_from_position(1.0, [0.0, 0.0, 0.0], 'map'))
    models.publish(String(data='{"schema": "person_model/0"}'))
    assert wait_until(lambda: node.dropped['invalid_pose'] + node.dropped['wrong_frame']
                      + node.dropped['invalid_model'] >= 3, 10.0)

    # The first two real trials of ADL003's right arm (FR1, FR2: 348 + 391 samples). No
    # target is known: the first reach's end point becomes one, the second is predicted.
    feed_first_two_reaches(publishers, node, lag=30)
    assert wait_until(lambda: node.core.stats.get('movements_ended', 0) >= 2, 60.0)
    assert len(clouds) > 10, (node.n_predictions, node.core.stats, dict(node.dropped))
    for msg in clouds[::5]:
        stamp_s, frame_id, t_s, means, covariances, points = distribution_from_point_cloud(msg)
        assert frame_id == 'world' and points == (0, 1, 2)
        assert np.all(np.isfinite(means)) and np.all(np.diff(t_s) > 0)
        # The predicted wrist stays within a metre of the shoulder.
        assert np.all(np.linalg.norm(means[:, 2] - means[:, 0], axis=1) < 1.0)
    info = prediction_info_from_string(infos[-1])
    assert info.person_id == 'adl003' and info.movement_id == 1
    # Every distribution got its info; its paths with secondary.min_period_s 0, else at
    # most every min_period_s (the feeder runs faster than real time); every 2nd time
    # the paths go out, the markers too; in order.
    n_pred = node.n_predictions
    assert wait_until(lambda: len(infos) == n_pred and len(wrist_paths) == len(elbow_paths)
                      == node.paths_published and len(markers) == (len(wrist_paths) + 1) // 2,
                      10.0), (n_pred, len(wrist_paths), len(elbow_paths), len(infos),
                              len(markers), node.secondary_flushed)
    assert len(clouds) == n_pred
    stamps = [cloud.header.stamp for cloud in clouds]
    if min_period == 0.0:
        assert len(wrist_paths) == n_pred
    else:
        assert 1 <= len(wrist_paths) < 0.9 * n_pred
    paired = [stamps.index(path.header.stamp) for path in wrist_paths]
    assert paired == sorted(set(paired))   # each path is one distribution's, in order
    for index, wrist_path in zip(paired, wrist_paths):
        assert len(wrist_path.poses) == clouds[index].width // 3
    marker_stamps = [m.markers[0].header.stamp for m in markers]
    assert all(stamp in [p.header.stamp for p in wrist_paths] for stamp in marker_stamps)
    assert wait_until(lambda: any(
        kv.key == 'dropped.wrong_frame' for d in diagnostics for s in d.status
        for kv in s.values), 5.0)


@pytest.mark.parametrize('ros', [300], indirect=True)
def test_bursts_teach_every_sample_and_predict_on_the_newest(ros):
    node, feeder = ros
    publishers = {j: feeder.create_publisher(PoseStamped, f'{j}/pose', POSE_QOS)
                  for j in JOINTS}
    clouds = []
    feeder.create_subscription(PointCloud2, 'prediction/distribution', clouds.append,
                               QoSProfile(depth=1000, reliability=PREDICTION_QOS.reliability))
    assert wait_until(lambda: all(p.get_subscription_count() for p in publishers.values())
                      and node.distribution_pub.get_subscription_count())
    # FR1 and FR2 in bursts of 20 frames (5x faster than the 100 Hz recording at least).
    n = feed_first_two_reaches(publishers, node, lag=0)
    assert wait_until(lambda: node.core.stats.get('samples', 0) >= n, 30.0), (
        node.core.stats, dict(node.received), dict(node.dropped), node.assembler.dropped)
    stats = node.core.stats
    # Every frame reached the core (segmentation needs them all), both reaches were
    # segmented, and predictions were coalesced onto fewer, newest samples.
    assert stats['samples'] == n and stats['movements_ended'] >= 2, stats
    assert node.samples_coalesced > 0 and stats['coalesced'] == node.samples_coalesced
    assert 0 < len(clouds) == node.n_predictions < stats['samples'] - stats['coalesced'] + 1
    for msg in clouds:
        _, _, t_s, means, _, _ = distribution_from_point_cloud(msg)
        assert np.all(np.isfinite(means)) and np.all(np.diff(t_s) > 0)


REALTIME_PROBE = '''
import json, os, sys
from concurrent.futures import ProcessPoolExecutor
import multiprocessing
from reach_ros.predictor_node import use_realtime_scheduling
from hybrid_predictor.seed_worker import lower_process_priority


def worker_state():
    return os.sched_getscheduler(0), os.nice(0)


if __name__ == '__main__':
    off = use_realtime_scheduling(0)
    state = use_realtime_scheduling(7)
    tids = [int(t) for t in os.listdir('/proc/self/task')]
    policies = sorted({os.sched_getscheduler(t) for t in tids})
    params = sorted({os.sched_getparam(t).sched_priority for t in tids})
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context('spawn'),
                             initializer=lower_process_priority, initargs=(5,)) as pool:
        worker = pool.submit(worker_state).result()
    print(json.dumps({'off': off, 'state': state, 'policies': policies, 'params': params,
                      'fifo': os.SCHED_FIFO, 'other': os.SCHED_OTHER, 'nice': os.nice(0),
                      'worker': worker}))
'''


def test_realtime_scheduling_covers_every_thread_and_not_the_seed_worker(tmp_path):
    """realtime.priority puts all threads under SCHED_FIFO; a spawned worker is reset."""
    probe = tmp_path / 'probe.py'
    probe.write_text(REALTIME_PROBE)
    out = subprocess.run([sys.executable, str(probe)], capture_output=True, text=True,
                         timeout=120, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result['off'] == 'off'
    if result['state'].startswith('not permitted'):
        # No CAP_SYS_NICE: all or nothing, every thread stays normal.
        assert result['policies'] == [result['other']]
    else:
        assert result['state'].startswith('SCHED_FIFO 7, ')
        assert result['policies'] == [result['fifo']] and result['params'] == [7]
    # The worker runs normally scheduled, 5 below its parent, whatever the parent's policy.
    assert result['worker'] == [result['other'], result['nice'] + 5]
