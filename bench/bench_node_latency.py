"""Latency, CPU share and throughput of the predictor node over real DDS, three processes.

Process 1: the predictor node, run as ``python -m reach_ros.predictor_node --ros-args ...``
(namespace ``/bench/right``, ADL003's arm). Process 2: a feeder that publishes the bundled
bag's ``/adl003/right`` shoulder, elbow and wrist poses at ``--rate-hz`` per topic. The
100 Hz recording is resampled (linear interpolation in recording time) to the rate and
played at real speed, so the movements keep their real velocities and durations (the
segmentation and the ProMP durations depend on them); the 2 s gaps between the bag's
trials are shortened to 0.5 s. Every frame's three messages carry one header stamp = the
wall clock just before the first of them is published; a feeder that runs late skips
frames instead of publishing a burst. Process 3 (this one): a listener that stamps each
``prediction/distribution`` on receipt. Printed per run, with the load average after it:
three latencies from the pose stamp (the acquisition time of the newest observation
used), to the node's DDS write of the distribution (the middleware's source timestamp,
"published"), to its DDS receipt in the listener, and to the listener's callback; the
published p99 within the first 30 predictions of each movement against after them; the
node's ``/diagnostics`` (samples received, assembled, dropped, predictions, coalesced
samples) and its CPU share (psutil).

Run: ``.venv/bin/python bench/bench_node_latency.py [--rate-hz 250] [--duration-s 30]
[--executor events|single] [--repeat 2] [--baseline] [--node-arg NAME:=VALUE ...]
[--compare-tree DIR] [--compare-arg NAME:=VALUE ...] [--listener-priority N]``.
``--role core`` times the node's core alone on the same stream (no ROS), by kind of
prediction; ``--floor`` puts a relay in place of the node (its subscriptions, a
prediction-sized distribution on every wrist pose, nothing computed): the floor that DDS,
rclpy and the machine leave. The machine is shared, so compare at the same load:
``--baseline`` alternates each run with the node without coalescing, ``--compare-tree
DIR`` with the node of another source tree (e.g. ``git archive REV | tar -x -C DIR``),
``--compare-arg`` with the node given more parameters. With ``--node-arg
prediction.publish_resting:=true`` the resting outputs (a posture held for 0.5 s) are
timed apart: the same path without the prediction's maths. A private ``ROS_DOMAIN_ID``
and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keep the traffic apart from other
sessions. Figures of past runs: ``docs/tuning/ros.md``.

Every run publishes the outputs the node had before the planner outputs (the planner
trajectories and the occupancy switched off), so the figures stay comparable.
``--planner-outputs`` adds after each run one with them on (``prediction/trajectory``,
``prediction/joint_trajectory``, ``prediction/occupancy``, each with a subscriber in the
listener) and prints their publication costs from the node's diagnostics beside the
distribution's.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import time

from node_bench_common import (
    bench_environment, diag_int, feed, JOINTS, NAMESPACE, node_and_listener, normal_scheduling,
    percentiles_ms, resampled_stream, ROOT, start_node,
)
import numpy as np

MOVEMENT_START_PREDICTIONS = 30   # where the tail falls (by_position)
# The outputs of every run: those before the planner outputs.
TODAY_OUTPUTS = ['-p', 'planner.trajectories:=false', '-p', 'occupancy.enabled:=false']
PLANNER_TOPICS = (('prediction/trajectory', 'trajectory_msgs.msg', 'MultiDOFJointTrajectory'),
                  ('prediction/joint_trajectory', 'trajectory_msgs.msg', 'JointTrajectory'),
                  ('prediction/occupancy', 'sensor_msgs.msg', 'PointCloud2'))


# ------------------------------------------------------------------------------- relay


def run_relay(namespace: str) -> None:
    """Stand in for the node: the floor of the transport, rclpy and the scheduling.

    The predictor node's subscriptions (raw, its QoS) and a node's diagnostics; on every
    wrist pose it publishes one prediction-sized ``prediction/distribution`` (50 steps,
    built once by msg_adapters) with that pose's stamp spliced in (CDR: encapsulation, then
    ``header.stamp``, in both messages). No assembly, no core, no secondary topics: what
    is left of the latency is DDS in and out, rclpy's executor and the machine.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import serialized_point_cloud_from_distribution
    from reach_ros.node_main import make_executor
    from reach_ros.predictor_node import freeze_start_up_objects
    from reach_ros.qos import DEFAULT_QOS, POSE_QOS, PREDICTION_QOS
    n_steps = 50
    means = np.tile(np.array([[0.0, -0.2, 1.4], [0.1, -0.3, 1.2], [0.3, -0.3, 1.1]]),
                    (n_steps, 1, 1))
    covs = np.tile(1e-4 * np.eye(3), (n_steps, 3, 1, 1))
    template = bytearray(serialized_point_cloud_from_distribution(
        0.0, 'world', np.linspace(0.02, 1.0, n_steps), means, covs))
    rclpy.init()
    node = rclpy.create_node('reach_predictor', namespace=namespace)
    pub = node.create_publisher(PointCloud2, 'prediction/distribution', PREDICTION_QOS)
    diag_pub = node.create_publisher(DiagnosticArray, '/diagnostics', DEFAULT_QOS)
    counts = {j: 0 for j in JOINTS}

    def on_pose(joint: str, data: bytes) -> None:
        counts[joint] += 1
        if joint == 'wrist':
            template[4:12] = data[4:12]
            pub.publish(bytes(template))
            counts['published'] = counts.get('published', 0) + 1

    for joint in JOINTS:
        node.create_subscription(PoseStamped, f'{joint}/pose',
                                 lambda data, joint=joint: on_pose(joint, data), POSE_QOS,
                                 raw=True)

    def diagnostics() -> None:
        values = {f'received.{j}': str(counts[j]) for j in JOINTS}
        values['predictions'] = values['core.samples'] = str(counts.get('published', 0))
        status = DiagnosticStatus(name=node.get_fully_qualified_name().lstrip('/')
                                  .replace('/', '.'),
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        diag_pub.publish(DiagnosticArray(status=[status]))

    node.create_timer(0.5, diagnostics)
    executor = make_executor('events')
    executor.add_node(node)
    freeze_start_up_objects()
    try:
        while node.context.ok():
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def core_costs(rate_hz: float, duration_s: float) -> None:
    """Time the node's core on the feeder's stream, without ROS; print cost by kind."""
    from bench_pipeline import InlineExecutor   # (this script's folder is on sys.path)
    from threadpoolctl import threadpool_limits

    from hybrid_predictor.config import PredictorConfig
    from hybrid_predictor.core import PredictorCore
    from ioc_worker.arm_model import arm_params_from_anthropometry

    t, x = resampled_stream(rate_hz)
    keep = t < t[0] + duration_s + 6.0   # the node runs about 6 s before the feeder ends
    t, x = t[keep], x[keep]
    # The node's defaults: the node's arm (bench: no anthropometry), no known targets.
    core = PredictorCore('bench', 'R', arm_params_from_anthropometry(), PredictorConfig(),
                         executor=InlineExecutor())
    kinds: dict[str, list[float]] = {'first of a movement': [], 'one target mixed': [],
                                     'two or more targets mixed': []}
    every = []
    with threadpool_limits(1):
        for i in range(t.size):
            first = core._running is None
            seeds = core.stats.get('seeds_requested', 0)
            started = time.perf_counter()
            out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
            elapsed = (time.perf_counter() - started) * 1e3
            if out is None or core.stats.get('seeds_requested', 0) > seeds:
                continue   # between movements, or a synchronous seed (the node's is not)
            every.append(elapsed)
            mixed = int(np.sum(out.target_probabilities
                               >= PredictorConfig().prediction.min_target_probability))
            kind = ('first of a movement' if first else
                    'one target mixed' if mixed <= 1 else 'two or more targets mixed')
            kinds[kind].append(elapsed)
    print(f'core alone, {rate_hz:.0f} Hz, {t[-1] - t[0]:.0f} s of the stream, '
          f'{len(every)} predictions: median {np.median(every):.2f} ms, p99 '
          f'{np.percentile(every, 99):.2f} ms')
    for kind, values in kinds.items():
        if values:
            print(f'  {kind}: {len(values)} ({100 * len(values) / len(every):.1f} %), median '
                  f'{np.median(values):.2f} ms, max {np.max(values):.2f} ms')
    print(f'  stats: {core.stats}')


def one_run(env: dict[str, str], executor: str, rate_hz: float, duration_s: float,
            label: str, node_args: list[str] | None = None, tree: Path | None = None,
            relay: bool = False, planner: bool = False) -> dict:
    """Start a node, feed it for ``duration_s``, print and return the figures.

    ``planner``: with the planner outputs on and subscribed (else switched off).
    """
    import importlib

    import psutil
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    node_args = list(node_args or []) + ([] if planner or relay else TODAY_OUTPUTS)
    if relay:
        node = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), '--role',
                                 'relay', '--namespace', NAMESPACE],
                                env=env, cwd=str(ROOT), preexec_fn=normal_scheduling)
    else:
        node = start_node(env, executor, NAMESPACE, node_args, tree)
    with node_and_listener(node, NAMESPACE) as listener:
        if listener is None:
            print(f'{label}: the node did not come up')
            return {}
        proc = psutil.Process(node.pid)
        planner_counts = {}
        if planner:
            for topic, module, name in PLANNER_TOPICS:
                planner_counts[topic] = []
                listener.node.create_subscription(
                    getattr(importlib.import_module(module), name), f'{NAMESPACE}/{topic}',
                    lambda msg, kept=planner_counts[topic]: kept.append(1),
                    QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        before = dict(listener.diagnostics)
        cpu0, wall0 = proc.cpu_times(), time.monotonic()
        wall_start_ns = time.time_ns()
        listener.reset()
        summary = feed(env, listener, rate_hz, duration_s, NAMESPACE)
        cpu1, wall1 = proc.cpu_times(), time.monotonic()
        listener.spin_for(1.5)   # the last diagnostics
        after = listener.diagnostics
        rss_mb = proc.memory_info().rss / 2**20
    cpu_s = (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)
    wall = wall1 - wall0
    resting = np.asarray(listener.resting, dtype=bool)
    latencies = np.asarray(listener.latencies_ns)
    lat = percentiles_ms(list(latencies[~resting]))
    lat_resting = percentiles_ms(list(latencies[resting]))
    published = np.asarray(listener.published_ns)
    delivered = np.asarray(listener.delivered_ns)
    sent = summary.get('frames_sent', 0)
    received = {j: diag_int(after, f'received.{j}') - diag_int(before, f'received.{j}')
                for j in JOINTS}
    samples = diag_int(after, 'core.samples') - diag_int(before, 'core.samples')
    predictions = diag_int(after, 'predictions') - diag_int(before, 'predictions')
    dropped = {k: v for k, v in after.items() if k.startswith('dropped.')}
    result = {'label': label, 'executor': executor, 'rate_hz': rate_hz,
              'feeder': summary, 'latency_ms': lat, 'resting_latency_ms': lat_resting,
              'published_latency_ms': percentiles_ms(list(published[~resting])),
              'delivered_latency_ms': percentiles_ms(list(delivered[~resting])),
              'resting_published_latency_ms': percentiles_ms(list(published[resting])),
              'cpu_share': cpu_s / wall,
              'predictions_per_s_received': len(listener.latencies_ns) / wall,
              'predictions_published': predictions, 'frames_sent': sent,
              'received': received, 'samples_assembled': samples,
              'samples_lost': sent - samples, 'dropped': dropped, 'rss_mb': rss_mb,
              'node_latency_ms': {k: after[k] for k in after if '_ms.' in k},
              'coalesced': diag_int(after, 'samples_coalesced'),
              'secondary_flushed': diag_int(after, 'secondary_flushed'),
              'seeds_applied': diag_int(after, 'core.seeds_applied'),
              'planner': ({'received': {t: len(v) for t, v in planner_counts.items()},
                           **{k: after[k] for k in after if k.startswith('planner.')}}
                          if planner else {}),
              # per prediction, for a look at where the tail falls (--json)
              'series': {'receive_s': ((np.asarray(listener.receive_ns) - wall_start_ns)
                                       * 1e-9).round(4).tolist(),
                         'published_ms': (published * 1e-6).round(3).tolist(),
                         'resting': resting.tolist()}}
    result['published_by_position_ms'] = by_position(
        np.asarray(listener.receive_ns)[~resting] * 1e-9, published[~resting] * 1e-6)
    print_result(result)
    return result


def by_position(receive_s: np.ndarray, published_ms: np.ndarray,
                n_first: int = MOVEMENT_START_PREDICTIONS) -> dict[str, float]:
    """p99 of the published latency in the first ``n_first`` predictions of a movement and after.

    A movement starts where the predictions resume after a pause of more than 50 ms (the
    node publishes nothing between movements).
    """
    if published_ms.size == 0:
        return {}
    starts = np.r_[0, np.flatnonzero(np.diff(receive_s) > 0.05) + 1]
    index = np.arange(published_ms.size)
    position = index - starts[np.searchsorted(starts, index, side='right') - 1]
    early, late = published_ms[position < n_first], published_ms[position >= n_first]
    return {'movements': int(starts.size),
            'early_p99': float(np.percentile(early, 99)) if early.size else float('nan'),
            'late_p99': float(np.percentile(late, 99)) if late.size else float('nan'),
            'early_share_above_4ms': float(np.sum(early > 4.0))
            / max(int(np.sum(published_ms > 4.0)), 1)}


def print_result(r: dict) -> None:
    """Print one run's figures."""
    lat = r['latency_ms']
    f = r['feeder']
    print(f"{r['label']}: executor {r['executor']}, {r['rate_hz']:.0f} Hz per topic "
          f"(feeder: {f.get('rate_hz', 0):.1f} frames/s including the trial gaps, "
          f"{f.get('skipped_frames', 0)} frames skipped when it ran late, stamps at least "
          f"{f.get('min_stamp_spacing_ms', 0):.2f} ms apart)")
    if lat:
        pub, dlv = r['published_latency_ms'], r['delivered_latency_ms']
        for what, q in (("published (DDS source stamp of the node's write)", pub),
                        ('delivered (DDS receive stamp in the listener)', dlv),
                        ('received (listener callback)', lat)):
            print(f"  stamp -> distribution {what}: p50 {q['p50']:.2f} ms, p95 "
                  f"{q['p95']:.2f} ms, p99 {q['p99']:.2f} ms, max {q['max']:.2f} ms "
                  f"(n = {q['n']})")
        where = r.get('published_by_position_ms')
        if where:
            print(f'  published p99 in the first {MOVEMENT_START_PREDICTIONS} predictions of '
                  f"each of {where['movements']} movements {where['early_p99']:.2f} ms, after "
                  f"them {where['late_p99']:.2f} ms; of the predictions published over 4 ms, "
                  f"{100 * where['early_share_above_4ms']:.0f} % were in those first ones")
    else:
        print('  no prediction received')
    rest = r.get('resting_latency_ms')
    if rest:
        print(f'  resting outputs (prediction.publish_resting: the same path without the '
              f"prediction): p50 {rest['p50']:.2f} ms, p95 {rest['p95']:.2f} ms, p99 "
              f"{rest['p99']:.2f} ms (n = {rest['n']}); published p99 "
              f"{r['resting_published_latency_ms'].get('p99', float('nan')):.2f} ms")
    print(f"  predictor CPU share {100 * r['cpu_share']:.0f} % of one core; "
          f"{r['predictions_per_s_received']:.1f} predictions/s received, "
          f"{r['predictions_published']} published")
    print(f"  frames sent {r['frames_sent']}, poses received {r['received']}, samples "
          f"assembled {r['samples_assembled']} (lost {r['samples_lost']}), coalesced "
          f"{r['coalesced']}, dropped {r['dropped'] or 'none'}, secondary messages flushed "
          f"with the next distribution {r.get('secondary_flushed', 0)}")
    print(f"  node's own latency (diagnostics, last window): {r['node_latency_ms']}; "
          f"seeds applied {r['seeds_applied']}; RSS {r['rss_mb']:.0f} MB")
    planner = r.get('planner')
    if planner:
        node = r['node_latency_ms']
        print(f"  planner outputs: received {planner['received']}; publication p50 / p99, "
              f"ms: distribution {node.get('publish_ms.p50', '?')} / "
              f"{node.get('publish_ms.p99', '?')} (executor thread), trajectories "
              f"{planner.get('planner.trajectory_ms.p50', '?')} / "
              f"{planner.get('planner.trajectory_ms.p99', '?')} (executor thread, with the "
              f"paths), occupancy {planner.get('planner.occupancy_compute_ms.p50', '?')} / "
              f"{planner.get('planner.occupancy_compute_ms.p99', '?')} sampling + "
              f"{planner.get('planner.occupancy_publish_ms.p50', '?')} / "
              f"{planner.get('planner.occupancy_publish_ms.p99', '?')} publishing (own "
              f"thread); {planner.get('planner.occupancy_published', '?')} clouds")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--role', choices=('bench', 'core', 'relay'), default='bench',
                        help="'core': no ROS, the node's core fed the same resampled stream "
                             'in this process (seeds inline, not timed), per-prediction cost '
                             "by kind; 'relay': the process the bench starts for --floor")
    parser.add_argument('--rate-hz', type=float, default=250.0)
    parser.add_argument('--duration-s', type=float, default=30.0)
    parser.add_argument('--executor', default='events', choices=('events', 'single'))
    parser.add_argument('--repeat', type=int, default=2)
    parser.add_argument('--namespace', default=NAMESPACE)
    parser.add_argument('--baseline', action='store_true',
                        help='after each run, one with coalesce.max_messages:=0 (predict on '
                             'every sample: the node before coalescing)')
    parser.add_argument('--node-arg', dest='node_args', action='append', default=[],
                        metavar='NAME:=VALUE',
                        help='extra node parameter of every run (repeatable), e.g. '
                             'seeding.enabled:=false')
    parser.add_argument('--compare-tree', type=Path, default=None,
                        help='after each run, one with the node of this source tree (e.g. '
                             '`git archive COMMIT | tar -x -C DIR`), for a ratio at the same '
                             'load')
    parser.add_argument('--compare-arg', dest='compare_args', action='append', default=[],
                        metavar='NAME:=VALUE',
                        help='after each run, one with these node parameters added '
                             '(repeatable), for a ratio at the same load')
    parser.add_argument('--listener-priority', type=int, default=0,
                        help='SCHED_FIFO priority of this process, i.e. the listener and the '
                             'feeder it starts (a realtime consumer and mocap driver beside a '
                             'node run with realtime.priority), for every run; 0 = normal')
    parser.add_argument('--floor', action='store_true',
                        help='after each run, one with a relay in place of the node (the '
                             "node's subscriptions; on every wrist pose a prediction-sized "
                             'distribution with its stamp, nothing computed): the latency '
                             'that DDS, rclpy and the machine leave')
    parser.add_argument('--planner-outputs', action='store_true',
                        help='after each run, one with the planner outputs on (trajectories, '
                             'occupancy) and subscribed: their publication costs beside '
                             "today's outputs at the same load")
    parser.add_argument('--json', type=Path, help='write the results here')
    args = parser.parse_args()
    if args.role == 'core':
        core_costs(args.rate_hz, args.duration_s)
        return
    if args.role == 'relay':
        run_relay(args.namespace)
        return
    env = bench_environment()
    if args.listener_priority:
        from reach_ros.predictor_node import use_realtime_scheduling
        print(f'listener and feeder: {use_realtime_scheduling(args.listener_priority)}')
    results = []
    extra = [arg for value in args.node_args for arg in ('-p', value)]
    for i in range(args.repeat):
        results.append(one_run(env, args.executor, args.rate_hz, args.duration_s,
                               f'run {i + 1}', extra))
        if args.compare_tree is not None:
            results.append(one_run(env, args.executor, args.rate_hz, args.duration_s,
                                   f'run {i + 1}, node of {args.compare_tree}', extra,
                                   args.compare_tree))
        if args.compare_args:
            results.append(one_run(env, args.executor, args.rate_hz, args.duration_s,
                                   f"run {i + 1}, with {' '.join(args.compare_args)}",
                                   extra + [a for v in args.compare_args for a in ('-p', v)]))
        if args.floor:
            results.append(one_run(env, args.executor, args.rate_hz, args.duration_s,
                                   f'run {i + 1}, relay (the floor)', relay=True))
        if args.planner_outputs:
            results.append(one_run(env, args.executor, args.rate_hz, args.duration_s,
                                   f'run {i + 1}, with the planner outputs', extra,
                                   planner=True))
        if args.baseline:
            results.append(one_run(env, args.executor, args.rate_hz, args.duration_s,
                                   f'run {i + 1}, baseline without coalescing',
                                   extra + ['-p', 'coalesce.max_messages:=0']))
        print(f'  load average after the run {os.getloadavg()}')
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == '__main__':
    main()
