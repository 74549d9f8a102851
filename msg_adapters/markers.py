"""``visualization_msgs/MarkerArray`` of a predicted distribution, for RViz.

Per tracked point a line strip of the mean and, every ``ellipsoid_stride`` steps, a sphere
marker scaled and turned to the covariance's ellipsoid at ``probability`` (the chi-square
quantile with 3 degrees of freedom); diameters in m, at least
:data:`MIN_ELLIPSOID_DIAMETER_M`.
"""

from __future__ import annotations

import math
from typing import Sequence

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Quaternion
import numpy as np
from numpy.typing import ArrayLike, NDArray
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.cdr import double_sentinel, int_sentinel, serialized_template, stamp_ints
from msg_adapters.checks import (
    check_covariances, check_frame_id, check_means_and_covariances, check_points, DEFAULT_POINTS,
    POINT_NAMES,
)
from msg_adapters.errors import MessageError
from msg_adapters.stamps import nanoseconds_from_stamp, stamp_from_seconds

# chi-square quantile with 3 degrees of freedom at 0.95 (scipy.stats.chi2.ppf(0.95, 3)).
CHI2_3_95 = 7.814727903251178
MIN_ELLIPSOID_DIAMETER_M = 1e-4
_POINT_COLORS_RGB = ((0.12, 0.47, 0.71), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16))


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
    means, cov = check_means_and_covariances(means_m, covariances_m2, len(ids))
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
                sec=int_sentinel(2 * m), nanosec=int_sentinel(2 * m + 1)))
        i = 0
        markers = msg.markers[int(delete_all):]
        for j in range(len(ids)):
            line = markers[j * (1 + len(steps))]
            for point in line.points:
                point.x, point.y, point.z = (double_sentinel(i + c) for c in range(3))
                i += 3
            for sphere in markers[j * (1 + len(steps)) + 1:(j + 1) * (1 + len(steps))]:
                p, q, s = sphere.pose.position, sphere.pose.orientation, sphere.scale
                p.x, p.y, p.z, q.x, q.y, q.z, q.w, s.x, s.y, s.z = (
                    double_sentinel(i + c) for c in range(10))
                i += 10
        return msg, i, 2 * n_markers

    key = ('markers', header.frame_id, n_steps, ids, tuple(steps), probability, line_width_m,
           namespace, delete_all)
    template = serialized_template(key, build)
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
    return template.fill(doubles, np.tile(stamp_ints(np.array([stamp_ns])), n_markers))
