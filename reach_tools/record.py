"""``reach_record``: record live ROS 2 topics into a rosbag2 MCAP bag.

Subscriptions are raw: each message's CDR bytes go unchanged into the bag (rosbags' Writer,
format version 9, MCAP) with the receive time (system clock, ns) as log time.

Types come from ``--topics T:=pkg/msg/Type``, from the architecture table for
``--all-prediction-topics``, or from the ROS graph (bounded by ``--discovery-timeout-s``).

QoS per topic (:func:`reach_ros.qos.subscription_qos_for_topic`): the table's profile, depth
1000, never requesting more than the discovered publishers offer (chosen once, when
subscribing), so it always matches: poses BEST_EFFORT, or RELIABLE when every publisher is
(lossless recording of a replay); predictions RELIABLE; ``converged``, ``models`` and
``targets`` also TRANSIENT_LOCAL (latched messages from before the start are recorded).

The bag is written into a hidden temporary sibling and renamed to ``OUTPUT_DIR`` on every exit
path (duration, SIGINT, SIGTERM, error), so ``OUTPUT_DIR`` is absent or complete. On a stop,
messages the middleware already holds are drained (bounded) before closing.
"""

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
import shutil
import sys
import tempfile
import threading
import time
from typing import TextIO

from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosbags.interfaces import (
    Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from msg_adapters.bag_io import jazzy_typestore
from reach_common.persistence import fsync_path
from reach_ros.node_main import make_executor
from reach_ros.qos import describe_qos, PREDICTION_TOPICS, subscription_qos_for_topic
from reach_tools.ros_common import (
    message_class, NS_PER_S, offered_qos, parse_topic_type, run_tool, StopOnSignal, ToolError,
    wait_for_topics,
)

NODE_NAME = 'reach_record'
BAG_VERSION = 9
DRAIN_TIMEOUT_S = 2.0
_SPIN_S = 0.05


@dataclass(frozen=True)
class RecordOptions:
    """What to record (the command line, validated).

    Attributes
    ----------
    output : pathlib.Path
        Bag directory to create; must not exist.
    topics : tuple of (str, str or None)
        Topic names (relative ones resolved in the node's namespace) and optional types.
    all_prediction_topics : bool
        Add the predictor's and worker's output topics of the architecture table.
    duration_s, discovery_timeout_s, progress_interval_s : float
        Wall s: recording time (None = until a signal); longest wait for topics of unknown
        type; between progress lines (0 = none).

    """

    output: Path
    topics: tuple[tuple[str, str | None], ...] = ()
    all_prediction_topics: bool = False
    duration_s: float | None = None
    discovery_timeout_s: float = 10.0
    progress_interval_s: float = 1.0

    def __post_init__(self) -> None:
        """Check ranges and the output path; raise ToolError naming the option."""
        if not self.topics and not self.all_prediction_topics:
            raise ToolError('expected --topics T ... and/or --all-prediction-topics')
        if self.duration_s is not None and not self.duration_s > 0.0:
            raise ToolError(f'--duration-s: expected > 0, got {self.duration_s!r}')
        if not self.discovery_timeout_s >= 0.0:
            raise ToolError('--discovery-timeout-s: expected >= 0, got '
                            f'{self.discovery_timeout_s!r}')
        if self.output.exists() or self.output.is_symlink():
            raise ToolError(f'{self.output}: expected a new bag directory, it exists')


@dataclass
class RecordStats:
    """What a recording did.

    Attributes
    ----------
    counts, types : dict of str to int, dict of str to str
        Messages written and type name per topic.
    wall_s : float
        Recording time, s.
    drained : int
        Messages taken after the stop request.
    stop_reason : str
        ``'duration'``, ``'stop'`` (the command line names the signal), ``'error'`` or
        ``'stopped before recording'``.
    path : pathlib.Path or None
        Where the finished bag is.

    """

    counts: dict[str, int] = field(default_factory=dict)
    types: dict[str, str] = field(default_factory=dict)
    wall_s: float = 0.0
    drained: int = 0
    stop_reason: str = ''
    path: Path | None = None

    @property
    def total(self) -> int:
        """Messages written over all topics."""
        return sum(self.counts.values())


def bag_qos_from_profile(profile: QoSProfile) -> Qos:
    """Convert an rclpy QoS profile into rosbags' ``Qos`` (metadata ``offered_qos_profiles``).

    Both follow the rmw enum values, so the conversion is by value.
    """
    def qos_time(duration) -> QosTime:
        sec, nsec = divmod(int(duration.nanoseconds), NS_PER_S)
        return QosTime(sec=sec, nsec=nsec)

    return Qos(
        history=QosHistory(int(profile.history)), depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=qos_time(profile.deadline), lifespan=qos_time(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=qos_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


class BagRecorder:
    """Record raw messages of live topics into an MCAP bag (see the module docstring)."""

    def __init__(self, node: Node, options: RecordOptions,
                 stop: threading.Event | None = None, out: TextIO = sys.stdout) -> None:
        """Store the node and options; :meth:`run` does the work.

        :meth:`run` spins ``node``; setting ``stop`` (signal handlers do) stops recording;
        progress and the summary go to ``out``.
        """
        self.node = node
        self.options = options
        self.stop = stop or threading.Event()
        self.out = out

    def _print(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def resolve_types(self) -> dict[str, str]:
        """Return {resolved topic: type name}, waiting for topics of unknown type.

        Raises
        ------
        ToolError
            A topic did not appear in time, or its type is unknown to rosbags' Jazzy type
            store (needed for the MCAP schema) or not installed here.

        """
        types: dict[str, str] = {}
        if self.options.all_prediction_topics:
            for tail, type_name in PREDICTION_TOPICS.items():
                types[self.node.resolve_topic_name(tail)] = type_name
        unknown: list[str] = []
        for topic, type_name in self.options.topics:
            resolved = self.node.resolve_topic_name(topic)
            if type_name is not None:
                types[resolved] = type_name
            elif resolved not in types:
                unknown.append(resolved)
        if unknown:
            self._print(f'record: waiting up to {self.options.discovery_timeout_s:g} s for '
                        f'{len(unknown)} topic(s) to appear')
            found = wait_for_topics(self.node, unknown, self.options.discovery_timeout_s,
                                    self.stop)
            if self.stop.is_set():
                return {}
            missing = [t for t in unknown if t not in found]
            if missing:
                raise ToolError(f'topics not found within {self.options.discovery_timeout_s:g}'
                                f' s: {", ".join(missing)} (give the type as '
                                'TOPIC:=pkg/msg/Type to record before they appear)')
            types.update(found)
        known = jazzy_typestore().types
        for topic, type_name in types.items():
            if type_name not in known:
                raise ToolError(f'{topic}: type {type_name} is not in the Jazzy type store '
                                'of rosbags; cannot write its schema')
            message_class(type_name)
        return types

    def run(self) -> RecordStats:
        """Subscribe, record until the duration is over or a stop, finalise the bag."""
        stats = RecordStats()
        types = self.resolve_types()
        if not types:
            stats.stop_reason = 'stopped before recording'
            return stats
        stats.types = dict(types)
        output = self.options.output
        output.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f'.{output.name}.', suffix='.tmp',
                                        dir=output.parent))
        bag_tmp = staging / output.name
        writer = Writer(bag_tmp, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        executor = make_executor(context=self.node.context)
        subscriptions = []
        try:
            writer.open()
            typestore = jazzy_typestore()
            for topic, type_name in sorted(types.items()):
                offered = offered_qos(self.node, topic)
                # Offered profiles go into metadata.yaml so ros2 bag play keeps latched topics.
                connection = writer.add_connection(
                    topic, type_name, typestore=typestore,
                    offered_qos_profiles=[bag_qos_from_profile(p) for p in offered])
                stats.counts[topic] = 0
                qos = subscription_qos_for_topic(topic, offered)

                def write(data: bytes, topic: str = topic, connection=connection) -> None:
                    writer.write(connection, time.time_ns(), data)
                    stats.counts[topic] += 1

                subscriptions.append(self.node.create_subscription(
                    message_class(type_name), topic, write, qos, raw=True))
                self._print(f'record: {topic} [{type_name}] {describe_qos(qos)}')
            executor.add_node(self.node)
            stats.stop_reason = self._spin(executor, stats)
            before = stats.total
            self._drain(executor, stats)
            stats.drained = stats.total - before
        except BaseException:
            stats.stop_reason = 'error'
            raise
        finally:
            for subscription in subscriptions:
                self.node.destroy_subscription(subscription)
            executor.shutdown(timeout_sec=1.0)
            stats.path = self._finalise(writer, bag_tmp, staging)
        return stats

    def _spin(self, executor, stats: RecordStats) -> str:
        start = time.monotonic()
        deadline = None if self.options.duration_s is None else start + self.options.duration_s
        interval_s = self.options.progress_interval_s
        next_progress = start + interval_s
        self._print('record: recording' + (f' for {self.options.duration_s:g} s'
                                           if deadline is not None else ' until SIGINT/SIGTERM'))
        reason = 'duration'
        while True:
            now = time.monotonic()
            if self.stop.is_set():
                reason = 'stop'
                break
            if deadline is not None and now >= deadline:
                break
            if not self.node.context.ok():
                reason = 'context shut down'
                break
            executor.spin_once(timeout_sec=_SPIN_S)
            if interval_s > 0 and now >= next_progress:
                next_progress = now + interval_s
                self._print(f'record: {now - start:.1f} s, {stats.total} messages')
        stats.wall_s = time.monotonic() - start
        return reason

    def _drain(self, executor, stats: RecordStats) -> None:
        """Take what the middleware already holds: spin until a pass brings nothing new."""
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while self.node.context.ok() and time.monotonic() < deadline:
            before = stats.total
            executor.spin_once(timeout_sec=_SPIN_S)
            if stats.total == before:
                break

    def _finalise(self, writer: Writer, bag_tmp: Path, staging: Path) -> Path | None:
        """Close the writer (metadata), rename the bag into place, remove the staging dir."""
        output = self.options.output
        try:
            writer.close()
        except WriterError as err:
            self._print(f'record: error: closing the bag failed: {err}; partial files kept '
                        f'in {staging}')
            return None
        for item in bag_tmp.iterdir():
            fsync_path(item)
        fsync_path(bag_tmp)
        if output.exists():
            self._print(f'record: error: {output} appeared while recording; the bag is kept '
                        f'in {bag_tmp}')
            return bag_tmp
        bag_tmp.rename(output)
        fsync_path(output.parent)
        shutil.rmtree(staging, ignore_errors=True)
        return output

    def summary(self, stats: RecordStats) -> str:
        """Return the summary lines of a finished recording."""
        lines = [f'record: {stats.stop_reason}: {stats.total} messages on {len(stats.counts)} '
                 f'topics in {stats.wall_s:.2f} s ({stats.drained} drained after the stop)'
                 + (f' -> {stats.path}' if stats.path else '')]
        for topic, count in sorted(stats.counts.items()):
            lines.append(f'  {topic}: {count}')
        return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_record',
        description='Record live ROS 2 topics (raw CDR bytes, receive time as log time) into '
                    'a new rosbag2 MCAP bag. QoS per topic follows the architecture table and '
                    'never asks more than the publishers offer. Stops on SIGINT/SIGTERM or '
                    'after --duration-s; the bag is complete on every exit. ROS arguments '
                    '(e.g. a namespace) go after --ros-args.')
    parser.add_argument('output', type=Path, metavar='OUTPUT_DIR',
                        help='bag directory to create (must not exist)')
    parser.add_argument('--topics', nargs='+', default=[], metavar='T',
                        help='topics to record, TOPIC or TOPIC:=pkg/msg/Type; relative names '
                             'are resolved in the node namespace; without a type the tool '
                             'waits for the topic to appear (give OUTPUT_DIR before --topics)')
    parser.add_argument('--all-prediction-topics', action='store_true',
                        help='also record prediction/{distribution,wrist_path,elbow_path,'
                             'markers,info}, converged and models (types known)')
    parser.add_argument('--duration-s', type=float, default=None, metavar='S',
                        help='stop after S s of recording (default: until SIGINT/SIGTERM)')
    parser.add_argument('--discovery-timeout-s', type=float, default=10.0, metavar='S',
                        help='longest wait for topics without a type to appear (default: 10)')
    parser.add_argument('--progress-interval-s', type=float, default=1.0, metavar='S',
                        help='wall time between progress lines (default: 1; 0 = none)')
    return parser


def options_from_args(namespace: argparse.Namespace) -> RecordOptions:
    """Turn parsed arguments into validated options."""
    return RecordOptions(
        output=namespace.output,
        topics=tuple(parse_topic_type(t) for t in namespace.topics),
        all_prediction_topics=namespace.all_prediction_topics,
        duration_s=namespace.duration_s, discovery_timeout_s=namespace.discovery_timeout_s,
        progress_interval_s=namespace.progress_interval_s)


def _record(node: Node, options: RecordOptions, stopper: StopOnSignal) -> int:
    recorder = BagRecorder(node, options, stopper.event)
    stats = recorder.run()
    if stats.stop_reason == 'stop' and stopper.signal_name:
        stats.stop_reason = stopper.signal_name
    print(recorder.summary(stats), flush=True)
    return 0 if stats.path is not None else 1


def main(args: Sequence[str] | None = None) -> int:
    """Run the record command; return the exit status (0 recorded, 1 nothing, 2 error)."""
    return run_tool('reach_record', args, build_parser(), NODE_NAME, _record,
                    prepare=options_from_args, errors=(WriterError,))


if __name__ == '__main__':
    sys.exit(main())
