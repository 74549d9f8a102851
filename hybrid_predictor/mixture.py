"""Roll-outs of conditioned ProMPs as per-point covariance blocks, batched over targets.

:func:`rollout_point_blocks` evaluates only each point's 3x3 blocks (eq. 12 without
``Sigma_y``) as one GEMM with the block-diagonal part of ``Sigma_w``;
:func:`roll_out_targets` adds the minimum-jerk completion
(:meth:`hybrid_predictor.phase.PhaseEstimator.complete_minimum_jerk`) for all targets at
once; :func:`min_eigenvalue_below` checks the blocks' positive semi-definiteness.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_predictor.errors import PhaseEstimationError
from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP


def block_diagonal_weight_cov(promp: ProMP, group_size: int = 3) -> NDArray[np.float64]:
    """Return the point-diagonal blocks of ``Sigma_w`` as (K*K, G*g*g).

    Entry ``[k*K + l, (j*g + a)*g + b]`` = ``Sigma_w[(j*g + a)*K + k, (j*g + b)*K + l]``.
    """
    d, k, g = promp.n_dims, promp.n_basis, group_size
    n_groups = d // g
    cov = promp.weight_cov_.reshape(n_groups, g, k, n_groups, g, k)
    index = np.arange(n_groups)
    blocks = cov[index, :, :, index, :, :]   # (G, g, K, g, K)
    return blocks.transpose(2, 4, 0, 1, 3).reshape(k * k, n_groups * g * g)


def rollout_point_blocks(promp: ProMP, phases: ArrayLike, group_size: int = 3
                         ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return mean (n, D) m and blocks (n, D // g, g, g) m^2 at phases, as ``ProMP.rollout``.

    ``group_size`` g must divide ``promp.n_dims``; phases (n,) are clipped to [0, 1].
    """
    if group_size < 1 or promp.n_dims % group_size:
        msg = f'group_size: expected a divisor of n_dims={promp.n_dims}, got {group_size}'
        raise PhaseEstimationError(msg)
    phi = promp.basis(phases)
    n, k = phi.shape
    mean = promp.mean_from_basis(phi)
    outer = (phi[:, :, None] * phi[:, None, :]).reshape(n, k * k)
    blocks = outer @ block_diagonal_weight_cov(promp, group_size)
    n_groups = promp.n_dims // group_size
    return mean, blocks.reshape(n, n_groups, group_size, group_size)


# t^3..t^5 coefficients (times T^3..T^5) of a quintic from [d, -v T] (quintic_from_velocity).
_QUINTIC_FROM_GAPS = np.array([[10.0, -4.0], [-15.0, 7.0], [6.0, -3.0]])


def roll_out_targets(estimators: Sequence[PhaseEstimator], conditioned: Sequence[ProMP],
                     durations_s: Sequence[float], times_s: NDArray[np.float64],
                     group_size: int = 3) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Roll out and complete several targets' conditioned ProMPs on one time grid, batched.

    Per target j the same numbers as :func:`rollout_point_blocks` at phases
    ``min(times_s / durations_s[j], 1)`` then ``estimators[j].complete_minimum_jerk``.

    Parameters
    ----------
    estimators : sequence of PhaseEstimator
        Per target, the one whose MAP gave ``conditioned[j]``.
    conditioned : sequence of ProMP
        Batched if all share basis and ``n_dims`` (else one by one, same numbers).
    durations_s : sequence of float
        Per target, s.
    times_s : numpy.ndarray, shape (n,)
        Since the onset, after the newest sample, s.
    group_size : int

    Returns
    -------
    means_m : numpy.ndarray, shape (J, n, D)
    blocks_m2 : numpy.ndarray, shape (J, n, D // g, g, g)

    """
    first = conditioned[0]
    d, k, g = first.n_dims, first.n_basis, group_size
    n_targets, n = len(conditioned), times_s.size
    if any((c.n_dims, c.n_basis, c.basis_width) != (d, k, first.basis_width)
           for c in conditioned[1:]):
        return _roll_out_one_by_one(estimators, conditioned, durations_s, times_s, g)
    if g < 1 or d % g:
        msg = f'group_size: expected a divisor of n_dims={d}, got {g}'
        raise PhaseEstimationError(msg)
    durations = np.array([float(x) for x in durations_s])
    nows = np.array([e.elapsed_s for e in estimators])
    # Per target: n roll-out phases, now and +-1e-4 (as state_now), the end (phase 1).
    state_step = 1e-4
    phases = np.empty((n_targets, n + 4))
    phases[:, :n] = times_s[None, :] / durations[:, None]
    if not math.isfinite(float(phases[:, :n].sum())):
        msg = 'roll-out: expected finite phases, got NaN or Inf (check the durations)'
        raise PhaseEstimationError(msg)
    around = np.minimum(np.maximum(
        (nows / durations)[:, None] + np.array([-state_step, 0.0, state_step]), 0.0), 1.0)
    phases[:, n:n + 3] = around
    phases[:, n + 3] = 1.0
    phi = first.basis_unchecked(phases.reshape(-1)).reshape(n_targets, n + 4, k)
    weights = np.array([c.weight_mean_ for c in conditioned]).reshape(n_targets, d, k)
    points = phi @ weights.transpose(0, 2, 1)                        # (J, n + 4, D)
    mean = points[:, :n]
    # As block_diagonal_weight_cov, for every target.
    n_groups = d // g
    index = np.arange(n_groups)
    cov = np.array([c.weight_cov_ for c in conditioned]).reshape(
        n_targets, n_groups, g, k, n_groups, g, k)
    block_cov = cov[:, index, :, :, index, :, :]                     # (G, J, g, K, g, K)
    block_cov = block_cov.transpose(1, 3, 5, 0, 2, 4).reshape(
        n_targets, k * k, n_groups * g * g)
    rolled = phi[:, :n]
    outer = (rolled[:, :, :, None] * rolled[:, :, None, :]).reshape(n_targets, n, k * k)
    blocks = (outer @ block_cov).reshape(n_targets, n, n_groups, g, g)
    beta_list = [e.minimum_jerk_weight(float(now / duration))
                 for e, now, duration in zip(estimators, nows, durations)]
    if max(beta_list) <= 0.0:
        return mean, blocks
    # The completion's start state (as state_now).
    position = points[:, n + 1].copy()
    span = around[:, 2] - around[:, 0]
    ended = span <= 0.0
    divisor = np.where(ended, 1.0, span) * durations
    velocity = (points[:, n + 2] - points[:, n]) / divisor[:, None]
    # Past the end (phases clipped to 1) the mean is constant: velocity exactly 0.
    velocity[ended] = 0.0
    for j, (estimator, observed) in enumerate(
            zip(estimators, PhaseEstimator.observed_states(estimators))):
        if observed is not None:
            position[j, estimator.dims], velocity[j, estimator.dims] = observed
    end = points[:, n + 3]
    # Quintics (quintic_from_velocity) from each state to its end at the last time.
    remaining = [max(float(times_s[-1]) - float(now), e.min_step_s)
                 for now, e in zip(nows, estimators)]
    for value in remaining:
        if not (value > 0.0 and math.isfinite(value)):
            msg = f'duration_s: expected a finite positive duration, got {value!r}'
            raise PhaseEstimationError(msg)
    big_t = np.array(remaining)[:, None]
    tau = np.minimum(np.maximum(times_s[None, :] - nows[:, None], 0.0), big_t)
    coeffs = np.empty((n_targets, 6, d))
    coeffs[:, 0], coeffs[:, 1], coeffs[:, 2] = position, velocity, 0.0
    # [d, -v T] with d = end - p - v T: the quintic's last three coefficients times T^3..5.
    gaps = np.empty((n_targets, 2, d))
    np.multiply(velocity, big_t, out=gaps[:, 1])
    np.subtract(end - position, gaps[:, 1], out=gaps[:, 0])
    gaps[:, 1] *= -1.0
    t_powers = np.array([[t ** 3, t ** 4, t ** 5] for t in remaining])
    coeffs[:, 3:] = (_QUINTIC_FROM_GAPS @ gaps) / t_powers[:, :, None]
    # Powers 1, tau, ..., tau^5 (as numpy.vander).
    powers = np.empty((n_targets, n, 6))
    powers[..., 0] = 1.0
    powers[..., 1] = tau
    for p in range(2, 6):
        np.multiply(powers[..., p - 1], tau, out=powers[..., p])
    completion = powers @ coeffs                                     # (J, n, D)
    if min(beta_list) <= 0.0:
        # A target without the completion keeps its roll-out (diff 0, weight 0).
        off = np.array([b <= 0.0 for b in beta_list])
        completion[off] = mean[off]
    beta = np.array(beta_list)[:, None, None]
    diff = (completion - mean).reshape(n_targets, n, n_groups, g)
    mixed = (1.0 - beta) * mean + beta * completion
    spread = diff[..., :, None] * diff[..., None, :]
    blocks = blocks + (beta * (1.0 - beta))[..., None, None] * spread
    return mixed, blocks


def _roll_out_one_by_one(estimators: Sequence[PhaseEstimator], conditioned: Sequence[ProMP],
                         durations_s: Sequence[float], times_s: NDArray[np.float64],
                         group_size: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`roll_out_targets` for ProMPs of different bases: one target at a time."""
    means, blocks = [], []
    for estimator, promp, duration in zip(estimators, conditioned, durations_s):
        mean, block = rollout_point_blocks(promp, np.minimum(times_s / duration, 1.0),
                                           group_size)
        mean, block, _ = estimator.complete_minimum_jerk(times_s, mean, block, promp,
                                                         duration, group_size)
        means.append(mean)
        blocks.append(block)
    return np.stack(means), np.stack(blocks)


def min_eigenvalue_below(cov: NDArray[np.float64], tol: float) -> bool:
    """Return whether any symmetric 3x3 matrix in ``cov`` (..., 3, 3) has an eigenvalue < -tol.

    Vectorised LDL^T pivots of ``C + tol I`` (all positive iff every eigenvalue > -tol),
    accurate for ``tol`` > 0 well above ``eps * trace(C)`` (leading minors are not, for a
    rank-deficient C). Pivots are tested before dividing; NaN counts as below.
    """
    c = cov.reshape(-1, 9)
    xx, xy, xz, yy, yz, zz = c[:, 0], c[:, 1], c[:, 2], c[:, 4], c[:, 5], c[:, 8]
    d1 = xx + tol
    if not d1.min() > 0.0:
        return True
    l21, l31 = xy / d1, xz / d1
    d2 = yy + tol - l21 * xy
    if not d2.min() > 0.0:
        return True
    l32 = (yz - l31 * xy) / d2
    d3 = zz + tol - l31 * xz - l32 * l32 * d2
    return not d3.min() > 0.0
