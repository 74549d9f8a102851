"""``reach_replay``: play a rosbag2 bag (MCAP or SQLite3) into live ROS 2 topics.

Each message is published on its topic (after ``--remap``) at its recorded log time scaled
by ``--rate``; with ``--clock``, ``/clock`` (the bag's log times) goes out before each new log
time. The bag's CDR bytes are published as they are (serialized publish), after the first
message of each topic was deserialised with rclpy to check that the bytes fit the type.

QoS: publishers offer RELIABLE, KEEP_LAST :data:`TOOL_DEPTH`, so RELIABLE and BEST_EFFORT
subscriptions both connect; TRANSIENT_LOCAL on ``targets``, ``converged`` and ``models``,
VOLATILE elsewhere. ``/clock`` is RELIABLE, depth 100.

Timing: monotonic, absolute due times ``t0_wall + (t_bag - t_window_start) / rate`` (a stall
does not delay the next messages); more than 5 ms after due counts as late. Before playing,
waits (bounded) for ``--wait-for-subscribers`` matches on every data topic; at the end,
(bounded) for reliable acknowledgements. ``--loop`` replays the window, ``/clock`` jumping
back at each loop.
"""

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
import fnmatch
from pathlib import Path
import sys
import threading
import time
from typing import TextIO

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader, ReaderError

from msg_adapters import stamp_from_nanoseconds
from reach_ros.qos import CLOCK_QOS, CLOCK_TOPIC, CLOCK_TYPE, describe_qos, replay_qos_for_topic
from reach_tools.ros_common import (
    message_class, NS_PER_S, parse_remap, run_tool, StopOnSignal, ToolError, wait_for_subscribers,
)

LATE_THRESHOLD_S = 0.005
ACK_TIMEOUT_S = 5.0
NODE_NAME = 'reach_replay'


@dataclass(frozen=True)
class ReplayOptions:
    """What to play and how (the command line, validated; times in s of bag time).

    Attributes
    ----------
    bag : pathlib.Path
        Bag directory (or a single .mcap / .db3 file).
    rate : float
        Playback speed factor, > 0 (2.0 = twice as fast).
    loop, max_loops : bool, int
        Play the window again and again, at most ``max_loops`` times (0 = no limit).
    start_offset_s, duration_s : float, float or None
        Skip after the bag's first message; play at most this much (None = to the end).
    topics : tuple of str
        Bag topics (or fnmatch patterns) to play; empty = all.
    wait_for_subscribers, wait_timeout_s : int, float
        Matched subscriptions to wait for on every data topic; playing starts anyway after
        the timeout (wall s).
    remaps : tuple of (str, str)
        Bag topic -> published topic.
    progress_interval_s : float
        Wall time between progress lines (0 = none).

    """

    bag: Path
    rate: float = 1.0
    loop: bool = False
    max_loops: int = 0
    start_offset_s: float = 0.0
    duration_s: float | None = None
    topics: tuple[str, ...] = ()
    clock: bool = True
    wait_for_subscribers: int = 0
    wait_timeout_s: float = 10.0
    remaps: tuple[tuple[str, str], ...] = ()
    progress_interval_s: float = 1.0

    def __post_init__(self) -> None:
        """Check ranges; raise ToolError naming the option."""
        if not self.rate > 0.0:
            raise ToolError(f'--rate: expected > 0, got {self.rate!r}')
        if not self.start_offset_s >= 0.0:
            raise ToolError(f'--start-offset-s: expected >= 0, got {self.start_offset_s!r}')
        if self.duration_s is not None and not self.duration_s > 0.0:
            raise ToolError(f'--duration-s: expected > 0, got {self.duration_s!r}')
        if self.wait_for_subscribers < 0:
            raise ToolError('--wait-for-subscribers: expected >= 0, got '
                            f'{self.wait_for_subscribers}')
        if not self.wait_timeout_s >= 0.0:
            raise ToolError(f'--wait-timeout-s: expected >= 0, got {self.wait_timeout_s!r}')
        if self.max_loops < 0:
            raise ToolError(f'--max-loops: expected >= 0, got {self.max_loops}')


@dataclass
class ReplayStats:
    """What a replay did (times in s; ``wall_s`` and ``bag_s`` summed over loops).

    Attributes
    ----------
    counts : dict of str to int
        Messages published per (published) topic.
    wall_s, bag_s : float
        Wall time first to last message; bag time window start to last message played.
    late, max_late_s : int, float
        Messages sent more than :data:`LATE_THRESHOLD_S` after due; the largest lateness.
    matched, acked, stopped : bool
        Subscriber wait succeeded (True if none asked); reliable subscribers acknowledged
        everything at the end; stopped by a signal before the end.

    """

    counts: dict[str, int] = field(default_factory=dict)
    clock_messages: int = 0
    loops: int = 0
    wall_s: float = 0.0
    bag_s: float = 0.0
    late: int = 0
    max_late_s: float = 0.0
    matched: bool = True
    acked: bool = True
    stopped: bool = False

    @property
    def total(self) -> int:
        """Data messages published over all topics."""
        return sum(self.counts.values())

    @property
    def achieved_rate(self) -> float:
        """Bag time played over wall time (NaN when nothing was timed)."""
        return self.bag_s / self.wall_s if self.wall_s > 0.0 else float('nan')


def _select_topics(bag_topics: dict[str, str], wanted: Sequence[str]) -> list[str]:
    if not wanted:
        return sorted(bag_topics)
    selected: list[str] = []
    for pattern in wanted:
        matches = sorted(fnmatch.filter(bag_topics, pattern))
        if not matches:
            found = ', '.join(sorted(bag_topics)) or 'none'
            raise ToolError(f'--topics: {pattern!r} matches no topic of the bag; it has: '
                            f'{found}')
        selected.extend(m for m in matches if m not in selected)
    return selected


class BagReplayer:
    """Publish the messages of one bag on live topics (see the module docstring)."""

    def __init__(self, node: Node, options: ReplayOptions,
                 stop: threading.Event | None = None, out: TextIO = sys.stdout) -> None:
        """Open the bag, check the selection and types, create the publishers.

        ``node`` owns the publishers and need not be spun; setting ``stop`` (signal
        handlers do) stops playing; progress and the summary go to ``out``.

        Raises
        ------
        ToolError
            Missing or unreadable bag, no matching topic, a type not installed here, or
            a remapping of a topic that is not played.

        """
        self.node = node
        self.options = options
        self.stop = stop or threading.Event()
        self.out = out
        if not options.bag.exists():
            raise ToolError(f'{options.bag}: expected a rosbag2 bag (directory, .mcap or '
                            '.db3), not found')
        try:
            with Reader(options.bag) as reader:
                connections = list(reader.connections)
                self.bag_start_ns = int(reader.start_time) if reader.message_count else 0
                self.bag_end_ns = int(reader.end_time) if reader.message_count else 0
        except (ReaderError, OSError) as err:
            raise ToolError(f'{options.bag}: expected a readable rosbag2 bag: {err}') from err
        types: dict[str, str] = {}
        for connection in connections:
            previous = types.setdefault(connection.topic, connection.msgtype)
            if previous != connection.msgtype:
                raise ToolError(f'{options.bag}: topic {connection.topic} has two types, '
                                f'{previous} and {connection.msgtype}')
        self.topics = _select_topics(types, options.topics)
        self.connections = [c for c in connections if c.topic in self.topics]
        remaps = dict(options.remaps)
        unknown = sorted(set(remaps) - set(self.topics) - {CLOCK_TOPIC})
        if unknown:
            raise ToolError(f'--remap: {", ".join(unknown)} is not a played topic')
        self.output_topic = {t: remaps.get(t, t) for t in self.topics}
        self.classes = {t: message_class(types[t]) for t in self.topics}
        self.types = {t: types[t] for t in self.topics}
        self.publishers = {
            t: node.create_publisher(self.classes[t], self.output_topic[t],
                                     replay_qos_for_topic(self.output_topic[t]))
            for t in self.topics}
        self.clock_publisher = None
        self._clock_class = None
        clock_out = remaps.get(CLOCK_TOPIC, CLOCK_TOPIC)
        if options.clock and clock_out in self.output_topic.values():
            raise ToolError(f'the bag plays {clock_out} itself; pass --no-clock (or remap one '
                            'of the two)')
        if options.clock:
            self._clock_class = message_class(CLOCK_TYPE)
            self.clock_publisher = node.create_publisher(self._clock_class, clock_out, CLOCK_QOS)
        self.window_start_ns = self.bag_start_ns + round(options.start_offset_s * NS_PER_S)
        self.window_stop_ns = (None if options.duration_s is None
                               else self.window_start_ns + round(options.duration_s * NS_PER_S))
        self._checked: set[str] = set()

    def describe(self) -> str:
        """Return the lines that say what will be played."""
        lines = [f'replay: {self.options.bag}: {len(self.topics)} topics, bag time '
                 f'{self.bag_start_ns / NS_PER_S:.3f} .. {self.bag_end_ns / NS_PER_S:.3f} s, '
                 f'rate {self.options.rate:g}, clock {"on" if self.clock_publisher else "off"}']
        for topic in self.topics:
            target = self.output_topic[topic]
            arrow = f' -> {target}' if target != topic else ''
            lines.append(f'  {topic}{arrow} [{self.types[topic]}] '
                         f'{describe_qos(replay_qos_for_topic(target))}')
        return '\n'.join(lines)

    def _print(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def _check_bytes(self, topic: str, rawdata: bytes) -> None:
        try:
            deserialize_message(rawdata, self.classes[topic])
        except Exception as err:  # the C extension raises plain exceptions
            raise ToolError(f'{topic}: the first message does not deserialise as '
                            f'{self.types[topic]}: {err}') from err
        self._checked.add(topic)

    def _publish_clock(self, t_ns: int) -> None:
        self.clock_publisher.publish(self._clock_class(clock=stamp_from_nanoseconds(t_ns)))

    def wait_for_subscribers(self) -> bool:
        """Wait (bounded) for the requested subscriptions on every data topic."""
        count = self.options.wait_for_subscribers
        if count <= 0:
            return True
        self._print(f'replay: waiting up to {self.options.wait_timeout_s:g} s for {count} '
                    f'subscriber(s) on each of {len(self.publishers)} topics')
        matched = wait_for_subscribers(self.publishers.values(), count,
                                       self.options.wait_timeout_s, self.stop)
        if not matched and not self.stop.is_set():
            short = [self.output_topic[t] for t, p in self.publishers.items()
                     if p.get_subscription_count() < count]
            self._print(f'replay: warning: timeout, playing anyway; fewer than {count} '
                        f'subscriber(s) on {", ".join(short)}')
        return matched

    def _play_once(self, stats: ReplayStats) -> bool:
        """Play the window once; return False when stopped."""
        rate = self.options.rate
        interval_s = self.options.progress_interval_s
        wall0_ns = next_progress_ns = last_wall_ns = 0
        last_clock_ns = None
        last_t_ns = None
        with Reader(self.options.bag) as reader:
            connections = [c for c in reader.connections if c.topic in self.topics]
            for connection, t_ns, rawdata in reader.messages(
                    connections=connections, start=self.window_start_ns,
                    stop=self.window_stop_ns):
                if last_t_ns is None:
                    # Wall clock starts at the first message read: opening and seeking is not late.
                    wall0_ns = last_wall_ns = time.monotonic_ns()
                    next_progress_ns = wall0_ns + round(interval_s * NS_PER_S)
                due_ns = wall0_ns + round((t_ns - self.window_start_ns) / rate)
                delay_ns = due_ns - time.monotonic_ns()
                if delay_ns > 0 and self.stop.wait(delay_ns / NS_PER_S):
                    stats.stopped = True
                    break
                if self.stop.is_set():
                    stats.stopped = True
                    break
                topic = connection.topic
                if topic not in self._checked:
                    self._check_bytes(topic, rawdata)
                if self.clock_publisher is not None and t_ns != last_clock_ns:
                    self._publish_clock(t_ns)
                    stats.clock_messages += 1
                    last_clock_ns = t_ns
                self.publishers[topic].publish(rawdata)
                now_ns = time.monotonic_ns()
                late_s = (now_ns - due_ns) / NS_PER_S
                if late_s > LATE_THRESHOLD_S:
                    stats.late += 1
                stats.max_late_s = max(stats.max_late_s, late_s)
                out_topic = self.output_topic[topic]
                stats.counts[out_topic] = stats.counts.get(out_topic, 0) + 1
                last_t_ns, last_wall_ns = t_ns, now_ns
                if interval_s > 0 and now_ns >= next_progress_ns:
                    next_progress_ns = now_ns + round(interval_s * NS_PER_S)
                    self._print(f'replay: loop {stats.loops + 1}, {stats.total} messages, '
                                f'bag time {t_ns / NS_PER_S:.3f} s '
                                f'(+{(t_ns - self.window_start_ns) / NS_PER_S:.2f} s)')
        if last_t_ns is not None:
            stats.bag_s += (last_t_ns - self.window_start_ns) / NS_PER_S
            stats.wall_s += (last_wall_ns - wall0_ns) / NS_PER_S
        if not stats.stopped:
            stats.loops += 1
        return not stats.stopped

    def run(self) -> ReplayStats:
        """Wait for subscribers, play (looping if asked), wait for acknowledgements."""
        stats = ReplayStats(counts={self.output_topic[t]: 0 for t in self.topics})
        stats.matched = self.wait_for_subscribers()
        if self.stop.is_set():
            stats.stopped = True
            return stats
        while self._play_once(stats):
            if not self.options.loop or stats.loops == self.options.max_loops:
                break
            if self.window_stop_ns is not None and self.window_stop_ns <= self.window_start_ns:
                break
        deadline = Duration(nanoseconds=round(ACK_TIMEOUT_S * NS_PER_S))
        publishers = list(self.publishers.values())
        if self.clock_publisher is not None:
            publishers.append(self.clock_publisher)
        stats.acked = all([p.wait_for_all_acked(deadline) for p in publishers])
        return stats

    def summary(self, stats: ReplayStats) -> str:
        """Return the summary lines of a finished replay."""
        state = 'stopped by signal' if stats.stopped else 'done'
        lines = [
            f'replay: {state}: {stats.total} messages on {len(stats.counts)} topics, '
            f'{stats.clock_messages} /clock, {stats.loops} loop(s)',
            f'replay: bag time {stats.bag_s:.3f} s in {stats.wall_s:.3f} s wall: achieved rate '
            f'{stats.achieved_rate:.3f} (requested {self.options.rate:g}), late (> '
            f'{LATE_THRESHOLD_S * 1e3:g} ms) {stats.late}, max lateness '
            f'{stats.max_late_s * 1e3:.1f} ms',
        ]
        for topic, count in sorted(stats.counts.items()):
            lines.append(f'  {topic}: {count}')
        if not stats.acked:
            lines.append(f'replay: warning: not every message was acknowledged within '
                         f'{ACK_TIMEOUT_S:g} s')
        return '\n'.join(lines)


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_replay',
        description='Play a rosbag2 bag (MCAP or SQLite3) into live ROS 2 topics at the '
                    'recorded times scaled by --rate, with /clock. Publishers offer RELIABLE, '
                    'depth 1000 (TRANSIENT_LOCAL on targets/converged/models), so reliable '
                    'and best-effort subscribers connect. ROS arguments go after --ros-args.')
    parser.add_argument('bag', type=Path, help='bag directory, or a .mcap / .db3 file')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='playback speed factor, > 0 (default: 1.0)')
    parser.add_argument('--loop', action='store_true',
                        help='play again and again until stopped (/clock jumps back)')
    parser.add_argument('--max-loops', type=int, default=0, metavar='N',
                        help='with --loop: stop after N passes (default: 0 = no limit)')
    parser.add_argument('--start-offset-s', type=float, default=0.0, metavar='S',
                        help="skip S s of bag time after the bag's first message (default: 0)")
    parser.add_argument('--duration-s', type=float, default=None, metavar='S',
                        help='play at most S s of bag time after the offset (default: all)')
    parser.add_argument('--topics', nargs='+', default=[], metavar='T',
                        help='bag topics to play; fnmatch patterns allowed, e.g. '
                             "'/adl003/right/*' (default: all; give BAG before --topics)")
    parser.add_argument('--clock', action=argparse.BooleanOptionalAction, default=True,
                        help='publish /clock (rosgraph_msgs/Clock) with the bag times '
                             '(default: on)')
    parser.add_argument('--wait-for-subscribers', type=int, default=0, metavar='N',
                        help='before playing, wait until N subscriptions are matched on every '
                             'data topic (default: 0 = do not wait)')
    parser.add_argument('--wait-timeout-s', type=float, default=10.0, metavar='S',
                        help='longest wait for those subscribers; plays anyway after it '
                             '(default: 10)')
    parser.add_argument('--remap', nargs='+', action='extend', default=[], metavar='FROM:=TO',
                        help='publish bag topic FROM (or /clock) as TO (give BAG before '
                             '--remap)')
    parser.add_argument('--progress-interval-s', type=float, default=1.0, metavar='S',
                        help='wall time between progress lines (default: 1; 0 = none)')
    return parser


def options_from_args(namespace: argparse.Namespace) -> ReplayOptions:
    """Turn parsed arguments into validated options."""
    return ReplayOptions(
        bag=namespace.bag, rate=namespace.rate, loop=namespace.loop,
        max_loops=namespace.max_loops, start_offset_s=namespace.start_offset_s,
        duration_s=namespace.duration_s, topics=tuple(namespace.topics),
        clock=namespace.clock, wait_for_subscribers=namespace.wait_for_subscribers,
        wait_timeout_s=namespace.wait_timeout_s,
        remaps=tuple(parse_remap(r) for r in namespace.remap),
        progress_interval_s=namespace.progress_interval_s)


def _replay(node: Node, options: ReplayOptions, stopper: StopOnSignal) -> int:
    replayer = BagReplayer(node, options, stopper.event)
    print(replayer.describe(), flush=True)
    stats = replayer.run()
    print(replayer.summary(stats), flush=True)
    return 1 if stats.stopped else 0


def main(args: Sequence[str] | None = None) -> int:
    """Run the replay command; return the exit status (0 done, 1 stopped early, 2 error)."""
    return run_tool('reach_replay', args, build_parser(), NODE_NAME, _replay,
                    prepare=options_from_args)


if __name__ == '__main__':
    sys.exit(main())
