"""``reach_pipeline``: the end-to-end main job on a real bag, over ROS 2.

Steps: (1) plan: namespaces of the bag (or ``--namespaces``), window (``--duration-s`` /
``--max-trials``), ``trials.json`` next to the bag (ground truth); (2) ``reach_bringup`` child
(a predictor per namespace, IOC worker with a fresh ``OUT/models`` unless ``--keep-models``;
logs in ``OUT/logs``); (3) ``reach_record`` child into ``OUT/predictions`` (MCAP:
``prediction/*``, ``/converged``, ``/models``, ``/diagnostics``, ``/clock``), waiting until
all are matched; (4) replay with ``/clock`` at ``--rate``
(:class:`~reach_tools.replay.BagReplayer`, in this process); (5) wait until every predictor's
count stops growing and (bounded by ``--ioc-wait-s``) the IOC queue is empty, then SIGINT to
the children, whose exit codes are checked; (6) summary from the recorded bag:
``OUT/summary.{json,md}``, ``OUT/pipeline.rrd``.

Accuracy: :mod:`reach_eval.online_scoring` per reach of ``trials.json`` at 30 % and 50 %
observed, against minimum jerk to the mean earlier end.

Latency: ``node`` is the predictor's own ``latency_ms.p50`` / ``p99`` from ``/diagnostics``
over its last 2000 predictions (pose callback to all ``prediction/*`` published; middleware
waits excluded). ``end_to_end`` is the recorder's receive time of ``prediction/distribution``
minus its receive time of the ``/clock`` carrying that header stamp (published just before
those poses), both on the recorder's clock. Header stamps are bag time; the nodes run on the
wall clock (no ``use_sim_time``) so their timers go on after the replay ends.

``--loops N`` replays the window N times; messages are assigned to loops through the
recorded ``/clock`` (:class:`LoopClock`); the accuracy table is the last loop's.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
import json
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any, TextIO

import numpy as np
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosbags.rosbag2 import Reader, ReaderError

from msg_adapters.bag_io import jazzy_typestore
from msg_adapters.errors import MessageError
from reach_common.persistence import atomic_write_text
from reach_eval.errors import EvaluationError
from reach_eval.online_scoring import (
    accuracy, BASELINE, format_accuracy, load_trials, TrialTruth,
)
from reach_eval.recordings import pose_namespaces
from reach_ros.qos import (
    CLOCK_TOPIC, CLOCK_TYPE, CONVERGED_QOS, models_qos, PREDICTION_TOPICS,
    subscription_qos_for_topic,
)
from reach_tools.replay import BagReplayer, ReplayOptions
from reach_tools.rerun_view import (
    observed_arms_from_bag, predictions_from_bag, RecordedPredictions, ViewError, write_rrd,
)
from reach_tools.ros_common import init_context, NS_PER_S, StopOnSignal, ToolError

PROG = 'reach_pipeline'
SCHEMA = 'reach_pipeline/1'
DIAGNOSTICS_TOPIC = '/diagnostics'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
STRING_TYPE = 'std_msgs/msg/String'
# Bag time kept after the last selected trial, so the segmenter sees the movement end.
TRIAL_TAIL_S = 1.0
# A predictor is idle when its prediction count did not change for this long (wall).
IDLE_S = 2.0
# Largest difference between a prediction's stamp and the /clock value it is matched to.
CLOCK_MATCH_NS = 100_000
_POLL_S = 0.1


class PipelineError(Exception):
    """The main job cannot run or a step failed (message says which and why)."""


# ----------------------------------------------------------------------------- plan


@dataclass(frozen=True)
class Plan:
    """What the job will do (validated command line)."""

    bag: Path
    out: Path
    namespaces: tuple[str, ...]
    bag_start_ns: int
    start_ns: int
    stop_ns: int | None
    trials: tuple[TrialTruth, ...]
    rate: float
    keep_models: bool
    ioc_wait_s: float
    ready_timeout_s: float
    tail_timeout_s: float
    progress_interval_s: float
    rrd: bool
    predictor_args: tuple[str, ...] = ()
    loops: int = 1

    @property
    def models(self) -> Path:
        """IOC worker's person-model folder."""
        return self.out / 'models'

    @property
    def predictions(self) -> Path:
        """Recorded bag."""
        return self.out / 'predictions'

    @property
    def logs(self) -> Path:
        """Node and recorder logs."""
        return self.out / 'logs'

    @property
    def duration_s(self) -> float | None:
        """Replayed bag time, s (None = to the end)."""
        return None if self.stop_ns is None else (self.stop_ns - self.start_ns) / NS_PER_S


def make_plan(args: argparse.Namespace) -> Plan:
    """Check the bag, namespaces and window; raise PipelineError with the reason."""
    bag = args.bag
    if bag is None:
        from reach_tools.arm_report import default_bag_path
        bag = default_bag_path()
    bag = Path(bag)
    if not bag.exists():
        raise PipelineError(f'{bag}: expected a rosbag2 bag (directory or .mcap), not found')
    if not args.rate > 0.0:
        raise PipelineError(f'--rate: expected > 0, got {args.rate!r}')
    try:
        with Reader(bag) as reader:
            connections = list(reader.connections)
            bag_start_ns = int(reader.start_time)
            end_ns = int(reader.end_time)
    except (ReaderError, OSError) as err:
        raise PipelineError(f'{bag}: expected a readable rosbag2 bag: {err}') from err
    topics = [c.topic for c in connections]
    available = pose_namespaces(topics)
    if not available:
        raise PipelineError(f'{bag}: expected pose topics <ns>/{{shoulder,elbow,wrist}}/pose, '
                            f'got: {", ".join(sorted(topics)) or "none"}')
    if args.namespaces:
        namespaces = ['/' + n.strip('/') for n in args.namespaces]
        unknown = [n for n in namespaces if n not in available]
        if unknown:
            raise PipelineError(f'--namespaces: {", ".join(unknown)} not in the bag; it has '
                                f'{", ".join(available)}')
    else:
        namespaces = available
    # The window starts at the first pose of the selected namespaces (not the bag's start).
    with Reader(bag) as reader:
        selected = [c for c in reader.connections
                    if any(c.topic.startswith(ns + '/') for ns in namespaces)]
        first = next(reader.messages(connections=selected), None)
    if first is None:
        raise PipelineError(f'{bag}: no pose message of {", ".join(namespaces)}')
    start_ns = int(first[1])
    sidecar = (bag if bag.is_dir() else bag.parent) / 'trials.json'
    trials = load_trials(sidecar) if sidecar.exists() else []
    trials = sorted((t for t in trials if t.namespace in namespaces),
                    key=lambda t: t.last_stamp_ns)
    stop_ns = None
    if args.duration_s is not None:
        if not args.duration_s > 0.0:
            raise PipelineError(f'--duration-s: expected > 0, got {args.duration_s!r}')
        stop_ns = start_ns + round(args.duration_s * NS_PER_S)
    if args.max_trials is not None:
        if args.max_trials < 1:
            raise PipelineError(f'--max-trials: expected >= 1, got {args.max_trials}')
        if not trials:
            raise PipelineError(f'--max-trials: needs {sidecar}, not found or no trial of '
                                f'{", ".join(namespaces)}')
        last = trials[min(args.max_trials, len(trials)) - 1].last_stamp_ns
        trial_stop = last + round(TRIAL_TAIL_S * NS_PER_S)
        stop_ns = trial_stop if stop_ns is None else min(stop_ns, trial_stop)
    if stop_ns is None and trials:
        # Bag time after the last trial of the selected namespaces holds none of their poses.
        stop_ns = trials[-1].last_stamp_ns + round(TRIAL_TAIL_S * NS_PER_S)
    if stop_ns is not None and stop_ns >= end_ns:
        stop_ns = None
    if stop_ns is not None:
        trials = [t for t in trials if t.last_stamp_ns <= stop_ns]
    if args.loops < 1:
        raise PipelineError(f'--loops: expected >= 1, got {args.loops}')
    for name in ('ioc_wait_s', 'ready_timeout_s', 'tail_timeout_s'):
        if not getattr(args, name) >= 0.0:
            raise PipelineError(f'--{name.replace("_", "-")}: expected >= 0')
    return Plan(bag=bag, out=Path(args.out), namespaces=tuple(namespaces),
                bag_start_ns=bag_start_ns, start_ns=start_ns,
                stop_ns=stop_ns, trials=tuple(trials), rate=float(args.rate),
                keep_models=args.keep_models, ioc_wait_s=float(args.ioc_wait_s),
                ready_timeout_s=float(args.ready_timeout_s),
                tail_timeout_s=float(args.tail_timeout_s),
                progress_interval_s=float(args.progress_interval_s), rrd=not args.no_rrd,
                predictor_args=tuple(args.predictor_arg), loops=int(args.loops))


def record_topics(namespaces: Sequence[str]) -> list[str]:
    """Return the recorder's ``TOPIC:=TYPE`` arguments."""
    specs = [f'{ns}/{tail}:={type_name}' for ns in namespaces
             for tail, type_name in sorted(PREDICTION_TOPICS.items())
             if tail.startswith('prediction/')]
    specs += [f'/converged:={STRING_TYPE}', f'/models:={STRING_TYPE}',
              f'{DIAGNOSTICS_TOPIC}:={DIAGNOSTICS_TYPE}', f'{CLOCK_TOPIC}:={CLOCK_TYPE}']
    return specs


# ----------------------------------------------------------------------------- live monitor


class Monitor:
    """A node in this process that watches the graph, ``prediction/info`` and diagnostics."""

    def __init__(self, context: Context, namespaces: Sequence[str]) -> None:
        """Create the node and its subscriptions; :meth:`start` spins it in a thread."""
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        self.node = Node('reach_pipeline_monitor', context=context)
        self.namespaces = list(namespaces)
        self.lock = threading.Lock()
        self.info_counts = {ns: 0 for ns in namespaces}
        self.last_change = {ns: time.monotonic() for ns in namespaces}
        self.diagnostics: dict[str, dict[str, str]] = {}
        self.converged = 0
        self.models = 0
        for ns in namespaces:
            self.node.create_subscription(String, f'{ns}/prediction/info',
                                          lambda _, ns=ns: self._on_info(ns),
                                          subscription_qos_for_topic(f'{ns}/prediction/info'))
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                      subscription_qos_for_topic(DIAGNOSTICS_TOPIC, depth=100))
        self.node.create_subscription(String, '/converged', self._on_converged, CONVERGED_QOS)
        self.node.create_subscription(String, '/models', self._on_model, models_qos(64))
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # the context shutting down under the executor ends the thread
            return

    def start(self) -> None:
        """Spin the node in a background thread."""
        self.thread.start()

    def stop(self) -> None:
        """Stop spinning and destroy the node."""
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()

    def _on_info(self, namespace: str) -> None:
        with self.lock:
            self.info_counts[namespace] += 1
            self.last_change[namespace] = time.monotonic()

    def _on_diagnostics(self, msg) -> None:
        with self.lock:
            for status in msg.status:
                self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    def _on_converged(self, _) -> None:
        with self.lock:
            self.converged += 1

    def _on_model(self, _) -> None:
        with self.lock:
            self.models += 1

    def predictor_count(self, namespace: str) -> int | None:
        """Return the ``predictions`` value of the predictor's last diagnostics (or None)."""
        with self.lock:
            values = self.diagnostics.get(f'{namespace}/reach_predictor')
            return None if values is None else int(values.get('predictions', '0'))

    def worker_values(self) -> dict[str, str] | None:
        """Return the IOC worker's last diagnostic values (None before the first)."""
        with self.lock:
            for name, values in self.diagnostics.items():
                if name.endswith('IOC worker'):
                    return dict(values)
        return None

    def graph_ready(self) -> list[str]:
        """Return what is not matched yet (empty when every node and the recorder are up)."""
        node = self.node
        missing = []
        for ns in self.namespaces:
            if node.count_subscribers(f'{ns}/wrist/pose') < 1:
                missing.append(f'predictor {ns}')
            elif node.count_subscribers(f'{ns}/prediction/distribution') < 1:
                missing.append(f'recorder on {ns}/prediction/distribution')
            elif self.predictor_count(ns) is None:
                # Its diagnostics timer fires only if its executor spins.
                missing.append(f'first /diagnostics of predictor {ns} (is its executor '
                               'spinning?)')
        if node.count_publishers('/models') < 1:
            missing.append('IOC worker (/models)')
        if node.count_subscribers('/converged') < 3:
            missing.append('IOC worker and recorder on /converged')
        if node.count_subscribers(CLOCK_TOPIC) < 1:
            missing.append('recorder on /clock')
        return missing


# ----------------------------------------------------------------------------- processes


@dataclass
class Child:
    """A child process whose output goes to a log file."""

    label: str
    process: subprocess.Popen
    log_path: Path
    log: TextIO

    def tail(self, lines: int = 25) -> str:
        """Return the last lines of the log."""
        self.log.flush()
        text = self.log_path.read_text(errors='replace').splitlines()
        return '\n'.join(text[-lines:])


def start_child(label: str, command: list[str], log_path: Path) -> Child:
    """Start a child process with its own log (OPENBLAS on one thread, as the nodes want)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = log_path.open('w')
    env = dict(os.environ, OPENBLAS_NUM_THREADS=os.environ.get('OPENBLAS_NUM_THREADS', '1'),
               PYTHONUNBUFFERED='1')
    process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    return Child(label, process, log_path, log)


def stop_child(child: Child, timeout_s: float) -> int:
    """SIGINT, wait up to ``timeout_s``, then kill; return the exit code."""
    if child.process.poll() is None:
        child.process.send_signal(signal.SIGINT)
    try:
        child.process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        child.process.kill()
        child.process.wait()
    child.log.close()
    return child.process.returncode


def _say(text: str) -> None:
    print(f'[{PROG}] {text}', flush=True)


def _check_alive(children: Sequence[Child]) -> None:
    for child in children:
        if child.process.poll() is not None:
            raise PipelineError(f'{child.label} exited early with code '
                                f'{child.process.returncode}; last lines of '
                                f'{child.log_path}:\n{child.tail()}')


# ----------------------------------------------------------------------------- the run


@dataclass
class RunResult:
    """What the live part did."""

    replay: dict[str, Any] = field(default_factory=dict)
    exit_codes: dict[str, int] = field(default_factory=dict)
    tail: dict[str, Any] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)


def run_live(plan: Plan, stopper: StopOnSignal) -> RunResult:
    """Run steps 2-5: bring up, record, replay, wait for the tail, stop everything."""
    result = RunResult()
    if plan.models.exists() and not plan.keep_models:
        shutil.rmtree(plan.models)
    if plan.predictions.exists():
        shutil.rmtree(plan.predictions)
    plan.out.mkdir(parents=True, exist_ok=True)
    context = init_context([PROG])
    monitor = None
    children: list[Child] = []
    try:
        monitor = Monitor(context, plan.namespaces)
        monitor.start()
        time.sleep(1.0)  # discovery: find nodes of an earlier run still on this domain
        busy = [ns for ns in plan.namespaces
                if monitor.node.count_publishers(f'{ns}/prediction/distribution')]
        if busy or monitor.node.count_publishers(CLOCK_TOPIC):
            raise PipelineError(
                'another predictor or /clock publisher is already running on this ROS domain '
                f'({", ".join(busy) or "/clock"}); stop it or set another ROS_DOMAIN_ID')
        python = sys.executable
        t0 = time.monotonic()
        _say(f'step 2/6: starting {len(plan.namespaces)} predictor(s) and the IOC worker '
             f'(models in {plan.models}; log {plan.logs / "nodes.log"})')
        children.append(start_child('reach_bringup', [
            python, '-m', 'reach_tools.bringup', '--namespaces', *plan.namespaces,
            '--model-dir', str(plan.models),
            *[f'--predictor-arg={a}' for a in plan.predictor_args]], plan.logs / 'nodes.log'))
        _say(f'step 3/6: starting the recorder into {plan.predictions} '
             f'(log {plan.logs / "record.log"})')
        children.append(start_child('reach_record', [
            python, '-m', 'reach_tools.record', str(plan.predictions), '--topics',
            *record_topics(plan.namespaces), '--progress-interval-s', '0'],
            plan.logs / 'record.log'))
        deadline = time.monotonic() + plan.ready_timeout_s
        missing = monitor.graph_ready()
        while missing:
            _check_alive(children)
            if stopper.event.is_set():
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                raise PipelineError(f'not up within {plan.ready_timeout_s:g} s: '
                                    f'{", ".join(missing)}; see {plan.logs}')
            time.sleep(_POLL_S)
            missing = monitor.graph_ready()
        result.wall_s['startup'] = time.monotonic() - t0
        _say(f'nodes and recorder up after {result.wall_s["startup"]:.1f} s')

        window = ('the whole bag' if plan.duration_s is None
                  else f'{plan.duration_s:.2f} s of bag time')
        _say(f'step 4/6: replaying {window} of {plan.bag} at rate {plan.rate:g}')
        replay_node = Node('reach_pipeline_replay', context=context)
        try:
            replayer = BagReplayer(replay_node, ReplayOptions(
                bag=plan.bag, rate=plan.rate, duration_s=plan.duration_s,
                start_offset_s=(plan.start_ns - plan.bag_start_ns) / NS_PER_S,
                loop=plan.loops > 1, max_loops=plan.loops,
                topics=tuple(f'{ns}/*/pose' for ns in plan.namespaces),
                wait_for_subscribers=1, wait_timeout_s=plan.ready_timeout_s,
                progress_interval_s=plan.progress_interval_s), stopper.event)
            t1 = time.monotonic()
            stats = replayer.run()
            result.wall_s['replay'] = time.monotonic() - t1
            print(replayer.summary(stats), flush=True)
        finally:
            replay_node.destroy_node()
        if stats.stopped:
            raise KeyboardInterrupt
        result.replay = {
            'messages': stats.total, 'clock_messages': stats.clock_messages,
            'bag_s': stats.bag_s, 'wall_s': stats.wall_s,
            'achieved_rate': stats.achieved_rate, 'requested_rate': plan.rate,
            'late_messages': stats.late, 'max_late_ms': stats.max_late_s * 1e3,
            'acked': stats.acked}
        _check_alive(children)
        result.tail = wait_for_tail(plan, monitor, children, stopper)
    finally:
        _say('stopping the nodes and the recorder (SIGINT)')
        for child in children:
            result.exit_codes[child.label] = stop_child(child, 40.0)
        if monitor is not None:
            monitor.stop()
        from rclpy import try_shutdown
        try_shutdown(context=context)
    bad = {k: v for k, v in result.exit_codes.items() if v != 0}
    if bad:
        logs = '\n'.join(f'--- {c.label} ({c.log_path}):\n{c.tail()}' for c in children
                         if c.label in bad)
        raise PipelineError(f'unclean exit: {bad}\n{logs}')
    return result


def wait_for_tail(plan: Plan, monitor: Monitor, children: Sequence[Child],
                  stopper: StopOnSignal) -> dict[str, Any]:
    """Wait until the predictors are idle and (bounded) the IOC worker's queue is empty."""
    t0 = time.monotonic()
    _say('step 5/6: waiting for the predictors to finish the tail')
    deadline = t0 + plan.tail_timeout_s
    idle = False
    while time.monotonic() < deadline and not stopper.event.is_set():
        _check_alive(children)
        now = time.monotonic()
        with monitor.lock:
            quiet = all(now - monitor.last_change[ns] >= IDLE_S for ns in plan.namespaces)
            seen = dict(monitor.info_counts)
        counts = {ns: monitor.predictor_count(ns) for ns in plan.namespaces}
        if quiet and all(counts[ns] is not None and counts[ns] <= seen[ns]
                         for ns in plan.namespaces):
            idle = True
            break
        time.sleep(_POLL_S)
    tail: dict[str, Any] = {'predictors_idle': idle,
                            'predictors_wait_s': time.monotonic() - t0}
    if not idle:
        _say(f'warning: predictors still busy after {plan.tail_timeout_s:g} s')
    t1 = time.monotonic()
    values = monitor.worker_values() or {}
    queue = int(values.get('queue_length', '0'))
    if queue and plan.ioc_wait_s > 0:
        _say(f'waiting up to {plan.ioc_wait_s:g} s for {queue} IOC job(s) of the worker')
        deadline = t1 + plan.ioc_wait_s
        next_line = t1 + 10.0
        while time.monotonic() < deadline and not stopper.event.is_set():
            _check_alive(children)
            values = monitor.worker_values() or {}
            queue = int(values.get('queue_length', '0'))
            if queue == 0:
                break
            if time.monotonic() >= next_line:
                next_line += 10.0
                _say(f'  IOC: {queue} job(s) queued, {values.get("applied", "?")} applied')
            time.sleep(0.2)
        # The worker publishes a finished model on its next poll; give it a moment.
        time.sleep(1.0)
    values = monitor.worker_values() or {}
    tail.update({'ioc_queue_left': int(values.get('queue_length', '0')),
                 'ioc_wait_s': time.monotonic() - t1})
    if tail['ioc_queue_left']:
        _say(f'{tail["ioc_queue_left"]} IOC job(s) still queued (persisted in '
             f'{plan.models / "pending"}; --ioc-wait-s waits longer)')
    return tail


# ----------------------------------------------------------------------------- analysis


def _accuracy(plan: Plan, arms: dict[str, Any],
              recorded: dict[str, RecordedPredictions]) -> dict[str, Any]:
    return accuracy(plan.trials, plan.namespaces, arms,
                    {ns: entry.predictions for ns, entry in recorded.items()})


def _percentiles(values_ms: Sequence[float]) -> dict[str, float] | None:
    if not len(values_ms):
        return None
    v = np.asarray(values_ms, dtype=np.float64)
    return {'n': int(v.size), 'p50_ms': float(np.percentile(v, 50)),
            'p90_ms': float(np.percentile(v, 90)), 'p99_ms': float(np.percentile(v, 99)),
            'max_ms': float(v.max())}


def read_recording(path: Path) -> dict[str, Any]:
    """Read /clock, /diagnostics, /converged and /models of the recorded bag."""
    from msg_adapters.json_messages import converged_from_json, person_model_dict_from_json

    typestore = jazzy_typestore()
    clock_value, clock_recv = [], []
    diagnostics: dict[str, dict[str, str]] = {}
    converged: list[dict[str, Any]] = []
    models: list[dict[str, Any]] = []
    counts: dict[str, int] = {}
    bad = 0
    with Reader(path) as reader:
        for connection in reader.connections:
            counts[connection.topic] = counts.get(connection.topic, 0) + connection.msgcount
        wanted = [c for c in reader.connections
                  if c.topic in (CLOCK_TOPIC, DIAGNOSTICS_TOPIC, '/converged', '/models')]
        for connection, log_ns, rawdata in reader.messages(connections=wanted):
            msg = typestore.deserialize_cdr(rawdata, connection.msgtype)
            if connection.topic == CLOCK_TOPIC:
                clock_value.append(msg.clock.sec * NS_PER_S + msg.clock.nanosec)
                clock_recv.append(log_ns)
            elif connection.topic == DIAGNOSTICS_TOPIC:
                for status in msg.status:
                    diagnostics[status.name] = {kv.key: kv.value for kv in status.values}
            elif connection.topic == '/converged':
                try:
                    m = converged_from_json(msg.data)
                    converged.append({'person_id': m.person_id, 'target_id': m.target_id,
                                      'n_observations': m.n_observations,
                                      'stamp_s': m.stamp_s, 'received_ns': int(log_ns)})
                except MessageError:
                    bad += 1
            else:
                try:
                    d = person_model_dict_from_json(msg.data)
                    models.append({'person_id': d['person_id'], 'version': int(d['version']),
                                   'received_ns': int(log_ns)})
                except MessageError:
                    bad += 1
    return {'clock_value_ns': np.asarray(clock_value, dtype=np.int64),
            'clock_recv_ns': np.asarray(clock_recv, dtype=np.int64),
            'diagnostics': diagnostics, 'converged': converged, 'models': models,
            'counts': counts, 'bad': bad}


class LoopClock:
    """The recorded ``/clock`` split into replay loops (at each jump back of its value).

    A message with header stamp ``s`` received at ``r`` belongs to the latest loop whose
    ``/clock`` carried ``s`` (within :data:`CLOCK_MATCH_NS`: stamps went through float
    seconds) and was received before ``r``.
    """

    def __init__(self, values_ns: np.ndarray, recv_ns: np.ndarray) -> None:
        """Split the ``/clock`` messages (in receive order) into loops."""
        values = np.asarray(values_ns, dtype=np.int64)
        recv = np.asarray(recv_ns, dtype=np.int64)
        loop_id = np.r_[0, np.cumsum(np.diff(values) < 0)] if values.size else values
        self.loops = []
        for loop in range(int(loop_id[-1]) + 1 if values.size else 0):
            mask = loop_id == loop
            order = np.argsort(values[mask], kind='stable')
            self.loops.append((values[mask][order], recv[mask][order]))

    def match(self, stamp_ns: int, receive_ns: int) -> tuple[int, int] | None:
        """Return (loop index, receive time of that loop's /clock) or None."""
        for loop in range(len(self.loops) - 1, -1, -1):
            values, recv = self.loops[loop]
            i = int(np.searchsorted(values, stamp_ns))
            near = [j for j in (i - 1, i) if 0 <= j < values.size]
            if not near:
                continue
            j = min(near, key=lambda j: abs(int(values[j]) - stamp_ns))
            if abs(int(values[j]) - stamp_ns) <= CLOCK_MATCH_NS and recv[j] <= receive_ns:
                return loop, int(recv[j])
        return None


def split_loops(recorded: dict[str, RecordedPredictions], clock: LoopClock
                ) -> tuple[list[dict[str, RecordedPredictions]], dict[str, list[float]],
                           dict[str, int]]:
    """Assign predictions and infos to replay loops; collect end-to-end latencies.

    Returns
    -------
    by_loop : list of dict
        Per loop, per namespace, its predictions and infos (sorted by stamp).
    end_to_end_ms : dict of str to list of float
        Per namespace, receive time of each matched prediction minus that of its /clock.
    unmatched : dict of str to int
        Per namespace, predictions whose stamp no /clock carried before their arrival.

    """
    n_loops = max(1, len(clock.loops))
    by_loop = [{ns: RecordedPredictions() for ns in recorded} for _ in range(n_loops)]
    e2e: dict[str, list[float]] = {ns: [] for ns in recorded}
    unmatched = {ns: 0 for ns in recorded}
    for ns, entry in recorded.items():
        for p in entry.predictions:
            found = clock.match(p.stamp_ns, p.receive_ns)
            if found is None:
                unmatched[ns] += 1
                continue
            by_loop[found[0]][ns].predictions.append(p)
            e2e[ns].append((p.receive_ns - found[1]) / 1e6)
        for info in entry.infos:
            found = clock.match(info.stamp_ns, info.receive_ns)
            if found is not None:
                by_loop[found[0]][ns].infos.append(info)
        for loop in by_loop:
            loop[ns].predictions.sort(key=lambda p: p.stamp_ns)
            loop[ns].infos.sort(key=lambda i: i.stamp_ns)
    return by_loop, e2e, unmatched


def latency(plan: Plan, recorded: dict[str, RecordedPredictions], recording: dict[str, Any],
            e2e: dict[str, list[float]], unmatched: dict[str, int]) -> dict[str, Any]:
    """End-to-end latency from the recording and the nodes' own figures (module docs)."""
    per_ns: dict[str, Any] = {}
    pooled: list[float] = []
    for ns in plan.namespaces:
        entry = recorded.get(ns)
        pooled += e2e.get(ns, [])
        diag = recording['diagnostics'].get(f'{ns}/reach_predictor', {})
        dropped = {k[len('dropped.'):]: int(v) for k, v in diag.items()
                   if k.startswith('dropped.')}
        per_ns[ns] = {
            'end_to_end': _percentiles(e2e.get(ns, [])),
            'end_to_end_unmatched': unmatched.get(ns, 0),
            'node_p50_ms': float(diag['latency_ms.p50']) if 'latency_ms.p50' in diag else None,
            'node_p99_ms': float(diag['latency_ms.p99']) if 'latency_ms.p99' in diag else None,
            'predictions_node': int(diag['predictions']) if 'predictions' in diag else None,
            'predictions_recorded': len(entry.predictions) if entry is not None else 0,
            'dropped': dropped,
            'core': {k[len('core.'):]: v for k, v in diag.items() if k.startswith('core.')},
        }
    return {'per_namespace': per_ns, 'end_to_end_pooled': _percentiles(pooled)}


def model_round_trip(recording: dict[str, Any]) -> dict[str, Any]:
    """Converged messages seen and model versions published."""
    worker = next((v for k, v in recording['diagnostics'].items()
                   if k.endswith('IOC worker')), {})
    versions: dict[str, list[int]] = {}
    for m in recording['models']:
        versions.setdefault(m['person_id'], [])
        if m['version'] not in versions[m['person_id']]:
            versions[m['person_id']].append(m['version'])
    per_person: dict[str, int] = {}
    for c in recording['converged']:
        per_person[c['person_id']] = per_person.get(c['person_id'], 0) + 1
    return {
        'converged_messages': len(recording['converged']),
        'converged_per_person': per_person,
        'models_messages': len(recording['models']),
        'model_versions': {p: sorted(v) for p, v in sorted(versions.items())},
        'worker': {k: worker.get(k) for k in (
            'received', 'applied', 'failed', 'queue_length', 'last_ioc_wall_time_s',
            'last_averaged_dtw_m', 'last_latency_s', 'last_error') if k in worker},
    }


# ----------------------------------------------------------------------------- report


def _fmt(value: float | None, digits: int = 2) -> str:
    return '-' if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f'{value:.{digits}f}'


def format_summary(summary: dict[str, Any]) -> str:
    """Return the summary as markdown (also printed)."""
    replay = summary['replay']
    lines = [f'# reach_pipeline summary ({summary["bag"]})', '',
             f'Person namespaces (one predictor each): {", ".join(summary["namespaces"])}; '
             f'{_fmt(replay.get("bag_s"), 1)} s of the bag replayed at rate '
             f'{replay.get("requested_rate")} (achieved {_fmt(replay.get("achieved_rate"), 3)}, '
             f'{replay.get("late_messages")} messages more than 5 ms late); '
             f'{len(summary["accuracy"]["trials"])} reaches listed.', '',
             '## Accuracy of the published predictions', '']
    lines += format_accuracy(summary['accuracy'])
    if 'accuracy_first_loop' in summary:
        lines += ['', f'The figures above are of the last of {summary["loops_played"]} replay '
                  'loops. The first loop, all namespaces, wrist DTW cm, ours / baseline '
                  '(k >= 2) and ours on every predicted reach:']
        for cut, e in summary['accuracy_first_loop']['all'].items():
            lines.append(f'- {cut}: {_fmt(e["ours_k>=2.wrist_dtw_cm"])} / '
                         f'{_fmt(e[f"{BASELINE}_k>=2.wrist_dtw_cm"])}; '
                         f'{_fmt(e["ours_all.wrist_dtw_cm"])} ({e["predicted"]} reaches)')
    lat = summary['latency']
    lines += ['', '## Latency (ms)', '',
              'End to end: from the replayer publishing the poses of a stamp (its /clock '
              'message) to the recorder receiving the prediction of that stamp, both on the '
              "recorder's clock. In the node: the predictor's own time from the pose callback "
              'to all five prediction topics published (its last /diagnostics, last 2000 '
              'predictions).', '',
              '| namespace | predictions: published / recorded '
              '| end to end p50 / p90 / p99 / max | in the node p50 / p99 | samples dropped |',
              '|---|---|---|---|---|']
    for ns, e in lat['per_namespace'].items():
        e2e = e['end_to_end'] or {}
        dropped = ', '.join(f'{k} {v}' for k, v in e['dropped'].items()) or 'none'
        lines.append(f'| {ns} | {e["predictions_node"]} / {e["predictions_recorded"]} '
                     f'| {_fmt(e2e.get("p50_ms"), 1)} / {_fmt(e2e.get("p90_ms"), 1)} / '
                     f'{_fmt(e2e.get("p99_ms"), 1)} / {_fmt(e2e.get("max_ms"), 1)} '
                     f'| {_fmt(e["node_p50_ms"])} / {_fmt(e["node_p99_ms"])} | {dropped} |')
    pooled = lat['end_to_end_pooled'] or {}
    lines.append(f'| all | - / {pooled.get("n", 0)} | {_fmt(pooled.get("p50_ms"), 1)} / '
                 f'{_fmt(pooled.get("p90_ms"), 1)} / {_fmt(pooled.get("p99_ms"), 1)} / '
                 f'{_fmt(pooled.get("max_ms"), 1)} | | |')
    rt = summary['model_round_trip']
    lines += ['', '## Model round trip', '']
    if rt['converged_messages']:
        versions = ', '.join(f'{p}: {v}' for p, v in rt['model_versions'].items()) or 'none'
        per_person = ', '.join(f'{p} {n}' for p, n in rt['converged_per_person'].items())
        lines.append(f'Converged ProMPs sent to the IOC worker: {rt["converged_messages"]} '
                     f'({per_person}); person-model versions published: {versions}; IOC jobs '
                     f'left queued at the stop: {summary["tail"].get("ioc_queue_left")}.')
    else:
        per_target: dict[tuple[str, str], int] = {}
        for row in summary['accuracy']['trials']:
            key = (row['namespace'], row['task'])
            per_target[key] = per_target.get(key, 0) + 1
        most = max(per_target.values(), default=0) * summary['loops_played']
        lines.append('None in this run: a ProMP converges (an update changes it by less than '
                     'the KL threshold) after about 8 to 10 reaches to the same target, and '
                     f'this run showed each predictor at most {most} per target, so no '
                     'converged movement reached the IOC worker. `--namespaces /adl003/right '
                     '--loops 3` replays one arm three times and shows the round trip.')
    lines += ['', f'IOC worker: {json.dumps(rt["worker"])}', '',
              f'Wall time, s: {json.dumps({k: round(v, 1) for k, v in summary["wall_s"].items()})}'
              f'; files: {", ".join(summary["files"].values())}']
    return '\n'.join(lines) + '\n'


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return None if not math.isfinite(float(value)) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def summarise(plan: Plan, run: RunResult) -> dict[str, Any]:
    """Step 6: read the recording, score, write the files; return the summary."""
    t0 = time.monotonic()
    _say(f'step 6/6: summary from {plan.predictions}')
    arms = observed_arms_from_bag(plan.bag, plan.namespaces)
    recorded = predictions_from_bag(plan.predictions, plan.namespaces)
    recording = read_recording(plan.predictions)
    by_loop, e2e, unmatched = split_loops(
        recorded, LoopClock(recording['clock_value_ns'], recording['clock_recv_ns']))
    last = by_loop[-1]
    summary: dict[str, Any] = {
        'schema': SCHEMA, 'bag': str(plan.bag), 'namespaces': list(plan.namespaces),
        'window': {'start_ns': plan.start_ns, 'stop_ns': plan.stop_ns},
        'replay': run.replay, 'tail': run.tail, 'exit_codes': run.exit_codes,
        'recorded_counts': recording['counts'],
        'bad_messages': recording['bad'] + sum(e.bad for e in recorded.values()),
        'loops_played': len(by_loop),
        'predictions_per_loop': [{ns: len(e.predictions) for ns, e in sorted(loop.items())}
                                 for loop in by_loop],
        'accuracy': _accuracy(plan, arms, last),
        'latency': latency(plan, recorded, recording, e2e, unmatched),
        'model_round_trip': model_round_trip(recording),
    }
    if len(by_loop) > 1:
        summary['accuracy_first_loop'] = _accuracy(plan, arms, by_loop[0])['pooled']
    files = {'predictions': str(plan.predictions), 'summary_json': str(plan.out / 'summary.json'),
             'summary_md': str(plan.out / 'summary.md')}
    if plan.rrd:
        stop = plan.stop_ns
        stats = write_rrd(plan.out / 'pipeline.rrd', plan.bag, plan.predictions,
                          plan.namespaces, start_ns=plan.start_ns, stop_ns=stop, arms=arms,
                          recorded=last)
        files['rrd'] = str(stats.path)
        summary['rrd_rows'] = stats.rows
    run.wall_s['summary'] = time.monotonic() - t0
    summary['wall_s'] = dict(run.wall_s)
    summary['files'] = files
    summary = _jsonable(summary)
    atomic_write_text(plan.out / 'summary.json', json.dumps(summary, indent=1) + '\n')
    atomic_write_text(plan.out / 'summary.md', format_summary(summary))
    return summary


# ----------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description='The end-to-end main job: bring up one predictor per person namespace '
                    'and the IOC worker, record their outputs, replay a real bag with /clock, '
                    'wait for the tail, stop everything, then print and write an accuracy, '
                    'latency and model round-trip summary (OUT/summary.json, summary.md) and '
                    'a Rerun recording (OUT/pipeline.rrd).')
    parser.add_argument('bag', type=Path, nargs='?', default=None,
                        help='input pose bag with trials.json next to it (default: the '
                             'bundled bags/ue_adl_adl003_adl008)')
    parser.add_argument('--out', type=Path, default=Path('out/pipeline'),
                        help='output folder (default: out/pipeline); predictions/, models/, '
                             'logs/ inside are replaced')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='replay speed factor (default: 1.0, real time)')
    parser.add_argument('--namespaces', nargs='+', default=None, metavar='NS',
                        help='replay and predict only these namespaces (default: all in the bag)')
    parser.add_argument('--duration-s', type=float, default=None, metavar='S',
                        help='replay at most S s of bag time from the first pose of the '
                             'selected namespaces')
    parser.add_argument('--max-trials', type=int, default=None, metavar='N',
                        help='replay up to the end of the N-th trial (trials.json) of the '
                             f'selected namespaces, plus {TRIAL_TAIL_S:g} s')
    parser.add_argument('--loops', type=int, default=1, metavar='N',
                        help='replay the window N times (/clock jumps back; the predictors '
                             'keep what they learned, so after about 10 movements per target '
                             'they converge and the IOC worker updates the person models); '
                             'the accuracy is that of the last loop (default: 1)')
    parser.add_argument('--keep-models', action='store_true',
                        help='keep OUT/models from an earlier run (default: start fresh)')
    parser.add_argument('--ioc-wait-s', type=float, default=60.0, metavar='S',
                        help='after the replay, wait up to S s for queued IOC jobs '
                             '(default: 60; jobs left are persisted and resumed next time '
                             'with --keep-models)')
    parser.add_argument('--ready-timeout-s', type=float, default=90.0, metavar='S',
                        help='longest wait for the nodes and the recorder (default: 90)')
    parser.add_argument('--tail-timeout-s', type=float, default=30.0, metavar='S',
                        help='longest wait for the predictors to go idle (default: 30)')
    parser.add_argument('--progress-interval-s', type=float, default=10.0, metavar='S',
                        help='wall time between replay progress lines (default: 10)')
    parser.add_argument('--predictor-arg', action='append', default=[], metavar='ARG',
                        help='extra --ros-args item for every predictor (passed to '
                             'reach_bringup), e.g. --predictor-arg=-p '
                             '--predictor-arg=prediction.n_steps:=30')
    parser.add_argument('--no-rrd', action='store_true', help='do not write OUT/pipeline.rrd')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the main job; return 0 on success, 1 if interrupted, 2 on an error."""
    args = build_parser().parse_args(argv)
    t0 = time.monotonic()
    try:
        plan = make_plan(args)
        window = ('whole bag' if plan.duration_s is None
                  else f'{plan.duration_s:.2f} s of bag time')
        _say(f'step 1/6: {plan.bag}: {len(plan.namespaces)} namespace(s) '
             f'{", ".join(plan.namespaces)}, {window}, {len(plan.trials)} trials in '
             f'trials.json; output {plan.out}')
        with StopOnSignal() as stopper:
            run = run_live(plan, stopper)
        summary = summarise(plan, run)
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted', file=sys.stderr)
        return 1
    except (PipelineError, EvaluationError, ToolError, ViewError, ReaderError, OSError) as err:
        print(f'{PROG}: error: {err}', file=sys.stderr)
        return 2
    print(format_summary(summary), end='', flush=True)
    _say(f'done in {time.monotonic() - t0:.1f} s: {plan.out / "summary.md"}, '
         f'{plan.out / "summary.json"}' + (f', {plan.out / "pipeline.rrd"}' if plan.rrd else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
