"""Hand-written CDR: serialized messages from templates, for the per-prediction outputs.

Building rclpy message objects costs more than the numbers in them, per pose of a Path
and per marker of a MarkerArray. The node therefore publishes serialized messages
(``Publisher.publish`` takes ``bytes``): the CDR bytes of a message of one shape are made
once by rclpy itself, with a distinct sentinel in every field that changes; later
messages copy those bytes and write the new values at the sentinels' offsets with numpy.
Only numbers change, so the byte layout (string lengths, sequence sizes, alignment) is
the template's.

The serializer leaves alignment padding uninitialised, so padding may hold bytes of an
earlier message, sentinels included. Each template therefore draws fresh random sentinels
(a pattern of an earlier template cannot match) and is rebuilt with new ones should a
pattern still be found more than once.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from msg_adapters.errors import MessageError
from msg_adapters.stamps import NS_PER_S


# Sentinel doubles: exponent 0x7FE (finite, about 1e308, no real field holds it), 20
# random bits, then the index; sentinel ints: 0x4 in the top bits, 17 random bits, then a
# 12-bit index (a stamp's sec or nanosec).
_DOUBLE_SENTINEL_BITS = 0x7FE0_0000_0000_0000
_INT_SENTINEL = 0x4000_0000
_MAX_INT_SENTINELS = 1 << 12
_ATTEMPTS = 5
_RNG = np.random.default_rng()
# The current template's sentinel bases (redrawn for every template).
_bases = [_DOUBLE_SENTINEL_BITS, _INT_SENTINEL]


def _draw_sentinel_bases() -> None:
    _bases[0] = _DOUBLE_SENTINEL_BITS | (int(_RNG.integers(1, 1 << 20)) << 32)
    _bases[1] = _INT_SENTINEL | (int(_RNG.integers(1, 1 << 17)) << 12)


def double_sentinel(i: int) -> float:
    """Return the i-th sentinel double of the template being built."""
    return float(np.array(_bases[0] + i, dtype=np.uint64).view(np.float64))


def int_sentinel(i: int) -> int:
    """Return the i-th sentinel of a 32-bit integer field of the template being built."""
    if not 0 <= i < _MAX_INT_SENTINELS:
        msg = f'serialized template: expected fewer than {_MAX_INT_SENTINELS} int fields'
        raise MessageError(msg)
    return _bases[1] + i


class _SerializedTemplate:
    """CDR bytes of a message with the byte offsets of its sentinel doubles and ints."""

    def __init__(self, msg: object, n_doubles: int, n_ints: int) -> None:
        from rclpy.serialization import serialize_message
        data = serialize_message(msg)
        self.data = np.frombuffer(data, dtype=np.uint8)
        offsets = []
        for pattern in ([np.array(_bases[0] + i, dtype='<u8').tobytes()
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
        for attempt in range(_ATTEMPTS):
            _draw_sentinel_bases()
            try:
                template = _SerializedTemplate(*build())
                break
            except MessageError:
                if attempt == _ATTEMPTS - 1:
                    raise
        _TEMPLATES[key] = template
    return template


def stamp_ints(stamp_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """(sec, nanosec) pairs of stamps in ns, flattened."""
    secs, nanosecs = np.divmod(np.asarray(stamp_ns, dtype=np.int64), NS_PER_S)
    return np.stack([secs, nanosecs], axis=-1).reshape(-1)
