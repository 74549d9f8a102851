"""``sensor_msgs/PointCloud2`` of ``prediction/distribution``: the fixed layout.

A predicted distribution (step times, s; means, m; covariances, m^2; per tracked point) is
packed into and read back from the cloud whose layout ``architecture.md`` fixes.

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
"""

from __future__ import annotations

import array
import functools
from typing import Sequence

from builtin_interfaces.msg import Time
import numpy as np
from numpy.typing import ArrayLike, NDArray
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_adapters.cdr import double_sentinel, int_sentinel, serialized_template
from msg_adapters.checks import (
    check_distribution, check_frame_id, check_increasing, check_message_type, check_points,
    check_psd, check_step_times, COVARIANCE_ABS_TOL_M2, COVARIANCE_REL_TOL, DEFAULT_POINTS,
    POINT_NAMES,
)
from msg_adapters.errors import MessageError, PointCloudLayoutError, StampError
from msg_adapters.stamps import (
    MAX_STAMP_NS, nanoseconds_from_seconds, NS_PER_S, seconds_from_stamp, stamp_from_nanoseconds,
)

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
    check_increasing(t32, 't_s (as float32)')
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
                          stamp=Time(sec=int_sentinel(0), nanosec=int_sentinel(1))),
            height=1, width=width, fields=_distribution_fields(), is_bigendian=False,
            point_step=DISTRIBUTION_POINT_STEP, row_step=DISTRIBUTION_POINT_STEP * width,
            is_dense=True)
        # The first record's x marks where the data block starts (8 bytes into it).
        marker = np.zeros((width, DISTRIBUTION_POINT_STEP // 8), dtype='<f8')
        marker[0, 1] = double_sentinel(0)
        data = array.array('B')
        data.frombytes(marker.tobytes())
        msg.data = data
        return msg, 1, 2

    template = serialized_template(('cloud', frame_id, width), build)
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
    check_message_type(msg, PointCloud2, 'sensor_msgs/msg/PointCloud2', PointCloudLayoutError)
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
    check_psd(xx, xy, xz, yy, yz, zz, tol, (n_steps, n_points), 'covariances')
    cov = np.empty((width, 9), dtype=np.float64)
    cov[:, _UPPER_FLAT] = values[:, 3:]
    cov[:, 3 * _UPPER_COLS + _UPPER_ROWS] = values[:, 3:]
    return stamp_s, frame_id, t, means, cov.reshape(n_steps, n_points, 3, 3), points
