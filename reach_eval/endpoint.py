"""End point of the coming reach from the person's earlier reaches of the same task.

Estimators, a study comparing them (:func:`end_study`, ``docs/tuning/evaluation.md``), and
:func:`condition_end`, which pins a ProMP's end (``OursConfig.end_estimator``). The k-th end
is estimated from the earlier ends ``e_1 .. e_{k-1}``, oldest first (Sec. 4.3.2's data
storage; ``e_1`` is the seed's known target):

- ``mean``: ``sum e_j / (k - 1)`` (what the ProMP's mean end converges to);
- ``ewma``: exponentially weighted mean, weight ``decay ** (k - 1 - j)`` (recency);
- ``last``: ``e_{k-1}``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.promp import ProMP
from reach_eval.errors import EvaluationError

END_ESTIMATORS = ('mean', 'ewma', 'last')


class TrialLike(Protocol):
    """What :func:`end_study` reads of a trial (an ``evaluation.ReachTrial``)."""

    subject: str
    t_s: NDArray[np.float64]
    joints_m: NDArray[np.float64]

    def cut_index(self, fraction: float) -> int:
        """Return the last prefix sample for ``fraction`` of the window observed."""


def check_ends(ends_m: ArrayLike, name: str = 'ends_m') -> NDArray[np.float64]:
    """Return ``ends_m`` as a finite (n >= 1, D) float array or raise EvaluationError."""
    ends = np.asarray(ends_m, dtype=np.float64)
    if ends.ndim != 2 or ends.shape[0] < 1 or ends.shape[1] < 1:
        msg = f'{name}: expected shape (n >= 1, D), got {ends.shape}'
        raise EvaluationError(msg)
    if not np.all(np.isfinite(ends)):
        msg = f'{name}: expected finite values, got NaN or Inf'
        raise EvaluationError(msg)
    return ends


def estimate_end(ends_m: ArrayLike, method: str = 'mean', decay: float = 0.3
                 ) -> NDArray[np.float64]:
    """Estimate the next reach's end from the earlier ends (module docstring).

    ``ends_m`` (n, D), oldest first, m; returns (D,). ``decay`` in (0, 1] is the ``ewma``
    weight ratio of successive ends (1: the mean; towards 0: the last).
    """
    ends = check_ends(ends_m)
    if method == 'mean':
        return ends.mean(axis=0)
    if method == 'last':
        return ends[-1].copy()
    if method == 'ewma':
        if not (isinstance(decay, (int, float, np.floating)) and 0.0 < decay <= 1.0):
            msg = f'decay: expected a value in (0, 1], got {decay!r}'
            raise EvaluationError(msg)
        weights = float(decay) ** np.arange(ends.shape[0] - 1, -1, -1, dtype=np.float64)
        return weights @ ends / weights.sum()
    msg = f'method: expected one of {END_ESTIMATORS!r}, got {method!r}'
    raise EvaluationError(msg)


def spatial_offset(paths_m: Sequence[ArrayLike], point_m: ArrayLike) -> NDArray[np.float64]:
    """Mean offset of ``point_m`` from the nearest point of each earlier path, m.

    Needs no timing (the phase at the cut is unknown online). Paths (n_i, 3), point (3,).
    """
    point = np.asarray(point_m, dtype=np.float64).reshape(-1)
    if not paths_m:
        msg = 'paths_m: expected at least one earlier path, got none'
        raise EvaluationError(msg)
    offsets = []
    for path in paths_m:
        path = check_ends(path, 'paths_m[i]')
        if path.shape[1] != point.size:
            msg = f'paths_m: expected {point.size} columns, got {path.shape[1]}'
            raise EvaluationError(msg)
        offsets.append(point - path[int(np.argmin(np.linalg.norm(path - point, axis=1)))])
    return np.mean(offsets, axis=0)


def condition_end(promp: ProMP, end_m: ArrayLike, dims: Sequence[int],
                  end_std_m: float) -> ProMP:
    """Return ``promp`` conditioned on its end (phase 1) at ``end_m`` (a pinned end).

    Eq. 10-11 at phase 1 on coordinates ``dims`` with ``Sigma_y = end_std_m^2 I``
    (``end_m`` shape (len(dims),), m; ``end_std_m > 0``). The result shares ``promp``'s
    demonstrations read-only, so the minimum-jerk weight ``kappa / (kappa + n)`` still
    counts them; it refuses ``update`` (update ``promp`` itself).
    """
    if not (isinstance(end_std_m, (int, float, np.floating)) and math.isfinite(end_std_m)
            and end_std_m > 0.0):
        msg = f'end_std_m: expected a finite positive std, got {end_std_m!r}'
        raise EvaluationError(msg)
    dims = list(dims)
    end = check_ends(np.asarray(end_m, dtype=np.float64).reshape(1, -1), 'end_m')
    if end.shape[1] != len(dims):
        msg = f'end_m: expected {len(dims)} values (one per dim), got {end.shape[1]}'
        raise EvaluationError(msg)
    pinned = promp.condition_position(np.ones(1), end, dims=dims, noise_std_m=float(end_std_m))
    pinned.demo_weights_ = promp.demo_weights_
    pinned.demo_durations_s_ = promp.demo_durations_s_
    return pinned


def _relative(ends: NDArray[np.float64], anchors: NDArray[np.float64],
              anchor_now: NDArray[np.float64]) -> NDArray[np.float64]:
    return (ends - anchors).mean(axis=0) + anchor_now


def end_study(sequences: Mapping[Any, Sequence[TrialLike]], fraction: float = 0.3,
              groups: Mapping[str, Iterable[str]] | None = None, point: int = 2,
              decays: Sequence[float] = (0.3, 0.5, 0.7),
              gains: Sequence[float] = (0.25, 0.5)) -> dict[str, dict[str, Any]]:
    """Measure end-point estimators: predict each trial's end (k >= 2) from trials < k.

    Error: distance (cm) of each estimate from the true end of ``point`` (0 shoulder,
    1 elbow, 2 wrist), per subject group (default one group ``all``) and k.

    Parameters
    ----------
    sequences : mapping
        ``key -> trials k = 1..`` in recorded order (``evaluation.load_sequences``).
    fraction : float
        Fraction of the current trial observed (for the estimators that read the cut).
    gains : sequence of float
        Of the spatial-offset estimator ``mean + gain * spatial_offset``.

    Returns
    -------
    dict
        estimator -> group -> ``{'mean_cm': float, 'n': int, 'per_k': {k: cm}}``.

    """
    if groups is None:
        groups = {'all': sorted({t.subject for trials in sequences.values() for t in trials})}
    member = {s: g for g, subjects in groups.items() for s in subjects}
    errors: dict[str, dict[str, list[tuple[int, float]]]] = {}
    for trials in sequences.values():
        for position in range(1, len(trials)):
            current = trials[position]
            group = member.get(current.subject)
            if group is None:
                continue
            earlier = trials[:position]
            cut = current.cut_index(fraction)
            ends = np.array([t.joints_m[-1, point] for t in earlier])
            start_shoulders = np.array([t.joints_m[0, 0] for t in earlier])
            start_points = np.array([t.joints_m[0, point] for t in earlier])
            cut_shoulders = np.array([t.joints_m[t.cut_index(fraction), 0] for t in earlier])
            mean = ends.mean(axis=0)
            estimates = {'mean': mean, 'last': ends[-1], 'seed': ends[0]}
            for decay in decays:
                estimates[f'ewma {decay:g}'] = estimate_end(ends, 'ewma', decay)
            relative = {
                'shoulder at start': _relative(ends, start_shoulders, current.joints_m[0, 0]),
                'shoulder at cut': _relative(ends, cut_shoulders, current.joints_m[cut, 0]),
                'start position': _relative(ends, start_points, current.joints_m[0, point])}
            for name, value in relative.items():
                estimates[f'relative to {name}'] = value
                for weight in (0.25, 0.5):
                    estimates[f'mean + {weight:g} (relative to {name} - mean)'] = (
                        mean + weight * (value - mean))
            offset = spatial_offset([t.joints_m[:, point] for t in earlier],
                                    current.joints_m[cut, point])
            for gain in gains:
                estimates[f'mean + {gain:g} spatial offset at the cut'] = mean + gain * offset
            truth = current.joints_m[-1, point]
            for name, value in estimates.items():
                errors.setdefault(name, {}).setdefault(group, []).append(
                    (position + 1, 100.0 * float(np.linalg.norm(value - truth))))
    out: dict[str, dict[str, Any]] = {}
    for name, per_group in errors.items():
        out[name] = {}
        for group, rows in per_group.items():
            table = np.array(rows)
            out[name][group] = {
                'mean_cm': float(table[:, 1].mean()), 'n': int(table.shape[0]),
                'per_k': {int(k): float(table[table[:, 0] == k, 1].mean())
                          for k in np.unique(table[:, 0])}}
    return out
