"""Hand-written CDR: serialized messages from templates, for the per-prediction outputs.

Building rclpy message objects costs more than the numbers in them, per pose of a Path
and per marker of a MarkerArray. The node therefore publishes serialized messages
(``Publisher.publish`` takes ``bytes``): the CDR bytes of a message of one shape are made
once by rclpy itself, with a distinct sentinel in every field that changes; later
messages copy those bytes and write the new values at the sentinels' offsets with numpy.
Only numbers change, so the byte layout (string lengths, sequence sizes, alignment) is
the template's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from msg_adapters.errors import MessageError
from msg_adapters.stamps import NS_PER_S


_DOUBLE_SENTINEL_BITS = 0x7FE1_2345_0000_0000
_INT_SENTINEL = 0x5A5A_0000


def double_sentinel(i: int) -> float:
    """Return the i-th sentinel double: a finite value no real field holds."""
    return float(np.array(_DOUBLE_SENTINEL_BITS + i, dtype=np.uint64).view(np.float64))


def int_sentinel(i: int) -> int:
    """Return the i-th sentinel of a 32-bit integer field (a stamp's sec or nanosec)."""
    return _INT_SENTINEL + i


class _SerializedTemplate:
    """CDR bytes of a message with the byte offsets of its sentinel doubles and ints."""

    def __init__(self, msg: object, n_doubles: int, n_ints: int) -> None:
        from rclpy.serialization import serialize_message
        data = serialize_message(msg)
        self.data = np.frombuffer(data, dtype=np.uint8)
        offsets = []
        for pattern in ([np.array(_DOUBLE_SENTINEL_BITS + i, dtype='<u8').tobytes()
                         for i in range(n_doubles)]
                        + [np.array(int_sentinel(i), dtype='<u4').tobytes()
                           for i in range(n_ints)]):
            offset = data.find(pattern)
            if offset < 0 or data.find(pattern, offset + 1) >= 0:
                raise MessageError('serialized template: a sentinel was not found exactly '
                                   'once (use the message builders instead)')
            offsets.append(offset)
        self.double_index = (np.asarray(offsets[:n_doubles], dtype=np.intp)[:, None]
                             + np.arange(8))
        self.int_index = (np.asarray(offsets[n_doubles:], dtype=np.intp)[:, None]
                          + np.arange(4))

    def fill(self, doubles: NDArray[np.float64], ints: NDArray[np.int64]) -> bytes:
        """Return the CDR bytes with the sentinels replaced by ``doubles`` and ``ints``."""
        out = self.data.copy()
        out[self.double_index] = np.ascontiguousarray(doubles, dtype='<f8').view(
            np.uint8).reshape(-1, 8)
        out[self.int_index] = np.ascontiguousarray(ints, dtype='<u4').view(
            np.uint8).reshape(-1, 4)
        return out.tobytes()


_TEMPLATES: dict[tuple, _SerializedTemplate] = {}
_MAX_TEMPLATES = 64


def serialized_template(key: tuple, build) -> _SerializedTemplate:
    """Return the template of a message shape ``key``, made once by ``build()``.

    ``build`` returns the message with sentinels in its changing fields, the number of
    sentinel doubles and the number of sentinel ints.
    """
    template = _TEMPLATES.get(key)
    if template is None:
        if len(_TEMPLATES) >= _MAX_TEMPLATES:   # bounded: shapes rarely change
            _TEMPLATES.clear()
        template = _TEMPLATES[key] = _SerializedTemplate(*build())
    return template


def stamp_ints(stamp_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """(sec, nanosec) pairs of stamps in ns, flattened."""
    secs, nanosecs = np.divmod(np.asarray(stamp_ns, dtype=np.int64), NS_PER_S)
    return np.stack([secs, nanosecs], axis=-1).reshape(-1)
