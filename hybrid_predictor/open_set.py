"""Open-set target inference: a new-target component and end-point evidence (Sec. 4.3 extended).

The paper's predictor knows its targets. Online, the next reach may go somewhere no earlier
reach went, and the first reach of a session has no target at all. This module gives the
predictor a *new-target* mixture component and the evidence that weighs it against the
known targets. Pure code: numpy only.

New-target trajectory (:class:`NewTargetModel`)
    A minimum-jerk reach of unknown amplitude ``A`` and duration ``T`` along the current
    displacement from the start posture. ``A`` has the person's own reach length as prior
    (mean and scatter of earlier reaches; a population value before), ``T`` the duration
    model of ``A`` scaled by the person's own duration ratio. On a grid of durations the
    projected prefix gives ``A`` in closed form (linear least squares with the prior) and
    the grid weight by its marginal likelihood; the prediction is the grid mixture,
    moment-matched, with the angular scatter ``theta`` times the remaining travel across
    the direction. The elbow and the shoulder follow the wrist by fixed ratios (the
    fallback prior's).

End-point evidence (:func:`end_point_log_densities`)
    The fit's end point ``N(m, C)`` is read as the likelihood of where the target is: a
    known target ``j`` at ``x_j`` with end scatter ``s_j`` scores ``N(x_j; m, C + s_j^2 I)``,
    a new target, a priori about one reach length ``L`` from the start wrist ``w_0`` in any
    direction, scores ``N(m; w_0, C + L^2 I)``. Early, ``C`` is wide and the evidence says
    little; as the hand heads away from every known target the new one wins.

Prior
    A Dirichlet-process (Chinese restaurant) prior: after ``n`` learned reaches the next one
    goes to a new target with probability ``alpha / (n + alpha)``.

Posterior (:func:`open_set_posterior`)
    ``P(new) ∝ alpha / (n + alpha) E_new`` against ``P(known) ∝ n / (n + alpha) sum_j pi_j
    E_j`` (``pi_j`` the target prior, ``E`` the end-point evidence); the known targets share
    ``P(known)`` by their prefix likelihood (the ProMP evidence) times ``E_j``. The new
    component is judged by predictive likelihood, never by a threshold, so its weight rises
    exactly when the prefix heads where no known target lies, and an ambiguous prefix keeps
    the mixture wide.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from hybrid_predictor.errors import PipelineError
from hybrid_predictor.minimum_jerk import normalised_profile
from reach_common.settings import check_settings, setting


@dataclass(frozen=True)
class NewTargetConfig:
    """Open-set targets: the new-target component and its evidence (``open_set.*``)."""

    enabled: bool = setting(True, 'Add a new-target component to every prediction and weigh '
                                  'the targets by their end-point evidence')
    # 1: one imagined reach's worth; the first reach is surely new, the sixth 1 in 6.
    concentration: float = setting(1.0, 'Dirichlet-process concentration alpha: P(new) prior '
                                        '= alpha / (n + alpha) after n reaches', low=0.0,
                                   low_open=True)
    # Early in a reach the hand lifts: the displacement direction u(f) at a fraction f of
    # the travel departs from the final direction u_end by b exp(-decay f) on average (the
    # lift: b 0.54-0.62 towards +z, decay 1.9-2.5 in leave-one-subject-out fits on UE-ADL)
    # with an angular scatter theta exp(-decay f).
    # Both are fitted per person from the reaches seen (b's vertical part only); these
    # priors are worth one reach.
    lift_prior: tuple[float, ...] = setting((0.0, 0.0, 0.6), 'Prior b of the early '
                                            'direction offset u(0) - u_end, world frame')
    # 0.3 and 0.42: leave-one-subject-out fits of the within- and between-person scatter
    # (bench/bench_reach_direction.py: 0.29-0.32 and 0.40-0.44 over the folds), also the
    # open-world evaluation's choice in 7 of 8 folds (bench/bench_open_world.py).
    lift_scatter_prior_rad: float = setting(0.3, 'Least theta of the angular scatter of u(0) '
                                                 "around u_end + b, b the person's own",
                                            unit='rad', low=0.0, low_open=True)
    lift_between_rad: float = setting(0.42, 'Scatter of b between people: the direction '
                                            'scatter added while b is not yet learned',
                                      unit='rad', low=0.0)
    # Repetitions to one target set off along nearly the same path; 0.15 was chosen
    # leave-one-subject-out from 0.15, 0.25, 0.35 (bench/bench_open_world.py).
    path_scatter_rad: float = setting(0.15, 'Prior angular scatter of a reach around its '
                                            "target's mean path at the same distance, at the "
                                            "start (then the person's own)", unit='rad',
                                      low=0.0, low_open=True)
    lift_decay: float = setting(2.2, 'Decay of offset and scatter with the travelled fraction',
                                low=0.0)
    position_noise_m: float = setting(0.002, 'Position noise of the new-target prediction',
                                      unit='m', low=0.0, low_open=True)
    # Repetitions to one target end within a few centimetres of each other (UE-ADL).
    target_std_m: float = setting(0.03, "Prior of a target's end scatter per axis, worth one "
                                        'reach', unit='m', low=0.0, low_open=True)
    # The UE-ADL reaches travel 0.15-0.45 m (README table).
    population_length_m: float = setting(0.30, 'Reach length before the person has one',
                                         unit='m', low=0.0, low_open=True)
    population_length_std_m: float = setting(0.10, 'Scatter of reach lengths before the '
                                                   'person has two', unit='m', low=0.0,
                                             low_open=True)
    # A real reach's travel departs from a minimum-jerk profile by a few centimetres.
    profile_misfit_m: float = setting(0.02, 'RMS misfit of a minimum-jerk profile to the '
                                            'travel of a real reach', unit='m', low=0.0,
                                      low_open=True)
    n_durations: int = setting(9, 'Candidate durations of the new-target component', low=2)
    duration_spread: float = setting(0.4, 'Relative std of the duration around the duration '
                                          "model's", low=0.0, low_open=True)
    shoulder_ratio: float = setting(0.23, 'Shoulder over wrist displacement', low=0.0,
                                    high=1.0)
    elbow_ratio: float = setting(0.5, 'Elbow over wrist displacement', low=0.0, high=1.0)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`PipelineError` naming the first bad one."""
        check_settings(self, PipelineError, 'open_set.')
        lift = self.lift_prior
        if len(lift) != 3 or not all(math.isfinite(float(v)) for v in lift):
            msg = f'open_set.lift_prior: expected three finite numbers, got {lift!r}'
            raise PipelineError(msg)


def end_point_log_densities(end_mean_m: NDArray[np.float64], end_cov_m2: NDArray[np.float64],
                            targets_m: NDArray[np.float64], target_std_m: NDArray[np.float64],
                            start_wrist_m: NDArray[np.float64], length_m: float
                            ) -> NDArray[np.float64]:
    """Return the end-point evidence of every known target and of a new one, (k + 1,).

    The new-target fit's end ``N(end_mean, end_cov)`` read as a likelihood of the target's
    position ``x``: a known target ``j`` (scatter ``target_std_m[j]``) gets
    ``N(x_j; end_mean, end_cov + s_j^2 I)``, a new target, whose position has the prior
    ``N(start wrist, length^2 I)``, gets ``N(end_mean; start wrist, end_cov + length^2 I)``.
    """
    # Plain floats: a handful of 3x3 densities cost less than numpy's per-call overhead.
    c = [[float(v) for v in row] for row in end_cov_m2]
    m = [float(v) for v in end_mean_m]
    out = np.empty(targets_m.shape[0] + 1)
    for j, (point, spread) in enumerate(zip(targets_m.tolist(), target_std_m.tolist())):
        out[j] = _log_density_3d([p - q for p, q in zip(point, m)], c, spread * spread)
    out[-1] = _log_density_3d([p - float(q) for p, q in zip(m, start_wrist_m)], c,
                              length_m * length_m)
    return out


_LOG_2PI_3 = 3.0 * math.log(2.0 * math.pi)


def _log_density_3d(d: list[float], cov: list[list[float]], extra: float) -> float:
    """Return log N(d; 0, cov + extra I) for a 3-vector (closed-form cofactors)."""
    a, b, c = cov[0][0] + extra, cov[0][1], cov[0][2]
    e, f, i = cov[1][1] + extra, cov[1][2], cov[2][2] + extra
    c00, c01, c02 = e * i - f * f, c * f - b * i, b * f - c * e
    c11, c12, c22 = a * i - c * c, b * c - a * f, a * e - b * b
    det = a * c00 + b * c01 + c * c02
    if not det > 0.0:
        return -math.inf
    x0, x1, x2 = d
    quad = (c00 * x0 * x0 + c11 * x1 * x1 + c22 * x2 * x2
            + 2.0 * (c01 * x0 * x1 + c02 * x0 * x2 + c12 * x1 * x2))
    return -0.5 * (quad / det + math.log(det) + _LOG_2PI_3)


def direction_log_density(delta_m: NDArray[np.float64], direction: NDArray[np.float64],
                          noise_m: float, angle_std_rad: float) -> float:
    """Return the von Mises-Fisher log density of ``delta``'s direction around ``direction``.

    ``delta_m`` (3,) m, ``direction`` (3,) unit. Concentration ``kappa = |delta|^2 /
    (noise^2 + angle_std^2 |delta|^2)``: a displacement within the noise says nothing (the
    uniform density ``1 / (4 pi)``), a long one as much as the angular scatter allows. Per
    steradian.
    """
    distance2 = float(delta_m @ delta_m)
    kappa = distance2 / (noise_m ** 2 + angle_std_rad ** 2 * distance2)
    if kappa < 1e-9:
        return -math.log(4.0 * math.pi)
    cosine = float(delta_m @ direction) / math.sqrt(distance2)
    # log(kappa / (2 pi (1 - exp(-2 kappa)))) + kappa (cos - 1), stable for small kappa.
    return (math.log(kappa) - math.log(2.0 * math.pi) - math.log(-math.expm1(-2.0 * kappa))
            + kappa * (cosine - 1.0))


class DirectionTable:
    """Directions of a mean wrist path from its start, looked up by distance travelled.

    ``path_m`` (n, 3): a target's mean wrist from phase 0 to 1, whose early directions carry
    that target's own lift. :meth:`direction` returns the unit vector from the start to the
    first point at least ``distance_m`` away (the end beyond).
    """

    def __init__(self, path_m: NDArray[np.float64]) -> None:
        """Tabulate distances and directions of the path's points from its start."""
        offsets = np.asarray(path_m, dtype=np.float64)[1:] - path_m[0]
        distances = np.linalg.norm(offsets, axis=1)
        keep = distances > 1e-9
        if not keep.any():
            self.distances_m = np.zeros(1)
            self.directions = np.array([[1.0, 0.0, 0.0]])
            return
        self.distances_m = np.maximum.accumulate(distances[keep])
        self.directions = offsets[keep] / distances[keep, None]

    def direction(self, distance_m: float) -> NDArray[np.float64]:
        """Return the unit (3,) direction at ``distance_m`` from the start."""
        index = int(np.searchsorted(self.distances_m, distance_m))
        return self.directions[min(index, self.directions.shape[0] - 1)]


def path_angle_rad(wrist_m: NDArray[np.float64], table: DirectionTable, decay: float) -> float:
    """Return a reach's RMS angle from a mean path, scaled to the travel's start, rad.

    ``wrist_m`` (n, 3): the reach; at the travelled fractions ``f`` its displacement's
    direction is compared with ``table``'s at the same distance and the angle multiplied by
    ``exp(decay f)`` (the scatter's decay with the travel, as the evidence assumes).
    """
    travel = _travel_rows(wrist_m)
    if travel is None:
        return 0.0
    offsets, distances, rows = travel
    squares = []
    for fraction, row in zip(_LIFT_FRACTIONS, rows):
        u = offsets[row] / max(float(distances[row]), 1e-12)
        cosine = float(np.clip(u @ table.direction(float(distances[row])), -1.0, 1.0))
        squares.append((math.acos(cosine) * math.exp(decay * fraction)) ** 2)
    return math.sqrt(float(np.mean(squares)))


def open_set_posterior(prior: NDArray[np.float64], evidence: NDArray[np.float64],
                       end_log: NDArray[np.float64], path_log: NDArray[np.float64],
                       n_reaches: int, concentration: float
                       ) -> tuple[NDArray[np.float64], float]:
    """Return (P(target j | known) (k,), P(new)) as in the module doc.

    ``prior`` (k,) the target prior; ``evidence`` (k,) the known targets' posterior from the
    prefix likelihood (prior included); ``end_log`` and ``path_log`` (k + 1,) the end-point
    (:func:`end_point_log_densities`) and path (:func:`direction_log_density`) log
    densities, the new target's last. Known against new uses both; the known targets share
    their mass by ``evidence`` times the end-point evidence. ``k`` may be 0.
    """
    k = prior.size
    if k == 0:
        return np.empty(0), 1.0
    p_new_prior = concentration / (n_reaches + concentration)
    ends, paths, priors = end_log.tolist(), path_log.tolist(), prior.tolist()
    novelty = [a + b for a, b in zip(ends, paths)]
    top = max(novelty)
    known_mass = sum(p * math.exp(v - top) for p, v in zip(priors, novelty[:k]))
    log_known = math.log(max(1.0 - p_new_prior, 1e-300)) + math.log(max(known_mass, 1e-300))
    log_new = math.log(p_new_prior) + novelty[k] - top
    p_new = 1.0 / (1.0 + math.exp(min(log_known - log_new, 700.0)))
    best = max(ends[:k])
    within = [e * math.exp(v - best) for e, v in zip(evidence.tolist(), ends[:k])]
    total = sum(within)
    if total > 0.0 and math.isfinite(total):
        return np.array(within) / total, p_new
    return prior / prior.sum(), p_new


class NewTargetFit:
    """The new-target component fitted to one prefix (:meth:`NewTargetModel.fit`).

    Per candidate duration ``c``: weight ``w_c``, travel ``D_c`` (m) from the start wrist
    along the final direction ``u`` with variance ``V_c``; the end is ``w_0 + D_c u`` with
    the angular scatter ``theta`` across ``u``.

    Attributes
    ----------
    duration_s : float
        Expected duration from the onset, s.
    travel_m : float
        Expected travel of the wrist, m.

    """

    def __init__(self, config: NewTargetConfig, start: NDArray[np.float64],
                 now: NDArray[np.float64], direction: NDArray[np.float64], scatter_rad: float,
                 weights: NDArray[np.float64], durations_s: NDArray[np.float64],
                 onset_phases: NDArray[np.float64], now_s: float,
                 travel_m: NDArray[np.float64], travel_var_m2: NDArray[np.float64]) -> None:
        """Keep the grid posterior; see :meth:`NewTargetModel.fit`."""
        self.config = config
        self.start = start
        self.now = now
        self.direction = direction
        self.scatter_rad = scatter_rad
        self.weights = weights
        self.durations_s = durations_s
        self.onset_phases = onset_phases
        self.now_s = now_s
        self.travel_all_m = travel_m
        self.travel_var_m2 = travel_var_m2
        self.duration_s = float(weights @ durations_s)
        self.travel_m = float(weights @ travel_m)

    def end_distribution(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return the mean (3,) m and covariance (3, 3) m^2 of the wrist's end point.

        The candidates' ends ``w_0 + D_c u`` moment-matched: along ``u`` the travel's
        variance (within and between candidates), across it ``theta^2 E[D^2]``.
        """
        w, travel, u = self.weights, self.travel_all_m, self.direction
        mean_travel = float(w @ travel)
        var_travel = float(w @ self.travel_var_m2) + float(w @ (travel - mean_travel) ** 2)
        across = self.scatter_rad ** 2 * float(w @ travel ** 2)
        outer = np.outer(u, u)
        cov = (var_travel * outer + across * (np.eye(3) - outer)
               + self.config.position_noise_m ** 2 * np.eye(3))
        return self.start[2] + mean_travel * u, cov

    def roll_out(self, times_s: NDArray[np.float64]
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Return means (n, 3, 3) m and covariances (n, 3, 3, 3) m^2 at ``times_s`` (n,).

        Times in s since the onset, after the newest sample. Per candidate the wrist goes
        from the newest sample ``w`` to its end ``w_0 + D_c u`` on the rest of its
        minimum-jerk profile (fraction ``f_c(t)``, held past its end): ``w + f_c g + f_c D_c
        u`` with ``g = w_0 - w``; the candidates are moment-matched in closed form.
        """
        cfg = self.config
        tau0, durations, w = self.onset_phases, self.durations_s, self.weights
        future = np.clip(tau0[:, None] + times_s[None, :] / durations[:, None]
                         * (1.0 - tau0[:, None]), 0.0, 1.0)
        now_phase = np.clip(tau0 + self.now_s / durations * (1.0 - tau0), 0.0, 1.0)
        p_now = normalised_profile(now_phase)
        fraction = ((normalised_profile(future) - p_now[:, None])
                    / np.maximum(1.0 - p_now[:, None], 1e-9))              # (C, n)
        travel = self.travel_all_m[:, None]
        scaled = fraction * travel                                      # f_c D_c
        mean_f = w @ fraction                                           # (n,)
        mean_fd = w @ scaled
        var_f = w @ fraction ** 2 - mean_f ** 2
        var_fd = w @ scaled ** 2 - mean_fd ** 2
        cov_f_fd = w @ (fraction * scaled) - mean_f * mean_fd
        # The candidates' own end covariances carried by f_c^2.
        along = w @ (fraction ** 2 * self.travel_var_m2[:, None])
        across = self.scatter_rad ** 2 * (w @ (fraction ** 2 * travel ** 2))
        u = self.direction
        wrist_now = self.now[2]
        g = self.start[2] - wrist_now
        uu, gg, gu = np.outer(u, u), np.outer(g, g), np.outer(g, u)
        noise = cfg.position_noise_m ** 2 * np.eye(3)
        mean = wrist_now + mean_f[:, None] * g + mean_fd[:, None] * u
        cov = (np.maximum(var_f, 0.0)[:, None, None] * gg
               + cov_f_fd[:, None, None] * (gu + gu.T)
               + (np.maximum(var_fd, 0.0) + along)[:, None, None] * uu
               + across[:, None, None] * (np.eye(3) - uu) + noise)
        ratios = np.array([cfg.shoulder_ratio, cfg.elbow_ratio, 1.0])
        means = self.now[None] + ratios[None, :, None] * (mean - wrist_now)[:, None, :]
        covs = ((ratios ** 2)[None, :, None, None] * cov[:, None]
                + (1.0 - ratios ** 2)[None, :, None, None] * noise)
        return means, covs


@dataclass(frozen=True, eq=False)
class ReachHabits:
    """What a person's earlier reaches say about a new one (fitted by :func:`fit_habits`).

    Attributes
    ----------
    length_m, length_std_m : float
        Travel of the wrist, mean and scatter, m.
    duration_ratio : float
        Duration over the duration model's, mean.
    lift : numpy.ndarray, shape (3,)
        Early direction offset ``b`` (config ``lift_prior``).
    lift_scatter_rad : float
        Angular scatter ``theta`` of ``u(0)`` around ``u_end + b`` at the start of the
        travel, ``b``'s own uncertainty included, rad.

    """

    length_m: float
    length_std_m: float
    duration_ratio: float
    lift: NDArray[np.float64]
    lift_scatter_rad: float


# Travelled fractions at which a finished reach's direction offsets are measured.
_LIFT_FRACTIONS = np.array([0.05, 0.1, 0.2, 0.3, 0.5, 0.7])


def _travel_rows(wrist_m: NDArray[np.float64]) -> tuple[NDArray, NDArray, NDArray] | None:
    """Return a reach's offsets (n, 3), distances (n,) and rows at the travelled fractions.

    ``wrist_m`` (n, 3) m; the rows (6,) are the first reaching each fraction of the total
    travel. None for a reach without travel.
    """
    offsets = wrist_m - wrist_m[0]
    distances = np.linalg.norm(offsets, axis=1)
    total = float(distances[-1])
    if total <= 1e-6:
        return None
    rows = np.minimum(np.searchsorted(np.maximum.accumulate(distances), _LIFT_FRACTIONS * total),
                      distances.size - 1)
    return offsets, distances, rows


def direction_offsets(wrist_m: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Return ``u(f) - u_end`` (6, 3) at the travelled fractions of a reach's wrist (n, 3).

    None for a reach without travel.
    """
    travel = _travel_rows(wrist_m)
    if travel is None:
        return None
    offsets, distances, rows = travel
    u_end = offsets[-1] / float(distances[-1])
    return offsets[rows] / np.maximum(distances[rows], 1e-12)[:, None] - u_end


def fit_habits(config: NewTargetConfig, lengths_m: Sequence[float],
               duration_ratios: Sequence[float],
               offsets: Sequence[NDArray[np.float64]]) -> ReachHabits:
    """Fit :class:`ReachHabits` to a person's reaches; each prior is worth one reach.

    ``offsets``: :func:`direction_offsets` of each reach.
    """
    n = len(lengths_m)
    length = float(np.mean(lengths_m)) if n else config.population_length_m
    scatter2 = config.population_length_std_m ** 2
    if n >= 2:
        scatter2 = (scatter2 + float(np.var(lengths_m)) * n) / (1.0 + n)
    ratio = float(np.mean(duration_ratios)) if len(duration_ratios) else 1.0
    lift = np.asarray(config.lift_prior, dtype=np.float64)
    theta2 = config.lift_scatter_prior_rad ** 2
    # The uncertainty of b itself shrinks as its reaches add up.
    between2 = config.lift_between_rad ** 2 / (1.0 + len(offsets))
    if offsets:
        grow = np.exp(config.lift_decay * _LIFT_FRACTIONS)[:, None]
        scaled = np.stack([o * grow for o in offsets])                  # (r, 6, 3)
        # Only the vertical part is learned: the horizontal bend of a path belongs to its
        # target, and a new target's may bend either way (it stays in the scatter).
        per_reach = scaled.mean(axis=1)                                  # (r, 3)
        lift = lift.copy()
        lift[2] = (lift[2] + per_reach[:, 2].sum()) / (1.0 + len(offsets))
        residual = float(((scaled - lift) ** 2).sum(axis=2).mean(axis=1).sum())
        # A new target's path may bend unlike any target the person reached: the scatter
        # across targets (the prior) is a floor, the person's own may only widen it.
        theta2 = max(theta2, (theta2 + residual) / (1.0 + len(offsets)))
    return ReachHabits(length, math.sqrt(scatter2), ratio, lift, math.sqrt(theta2 + between2))


class NewTargetModel:
    """A minimum-jerk reach of unknown length and duration towards a new target (module doc).

    Parameters
    ----------
    config : NewTargetConfig
    habits : ReachHabits
        The person's (or the priors').
    duration_s : float
        Prior duration of a reach of ``habits.length_m``, s.
    onset_speed_mps : float
        Wrist speed at which the onset is backdated: the grid's phase at the onset.

    """

    def __init__(self, config: NewTargetConfig, habits: ReachHabits, duration_s: float,
                 onset_speed_mps: float) -> None:
        """Build the duration grid around ``duration_s``."""
        self.config = config
        self.habits = habits
        self.length_m = habits.length_m
        # Log-spaced over +-2.5 relative std; the prior is log-normal around duration_s.
        z = np.linspace(-2.5, 2.5, config.n_durations)
        self.durations_s = float(duration_s) * np.exp(config.duration_spread * z)
        self.log_prior = -0.5 * z ** 2
        # Phase of the onset on each candidate: there the minimum-jerk speed
        # 30 A / T tau^2 (1 - tau)^2 is the onset speed (tau < 0.5).
        c = np.sqrt(np.minimum(onset_speed_mps * self.durations_s / (30.0 * self.length_m),
                               0.0625))
        self.onset_phases = 0.5 * (1.0 - np.sqrt(1.0 - 4.0 * c))
        # Per candidate: phase rate (1 - tau0) / T, profile at the onset, travel per A.
        self._rate = (1.0 - self.onset_phases) / self.durations_s
        self._base = normalised_profile(self.onset_phases)[:, None]
        self._span = 1.0 - self._base[:, 0]
        self._prior_precision = 1.0 / habits.length_std_m ** 2

    def fit(self, elapsed_s: NDArray[np.float64], wrist_m: NDArray[np.float64],
            start: NDArray[np.float64], now: NDArray[np.float64]) -> NewTargetFit:
        """Fit the travel and the duration grid's weights to the prefix.

        ``elapsed_s`` (m,) s since onset and ``wrist_m`` (m, 3): the samples since onset;
        ``start`` and ``now`` (3, 3): shoulder, elbow, wrist at the onset and the newest
        sample. The travelled distance ``|w_i - w_0|`` is fitted by ``A (p(tau_i) -
        p(tau_0))`` per candidate; the final direction is the displacement's minus the
        person's lift at the travelled fraction.
        """
        cfg, habits = self.config, self.habits
        offsets = wrist_m - start[2]
        along = np.sqrt(np.einsum('ij,ij->i', offsets, offsets))        # (m,)
        tau0, span = self.onset_phases, self._span
        phases = np.minimum(tau0[:, None] + self._rate[:, None] * elapsed_s[None, :], 1.0)
        basis = phases ** 3 * (10.0 - 15.0 * phases + 6.0 * phases ** 2) - self._base
        # A real reach departs from the profile smoothly, so its samples' misfits are
        # correlated: the prefix counts as one observation with the misfit's variance.
        noise2 = cfg.profile_misfit_m ** 2 * along.size
        prior_precision = self._prior_precision
        # Prior on the travel D = A span: N(length, length_std^2).
        sum_bb = np.einsum('ij,ij->i', basis, basis)
        sum_by = basis @ along
        precision = sum_bb / noise2 + prior_precision * span ** 2
        amplitude = (sum_by / noise2 + habits.length_m * span * prior_precision) / precision
        # sum (y - A b)^2 = y.y - 2 A b.y + A^2 b.b, per candidate.
        squares = float(along @ along) - 2.0 * amplitude * sum_by + amplitude ** 2 * sum_bb
        log_w = (-0.5 * squares / noise2
                 - 0.5 * (amplitude * span - habits.length_m) ** 2 * prior_precision
                 - 0.5 * np.log(precision) + self.log_prior)
        weights = np.exp(log_w - log_w.max())
        weights /= weights.sum()
        travel = np.maximum(amplitude * span, float(along[-1]))
        delta = now[2] - start[2]
        distance = math.sqrt(float(delta @ delta))
        fraction = min(distance / max(float(weights @ travel), 1e-9), 1.0)
        decay = math.exp(-cfg.lift_decay * fraction)
        if distance > 1e-9:
            heading = delta / distance - decay * habits.lift
        else:
            heading = -habits.lift
        norm = math.sqrt(float(heading @ heading))
        direction = heading / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
        # Before any travel the direction is unknown: the scatter is capped at pi / 2.
        scatter = min(habits.lift_scatter_rad * decay, 0.5 * math.pi)
        return NewTargetFit(cfg, start, now, direction, scatter, weights, self.durations_s,
                            tau0, float(elapsed_s[-1]), travel, span ** 2 / precision)
