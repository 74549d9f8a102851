"""Shared pieces of the ROS 2 command-line tools (replay, record, echo, pipeline).

Context set-up, graceful stop on SIGINT and SIGTERM, message classes by type
name, and bounded waits for subscribers and for topics to appear (never sleep-and-hope: a
publisher that starts before its subscriber is matched loses messages). The QoS table is
:mod:`reach_ros.qos`.
"""

from collections.abc import Callable, Iterable, Sequence
import faulthandler
import importlib
import re
import signal
import sys
import threading
import time
from types import FrameType

import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile

NS_PER_S = 1_000_000_000

_TYPE_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/(msg)/([A-Z][A-Za-z0-9]*)$')
_POLL_S = 0.01


class ToolError(Exception):
    """A tool cannot do what was asked (bad argument, missing topic, unreadable bag)."""


def offered_qos(node: Node, topic: str) -> list[QoSProfile]:
    """Return the QoS profiles of the publishers currently known on ``topic``."""
    return [info.qos_profile for info in node.get_publishers_info_by_topic(topic)]


def check_type_name(type_name: str) -> str:
    """Validate a message type name ``pkg/msg/Type`` (``pkg/Type`` is widened)."""
    parts = type_name.split('/')
    if len(parts) == 2:
        type_name = f'{parts[0]}/msg/{parts[1]}'
    if not _TYPE_RE.match(type_name):
        msg = f'message type: expected pkg/msg/Type, e.g. std_msgs/msg/String, got {type_name!r}'
        raise ToolError(msg)
    return type_name


def message_class(type_name: str) -> type:
    """Import the rclpy message class of ``pkg/msg/Type`` by name.

    Raises
    ------
    ToolError
        Malformed name, or the package or type is not installed.

    """
    package, _, name = check_type_name(type_name).split('/')
    try:
        module = importlib.import_module(f'{package}.msg')
    except ImportError as err:
        msg = f'message type {type_name}: package {package!r} is not importable here: {err}'
        raise ToolError(msg) from err
    cls = getattr(module, name, None)
    if cls is None:
        msg = f'message type {type_name}: {package}.msg has no type {name!r}'
        raise ToolError(msg)
    return cls


def parse_topic_type(spec: str) -> tuple[str, str | None]:
    """Split ``TOPIC`` or ``TOPIC:=pkg/msg/Type`` into (topic, type name or None)."""
    topic, sep, type_name = spec.partition(':=')
    if not topic:
        msg = f'topic: expected TOPIC or TOPIC:=pkg/msg/Type, got {spec!r}'
        raise ToolError(msg)
    return topic, (check_type_name(type_name) if sep else None)


def parse_remap(spec: str) -> tuple[str, str]:
    """Split a topic remapping ``FROM:=TO`` into its two names."""
    source, sep, target = spec.partition(':=')
    if not sep or not source or not target:
        msg = f'--remap: expected FROM:=TO, got {spec!r}'
        raise ToolError(msg)
    return source, target


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split a command line into (tool arguments, ROS arguments).

    ROS arguments are those from ``--ros-args`` up to a ``--`` or the end (several
    sections allowed). Only they may reach ``rclpy.init``: rcl takes any bare
    ``FROM:=TO`` as a (deprecated) global remapping and would swallow our ``--remap`` and
    ``TOPIC:=pkg/msg/Type`` values.
    """
    tool: list[str] = []
    ros: list[str] = []
    in_ros = False
    for arg in argv:
        if arg == '--ros-args':
            in_ros = True
            ros.append(arg)
        elif in_ros and arg == '--':
            in_ros = False
        else:
            (ros if in_ros else tool).append(arg)
    return tool, ros


def init_context(args: Sequence[str] | None = None) -> Context:
    """Create and initialise a non-default rclpy context.

    rclpy installs no signal handlers for a non-default context, so the tools handle
    SIGINT / SIGTERM themselves (:class:`StopOnSignal`) and can finish cleanly (drain
    queues, close the bag) while the context is still valid.
    """
    context = Context()
    rclpy.init(args=list(args) if args is not None else None, context=context)
    return context


class StopOnSignal:
    """Context manager: SIGINT and SIGTERM set :attr:`event` instead of killing the tool.

    A second signal of the same kind raises :class:`KeyboardInterrupt` (the way out of
    a stuck tool). The previous handlers are restored on exit. Only works in the main
    thread; elsewhere it installs nothing and :attr:`event` can still be set by hand.
    """

    def __init__(self) -> None:
        """Create the stop event; handlers are installed by ``__enter__``."""
        self.event = threading.Event()
        self.signal_name: str | None = None
        self._previous: dict[int, Callable | int | None] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name
        self.event.set()

    def __enter__(self) -> 'StopOnSignal':
        """Install the handlers (main thread only)."""
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc_info: object) -> None:
        """Restore the previous handlers."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


def wait_until(condition: Callable[[], bool], timeout_s: float,
               stop: threading.Event | None = None, poll_s: float = _POLL_S) -> bool:
    """Poll ``condition`` until it holds, ``timeout_s`` passes or ``stop`` is set."""
    deadline = time.monotonic() + max(0.0, timeout_s)
    while True:
        if condition():
            return True
        if (stop is not None and stop.is_set()) or time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def wait_for_subscribers(publishers: Iterable[Publisher], count: int, timeout_s: float,
                         stop: threading.Event | None = None) -> bool:
    """Wait until every publisher has at least ``count`` matched subscriptions.

    Returns True when matched, False on timeout or stop. ``count <= 0`` returns at once.
    """
    publishers = list(publishers)
    if count <= 0 or not publishers:
        return True
    return wait_until(lambda: all(p.get_subscription_count() >= count for p in publishers),
                      timeout_s, stop)


def wait_for_topics(node: Node, topics: Iterable[str], timeout_s: float,
                    stop: threading.Event | None = None) -> dict[str, str]:
    """Wait until the topics appear in the ROS graph and return {topic: type name}.

    Topics that did not appear within ``timeout_s`` are missing from the result; a topic
    with more than one type gets its first one. The graph cache updates without spinning.
    """
    wanted = list(dict.fromkeys(topics))
    found: dict[str, str] = {}

    def all_found() -> bool:
        for name, types in node.get_topic_names_and_types():
            if name in wanted and types and name not in found:
                found[name] = types[0]
        return len(found) == len(wanted)

    wait_until(all_found, timeout_s, stop, poll_s=0.05)
    return found


def run_tool(prog: str, argv: Sequence[str] | None, parser, node_name: str,
             run: Callable[[Node, object, StopOnSignal], int],
             prepare: Callable[[object], object] | None = None,
             errors: tuple[type[BaseException], ...] = ()) -> int:
    """Run a command-line tool's node from start to clean shutdown; return its exit code.

    Splits ``--ros-args`` off ``argv``, parses the rest with ``parser``, turns the parsed
    arguments into options with ``prepare`` (a ``ToolError`` there exits 2 before ROS
    starts), creates the node in its own context and calls ``run(node, options, stopper)``
    with SIGINT/SIGTERM caught by ``stopper``. ``ToolError`` and ``errors`` exit 2,
    an interrupt 1; the node and context are always destroyed. For command-line processes:
    it leaves a 15 s stack-dump watchdog armed for the exit (see the ``finally``).
    """
    tool_args, ros_args = split_ros_args(sys.argv if argv is None else argv)
    parsed = parser.parse_args(tool_args[1:])
    try:
        options = parsed if prepare is None else prepare(parsed)
    except ToolError as err:
        print(f'{prog}: error: {err}', file=sys.stderr)
        return 2
    context = init_context(tool_args[:1] + ros_args)
    node = None
    try:
        with StopOnSignal() as stopper:
            node = Node(node_name, context=context)
            return run(node, options, stopper)
    except (ToolError, *errors) as err:
        print(f'{prog}: error: {err}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 1
    finally:
        # Diagnostics only: should the teardown or the interpreter's exit hang, every
        # thread's stack goes to stderr after 15 s (armed until exit).
        faulthandler.dump_traceback_later(15.0, exit=False)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
