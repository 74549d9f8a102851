"""Conversions between rclpy message objects and numpy arrays (the live-topic side).

Stamps, ``geometry_msgs/PoseStamped`` samples, the fixed ``prediction/distribution``
``sensor_msgs/PointCloud2`` layout of ``architecture.md``, ``nav_msgs/Path`` with absolute
future stamps and ``visualization_msgs/MarkerArray`` (mean line strips and covariance
ellipsoids). Every function validates its input and raises a
:class:`~msg_adapters.errors.MessageError` subclass stating expected and actual values; no
function creates a node or needs an rclpy context. The readers also take the same message
types as rosbags deserialises them (from a bag, see :mod:`msg_adapters.bag_io`).

``prediction/distribution`` layout
----------------------------------
One point per (future step k, tracked point j), row-major by step then point, ``height``
1, ``width`` ``n_steps * n_points``, little-endian (``is_bigendian`` False),
``is_dense`` True. The fields, in this order, at naturally aligned offsets (each 8-byte
field on a multiple of 8, as a C struct would place them, so consumers can read the
doubles without unaligned access; bytes 5-7 are zero padding):

======  ========  ======  =====  ===================================================
name    datatype  offset  count  meaning
======  ========  ======  =====  ===================================================
t       FLOAT32   0       1      seconds after ``header.stamp`` of step k
point   UINT8     4       1      0 = shoulder, 1 = elbow, 2 = wrist
x       FLOAT64   8       1      predicted mean, m
y       FLOAT64   16      1
z       FLOAT64   24      1
cxx     FLOAT64   32      1      upper triangle of the 3x3 covariance, m^2
cxy     FLOAT64   40      1
cxz     FLOAT64   48      1
cyy     FLOAT64   56      1
cyz     FLOAT64   64      1
czz     FLOAT64   72      1
======  ========  ======  =====  ===================================================

``point_step`` = 80 bytes, ``row_step`` = ``80 * width``, ``len(data)`` = ``row_step``.
The reader accepts exactly this layout and nothing else. ``t`` is strictly increasing
over steps, >= 0 and the same for every point of a step; every step lists the same
tracked points in the same order; no field is NaN or Inf; covariances are symmetric
positive semi-definite (see :func:`check_covariances`).

Measured (``test_msg_adapters.py::test_distribution_conversion_speed`` prints it): a
100-step x 3-point cloud packs in about 0.26 ms and unpacks in about 0.22 ms (median of
200, 2-core dev machine at load 2.8; about a third of packing is building the 11 PointField
objects and the message). A 100-pose Path takes about 2.5 ms (rclpy message objects, about
20 us a pose), a MarkerArray of 3 line strips and 33 ellipsoids about 4 ms.
"""

from __future__ import annotations

import array
import functools
import math
import struct
from typing import Sequence

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
from nav_msgs.msg import Path
import numpy as np
from numpy.typing import ArrayLike, NDArray
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.errors import MessageError, PointCloudLayoutError, StampError

NS_PER_S = 1_000_000_000
# builtin_interfaces/Time.sec is int32; negative stamps are refused (rclpy.time.Time too).
MAX_STAMP_NS = 2**31 * NS_PER_S - 1

POINT_NAMES = ('shoulder', 'elbow', 'wrist')
DEFAULT_POINTS = (0, 1, 2)

_FLOAT_FIELDS = ('x', 'y', 'z', 'cxx', 'cxy', 'cxz', 'cyy', 'cyz', 'czz')
# (name, PointField datatype, offset in bytes, numpy little-endian format)
DISTRIBUTION_FIELDS = (
    ('t', PointField.FLOAT32, 0, '<f4'),
    ('point', PointField.UINT8, 4, 'u1'),
) + tuple((name, PointField.FLOAT64, 8 + 8 * i, '<f8') for i, name in enumerate(_FLOAT_FIELDS))
DISTRIBUTION_POINT_STEP = 80
DISTRIBUTION_DTYPE = np.dtype({
    'names': [f[0] for f in DISTRIBUTION_FIELDS],
    'formats': [f[3] for f in DISTRIBUTION_FIELDS],
    'offsets': [f[2] for f in DISTRIBUTION_FIELDS],
    'itemsize': DISTRIBUTION_POINT_STEP,
})
_DATATYPE_NAMES = {
    PointField.INT8: 'INT8', PointField.UINT8: 'UINT8', PointField.INT16: 'INT16',
    PointField.UINT16: 'UINT16', PointField.INT32: 'INT32', PointField.UINT32: 'UINT32',
    PointField.FLOAT32: 'FLOAT32', PointField.FLOAT64: 'FLOAT64',
}
# Upper-triangle index pairs in the order cxx, cxy, cxz, cyy, cyz, czz.
_UPPER_ROWS = np.array([0, 0, 0, 1, 1, 2])
_UPPER_COLS = np.array([0, 1, 2, 1, 2, 2])
_UPPER_FLAT = 3 * _UPPER_ROWS + _UPPER_COLS

# Covariance checks: symmetric to REL * trace + ABS, eigenvalues >= -(REL * trace + ABS).
COVARIANCE_REL_TOL = 1e-9
COVARIANCE_ABS_TOL_M2 = 1e-18

# chi-square quantile with 3 degrees of freedom at 0.95 (scipy.stats.chi2.ppf(0.95, 3)).
CHI2_3_95 = 7.814727903251178
MIN_ELLIPSOID_DIAMETER_M = 1e-4
_POINT_COLORS_RGB = ((0.12, 0.47, 0.71), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16))


# --------------------------------------------------------------------------- stamps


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


# --------------------------------------------------------------------------- validators


def check_frame_id(frame_id: str) -> str:
    """Validate a ``header.frame_id``: a non-empty string without whitespace; return it."""
    if not isinstance(frame_id, str):
        raise MessageError(f'expected frame_id to be a str, got {type(frame_id).__name__}')
    if not frame_id or frame_id != frame_id.strip() or any(c.isspace() for c in frame_id):
        raise MessageError(
            f'expected a non-empty frame_id without whitespace, got {frame_id!r}')
    return frame_id


def check_positions(positions_m: ArrayLike, name: str = 'positions_m') -> NDArray[np.float64]:
    """Validate finite positions of shape (n, 3), m; return them as float64.

    Raises
    ------
    MessageError
        On another shape, a non-numeric dtype, NaN or Inf.
    """
    pos = _float_array(positions_m, name)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise MessageError(f'expected {name} of shape (n, 3), got {pos.shape}')
    _check_finite(pos, name)
    return pos


def check_step_times(t_s: ArrayLike, n_steps: int | None = None, name: str = 't_s',
                     min_steps: int = 1) -> NDArray[np.float64]:
    """Validate prediction step times: shape (n_steps,), finite, >= 0, strictly increasing.

    Parameters
    ----------
    t_s : array_like, shape (n_steps,)
        Seconds after the header stamp.
    n_steps : int or None
        Required length; None takes any length of at least ``min_steps``.
    name : str
        Name used in error messages.
    min_steps : int
        Fewest steps accepted.

    Returns
    -------
    numpy.ndarray, shape (n_steps,), float64
    """
    t = _float_array(t_s, name)
    if t.ndim != 1 or (n_steps is not None and t.shape[0] != n_steps):
        expected = f'({n_steps},)' if n_steps is not None else '(n_steps,)'
        raise MessageError(f'expected {name} of shape {expected}, got {t.shape}')
    if t.shape[0] < min_steps:
        raise MessageError(f'expected at least {min_steps} step(s) in {name}, got {t.shape[0]}')
    _check_finite(t, name)
    if t.size and t[0] < 0.0:
        raise MessageError(f'expected {name} >= 0 (s after the stamp), got {t[0]!r}')
    _check_increasing(t, name)
    return t


def check_covariances(covariances_m2: ArrayLike,
                      name: str = 'covariances_m2') -> NDArray[np.float64]:
    """Validate 3x3 covariances: finite, symmetric, positive semi-definite.

    A matrix ``C`` passes if ``|C - C^T| <= tol`` element-wise and its smallest eigenvalue
    is ``>= -tol``, with ``tol = COVARIANCE_REL_TOL * trace(C) + COVARIANCE_ABS_TOL_M2``
    (round-off of a ProMP rollout passes; a sign error does not). The eigenvalue bound is
    checked without an eigen-decomposition (10x faster): ``C + tol I`` must have positive
    LDL^T pivots, which holds exactly when every eigenvalue of ``C`` is above ``-tol``.

    Parameters
    ----------
    covariances_m2 : array_like, shape (..., 3, 3)
        Covariances, m^2.
    name : str
        Name used in error messages.

    Returns
    -------
    numpy.ndarray, shape (..., 3, 3), float64
        The input as given (not symmetrised).
    """
    cov = _float_array(covariances_m2, name)
    if cov.ndim < 2 or cov.shape[-2:] != (3, 3):
        raise MessageError(f'expected {name} of shape (..., 3, 3), got {cov.shape}')
    _check_finite(cov, name)
    flat = cov.reshape(-1, 9)
    xx, xy, xz, yx, yy, yz, zx, zy, zz = flat.T
    tol = COVARIANCE_REL_TOL * np.abs(xx + yy + zz) + COVARIANCE_ABS_TOL_M2
    asym = np.maximum(np.maximum(np.abs(xy - yx), np.abs(xz - zx)), np.abs(yz - zy))
    bad = np.flatnonzero(asym > tol)
    if bad.size:
        index = _unravel(int(bad[0]), cov.shape[:-2])
        raise MessageError(
            f'expected symmetric {name} (|C - C^T| <= {COVARIANCE_REL_TOL:g} * trace), got '
            f'an asymmetry of {asym[bad[0]]:.3g} m^2 at {index}')
    _check_psd(xx, xy, xz, yy, yz, zz, tol, cov.shape[:-2], name)
    return cov


def _check_psd(xx, xy, xz, yy, yz, zz, tol, shape: tuple[int, ...], name: str) -> None:
    """Raise unless every symmetric matrix (given by its upper triangle) is PSD to ``tol``."""
    bad = _not_psd(xx, xy, xz, yy, yz, zz, tol)
    if bad.size:
        k = int(bad[0])
        matrix = np.array([[xx[k], xy[k], xz[k]], [xy[k], yy[k], yz[k]],
                           [xz[k], yz[k], zz[k]]])
        smallest = float(np.linalg.eigvalsh(matrix).min())
        raise MessageError(
            f'expected positive semi-definite {name} (eigenvalues >= -{tol[k]:.3g} m^2), got '
            f'a smallest eigenvalue of {smallest:.6g} m^2 at {_unravel(k, shape)}')


def _not_psd(xx, xy, xz, yy, yz, zz, tol) -> NDArray[np.intp]:
    """Return the indices of symmetric matrices (upper triangles) with an eigenvalue < -tol.

    ``C + tol I`` is positive definite exactly when every eigenvalue of ``C`` exceeds
    ``-tol``; it is tested by the pivots of its LDL^T factorisation (all positive), which
    unlike determinants stay accurate for (nearly) singular ``C`` as long as
    ``tol >> eps * trace(C)``.
    """
    d1 = xx + tol
    if d1.min() > 0.0:
        # The common case, every pivot positive, without np.errstate (10 us a message):
        # each pivot is tested before it divides.
        l21, l31 = xy / d1, xz / d1
        d2 = yy + tol - l21 * xy
        if d2.min() > 0.0:
            l32 = (yz - l31 * xy) / d2
            d3 = zz + tol - l31 * xz - l32 * l32 * d2
            if d3.min() > 0.0:
                return np.empty(0, dtype=np.intp)
    with np.errstate(divide='ignore', invalid='ignore'):
        l21, l31 = xy / d1, xz / d1
        d2 = yy + tol - l21 * xy
        l32 = (yz - l31 * xy) / d2
        d3 = zz + tol - l31 * xz - l32 * l32 * d2
        return np.flatnonzero(~((d1 > 0.0) & (d2 > 0.0) & (d3 > 0.0)))


def check_points(points: Sequence[int]) -> tuple[int, ...]:
    """Validate tracked-point ids: a non-empty sequence of distinct ids in {0, 1, 2}."""
    try:
        ids = tuple(points)
    except TypeError:
        raise MessageError(
            f'expected points as a sequence of ids in {{0, 1, 2}}, got {points!r}') from None
    if (not ids or len(set(ids)) != len(ids)
            or any(isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer))
                   or not 0 <= i < len(POINT_NAMES) for i in ids)):
        raise MessageError(
            'expected points as 1-3 distinct ids in {0, 1, 2} (0 = shoulder, 1 = elbow, '
            f'2 = wrist), got {points!r}')
    return tuple(int(i) for i in ids)


def check_distribution(t_s: ArrayLike, means_m: ArrayLike, covariances_m2: ArrayLike,
                       points: Sequence[int] = DEFAULT_POINTS
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                  NDArray[np.float64], tuple[int, ...]]:
    """Validate a predicted distribution; return ``(t_s, means_m, covariances_m2, points)``.

    Parameters
    ----------
    t_s : array_like, shape (n_steps,)
        Seconds after the stamp, >= 0, strictly increasing (also after rounding to
        float32, the type of the cloud's ``t`` field).
    means_m : array_like, shape (n_steps, n_points, 3) or (n_steps, n_points * 3)
        Predicted means, m; the second form is :meth:`ProMP.rollout`'s, reshaped here.
    covariances_m2 : array_like, shape (n_steps, n_points, 3, 3)
        Predicted covariance blocks, m^2 (see :func:`check_covariances`).
    points : sequence of int, length n_points
        Tracked point ids (0 = shoulder, 1 = elbow, 2 = wrist).

    Returns
    -------
    tuple
        ``t_s`` (n_steps,), ``means_m`` (n_steps, n_points, 3), ``covariances_m2``
        (n_steps, n_points, 3, 3) as float64 and ``points`` as a tuple of int.
    """
    ids = check_points(points)
    t = check_step_times(t_s)
    means, cov = _check_means_and_covariances(means_m, covariances_m2, len(ids), t.shape[0])
    return t, means, cov, ids


def _check_means_and_covariances(means_m: ArrayLike, covariances_m2: ArrayLike, n_points: int,
                                 n_steps: int | None = None
                                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Validate means (n_steps, n_points, 3) or (n_steps, n_points * 3) and covariances."""
    means = _float_array(means_m, 'means_m')
    if means.ndim == 2 and means.shape[1] == n_points * 3:
        means = means.reshape(means.shape[0], n_points, 3)
    steps = 'n_steps' if n_steps is None else n_steps
    if (means.ndim != 3 or means.shape[1:] != (n_points, 3) or means.shape[0] < 1
            or (n_steps is not None and means.shape[0] != n_steps)):
        raise MessageError(
            f'expected means_m of shape ({steps}, {n_points}, 3) (n_steps, n_points, 3), '
            f'got {means.shape}')
    _check_finite(means, 'means_m')
    cov = _float_array(covariances_m2, 'covariances_m2')
    if cov.shape != (means.shape[0], n_points, 3, 3):
        raise MessageError(
            f'expected covariances_m2 of shape ({means.shape[0]}, {n_points}, 3, 3), got '
            f'{cov.shape}')
    check_covariances(cov)
    return means, cov


# --------------------------------------------------------------------------- poses


def position_from_pose_stamped(msg: PoseStamped) -> tuple[float, NDArray[np.float64], str]:
    """Read one position sample from a ``geometry_msgs/PoseStamped``.

    Returns
    -------
    t_s : float
        Header stamp, s.
    position_m : numpy.ndarray, shape (3,), float64
        Position, m.
    frame_id : str
        Header frame id.

    Raises
    ------
    MessageError
        On another message type, an empty frame id, a bad stamp or a non-finite position.
    """
    _check_message_type(msg, PoseStamped, 'geometry_msgs/msg/PoseStamped')
    frame_id = check_frame_id(msg.header.frame_id)
    t_s = seconds_from_stamp(msg.header.stamp)
    p = msg.pose.position
    position = np.array([p.x, p.y, p.z], dtype=np.float64)
    _check_finite(position, 'pose.position')
    return t_s, position, frame_id


# CDR (XCDR1, little endian) of geometry_msgs/PoseStamped: a 4-byte encapsulation header,
# then header.stamp (int32 sec, uint32 nanosec), header.frame_id (uint32 length with the
# NUL, the bytes), padding to 8 (counted from the end of the encapsulation header), then
# pose.position x, y, z and pose.orientation x, y, z, w (doubles).
_CDR_LE = b'\x00\x01'
_POSE_HEAD = struct.Struct('<iII')
_POSE_POSITION = struct.Struct('<3d')


def pose_sample_from_serialized(data: bytes) -> tuple[int, NDArray[np.float64], str]:
    """Read one position sample from a SERIALIZED ``geometry_msgs/PoseStamped``.

    What :func:`position_from_pose_stamped` reads, with the same checks, straight from the
    CDR bytes a raw subscription hands over (``create_subscription(..., raw=True)``):
    building the rclpy message object costs more than the rest of the sample's path.

    Returns
    -------
    stamp_ns : int
        Header stamp, ns.
    position_m : numpy.ndarray, shape (3,), float64
        Position, m.
    frame_id : str
        Header frame id.

    Raises
    ------
    MessageError
        Not little-endian CDR of a PoseStamped (truncated, bad string), an empty frame id,
        a bad stamp (:class:`StampError`) or a non-finite position.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(f'expected serialized bytes, got {type(data).__name__}')
    if len(data) < 16 + 56 or bytes(data[:2]) != _CDR_LE:
        raise MessageError(f'expected a little-endian CDR PoseStamped, got {len(data)} bytes '
                           f'starting {bytes(data[:4])!r}')
    sec, nanosec, length = _POSE_HEAD.unpack_from(data, 4)
    end = 16 + length
    body = 4 + -(-(end - 4) // 8) * 8
    if length < 1 or body + 56 > len(data) or data[end - 1] != 0:
        raise MessageError(f'expected a PoseStamped, got {len(data)} bytes with a frame id '
                           f'of {length} bytes')
    try:
        frame_id = bytes(data[16:end - 1]).decode('utf-8')
    except UnicodeDecodeError as err:
        raise MessageError(f'expected a UTF-8 frame_id, got {err}') from err
    check_frame_id(frame_id)
    if sec < 0:
        raise StampError(f'expected stamp.sec >= 0, got {sec}')
    if nanosec >= NS_PER_S:
        raise StampError(f'expected stamp.nanosec < {NS_PER_S}, got {nanosec}')
    position = np.array(_POSE_POSITION.unpack_from(data, body), dtype=np.float64)
    _check_finite(position, 'pose.position')
    return sec * NS_PER_S + nanosec, position, frame_id


def pose_stamped_from_position(t_s: float, position_m: ArrayLike, frame_id: str) -> PoseStamped:
    """Build a ``geometry_msgs/PoseStamped`` at a position with identity orientation.

    Parameters
    ----------
    t_s : float
        Header stamp, s.
    position_m : array_like, shape (3,)
        Position, m.
    frame_id : str
        Header frame id.
    """
    position = _float_array(position_m, 'position_m')
    if position.shape != (3,):
        raise MessageError(f'expected position_m of shape (3,), got {position.shape}')
    _check_finite(position, 'position_m')
    header = Header(stamp=stamp_from_seconds(t_s), frame_id=check_frame_id(frame_id))
    return PoseStamped(header=header, pose=_pose(position))


def _pose(position: NDArray[np.float64]) -> Pose:
    """Return a Pose at ``position`` (3,) with identity orientation."""
    return Pose(position=Point(x=float(position[0]), y=float(position[1]),
                               z=float(position[2])),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


# --------------------------------------------------------------------------- PointCloud2


def point_cloud_from_distribution(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                  means_m: ArrayLike, covariances_m2: ArrayLike,
                                  points: Sequence[int] = DEFAULT_POINTS) -> PointCloud2:
    """Pack a predicted distribution into the ``prediction/distribution`` PointCloud2.

    The layout is the module docstring's (point_step 80, little-endian, dense).

    Parameters
    ----------
    stamp_s : float
        Acquisition time of the newest observation used, s (``header.stamp``).
    frame_id : str
        World frame (``header.frame_id``).
    t_s : array_like, shape (n_steps,)
        Seconds after ``stamp_s`` of each step, >= 0, strictly increasing as float32.
    means_m : array_like, shape (n_steps, n_points, 3) or (n_steps, n_points * 3)
        Predicted means, m.
    covariances_m2 : array_like, shape (n_steps, n_points, 3, 3)
        Predicted covariance blocks, m^2, symmetric PSD.
    points : sequence of int, length n_points
        Tracked point ids (0 = shoulder, 1 = elbow, 2 = wrist), in the order of axis 1.

    Returns
    -------
    sensor_msgs.msg.PointCloud2
        ``width = n_steps * n_points``.

    Raises
    ------
    MessageError
        On NaN or Inf, wrong shapes, ``t`` not increasing, non-symmetric or non-PSD
        covariances, bad points, stamp or frame id. Nothing invalid is ever packed.
    """
    t_ns, frame_id, records = _distribution_records(stamp_s, frame_id, t_s, means_m,
                                                    covariances_m2, points)
    header = Header(stamp=stamp_from_nanoseconds(t_ns), frame_id=frame_id)
    width = records.shape[0]
    data = array.array('B')
    data.frombytes(records.tobytes())
    msg = PointCloud2(
        header=header, height=1, width=width, fields=_distribution_fields(),
        is_bigendian=False, point_step=DISTRIBUTION_POINT_STEP,
        row_step=DISTRIBUTION_POINT_STEP * width, is_dense=True)
    msg.data = data
    return msg


def _distribution_fields() -> list[PointField]:
    return [PointField(name=name, offset=offset, datatype=datatype, count=1)
            for name, datatype, offset, _ in DISTRIBUTION_FIELDS]


def _distribution_records(stamp_s: float, frame_id: str, t_s: ArrayLike, means_m: ArrayLike,
                          covariances_m2: ArrayLike, points: Sequence[int]
                          ) -> tuple[int, str, NDArray[np.float64]]:
    """Check a distribution; return its stamp (ns), frame id and records, (width, 10) f8.

    (The stamp as an integer, not a ``Header``: building message objects costs more than
    the checks on the serialized path, which needs only the numbers.)
    """
    t_ns = nanoseconds_from_seconds(stamp_s)
    if not 0 <= t_ns <= MAX_STAMP_NS:
        raise StampError(f'expected a stamp in [0, 2**31) s, got {float(stamp_s)!r}')
    frame_id = check_frame_id(frame_id)
    t, means, cov, ids = check_distribution(t_s, means_m, covariances_m2, points)
    t32 = t.astype(np.float32)
    _check_increasing(t32, 't_s (as float32)')
    n_steps, n_points = means.shape[:2]
    width = n_steps * n_points
    # x .. czz are nine consecutive doubles at bytes 8-79: fill them as columns 1-9 of a
    # (width, 10) float64 array, then t and point through the structured view of it.
    records = np.zeros((width, DISTRIBUTION_POINT_STEP // 8), dtype='<f8')
    records[:, 1:4] = means.reshape(width, 3)
    records[:, 4:] = cov.reshape(width, 9)[:, _UPPER_FLAT]
    cloud = records.view(DISTRIBUTION_DTYPE)[:, 0]
    cloud['t'] = np.repeat(t32, n_points)
    cloud['point'] = _point_column(ids, n_steps)
    return t_ns, frame_id, records


@functools.lru_cache(maxsize=64)
def _point_column(ids: tuple[int, ...], n_steps: int) -> NDArray[np.uint8]:
    """Return the records' point ids, ``ids`` repeated for every step (read-only, cached)."""
    column = np.tile(np.asarray(ids, dtype=np.uint8), n_steps)
    column.flags.writeable = False
    return column


def serialized_point_cloud_from_distribution(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                             means_m: ArrayLike, covariances_m2: ArrayLike,
                                             points: Sequence[int] = DEFAULT_POINTS) -> bytes:
    """Return the serialized PointCloud2 that :func:`point_cloud_from_distribution` builds.

    Same parameters, checks and errors; for ``Publisher.publish`` (the message object's
    ten ``PointField`` and its data array cost more than the numbers). The CDR bytes come
    from a template per frame id and width: the stamp and the data block are written in.
    """
    t_ns, frame_id, records = _distribution_records(stamp_s, frame_id, t_s, means_m,
                                                    covariances_m2, points)
    width = records.shape[0]

    def build():
        msg = PointCloud2(
            header=Header(frame_id=frame_id,
                          stamp=Time(sec=_int_sentinel(0), nanosec=_int_sentinel(1))),
            height=1, width=width, fields=_distribution_fields(), is_bigendian=False,
            point_step=DISTRIBUTION_POINT_STEP, row_step=DISTRIBUTION_POINT_STEP * width,
            is_dense=True)
        # The first record's x marks where the data block starts (8 bytes into it).
        marker = np.zeros((width, DISTRIBUTION_POINT_STEP // 8), dtype='<f8')
        marker[0, 1] = _double_sentinel(0)
        data = array.array('B')
        data.frombytes(marker.tobytes())
        msg.data = data
        return msg, 1, 2

    template = _template(('cloud', frame_id, width), build)
    start = int(template.double_index[0, 0]) - 8
    out = template.data.copy()
    out[template.int_index] = np.array(divmod(t_ns, NS_PER_S),
                                       dtype='<u4').view(np.uint8).reshape(-1, 4)
    out[start:start + records.nbytes] = records.view(np.uint8).reshape(-1)
    return out.tobytes()


def check_distribution_layout(msg: PointCloud2) -> None:
    """Validate a PointCloud2's fields, types, offsets and sizes against the fixed layout.

    Raises
    ------
    PointCloudLayoutError
        Naming the first field or size that differs from the module docstring's table.
    """
    _check_message_type(msg, PointCloud2, 'sensor_msgs/msg/PointCloud2', PointCloudLayoutError)
    expected = [name for name, *_ in DISTRIBUTION_FIELDS]
    actual = [f.name for f in msg.fields]
    if actual != expected:
        raise PointCloudLayoutError(
            f'expected fields {expected} in this order, got {actual}')
    for field, (name, datatype, offset, _) in zip(msg.fields, DISTRIBUTION_FIELDS):
        if field.datatype != datatype:
            raise PointCloudLayoutError(
                f'expected field {name!r} of datatype {_DATATYPE_NAMES[datatype]}, got '
                f'{_DATATYPE_NAMES.get(field.datatype, field.datatype)}')
        if field.offset != offset:
            raise PointCloudLayoutError(
                f'expected field {name!r} at offset {offset}, got {field.offset}')
        if field.count != 1:
            raise PointCloudLayoutError(
                f'expected field {name!r} with count 1, got {field.count}')
    if msg.is_bigendian:
        raise PointCloudLayoutError('expected is_bigendian False (little-endian), got True')
    if msg.point_step != DISTRIBUTION_POINT_STEP:
        raise PointCloudLayoutError(
            f'expected point_step {DISTRIBUTION_POINT_STEP}, got {msg.point_step}')
    if msg.height != 1:
        raise PointCloudLayoutError(f'expected height 1, got {msg.height}')
    if msg.width < 1:
        raise PointCloudLayoutError(f'expected width >= 1, got {msg.width}')
    if msg.row_step != DISTRIBUTION_POINT_STEP * msg.width:
        raise PointCloudLayoutError(
            f'expected row_step {DISTRIBUTION_POINT_STEP * msg.width} (point_step * width), '
            f'got {msg.row_step}')
    if len(msg.data) != msg.row_step * msg.height:
        raise PointCloudLayoutError(
            f'expected {msg.row_step * msg.height} data bytes (row_step * height), got '
            f'{len(msg.data)}')
    if not msg.is_dense:
        raise PointCloudLayoutError('expected is_dense True, got False')


def distribution_from_point_cloud(msg: PointCloud2) -> tuple[
        float, str, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
        tuple[int, ...]]:
    """Unpack a ``prediction/distribution`` PointCloud2 (inverse of the packer).

    Parameters
    ----------
    msg : sensor_msgs.msg.PointCloud2
        A cloud in exactly the module docstring's layout.

    Returns
    -------
    stamp_s : float
        ``header.stamp``, s.
    frame_id : str
        ``header.frame_id``.
    t_s : numpy.ndarray, shape (n_steps,), float64
        Step times after the stamp, s (the float32 values, widened).
    means_m : numpy.ndarray, shape (n_steps, n_points, 3), float64
        Means, m.
    covariances_m2 : numpy.ndarray, shape (n_steps, n_points, 3, 3), float64
        Full symmetric covariances rebuilt from the upper triangles, m^2.
    points : tuple of int, length n_points
        Tracked point ids in the order of axis 1.

    Raises
    ------
    MessageError
        :class:`PointCloudLayoutError` on another layout; :class:`MessageError` on values
        that break the contract (NaN, ``t`` not increasing or not constant within a step,
        points differing between steps, non-PSD covariances).
    """
    check_distribution_layout(msg)
    frame_id = check_frame_id(msg.header.frame_id)
    stamp_s = seconds_from_stamp(msg.header.stamp)
    cloud = np.frombuffer(msg.data, dtype=DISTRIBUTION_DTYPE, count=msg.width)
    t_all = cloud['t'].astype(np.float64)
    if not np.all(np.isfinite(t_all)):
        raise MessageError('expected finite t in every point, got NaN or Inf')
    # The first step ends where its first point id comes round again.
    point_ids = cloud['point']
    repeats = np.flatnonzero(point_ids[1:] == point_ids[0])
    width = msg.width
    n_points = int(repeats[0]) + 1 if repeats.size else width
    if n_points > len(POINT_NAMES):
        raise MessageError(
            f'expected 1-{len(POINT_NAMES)} distinct point ids per step, got '
            f'{point_ids[:n_points].tolist()[:8]} in the first step')
    if width % n_points:
        raise MessageError(
            f'expected width a multiple of the {n_points} point(s) of the first step, got '
            f'{width}')
    n_steps = width // n_points
    ids = point_ids.reshape(n_steps, n_points)
    points = check_points(ids[0].tolist())
    if not np.all(ids == ids[0]):
        step = int(np.flatnonzero(np.any(ids != ids[0], axis=1))[0])
        raise MessageError(
            f'expected every step to list points {list(points)}, got {ids[step].tolist()} at '
            f'step {step}')
    t_steps = t_all.reshape(n_steps, n_points)
    if not np.all(t_steps == t_steps[:, :1]):
        step = int(np.flatnonzero(np.any(t_steps != t_steps[:, :1], axis=1))[0])
        raise MessageError(
            f'expected one t per step (row-major by step then point), got '
            f'{t_steps[step].tolist()} at step {step}')
    t = check_step_times(np.ascontiguousarray(t_steps[:, 0]), name='t')
    # x .. czz: nine consecutive doubles at bytes 8-79 (layout checked above).
    values = np.frombuffer(msg.data, dtype='<f8').reshape(width, -1)[:, 1:]
    if not np.all(np.isfinite(values)):
        row, column = np.argwhere(~np.isfinite(values))[0]
        raise MessageError(
            f'expected finite values, got {values[row, column]} in field '
            f'{_FLOAT_FIELDS[column]!r} of point {row}')
    means = np.ascontiguousarray(values[:, :3]).reshape(n_steps, n_points, 3)
    upper = values[:, 3:].T
    xx, xy, xz, yy, yz, zz = upper
    tol = COVARIANCE_REL_TOL * np.abs(xx + yy + zz) + COVARIANCE_ABS_TOL_M2
    _check_psd(xx, xy, xz, yy, yz, zz, tol, (n_steps, n_points), 'covariances')
    cov = np.empty((width, 9), dtype=np.float64)
    cov[:, _UPPER_FLAT] = values[:, 3:]
    cov[:, 3 * _UPPER_COLS + _UPPER_ROWS] = values[:, 3:]
    return stamp_s, frame_id, t, means, cov.reshape(n_steps, n_points, 3, 3), points


# --------------------------------------------------------------------------- Path


def _path_inputs(stamp_s: float, frame_id: str, t_s: ArrayLike, positions_m: ArrayLike
                 ) -> tuple[str, int, NDArray[np.float64], NDArray[np.int64]]:
    """Check the path arguments; return frame id, header stamp, positions, pose stamps (ns)."""
    frame_id = check_frame_id(frame_id)
    stamp_ns = nanoseconds_from_stamp(stamp_from_seconds(stamp_s))
    t = check_step_times(t_s, min_steps=0)
    positions = check_positions(positions_m)
    if positions.shape[0] != t.shape[0]:
        raise MessageError(
            f'expected positions_m of shape ({t.shape[0]}, 3) (one per t_s), got '
            f'{positions.shape}')
    pose_ns = stamp_ns + np.round(t * NS_PER_S).astype(np.int64)
    if pose_ns.size and int(pose_ns[-1]) > MAX_STAMP_NS:
        raise StampError(f'expected pose stamps below 2**31 s, got {int(pose_ns[-1])} ns')
    return frame_id, stamp_ns, positions, pose_ns


def path_from_trajectory(stamp_s: float, frame_id: str, t_s: ArrayLike,
                         positions_m: ArrayLike) -> Path:
    """Build a ``nav_msgs/Path`` of a predicted mean with absolute future stamps.

    Parameters
    ----------
    stamp_s : float
        ``header.stamp`` (time of the newest observation used), s.
    frame_id : str
        World frame, for the path and every pose.
    t_s : array_like, shape (n,)
        Seconds after ``stamp_s``, >= 0, strictly increasing; pose k is stamped
        ``stamp_s + t_s[k]`` (added in integer ns).
    positions_m : array_like, shape (n, 3)
        Positions, m; orientations are identity. ``n = 0`` gives an empty path.
    """
    frame_id, _, positions, pose_ns = _path_inputs(stamp_s, frame_id, t_s, positions_m)
    header = Header(stamp=stamp_from_seconds(stamp_s), frame_id=frame_id)
    poses = []
    # Filling default-constructed messages costs half of building them from keyword
    # sub-messages (about 20 us a pose on the dev machine).
    secs, nanosecs = np.divmod(pose_ns, NS_PER_S)
    for sec, nanosec, (x, y, z) in zip(secs.tolist(), nanosecs.tolist(), positions.tolist()):
        pose = PoseStamped()
        pose.header.frame_id = frame_id
        pose.header.stamp.sec, pose.header.stamp.nanosec = sec, nanosec
        point = pose.pose.position
        point.x, point.y, point.z = x, y, z
        pose.pose.orientation.w = 1.0
        poses.append(pose)
    return Path(header=header, poses=poses)


def trajectory_from_path(msg: Path) -> tuple[float, str, NDArray[np.float64],
                                             NDArray[np.float64]]:
    """Read a ``nav_msgs/Path`` with absolute pose stamps (inverse of the builder).

    Returns
    -------
    stamp_s : float
        ``header.stamp``, s.
    frame_id : str
        ``header.frame_id``.
    t_s : numpy.ndarray, shape (n,), float64
        Pose stamps minus the header stamp (in integer ns, then s).
    positions_m : numpy.ndarray, shape (n, 3), float64
        Positions, m.

    Raises
    ------
    MessageError
        On a pose in another frame (an empty pose frame id means the path's), stamps
        before the header stamp or not increasing, or non-finite positions.
    """
    _check_message_type(msg, Path, 'nav_msgs/msg/Path')
    frame_id = check_frame_id(msg.header.frame_id)
    stamp_ns = nanoseconds_from_stamp(msg.header.stamp)
    n = len(msg.poses)
    offsets_ns = np.empty(n, dtype=np.int64)
    positions = np.empty((n, 3), dtype=np.float64)
    for k, pose in enumerate(msg.poses):
        if pose.header.frame_id not in ('', frame_id):
            raise MessageError(
                f'expected every pose in frame {frame_id!r}, got {pose.header.frame_id!r} at '
                f'pose {k}')
        offsets_ns[k] = nanoseconds_from_stamp(pose.header.stamp) - stamp_ns
        p = pose.pose.position
        positions[k] = (p.x, p.y, p.z)
    t = check_step_times(offsets_ns / NS_PER_S, name='pose stamps - header stamp (s)',
                         min_steps=0)
    _check_finite(positions, 'pose positions')
    return seconds_from_nanoseconds(stamp_ns), frame_id, t, positions


# --------------------------------------------------------------------------- markers


def chi2_3_quantile(probability: float) -> float:
    """Return the quantile of the chi-square distribution with 3 degrees of freedom.

    Solves ``F(x) = erf(sqrt(x / 2)) - sqrt(2 x / pi) exp(-x / 2) = probability`` by
    bisection (to 1e-12 relative), so no scipy is needed; ``chi2_3_quantile(0.95)`` is
    :data:`CHI2_3_95`.
    """
    p = float(probability)
    if not 0.0 < p < 1.0:
        raise MessageError(f'expected a probability in (0, 1), got {probability!r}')

    def cdf(x: float) -> float:
        return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)

    low, high = 0.0, 1.0
    while cdf(high) < p:
        high *= 2.0
    while high - low > 1e-12 * high:
        mid = 0.5 * (low + high)
        low, high = (mid, high) if cdf(mid) < p else (low, mid)
    return 0.5 * (low + high)


def quaternion_from_rotation_matrix(rotation: ArrayLike) -> NDArray[np.float64]:
    """Convert a proper rotation matrix to a unit quaternion ``(x, y, z, w)``, ``w >= 0``.

    Uses the largest of the four squared components to divide by (numerically stable for
    every rotation).

    Parameters
    ----------
    rotation : array_like, shape (3, 3)
        Orthonormal with determinant +1; its columns are the rotated x, y, z axes.
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise MessageError(f'expected a rotation of shape (3, 3), got {r.shape}')
    squares = np.array([1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1.0 - r[0, 0] + r[1, 1] - r[2, 2],
                        1.0 - r[0, 0] - r[1, 1] + r[2, 2], 1.0 + r[0, 0] + r[1, 1] + r[2, 2]])
    largest = int(np.argmax(squares))
    s = 2.0 * math.sqrt(max(squares[largest], 0.0))  # 4 * |component|
    if largest == 0:
        q = (s / 4.0, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
    elif largest == 1:
        q = ((r[0, 1] + r[1, 0]) / s, s / 4.0, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
    elif largest == 2:
        q = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4.0, (r[1, 0] - r[0, 1]) / s)
    else:
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4.0)
    quat = np.array(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0.0 else quat


def ellipsoid_from_covariance(covariance_m2: ArrayLike, probability: float = 0.95
                              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return the diameters and orientation of a covariance's confidence ellipsoid.

    The ellipsoid ``{x : x^T C^-1 x <= chi2_3(p)}`` has semi-axes
    ``sqrt(chi2_3(p) * lambda_i)`` along the eigenvectors of ``C``. A SPHERE marker's
    scale is its diameter, hence ``2 * sqrt(chi2_3(p) * lambda_i)`` (at p = 0.95,
    chi2_3 = 7.8147: 2 * 2.796 standard deviations), floored at
    :data:`MIN_ELLIPSOID_DIAMETER_M` so a degenerate axis still renders.

    Parameters
    ----------
    covariance_m2 : array_like, shape (3, 3)
        Symmetric PSD covariance, m^2.
    probability : float
        Probability mass inside the ellipsoid.

    Returns
    -------
    diameters_m : numpy.ndarray, shape (3,)
        Along the marker's local x, y, z axes (ascending eigenvalues).
    quaternion_xyzw : numpy.ndarray, shape (4,)
        Rotation whose matrix has the eigenvectors as columns (made right-handed).
    """
    cov = check_covariances(covariance_m2, 'covariance_m2')
    if cov.shape != (3, 3):
        raise MessageError(f'expected covariance_m2 of shape (3, 3), got {cov.shape}')
    diameters, rotations = _ellipsoid_axes(cov[None], _chi2_3(probability))
    return diameters[0], quaternion_from_rotation_matrix(rotations[0])


def _chi2_3(probability: float) -> float:
    """Return chi2_3(probability), the tabulated value at 0.95."""
    return CHI2_3_95 if probability == 0.95 else chi2_3_quantile(probability)


def _ellipsoid_axes(cov: NDArray[np.float64], chi2: float
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return diameters (n, 3) and right-handed eigenvector rotations (n, 3, 3) of (n, 3, 3)."""
    eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, -1, -2)))
    flip = np.linalg.det(eigenvectors) < 0.0
    eigenvectors[flip, :, 2] *= -1.0
    diameters = np.maximum(2.0 * np.sqrt(chi2 * np.clip(eigenvalues, 0.0, None)),
                           MIN_ELLIPSOID_DIAMETER_M)
    return diameters, eigenvectors


def _marker_inputs(stamp_s: float, frame_id: str, means_m: ArrayLike, covariances_m2: ArrayLike,
                   points: Sequence[int], ellipsoid_stride: int, line_width_m: float
                   ) -> tuple[Header, tuple[int, ...], NDArray[np.float64],
                              NDArray[np.float64], list[int]]:
    """Check the marker arguments; return header, point ids, means, covariances, steps.

    ``steps`` are the steps that get an ellipsoid: every ``ellipsoid_stride``-th and the last.
    """
    header = Header(stamp=stamp_from_seconds(stamp_s), frame_id=check_frame_id(frame_id))
    ids = check_points(points)
    means, cov = _check_means_and_covariances(means_m, covariances_m2, len(ids))
    n_steps = means.shape[0]
    if (isinstance(ellipsoid_stride, bool) or not isinstance(ellipsoid_stride, (int, np.integer))
            or ellipsoid_stride < 1):
        raise MessageError(f'expected an integer ellipsoid_stride >= 1, got {ellipsoid_stride!r}')
    if not (math.isfinite(line_width_m) and line_width_m > 0.0):
        raise MessageError(f'expected line_width_m > 0, got {line_width_m!r}')
    steps = list(range(0, n_steps, int(ellipsoid_stride)))
    if steps[-1] != n_steps - 1:
        steps.append(n_steps - 1)
    return header, ids, means, cov, steps


def delete_all_marker_array() -> MarkerArray:
    """Return a MarkerArray holding one DELETEALL marker (clears a display's markers)."""
    return MarkerArray(markers=[Marker(action=Marker.DELETEALL)])


def marker_array_from_distribution(stamp_s: float, frame_id: str, means_m: ArrayLike,
                                   covariances_m2: ArrayLike,
                                   points: Sequence[int] = DEFAULT_POINTS, *,
                                   ellipsoid_stride: int = 10, probability: float = 0.95,
                                   line_width_m: float = 0.01, namespace: str = 'prediction',
                                   delete_all: bool = True) -> MarkerArray:
    """Draw a predicted distribution as mean line strips and covariance ellipsoids.

    Markers (all ``action`` ADD, ``lifetime`` 0 = until replaced, header = stamp/frame):

    - one LINE_STRIP per tracked point through its means, namespace
      ``'<namespace>/mean'``, id = the point id (0 shoulder, 1 elbow, 2 wrist);
    - SPHERE ellipsoids (see :func:`ellipsoid_from_covariance`) at steps 0,
      ``ellipsoid_stride``, ``2 * ellipsoid_stride``, ... and always the last step,
      namespace ``'<namespace>/covariance/<point name>'``, id = the step index.

    Namespaces and ids are therefore stable between messages. As the number of steps (and
    so of ellipsoids) changes from one prediction to the next, ``delete_all`` (default)
    puts a DELETEALL marker first, so RViz drops the previous prediction's markers before
    adding these; with ``delete_all=False`` the caller handles stale ids (e.g. with
    :func:`delete_all_marker_array` when a movement ends).

    Parameters
    ----------
    stamp_s : float
        Header stamp, s.
    frame_id : str
        World frame.
    means_m : array_like, shape (n_steps, n_points, 3) or (n_steps, n_points * 3)
        Means, m.
    covariances_m2 : array_like, shape (n_steps, n_points, 3, 3)
        Covariances, m^2, symmetric PSD.
    points : sequence of int, length n_points
        Tracked point ids.
    ellipsoid_stride : int
        Draw an ellipsoid every this many steps (>= 1).
    probability : float
        Probability mass inside each ellipsoid.
    line_width_m : float
        Line strip width, m (> 0).
    namespace : str
        Prefix of the marker namespaces.
    delete_all : bool
        Put a DELETEALL marker first.
    """
    header, ids, means, cov, steps = _marker_inputs(
        stamp_s, frame_id, means_m, covariances_m2, points, ellipsoid_stride, line_width_m)
    chi2 = _chi2_3(probability)
    markers = [Marker(header=header, action=Marker.DELETEALL)] if delete_all else []
    for j, point in enumerate(ids):
        r, g, b = _POINT_COLORS_RGB[point]
        line = Marker(header=header, ns=f'{namespace}/mean', id=point, type=Marker.LINE_STRIP,
                      action=Marker.ADD, color=ColorRGBA(r=r, g=g, b=b, a=1.0))
        line.pose.orientation.w = 1.0
        line.scale.x = float(line_width_m)
        line.points = [Point(x=x, y=y, z=z) for x, y, z in means[:, j].tolist()]
        markers.append(line)
        all_diameters, rotations = _ellipsoid_axes(cov[steps, j], chi2)
        for k, diameters, rotation in zip(steps, all_diameters, rotations):
            quat = quaternion_from_rotation_matrix(rotation)
            sphere = Marker(header=header, ns=f'{namespace}/covariance/{POINT_NAMES[point]}',
                            id=k, type=Marker.SPHERE, action=Marker.ADD,
                            color=ColorRGBA(r=r, g=g, b=b, a=0.25))
            x, y, z = means[k, j].tolist()
            sphere.pose.position = Point(x=x, y=y, z=z)
            qx, qy, qz, qw = quat.tolist()
            sphere.pose.orientation = Quaternion(x=qx, y=qy, z=qz, w=qw)
            sx, sy, sz = diameters.tolist()
            sphere.scale.x, sphere.scale.y, sphere.scale.z = sx, sy, sz
            markers.append(sphere)
    return MarkerArray(markers=markers)


# --------------------------------------------------------------------------- helpers


def _check_message_type(msg: object, rclpy_type: type, ros_type: str,
                        error: type[MessageError] = MessageError) -> None:
    """Accept an rclpy message of ``rclpy_type`` or a rosbags message of ``ros_type``.

    The readers only use the fields, so messages deserialised by rosbags (bags, see
    :mod:`msg_adapters.bag_io`) are read the same way as live ones.
    """
    if isinstance(msg, rclpy_type) or getattr(msg, '__msgtype__', None) == ros_type:
        return
    found = getattr(msg, '__msgtype__', type(msg).__name__)
    raise error(f'expected a {ros_type} message, got {found}')


def _float_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """Return ``value`` as a float64 array; refuse non-numeric (incl. bool) input."""
    arr = np.asarray(value)
    if arr.dtype.kind not in 'iuf':
        raise MessageError(f'expected numeric {name}, got dtype {arr.dtype}')
    return arr.astype(np.float64, copy=False)


def _check_finite(arr: NDArray[np.float64], name: str) -> None:
    """Raise if ``arr`` holds NaN or Inf, naming the first index."""
    if not np.isfinite(arr).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise MessageError(f'expected finite {name}, got {arr[index]} at index {index}')


def _check_increasing(t: NDArray, name: str) -> None:
    """Raise if ``t`` (1-D) is not strictly increasing, naming the first offending step."""
    not_increasing = t[1:] <= t[:-1]
    if not_increasing.any():
        k = int(np.flatnonzero(not_increasing)[0])
        raise MessageError(
            f'expected strictly increasing {name}, got {t[k]!r} then {t[k + 1]!r} at steps '
            f'{k} and {k + 1}')


def _unravel(flat_index: int, shape: tuple[int, ...]) -> tuple[int, ...]:
    """Return the multi-index of ``flat_index`` in ``shape`` as plain ints."""
    return tuple(int(i) for i in np.unravel_index(flat_index, shape)) if shape else ()


# --------------------------------------------------------------------------- serialized
#
# Building rclpy message objects costs about 20 us a pose (more on a loaded machine): a
# 50-pose Path several ms, a MarkerArray more. For the per-prediction outputs the node
# publishes the serialized message instead (``Publisher.publish`` takes ``bytes``): the
# CDR bytes of a message of the same shape are made once per shape by rclpy itself, with
# a distinct sentinel in every field that changes; later messages copy those bytes and
# write the new values at the sentinels' offsets with numpy. Only numbers change, so the
# byte layout (string lengths, sequence sizes, alignment) is the template's.

_DOUBLE_SENTINEL_BITS = 0x7FE1_2345_0000_0000
_INT_SENTINEL = 0x5A5A_0000


def _double_sentinel(i: int) -> float:
    return float(np.array(_DOUBLE_SENTINEL_BITS + i, dtype=np.uint64).view(np.float64))


def _int_sentinel(i: int) -> int:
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
                        + [np.array(_int_sentinel(i), dtype='<u4').tobytes()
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
        out = self.data.copy()
        out[self.double_index] = np.ascontiguousarray(doubles, dtype='<f8').view(
            np.uint8).reshape(-1, 8)
        out[self.int_index] = np.ascontiguousarray(ints, dtype='<u4').view(
            np.uint8).reshape(-1, 4)
        return out.tobytes()


_TEMPLATES: dict[tuple, _SerializedTemplate] = {}
_MAX_TEMPLATES = 64


def _template(key: tuple, build) -> _SerializedTemplate:
    template = _TEMPLATES.get(key)
    if template is None:
        if len(_TEMPLATES) >= _MAX_TEMPLATES:   # bounded: shapes rarely change
            _TEMPLATES.clear()
        template = _TEMPLATES[key] = _SerializedTemplate(*build())
    return template


def _stamp_ints(stamp_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """(sec, nanosec) pairs of stamps in ns, flattened."""
    secs, nanosecs = np.divmod(np.asarray(stamp_ns, dtype=np.int64), NS_PER_S)
    return np.stack([secs, nanosecs], axis=-1).reshape(-1)


def serialized_path_from_trajectory(stamp_s: float, frame_id: str, t_s: ArrayLike,
                                    positions_m: ArrayLike) -> bytes:
    """Return the serialized ``nav_msgs/Path`` that :func:`path_from_trajectory` builds.

    Same parameters, checks and errors as :func:`path_from_trajectory`; for
    ``Publisher.publish`` (about 6 times faster for 50 poses). Padding bytes may differ
    from rclpy's own serialization; the deserialized messages are equal.
    """
    frame_id, stamp_ns, positions, pose_ns = _path_inputs(stamp_s, frame_id, t_s, positions_m)
    n = positions.shape[0]

    def build():
        path = Path()
        path.header.frame_id = frame_id
        path.header.stamp.sec, path.header.stamp.nanosec = _int_sentinel(0), _int_sentinel(1)
        for k in range(n):
            pose = PoseStamped()
            pose.header.frame_id = frame_id
            pose.header.stamp.sec = _int_sentinel(2 + 2 * k)
            pose.header.stamp.nanosec = _int_sentinel(3 + 2 * k)
            point = pose.pose.position
            point.x, point.y, point.z = (_double_sentinel(3 * k + i) for i in range(3))
            pose.pose.orientation.w = 1.0
            path.poses.append(pose)
        return path, 3 * n, 2 + 2 * n

    template = _template(('path', frame_id, n), build)
    ints = _stamp_ints(np.concatenate([[stamp_ns], pose_ns]))
    return template.fill(positions.reshape(-1), ints)


def _quaternions_from_rotations(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`quaternion_from_rotation_matrix` of (n, 3, 3) rotations at once, (n, 4)."""
    r00, r11, r22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    squares = np.stack([1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22,
                        1.0 - r00 - r11 + r22, 1.0 + r00 + r11 + r22], axis=1)
    largest = np.argmax(squares, axis=1)
    s = 2.0 * np.sqrt(np.maximum(squares[np.arange(r.shape[0]), largest], 0.0))
    with np.errstate(divide='ignore', invalid='ignore'):
        candidates = np.stack([
            np.stack([s / 4.0, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                      (r[:, 2, 1] - r[:, 1, 2]) / s], axis=1),
            np.stack([(r[:, 0, 1] + r[:, 1, 0]) / s, s / 4.0, (r[:, 1, 2] + r[:, 2, 1]) / s,
                      (r[:, 0, 2] - r[:, 2, 0]) / s], axis=1),
            np.stack([(r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, s / 4.0,
                      (r[:, 1, 0] - r[:, 0, 1]) / s], axis=1),
            np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                      (r[:, 1, 0] - r[:, 0, 1]) / s, s / 4.0], axis=1)], axis=1)
    quat = candidates[np.arange(r.shape[0]), largest]
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return np.where(quat[:, 3:4] < 0.0, -quat, quat)


def serialized_marker_array_from_distribution(
        stamp_s: float, frame_id: str, means_m: ArrayLike, covariances_m2: ArrayLike,
        points: Sequence[int] = DEFAULT_POINTS, *, ellipsoid_stride: int = 10,
        probability: float = 0.95, line_width_m: float = 0.01, namespace: str = 'prediction',
        delete_all: bool = True) -> bytes:
    """Return the serialized MarkerArray that :func:`marker_array_from_distribution` builds.

    Same parameters, checks, markers and values (quaternions computed for all ellipsoids
    at once); for ``Publisher.publish``.
    """
    header, ids, means, cov, steps = _marker_inputs(
        stamp_s, frame_id, means_m, covariances_m2, points, ellipsoid_stride, line_width_m)
    n_steps = means.shape[0]
    n_markers = int(delete_all) + len(ids) * (1 + len(steps))

    def build():
        msg = marker_array_from_distribution(
            0.0, header.frame_id, np.zeros((n_steps, len(ids), 3)),
            np.broadcast_to(np.eye(3), (n_steps, len(ids), 3, 3)), ids,
            ellipsoid_stride=ellipsoid_stride, probability=probability,
            line_width_m=line_width_m, namespace=namespace, delete_all=delete_all)
        for m, marker in enumerate(msg.markers):
            # The builder shares one Header between the markers: give each its own.
            marker.header = Header(frame_id=header.frame_id, stamp=Time(
                sec=_int_sentinel(2 * m), nanosec=_int_sentinel(2 * m + 1)))
        i = 0
        markers = msg.markers[int(delete_all):]
        for j in range(len(ids)):
            line = markers[j * (1 + len(steps))]
            for point in line.points:
                point.x, point.y, point.z = (_double_sentinel(i + c) for c in range(3))
                i += 3
            for sphere in markers[j * (1 + len(steps)) + 1:(j + 1) * (1 + len(steps))]:
                p, q, s = sphere.pose.position, sphere.pose.orientation, sphere.scale
                p.x, p.y, p.z, q.x, q.y, q.z, q.w, s.x, s.y, s.z = (
                    _double_sentinel(i + c) for c in range(10))
                i += 10
        return msg, i, 2 * n_markers

    key = ('markers', header.frame_id, n_steps, ids, tuple(steps), probability, line_width_m,
           namespace, delete_all)
    template = _template(key, build)
    chosen = cov[steps]                                        # (S, P, 3, 3)
    diameters, rotations = _ellipsoid_axes(
        chosen.transpose(1, 0, 2, 3).reshape(-1, 3, 3), _chi2_3(probability))
    quats = _quaternions_from_rotations(rotations)
    n_points, n_ell = len(ids), len(steps)
    sphere_values = np.concatenate([
        means[steps].transpose(1, 0, 2).reshape(-1, 3), quats, diameters],
        axis=1).reshape(n_points, n_ell * 10)
    doubles = np.concatenate([means.transpose(1, 0, 2).reshape(n_points, -1), sphere_values],
                             axis=1).reshape(-1)
    stamp_ns = nanoseconds_from_stamp(header.stamp)
    return template.fill(doubles, np.tile(_stamp_ints(np.array([stamp_ns])), n_markers))
