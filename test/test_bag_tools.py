"""Replay, record and echo: in-process and as separate processes, over real DDS (loopback).

run_tests.sh isolates the traffic (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a random
ROS_DOMAIN_ID); topics of the process tests carry a per-session prefix on top of that.
Every wait is bounded; publishers wait for matched subscribers before publishing.
"""

from contextlib import contextmanager
import io
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
import uuid

from geometry_msgs.msg import PoseStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from ioc_worker.converged import converged_movement_from_mean
from msg_adapters import nanoseconds_from_stamp, point_cloud_from_distribution
from msg_adapters.bag_io import PoseStream, read_pose_bag, write_pose_bag
from msg_adapters.errors import MessageError
from msg_adapters.json_messages import (
    PredictionInfo, string_from_converged, string_from_prediction_info,
)
from reach_ros.qos import CONVERGED_QOS, POSE_QOS, PREDICTION_QOS, subscription_qos_for_topic
from reach_tools.echo import summarize
from reach_tools.replay import BagReplayer, ReplayOptions
from reach_tools.ros_common import wait_until

REPO = Path(__file__).resolve().parents[1]
BUNDLED_BAG = REPO / 'bags' / 'ue_adl_adl003_adl008'
NS = 1_000_000_000
START_NS = 1_700_000_000 * NS
N_PER_TOPIC = 70  # 3 topics x 70 = 210 messages, 0.69 s of bag time at 100 Hz
SMALL_TOPICS = ('/small/shoulder/pose', '/small/elbow/pose', '/small/wrist/pose')
RIGHT_TOPICS = tuple(f'/adl003/right/{j}/pose' for j in ('shoulder', 'elbow', 'wrist'))
TOKEN = f't{uuid.uuid4().hex[:8]}'
PROC_TIMEOUT_S = 30.0
RELIABLE_DEEP = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def tool_env():
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def run_tool(module, *args, timeout=PROC_TIMEOUT_S):
    return subprocess.run([sys.executable, '-m', f'reach_tools.{module}', *args], cwd=REPO,
                          env=tool_env(), capture_output=True, text=True, timeout=timeout,
                          check=False)


def start_tool(module, *args):
    return subprocess.Popen([sys.executable, '-m', f'reach_tools.{module}', *args], cwd=REPO,
                            env=tool_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def finish(proc, timeout=PROC_TIMEOUT_S):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f'process did not end in {timeout} s:\n{out}\n{err}')
    return proc.returncode, out, err


@pytest.fixture
def context():
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def node(context):
    node = Node(f'test_bag_tools_{TOKEN}', context=context)
    yield node
    node.destroy_node()


@contextmanager
def spinning(node):
    """Spin ``node`` with a SingleThreadedExecutor in a thread.

    Not the EventsExecutor: with rclpy 7.1.6 and Fast DDS, an EventsExecutor spinning in a
    thread deadlocked both when a subscription was added to its node and when a publisher
    of the same process published to it (intra-process delivery). Entities are created
    before spinning.
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    try:
        yield
    finally:
        executor.shutdown(timeout_sec=2.0)
        thread.join(timeout=5.0)


@pytest.fixture(scope='module')
def small_bag(tmp_path_factory):
    rng = np.random.default_rng(7)
    stamps = START_NS + np.arange(N_PER_TOPIC, dtype=np.int64) * 10_000_000
    streams = [PoseStream(topic=t, stamps_ns=stamps,
                          positions_m=rng.uniform(-1.0, 1.0, size=(N_PER_TOPIC, 3)))
               for t in SMALL_TOPICS]
    path = tmp_path_factory.mktemp('bags') / 'small'
    write_pose_bag(path, streams)
    return path, {s.topic: s for s in streams}


class Collector:
    """Subscriptions that keep every pose and clock message in arrival order."""

    def __init__(self, node, topics):
        self.lock = threading.Lock()
        self.poses = {t: [] for t in topics}
        self.clock = []
        self.subs = [node.create_subscription(PoseStamped, t, self._pose(t), RELIABLE_DEEP)
                     for t in topics]
        self.subs.append(node.create_subscription(Clock, '/clock', self._clock,
                                                  RELIABLE_DEEP))

    def _pose(self, topic):
        def callback(msg):
            p = msg.pose.position
            with self.lock:
                self.poses[topic].append((nanoseconds_from_stamp(msg.header.stamp),
                                          p.x, p.y, p.z))
        return callback

    def _clock(self, msg):
        with self.lock:
            self.clock.append(nanoseconds_from_stamp(msg.clock))

    def total(self):
        with self.lock:
            return sum(len(v) for v in self.poses.values())

    def reset(self):
        with self.lock:
            for v in self.poses.values():
                v.clear()
            self.clock.clear()


def replay_in_process(context, options):
    node = Node(f'replayer_{uuid.uuid4().hex[:6]}', context=context)
    try:
        out = io.StringIO()
        replayer = BagReplayer(node, options, out=out)
        stats = replayer.run()
        return stats, replayer.summary(stats)
    finally:
        node.destroy_node()


def test_replay_in_process_delivers_every_message_in_order_with_clock(node, small_bag):
    path, streams = small_bag
    collector = Collector(node, SMALL_TOPICS)
    # A best-effort pose subscription (the predictor's QoS) connects to the replay too.
    node.create_subscription(PoseStamped, SMALL_TOPICS[2], lambda msg: None, POSE_QOS)
    with spinning(node):
        walls = replay_twice(node, path, streams, collector)
    bag_span_s = (N_PER_TOPIC - 1) * 0.01
    assert walls[1.0] >= 0.95 * bag_span_s
    # Rate 2 halves the wall time (loosely: behaviour, not a benchmark).
    assert 0.35 < walls[2.0] / walls[1.0] < 0.75, walls


def replay_twice(node, path, streams, collector):
    walls = {}
    for rate in (1.0, 2.0):
        collector.reset()
        stats, summary = replay_in_process(node.context, ReplayOptions(
            bag=path, rate=rate, wait_for_subscribers=1, wait_timeout_s=10.0,
            progress_interval_s=0.0))
        assert stats.matched and stats.acked and not stats.stopped, summary
        assert stats.total == 3 * N_PER_TOPIC
        assert wait_until(lambda: collector.total() == 3 * N_PER_TOPIC, 10.0), (
            f'received {collector.total()} of {3 * N_PER_TOPIC}')
        for topic, stream in streams.items():
            got = collector.poses[topic]
            np.testing.assert_array_equal(np.array([g[0] for g in got]), stream.stamps_ns)
            np.testing.assert_array_equal(np.array([g[1:] for g in got]), stream.positions_m)
        clock = np.array(collector.clock, dtype=np.int64)
        np.testing.assert_array_equal(clock, streams[SMALL_TOPICS[0]].stamps_ns)
        assert np.all(np.diff(clock) > 0)
        walls[rate] = stats.wall_s
        assert stats.achieved_rate == pytest.approx(rate, rel=0.25), summary
    return walls


def test_replay_loop_jumps_clock_back_and_filters_topics(node, tmp_path, small_bag):
    _, streams = small_bag
    sqlite_bag = tmp_path / 'small_sqlite'
    write_pose_bag(sqlite_bag, streams.values(), storage='sqlite3')
    collector = Collector(node, SMALL_TOPICS)
    with spinning(node):
        stats, summary = replay_in_process(node.context, ReplayOptions(
            bag=sqlite_bag, rate=4.0, loop=True, max_loops=2, start_offset_s=0.2,
            duration_s=0.1, topics=('/small/w*',), wait_for_subscribers=1,
            progress_interval_s=0.0))
        assert stats.loops == 2, summary
        assert stats.counts == {'/small/wrist/pose': 20}
        assert wait_until(lambda: collector.total() == 20, 10.0)
    assert collector.poses['/small/shoulder/pose'] == []
    window = streams['/small/wrist/pose'].stamps_ns[20:30]
    np.testing.assert_array_equal(np.array(collector.clock), np.concatenate([window, window]))
    jumps = np.flatnonzero(np.diff(collector.clock) < 0)
    assert jumps.tolist() == [9]


def test_subscription_qos_never_asks_more_than_offered():
    reliable_tl = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    pose = subscription_qos_for_topic('/h1/wrist/pose')
    assert pose.reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos_for_topic('/h1/wrist/pose', [reliable_tl]).reliability == (
        ReliabilityPolicy.RELIABLE)
    converged = subscription_qos_for_topic('/h1/converged')
    assert converged.reliability == CONVERGED_QOS.reliability
    assert converged.durability == DurabilityPolicy.TRANSIENT_LOCAL
    volatile = subscription_qos_for_topic('/h1/converged', [best_effort])
    assert volatile.durability == DurabilityPolicy.VOLATILE
    assert volatile.reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos_for_topic('/h1/prediction/distribution').reliability == (
        PREDICTION_QOS.reliability)


def read_mcap_poses(bag_dir):
    files = sorted(Path(bag_dir).glob('*.mcap'))
    assert len(files) == 1
    result = {}
    with files[0].open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, ros_msg in reader.iter_decoded_messages():
            assert schema.name == 'geometry_msgs/msg/PoseStamped'
            stamp = ros_msg.header.stamp.sec * NS + ros_msg.header.stamp.nanosec
            p = ros_msg.pose.position
            result.setdefault(channel.topic, []).append(
                (message.log_time, stamp, p.x, p.y, p.z))
    return result


def test_record_and_replay_processes_round_trip_the_bundled_bag(tmp_path):
    out_dir = tmp_path / 'recorded'
    topics = [f'/{TOKEN}{t}' for t in RIGHT_TOPICS]
    t_before_ns = time.time_ns()
    recorder = start_tool('record', str(out_dir), '--topics', *topics,
                          '--discovery-timeout-s', '20', '--progress-interval-s', '0')
    try:
        replay = run_tool(
            'replay', str(BUNDLED_BAG), '--topics', '/adl003/right/*', '--start-offset-s',
            '10', '--duration-s', '3', '--rate', '4', '--wait-for-subscribers', '1',
            '--wait-timeout-s', '20', '--progress-interval-s', '0', '--no-clock',
            *[a for t in RIGHT_TOPICS for a in ('--remap', f'{t}:=/{TOKEN}{t}')])
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert 'achieved rate' in replay.stdout
        assert 'warning' not in replay.stdout, replay.stdout
    finally:
        if recorder.poll() is None:
            recorder.send_signal(signal.SIGINT)
        code, out, err = finish(recorder)
    assert code == 0, out + err
    assert 'SIGINT' in out
    # Every publisher offered RELIABLE, so the recorder subscribed RELIABLE: lossless.
    assert out.count('RELIABLE/VOLATILE/depth 1000') == 3, out
    assert (out_dir / 'metadata.yaml').is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')], 'staging left'

    source = read_pose_bag(BUNDLED_BAG, RIGHT_TOPICS)
    with Reader(BUNDLED_BAG) as reader:
        lo = reader.start_time + 10 * NS
    hi = lo + 3 * NS
    recorded = read_pose_bag(out_dir)
    via_mcap = read_mcap_poses(out_dir)
    assert sorted(recorded) == sorted(topics) == sorted(via_mcap)
    for topic in RIGHT_TOPICS:
        src = source[topic]
        keep = (src.stamps_ns >= lo) & (src.stamps_ns < hi)
        assert keep.sum() > 100
        got = recorded[f'/{TOKEN}{topic}']
        np.testing.assert_array_equal(got.stamps_ns, src.stamps_ns[keep])
        np.testing.assert_array_equal(got.positions_m, src.positions_m[keep])
        assert got.frame_id == 'world'
        rows = via_mcap[f'/{TOKEN}{topic}']
        log_times = np.array([r[0] for r in rows], dtype=np.int64)
        assert np.all(np.diff(log_times) >= 0)
        assert t_before_ns <= log_times[0] and log_times[-1] <= time.time_ns()
        np.testing.assert_array_equal(np.array([r[1] for r in rows]), src.stamps_ns[keep])
        np.testing.assert_array_equal(np.array([r[2:] for r in rows]), src.positions_m[keep])


def distribution_cloud():
    n_steps = 4
    t_s = np.array([0.1, 0.2, 0.3, 0.4])
    means = np.zeros((n_steps, 3, 3))
    means[:, 2] = np.array([[0.4, 0.1, 0.2], [0.5, 0.1, 0.2], [0.6, 0.1, 0.2],
                            [0.7, 0.1, 0.25]])
    cov = np.tile(np.eye(3) * 1e-4, (n_steps, 3, 1, 1))
    cov[-1, 2] = np.diag([1e-3, 2e-3, 3e-3])
    return point_cloud_from_distribution(1700000000.5, 'world', t_s, means, cov)


def converged_string():
    t_s = np.linspace(0.0, 1.0, 11)
    mean = np.column_stack([np.zeros((11, 3)), np.full((11, 3), 0.2),
                            np.outer(t_s, [0.5, 0.0, 0.1])])
    movement = converged_movement_from_mean('p01', 2, [0.1, 0.2, 0.3], [0.4, 0.5, 0.6], t_s,
                                            mean, n_observations=57, kl_last=0.003,
                                            stamp_s=1700000001.0)
    return string_from_converged(movement)


def publish_when_matched(node, msg_type, topic, qos, messages):
    publisher = node.create_publisher(msg_type, topic, qos)
    assert wait_until(lambda: publisher.get_subscription_count() >= 1, 20.0), (
        f'no subscriber on {topic}')
    for msg in messages:
        publisher.publish(msg)
    return publisher


def test_echo_decodes_distribution_and_json_and_survives_bad_json(context):
    node = Node(f'echo_source_{TOKEN}', context=context)
    try:
        cloud_topic = f'/{TOKEN}/prediction/distribution'
        json_topic = f'/{TOKEN}/converged'
        # The cloud publisher exists first so echo discovers the type from the graph.
        cloud_pub = node.create_publisher(PointCloud2, cloud_topic, PREDICTION_QOS)
        echo_cloud = start_tool('echo', cloud_topic, '--count', '1', '--timeout-s', '25')
        echo_json = start_tool('echo', json_topic, '--type', 'std_msgs/msg/String',
                               '--count', '3', '--timeout-s', '25')
        try:
            assert wait_until(lambda: cloud_pub.get_subscription_count() >= 1, 20.0)
            cloud_pub.publish(distribution_cloud())
            good = converged_string()
            publish_when_matched(node, String, json_topic, CONVERGED_QOS,
                                 [good, String(data='{"schema": "converged/1", oops'), good])
            code_cloud, out_cloud, err_cloud = finish(echo_cloud)
            code_json, out_json, err_json = finish(echo_json)
        finally:
            for proc in (echo_cloud, echo_json):
                if proc.poll() is None:
                    proc.kill()
                    proc.communicate()
    finally:
        node.destroy_node()
    assert code_cloud == 0, out_cloud + err_cloud
    line = out_cloud.strip().splitlines()[0]
    assert line.startswith('[1] distribution stamp=1700000000.500 frame=world steps=4')
    assert 'points=shoulder,elbow,wrist' in line
    assert 'first_wrist=(0.400, 0.100, 0.200)' in line
    assert 'last_wrist=(0.700, 0.100, 0.250)' in line
    assert 'last_wrist_cov_trace=0.006m^2' in line
    assert code_json == 0, out_json + err_json
    lines = out_json.strip().splitlines()
    assert len(lines) == 3, out_json
    assert lines[0].startswith('[1] converged/1 person=p01 target=2 samples=11')
    assert lines[1].startswith('[2] BAD std_msgs/msg/String: expected JSON text')
    assert lines[2].startswith('[3] converged/1 person=p01')
    assert '3 messages, 1 bad' in err_json


@pytest.mark.parametrize('module, options', [
    ('replay', ['--rate', '--loop', '--start-offset-s', '--topics', '--clock', '--no-clock',
                '--wait-for-subscribers', '--wait-timeout-s', '--remap', '--duration-s']),
    ('record', ['OUTPUT_DIR', '--topics', '--duration-s', '--all-prediction-topics',
                '--discovery-timeout-s']),
    ('echo', ['TOPIC', '--count', '--timeout-s', '--type']),
])
def test_help_names_options(module, options):
    result = run_tool(module, '--help')
    assert result.returncode == 0, result.stderr
    for option in options:
        assert option in result.stdout, f'{module} --help does not name {option}'


def test_tools_report_bad_arguments_clearly(tmp_path):
    missing = run_tool('replay', str(tmp_path / 'nope'))
    assert missing.returncode == 2
    assert 'not found' in missing.stderr
    bad_rate = run_tool('replay', str(BUNDLED_BAG), '--rate', '0')
    assert bad_rate.returncode == 2 and '--rate' in bad_rate.stderr
    existing = run_tool('record', str(tmp_path), '--topics', '/x')
    assert existing.returncode == 2 and 'exists' in existing.stderr


def test_record_keeps_latched_messages_and_finalises_on_duration(context, tmp_path):
    node = Node(f'latched_source_{TOKEN}', context=context)
    topic = f'/{TOKEN}/latched/converged'
    out_dir = tmp_path / 'latched'
    try:
        # Published before the recorder exists: only TRANSIENT_LOCAL brings them over.
        publisher = node.create_publisher(String, topic, CONVERGED_QOS)
        good = converged_string()
        publisher.publish(good)
        publisher.publish(String(data='second'))
        recorder = start_tool('record', str(out_dir), '--topics', topic, '--duration-s', '2',
                              '--progress-interval-s', '0')
        code, out, err = finish(recorder)
    finally:
        node.destroy_node()
    assert code == 0, out + err
    assert 'RELIABLE/TRANSIENT_LOCAL' in out
    assert 'duration: 2 messages' in out
    with Reader(out_dir) as reader:
        assert [c.msgtype for c in reader.connections] == ['std_msgs/msg/String']
        offered = reader.connections[0].ext.offered_qos_profiles
        assert [q.durability.name for q in offered] == ['TRANSIENT_LOCAL']
        assert [q.reliability.name for q in offered] == ['RELIABLE']  # depth: not discoverable
        texts = [deserialize_message(raw, String).data
                 for _, _, raw in reader.messages()]
    assert texts == [good.data, 'second']


def test_record_sigterm_writes_a_complete_empty_bag(context, tmp_path):
    node = Node(f'sigterm_probe_{TOKEN}', context=context)
    topic = f'/{TOKEN}/nothing'
    out_dir = tmp_path / 'empty'
    recorder = start_tool('record', str(out_dir), '--topics', f'{topic}:=std_msgs/msg/String',
                          '--progress-interval-s', '0')
    try:
        assert wait_until(lambda: node.count_subscribers(topic) >= 1, 20.0)
        recorder.send_signal(signal.SIGTERM)
        code, out, err = finish(recorder)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.communicate()
        node.destroy_node()
    assert code == 0, out + err
    assert 'SIGTERM: 0 messages' in out
    with Reader(out_dir) as reader:
        assert reader.message_count == 0
        assert [c.topic for c in reader.connections] == [topic]


def test_echo_summaries_without_ros_graph():
    info = PredictionInfo(person_id='p01', movement_id=4, phase=0.42,
                          target_probabilities=(0.25, 0.75), model_version=3,
                          status='predicting', stamp_s=1700000000.25)
    line = summarize(string_from_prediction_info(info), 'std_msgs/msg/String',
                     '/h1/prediction/info')
    assert line == ('prediction_info/1 person=p01 movement=4 phase=0.420 targets=[0.25, 0.75] '
                    'model_version=3 status=predicting stamp=1700000000.250')
    with pytest.raises(MessageError, match='schema'):
        summarize(String(data='{"schema": "converged/9"}'), 'std_msgs/msg/String', '/x')
    assert summarize(String(data='hello'), 'std_msgs/msg/String', '/chatter') == (
        "string (5 chars) 'hello'")
    bad_cloud = distribution_cloud()
    bad_cloud.point_step = 40
    with pytest.raises(MessageError, match='expected point_step 80, got 40'):
        summarize(bad_cloud, 'sensor_msgs/msg/PointCloud2', '/h1/prediction/distribution')
    clock = Clock()
    clock.clock.sec = 5
    assert summarize(clock, 'rosgraph_msgs/msg/Clock').startswith('rosgraph_msgs/msg/Clock ')
