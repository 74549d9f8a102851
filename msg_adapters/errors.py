"""Error classes of the message adapters.

A node catches :class:`MessageError` alone to log, count and drop a bad message: every
decode error of the adapters (poses, point clouds, paths, JSON messages, bags) is
one of these (including errors of the pure cores' validators, which are re-raised as a
:class:`JsonMessageError` with the original chained). Encoding refuses bad arrays
(NaN, wrong shapes, non-PSD covariances) with the same classes, so a node never publishes
what it could not read back. Every class derives from :class:`ValueError`; messages state
what was expected and what was found.
"""


class MessageError(ValueError):
    """A ROS message, or the arrays to put into one, breaks the interface contract."""


class StampError(MessageError):
    """A time stamp is not finite, negative or outside ``builtin_interfaces/Time``."""


class PointCloudLayoutError(MessageError):
    """A ``prediction/distribution`` PointCloud2 has other fields, offsets or sizes."""


class JsonMessageError(MessageError):
    """A JSON message (``std_msgs/String``) is too large, malformed or of another schema."""


class SchemaVersionError(JsonMessageError):
    """A JSON message names its schema but a version this code does not read."""


class JsonSizeError(JsonMessageError):
    """A JSON message is larger than its schema's size limit (refused before parsing)."""


class UnknownKeysError(JsonMessageError):
    """A JSON object has keys its schema version does not define (a new key = a new version)."""


class BagError(ValueError):
    """A rosbag2 bag cannot be written or read as requested."""


class BagNotFoundError(BagError, FileNotFoundError):
    """A rosbag2 bag that should be read does not exist."""
