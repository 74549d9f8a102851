"""Minimum hand-jerk motion (Flash & Hogan 1985): the one implementation of the package.

A reach that minimises the integrated squared jerk between two states is a quintic in
time. It serves three roles here: the normalised shape of a seed or fallback ProMP
(:func:`normalised_profile`), the completion of a conditioned prediction from the state
at the newest sample (:func:`quintic_from_velocity`, paper Sec. 4.3.2's completion) and
the minimum-jerk baseline (:func:`quintic`).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.errors import MinimumJerkError


def normalised_profile(phase: ArrayLike) -> NDArray[np.float64]:
    """Return ``s = 10 z^3 - 15 z^4 + 6 z^5`` of phases ``z`` clipped to [0, 1].

    The fraction of the way covered at phase ``z`` by a minimum-jerk reach from rest to
    rest; same shape as ``phase``.
    """
    z = np.clip(np.asarray(phase, dtype=float), 0.0, 1.0)
    return z ** 3 * (10.0 - 15.0 * z + 6.0 * z ** 2)


def _check_duration(duration_s: float) -> float:
    if not (duration_s > 0.0 and math.isfinite(duration_s)):
        msg = f'duration_s: expected a finite positive duration, got {duration_s!r}'
        raise MinimumJerkError(msg)
    return float(duration_s)


def quintic(start_m: ArrayLike, start_velocity_mps: ArrayLike,
            start_acceleration_mps2: ArrayLike, end_m: ArrayLike,
            duration_s: float, elapsed_s: ArrayLike) -> NDArray[np.float64]:
    """Evaluate the minimum-jerk quintic from a start state to an end point at rest.

    Beyond ``duration_s`` the end point is held.

    Parameters
    ----------
    start_m, start_velocity_mps, start_acceleration_mps2, end_m : array_like, shape (...)
        Boundary values, broadcastable to one shape.
    duration_s : float
        Movement time from the start state to the end point, s (> 0).
    elapsed_s : array_like, shape (m,)
        Times since the start state, s.

    Returns
    -------
    numpy.ndarray, shape (m, ...)

    Raises
    ------
    MinimumJerkError
        ``duration_s`` is not finite and positive.

    """
    big_t = _check_duration(duration_s)
    x0, v0, a0, xf = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (
        start_m, start_velocity_mps, start_acceleration_mps2, end_m)))
    tau = np.clip(np.asarray(elapsed_s, dtype=np.float64), 0.0, big_t)
    # p(t) = x0 + v0 t + a0 t^2 / 2 + c3 t^3 + c4 t^4 + c5 t^5 with p, p', p'' at T fixed.
    d = xf - x0 - v0 * big_t - 0.5 * a0 * big_t ** 2
    dv = -v0 - a0 * big_t
    da = -a0
    c3 = (10.0 * d - 4.0 * dv * big_t + 0.5 * da * big_t ** 2) / big_t ** 3
    c4 = (-15.0 * d + 7.0 * dv * big_t - da * big_t ** 2) / big_t ** 4
    c5 = (6.0 * d - 3.0 * dv * big_t + 0.5 * da * big_t ** 2) / big_t ** 5
    t = tau.reshape((-1,) + (1,) * x0.ndim)
    return (x0 + v0 * t + 0.5 * a0 * t ** 2 + c3 * t ** 3 + c4 * t ** 4 + c5 * t ** 5)


def quintic_from_velocity(start_m: NDArray[np.float64], start_velocity_mps: NDArray[np.float64],
                          end_m: NDArray[np.float64], duration_s: float,
                          elapsed_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`quintic` with zero start acceleration on flat vectors, as one product.

    The realtime completion's form: the powers of the clipped times times the six
    coefficients.

    Parameters
    ----------
    start_m, start_velocity_mps, end_m : numpy.ndarray, shape (D,)
    duration_s : float
        From the start state to the end point, s (> 0); beyond it the end is held.
    elapsed_s : numpy.ndarray, shape (m,)
        Times since the start state, s.

    Returns
    -------
    numpy.ndarray, shape (m, D)

    """
    big_t = _check_duration(duration_s)
    tau = np.minimum(np.maximum(elapsed_s, 0.0), big_t)
    d = end_m - start_m - start_velocity_mps * big_t
    dv = -start_velocity_mps
    coeffs = np.empty((6, start_m.size))
    coeffs[0], coeffs[1], coeffs[2] = start_m, start_velocity_mps, 0.0
    coeffs[3] = (10.0 * d - 4.0 * dv * big_t) / big_t ** 3
    coeffs[4] = (-15.0 * d + 7.0 * dv * big_t) / big_t ** 4
    coeffs[5] = (6.0 * d - 3.0 * dv * big_t) / big_t ** 5
    return np.vander(tau, 6, increasing=True) @ coeffs
