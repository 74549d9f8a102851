"""A slow, general phase estimator: the test oracle of ``hybrid_predictor.phase.PhaseEstimator``.

The same model (module docstring of :mod:`hybrid_predictor.phase`) computed the plain way:
the full (D*K)^2 posterior precision of all weights per candidate duration with the
observations added by ``add_observation_information``, numpy's batched Cholesky, the
conditioned ProMP by an explicit inverse, the completion's velocity by ``polyfit`` and
its quintic by :func:`hybrid_predictor.minimum_jerk.quintic`. No checks beyond the shapes:
tests feed it valid input.
"""

import math

import numpy as np
from scipy.linalg.lapack import dtrtrs

from hybrid_predictor.minimum_jerk import quintic
from hybrid_predictor.phase import PhaseEstimate, Prediction
from hybrid_predictor.promp import (
    add_observation_information, group_blocks, inverse_from_cholesky,
)


class ReferencePhaseEstimator:
    """Duration posterior and prediction of the remainder; PhaseEstimator's arguments."""

    def __init__(self, promp, onset_time_s, *, dims=None, n_candidates=15, span_sd=3.0,
                 min_duration_s=0.1, noise_std_m=None, evidence_weight=1.0, min_step_s=0.01,
                 minimum_jerk_kappa=1.0, minimum_jerk_rise=2.0, state_n_fit=9):
        self.promp, self.onset_time_s = promp, float(onset_time_s)
        self.dims = np.arange(promp.n_dims) if dims is None else np.asarray(dims)
        noise = (promp.noise_std_per_dim_m if noise_std_m is None
                 else np.broadcast_to(np.asarray(noise_std_m, float), (promp.n_dims,)))
        self.inv_var = 1.0 / np.asarray(noise, float)[self.dims] ** 2
        self.evidence_weight, self.min_step_s = evidence_weight, min_step_s
        self.kappa, self.rise = minimum_jerk_kappa, minimum_jerk_rise
        self.state_n_fit = state_n_fit
        mu_t, sd_t = promp.duration_mean_s_, promp.duration_std_s_
        low = max(min_duration_s, mu_t - span_sd * sd_t)
        self.durations_s = np.linspace(low, max(mu_t + span_sd * sd_t, low + min_step_s),
                                       n_candidates)
        self.log_prior = -0.5 * ((self.durations_s - mu_t) / sd_t) ** 2
        self.times = np.empty(0)
        self.positions = np.empty((0, self.dims.size))

    def add_samples(self, times_s, positions_m):
        self.times = np.concatenate([self.times, np.asarray(times_s, float) - self.onset_time_s])
        self.positions = np.concatenate([self.positions, np.asarray(positions_m, float)])

    def add_sample(self, time_s, position_m):
        self.add_samples([time_s], np.asarray(position_m, float)[None, :])

    def _factors(self):
        """Per candidate: Cholesky factor of the posterior precision and ``L^-1 eta``."""
        precision, precision_mean = self.promp.weight_precision()
        n_cand, k = self.durations_s.size, self.promp.n_basis
        phi = self.promp.basis((self.times[None, :] / self.durations_s[:, None]).reshape(-1))
        phi = phi.reshape(n_cand, self.times.size, k)
        lam = np.broadcast_to(precision, (n_cand,) + precision.shape).copy()
        eta = np.broadcast_to(precision_mean, (n_cand, precision_mean.size)).copy()
        add_observation_information(lam, eta, phi.transpose(0, 2, 1) @ phi,
                                    phi.transpose(0, 2, 1) @ self.positions, self.dims,
                                    self.inv_var, k)
        lower = np.linalg.cholesky(lam)
        whitened = np.stack([dtrtrs(lower[c], eta[c], lower=1)[0] for c in range(n_cand)])
        return lower, whitened

    def estimate(self):
        lower, whitened = self._factors()
        precision, precision_mean = self.promp.weight_precision()
        const = -np.linalg.slogdet(precision)[1] + self.promp.weight_mean_ @ precision_mean
        m = self.times.size
        quad = (float((self.positions ** 2 * self.inv_var).sum()) + const
                - np.einsum('ij,ij->i', whitened, whitened))
        log_lik = -0.5 * (m * self.dims.size * math.log(2.0 * math.pi)
                          - m * np.log(self.inv_var).sum()
                          + 2.0 * np.log(np.diagonal(lower, axis1=1, axis2=2)).sum(axis=1)
                          + quad)
        log_post = self.evidence_weight * log_lik + self.log_prior
        post = np.exp(log_post - log_post.max())
        post /= post.sum()
        best = int(np.argmax(log_post))
        t_mean = float(post @ self.durations_s)
        elapsed = self.times[-1]
        return PhaseEstimate(
            elapsed_s=elapsed, durations_s=self.durations_s, posterior=post,
            log_likelihood=log_lik, duration_map_s=float(self.durations_s[best]),
            duration_mean_s=t_mean,
            duration_std_s=math.sqrt(float(post @ (self.durations_s - t_mean) ** 2)),
            phase_map=min(elapsed / self.durations_s[best], 1.0),
            phase_mean=min(elapsed / t_mean, 1.0), remaining_s=t_mean - elapsed, n_samples=m)

    def _conditioned(self, lower, whitened):
        mean = dtrtrs(lower, whitened, lower=1, trans=1)[0]
        return self.promp.with_weight_distribution(mean, inverse_from_cholesky(lower))

    def predict(self, n_steps=100, group_size=3, *, mixture=False, min_weight=1e-3):
        estimate = self.estimate()
        lower, whitened = self._factors()
        best = int(np.argmax(estimate.posterior))
        conditioned = self._conditioned(lower[best], whitened[best])
        duration = estimate.duration_mean_s if mixture else estimate.duration_map_s
        now = max(estimate.elapsed_s, 0.0)
        end = max(duration, now + self.min_step_s)
        times = now + (end - now) * np.arange(1, n_steps + 1) / n_steps
        phases = np.minimum(times / duration, 1.0)
        if not mixture:
            mean, blocks = conditioned.rollout(phases, group_size)
        else:
            used = np.flatnonzero(estimate.posterior >= min(min_weight,
                                                            estimate.posterior[best]))
            weights = estimate.posterior[used] / estimate.posterior[used].sum()
            d = self.promp.n_dims
            mean, second = np.zeros((n_steps, d)), np.zeros((n_steps, d, d))
            for c, weight in zip(used, weights):
                member = self._conditioned(lower[c], whitened[c])
                z = np.minimum(times / self.durations_s[c], 1.0)
                member_mean = member.mean_trajectory(z)
                mean += weight * member_mean
                second += weight * (member.cov_blocks_from_basis(member.basis(z))
                                    + member_mean[:, :, None] * member_mean[:, None, :])
            blocks = group_blocks(second - mean[:, :, None] * mean[:, None, :], group_size)
        mean, blocks, beta = self.complete_minimum_jerk(times, mean, blocks, conditioned,
                                                        duration, group_size)
        return Prediction(times_s=times, phases=phases, mean_m=mean, cov_blocks_m2=blocks,
                          duration_s=duration, conditioned=conditioned,
                          minimum_jerk_weight=beta)

    def minimum_jerk_weight(self, phase=0.0):
        if self.kappa <= 0.0:
            return 0.0
        beta = self.kappa / (self.kappa + self.promp.n_demos_)
        return beta + (1.0 - beta) * min(max(phase, 0.0), 1.0) ** self.rise if self.rise else beta

    def state_now(self, conditioned, duration_s):
        now = max(self.times[-1], 0.0)
        z = np.clip(now / duration_s + np.array([-1e-4, 0.0, 1e-4]), 0.0, 1.0)
        around = conditioned.mean_trajectory(z)
        position = around[1].copy()
        velocity = ((around[2] - around[0]) / ((z[2] - z[0]) * duration_s) if z[2] > z[0]
                    else np.zeros_like(position))
        t, y = self.times[-self.state_n_fit:], self.positions[-self.state_n_fit:]
        position[self.dims] = y[-1]
        velocity[self.dims] = (np.polynomial.polynomial.polyfit(
            t - t[-1], y, 2 if t.size >= 3 else 1)[1] if t.size >= 2 and t[-1] > t[0] else 0.0)
        return position, velocity

    def complete_minimum_jerk(self, times_s, mean_m, cov_blocks_m2, conditioned, duration_s,
                              group_size=3):
        now = max(self.times[-1], 0.0)
        beta = self.minimum_jerk_weight(now / duration_s)
        if beta <= 0.0:
            return mean_m, cov_blocks_m2, 0.0
        position, velocity = self.state_now(conditioned, duration_s)
        end = conditioned.mean_trajectory(np.ones(1))[0]
        completion = quintic(position, velocity, np.zeros_like(position), end,
                             max(times_s[-1] - now, self.min_step_s), times_s - now)
        diff = (completion - mean_m).reshape(mean_m.shape[0], -1, group_size)
        blocks = cov_blocks_m2 + beta * (1.0 - beta) * diff[..., :, None] * diff[..., None, :]
        return (1.0 - beta) * mean_m + beta * completion, blocks, beta
