"""How a node tells a clean stop from a failure when rclpy's signal handler shuts it down."""

from rclpy.context import Context
from rclpy.impl.implementation_singleton import rclpy_implementation

#: The error of a failed rcl call (rclpy's C extension's; re-exported as
#: ``rclpy.action.server`` does).
RCLError = rclpy_implementation.RCLError


def cut_off_by_shutdown(error: BaseException, context: Context) -> bool:
    """Return whether ``error`` is a callback's rcl call cut off by ``context``'s shutdown.

    rclpy's SIGINT handler shuts the context down from the signal; a callback that the
    executor had already started then fails in its next publish ("publisher's context is
    invalid", an :data:`RCLError`). That is the node stopping, not a failure of the node;
    any other error, or an RCLError while the context is still up, is one.
    """
    return isinstance(error, RCLError) and not context.ok()
