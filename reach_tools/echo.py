"""``reach_echo``: print the messages of one topic as readable one-line summaries.

Decoded with :mod:`msg_adapters`: ``prediction/distribution`` clouds (steps, points, horizon,
first and last wrist, covariance trace of the last wrist), JSON ``std_msgs/String`` by its
``schema``, ``PoseStamped`` and ``Path``; other types get type, header and serialized size.
An invalid message is printed as ``BAD`` with the reason and counted; it never stops the tool.
The QoS follows :func:`reach_ros.qos.subscription_qos_for_topic`, so latched ``converged`` /
``models`` messages published earlier are printed too.
"""

import argparse
from collections.abc import Sequence
import json
import sys
import time
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.serialization import serialize_message

from msg_adapters import (
    distribution_from_point_cloud, nanoseconds_from_stamp, POINT_NAMES,
    position_from_pose_stamped, trajectory_from_path,
)
from msg_adapters.errors import MessageError
from msg_adapters.json_messages import (
    converged_from_string, CONVERGED_SCHEMA, CONVERGED_SCHEMAS, person_model_dict_from_json,
    PERSON_MODEL_SCHEMA, PERSON_MODEL_SCHEMAS, prediction_info_from_string,
    PREDICTION_INFO_SCHEMA,
)
from reach_ros.node_main import make_executor
from reach_ros.qos import describe_qos, subscription_qos_for_topic
from reach_tools.ros_common import (
    check_type_name, message_class, NS_PER_S, offered_qos, run_tool, ToolError, wait_for_topics,
)

NODE_NAME = 'reach_echo'
_WRIST = 2
_TEXT_PREVIEW = 60


def _vec(values: Any) -> str:
    return '(' + ', '.join(f'{v:.3f}' for v in np.asarray(values, dtype=float)) + ')'


def _stamp(ns: int) -> str:
    return f'{ns / NS_PER_S:.3f}'


def summarize_distribution(msg: Any) -> str:
    """Summarise a ``prediction/distribution`` PointCloud2 (raises MessageError if bad)."""
    stamp_s, frame_id, t_s, means, cov, points = distribution_from_point_cloud(msg)
    j = points.index(_WRIST) if _WRIST in points else len(points) - 1
    name = POINT_NAMES[points[j]] if points[j] < len(POINT_NAMES) else str(points[j])
    trace = float(np.trace(cov[-1, j]))
    names = ','.join(POINT_NAMES[p] for p in points)
    return (f'distribution stamp={stamp_s:.3f} frame={frame_id} steps={t_s.shape[0]} '
            f'points={names} horizon={float(t_s[-1]):.3f}s first_{name}={_vec(means[0, j])} '
            f'last_{name}={_vec(means[-1, j])} last_{name}_cov_trace={trace:.3g}m^2')


def summarize_json_string(msg: Any) -> str:
    """Summarise a JSON ``std_msgs/String`` by its schema (raises MessageError if bad)."""
    text = msg.data
    try:
        data = json.loads(text)
    except ValueError as err:
        raise MessageError(f'expected JSON text, got {len(text)} chars that do not parse: '
                           f'{err}') from err
    schema = data.get('schema') if isinstance(data, dict) else None
    if schema in CONVERGED_SCHEMAS:
        m = converged_from_string(msg)
        side = '' if m.side is None else f' side={m.side}'
        return (f'{schema} person={m.person_id}{side} target={m.target_id} '
                f'samples={m.t_s.shape[0]} duration={m.duration_s:.3f}s '
                f'n_observations={m.n_observations} kl_last={m.kl_last:.3g} '
                f'wrist_end={_vec(m.wrist_m[-1])} stamp={m.stamp_s:.3f}')
    if schema in PERSON_MODEL_SCHEMAS:
        d = person_model_dict_from_json(text)
        return (f'{schema} person={d["person_id"]} side={d["side"]} version={d["version"]} '
                f'training_points={len(d["inputs_rad"])} upper_arm={d["upper_arm_m"]:.3f}m '
                f'forearm={d["forearm_m"]:.3f}m stamp={d["stamp"]:.3f}')
    if schema == PREDICTION_INFO_SCHEMA:
        i = prediction_info_from_string(msg)
        probs = '[' + ', '.join(f'{p:.2f}' for p in i.target_probabilities) + ']'
        phase = 'none' if i.phase is None else f'{i.phase:.3f}'
        return (f'{PREDICTION_INFO_SCHEMA} person={i.person_id} movement={i.movement_id} '
                f'phase={phase} targets={probs} model_version={i.model_version} '
                f'status={i.status} stamp={i.stamp_s:.3f}')
    raise MessageError(f'expected a JSON object with schema {CONVERGED_SCHEMA}, '
                       f'{PERSON_MODEL_SCHEMA} or {PREDICTION_INFO_SCHEMA}, got schema '
                       f'{schema!r}')


def summarize_generic(msg: Any, type_name: str) -> str:
    """Summarise any message: type, header stamp and frame if it has one, CDR size."""
    parts = [type_name]
    header = getattr(msg, 'header', None)
    if header is not None and hasattr(header, 'stamp'):
        parts.append(f'stamp={_stamp(nanoseconds_from_stamp(header.stamp))} '
                     f'frame={header.frame_id}')
    parts.append(f'{len(serialize_message(msg))} bytes')
    return ' '.join(parts)


def summarize(msg: Any, type_name: str, topic: str = '') -> str:
    """Return the one-line summary of a message (MessageError: known kind, invalid)."""
    if type_name == 'sensor_msgs/msg/PointCloud2' and topic.endswith('distribution'):
        return summarize_distribution(msg)
    if type_name == 'std_msgs/msg/String':
        text = msg.data
        if text.lstrip().startswith('{') or topic.endswith(('converged', 'models', 'info')):
            return summarize_json_string(msg)
        preview = text[:_TEXT_PREVIEW] + ('...' if len(text) > _TEXT_PREVIEW else '')
        return f'string ({len(text)} chars) {preview!r}'
    if type_name == 'geometry_msgs/msg/PoseStamped':
        t_s, position, frame_id = position_from_pose_stamped(msg)
        return f'pose stamp={t_s:.3f} frame={frame_id} position={_vec(position)}'
    if type_name == 'nav_msgs/msg/Path':
        stamp_s, frame_id, t_s, positions = trajectory_from_path(msg)
        if not t_s.shape[0]:
            return f'path stamp={stamp_s:.3f} frame={frame_id} poses=0'
        return (f'path stamp={stamp_s:.3f} frame={frame_id} poses={t_s.shape[0]} '
                f'horizon={float(t_s[-1]):.3f}s first={_vec(positions[0])} '
                f'last={_vec(positions[-1])}')
    return summarize_generic(msg, type_name)


class TopicEcho:
    """Subscribe to one topic and print a line per message."""

    def __init__(self, node: Node, topic: str, type_name: str) -> None:
        """Create the subscription with the topic's QoS rule."""
        self.topic = topic
        self.type_name = type_name
        self.received = 0
        self.bad = 0
        self.qos = subscription_qos_for_topic(topic, offered_qos(node, topic))
        self.subscription = node.create_subscription(
            message_class(type_name), topic, self._on_message, self.qos)

    def _on_message(self, msg: Any) -> None:
        self.received += 1
        try:
            line = summarize(msg, self.type_name, self.topic)
        except MessageError as err:
            self.bad += 1
            line = f'BAD {self.type_name}: {err}'
        print(f'[{self.received}] {line}', flush=True)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_echo',
        description='Print the messages of one topic as one-line summaries: '
                    'prediction/distribution clouds, the JSON topics (converged, models, '
                    'prediction/info), poses and paths; other types get a generic line. Bad '
                    'messages are reported, not fatal. ROS arguments go after --ros-args.')
    parser.add_argument('topic', metavar='TOPIC',
                        help='topic name; relative names are resolved in the node namespace')
    parser.add_argument('--type', default=None, metavar='pkg/msg/Type',
                        help='message type (default: discovered from the ROS graph)')
    parser.add_argument('--count', type=int, default=None, metavar='N',
                        help='exit after N messages (default: run until SIGINT or timeout)')
    parser.add_argument('--timeout-s', type=float, default=None, metavar='S',
                        help='exit after S s (default: no limit); with --count, exit status 1 '
                             'if fewer than N messages arrived')
    parser.add_argument('--discovery-timeout-s', type=float, default=10.0, metavar='S',
                        help='longest wait for the topic to appear when --type is not given '
                             '(default: 10)')
    return parser


def _run(node: Node, parsed: argparse.Namespace, stop) -> int:
    topic = node.resolve_topic_name(parsed.topic)
    if parsed.type is not None:
        type_name = check_type_name(parsed.type)
    else:
        print(f'echo: waiting up to {parsed.discovery_timeout_s:g} s for {topic}',
              file=sys.stderr, flush=True)
        found = wait_for_topics(node, [topic], parsed.discovery_timeout_s, stop)
        if topic not in found:
            if stop.is_set():
                return 1
            raise ToolError(f'{topic}: did not appear within {parsed.discovery_timeout_s:g} s '
                            '(give --type to subscribe before it appears)')
        type_name = found[topic]
    echo = TopicEcho(node, topic, type_name)
    print(f'echo: {topic} [{type_name}] {describe_qos(echo.qos)}', file=sys.stderr,
          flush=True)
    executor = make_executor(context=node.context)
    executor.add_node(node)
    deadline = None if parsed.timeout_s is None else time.monotonic() + parsed.timeout_s
    try:
        while not stop.is_set() and node.context.ok():
            if parsed.count is not None and echo.received >= parsed.count:
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown(timeout_sec=1.0)
    print(f'echo: {echo.received} messages, {echo.bad} bad', file=sys.stderr, flush=True)
    if parsed.count is not None and echo.received < parsed.count:
        return 1
    return 0


def _check_echo_args(parsed: argparse.Namespace) -> argparse.Namespace:
    if parsed.count is not None and parsed.count < 1:
        raise ToolError(f'--count: expected >= 1, got {parsed.count}')
    if parsed.timeout_s is not None and not parsed.timeout_s > 0.0:
        raise ToolError(f'--timeout-s: expected > 0, got {parsed.timeout_s}')
    return parsed


def main(args: Sequence[str] | None = None) -> int:
    """Run the echo command; return the exit status (0 ok, 1 too few messages, 2 error)."""
    return run_tool('reach_echo', args, build_parser(), NODE_NAME,
                    lambda node, parsed, stopper: _run(node, parsed, stopper.event),
                    prepare=_check_echo_args)


if __name__ == '__main__':
    sys.exit(main())
