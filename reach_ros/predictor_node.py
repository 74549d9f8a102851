"""The realtime predictor node (reach_predictor): arm poses in, predicted distributions out.

A thin shell around hybrid_predictor's PredictorCore (paper Fig. 1 and 4): the parameters
become frozen configs once, at start; pose messages are parsed by msg_adapters, assembled
by header stamp into samples, pushed through the core, and its outputs published.

Topics (relative, so one namespace per person and arm works, e.g. /adl003/right):
  in   shoulder/pose, elbow/pose, wrist/pose   geometry_msgs/PoseStamped, world frame, m
  in   skeleton | joint_states | /tf, /tf_static   instead, by input.source (msg_adapters.inputs)
  in   targets                  geometry_msgs/PoseArray, latched: known reach targets
  in   models                   std_msgs/String person_model/2, latched: from the IOC worker
  out  prediction/distribution  sensor_msgs/PointCloud2: mean (m), covariance (m^2) per step
  out  prediction/wrist_path, prediction/elbow_path   nav_msgs/Path: the predicted mean
  out  prediction/markers       visualization_msgs/MarkerArray: means and ellipsoids
  out  prediction/info          std_msgs/String prediction_info/1: phase, target odds
  out  prediction/trajectory, prediction/joint_trajectory   trajectory_msgs: the mean
  out  prediction/occupancy     sensor_msgs/PointCloud2: voxels the arm may occupy
  out  prediction/elbow_wrist_covariance   6x6 per step, when the core gives it
  out  converged                std_msgs/String converged/2 (with this arm), latched
  out  /diagnostics             rates, drops, latency percentiles (ms)

Threading: one executor thread runs every callback. A pose callback takes the pose
messages already waiting, teaches the core every sample (segmentation and the phase
statistics need them all) and predicts once, on the newest, so that predictions coalesce
instead of queueing when input comes faster than they are computed. The distribution goes
out at once; the paths, markers and info follow from a zero-period timer, so a pose that
arrives meanwhile is served first. Target seeds (GPR + OCP) run in a spawned worker
process, never on the executor thread. A bad message is logged (throttled), counted in
/diagnostics and dropped. Times are s, lengths m, angles rad.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
import gc
import math
import multiprocessing
import os
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray, PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from threadpoolctl import threadpool_limits
from visualization_msgs.msg import MarkerArray

from hybrid_predictor.assembly import AssemblyConfig, JOINTS, SampleAssembler
from hybrid_predictor.config import PredictorConfig
from hybrid_predictor.core import PredictorCore
from hybrid_predictor.seed_worker import lower_process_priority
from ioc_worker.arm_model import check_side
from msg_adapters import (
    pose_sample_from_serialized, serialized_marker_array_from_distribution,
    serialized_path_from_trajectory, serialized_point_cloud_from_distribution,
)
from msg_adapters.errors import MessageError
from msg_adapters.frames import FrameTransform
from msg_adapters.inputs import (
    frame_transform_from_tf, input_drop_reason, joint_samples_from_joint_state,
    joint_samples_from_pose_array, joint_samples_from_tf,
)
from msg_adapters.json_messages import (
    drop_reason, person_model_from_string, PredictionInfo, string_from_converged,
    string_from_prediction_info,
)
from reach_ros.node_config import PredictorNodeConfig
from reach_ros.node_main import make_executor, run_node
from reach_ros.parameters import config_from_parameters, declare_config
from reach_ros.planner_outputs import PlannerOutputs
from reach_ros.qos import (
    CONVERGED_QOS, DEFAULT_QOS, INFO_QOS, INPUT_QOS, models_qos, POSE_QOS, PREDICTION_QOS,
    TARGETS_QOS, TF_STATIC_QOS,
)

# Longest slice of path / marker / info publishing per executor event, s.
_SECONDARY_SLICE_S = 0.0005
# Pose messages without a complete frame that make the diagnostics warn (1 s at 30 Hz).
STALLED_MESSAGES = 90


def _stamp_of(pose: tuple[str, int, np.ndarray]) -> int:
    return pose[1]


class PredictorNode(Node):
    """Predict one person's arm from shoulder, elbow and wrist poses."""

    def __init__(self, **kwargs) -> None:
        """Declare parameters, build the core, and create the topics."""
        super().__init__('reach_predictor', **kwargs)
        for defaults, prefix in ((PredictorNodeConfig(), ''), (AssemblyConfig(), 'assembly.'),
                                 (PredictorConfig(), '')):
            declare_config(self, defaults, prefix)
        #: The node's own settings (the core's are ``self.core.config``).
        self.config = config_from_parameters(self, PredictorNodeConfig())
        self.assembly_config = config_from_parameters(self, AssemblyConfig(), 'assembly.')
        namespace = [p for p in self.get_namespace().split('/') if p]
        self.person_id = self.config.person_id or (namespace[0] if namespace else 'person')
        self.side = check_side(self.config.side or (
            'L' if namespace and namespace[-1].lower() in ('left', 'l') else 'R'))
        self.frame_id = self.config.frame_id
        #: The realtime priority in effect ('off', or the error that prevented it).
        self.realtime_state = 'off'
        arm = self.config.arm.arm_params()
        #: The arm's anthropometrics, sent with every converged movement.
        self.anthropometry = self.config.arm.anthropometry()
        core_config = config_from_parameters(self, PredictorConfig())
        known = np.asarray(self.config.targets.positions_m, dtype=float)
        known = known.reshape(-1, 3) if known.size >= 3 and known.size % 3 == 0 else None
        self._seed_pool = make_seed_executor(self.config.seed_executor,
                                             self.config.seed_worker_nice)
        self.core = PredictorCore(self.person_id, self.side, arm, core_config, targets=known,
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
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics',
                                                     DEFAULT_QOS)
        self.frames = FrameTransform.from_pose(self.frame_id, self.config.input.tracker_frame,
                                               self.config.input.frame_to_world)
        self._pose_subscriptions = {
            joint: self.create_subscription(
                PoseStamped, f'{joint}/pose', lambda data, joint=joint: self._on_pose(joint, data),
                POSE_QOS, raw=True)
            for joint in JOINTS} if self.config.input.source == 'poses' else {}
        #: Why the chosen input cannot be subscribed ('' = it is).
        self.input_unavailable = self._subscribe_input()
        self.planner_outputs = PlannerOutputs(self)
        self.create_subscription(String, 'models', self._on_model,
                                 models_qos(self.config.models.max_persons))
        self.create_subscription(PoseArray, 'targets', self._on_targets, TARGETS_QOS)
        self.create_timer(self.config.diagnostics.period_s, self._publish_diagnostics)
        self._secondary: deque = deque()
        self.secondary_flushed = 0
        self.paths_published = 0
        self._last_paths_s = -math.inf
        self._secondary_timer = self.create_timer(0.0, self._publish_next_secondary,
                                                  autostart=False)
        self.get_logger().info(
            f'predicting person {self.person_id!r} ({self.side} arm) in frame '
            f'{self.frame_id!r}; {0 if known is None else len(known)} known targets')

    def _drop(self, reason: str, detail: str) -> None:
        self.dropped[reason] += 1
        self.get_logger().warning(f'dropped a message ({reason}): {detail}',
                                  throttle_duration_sec=5.0)

    # ------------------------------------------------------------------ callbacks

    def _on_pose(self, joint: str, data: bytes) -> None:
        received = time.perf_counter()
        cpu_start = time.thread_time()
        if self.config.coalesce.max_messages > 0:
            # Assemble in stamp order: the queues are drained unevenly (one may be empty
            # for a moment) and the assembler gives up frames that fall far behind.
            poses = [p for p in (self._parse(j, d) for j, d in [(joint, data)] + self._drain())
                     if p is not None]
            poses.sort(key=_stamp_of)
            samples = [s for pose in poses for s in self._accept(*pose)]
        else:
            pose = self._parse(joint, data)
            samples = [] if pose is None else self._accept(*pose)
        self._push(samples, received, cpu_start)

    def _push(self, samples: list, received: float, cpu_start: float) -> None:
        """Teach the core every assembled sample, predict on the newest, publish."""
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
            try:
                position = self.frames.to_world(frame_id, position)
            except MessageError as err:
                self._drop('wrong_frame', f'{joint}: {err}')
                return None
        return joint, stamp_ns, position

    def _subscribe_input(self) -> str:
        """Subscribe the input ``input.source`` names besides the poses; return why not."""
        source, settings = self.config.input.source, self.config.input
        if source == 'skeleton':
            self.create_subscription(PoseArray, 'skeleton', lambda msg: self._on_input(
                'skeleton', lambda: joint_samples_from_pose_array(
                    msg, settings.skeleton_joints, self.frames)), INPUT_QOS)
        elif source == 'joint_states':
            shoulder = settings.shoulder_position_m
            fixed = np.asarray(shoulder, dtype=float) if len(shoulder) == 3 else None
            lengths = self.core.arm_params.lengths_m
            self.create_subscription(JointState, 'joint_states', lambda msg: self._on_input(
                'joint_states', lambda: joint_samples_from_joint_state(
                    msg, lengths, self.side, self.frames, fixed)), INPUT_QOS)
        elif source == 'tf':
            try:
                from tf2_msgs.msg import TFMessage
            except ImportError:
                reason = ('input.source tf needs tf2_msgs (a full ROS install), which is not '
                          'importable here: no input is subscribed')
                self.get_logger().error(reason)
                return reason
            self.create_subscription(TFMessage, '/tf', lambda msg: self._on_input(
                'tf', lambda: joint_samples_from_tf(msg, settings.tf_frames, self.frames)),
                INPUT_QOS)
            self.create_subscription(TFMessage, '/tf_static', self._on_tf_static,
                                     TF_STATIC_QOS)
        return ''

    def _on_input(self, source: str, read) -> None:
        """Assemble the joint samples ``read()`` takes from one skeleton, joint-state or TF."""
        received = time.perf_counter()
        cpu_start = time.thread_time()
        self.received[source] += 1
        try:
            joint_samples = sorted(read(), key=_stamp_of)
        except MessageError as err:
            self._drop(input_drop_reason(err, source), f'{source}: {err}')
            return
        samples = [s for sample in joint_samples for s in self._accept(*sample)]
        self._push(samples, received, cpu_start)

    def _on_tf_static(self, msg) -> None:
        """Take the tracker frame's pose in the world from ``/tf_static``."""
        try:
            frames = frame_transform_from_tf(msg, self.frames)
        except MessageError as err:
            self._drop('invalid_tf_static', str(err))
            return
        if frames is not None:
            self.frames = frames

    def _accept(self, joint: str, stamp_ns: int, position: np.ndarray) -> list:
        """Assemble one checked pose; return the samples it completed."""
        result = self.assembler.add(joint, stamp_ns, position)
        if result.dropped:
            # Reasons and semantics: hybrid_predictor.assembly (counted there, logged here).
            self._drop(result.dropped, f'{joint} at stamp {stamp_ns} ns')
        if result.reset:
            self.core.reset('time_backwards')
            self.get_logger().info('time jumped backwards (confirmed by '
                                   f'{len(result.samples)} frames): transient state reset, '
                                   'learned models kept')
        return list(result.samples)

    def _drain(self) -> list[tuple[str, bytes]]:
        """Take the pose messages already waiting (at most ``coalesce.max_messages``)."""
        taken: list[tuple[str, bytes]] = []
        limit = self.config.coalesce.max_messages
        while len(taken) < limit:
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
        self.planner_outputs.offer_occupancy(output)
        if self._secondary:
            # The previous prediction's topics are still waiting (the executor served
            # poses first): out with them now, still after this distribution.
            self.secondary_flushed += len(self._secondary)
            while self._secondary:
                self._publish_secondary(self._secondary.popleft())
        # The rest of this prediction's topics go out from a zero-period timer (see
        # _publish_next_secondary): a pose that arrives meanwhile is handled first.
        now = time.monotonic()
        if now - self._last_paths_s >= self.config.secondary.min_period_s:
            # Paths and markers at most every secondary.min_period_s (wall clock).
            self._last_paths_s = now
            self.paths_published += 1
            self._secondary.append(lambda: self.wrist_path_pub.publish(
                serialized_path_from_trajectory(output.stamp_s, self.frame_id, output.t_s,
                                                output.means_m[:, 2])))
            self._secondary.append(lambda: self.elbow_path_pub.publish(
                serialized_path_from_trajectory(output.stamp_s, self.frame_id, output.t_s,
                                                output.means_m[:, 1])))
            self._secondary.extend(self.planner_outputs.secondary(output))
            every = self.config.markers.every_n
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

        Paths and markers go out serialized (from a per-shape CDR template, cheaper than
        rclpy message objects), after the distribution, in slices of about
        ``_SECONDARY_SLICE_S``: the EventsExecutor queues events in arrival order, so a
        pose that arrived during a slice is handled before the next one, and the secondary
        topics delay a distribution by at most one slice plus one message. What is still
        waiting when the next prediction is ready goes out right after its distribution
        (counted as ``secondary_flushed``).
        """
        deadline = time.perf_counter() + _SECONDARY_SLICE_S
        while self._secondary and time.perf_counter() < deadline:
            self._publish_secondary(self._secondary.popleft())
        if not self._secondary:
            self._secondary_timer.cancel()

    def _publish_secondary(self, publish: Callable[[], None]) -> None:
        """Publish one secondary topic; a message that cannot be built is counted, not fatal."""
        try:
            publish()
        except MessageError as err:
            self.dropped['secondary_unpublished'] += 1
            self.get_logger().warning(f'secondary topic not published: {err}',
                                      throttle_duration_sec=5.0)

    def _publish_converged(self, movement) -> None:
        # converged/2: the worker learns this arm's model with this arm's anthropometrics.
        movement = movement.with_arm(self.side, self.anthropometry)
        try:
            msg = string_from_converged(movement)
        except MessageError as err:
            self._drop('invalid_converged', str(err))
            return
        self.converged_pub.publish(msg)
        self.get_logger().info(f'target {movement.target_id} converged after '
                               f'{movement.n_observations} movements; sent to the IOC worker')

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
        if model.side != self.side:
            # Models are kept per arm: the other arm's model is not ours either.
            self.dropped['other_arm'] += 1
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
        values.update(self.planner_outputs.diagnostic_values())
        values['model_version'] = str(self.core.model_version)
        level, message = DiagnosticStatus.OK, f'person {self.person_id}'
        stalled = self.assembler.messages_since_frame
        values['assembly.messages_since_frame'] = str(stalled)
        values['assembly.clock_jumps'] = str(self.assembler.n_clock_jumps)
        if stalled >= STALLED_MESSAGES:
            # Poses arrive but never make a frame (stamps that match no wrist stamp).
            level = DiagnosticStatus.WARN
            message = (f'no complete frame from the last {stalled} pose messages: their stamps '
                       'match no wrist stamp within assembly.tolerance_ns and cannot be '
                       'interpolated within assembly.max_interpolation_gap_ns')
            self.get_logger().warning(message, throttle_duration_sec=5.0)
        status = DiagnosticStatus(
            level=level, name=f'{self.get_fully_qualified_name()}',
            message=message, hardware_id=self.person_id,
            values=[KeyValue(key=k, value=v) for k, v in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_pub.publish(array)

    def destroy_node(self) -> None:
        """Stop the core's background seeding (and its worker process), then destroy.

        Pending seeds are cancelled and a running one is waited for, so that the pool's
        manager thread has closed its wake-up pipe before the interpreter exits.
        """
        self.core.close()
        self.planner_outputs.close()
        if self._seed_pool is not None:
            self._seed_pool.shutdown(wait=True, cancel_futures=True)
        super().destroy_node()


def freeze_start_up_objects() -> None:
    """Move every object alive after start-up out of the cyclic garbage collector's reach.

    The modules, the node and the core's models (hundreds of thousands of objects: rclpy,
    numpy, scipy, casadi) never die; without this every full collection walks them all
    inside a pose callback. ``gc.freeze`` after one collection leaves the collector only
    the objects created since.
    """
    gc.collect()
    gc.freeze()


def make_seed_executor(kind: str, nice: int = 0) -> ProcessPoolExecutor | None:
    """Return the seed executor named by ``seed_executor`` (None: the core's thread).

    A worker process shares no GIL with the pose callbacks (a seed takes 0.2-1 s); it is
    spawned, not forked, because this process runs DDS threads. It runs ``nice`` steps
    below this process: on two cores a seed competes with the pose callbacks for a core.
    """
    if kind == 'thread':
        return None
    return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context('spawn'),
                               initializer=lower_process_priority, initargs=(nice,))


def use_realtime_scheduling(priority: int) -> str:
    """Put every thread of this process under SCHED_FIFO ``priority``; return the outcome.

    Called once the node, its executor and the DDS threads exist (threads started later
    inherit the policy); all threads or none. The seed worker, a separate process, keeps
    normal scheduling (:func:`hybrid_predictor.seed_worker.lower_process_priority`). Under
    SCHED_FIFO a pose callback preempts the normal processes; the kernel's RT throttling
    (``sched_rt_runtime_us``) keeps a runaway thread from freezing the machine.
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


def spin(node: PredictorNode) -> None:
    """Spin the node on its executor, its threads under ``realtime.priority`` if set."""
    executor = make_executor(node.config.executor)
    executor.add_node(node)
    priority = node.config.realtime.priority
    node.realtime_state = use_realtime_scheduling(priority)
    if node.realtime_state.startswith('not permitted'):
        node.get_logger().warning(
            f'realtime.priority {priority}: {node.realtime_state} (needs CAP_SYS_NICE or '
            'ulimit -r; 0 switches this off)')
    elif node.realtime_state != 'off':
        node.get_logger().info(f'realtime scheduling: {node.realtime_state}')
    freeze_start_up_objects()
    if node.config.executor == 'events':
        # The EventsExecutor's spin() runs no callback here (rclpy 7.1.6, Fast DDS);
        # spin_once in a loop runs them all.
        while node.context.ok():
            executor.spin_once(timeout_sec=0.1)
    else:
        executor.spin()


def main(args: list[str] | None = None) -> None:
    """Run the predictor node until shutdown; ``--help`` says how to pass ``--ros-args``."""
    # Small dense solves (ProMP conditioning) are fastest on one BLAS thread.
    threadpool_limits(1)
    run_node(args, PredictorNode, spin, prog='reach_predictor', description=__doc__,
             params_file='predictor.yaml')


if __name__ == '__main__':
    main()
