"""Baseline predictors of the remaining reach motion (the comparison of paper Sec. 5.2.2.1).

Each baseline sees the observed prefix (onset to cut) and, if learned, the earlier trials
of the same person, arm and task (k >= 2). It returns a :class:`PointPrediction` of P points
(e.g. elbow and wrist) from just after the cut to its predicted end. Positions are (n, P, 3)
or (n, 3), m; times s.

- :func:`constant_velocity`: least-squares velocity of the last samples, extrapolated to a
  given end (the evaluation passes the true end: in the baseline's favour).
- :func:`minimum_jerk_from_state`: Flash & Hogan (1985) quintic from the state at the cut to
  an end point at rest over a given remaining duration.
- :func:`template_prediction`: mean of the earlier trials on normalised time (0 onset,
  1 offset) from the cut's phase on, translated to the observed cut point.
- :func:`mp_promp_prediction`: movement_primitives' ProMP of the earlier trials, conditioned
  on the cut point at the cut's phase.

Pure code: numpy (movement_primitives only inside :func:`mp_promp_prediction`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.minimum_jerk import quintic
from reach_eval.errors import BaselineError

# Step of the predicted time axes, s (the dataset's 100 Hz).
DEFAULT_DT_S = 0.01


@dataclass(frozen=True, eq=False)
class PointPrediction:
    """A predicted remaining motion of ``P`` points.

    Attributes
    ----------
    times_s : numpy.ndarray, shape (m,)
        Strictly increasing, s, the prefix's clock.
    mean_m : numpy.ndarray, shape (m, P, 3)
    cov_m2 : numpy.ndarray, shape (m, P, 3, 3), or None
        m^2; None for deterministic baselines.

    """

    times_s: NDArray[np.float64]
    mean_m: NDArray[np.float64]
    cov_m2: NDArray[np.float64] | None = None

    @property
    def end_time_s(self) -> float:
        """Predicted end of the movement, s."""
        return float(self.times_s[-1])


def future_times(cut_time_s: float, end_time_s: float,
                 dt_s: float = DEFAULT_DT_S) -> NDArray[np.float64]:
    """Return steps ``dt_s`` apart after ``cut_time_s`` ending exactly at ``end_time_s``.

    At least one step: ``cut_time_s + dt_s`` if ``end_time_s <= cut_time_s``.
    """
    if not (dt_s > 0.0 and math.isfinite(dt_s)):
        msg = f'dt_s: expected a finite positive step, got {dt_s!r}'
        raise BaselineError(msg)
    span = end_time_s - cut_time_s
    if not span > 0.0:
        return np.array([cut_time_s + dt_s])
    n = max(1, int(round(span / dt_s)))
    return cut_time_s + span * np.arange(1, n + 1) / n


def _check_prefix(times_s: ArrayLike, positions_m: ArrayLike,
                  min_samples: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    times = np.asarray(times_s, dtype=np.float64)
    positions = np.asarray(positions_m, dtype=np.float64)
    if positions.ndim == 2:
        positions = positions[:, None, :]
    if (times.ndim != 1 or positions.ndim != 3 or positions.shape[0] != times.shape[0]
            or positions.shape[2] != 3):
        msg = (f'prefix: expected times (n,) and positions (n, P, 3) or (n, 3), got '
               f'{times.shape} and {positions.shape}')
        raise BaselineError(msg)
    if times.shape[0] < min_samples:
        msg = f'prefix: expected at least {min_samples} samples, got {times.shape[0]}'
        raise BaselineError(msg)
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(positions))):
        msg = 'prefix: expected finite times and positions, got NaN or Inf'
        raise BaselineError(msg)
    if np.any(np.diff(times) <= 0.0):
        msg = 'prefix: expected strictly increasing times, got a non-increasing step'
        raise BaselineError(msg)
    return times, positions


def constant_velocity(times_s: ArrayLike, positions_m: ArrayLike, end_time_s: float, *,
                      n_last: int = 5, dt_s: float = DEFAULT_DT_S) -> PointPrediction:
    """Extrapolate the velocity of the last ``n_last`` prefix samples up to ``end_time_s``.

    The least-squares slope needs ``n_last >= 2``; the prediction starts at the last point.
    """
    if n_last < 2:
        msg = f'n_last: expected >= 2 samples, got {n_last!r}'
        raise BaselineError(msg)
    times, positions = _check_prefix(times_s, positions_m, 2)
    last_t = times[-n_last:]
    last_y = positions[-n_last:]
    centred = last_t - last_t.mean()
    velocity = np.tensordot(centred, last_y - last_y.mean(axis=0), axes=1) / float(
        centred @ centred)  # (P, 3) m/s
    future = future_times(float(times[-1]), end_time_s, dt_s)
    mean = positions[-1][None] + (future - times[-1])[:, None, None] * velocity[None]
    return PointPrediction(future, mean)


def state_at_cut(times_s: ArrayLike, positions_m: ArrayLike,
                 n_fit: int = 9) -> tuple[NDArray[np.float64], ...]:
    """Estimate position, velocity and acceleration at the last prefix sample.

    Position: the last sample; velocity, acceleration: a least-squares quadratic over the
    last ``n_fit >= 3`` samples (fewer if the prefix is shorter; linear for 2). Returns
    position_m, velocity_mps, acceleration_mps2, each (P, 3).
    """
    if n_fit < 3:
        msg = f'n_fit: expected >= 3 samples, got {n_fit!r}'
        raise BaselineError(msg)
    times, positions = _check_prefix(times_s, positions_m, 2)
    t = times[-n_fit:] - times[-1]
    y = positions[-n_fit:].reshape(t.size, -1)
    degree = 2 if t.size >= 3 else 1
    coeffs = np.polynomial.polynomial.polyfit(t, y, degree)  # (degree + 1, P*3)
    shape = positions.shape[1:]
    velocity = coeffs[1].reshape(shape)
    acceleration = (2.0 * coeffs[2] if degree == 2 else np.zeros_like(coeffs[1])).reshape(shape)
    return positions[-1].copy(), velocity, acceleration


def minimum_jerk_from_state(times_s: ArrayLike, positions_m: ArrayLike, end_m: ArrayLike,
                            remaining_s: float, *, n_fit: int = 9,
                            use_acceleration: bool = False,
                            dt_s: float = DEFAULT_DT_S) -> PointPrediction:
    """Predict by minimum jerk from the state at the cut to ``end_m`` in ``remaining_s``.

    ``end_m`` is (P, 3) or (3,); ``n_fit`` as in :func:`state_at_cut`. ``use_acceleration``
    is off by default: a short quadratic fit's acceleration is noisy on real reaches.
    """
    times, positions = _check_prefix(times_s, positions_m, 2)
    end = np.asarray(end_m, dtype=np.float64).reshape(positions.shape[1:])
    position, velocity, acceleration = state_at_cut(times, positions, n_fit)
    if not use_acceleration:
        acceleration = np.zeros_like(acceleration)
    future = future_times(float(times[-1]), float(times[-1]) + remaining_s, dt_s)
    mean = quintic(position, velocity, acceleration, end, max(remaining_s, dt_s),
                   future - times[-1])
    return PointPrediction(future, mean)


def resample_normalised(times_s: ArrayLike, positions_m: ArrayLike,
                        phases: ArrayLike) -> NDArray[np.float64]:
    """Resample a trajectory (onset first, offset last) at normalised phases in [0, 1].

    Returns shape (len(phases), P, 3) for positions (n, P, 3), or (len(phases), 3).
    """
    times = np.asarray(times_s, dtype=np.float64)
    positions = np.asarray(positions_m, dtype=np.float64)
    z = (times - times[0]) / (times[-1] - times[0])
    flat = positions.reshape(times.size, -1)
    query = np.clip(np.asarray(phases, dtype=np.float64), 0.0, 1.0)
    out = np.stack([np.interp(query, z, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape((query.size,) + positions.shape[1:])


def _check_earlier(earlier: Sequence[tuple[ArrayLike, ArrayLike]]) -> None:
    if len(earlier) < 1:
        msg = 'earlier: expected at least one earlier trial (k >= 2), got none'
        raise BaselineError(msg)


def template_prediction(earlier: Sequence[tuple[ArrayLike, ArrayLike]], cut_time_s: float,
                        cut_position_m: ArrayLike, phase: float, *, n_phases: int = 101,
                        dt_s: float = DEFAULT_DT_S) -> PointPrediction:
    """Predict by the time-normalised mean of the earlier trials, from the cut's phase on.

    The prediction lasts ``(1 - phase)`` times the earlier trials' mean duration.

    Parameters
    ----------
    earlier : sequence of (times_s (n_i,), positions_m (n_i, P, 3))
        Earlier trials, each from onset to offset.
    cut_position_m : array_like, shape (P, 3)
        Observed position at the cut; the template is translated to start there.
    phase : float
        Fraction of the reach observed at the cut, in [0, 1).
    n_phases : int
        Resolution of the normalised mean.
    """
    _check_earlier(earlier)
    if not 0.0 <= phase < 1.0:
        msg = f'phase: expected a value in [0, 1), got {phase!r}'
        raise BaselineError(msg)
    grid = np.linspace(0.0, 1.0, n_phases)
    mean = np.mean([resample_normalised(t, y, grid) for t, y in earlier], axis=0)
    duration = float(np.mean([np.asarray(t)[-1] - np.asarray(t)[0] for t, _ in earlier]))
    future = future_times(cut_time_s, cut_time_s + (1.0 - phase) * duration, dt_s)
    z = phase + (future - cut_time_s) / duration
    path = resample_normalised(grid, mean, z)
    start = resample_normalised(grid, mean, [phase])[0]
    cut = np.asarray(cut_position_m, dtype=np.float64).reshape(start.shape)
    return PointPrediction(future, path - start + cut)


def mp_promp_prediction(earlier: Sequence[tuple[ArrayLike, ArrayLike]], cut_time_s: float,
                        cut_position_m: ArrayLike, phase: float, *, n_weights_per_dim: int = 10,
                        n_phases: int = 101, position_std_m: float = 1e-3,
                        dt_s: float = DEFAULT_DT_S) -> PointPrediction:
    """Predict with movement_primitives' ProMP conditioned on the last observed point.

    Arguments as in :func:`template_prediction`. The ProMP (``n_weights_per_dim`` bases per
    coordinate) is learned by ``imitate`` on the earlier trials at ``n_phases`` normalised
    times and conditioned at ``t = phase`` with observation std ``position_std_m`` (m; the
    library's default 0 is singular with one demonstration).
    """
    from movement_primitives.promp import ProMP as MpProMP

    _check_earlier(earlier)
    if not 0.0 <= phase < 1.0:
        msg = f'phase: expected a value in [0, 1), got {phase!r}'
        raise BaselineError(msg)
    grid = np.linspace(0.0, 1.0, n_phases)
    demos = [resample_normalised(t, y, grid) for t, y in earlier]
    shape = demos[0].shape[1:]
    n_dims = int(np.prod(shape))
    model = MpProMP(n_dims, n_weights_per_dim)
    model.imitate([grid] * len(demos), [d.reshape(n_phases, n_dims) for d in demos])
    cut = np.asarray(cut_position_m, dtype=np.float64).reshape(n_dims)
    conditioned = model.condition_position(cut, y_cov=position_std_m ** 2 * np.eye(n_dims),
                                           t=phase, t_max=1.0)
    duration = float(np.mean([np.asarray(t)[-1] - np.asarray(t)[0] for t, _ in earlier]))
    future = future_times(cut_time_s, cut_time_s + (1.0 - phase) * duration, dt_s)
    z = np.clip(phase + (future - cut_time_s) / duration, 0.0, 1.0)
    mean = conditioned.mean_trajectory(z).reshape((future.size,) + shape)
    return PointPrediction(future, mean)
