"""Checks of the arrays that go into or come out of messages, shared by the adapters.

Positions (m), step times (s, strictly increasing), covariances (m^2, symmetric positive
semi-definite to :data:`COVARIANCE_REL_TOL` of the trace) and tracked point ids
(0 = shoulder, 1 = elbow, 2 = wrist). Every check raises a
:class:`~msg_adapters.errors.MessageError` subclass stating expected and actual values.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from msg_adapters.errors import MessageError

POINT_NAMES = ('shoulder', 'elbow', 'wrist')
DEFAULT_POINTS = (0, 1, 2)

# Covariance checks: symmetric to REL * trace + ABS, eigenvalues >= -(REL * trace + ABS).
COVARIANCE_REL_TOL = 1e-9
COVARIANCE_ABS_TOL_M2 = 1e-18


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
    pos = float_array(positions_m, name)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise MessageError(f'expected {name} of shape (n, 3), got {pos.shape}')
    check_finite(pos, name)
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
    t = float_array(t_s, name)
    if t.ndim != 1 or (n_steps is not None and t.shape[0] != n_steps):
        expected = f'({n_steps},)' if n_steps is not None else '(n_steps,)'
        raise MessageError(f'expected {name} of shape {expected}, got {t.shape}')
    if t.shape[0] < min_steps:
        raise MessageError(f'expected at least {min_steps} step(s) in {name}, got {t.shape[0]}')
    check_finite(t, name)
    if t.size and t[0] < 0.0:
        raise MessageError(f'expected {name} >= 0 (s after the stamp), got {t[0]!r}')
    check_increasing(t, name)
    return t


def check_covariances(covariances_m2: ArrayLike,
                      name: str = 'covariances_m2') -> NDArray[np.float64]:
    """Validate 3x3 covariances: finite, symmetric, positive semi-definite.

    A matrix ``C`` passes if ``|C - C^T| <= tol`` element-wise and its smallest eigenvalue
    is ``>= -tol``, with ``tol = COVARIANCE_REL_TOL * trace(C) + COVARIANCE_ABS_TOL_M2``
    (round-off of a ProMP rollout passes; a sign error does not). The eigenvalue bound is
    checked by LDL^T pivots (:func:`_not_psd`), cheaper than an eigen-decomposition.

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
    cov = float_array(covariances_m2, name)
    if cov.ndim < 2 or cov.shape[-2:] != (3, 3):
        raise MessageError(f'expected {name} of shape (..., 3, 3), got {cov.shape}')
    check_finite(cov, name)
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
    check_psd(xx, xy, xz, yy, yz, zz, tol, cov.shape[:-2], name)
    return cov


def check_psd(xx, xy, xz, yy, yz, zz, tol, shape: tuple[int, ...], name: str) -> None:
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
        # The common case, every pivot positive, without the cost of np.errstate: each
        # pivot is tested before it divides.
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
    means, cov = check_means_and_covariances(means_m, covariances_m2, len(ids), t.shape[0])
    return t, means, cov, ids


def check_means_and_covariances(
        means_m: ArrayLike, covariances_m2: ArrayLike, n_points: int,
        n_steps: int | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Validate means (n_steps, n_points, 3) or (n_steps, n_points * 3) and covariances."""
    means = float_array(means_m, 'means_m')
    if means.ndim == 2 and means.shape[1] == n_points * 3:
        means = means.reshape(means.shape[0], n_points, 3)
    steps = 'n_steps' if n_steps is None else n_steps
    if (means.ndim != 3 or means.shape[1:] != (n_points, 3) or means.shape[0] < 1
            or (n_steps is not None and means.shape[0] != n_steps)):
        raise MessageError(
            f'expected means_m of shape ({steps}, {n_points}, 3) (n_steps, n_points, 3), '
            f'got {means.shape}')
    check_finite(means, 'means_m')
    cov = float_array(covariances_m2, 'covariances_m2')
    if cov.shape != (means.shape[0], n_points, 3, 3):
        raise MessageError(
            f'expected covariances_m2 of shape ({means.shape[0]}, {n_points}, 3, 3), got '
            f'{cov.shape}')
    check_covariances(cov)
    return means, cov


def check_message_type(msg: object, rclpy_type: type, ros_type: str,
                       error: type[MessageError] = MessageError) -> None:
    """Accept an rclpy message of ``rclpy_type`` or a rosbags message of ``ros_type``.

    The readers only use the fields, so messages deserialised by rosbags (bags, see
    :mod:`msg_adapters.bag_io`) are read the same way as live ones.
    """
    if isinstance(msg, rclpy_type) or getattr(msg, '__msgtype__', None) == ros_type:
        return
    found = getattr(msg, '__msgtype__', type(msg).__name__)
    raise error(f'expected a {ros_type} message, got {found}')


def float_array(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """Return ``value`` as a float64 array; refuse non-numeric (incl. bool) input."""
    arr = np.asarray(value)
    if arr.dtype.kind not in 'iuf':
        raise MessageError(f'expected numeric {name}, got dtype {arr.dtype}')
    return arr.astype(np.float64, copy=False)


def check_finite(arr: NDArray[np.float64], name: str) -> None:
    """Raise if ``arr`` holds NaN or Inf, naming the first index."""
    if not np.isfinite(arr).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise MessageError(f'expected finite {name}, got {arr[index]} at index {index}')


def check_increasing(t: NDArray, name: str) -> None:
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
