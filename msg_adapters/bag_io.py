"""Bridge between position arrays and rosbag2 bags of ``geometry_msgs/msg/PoseStamped``.

Writing and reading use `rosbags <https://gitlab.com/ternaris/rosbags>`_ with the ROS 2
Jazzy type store; no ROS installation is needed. Bags are written in rosbag2 format
version 9 with MCAP (default) or SQLite3 storage.
"""

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
import re
import shutil
import tempfile

import numpy as np
from numpy.typing import NDArray
from rosbags.interfaces import Connection
from rosbags.rosbag2 import (
    CompressionFormat, CompressionMode, Reader, ReaderError, StoragePlugin, Writer, WriterError,
)
from rosbags.typesys import get_typestore, Stores
from rosbags.typesys.store import Typestore

from msg_adapters.errors import BagError, BagNotFoundError
from reach_common.persistence import atomic_write_bytes, fsync_path

POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
STORAGES = ('mcap', 'sqlite3')
COMPRESSIONS = ('none', 'zstd')
BAG_VERSION = 9

_NS_PER_S = 1_000_000_000
_MAX_STAMP_NS = 2**31 * _NS_PER_S  # builtin_interfaces/Time.sec is int32
_TOPIC_RE = re.compile(r'^(/[A-Za-z_][A-Za-z0-9_]*)+$')
_IDENTITY_XYZW = (0.0, 0.0, 0.0, 1.0)
_STORAGE_PLUGINS = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


@lru_cache(maxsize=1)
def jazzy_typestore() -> Typestore:
    """Return the (cached) rosbags type store of ROS 2 Jazzy."""
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True, eq=False)
class PoseStream:
    """Time series of poses of one topic.

    Attributes
    ----------
    topic : str
        Absolute topic name, e.g. ``'/adl003/right/wrist/pose'``.
    stamps_ns : numpy.ndarray, shape (n,), int64
        Header stamps in ns since the epoch.
    positions_m : numpy.ndarray, shape (n, 3), float64
        Positions in m.
    orientations_xyzw : numpy.ndarray, shape (n, 4), float64, optional
        Orientation quaternions (x, y, z, w); ``None`` means identity on writing.
    frame_id : str, optional
        Header frame id; ``None`` on writing means the writer's default frame.

    """

    topic: str
    stamps_ns: NDArray[np.int64]
    positions_m: NDArray[np.float64]
    orientations_xyzw: NDArray[np.float64] | None = None
    frame_id: str | None = None

    def __post_init__(self) -> None:
        """Validate names and shapes; store the arrays as int64 / float64."""
        if not isinstance(self.topic, str) or not _TOPIC_RE.match(self.topic):
            msg = (f'PoseStream.topic: expected an absolute ROS topic name like '
                   f"'/a/b_c/pose', got {self.topic!r}")
            raise BagError(msg)
        stamps = np.asarray(self.stamps_ns)
        if stamps.ndim != 1 or (stamps.size and stamps.dtype.kind not in 'iu'):
            msg = (f'{self.topic}: expected integer stamps_ns of shape (n,), got dtype '
                   f'{stamps.dtype} and shape {stamps.shape}')
            raise BagError(msg)
        stamps = stamps.astype(np.int64)
        object.__setattr__(self, 'stamps_ns', stamps)
        for name, width in (('positions_m', 3), ('orientations_xyzw', 4)):
            value = getattr(self, name)
            if value is None and name == 'orientations_xyzw':
                continue
            arr = np.asarray(value, dtype=np.float64)
            if arr.shape != (stamps.shape[0], width):
                msg = (f'{self.topic}: expected {name} of shape ({stamps.shape[0]}, {width}), '
                       f'got {arr.shape}')
                raise BagError(msg)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        """Return the number of samples."""
        return int(self.stamps_ns.shape[0])


@dataclass(frozen=True)
class BagSummary:
    """What :func:`write_pose_bag` wrote.

    Attributes
    ----------
    path : pathlib.Path
        The bag directory.
    storage : str
        ``'mcap'`` or ``'sqlite3'``.
    compression : str
        ``'none'`` or ``'zstd'`` (MCAP chunk compression).
    message_counts : Mapping[str, int]
        Messages written per topic.
    skipped_counts : Mapping[str, int]
        Samples left out per topic because a coordinate was not finite.
    start_ns, end_ns : int or None
        First and last stamp written; ``None`` for an empty bag.
    size_bytes : int
        Total size of the files in the bag directory.

    """

    path: Path
    storage: str
    compression: str
    message_counts: Mapping[str, int] = field(default_factory=dict)
    skipped_counts: Mapping[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    size_bytes: int = 0

    @property
    def total_messages(self) -> int:
        """Messages written over all topics."""
        return sum(self.message_counts.values())


def _check_sidecar_name(name: str) -> None:
    if not name or Path(name).name != name or name.startswith('.') or name == 'metadata.yaml':
        msg = (f'sidecar file name: expected a plain file name other than metadata.yaml, '
               f'got {name!r}')
        raise BagError(msg)
    if name.endswith(('.mcap', '.db3')):
        msg = f'sidecar file name: expected no storage suffix (.mcap, .db3), got {name!r}'
        raise BagError(msg)


def _is_bag_dir(path: Path) -> bool:
    return path.is_dir() and (path / 'metadata.yaml').is_file()


def _merge_order(streams: list[PoseStream],
                 keep: list[NDArray[np.bool_]]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Return (stream index, sample index) of all kept samples sorted by stamp, then stream."""
    stream_ids = np.concatenate([np.full(int(k.sum()), i, dtype=np.intp)
                                 for i, k in enumerate(keep)] + [np.zeros(0, np.intp)])
    sample_ids = np.concatenate([np.flatnonzero(k) for k in keep] + [np.zeros(0, np.intp)])
    stamps = np.concatenate([s.stamps_ns[k] for s, k in zip(streams, keep)]
                            + [np.zeros(0, np.int64)])
    order = np.lexsort((sample_ids, stream_ids, stamps))
    return stream_ids[order], sample_ids[order]


def _write_messages(bag_dir: Path, streams: list[PoseStream], keep: list[NDArray[np.bool_]],
                    frame_id: str, storage: str, compression: str) -> None:
    typestore = jazzy_typestore()
    types = typestore.types
    time_t = types['builtin_interfaces/msg/Time']
    header_t = types['std_msgs/msg/Header']
    point_t = types['geometry_msgs/msg/Point']
    quat_t = types['geometry_msgs/msg/Quaternion']
    pose_t = types['geometry_msgs/msg/Pose']
    pose_stamped_t = types[POSE_STAMPED]
    writer = Writer(bag_dir, version=BAG_VERSION, storage_plugin=_STORAGE_PLUGINS[storage])
    if compression == 'zstd':
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    stream_ids, sample_ids = _merge_order(streams, keep)
    with writer:
        connections = [writer.add_connection(s.topic, POSE_STAMPED, typestore=typestore)
                       for s in streams]
        for stream_id, sample_id in zip(stream_ids.tolist(), sample_ids.tolist()):
            stream = streams[stream_id]
            stamp_ns = int(stream.stamps_ns[sample_id])
            sec, nanosec = divmod(stamp_ns, _NS_PER_S)
            x, y, z = stream.positions_m[sample_id].tolist()
            if stream.orientations_xyzw is None:
                qx, qy, qz, qw = _IDENTITY_XYZW
            else:
                qx, qy, qz, qw = stream.orientations_xyzw[sample_id].tolist()
            msg = pose_stamped_t(
                header=header_t(stamp=time_t(sec=sec, nanosec=nanosec),
                                frame_id=stream.frame_id or frame_id),
                pose=pose_t(position=point_t(x=x, y=y, z=z),
                            orientation=quat_t(x=qx, y=qy, z=qz, w=qw)),
            )
            writer.write(connections[stream_id], stamp_ns,
                         typestore.serialize_cdr(msg, POSE_STAMPED))


def write_pose_bag(path: Path | str, streams: Iterable[PoseStream], *, frame_id: str = 'world',
                   storage: str = 'mcap', compression: str = 'none', overwrite: bool = False,
                   sidecar_files: Mapping[str, bytes] | None = None) -> BagSummary:
    """Write pose streams into a new rosbag2 bag of ``geometry_msgs/msg/PoseStamped``.

    Each sample becomes one message: ``header.stamp`` = the sample's stamp, ``header.frame_id``
    = the stream's frame id or ``frame_id``, position = the sample, orientation = the stream's
    quaternion or identity (w = 1). Messages of all topics are written interleaved in stamp
    order (ties: streams in the given order); the log (receive) time equals the header stamp.
    Samples with a non-finite coordinate are left out (not written as NaN). QoS profiles are
    rosbags' defaults.

    The bag is written into a temporary sibling folder and then renamed to ``path``, so
    ``path`` is either absent or a complete bag.

    Parameters
    ----------
    path : pathlib.Path or str
        Bag directory to create.
    streams : iterable of PoseStream
        One stream per topic; topics must be distinct.
    frame_id : str
        Default header frame id.
    storage : str
        ``'mcap'`` or ``'sqlite3'``.
    compression : str
        ``'none'``, or ``'zstd'`` for zstd-compressed MCAP chunks (MCAP only).
    overwrite : bool
        Replace an existing bag directory at ``path`` (only one that has a
        ``metadata.yaml``).
    sidecar_files : Mapping[str, bytes], optional
        Extra files (plain name -> content) to put into the bag directory, e.g.
        ``trials.json``; rosbag2 readers ignore them.

    Returns
    -------
    BagSummary
        Counts per topic, stamp range and size.

    Raises
    ------
    BagError
        Invalid arguments, duplicate topics, out-of-range stamps, an existing ``path``
        without ``overwrite=True``, or a write failure.

    """
    path = Path(path)
    if storage not in STORAGES:
        msg = f'storage: expected one of {", ".join(STORAGES)}, got {storage!r}'
        raise BagError(msg)
    if compression not in COMPRESSIONS:
        msg = f'compression: expected one of {", ".join(COMPRESSIONS)}, got {compression!r}'
        raise BagError(msg)
    if compression != 'none' and storage != 'mcap':
        msg = f'compression {compression!r}: expected storage mcap, got {storage!r}'
        raise BagError(msg)
    if not isinstance(frame_id, str) or not frame_id:
        msg = f'frame_id: expected a non-empty string, got {frame_id!r}'
        raise BagError(msg)
    streams = list(streams)
    for stream in streams:
        if not isinstance(stream, PoseStream):
            msg = f'streams: expected PoseStream items, got {type(stream).__name__}'
            raise BagError(msg)
    topics = [s.topic for s in streams]
    duplicates = sorted({t for t in topics if topics.count(t) > 1})
    if duplicates:
        msg = f'streams: expected distinct topics, got {", ".join(duplicates)} more than once'
        raise BagError(msg)
    sidecars = dict(sidecar_files or {})
    for name in sidecars:
        _check_sidecar_name(name)
    if path.exists() or path.is_symlink():
        if not overwrite:
            msg = f'{path}: expected no existing bag, it exists (pass overwrite=True to replace)'
            raise BagError(msg)
        if not _is_bag_dir(path):
            msg = (f'{path}: exists but is not a rosbag2 directory (no metadata.yaml); '
                   'refusing to replace it')
            raise BagError(msg)

    keep: list[NDArray[np.bool_]] = []
    for stream in streams:
        finite = np.all(np.isfinite(stream.positions_m), axis=1)
        if stream.orientations_xyzw is not None:
            finite &= np.all(np.isfinite(stream.orientations_xyzw), axis=1)
        kept = stream.stamps_ns[finite]
        if kept.size and (kept.min() < 0 or kept.max() >= _MAX_STAMP_NS):
            msg = (f'{stream.topic}: expected stamps_ns in [0, 2**31 s), got '
                   f'{int(kept.min())} .. {int(kept.max())} ns')
            raise BagError(msg)
        keep.append(finite)

    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent))
    try:
        bag_tmp = staging / path.name
        try:
            _write_messages(bag_tmp, streams, keep, frame_id, storage, compression)
        except WriterError as err:
            msg = f'{path}: expected to write the bag, rosbags failed: {err}'
            raise BagError(msg) from err
        for name, data in sidecars.items():
            atomic_write_bytes(bag_tmp / name, data)
        for item in bag_tmp.iterdir():
            fsync_path(item)
        fsync_path(bag_tmp)
        if path.exists():
            path.rename(staging / f'{path.name}.replaced')
        bag_tmp.rename(path)
        fsync_path(path.parent)
    finally:
        shutil.rmtree(staging, ignore_errors=True)

    kept_stamps = [s.stamps_ns[k] for s, k in zip(streams, keep) if k.any()]
    return BagSummary(
        path=path,
        storage=storage,
        compression=compression,
        message_counts={s.topic: int(k.sum()) for s, k in zip(streams, keep)},
        skipped_counts={s.topic: int((~k).sum()) for s, k in zip(streams, keep)},
        start_ns=min(int(s.min()) for s in kept_stamps) if kept_stamps else None,
        end_ns=max(int(s.max()) for s in kept_stamps) if kept_stamps else None,
        size_bytes=sum(p.stat().st_size for p in path.iterdir() if p.is_file()),
    )


def read_pose_bag(path: Path | str,
                  topics: Iterable[str] | None = None) -> dict[str, PoseStream]:
    """Read ``geometry_msgs/msg/PoseStamped`` topics of a rosbag2 bag.

    Parameters
    ----------
    path : pathlib.Path or str
        Bag directory (with ``metadata.yaml``), or a single ``.mcap`` / ``.db3`` file.
    topics : iterable of str, optional
        Topics to read; each must exist and be of type PoseStamped. Default: every
        PoseStamped topic of the bag (topics of other types are ignored).

    Returns
    -------
    dict of str to PoseStream
        Per topic, in bag order: header stamps, positions, orientations and the header
        frame id.

    Raises
    ------
    BagNotFoundError
        ``path`` does not exist.
    BagError
        Unreadable bag, a requested topic missing or of another type, no PoseStamped topic,
        or more than one frame id within a topic.

    """
    path = Path(path)
    if not path.exists():
        msg = f'{path}: expected a rosbag2 bag (directory or .mcap/.db3 file), not found'
        raise BagNotFoundError(msg)
    typestore = jazzy_typestore()
    try:
        with Reader(path) as reader:
            by_topic: dict[str, list[Connection]] = {}
            for connection in reader.connections:
                by_topic.setdefault(connection.topic, []).append(connection)
            found = ', '.join(sorted(by_topic)) or 'none'
            if topics is None:
                wanted = [t for t, conns in by_topic.items()
                          if all(c.msgtype == POSE_STAMPED for c in conns)]
                if not wanted:
                    msg = f'{path}: expected at least one {POSE_STAMPED} topic, got: {found}'
                    raise BagError(msg)
            else:
                wanted = list(dict.fromkeys(topics))
                for topic in wanted:
                    if topic not in by_topic:
                        msg = f'{path}: expected a topic {topic!r}, the bag has: {found}'
                        raise BagError(msg)
                    other = sorted({c.msgtype for c in by_topic[topic]} - {POSE_STAMPED})
                    if other:
                        msg = (f'{path}, topic {topic!r}: expected type {POSE_STAMPED}, got '
                               f'{", ".join(other)}')
                        raise BagError(msg)
            columns: dict[str, tuple[list[int], list[tuple[float, ...]], set[str]]] = {
                t: ([], [], set()) for t in wanted}
            selected = [c for t in wanted for c in by_topic[t]]
            for connection, _, rawdata in reader.messages(connections=selected):
                msg_in = typestore.deserialize_cdr(rawdata, connection.msgtype)
                stamps, values, frames = columns[connection.topic]
                stamp = msg_in.header.stamp
                stamps.append(stamp.sec * _NS_PER_S + stamp.nanosec)
                position = msg_in.pose.position
                orientation = msg_in.pose.orientation
                values.append((position.x, position.y, position.z,
                               orientation.x, orientation.y, orientation.z, orientation.w))
                frames.add(msg_in.header.frame_id)
    except (ReaderError, FileNotFoundError) as err:
        msg = f'{path}: expected a readable rosbag2 bag, rosbags failed: {err}'
        raise BagError(msg) from err
    result: dict[str, PoseStream] = {}
    for topic, (stamps, values, frames) in columns.items():
        if len(frames) > 1:
            msg = (f'{path}, topic {topic!r}: expected one header frame_id, got '
                   f'{", ".join(sorted(frames))}')
            raise BagError(msg)
        array = np.asarray(values, dtype=np.float64).reshape(-1, 7)
        result[topic] = PoseStream(
            topic=topic,
            stamps_ns=np.asarray(stamps, dtype=np.int64),
            positions_m=array[:, :3],
            orientations_xyzw=array[:, 3:],
            frame_id=next(iter(frames)) if frames else None,
        )
    return result
