"""What the node benches share: the node process, the pose feeder and the listener.

Run as a script, this module is the feeder process of :func:`feed`: ``python
bench/node_bench_common.py --rate-hz R --duration-s D --namespace NS --start-s S``.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from contextlib import contextmanager
import json
import os
from pathlib import Path
import random
import subprocess
import sys
import time

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'ue_adl_adl003_adl008'
SOURCE = '/adl003/right'
NAMESPACE = '/bench/right'
JOINTS = ('shoulder', 'elbow', 'wrist')
GAP_S = 0.5
RESTING_HORIZON_S = 0.5   # the node's default prediction.resting_horizon_s
RESTING_STD_M = 0.005     # its promp.noise_std_m, the resting outputs' std


def ros_environment() -> dict[str, str]:
    """Return os.environ with a private domain id (kept if already set) and loopback only."""
    env = dict(os.environ)
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(101, 200)))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['OPENBLAS_NUM_THREADS'] = '1'
    return env


def bench_environment(note: str = '') -> dict[str, str]:
    """Set :func:`ros_environment` in this process, print the domain id and load; return it."""
    env = ros_environment()
    os.environ.update(env)
    print(f'ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}, load average {os.getloadavg()}{note}',
          flush=True)
    return env


def start_node(env: dict[str, str], executor: str, namespace: str = NAMESPACE,
               extra: list[str] | None = None, tree: Path | None = None) -> subprocess.Popen:
    """Start the predictor node process (ADL003's anthropometry, default config).

    ``tree``: run the node of another source tree (``python -m`` puts the working
    directory first on ``sys.path``, so its packages shadow the installed ones).
    """
    cmd = [sys.executable, '-m', 'reach_ros.predictor_node', '--ros-args',
           '-r', f'__ns:={namespace}', '-p', 'person_id:=adl003', '-p', 'side:=R',
           '-p', f'executor:={executor}', '-p', 'diagnostics.period_s:=0.5',
           '-p', 'arm.height_m:=1.8', '-p', 'arm.mass_kg:=80.0', '--log-level', 'warn']
    # Normal scheduling whatever this process runs under (--listener-priority): the node
    # sets its own (realtime.priority).
    return subprocess.Popen(cmd + list(extra or []), env=env, cwd=str(tree or ROOT),
                            preexec_fn=normal_scheduling)


def normal_scheduling() -> None:
    """Reset the calling process to SCHED_OTHER (a ``preexec_fn``)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def stop_process(process: subprocess.Popen | None) -> None:
    """Terminate a child process; kill it if it has not ended 10 s later."""
    if process is None:
        return
    process.terminate()
    try:
        process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        process.kill()


@contextmanager
def node_and_listener(node: subprocess.Popen,
                      namespace: str) -> Iterator[Listener | None]:
    """Yield a :class:`Listener` once ``node`` is up (None if it did not come up); stop both."""
    listener = Listener(namespace)
    try:
        yield listener if wait_for_node(listener) else None
    finally:
        listener.close()
        stop_process(node)


def resampled_stream(rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the bag's stream resampled to ``rate_hz``: play times (s) and (n, 3, 3) m."""
    from msg_adapters.bag_io import read_pose_bag
    topics = [f'{SOURCE}/{j}/pose' for j in JOINTS]
    streams = read_pose_bag(BAG, topics)
    t = streams[topics[0]].stamps_ns * 1e-9
    x = np.stack([streams[k].positions_m for k in topics], axis=1)
    breaks = np.flatnonzero(np.diff(t) > 0.1) + 1
    times, positions, offset = [], [], 0.0
    for seg in np.split(np.arange(t.size), breaks):
        ts, xs = t[seg] - t[seg[0]], x[seg]
        grid = np.arange(0.0, ts[-1], 1.0 / rate_hz)
        interp = np.stack([[np.interp(grid, ts, xs[:, p, c]) for c in range(3)]
                           for p in range(3)]).transpose(2, 0, 1)
        times.append(grid + offset)
        positions.append(interp)
        offset += ts[-1] + GAP_S
    return np.concatenate(times), np.concatenate(positions)


def run_feeder(rate_hz: float, duration_s: float, namespace: str, start_s: float) -> None:
    """Publish the resampled stream with wall-clock stamps; print a JSON summary."""
    import rclpy
    from geometry_msgs.msg import PoseStamped

    from reach_ros.qos import replay_qos_for_topic
    times, positions = resampled_stream(rate_hz)
    rclpy.init()
    node = rclpy.create_node('bench_feeder')
    topics = [f'{namespace}/{j}/pose' for j in JOINTS]
    pubs = [node.create_publisher(PoseStamped, t, replay_qos_for_topic(t)) for t in topics]
    deadline = time.monotonic() + 20.0
    while any(p.get_subscription_count() == 0 for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)   # discovery settles both ways
    msgs = [PoseStamped() for _ in JOINTS]
    for m in msgs:
        m.header.frame_id = 'world'
        m.pose.orientation.w = 1.0
    first = int(np.searchsorted(times, start_s))
    # Play times from the first frame on, looping the stream (wall-clock stamps keep
    # increasing across the loop).
    play = np.concatenate([times[first:] - times[first],
                           times + times[-1] - times[first] + GAP_S])
    play = play[play <= duration_s]
    order = np.concatenate([np.arange(first, times.size), np.arange(times.size)])
    t0 = time.monotonic()
    sent, skipped, k = 0, 0, 0
    last_ns, min_spacing_ns = None, 10**18
    while k < play.size:
        wait = t0 + play[k] - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        elif wait < -0.5 / rate_hz:
            # Over half a period late (the machine stalled): skip to the frame due now
            # instead of publishing a burst of frames stamped a few us apart.
            # (then wait for that frame's time: publishing it at once would stamp it a
            # few us after the previous one).
            due = int(np.searchsorted(play, time.monotonic() - t0))
            skipped += max(due - k, 0)
            k = max(due, k + 1)
            continue
        if last_ns is not None:
            # Frames at least half a period apart, whatever the sleeps and skips did.
            spacing = last_ns + 0.5e9 / rate_hz - time.time_ns()
            if spacing > 0:
                time.sleep(spacing * 1e-9)
        stamp_ns = time.time_ns()
        if last_ns is not None:
            min_spacing_ns = min(min_spacing_ns, stamp_ns - last_ns)
        last_ns = stamp_ns
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        index = order[k]
        for j, (pub, msg) in enumerate(zip(pubs, msgs)):
            msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
            p = positions[index, j]
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (
                float(p[0]), float(p[1]), float(p[2]))
            pub.publish(msg)
        sent += 1
        k += 1
    elapsed = time.monotonic() - t0
    print(json.dumps({'frames_sent': sent, 'elapsed_s': elapsed,
                      'rate_hz': sent / max(elapsed, 1e-9), 'skipped_frames': skipped,
                      'min_stamp_spacing_ms': min_spacing_ns * 1e-6}),
          flush=True)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()


class Listener:
    """Latency of ``prediction/distribution`` and the node's diagnostics, in this process."""

    def __init__(self, namespace: str) -> None:
        """Create a node in a private context with the two subscriptions."""
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from sensor_msgs.msg import PointCloud2

        from reach_ros.qos import DEFAULT_QOS, PREDICTION_QOS
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('bench_listener', context=self.context)
        self.namespace = namespace
        self.latencies_ns: list[int] = []
        self.published_ns: list[int] = []
        self.delivered_ns: list[int] = []
        self.receive_ns: list[int] = []
        self.resting: list[bool] = []
        self.diagnostics: dict[str, str] = {}
        self.node.create_subscription(PointCloud2, f'{namespace}/prediction/distribution',
                                      self._on_cloud, PREDICTION_QOS)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag,
                                      DEFAULT_QOS)
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _on_cloud(self, msg, info) -> None:
        now = time.time_ns()
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.latencies_ns.append(now - stamp)
        # The middleware's own stamps (system clock, the same clock as header.stamp on one
        # machine): source = when the node's publisher wrote the sample, received = when
        # this process's DDS reader got it, before this executor ran the callback.
        self.published_ns.append(int(info['source_timestamp']) - stamp)
        self.delivered_ns.append(int(info['received_timestamp']) - stamp)
        self.receive_ns.append(now)
        # A resting output (prediction.publish_resting) holds the posture with the
        # observation noise (0.005 m) for 0.5 s: the same path without the prediction.
        from msg_adapters import DISTRIBUTION_DTYPE
        cloud = np.frombuffer(bytes(msg.data), dtype=DISTRIBUTION_DTYPE)
        self.resting.append(bool(cloud['t'][-1] == np.float32(RESTING_HORIZON_S)
                                 and cloud['cxx'][0] == RESTING_STD_M ** 2
                                 and cloud['cxy'][0] == 0.0))

    def _on_diag(self, msg) -> None:
        for status in msg.status:
            if status.name.startswith(self.namespace.lstrip('/').replace('/', '.')) or \
                    status.name.startswith(self.namespace):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def spin_for(self, seconds: float) -> None:
        """Spin the listener for a while."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)

    def reset(self) -> None:
        """Forget the latencies so far."""
        self.latencies_ns, self.receive_ns, self.resting = [], [], []
        self.published_ns, self.delivered_ns = [], []

    def close(self) -> None:
        """Destroy the node and shut the private context down."""
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def wait_for_node(listener: Listener, timeout_s: float = 60.0) -> bool:
    """Wait until the node publishes its diagnostics (it is up and its topics exist)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not listener.diagnostics:
        listener.spin_for(0.2)
    return bool(listener.diagnostics)


def diag_int(diag: dict[str, str], key: str) -> int:
    """Return an integer diagnostics value (0 when absent)."""
    try:
        return int(float(diag.get(key, '0')))
    except ValueError:
        return 0


def feed(env: dict[str, str], listener: Listener, rate_hz: float, duration_s: float,
         namespace: str, start_s: float = 0.0) -> dict:
    """Run one feeder process to its end while the listener spins; return its summary."""
    cmd = [sys.executable, str(Path(__file__).resolve()), '--rate-hz', str(rate_hz),
           '--duration-s', str(duration_s),
           '--namespace', namespace, '--start-s', str(start_s)]
    feeder = subprocess.Popen(cmd, env=env, cwd=str(ROOT), stdout=subprocess.PIPE, text=True)
    while feeder.poll() is None:
        listener.spin_for(0.1)
    out = feeder.stdout.read().strip().splitlines()
    return json.loads(out[-1]) if out else {}


def percentiles_ms(latencies_ns: list[int]) -> dict[str, float]:
    """p50, p95, p99 and max of latencies, ms."""
    if not latencies_ns:
        return {}
    lat = np.asarray(latencies_ns) * 1e-6
    return {'p50': float(np.percentile(lat, 50)), 'p95': float(np.percentile(lat, 95)),
            'p99': float(np.percentile(lat, 99)), 'max': float(lat.max()), 'n': int(lat.size)}


def main() -> None:
    parser = argparse.ArgumentParser(description='the pose feeder process of feed()')
    parser.add_argument('--rate-hz', type=float, required=True)
    parser.add_argument('--duration-s', type=float, required=True)
    parser.add_argument('--namespace', required=True)
    parser.add_argument('--start-s', type=float, default=0.0)
    args = parser.parse_args()
    run_feeder(args.rate_hz, args.duration_s, args.namespace, args.start_s)


if __name__ == '__main__':
    main()
