"""Bringup in separate processes: real poses over DDS in, predictions out, clean stop."""

import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import threading
import time

from geometry_msgs.msg import PoseStamped
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from msg_adapters import distribution_from_point_cloud, pose_stamped_from_position
from msg_adapters.bag_io import read_pose_bag
from reach_ros.qos import POSE_QOS
from reach_tools.arm_report import default_bag_path
from reach_tools.ros_common import wait_until

NAMESPACE = '/adl008/right'
JOINTS = ('shoulder', 'elbow', 'wrist')


def test_bringup_predicts_real_poses_and_stops_cleanly(tmp_path):
    bringup = subprocess.Popen(
        [sys.executable, '-m', 'reach_tools.bringup', '--namespaces', NAMESPACE,
         '--model-dir', str(tmp_path / 'models')],
        env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node('bringup_test', context=context, namespace=NAMESPACE)
    clouds = []
    node.create_subscription(PointCloud2, 'prediction/distribution', clouds.append,
                             QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    publishers = {j: node.create_publisher(PoseStamped, f'{j}/pose', POSE_QOS)
                  for j in JOINTS}
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    failure = None
    try:
        assert wait_until(lambda: all(p.get_subscription_count() for p in publishers.values())
                          and node.count_publishers(f'{NAMESPACE}/prediction/distribution'),
                          60.0), 'the predictor did not come up'
        streams = read_pose_bag(default_bag_path(),
                                topics=[f'{NAMESPACE}/{j}/pose' for j in JOINTS])
        shoulder, elbow, wrist = (streams[f'{NAMESPACE}/{j}/pose'] for j in JOINTS)
        # ADL008's right arm: FR1 and FR2 (289 + 278 samples), at about 2x real time.
        for i in range(289 + 278):
            for joint, stream in zip(JOINTS, (shoulder, elbow, wrist)):
                publishers[joint].publish(pose_stamped_from_position(
                    stream.stamps_ns[i] * 1e-9, stream.positions_m[i], 'world'))
            time.sleep(0.005)
        if not wait_until(lambda: len(clouds) > 5, 30.0):
            failure = 'no predictions arrived'
        else:
            _, frame_id, t_s, means, _, _ = distribution_from_point_cloud(clouds[-1])
            assert frame_id == 'world' and len(t_s) == means.shape[0] > 1
    finally:
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
        rclpy.shutdown(context=context)
        bringup.send_signal(signal.SIGINT)
        try:
            output, _ = bringup.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            bringup.kill()
            output, _ = bringup.communicate()
    assert failure is None, f'{failure}; bringup output:\n{output}'
    assert bringup.returncode == 0, output
    assert 'starting predictor /adl008/right' in output and 'starting ioc_worker' in output
    assert not list(Path(tmp_path).glob('models/pending/*.json'))


class OutputLines:
    """The lines a process writes, read on a thread; wait for one matching a pattern."""

    def __init__(self, process):
        self.lines = []
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._read, args=(process,), daemon=True)
        self.thread.start()

    def _read(self, process):
        for line in process.stdout:
            with self.lock:
                self.lines.append(line)

    def wait_for(self, pattern, timeout_s, after=0):
        """Return (index, match) of the first line from ``after`` matching ``pattern``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for i, line in enumerate(self.lines[after:], after):
                    match = re.search(pattern, line)
                    if match:
                        return i, match
            time.sleep(0.1)
        raise AssertionError(f'no line matching {pattern!r}:\n{self.text()}')

    def text(self):
        with self.lock:
            return ''.join(self.lines)


def test_bringup_restarts_a_killed_node_and_the_others_go_on(tmp_path):
    bringup = subprocess.Popen(
        [sys.executable, '-m', 'reach_tools.bringup', '--no-ioc-worker',
         '--namespaces', '/killed/right', '/other/right'],
        env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output = OutputLines(bringup)
    try:
        _, killed = output.wait_for(r'predictor /killed/right: pid (\d+)', 30.0)
        _, other = output.wait_for(r'predictor /other/right: pid (\d+)', 30.0)
        output.wait_for(r"predicting person 'killed'", 60.0)
        output.wait_for(r"predicting person 'other'", 60.0)
        os.kill(int(killed[1]), signal.SIGKILL)
        i, _ = output.wait_for(r'predictor /killed/right exited with code -9 after .*; '
                               r'restarting in 1 s \(restart 1\)', 10.0)
        _, again = output.wait_for(r'predictor /killed/right: pid (\d+)', 10.0, after=i)
        assert again[1] != killed[1]
        output.wait_for(r"predicting person 'killed'", 60.0, after=i)
        # The other node was not touched.
        os.kill(int(other[1]), 0)
        assert output.text().count('predictor /other/right: pid') == 1
    finally:
        bringup.send_signal(signal.SIGINT)
        try:
            bringup.wait(timeout=60)
        except subprocess.TimeoutExpired:
            bringup.kill()
            bringup.wait()
        output.thread.join(timeout=5.0)
    assert bringup.returncode == 0, output.text()
    assert 'restarts: predictor /killed/right 1' in output.text()
