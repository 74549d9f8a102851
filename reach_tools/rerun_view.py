"""``reach_rerun``: a Rerun view of observed arms, predicted means and covariance ellipsoids.

Reads a pose bag (``<ns>/{shoulder,elbow,wrist}/pose``) and optionally a recorded predictions
bag (``<ns>/prediction/{distribution,info}``, from ``reach_record`` / ``reach_pipeline``)
with rosbags (no ROS graph), and logs them on the timeline ``stamp`` (header stamps, ns).
Entities per ``<ns>`` (e.g. ``adl003/right``):

- ``<ns>/observed/joints`` (Points3D) and ``<ns>/observed/arm`` (LineStrips3D);
- ``<ns>/prediction/{elbow,wrist}_mean``: LineStrips3D, newest observation to predicted end;
- ``<ns>/prediction/ellipsoids``: Ellipsoids3D of elbow and wrist covariances at every
  ``ellipsoid_stride``-th step (95 % by default);
- ``<ns>/info/phase`` and ``<ns>/info/target_probability/<i>``: Scalars.

A prediction holds (latest-at) until the next one. Sinks: ``--save FILE.rrd`` (headless,
atomic rename); ``--spawn`` starts the ``rerun`` next to the interpreter and needs a display
(else exit 2 before reading); ``--connect [URL]`` streams to a running viewer or gRPC proxy
(a bare port means ``rerun+http://127.0.0.1:PORT/proxy``; unreachable: exit 2 after
``--connect-timeout-s``). ``--live --namespaces NS ...`` subscribes to live topics instead
(:class:`LiveView`). From bags everything is sent as columns (``send_columns``), much faster
than one ``log`` per prediction.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
import os
from pathlib import Path
import re
import sys
import tempfile
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
import rerun as rr
from rosbags.rosbag2 import Reader, ReaderError
from scipy.spatial.transform import Rotation

from msg_adapters import (
    chi2_3_quantile, distribution_from_point_cloud, nanoseconds_from_seconds,
)
from msg_adapters.bag_io import jazzy_typestore, read_pose_bag
from msg_adapters.errors import BagError, MessageError
from reach_eval.recordings import ObservedArm, pose_namespaces, RecordedPrediction

APPLICATION_ID = 'human_reach_prediction'
TIMELINE = 'stamp'
JOINTS = ('shoulder', 'elbow', 'wrist')
# RGB per tracked point id (0 shoulder, 1 elbow, 2 wrist), the markers' colours.
POINT_COLORS = np.array([[31, 119, 180], [44, 160, 44], [214, 39, 40]], dtype=np.uint8)
ARM_COLOR = (150, 150, 150)
MEAN_RADIUS_M = 0.004
MEAN_POINTS = (1, 2)
DEFAULT_ELLIPSOID_STRIDE = 5
DEFAULT_PROBABILITY = 0.95
ELLIPSOID_ALPHA = 90
_NS_PER_S = 1_000_000_000


class ViewError(Exception):
    """The view cannot be built (missing or unreadable bag, nothing to show)."""


@dataclass(frozen=True)
class RecordedInfo:
    """One decoded ``prediction/info`` message (the fields the view shows)."""

    stamp_ns: int
    phase: float | None
    target_probabilities: tuple[float, ...]
    status: str
    receive_ns: int = 0


@dataclass
class RecordedPredictions:
    """The predictions bag of one namespace."""

    predictions: list[RecordedPrediction] = field(default_factory=list)
    infos: list[RecordedInfo] = field(default_factory=list)
    bad: int = 0


@dataclass
class ViewStats:
    """What was logged: rows per entity path (one row = one timeline entry)."""

    rows: dict[str, int] = field(default_factory=dict)
    path: Path | None = None

    def add(self, entity: str, n: int = 1) -> None:
        """Count ``n`` rows of ``entity``."""
        self.rows[entity] = self.rows.get(entity, 0) + n


# ----------------------------------------------------------------------------- pure helpers


def entity_namespace(namespace: str) -> str:
    """Return the entity path prefix of a namespace (``'/adl003/right'`` -> ``'adl003/right'``)."""
    return namespace.strip('/')


def ellipsoid_axes_from_covariances(covariances_m2: ArrayLike,
                                    probability: float = DEFAULT_PROBABILITY
                                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return half-sizes and orientations of the ``probability`` ellipsoids of covariances.

    The ellipsoid ``{x : x^T C^-1 x <= chi2_3(p)}`` has semi-axes ``sqrt(chi2_3(p) lambda_i)``
    along the eigenvectors of ``C`` (ascending eigenvalues on the local x, y, z axes).

    Parameters
    ----------
    covariances_m2 : array_like, shape (n, 3, 3)
        Symmetric positive semi-definite, m^2 (tiny negative eigenvalues are clipped).
    probability : float
        Probability mass inside, in (0, 1).

    Returns
    -------
    half_sizes_m : numpy.ndarray, shape (n, 3)
    quaternions_xyzw : numpy.ndarray, shape (n, 4)
        Rotations whose matrices have the eigenvectors as columns (made right-handed).

    """
    cov = np.asarray(covariances_m2, dtype=np.float64)
    if cov.ndim != 3 or cov.shape[1:] != (3, 3):
        msg = f'covariances_m2: expected shape (n, 3, 3), got {cov.shape}'
        raise ValueError(msg)
    if not np.all(np.isfinite(cov)):
        msg = 'covariances_m2: expected finite values, got NaN or Inf'
        raise ValueError(msg)
    if cov.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 4))
    eigenvalues, eigenvectors = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    flip = np.linalg.det(eigenvectors) < 0.0
    eigenvectors[flip, :, 2] *= -1.0
    half_sizes = np.sqrt(chi2_3_quantile(probability) * np.clip(eigenvalues, 0.0, None))
    return half_sizes, Rotation.from_matrix(eigenvectors).as_quat()


def ellipsoid_arrays(means_m: ArrayLike, covariances_m2: ArrayLike, points: Sequence[int],
                     *, show: Sequence[int] = MEAN_POINTS,
                     stride: int = DEFAULT_ELLIPSOID_STRIDE,
                     probability: float = DEFAULT_PROBABILITY
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                                NDArray[np.uint8]]:
    """Return the ellipsoids of every ``stride``-th step (and the last) of the points ``show``.

    Parameters
    ----------
    means_m : array_like, shape (m, P, 3)
    covariances_m2 : array_like, shape (m, P, 3, 3)
    points : sequence of int, length P
        Tracked point ids of axis 1; ids of ``show`` not tracked are skipped.

    Returns
    -------
    centers_m, half_sizes_m : numpy.ndarray, shape (k, 3)
        Step-major (all shown points of a step, then the next step).
    quaternions_xyzw : numpy.ndarray, shape (k, 4)
    colors_rgba : numpy.ndarray, shape (k, 4), uint8

    """
    means = np.asarray(means_m, dtype=np.float64)
    cov = np.asarray(covariances_m2, dtype=np.float64)
    if stride < 1:
        msg = f'stride: expected >= 1, got {stride}'
        raise ValueError(msg)
    steps = np.unique(np.r_[np.arange(0, means.shape[0], stride), means.shape[0] - 1])
    columns = [list(points).index(p) for p in show if p in points]
    centers = means[steps][:, columns].reshape(-1, 3)
    half_sizes, quats = ellipsoid_axes_from_covariances(
        cov[steps][:, columns].reshape(-1, 3, 3), probability)
    colors = np.tile(POINT_COLORS[[points[c] for c in columns]], (steps.size, 1))
    rgba = np.c_[colors, np.full(len(colors), ELLIPSOID_ALPHA, np.uint8)].astype(np.uint8)
    return centers, half_sizes, quats, rgba


def ellipsoids_from_prediction(means_m: ArrayLike, covariances_m2: ArrayLike,
                               points: Sequence[int], **options) -> rr.Ellipsoids3D:
    """Build one Ellipsoids3D of a prediction (``options`` of :func:`ellipsoid_arrays`)."""
    centers, half_sizes, quats, colors = ellipsoid_arrays(means_m, covariances_m2, points,
                                                          **options)
    return rr.Ellipsoids3D(centers=centers, half_sizes=half_sizes,
                           quaternions=[rr.Quaternion(xyzw=q) for q in quats], colors=colors,
                           fill_mode='solid')


def _time_column(stamps_ns: ArrayLike) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, timestamp=np.asarray(stamps_ns, dtype=np.int64)
                         .astype('datetime64[ns]'))


def arm_columns(stamps_ns: ArrayLike, joints_m: ArrayLike
                ) -> tuple[rr.TimeColumn, list, list]:
    """Return the ``stamp`` time column and the columns of observed joints and arm strips.

    Parameters
    ----------
    stamps_ns : array_like, shape (n,)
    joints_m : array_like, shape (n, 3, 3)

    Returns
    -------
    time : rerun.TimeColumn
    joints, arm : list of columns
        Points3D (three points per row) and LineStrips3D (one strip per row).

    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    joints = np.asarray(joints_m, dtype=np.float64)
    if joints.shape != (stamps.size, 3, 3):
        msg = f'joints_m: expected shape ({stamps.size}, 3, 3), got {joints.shape}'
        raise ValueError(msg)
    n = stamps.size
    time = _time_column(stamps)
    points = rr.Points3D.columns(positions=joints.reshape(-1, 3),
                                 colors=np.tile(POINT_COLORS, (n, 1)),
                                 radii=np.full(3 * n, 0.012, np.float32)).partition([3] * n)
    strips = rr.LineStrips3D.columns(strips=list(joints),
                                     colors=np.tile(ARM_COLOR, (n, 1)),
                                     radii=np.full(n, 0.005, np.float32))
    return time, points, strips


# ----------------------------------------------------------------------------- bag readers


def observed_arms_from_bag(path: Path | str, namespaces: Sequence[str] | None = None,
                           start_ns: int | None = None, stop_ns: int | None = None
                           ) -> dict[str, ObservedArm]:
    """Read the observed arms of a pose bag (samples whose three joints share a stamp).

    ``namespaces`` defaults to every one with all three pose topics; stamps are kept in
    ``[start_ns, stop_ns]``.

    Raises
    ------
    ViewError
        Missing or unreadable bag, an unknown namespace, or no namespace at all.

    """
    try:
        streams = read_pose_bag(path)
    except BagError as err:
        raise ViewError(str(err)) from err
    available = pose_namespaces(streams)
    wanted = available if namespaces is None else ['/' + n.strip('/') for n in namespaces]
    missing = [n for n in wanted if n not in available]
    if missing or not wanted:
        msg = (f'{path}: expected pose topics <ns>/{{shoulder,elbow,wrist}}/pose for '
               f'{", ".join(missing) or "some namespace"}; the bag has namespaces: '
               f'{", ".join(available) or "none"}')
        raise ViewError(msg)
    arms: dict[str, ObservedArm] = {}
    for ns in wanted:
        joint_streams = [streams[f'{ns}/{j}/pose'] for j in JOINTS]
        common = joint_streams[0].stamps_ns
        for stream in joint_streams[1:]:
            common = np.intersect1d(common, stream.stamps_ns)
        if start_ns is not None:
            common = common[common >= start_ns]
        if stop_ns is not None:
            common = common[common <= stop_ns]
        joints = []
        for stream in joint_streams:
            order = np.argsort(stream.stamps_ns, kind='stable')
            index = order[np.searchsorted(stream.stamps_ns[order], common)]
            joints.append(stream.positions_m[index])
        arms[ns] = ObservedArm(ns, common, np.stack(joints, axis=1))
    return arms


def _cut(arm: ObservedArm, start_ns: int | None, stop_ns: int | None) -> ObservedArm:
    keep = np.ones(arm.stamps_ns.size, dtype=bool)
    if start_ns is not None:
        keep &= arm.stamps_ns >= start_ns
    if stop_ns is not None:
        keep &= arm.stamps_ns <= stop_ns
    return ObservedArm(arm.namespace, arm.stamps_ns[keep], arm.joints_m[keep])


def _prediction_namespace(topic: str, tail: str) -> str | None:
    suffix = '/prediction/' + tail
    return topic[:-len(suffix)] if topic.endswith(suffix) and len(topic) > len(suffix) else None


def predictions_from_bag(path: Path | str, namespaces: Sequence[str] | None = None
                         ) -> dict[str, RecordedPredictions]:
    """Read ``<ns>/prediction/distribution`` and ``<ns>/prediction/info`` of a recorded bag.

    Invalid messages are counted in ``bad`` and skipped. Order is the recorder's receive
    order (a looped replay starts again at earlier stamps).

    Raises
    ------
    ViewError
        Missing or unreadable bag.

    """
    from msg_adapters.json_messages import prediction_info_from_json

    path = Path(path)
    if not path.exists():
        raise ViewError(f'{path}: expected a recorded predictions bag, not found')
    wanted = None if namespaces is None else {'/' + n.strip('/') for n in namespaces}
    typestore = jazzy_typestore()
    result: dict[str, RecordedPredictions] = {}
    try:
        with Reader(path) as reader:
            selected = []
            for connection in reader.connections:
                for tail in ('distribution', 'info'):
                    ns = _prediction_namespace(connection.topic, tail)
                    if ns is not None and (wanted is None or ns in wanted):
                        selected.append(connection)
                        result.setdefault(ns, RecordedPredictions())
            for connection, log_ns, rawdata in reader.messages(connections=selected):
                tail = connection.topic.rsplit('/', 1)[1]
                ns = _prediction_namespace(connection.topic, tail)
                entry = result[ns]
                try:
                    msg = typestore.deserialize_cdr(rawdata, connection.msgtype)
                    if tail == 'distribution':
                        stamp_s, _, t_s, means, cov, points = distribution_from_point_cloud(msg)
                        stamp_ns = msg.header.stamp.sec * _NS_PER_S + msg.header.stamp.nanosec
                        entry.predictions.append(RecordedPrediction(
                            int(stamp_ns), int(log_ns), t_s, means, cov, points))
                    else:
                        info = prediction_info_from_json(msg.data)
                        entry.infos.append(RecordedInfo(
                            nanoseconds_from_seconds(info.stamp_s), info.phase,
                            info.target_probabilities, info.status, int(log_ns)))
                except (MessageError, ValueError, KeyError) as err:
                    entry.bad += 1
                    if entry.bad == 1:
                        print(f'reach_rerun: warning: {connection.topic}: skipped a bad '
                              f'message: {err}', file=sys.stderr)
    except (ReaderError, OSError) as err:
        raise ViewError(f'{path}: expected a readable rosbag2 bag: {err}') from err
    for entry in result.values():
        entry.predictions.sort(key=lambda p: (p.receive_ns, p.stamp_ns))
        entry.infos.sort(key=lambda i: (i.receive_ns, i.stamp_ns))
    return result


# ----------------------------------------------------------------------------- logging


def log_observed(recording: rr.RecordingStream, arm: ObservedArm, stats: ViewStats) -> None:
    """Send the observed joints and arm strips of one namespace as columns."""
    if arm.stamps_ns.size == 0:
        return
    base = entity_namespace(arm.namespace)
    time, points, strips = arm_columns(arm.stamps_ns, arm.joints_m)
    recording.send_columns(f'{base}/observed/joints', indexes=[time], columns=points)
    recording.send_columns(f'{base}/observed/arm', indexes=[time], columns=strips)
    stats.add(f'{base}/observed/joints', arm.stamps_ns.size)
    stats.add(f'{base}/observed/arm', arm.stamps_ns.size)


def prediction_columns(predictions: Sequence[RecordedPrediction], *,
                       ellipsoid_stride: int = DEFAULT_ELLIPSOID_STRIDE,
                       probability: float = DEFAULT_PROBABILITY) -> dict[str, Any]:
    """Return ``{entity tail: columns}`` of predicted means and ellipsoids, one row each.

    Every prediction must track the elbow and the wrist.
    """
    out: dict[str, Any] = {}
    n = len(predictions)
    for point_id in MEAN_POINTS:
        strips = [p.means_m[:, p.point(point_id)] for p in predictions]
        out[f'prediction/{JOINTS[point_id]}_mean'] = rr.LineStrips3D.columns(
            strips=strips, colors=np.tile(POINT_COLORS[point_id], (n, 1)),
            radii=np.full(n, MEAN_RADIUS_M, np.float32))
    parts = [ellipsoid_arrays(p.means_m, p.covariances_m2, p.points, stride=ellipsoid_stride,
                              probability=probability) for p in predictions]
    out['prediction/ellipsoids'] = rr.Ellipsoids3D.columns(
        centers=np.concatenate([q[0] for q in parts]),
        half_sizes=np.concatenate([q[1] for q in parts]),
        quaternions=np.concatenate([q[2] for q in parts]),
        colors=np.concatenate([q[3] for q in parts])).partition([len(q[0]) for q in parts])
    return out


def log_predictions(recording: rr.RecordingStream, namespace: str,
                    recorded: RecordedPredictions, stats: ViewStats, *,
                    ellipsoid_stride: int = DEFAULT_ELLIPSOID_STRIDE,
                    every_n: int = 1, probability: float = DEFAULT_PROBABILITY) -> None:
    """Send the predicted means, ellipsoids and info scalars of one namespace as columns."""
    base = entity_namespace(namespace)
    predictions = [p for p in recorded.predictions[::every_n]
                   if all(q in p.points for q in MEAN_POINTS)]
    if predictions:
        time = _time_column([p.stamp_ns for p in predictions])
        recording.log(f'{base}/prediction/ellipsoids', rr.Ellipsoids3D.from_fields(
            fill_mode='solid'), static=True)
        for tail, columns in prediction_columns(
                predictions, ellipsoid_stride=ellipsoid_stride,
                probability=probability).items():
            recording.send_columns(f'{base}/{tail}', indexes=[time], columns=columns)
            stats.add(f'{base}/{tail}', len(predictions))
    infos = recorded.infos
    if not infos:
        return
    stamps = np.array([i.stamp_ns for i in infos], dtype=np.int64)
    series = {'info/phase': np.array([np.nan if i.phase is None else i.phase for i in infos])}
    n_targets = max(len(i.target_probabilities) for i in infos)
    for target in range(n_targets):
        series[f'info/target_probability/{target}'] = np.array(
            [i.target_probabilities[target] if target < len(i.target_probabilities)
             else np.nan for i in infos])
    for tail, values in series.items():
        keep = np.isfinite(values)
        if keep.any():
            recording.send_columns(f'{base}/{tail}', indexes=[_time_column(stamps[keep])],
                                   columns=rr.Scalars.columns(scalars=values[keep]))
            stats.add(f'{base}/{tail}', int(keep.sum()))


def build_view(recording: rr.RecordingStream, input_bag: Path | str,
               predictions_bag: Path | str | None = None,
               namespaces: Sequence[str] | None = None, *, start_ns: int | None = None,
               stop_ns: int | None = None, ellipsoid_stride: int = DEFAULT_ELLIPSOID_STRIDE,
               every_n: int = 1, arms: dict[str, ObservedArm] | None = None,
               recorded: dict[str, RecordedPredictions] | None = None) -> ViewStats:
    """Log the observed arms and (optionally) the recorded predictions to ``recording``.

    Pass ``arms`` / ``recorded`` (from the ``*_from_bag`` readers) to skip reading the bags
    again; observations are cut to ``[start_ns, stop_ns]`` either way.
    """
    if every_n < 1:
        raise ViewError(f'--every-n: expected >= 1, got {every_n}')
    if ellipsoid_stride < 1:
        raise ViewError(f'--ellipsoid-stride: expected >= 1, got {ellipsoid_stride}')
    if arms is None:
        arms = observed_arms_from_bag(input_bag, namespaces, start_ns, stop_ns)
    else:
        arms = {ns: _cut(arm, start_ns, stop_ns) for ns, arm in arms.items()}
    stats = ViewStats()
    recording.log('/', rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for arm in arms.values():
        log_observed(recording, arm, stats)
    if recorded is None and predictions_bag is not None:
        recorded = predictions_from_bag(predictions_bag, list(arms))
    if recorded is not None:
        for namespace, entry in sorted(recorded.items()):
            log_predictions(recording, namespace, entry, stats,
                            ellipsoid_stride=ellipsoid_stride, every_n=every_n)
    return stats


def write_rrd(output: Path | str, input_bag: Path | str,
              predictions_bag: Path | str | None = None,
              namespaces: Sequence[str] | None = None, **options) -> ViewStats:
    """Write the view to an ``.rrd`` atomically; ``options`` go to :func:`build_view`."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f'.{output.name}.', suffix='.tmp',
                                    dir=output.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    recording = rr.RecordingStream(APPLICATION_ID)
    try:
        recording.save(tmp)
        stats = build_view(recording, input_bag, predictions_bag, namespaces, **options)
        recording.flush()
        recording.disconnect()
        with tmp.open('rb') as stream:
            os.fsync(stream.fileno())
        tmp.chmod(0o644)
        tmp.replace(output)
    except BaseException:
        recording.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    stats.path = output
    return stats


def rrd_entity_rows(path: Path | str) -> dict[str, int]:
    """Read an ``.rrd`` back and return rows per entity path (no leading ``/``).

    Static rows (view coordinates, fill mode) and Rerun's ``__properties`` are left out.
    """
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).stream().collect()
    rows: dict[str, int] = {}
    for line in store.summary().splitlines():
        parts = line.split()
        if len(parts) < 2 or not parts[1].startswith('rows='):
            continue
        entity = parts[0].lstrip('/')
        if entity.startswith('__') or 'static=True' in parts:
            continue
        rows[entity] = rows.get(entity, 0) + int(parts[1].split('=', 1)[1])
    return rows


# ----------------------------------------------------------------------------- live


class LiveView:
    """Log poses and predictions of live topics to a recording as they arrive.

    A sample is logged once its three joints of one stamp are in (older incomplete stamps
    are dropped); invalid messages are counted in ``bad``. Callbacks run on the executor
    that spins ``node``.
    """

    def __init__(self, node, recording: rr.RecordingStream, namespaces: Sequence[str], *,
                 ellipsoid_stride: int = DEFAULT_ELLIPSOID_STRIDE, every_n: int = 1) -> None:
        """Create the subscriptions on ``node`` (an rclpy Node)."""
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import String

        # Imported here: a first import of json_messages inside a callback hung the view.
        from msg_adapters import nanoseconds_from_stamp, position_from_pose_stamped
        from msg_adapters.json_messages import prediction_info_from_string
        from reach_ros.qos import subscription_qos_for_topic

        self._stamp_ns = nanoseconds_from_stamp
        self._position = position_from_pose_stamped
        self._info = prediction_info_from_string
        self.recording = recording
        self.stats = ViewStats()
        self.bad = 0
        self.ellipsoid_stride = ellipsoid_stride
        self.every_n = max(1, every_n)
        self._pending: dict[str, dict[int, dict[str, NDArray[np.float64]]]] = {}
        self._n_predictions: dict[str, int] = {}
        self.subscriptions = []
        for ns in ('/' + n.strip('/') for n in namespaces):
            self._pending[ns] = {}
            self._n_predictions[ns] = 0
            for joint in JOINTS:
                topic = f'{ns}/{joint}/pose'
                self.subscriptions.append(node.create_subscription(
                    PoseStamped, topic, lambda m, ns=ns, j=joint: self.on_pose(ns, j, m),
                    subscription_qos_for_topic(topic)))
            for tail, kind, callback in (('distribution', PointCloud2, self.on_distribution),
                                         ('info', String, self.on_info)):
                topic = f'{ns}/prediction/{tail}'
                self.subscriptions.append(node.create_subscription(
                    kind, topic, lambda m, ns=ns, cb=callback: cb(ns, m),
                    subscription_qos_for_topic(topic)))

    def _at(self, stamp_ns: int) -> None:
        self.recording.set_time(TIMELINE, timestamp=np.datetime64(int(stamp_ns), 'ns'))

    def on_pose(self, namespace: str, joint: str, msg) -> None:
        """Collect one joint; log the sample once its three joints are in."""
        try:
            _, position, _ = self._position(msg)
            stamp_ns = self._stamp_ns(msg.header.stamp)
        except MessageError:
            self.bad += 1
            return
        pending = self._pending[namespace]
        sample = pending.setdefault(stamp_ns, {})
        sample[joint] = position
        if len(sample) < len(JOINTS):
            return
        for older in [t for t in pending if t <= stamp_ns]:
            del pending[older]
        joints = np.stack([sample[j] for j in JOINTS])
        base = entity_namespace(namespace)
        self._at(stamp_ns)
        self.recording.log(f'{base}/observed/joints',
                           rr.Points3D(joints, colors=POINT_COLORS, radii=0.012))
        self.recording.log(f'{base}/observed/arm',
                           rr.LineStrips3D([joints], colors=[ARM_COLOR], radii=0.005))
        self.stats.add(f'{base}/observed/joints')
        self.stats.add(f'{base}/observed/arm')

    def on_distribution(self, namespace: str, msg) -> None:
        """Log the predicted means and ellipsoids of one ``prediction/distribution``."""
        try:
            _, _, t_s, means, cov, points = distribution_from_point_cloud(msg)
        except MessageError:
            self.bad += 1
            return
        if not all(p in points for p in MEAN_POINTS):
            return
        self._n_predictions[namespace] += 1
        if (self._n_predictions[namespace] - 1) % self.every_n:
            return
        prediction = RecordedPrediction(self._stamp_ns(msg.header.stamp), 0, t_s,
                                        means, cov, points)
        base = entity_namespace(namespace)
        self._at(prediction.stamp_ns)
        for point_id in MEAN_POINTS:
            name = f'{base}/prediction/{JOINTS[point_id]}_mean'
            self.recording.log(name, rr.LineStrips3D(
                [means[:, prediction.point(point_id)]], colors=[POINT_COLORS[point_id]],
                radii=MEAN_RADIUS_M))
            self.stats.add(name)
        name = f'{base}/prediction/ellipsoids'
        self.recording.log(name, ellipsoids_from_prediction(means, cov, points,
                                                            stride=self.ellipsoid_stride))
        self.stats.add(name)

    def on_info(self, namespace: str, msg) -> None:
        """Log the phase and target probabilities of one ``prediction/info``."""
        try:
            info = self._info(msg)
        except MessageError:
            self.bad += 1
            return
        base = entity_namespace(namespace)
        self._at(nanoseconds_from_seconds(info.stamp_s))
        if info.phase is not None:
            self.recording.log(f'{base}/info/phase', rr.Scalars(info.phase))
            self.stats.add(f'{base}/info/phase')
        for target, probability in enumerate(info.target_probabilities):
            name = f'{base}/info/target_probability/{target}'
            self.recording.log(name, rr.Scalars(probability))
            self.stats.add(name)


def _live(node, args: argparse.Namespace, stopper) -> int:
    """Run the live view until the duration is over or a signal; finalise the sink."""
    import time

    from reach_ros.node_main import make_executor

    recording = rr.RecordingStream(APPLICATION_ID)
    tmp = None
    if args.save is not None:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f'.{args.save.name}.', suffix='.tmp',
                                        dir=args.save.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        recording.save(tmp)
    else:
        try:
            open_stream_sink(recording, args)
        except ViewError as err:
            print(f'reach_rerun: error: {err}', file=sys.stderr)
            return 2
    recording.log('/', rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    view = LiveView(node, recording, args.namespaces, ellipsoid_stride=args.ellipsoid_stride,
                    every_n=args.every_n)
    executor = make_executor('single', node.context)
    executor.add_node(node)
    deadline = (None if args.live_duration_s is None
                else time.monotonic() + args.live_duration_s)
    print(f'reach_rerun: live on {", ".join(args.namespaces)}'
          + (f' for {args.live_duration_s:g} s' if deadline else ' until SIGINT/SIGTERM'),
          flush=True)
    try:
        while not stopper.event.is_set() and node.context.ok():
            if deadline is not None and time.monotonic() >= deadline:
                break
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown(timeout_sec=1.0)
        try:
            recording.flush(timeout_sec=args.connect_timeout_s)
        except RuntimeError as err:
            print(f'reach_rerun: error: could not deliver to the viewer: {err}',
                  file=sys.stderr)
        recording.disconnect()
        if tmp is not None:
            with tmp.open('rb') as stream:
                os.fsync(stream.fileno())
            tmp.chmod(0o644)
            tmp.replace(args.save)
    _print_stats(view.stats, args.save, view.bad)
    return 0


DEFAULT_VIEWER_PORT = 9876


def viewer_url(value: str) -> str:
    """Return the gRPC proxy URL of ``--connect``: a bare port expands to the local proxy."""
    value = value.strip()
    if value.isdigit():
        port = int(value)
        if not 0 < port < 65536:
            raise ViewError(f'--connect: expected a port in 1..65535, got {value}')
        return f'rerun+http://127.0.0.1:{port}/proxy'
    if not re.match(r'^rerun(\+https?)?://[^/]+/proxy$', value):
        raise ViewError('--connect: expected a port or a URL like '
                        f'rerun+http://HOST:PORT/proxy, got {value!r}')
    return value


def viewer_executable() -> str:
    """Return the Rerun viewer to spawn: the one installed next to this interpreter, or PATH's."""
    import shutil

    local = Path(sys.executable).with_name('rerun')
    if local.is_file() and os.access(local, os.X_OK):
        return str(local)
    found = shutil.which('rerun')
    if found is None:
        raise ViewError('--spawn: no Rerun viewer found (rerun-sdk installs `rerun` next to '
                        'the Python interpreter); use --save FILE.rrd or --connect URL')
    return found


def open_stream_sink(recording: rr.RecordingStream, args: argparse.Namespace) -> str:
    """Point ``recording`` at ``--connect``'s proxy or at a spawned viewer; return the URL.

    Raises
    ------
    ViewError
        ``--spawn`` without a display or without a viewer executable; a malformed URL.

    """
    if args.connect is not None:
        url = viewer_url(args.connect)
        recording.connect_grpc(url)
        return url
    if sys.platform.startswith('linux') and not (os.environ.get('DISPLAY')
                                                 or os.environ.get('WAYLAND_DISPLAY')):
        raise ViewError('--spawn: no display (neither DISPLAY nor WAYLAND_DISPLAY is set), so '
                        'a viewer cannot open a window here; use --save FILE.rrd, or run '
                        '`rerun` where there is a display and stream to it with --connect '
                        'rerun+http://HOST:9876/proxy')
    rr.spawn(port=args.port, executable_path=viewer_executable(), recording=recording)
    return f'rerun+http://127.0.0.1:{args.port}/proxy'


def _print_stats(stats: ViewStats, path: Path | None, bad: int = 0) -> None:
    total = sum(stats.rows.values())
    where = f' -> {path}' if path else ' -> viewer'
    extra = f', {bad} bad message(s) dropped' if bad else ''
    print(f'reach_rerun: {total} rows on {len(stats.rows)} entities{where}{extra}', flush=True)
    for entity, rows in sorted(stats.rows.items()):
        print(f'  {entity}: {rows}')


# ----------------------------------------------------------------------------- command line


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_rerun',
        description='Log observed arms (from a pose bag) and recorded predictions (means, '
                    'covariance ellipsoids, target probabilities, phase) to Rerun on the '
                    'header-stamp timeline; save an .rrd or spawn a viewer.')
    parser.add_argument('bag', type=Path, nargs='?', default=None,
                        help='input pose bag (default: the bundled bags/ue_adl_adl003_adl008)')
    parser.add_argument('--predictions', type=Path, default=None, metavar='BAG',
                        help='recorded predictions bag (reach_record / reach_pipeline '
                             'OUT/predictions); default: observations only')
    parser.add_argument('--namespaces', nargs='+', default=None, metavar='NS',
                        help='namespaces to show (default: every one in the input bag)')
    parser.add_argument('--start-offset-s', type=float, default=0.0, metavar='S',
                        help="skip S s of observations after the bag's first stamp")
    parser.add_argument('--duration-s', type=float, default=None, metavar='S',
                        help='show at most S s of observations after the offset')
    parser.add_argument('--ellipsoid-stride', type=int, default=DEFAULT_ELLIPSOID_STRIDE,
                        metavar='K', help='ellipsoids at every K-th predicted step (default 5)')
    parser.add_argument('--every-n', type=int, default=1, metavar='N',
                        help='log every N-th prediction (default: 1 = all)')
    parser.add_argument('--live', action='store_true',
                        help='subscribe to live topics of --namespaces instead of reading bags '
                             '(ROS arguments after --ros-args)')
    parser.add_argument('--live-duration-s', type=float, default=None, metavar='S',
                        help='with --live: stop after S s (default: until SIGINT/SIGTERM)')
    sink = parser.add_mutually_exclusive_group()
    sink.add_argument('--save', type=Path, default=None, metavar='FILE.rrd',
                      help='write an .rrd file (headless)')
    sink.add_argument('--spawn', action='store_true',
                      help='spawn the Rerun viewer and stream to it (needs a display)')
    sink.add_argument('--connect', nargs='?', const=str(DEFAULT_VIEWER_PORT), default=None,
                      metavar='URL',
                      help='stream to a running viewer or gRPC proxy: a port or '
                           'rerun+http://HOST:PORT/proxy (default: the local viewer, '
                           f'port {DEFAULT_VIEWER_PORT})')
    parser.add_argument('--port', type=int, default=DEFAULT_VIEWER_PORT,
                        help=f'with --spawn: port of the viewer (default {DEFAULT_VIEWER_PORT})')
    parser.add_argument('--connect-timeout-s', type=float, default=10.0, metavar='S',
                        help='with --spawn/--connect: give up delivering after S s '
                             '(default 10)')
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command; return 0 on success, 2 on an error."""
    argv = sys.argv[1:] if argv is None else list(argv)
    from reach_tools.ros_common import split_ros_args

    parser = build_parser()
    args = parser.parse_args(split_ros_args(argv)[0])
    if args.save is None and not args.spawn and args.connect is None:
        parser.error('expected --save FILE.rrd, --spawn or --connect [URL]')
    if args.live:
        if not args.namespaces:
            parser.error('--live needs --namespaces')
        from reach_tools.ros_common import run_tool

        return run_tool('reach_rerun', ['reach_rerun', *argv], build_parser(), 'reach_rerun',
                        _live)
    if args.bag is None:
        from reach_tools.arm_report import default_bag_path
        args.bag = default_bag_path()
    try:
        start_ns = stop_ns = None
        if args.start_offset_s > 0.0 or args.duration_s is not None:
            with Reader(args.bag) as reader:
                first_ns = int(reader.start_time)
            start_ns = first_ns + nanoseconds_from_seconds(args.start_offset_s)
            if args.duration_s is not None:
                stop_ns = start_ns + nanoseconds_from_seconds(args.duration_s)
        options = dict(start_ns=start_ns, stop_ns=stop_ns,
                       ellipsoid_stride=args.ellipsoid_stride, every_n=args.every_n)
        if args.save is not None:
            stats = write_rrd(args.save, args.bag, args.predictions, args.namespaces, **options)
        else:
            recording = rr.RecordingStream(APPLICATION_ID)
            url = open_stream_sink(recording, args)
            try:
                stats = build_view(recording, args.bag, args.predictions, args.namespaces,
                                   **options)
                recording.flush(timeout_sec=args.connect_timeout_s)
            except RuntimeError as err:
                raise ViewError(f'could not deliver to the viewer at {url}: {err}') from err
            finally:
                recording.disconnect()
    except (ViewError, ReaderError, OSError) as err:
        print(f'reach_rerun: error: {err}', file=sys.stderr)
        return 2
    _print_stats(stats, stats.path)
    return 0


if __name__ == '__main__':
    sys.exit(main())
