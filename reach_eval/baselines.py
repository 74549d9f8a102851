"""Baseline predictors of the remaining reach motion (the comparison of paper Sec. 5.2.2.1).

Every baseline sees the observed prefix of a reach (samples from the onset up to the cut)
and, for the learned ones, the earlier trials of the same person, arm and task (k >= 2).
It returns a :class:`PointPrediction`: mean positions of several points (e.g. elbow and
wrist) on its own time axis, from just after the cut to its predicted end.

- :func:`constant_velocity`: the velocity of the last ``n_last`` prefix samples (least
  squares slope), extrapolated linearly up to a given end time (the evaluation uses the
  true remaining duration: a horizon the baseline could not know, in its favour).
- :func:`minimum_jerk_from_state`: the Flash & Hogan (1985) minimum hand-jerk quintic from
  the state at the cut (position, velocity and, optionally, acceleration; default zero
  acceleration, see there) to an end point at rest, over a given remaining duration.
- :func:`template_prediction`: the mean of the earlier trials on normalised time (phase
  0 at onset, 1 at offset), read from the phase at the cut to 1, translated so that it
  starts at the observed point at the cut, on the earlier trials' mean duration.
- :func:`mp_promp_prediction`: movement_primitives' ProMP learned on the earlier trials
  (normalised time) and conditioned on the last observed point at the cut's phase.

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

# Step of the predicted time axes, s (the dataset's 100 Hz sampling).
DEFAULT_DT_S = 0.01


@dataclass(frozen=True, eq=False)
class PointPrediction:
    """A predicted remaining motion of ``P`` points.

    Attributes
    ----------
    times_s : numpy.ndarray, shape (m,)
        Strictly increasing times of the predicted steps, s (same clock as the prefix).
    mean_m : numpy.ndarray, shape (m, P, 3)
        Predicted mean positions, m.
    cov_m2 : numpy.ndarray, shape (m, P, 3, 3), or None
        Predicted covariance per point and step, m^2 (None for deterministic baselines).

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

    At least one step; if ``end_time_s <= cut_time_s`` the single step is
    ``cut_time_s + dt_s``.

    Returns
    -------
    numpy.ndarray, shape (m,)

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

    Parameters
    ----------
    times_s : array_like, shape (n,)
        Prefix times, s.
    positions_m : array_like, shape (n, P, 3) or (n, 3)
        Prefix positions, m.
    end_time_s : float
        End of the extrapolation (same clock), s.
    n_last : int
        Samples of the velocity fit (least-squares slope, >= 2).
    dt_s : float
        Step of the predicted time axis, s.

    Returns
    -------
    PointPrediction
        Starts at the last observed point, moves at the fitted velocity.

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

    Position: the last observed sample. Velocity and acceleration: a least-squares
    quadratic over the last ``n_fit`` samples, differentiated at the last time.

    Parameters
    ----------
    times_s : array_like, shape (n,)
    positions_m : array_like, shape (n, P, 3) or (n, 3)
    n_fit : int
        Samples of the fit (>= 3; fewer if the prefix is shorter, then linear for 2).

    Returns
    -------
    position_m, velocity_mps, acceleration_mps2 : numpy.ndarray, each shape (P, 3)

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

    Parameters
    ----------
    times_s : array_like, shape (n,)
    positions_m : array_like, shape (n, P, 3) or (n, 3)
        The observed prefix.
    end_m : array_like, shape (P, 3) or (3,)
        End point of each point, m.
    remaining_s : float
        Time from the cut to the end, s.
    n_fit : int
        Samples of the state estimate (:func:`state_at_cut`).
    use_acceleration : bool
        Start with the fitted acceleration; default False: start with zero acceleration
        (the acceleration of a short quadratic fit is noisy on real reaches).
    dt_s : float

    Returns
    -------
    PointPrediction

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

    Returns
    -------
    numpy.ndarray, shape (len(phases), P, 3) for positions (n, P, 3), or (len, 3)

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

    Parameters
    ----------
    earlier : sequence of (times_s (n_i,), positions_m (n_i, P, 3))
        Earlier trials, each from onset to offset.
    cut_time_s : float
        Time of the cut, s.
    cut_position_m : array_like, shape (P, 3)
        Observed position at the cut; the template is translated to start there.
    phase : float
        Phase of the cut in the template (the fraction of the reach observed), in [0, 1).
    n_phases : int
        Resolution of the normalised mean.
    dt_s : float

    Returns
    -------
    PointPrediction
        Over ``(1 - phase)`` times the earlier trials' mean duration.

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

    The ProMP (all ``P * 3`` coordinates) is learned by its EM (``imitate``) from the
    earlier trials resampled at ``n_phases`` normalised times in [0, 1]; it is conditioned
    on the observed position at the cut at ``t = phase`` with an observation covariance of
    ``position_std_m**2`` (the library's default 0 is singular with one demonstration), and
    its mean is read from ``phase`` to 1 on the earlier trials' mean duration.

    Parameters
    ----------
    earlier, cut_time_s, cut_position_m, phase, n_phases, dt_s
        As in :func:`template_prediction`.
    n_weights_per_dim : int
        Basis functions per coordinate of the library's ProMP.
    position_std_m : float
        Std of the conditioning observation, m.

    Returns
    -------
    PointPrediction
        With the conditioned ProMP's per-point covariance.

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
