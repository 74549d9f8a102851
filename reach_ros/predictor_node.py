"""The realtime predictor node: poses in, predicted trajectory distributions out.

A thin shell around :class:`hybrid_predictor.pipeline.PredictorCore`: parameters are
declared once and frozen into the core's config, pose messages are converted by
``msg_adapters``, assembled by stamp, pushed through the core, and its outputs converted
back and published. Seeding new targets (GPR + OCP) runs in a spawned worker process by
default (``seed_executor``; ``'thread'``: the core's background thread), so a late seed
never blocks a prediction and never holds this process's GIL. A bad message is logged
(throttled), counted in ``/diagnostics`` and dropped; the node goes on.

Realtime path: the pose subscriptions are raw (CDR bytes, parsed by
:func:`msg_adapters.conversions.pose_sample_from_serialized`: the rclpy message objects
cost more than the rest of a sample's path). When a pose arrives, the node first takes
every pose message already waiting in the three queues (``coalesce.max_messages``),
assembles them in stamp order and teaches the core every sample (segmentation and the
phase statistics need them all), but predicts once, on the newest: when input comes faster
than predictions can be computed, predictions are coalesced instead of queueing up
(``samples_coalesced`` in the diagnostics). The distribution goes out first, serialized
(:func:`msg_adapters.conversions.serialized_point_cloud_from_distribution`); the info and
(at most every ``secondary.min_period_s``) the paths and markers follow one per executor
event (a zero-period timer), so that a pose that arrives meanwhile is handled before them.
All objects alive after start-up are frozen out of the garbage collector (a full
collection of them took 36 ms). The diagnostics report,
per prediction, the core's time, the publishing time and the callback's CPU time
(``core_ms``, ``publish_ms``, ``callback_cpu_ms``, p50 and p99). The executor is the
EventsExecutor by default (``executor``), spun with ``spin_once`` in a loop: its
``spin()`` ran no callback at all here (rclpy 7.1.6, Fast DDS), not even a timer's;
``'single'`` selects the SingleThreadedExecutor.

Measured with ``bench/bench_node_latency.py --repeat 2 --compare-tree DIR`` (3 processes,
250 Hz per topic, 30 s, the shared 2-core machine at load 0.5-1.0; DIR = commit b77a4ef,
the node before this path, run alternately at the same load): stamp -> distribution
received p50 2.92 / 2.98 ms, p95 3.96 / 4.39 ms, p99 5.78 / 6.07 ms, 26 % of a core, no
input sample lost (before: p50 5.99 / 6.13, p95 9.64 / 9.15, p99 10.49 / 9.95 ms, 41 %); in
the node, core p50 1.6 ms, p99 2.7 ms, publishing 0.34 / 0.9-1.0 ms, callback CPU time 2.2
/ 3.7-4.1 ms; 220 of about 6500 secondary messages per run went out right after the next
distribution instead of from the timer. Older figures (load 6-8): predicting on every sample
(``coalesce.max_messages:=0``) p50 106-113 ms, p99 405-794 ms (the pose queues fill up);
the SingleThreadedExecutor needed 53 % of a core for what the EventsExecutor did with 32 %.

Later (``bench_node_latency.py``, which also reads the middleware's stamps: pose stamp ->
the node's DDS write of the distribution, the "published" of issue 4), 3 x 30 s alternated
with the node of ``a27b57f``: with target pruning p50 2.1-2.2 ms, p99 4.8-5.1 ms; with the
pooled target evidence and its shared estimator p50 2.5-2.6, p99 6.9-7.3 ms (a27b57f 6.9-7.6
ms at that load), the accuracy gain on the other subjects.

Where the latency goes (``bench_node_latency.py --floor``: a relay with this node's
subscriptions that publishes a prediction-sized distribution on every wrist pose): DDS,
rclpy and the machine leave published p50 0.33 ms, p99 0.6 ms. The rest is this node's own
work per frame and the queueing behind it: the p99 samples fall in the first 10-30
predictions of a movement with two or three targets mixed, where a prediction cost about
3 ms and the executor fell behind the 4 ms frame period for a while. What brought it down
(3 x 30 s, alternated with the node of 4a8b6bd at load 0.3-1.4): paths and markers at most
every ``secondary.min_period_s`` (they held the executor from the next pose: published p99
6.3-6.6 -> 4.8-5.1 ms with no secondary topics at all), the roll-out's MAP duration by a
climb from the previous one (``prediction.phase_map_full_every``), and a cheaper onset
density and evidence. Now published p50 1.97-1.99 ms, p99 4.14 / 4.20 / 4.96 ms against
2.26-2.46 and 6.48 / 7.02 / 6.84 ms for 4a8b6bd, 23-24 % of a core against 26-28 %; the
core alone (``--role core``) median 1.03 ms, p99 2.76 ms, samples with two or more targets
mixed 2.48 ms median. Still above the 4 ms target in two of three runs: the movements that
start with two or three targets mixed keep the executor near saturation. With the phase
estimators built when a model changes (restarted at each onset, not constructed there):
the first prediction of a two-target movement 4.6 -> 4.1 ms in the core; published p99
5.27 / 4.80 / 3.83 ms against 6.56 / 5.36 / 4.12 ms for the node of 6089b4f (alternated,
load 0.4-0.6). Per prediction of the stream (``--json``), what stays above 4 ms is the
first 10-20 predictions of the movements with two targets mixed (3.8-4.7 ms each: the
core's 2.4 ms, the node's 0.6 ms and the transport), not queueing: a throw-away variant
that skipped predicting on every other sample while the previous prediction had taken
more than 0.6 of the input period published 5 % fewer predictions for the same p99
(4.11 / 3.93 / 3.92 against 4.03 / 3.91 / 3.68 ms), so it was not kept. Then the
mixture's per-target work batched (:func:`~hybrid_predictor.fast_path.roll_out_targets`:
one basis evaluation and one product per quantity for all targets;
:func:`~hybrid_predictor.fast_path.add_sample_to_each`: the newest sample to a movement's
estimators at once), fewer numpy calls in the checks and the target posterior, and the
pooled evidence's fixed parts prepared when the models change: in the core a two-target
prediction 2.36 -> 1.9 ms median, the first one of a two-target movement 4.2 -> 3.1 ms,
with the same outputs (to the bit, but for 3e-7 m where the state velocity past the MAP
end had been GEMM noise over a 1e-12 span); the distribution's conversion to the wire
209 -> 165 us. Published p99 in nine runs alternated with the node of 3064b10 (load
0.7-0.8): 3.66 / 3.26 / 4.34 / 3.31 / 3.50 / 3.20 / 4.62 / 3.32 / 3.69 ms against 4.23 /
3.69 / 4.58 / 4.11 / 4.40 / 3.88 / 3.92 / 3.76 / 5.52 ms, p50 1.77-1.91 against 1.90-1.97
ms, 21-23 % of a core; lower in eight pairs of nine, above 4 ms in two runs of nine (median
3.50 ms); five more runs of the final code in a row (load 0.3-0.6): 3.16 / 3.20 / 3.43 /
3.43 / 3.37 ms, p50 1.79-1.82 ms. What is left above 4 ms is the first 1-4 predictions of
the two-target movements (the first alone 3.1 ms in the core) and bursts of slow
predictions anywhere in a movement (16 of the 21 slowest in the 4.62 ms run; the feeder,
the listener and the seed worker share the two cores).

``realtime.priority`` (SCHED_FIFO for every thread of the node, default off) gave no
measurable gain at load 0.2-0.8 (published p99 4.6 / 5.4 ms with node, listener and feeder
under SCHED_FIFO 20 against 4.6 / 4.7 ms all normal, alternated) and, with only the node
realtime, delayed a normal-priority listener (p99 7.4-7.9 against 5.8-6.7 ms): it is for
deployments whose consumer runs realtime too. The seed worker runs ``seed_worker_nice`` (10)
below the node and under normal scheduling.

Topics (relative, so one namespace per person works, e.g. ``/adl003/right``): see
``config/predictor.yaml`` and the architecture page.
"""

from __future__ import annotations

from collections import Counter, deque
from concurrent.futures import ProcessPoolExecutor
import gc
import math
import multiprocessing
import os
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rcl_interfaces.msg import ParameterDescriptor
import rclpy
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from threadpoolctl import threadpool_limits
from visualization_msgs.msg import MarkerArray

from hybrid_predictor.assembly import AssemblyConfig, JOINTS, SampleAssembler
from hybrid_predictor.pipeline import lower_process_priority, PredictorConfig, PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry, check_side
from msg_adapters.conversions import (
    pose_sample_from_serialized, serialized_marker_array_from_distribution,
    serialized_path_from_trajectory, serialized_point_cloud_from_distribution,
)
from msg_adapters.errors import MessageError
from msg_adapters.json_messages import (
    converged_movement_from_mean, drop_reason, person_model_from_string, PredictionInfo,
    string_from_converged, string_from_prediction_info,
)
from reach_ros.parameters import declare_config
from reach_ros.qos import (
    CONVERGED_QOS, INFO_QOS, models_qos, POSE_QOS, PREDICTION_QOS, TARGETS_QOS,
)
from reach_ros.shutdown import cut_off_by_shutdown, RCLError

# Longest slice of path / marker / info publishing per executor event, s.
_SECONDARY_SLICE_S = 0.0005


def _stamp_of(pose: tuple[str, int, np.ndarray]) -> int:
    return pose[1]


class PredictorNode(Node):
    """Predict one person's arm from shoulder, elbow and wrist poses."""

    def __init__(self, **kwargs) -> None:
        """Declare parameters, build the core, and create the topics."""
        super().__init__('reach_predictor', **kwargs)
        namespace = [p for p in self.get_namespace().split('/') if p]
        self.person_id = self._param('person_id', '',
                                     "person id in converged/1 and prediction/info; '' = "
                                     "the first namespace component (else 'person')")
        if not self.person_id:
            self.person_id = namespace[0] if namespace else 'person'
        side = self._param('side', '', "tracked arm 'R' or 'L'; '' = 'L' for a namespace "
                                       "ending in left, else 'R'")
        if not side:
            side = 'L' if namespace and namespace[-1].lower() in ('left', 'l') else 'R'
        self.side = check_side(side)
        self.frame_id = self._param('frame_id', 'world', 'world frame of poses and outputs')
        height = self._param('arm.height_m', 1.75, 'body height for the arm model, m')
        mass = self._param('arm.mass_kg', 75.0, 'body mass for the arm model, kg')
        sex = self._param('arm.sex', 'M', "anthropometric table 'M' or 'F'")
        upper = self._param('arm.upper_arm_m', 0.0,
                            'measured shoulder-elbow length, m; 0 = from the height')
        fore = self._param('arm.forearm_m', 0.0,
                           'measured elbow-wrist length, m; 0 = from the height')
        targets = self._param('targets.positions_m', [0.0],
                              'known targets as x1, y1, z1, x2, ... (world, m); [0.0] = '
                              'none (discovered by clustering end points)')
        self.markers_every = self._param('markers.every_n', 2,
                                         'publish markers every n-th time the paths go out '
                                         '(secondary.min_period_s; a marker array costs '
                                         'about 0.6 ms)')
        self.secondary_min_period_s = self._param(
            'secondary.min_period_s', 0.02,
            'wrist_path, elbow_path and markers go out with a prediction only when at least '
            'this long (wall clock, s) after the last ones that did; 0 = with every '
            'prediction. prediction/distribution and prediction/info go out with every '
            'prediction. At 250 Hz the paths and markers of every prediction kept the '
            'executor from the next pose for about 0.4 ms a prediction (published p99 '
            '6.3-6.6 ms against 4.8-5.1 ms without them); RViz draws at 30-60 Hz')
        max_persons = self._param('models.max_persons', 16,
                                  'depth of the latched models subscription')
        period = self._param('diagnostics.period_s', 1.0, 'diagnostics period, s')
        self.coalesce_max = self._param(
            'coalesce.max_messages', 300,
            'pose messages taken from the queues before predicting, so that one prediction '
            'covers every sample that arrived meanwhile; 0 = predict on every sample')
        self.executor_kind = self._param(
            'executor', 'events', "'events' (rclpy.experimental.EventsExecutor, the faster) "
            "or 'single' (SingleThreadedExecutor)")
        self.seed_executor_kind = self._param(
            'seed_executor', 'process',
            "'process' (composite-model seeds in one spawned worker process, so that a seed "
            "never holds this process's GIL; started with the node) or 'thread' (the "
            "core's background thread)")
        self.seed_worker_nice = self._param(
            'seed_worker_nice', 10,
            'Niceness added to the seed worker process (0-19; 0 = same priority as this '
            'node): a seed is background work, so on a busy machine the scheduler serves '
            'the pose callbacks first')
        self.realtime_priority = self._param(
            'realtime.priority', 0,
            "SCHED_FIFO priority (1-99) the node's threads get once started, so that a pose "
            'is served as soon as it arrives, before the normal-priority processes; 0 = '
            'normal scheduling. Needs CAP_SYS_NICE or an rtprio limit (ulimit -r); '
            'without them the node logs that once and runs at normal priority. Applied by '
            "the node's main() only (never to a process that merely constructs the node)")
        if not 0 <= self.realtime_priority <= 99:
            msg = f'realtime.priority: expected 0-99, got {self.realtime_priority}'
            raise ValueError(msg)
        #: The realtime priority in effect ('off', or the error that prevented it).
        self.realtime_state = 'off'
        self.assembly_config = declare_config(self, AssemblyConfig(), 'assembly.')
        config = declare_config(self, PredictorConfig())
        arm = arm_params_from_anthropometry(height, mass, sex, upper_arm_m=upper or None,
                                            forearm_m=fore or None)
        known = np.asarray(targets, dtype=float)
        known = known.reshape(-1, 3) if known.size >= 3 and known.size % 3 == 0 else None
        self._seed_pool = make_seed_executor(self.seed_executor_kind, self.seed_worker_nice)
        self.core = PredictorCore(self.person_id, self.side, arm, config, targets=known,
                                  executor=self._seed_pool)
        self.core.warm_up_seeder()
        # Implausible arms are judged against this person's arm model (assembly docs).
        self.assembler = SampleAssembler(self.assembly_config,
                                         expected_lengths_m=arm.lengths_m)

        self.dropped: Counter[str] = Counter()
        self.received: Counter[str] = Counter()
        self.latencies_s: deque[float] = deque(maxlen=2000)
        # Per prediction: the core's push_sample, the conversion and publishing (wall
        # clock), and the callback's CPU time (thread time: what is left of the latency
        # beyond it is waiting for a core the machine gave to someone else).
        self.core_s: deque[float] = deque(maxlen=2000)
        self.publish_s: deque[float] = deque(maxlen=2000)
        self.callback_cpu_s: deque[float] = deque(maxlen=2000)
        self.stamp_ages_s: deque[float] = deque(maxlen=2000)
        self.samples_coalesced = 0
        self.n_predictions = 0
        self._rate_window: dict[str, int] = Counter()
        self._last_diag = time.monotonic()

        self.distribution_pub = self.create_publisher(
            PointCloud2, 'prediction/distribution', PREDICTION_QOS)
        self.wrist_path_pub = self.create_publisher(Path, 'prediction/wrist_path',
                                                    PREDICTION_QOS)
        self.elbow_path_pub = self.create_publisher(Path, 'prediction/elbow_path',
                                                    PREDICTION_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, 'prediction/markers',
                                                 PREDICTION_QOS)
        self.info_pub = self.create_publisher(String, 'prediction/info', INFO_QOS)
        self.converged_pub = self.create_publisher(String, 'converged', CONVERGED_QOS)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self._pose_subscriptions = {
            joint: self.create_subscription(
                PoseStamped, f'{joint}/pose', lambda data, joint=joint: self._on_pose(joint, data),
                POSE_QOS, raw=True)
            for joint in JOINTS}
        self.create_subscription(String, 'models', self._on_model, models_qos(max_persons))
        self.create_subscription(PoseArray, 'targets', self._on_targets, TARGETS_QOS)
        self.create_timer(period, self._publish_diagnostics)
        self._secondary: deque = deque()
        self.secondary_flushed = 0
        self.paths_published = 0
        self._last_paths_s = -math.inf
        self._secondary_timer = self.create_timer(0.0, self._publish_next_secondary,
                                                  autostart=False)
        self.get_logger().info(
            f'predicting person {self.person_id!r} ({self.side} arm) in frame '
            f'{self.frame_id!r}; {0 if known is None else len(known)} known targets')

    def _param(self, name, default, description):
        return self.declare_parameter(
            name, default, ParameterDescriptor(description=description, read_only=True)).value

    def _drop(self, reason: str, detail: str) -> None:
        self.dropped[reason] += 1
        self.get_logger().warning(f'dropped a message ({reason}): {detail}',
                                  throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ callbacks

    def _on_pose(self, joint: str, data: bytes) -> None:
        received = time.perf_counter()
        cpu_start = time.thread_time()
        if self.coalesce_max > 0:
            # Assemble in stamp order: the queues are drained unevenly (one may be empty
            # for a moment) and the assembler gives up frames that fall far behind.
            poses = [p for p in (self._parse(j, d) for j, d in [(joint, data)] + self._drain())
                     if p is not None]
            poses.sort(key=_stamp_of)
            samples = [s for pose in poses for s in self._accept(*pose)]
        else:
            pose = self._parse(joint, data)
            samples = [] if pose is None else self._accept(*pose)
        # Every sample teaches the core (segmentation needs them all); only the newest
        # is predicted on when several arrived while the previous prediction ran.
        last = len(samples) - 1
        for i, sample in enumerate(samples):
            started = time.perf_counter()
            output = self.core.push_sample(sample.t_s, sample.shoulder_m, sample.elbow_m,
                                           sample.wrist_m, predict=i == last)
            if output is not None:
                predicted = time.perf_counter()
                self._publish_prediction(output, sample.stamp_ns)
                done = time.perf_counter()
                self.latencies_s.append(done - received)
                self.core_s.append(predicted - started)
                self.publish_s.append(done - predicted)
                self.callback_cpu_s.append(time.thread_time() - cpu_start)
        if last > 0:
            self.samples_coalesced += last
        for event in self.core.pop_events():
            self._publish_converged(event)

    def _parse(self, joint: str, data: bytes) -> tuple[str, int, np.ndarray] | None:
        """Check one serialized pose message; return (joint, stamp ns, position) or None."""
        self.received[joint] += 1
        self._rate_window[joint] += 1
        try:
            stamp_ns, position, frame_id = pose_sample_from_serialized(data)
        except MessageError as err:
            self._drop('invalid_pose', str(err))
            return None
        if frame_id != self.frame_id:
            self._drop('wrong_frame', f'{joint} in {frame_id!r}, expected {self.frame_id!r}')
            return None
        return joint, stamp_ns, position

    def _accept(self, joint: str, stamp_ns: int, position: np.ndarray) -> list:
        """Assemble one checked pose; return the samples it completed."""
        result = self.assembler.add(joint, stamp_ns, position)
        if result.dropped:
            # Reasons and semantics: hybrid_predictor.assembly (counted there, logged here).
            self._drop(result.dropped, f'{joint} at stamp {stamp_ns} ns')
        if result.reset:
            self.core.reset('time_backwards')
            self.get_logger().info('time jumped backwards: transient state reset, '
                                   'learned models kept')
        return list(result.samples)

    def _drain(self) -> list[tuple[str, bytes]]:
        """Take the pose messages already waiting (at most ``coalesce.max_messages``)."""
        taken: list[tuple[str, bytes]] = []
        while len(taken) < self.coalesce_max:
            before = len(taken)
            for joint, subscription in self._pose_subscriptions.items():
                with subscription.handle:
                    message = subscription.handle.take_message(subscription.msg_type,
                                                               subscription.raw)
                if message is not None:
                    taken.append((joint, message[0]))
            if len(taken) == before:
                break
        return taken

    def _publish_prediction(self, output, stamp_ns: int) -> None:
        try:
            cloud = serialized_point_cloud_from_distribution(
                output.stamp_s, self.frame_id, output.t_s, output.means_m,
                output.covariances_m2)
        except MessageError as err:
            # The core validates its outputs; this guards the wire against NaN anyway.
            self._drop('invalid_prediction', str(err))
            return
        self.distribution_pub.publish(cloud)
        self.stamp_ages_s.append((time.time_ns() - stamp_ns) * 1e-9)
        self.n_predictions += 1
        if self._secondary:
            # The previous prediction's topics are still waiting (the executor served
            # poses first): out with them now, still after this distribution.
            self.secondary_flushed += len(self._secondary)
            while self._secondary:
                self._secondary.popleft()()
        # The rest of this prediction's topics go out from a zero-period timer (see
        # _publish_next_secondary): a pose that arrives meanwhile is handled first.
        now = time.monotonic()
        if now - self._last_paths_s >= self.secondary_min_period_s:
            # Paths and markers at most every secondary.min_period_s (wall clock).
            self._last_paths_s = now
            self.paths_published += 1
            self._secondary.append(lambda: self.wrist_path_pub.publish(
                serialized_path_from_trajectory(output.stamp_s, self.frame_id, output.t_s,
                                                output.means_m[:, 2])))
            self._secondary.append(lambda: self.elbow_path_pub.publish(
                serialized_path_from_trajectory(output.stamp_s, self.frame_id, output.t_s,
                                                output.means_m[:, 1])))
            every = max(1, self.markers_every)
            if self.paths_published % every == 1 or every == 1:
                self._secondary.append(lambda: self.markers_pub.publish(
                    serialized_marker_array_from_distribution(
                        output.stamp_s, self.frame_id, output.means_m,
                        output.covariances_m2)))
        self._secondary.append(lambda: self.info_pub.publish(
            string_from_prediction_info(PredictionInfo(
                person_id=self.person_id, movement_id=output.movement_id, phase=output.phase,
                target_probabilities=tuple(float(p) for p in output.target_probabilities),
                model_version=output.model_version, status=output.status,
                stamp_s=output.stamp_s))))
        if self._secondary_timer.is_canceled():
            self._secondary_timer.reset()

    def _publish_next_secondary(self) -> None:
        """Publish the waiting paths, markers and info (a zero-period timer's callback).

        Paths and markers go out serialized (built from a per-shape CDR template: the
        rclpy message objects cost several ms per prediction), after the distribution,
        in slices of about ``_SECONDARY_SLICE_S``: the EventsExecutor queues events in
        arrival order, so a pose that arrived during a slice is handled before the next
        one, and the secondary topics delay a distribution by at most one slice (plus one
        marker array, the largest message, about 0.6 ms). What is still waiting when the
        next prediction is ready goes out right after its distribution (counted as
        ``secondary_flushed``; an executor that serves subscriptions before timers).
        """
        deadline = time.perf_counter() + _SECONDARY_SLICE_S
        while self._secondary and time.perf_counter() < deadline:
            self._secondary.popleft()()
        if not self._secondary:
            self._secondary_timer.cancel()

    def _publish_converged(self, event) -> None:
        means = np.stack([event.shoulder_m, event.elbow_m, event.wrist_m], axis=1)
        try:
            movement = converged_movement_from_mean(
                event.person_id, event.target_id, event.q_start_rad, event.q_end_rad,
                event.t_s, means, event.n_observations, event.kl_last, event.stamp_s,
                duration_s=event.duration_s)
        except MessageError as err:
            self._drop('invalid_converged', str(err))
            return
        self.converged_pub.publish(string_from_converged(movement))
        self.get_logger().info(f'target {event.target_id} converged after '
                               f'{event.n_observations} movements; sent to the IOC worker')

    def _on_model(self, msg: String) -> None:
        try:
            model = person_model_from_string(msg)
        except MessageError as err:
            # Counted in total and by kind (oversized, schema_version, invalid_message).
            self._drop('invalid_model', str(err))
            self.dropped[f'invalid_model:{drop_reason(err)}'] += 1
            return
        if model.person_id != self.person_id:
            # One worker serves every predictor: another person's model is not ours.
            self.dropped['other_person'] += 1
            return
        if self.core.set_person_model(model):
            self.get_logger().info(f'using person model version {model.version}')
        else:
            self.dropped['old_model_version'] += 1

    def _on_targets(self, msg: PoseArray) -> None:
        positions = np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses])
        if positions.size == 0 or not np.all(np.isfinite(positions)):
            self._drop('invalid_targets', 'empty or non-finite PoseArray')
            return
        try:
            self.core.set_targets(positions)
        except ValueError as err:
            self._drop('invalid_targets', str(err))

    def _publish_diagnostics(self) -> None:
        now = time.monotonic()
        period = max(now - self._last_diag, 1e-9)
        self._last_diag = now
        values = {f'rate_hz.{j}': f'{self._rate_window[j] / period:.1f}' for j in JOINTS}
        values.update({f'received.{j}': str(self.received[j]) for j in JOINTS})
        self._rate_window = Counter()
        for name, window in (('latency_ms', self.latencies_s), ('core_ms', self.core_s),
                             ('publish_ms', self.publish_s),
                             ('callback_cpu_ms', self.callback_cpu_s)):
            if window:
                values_ms = np.array(window) * 1e3
                values[f'{name}.p50'] = f'{np.percentile(values_ms, 50):.3f}'
                values[f'{name}.p99'] = f'{np.percentile(values_ms, 99):.3f}'
        if self.stamp_ages_s:
            # Publish wall clock - header stamp: meaningful for wall-clock stamps only.
            age = np.array(self.stamp_ages_s) * 1e3
            values['stamp_age_ms.p50'] = f'{np.percentile(age, 50):.3f}'
            values['stamp_age_ms.p99'] = f'{np.percentile(age, 99):.3f}'
        values['realtime'] = self.realtime_state
        values['samples_coalesced'] = str(self.samples_coalesced)
        values['secondary_flushed'] = str(self.secondary_flushed)
        values['paths_published'] = str(self.paths_published)
        for reason, count in sorted({**self.dropped, **self.assembler.dropped}.items()):
            values[f'dropped.{reason}'] = str(count)
        for key, count in sorted(self.core.stats.items()):
            values[f'core.{key}'] = str(count)
        values['predictions'] = str(self.n_predictions)
        values['model_version'] = str(self.core.model_version)
        status = DiagnosticStatus(
            level=DiagnosticStatus.OK, name=f'{self.get_fully_qualified_name()}',
            message=f'person {self.person_id}', hardware_id=self.person_id,
            values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)

    def destroy_node(self) -> None:
        """Stop the core's background seeding (and its worker process), then destroy.

        Pending seeds are cancelled; a running one is waited for (at most about a second):
        with ``shutdown(wait=False)`` the pool's manager thread could still be closing its
        wake-up pipe when the interpreter exits, and Python 3.11's exit hook then wrote to
        the closed pipe ("Exception ignored ... OSError: [Errno 9] Bad file descriptor",
        after 4 of 54 benchmark runs of the node).
        """
        self.core.close()
        if self._seed_pool is not None:
            self._seed_pool.shutdown(wait=True, cancel_futures=True)
        super().destroy_node()


def freeze_start_up_objects() -> None:
    """Move every object alive after start-up out of the cyclic garbage collector's reach.

    The modules, the node and the core's models (hundreds of thousands of objects: rclpy,
    numpy, scipy, casadi) never die; without this every full collection walks them all
    (tens of ms inside a pose callback, a p99 outlier). ``gc.freeze`` after one collection
    leaves the collector only the objects created since (Python docs, ``gc.freeze``).
    """
    gc.collect()
    gc.freeze()


def make_seed_executor(kind: str, nice: int = 0) -> ProcessPoolExecutor | None:
    """Return the seed executor named by ``seed_executor`` (None: the core's thread).

    A seed computed in a thread holds the GIL for most of its 0.2-1 s: with a thread
    seeding without pause the core's push_sample took a median 3.7 instead of 1.8 ms
    (``bench/bench_pipeline.py``, busy-seeder case). A worker process shares no GIL; it is
    spawned (not forked: this process runs DDS threads) and costs about 150 MB. It runs
    ``nice`` steps below this process (``seed_worker_nice``): on two cores a seed competes
    with the pose callbacks for a core, and the latency tail is those waits.
    """
    if not 0 <= nice <= 19:
        msg = f'seed_worker_nice: expected 0-19, got {nice}'
        raise ValueError(msg)
    if kind == 'process':
        return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context('spawn'),
                                   initializer=lower_process_priority, initargs=(nice,))
    if kind == 'thread':
        return None
    msg = f"seed_executor: expected 'process' or 'thread', got {kind!r}"
    raise ValueError(msg)


def use_realtime_scheduling(priority: int) -> str:
    """Put every thread of this process under SCHED_FIFO ``priority``; return the outcome.

    Called once the node, its executor and the DDS threads exist (threads started later
    inherit the policy). The seed worker is a separate process started before and keeps
    normal scheduling (its initializer also resets it, see
    :func:`hybrid_predictor.pipeline.lower_process_priority`). On two cores shared with other
    work, the latency tail of a normal-priority node is waiting for a core: under
    SCHED_FIFO a pose callback preempts the normal processes. The kernel's RT throttling
    (``sched_rt_runtime_us``, 95 % by default) keeps a runaway thread from freezing the
    machine.
    """
    if priority <= 0:
        return 'off'
    param = os.sched_param(priority)
    try:
        threads = [int(tid) for tid in os.listdir('/proc/self/task')]
    except OSError:
        threads = [0]
    try:
        for tid in threads:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except ProcessLookupError:
                continue   # a thread that ended meanwhile
    except OSError as err:   # PermissionError without CAP_SYS_NICE
        for tid in threads:   # all or nothing
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        return f'not permitted ({err.strerror}): normal scheduling'
    return f'SCHED_FIFO {priority}, {len(threads)} threads'


def make_executor(kind: str) -> Executor:
    """Return the executor named by the ``executor`` parameter."""
    if kind == 'events':
        return EventsExecutor()
    if kind == 'single':
        return SingleThreadedExecutor()
    msg = f"executor: expected 'events' or 'single', got {kind!r}"
    raise ValueError(msg)


def main(args: list[str] | None = None) -> None:
    """Run the predictor node until shutdown (``--ros-args`` are honoured)."""
    # Small dense solves (ProMP conditioning) are fastest on one BLAS thread.
    threadpool_limits(1)
    rclpy.init(args=args)
    node = None
    try:
        node = PredictorNode()
        executor = make_executor(node.executor_kind)
        executor.add_node(node)
        node.realtime_state = use_realtime_scheduling(node.realtime_priority)
        if node.realtime_state.startswith('not permitted'):
            node.get_logger().warning(
                f'realtime.priority {node.realtime_priority}: {node.realtime_state} (needs '
                'CAP_SYS_NICE or ulimit -r; 0 switches this off)')
        elif node.realtime_state != 'off':
            node.get_logger().info(f'realtime scheduling: {node.realtime_state}')
        freeze_start_up_objects()
        if node.executor_kind == 'events':
            # EventsExecutor.spin() ran no callback at all here (rclpy 7.1.6, Fast DDS:
            # not even a timer's); spin_once in a loop runs them all.
            while node.context.ok():
                executor.spin_once(timeout_sec=0.1)
        else:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError as err:
        if node is None or not cut_off_by_shutdown(err, node.context):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main(sys.argv)
