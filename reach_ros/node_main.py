"""The one ``main()`` of both nodes: ``--help``, init, spin, and a clean stop on shutdown.

The Jazzy idiom (ros2/demos): ``rclpy.init(args=args)``, build the node, spin it, let a
Ctrl-C or an external shutdown end the spin, and always destroy the node and shut rclpy
down. ``-h`` / ``--help`` before any ``--ros-args`` prints the node's help and exits 0
before rclpy or the node exists, so it starts nothing and creates no file.
"""

import argparse
from collections.abc import Callable, Sequence
import sys

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node

#: The error of a failed rcl call (rclpy's C extension's; re-exported as
#: ``rclpy.action.server`` does).
RCLError = rclpy_implementation.RCLError

ROS_ARGS_HELP = '''\
ROS arguments follow --ros-args (all read once at start):
  --params-file FILE       a parameter file, e.g. config/{params_file}
  -p NAME:=VALUE           one parameter (ros2 param describe gives its unit and range)
  -r __ns:=/person/right   a namespace: every topic above is relative to it
  -r FROM:=TO              a topic remapping'''


def cut_off_by_shutdown(error: BaseException, context: Context) -> bool:
    """Return whether ``error`` is a callback's rcl call cut off by ``context``'s shutdown.

    rclpy's SIGINT handler shuts the context down from the signal; a callback that the
    executor had already started then fails in its next publish ("publisher's context is
    invalid", an :data:`RCLError`). That is the node stopping, not a failure of the node;
    any other error, or an RCLError while the context is still up, is one.
    """
    return isinstance(error, RCLError) and not context.ok()


def make_executor(kind: str = 'events', context: Context | None = None) -> Executor:
    """Return an ``'events'`` (``rclpy.experimental.EventsExecutor``) or ``'single'`` executor.

    The EventsExecutor is the faster. Spun in a second thread it deadlocked (rclpy 7.1.6,
    Fast DDS) when a publisher of the same process published to its node or when a
    subscription was added to its node while spinning; use ``'single'`` there.
    """
    if kind == 'events':
        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    msg = f"executor: expected 'events' or 'single', got {kind!r}"
    raise ValueError(msg)


def run_node(args: Sequence[str] | None, make_node: Callable[[], Node],
             spin: Callable[[Node], None] = rclpy.spin, *, prog: str, description: str,
             params_file: str) -> None:
    """Run a node from its command line ``args`` (``sys.argv`` when None) until shutdown.

    ``-h`` / ``--help`` before any ``--ros-args`` prints ``description`` and how to pass ROS
    arguments, and exits 0. Otherwise: init rclpy with ``args``, build the node, spin it.
    A Ctrl-C, an external shutdown, or a callback's rcl call cut off by the shutdown
    (:func:`cut_off_by_shutdown`) is a clean stop; any other error propagates.
    """
    argv = list(sys.argv if args is None else args)
    own = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawTextHelpFormatter,
        usage=f'{prog} [-h] [--ros-args ...]',
        epilog=ROS_ARGS_HELP.format(params_file=params_file)).parse_known_args(own)
    rclpy.init(args=argv)
    node = None
    try:
        node = make_node()
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError as err:
        if node is None or not cut_off_by_shutdown(err, node.context):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
