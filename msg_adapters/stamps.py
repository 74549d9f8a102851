"""Time stamps: ``builtin_interfaces/Time`` <-> integer nanoseconds <-> float seconds.

Stamps are non-negative and fit ``Time.sec`` (int32): :data:`MAX_STAMP_NS`; anything else
raises :class:`~msg_adapters.errors.StampError`.
"""

from __future__ import annotations

import math

from builtin_interfaces.msg import Time
import numpy as np

from msg_adapters.errors import StampError

NS_PER_S = 1_000_000_000
# builtin_interfaces/Time.sec is int32; negative stamps are refused (rclpy.time.Time too).
MAX_STAMP_NS = 2**31 * NS_PER_S - 1


def stamp_from_nanoseconds(t_ns: int) -> Time:
    """Convert integer nanoseconds since the epoch to a ``builtin_interfaces/Time``.

    Parameters
    ----------
    t_ns : int
        Time, ns, in ``[0, 2**31 * 1e9)``.

    Returns
    -------
    builtin_interfaces.msg.Time
        ``sec`` and ``nanosec`` (``< 1e9``), exact.
    """
    if isinstance(t_ns, (bool, np.bool_)) or not isinstance(t_ns, (int, np.integer)):
        raise StampError(f'expected an integer number of ns, got {type(t_ns).__name__}')
    t_ns = int(t_ns)
    if not 0 <= t_ns <= MAX_STAMP_NS:
        raise StampError(f'expected a stamp in [0, {MAX_STAMP_NS}] ns, got {t_ns}')
    sec, nanosec = divmod(t_ns, NS_PER_S)
    return Time(sec=sec, nanosec=nanosec)


def nanoseconds_from_stamp(stamp: Time) -> int:
    """Convert a ``builtin_interfaces/Time`` to integer nanoseconds since the epoch (exact).

    Raises
    ------
    StampError
        If ``sec`` is negative or ``nanosec`` is not below 1e9.
    """
    sec, nanosec = int(stamp.sec), int(stamp.nanosec)
    if sec < 0:
        raise StampError(f'expected stamp.sec >= 0, got {sec}')
    if nanosec >= NS_PER_S:
        raise StampError(f'expected stamp.nanosec < {NS_PER_S}, got {nanosec}')
    return sec * NS_PER_S + nanosec


def nanoseconds_from_seconds(t_s: float) -> int:
    """Round float seconds to the nearest integer nanosecond, without float drift.

    The whole seconds are split off first (exact for any float), so the rounding error is
    at most 0.5 ns plus the representation error of ``t_s`` itself.
    """
    if isinstance(t_s, (bool, np.bool_)) or not isinstance(t_s, (int, float, np.number)):
        raise StampError(f'expected a number of seconds, got {type(t_s).__name__}')
    t_s = float(t_s)
    if not math.isfinite(t_s):
        raise StampError(f'expected a finite stamp in s, got {t_s}')
    whole = math.floor(t_s)
    return int(whole) * NS_PER_S + round((t_s - whole) * NS_PER_S)


def seconds_from_nanoseconds(t_ns: int) -> float:
    """Convert integer nanoseconds to the nearest float seconds (correctly rounded)."""
    return int(t_ns) / NS_PER_S


def stamp_from_seconds(t_s: float) -> Time:
    """Convert float seconds since the epoch to a ``builtin_interfaces/Time``.

    Parameters
    ----------
    t_s : float
        Time, s, finite, in ``[0, 2**31)``; rounded to the nearest ns.

    Returns
    -------
    builtin_interfaces.msg.Time
        The stamp; :func:`seconds_from_stamp` gives ``t_s`` back to 0.5 ns (exactly for
        epoch times, whose float spacing is coarser than 1 ns).
    """
    t_ns = nanoseconds_from_seconds(t_s)
    if not 0 <= t_ns <= MAX_STAMP_NS:
        raise StampError(f'expected a stamp in [0, 2**31) s, got {float(t_s)!r}')
    return stamp_from_nanoseconds(t_ns)


def seconds_from_stamp(stamp: Time) -> float:
    """Convert a ``builtin_interfaces/Time`` to float seconds (correctly rounded)."""
    return seconds_from_nanoseconds(nanoseconds_from_stamp(stamp))
