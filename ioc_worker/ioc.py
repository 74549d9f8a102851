"""Inverse optimal control as a bi-level optimisation (paper Sec. 3.2.3, eq. 2, 7, 8).

Lower level: the composite-cost OCP of :mod:`ioc_worker.ocp` (eq. 5) for weights alpha.
Upper level: ``min_alpha D(t*_alpha, t_obs)`` (eq. 8), the DTW distance of optimal and
observed relative end-effector trajectories, by scipy's COBYQA (a derivative-free
trust-region method like CONDOR, the paper's optimiser).

As in the paper, the joint-jerk weight is fixed to 1, the others searched in [0, 1] from
(HJ, JJ, TC, Geo, Enr) = (0.5, 1, 0.5, 0.5, 0.5); a weight ending at 1 ("exceeding" the fixed
one) restarts the run with it fixed instead. Three runs (initial radii 0.15, 0.3, 0.45) run
in parallel, the best is kept, alpha* is normalised to sum 1. Search solves are warm started
from the nearest solved weights at a loose tolerance (``IocConfig.search_tol``); alpha* and
the identifiability report are solved again at the OCP's own.

Scale factors S (eq. 6) come once per reach from the single-cost optima in balancing form
(``S_i = J_JJ,max / J_i,max``, :meth:`ioc_worker.ocp.ReachingOcp.scale_factors`), so weights
in [0, 1] are comparable.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
import multiprocessing
import os
import time
from typing import Sequence

import numpy as np
from scipy.optimize import minimize

from ioc_worker.arm_model import (
    ArmParams, forward_kinematics, observe_joint_angles, relative_end_effector,
)
from ioc_worker.costs import BASIC_COSTS, cost_index, N_COSTS
from ioc_worker.dtw import averaged_dtw, dtw_distance, dtw_path
from ioc_worker.errors import IocError, OcpSolveError
from ioc_worker.ocp import OcpConfig, OcpSolution, ReachingOcp, scale_factors_from_optima
from reach_common.settings import check_settings, setting

# The paper's start point, in BASIC_COSTS order (HJ, JJ, TC, Geo, Enr).
PAPER_START = (0.5, 1.0, 0.5, 0.5, 0.5)
PAPER_RADII = (0.15, 0.3, 0.45)


# --------------------------------------------------------------------------------------
# Observed reaches
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ObservedReach:
    """An observed reach in the arm model's terms (Sec. 3.2.3, steps 1-3).

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        Sample times, starting at 0 (the movement onset).
    q_rad : ndarray, shape (n, 3)
        Observed joint angles q_obs = G(t_s, t_e, t_w).
    end_effector_m : ndarray, shape (n, 3)
        Relative end-effector trajectory t_obs = delta(q_obs) with the model's lengths.
    x_start, x_end : ndarray, shape (9,)
        Boundary states (q, q', q'') at onset and end, from the observation.
    duration_s : float
        T of the OCP.
    residual_m : float
        Median distance of the observed arm from the model (see ``Observation``).
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    end_effector_m: np.ndarray
    x_start: np.ndarray
    x_end: np.ndarray
    duration_s: float
    residual_m: float = 0.0


def reach_window(t_s: np.ndarray, wrist_m: np.ndarray, threshold_mps: float = 0.05,
                 min_run: int = 10) -> tuple[int, int]:
    """Return the first and last sample of the reach: wrist speed above a threshold.

    Speed of the centred 5-sample moving average of the wrist; only runs of >= ``min_run``
    samples count (UE-ADL's onset/offset definition). Raises :class:`IocError`.
    """
    t = np.asarray(t_s, dtype=float)
    wrist = np.asarray(wrist_m, dtype=float)
    if len(t) < max(min_run, 5) + 2:
        msg = f'a reach needs at least {max(min_run, 5) + 2} samples, got {len(t)}'
        raise IocError(msg)
    kernel = np.ones(5) / 5.0
    smooth = np.stack([np.convolve(wrist[:, i], kernel, mode='same') for i in range(3)],
                      axis=1)
    smooth[:2], smooth[-2:] = wrist[:2], wrist[-2:]
    speed = np.linalg.norm(np.gradient(smooth, t, axis=0), axis=1)
    above = speed > threshold_mps
    edges = np.diff(np.r_[0, above.astype(int), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    runs = [(a, b - 1) for a, b in zip(starts, ends) if b - a >= min_run]
    if not runs:
        msg = (f'no reach found: wrist speed never stays above {threshold_mps} m/s for '
               f'{min_run} samples')
        raise IocError(msg)
    return int(runs[0][0]), int(runs[-1][1])


def observed_reach(t_s: np.ndarray, shoulder_m: np.ndarray, elbow_m: np.ndarray,
                   wrist_m: np.ndarray, side: str, params: ArmParams,
                   window: tuple[int, int] | None = None, boundary: str = 'rest',
                   boundary_fit_s: float = 0.1, rest_average_s: float = 0.5
                   ) -> ObservedReach:
    """Turn observed world positions of one reach into the IOC's input.

    Parameters
    ----------
    t_s : array_like, shape (n,)
    shoulder_m, elbow_m, wrist_m : array_like, shape (n, 3)
        World positions, finite, uniformly sampled.
    window : (int, int), optional
        First and last sample of the reach; default :func:`reach_window`.
    boundary : {'rest', 'fit'}
        ``'rest'``: observed postures (averaged over ``rest_average_s`` of rest outside the
        reach) with zero velocity and acceleration, as in the paper. ``'fit'``: one-sided
        least-squares cubic over ``boundary_fit_s``; biased at rest-to-rest boundaries and
        harder for the energy-only OCP, hence not the default.
    """
    t = np.asarray(t_s, dtype=float)
    obs = observe_joint_angles(shoulder_m, elbow_m, wrist_m, side=side)
    first, last = reach_window(t, wrist_m) if window is None else window
    if not 0 <= first < last < len(t):
        msg = f'reach window {first, last} outside the {len(t)} samples'
        raise IocError(msg)
    dt = float(np.median(np.diff(t)))
    q = obs.q_rad[first:last + 1]
    m = max(4, int(round(boundary_fit_s / dt)) + 1)
    if len(q) < 2 * m:
        msg = f'the reach has {len(q)} samples; at least {2 * m} are needed'
        raise IocError(msg)
    if boundary == 'rest':
        # Average joint positions of the rest outside the reach, then transform: less
        # noise than one sample, no bias of averaging angles (fewer at a recording edge).
        n_rest = max(1, int(round(rest_average_s / dt)))
        joints = [np.asarray(a, dtype=float) for a in (shoulder_m, elbow_m, wrist_m)]
        boundary_q = []
        for lo, hi, index in ((max(0, first - n_rest + 1), first + 1, first),
                              (last, last + n_rest, last)):
            mean = [j[lo:hi].mean(axis=0, keepdims=True) for j in joints]
            boundary_q.append(observe_joint_angles(
                *mean, side=side, q1_initial_rad=obs.q_rad[index, 0]).q_rad[0])
        start_state = np.concatenate([boundary_q[0], np.zeros(6)])
        end_state = np.concatenate([boundary_q[1], np.zeros(6)])
    elif boundary == 'fit':
        start_state = _boundary_state(t[first:first + m] - t[first], q[:m])
        end_state = _boundary_state(t[last - m + 1:last + 1] - t[last], q[-m:])
    else:
        msg = f"boundary must be 'rest' or 'fit', got {boundary!r}"
        raise IocError(msg)
    return ObservedReach(
        t_s=t[first:last + 1] - t[first],
        q_rad=q,
        end_effector_m=relative_end_effector(q, params),
        x_start=start_state,
        x_end=end_state,
        duration_s=float(t[last] - t[first]),
        residual_m=float(np.median(obs.residual_m[first:last + 1])),
    )


def _boundary_state(t_s: np.ndarray, q_rad: np.ndarray) -> np.ndarray:
    """Value, first and second derivative at t = 0 of a cubic fitted to (t_s, q_rad)."""
    basis = np.stack([np.ones_like(t_s), t_s, t_s ** 2, t_s ** 3], axis=1)
    coef, *_ = np.linalg.lstsq(basis, q_rad, rcond=None)
    return np.concatenate([coef[0], coef[1], 2.0 * coef[2]])


def resample(t_s: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Linearly resample ``values`` (m, d) at ``n`` uniform times over ``t_s``."""
    grid = np.linspace(t_s[0], t_s[-1], n)
    return np.stack([np.interp(grid, t_s, values[:, i]) for i in range(values.shape[1])],
                    axis=1)


def sample_solution(solution: OcpSolution, t_s: np.ndarray) -> np.ndarray:
    """Joint angles of an OCP solution at arbitrary times (its exact piecewise cubic)."""
    t = np.clip(np.asarray(t_s, dtype=float), 0.0, solution.duration_s)
    h = solution.duration_s / len(solution.jerk_rad_s3)
    k = np.minimum((t / h).astype(int), len(solution.jerk_rad_s3) - 1)
    s = (t - k * h)[:, None]
    return (solution.q_rad[k] + s * solution.qd_rad_s[k] + s ** 2 / 2 * solution.qdd_rad_s2[k]
            + s ** 3 / 6 * solution.jerk_rad_s3[k])


def synthetic_observation(ocp: ReachingOcp, x_start: np.ndarray, x_end: np.ndarray,
                          duration_s: float, alpha: Sequence[float], *,
                          noise_m: float = 0.0, rate_hz: float = 100.0,
                          rest_s: float = 0.3, shoulder_m: Sequence[float] = (0, 0, 0),
                          side: str = 'R', scales: np.ndarray | None = None,
                          rng: np.random.Generator | None = None) -> dict:
    """Generate a ground-truth reach: the OCP optimum for a known alpha, plus noise.

    ``x_start``, ``x_end``: shape (9,); ``alpha``: 5 weights, ``BASIC_COSTS`` order;
    ``noise_m``: std of white Gaussian noise on elbow and wrist; ``rest_s``: rest before and
    after at the boundary postures; ``shoulder_m``: fixed shoulder (world); ``scales``: S,
    shape (7,), default computed for this task.

    Returns
    -------
    dict
        ``t_s`` (n,), ``shoulder_m``, ``elbow_m``, ``wrist_m`` (n, 3) world positions,
        ``window`` (first, last) sample of the reach, ``solution`` (the true OcpSolution),
        ``wrist_true_m`` (n, 3) noise-free world wrist positions, ``scales``.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    if scales is None:
        scales = ocp.scale_factors(x_start, x_end, duration_s, normalise=True)
    solution = ocp.solve(x_start, x_end, duration_s, basic_weights(alpha), scales)
    dt = 1.0 / rate_hz
    n_rest = int(round(rest_s * rate_hz))
    n_move = int(round(duration_s * rate_hz))
    t_move = np.arange(n_move + 1) * dt * (duration_s / (n_move * dt))
    q = np.vstack([np.repeat(solution.q_rad[:1], n_rest, axis=0),
                   sample_solution(solution, t_move),
                   np.repeat(solution.q_rad[-1:], n_rest, axis=0)])
    t = np.arange(len(q)) * dt
    elbow, wrist = forward_kinematics(q, ocp.params.lengths_m)
    shoulder = np.broadcast_to(np.asarray(shoulder_m, dtype=float), elbow.shape).copy()
    mirror = np.array([1.0, -1.0 if side == 'L' else 1.0, 1.0])
    elbow_w, wrist_w = shoulder + elbow * mirror, shoulder + wrist * mirror
    return {
        't_s': t,
        'shoulder_m': shoulder,
        'elbow_m': elbow_w + rng.normal(scale=noise_m, size=elbow_w.shape),
        'wrist_m': wrist_w + rng.normal(scale=noise_m, size=wrist_w.shape),
        'window': (n_rest, n_rest + n_move),
        'solution': solution,
        'wrist_true_m': wrist_w,
        'scales': scales,
    }


def basic_weights(alpha: Sequence[float]) -> np.ndarray:
    """Map 5 weights in ``BASIC_COSTS`` order to the OCP's 7-vector (others zero)."""
    alpha = np.asarray(alpha, dtype=float)
    if alpha.shape != (len(BASIC_COSTS),) or not np.all(np.isfinite(alpha)) or np.any(
            alpha < 0):
        msg = (f'expected {len(BASIC_COSTS)} finite non-negative weights in the order '
               f'{BASIC_COSTS}, got {alpha!r}')
        raise IocError(msg)
    weights = np.zeros(N_COSTS)
    for name, value in zip(BASIC_COSTS, alpha):
        weights[cost_index(name)] = value
    return weights


# --------------------------------------------------------------------------------------
# Upper level
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class IocConfig:
    """Settings of the upper level of the bi-level IOC (Sec. 3.2.3; defaults: the paper's).

    ``restart``: ``'converged'`` restarts once COBYQA converged with a free weight at 1,
    ``'on_bound'`` as soon as a new best point puts one there (the paper's wording); the
    last allowed run always converges. ``search_tol`` only loosens the search solves.
    """

    start: tuple[float, ...] = setting(PAPER_START, 'Initial weights (HJ, JJ, TC, Geo, Enr)',
                                       low=0.0)
    radii: tuple[float, ...] = setting(PAPER_RADII, 'Initial trust-region radii, one run '
                                                    'each', low=0.0, low_open=True)
    # 1e-2, not finer: fewer lower-level solves for the same alpha* and D (eq. 8).
    final_radius: float = setting(1e-2, "COBYQA's final trust-region radius: the accuracy "
                                        'of the free weights', low=0.0, low_open=True)
    max_ocp_per_run: int = setting(150, 'Budget of lower-level solves per run (restarts '
                                        'included)', low=1)
    max_restarts: int = setting(2, 'Restarts with another weight fixed to 1 per run', low=0)
    bound_tol: float = setting(1e-3, 'A free weight within this of 1 counts as exceeding 1',
                               low=0.0)
    parallel: bool = setting(True, 'Run the radii in parallel worker processes, one per '
                                   'radius')
    identifiability_step: float = setting(0.1, 'Move of each weight for the sensitivity '
                                               'report', low=0.0, low_open=True)
    search_tol: float | None = setting(1e-4, 'IPOPT tolerance of the lower-level solves '
                                             'during the search (None: ocp.tol)',
                                       low=0.0, low_open=True, optional=True)
    restart: str = setting('converged', 'When a run restarts with another weight fixed',
                           choices=('converged', 'on_bound'))
    warm_single_costs: bool = setting(True, 'Warm start the single-cost problems (S, eq. 6) '
                                            'from the joint-jerk optimum')
    ocp: OcpConfig = setting(description='Lower-level discretisation (compiled C code, '
                                         'cached on disk)',
                             default_factory=lambda: OcpConfig(codegen=True))

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`IocError` naming the first bad one."""
        check_settings(self, IocError, 'ioc.')


@dataclass(frozen=True)
class IocRun:
    """One upper-level run: its radius, result and cost."""

    radius: float
    alpha: np.ndarray
    dtw_m: float
    n_ocp: int
    fixed: tuple[str, ...]
    wall_time_s: float


@dataclass(frozen=True)
class IocResult:
    """Result of :meth:`InverseOptimalControl.solve`.

    Attributes
    ----------
    alpha : ndarray, shape (5,)
        alpha*, normalised to sum 1, ``BASIC_COSTS`` order.
    dtw_m : float
        D(t*_alpha, t_obs) of eq. 8 (both resampled to the OCP's N + 1 nodes), m.
    averaged_dtw_m : float
        Mean distance of DTW-matched points (the paper's reported error), m.
    scales : ndarray, shape (7,)
    n_ocp : int
        Lower-level solves in all, single-cost solves for S included.
    identifiability : dict
        Per weight: ``dtw_increase_m``, the smaller increase for a move of +-step (small:
        not pinned down by the data), and ``spread``, its std over the runs.
    """

    alpha: np.ndarray
    dtw_m: float
    averaged_dtw_m: float
    solution: OcpSolution
    scales: np.ndarray
    runs: list[IocRun]
    n_ocp: int
    wall_time_s: float
    identifiability: dict

    @property
    def alpha_by_name(self) -> dict[str, float]:
        """alpha* as {cost name: weight}."""
        return {name: float(a) for name, a in zip(BASIC_COSTS, self.alpha)}


class _Evaluator:
    """Lower-level solves for one task with warm starts and an evaluation counter.

    Degenerate weights (only energy/geodesic: timing free) get the single-cost problems'
    tiny joint-jerk regulariser; a failed solve scores ten times the worst distance so the
    upper level steps away. Solves are warm started from the nearest solved weights and
    memoised. ``tol``: IPOPT's tolerance (None: the OCP's own).
    """

    def __init__(self, ocp: ReachingOcp, reach: ObservedReach, scales: np.ndarray,
                 tol: float | None = None):
        """Resample the observation to the OCP's nodes for the DTW of eq. 8."""
        self.ocp = ocp
        self.reach = reach
        self.scales = scales
        self.tol = tol
        self.target = np.ascontiguousarray(
            resample(reach.t_s, reach.end_effector_m, ocp.n_intervals + 1))
        self.n_ocp = 0
        self.n_failed = 0
        self.worst = float(np.max(np.linalg.norm(self.target - self.target[0], axis=1)))
        self.cache: dict[tuple, tuple[float, OcpSolution | None]] = {}
        # Solved weights (rows) and their solutions, for the nearest warm start.
        self._warm_alpha = np.empty((0, len(BASIC_COSTS)))
        self._warm_solutions: list[OcpSolution] = []

    def weights(self, alpha5: np.ndarray) -> np.ndarray:
        """Return the OCP's 7 weights for 5 basic weights, regularised if degenerate."""
        weights = basic_weights(alpha5)
        jj = cost_index('JJ')
        floor = self.ocp.config.single_cost_regularization * max(alpha5.max(), 1e-12)
        weights[jj] = max(weights[jj], floor)
        return weights

    def add_warm_start(self, alpha5: np.ndarray, solution: OcpSolution) -> None:
        """Offer a solution (of the same task) as a warm start for nearby weights."""
        self._warm_alpha = np.vstack([self._warm_alpha, np.asarray(alpha5, dtype=float)])
        self._warm_solutions.append(solution)

    def _nearest(self, alpha5: np.ndarray) -> OcpSolution | None:
        if not self._warm_solutions:
            return None
        distance = np.sum((self._warm_alpha - alpha5) ** 2, axis=1)
        return self._warm_solutions[int(np.argmin(distance))]

    def solve(self, alpha5: np.ndarray) -> tuple[float, OcpSolution | None]:
        """Return D(t*_alpha, t_obs) (eq. 8) and the optimum, or a penalty and None."""
        alpha5 = np.asarray(alpha5, dtype=float)
        key = tuple(np.round(alpha5, 12))
        if key in self.cache:
            return self.cache[key]
        self.n_ocp += 1
        reach = self.reach
        weights = self.weights(alpha5)
        sol = None
        # Nearest, not last: COBYQA's interpolation points jump by the trust radius.
        nearest = self._nearest(alpha5)
        for warm in (nearest, None) if nearest is not None else (None,):
            try:
                sol = self.ocp.solve(reach.x_start, reach.x_end, reach.duration_s,
                                     weights, self.scales, warm_start=warm, tol=self.tol)
                break
            except OcpSolveError:
                continue
        if sol is None:
            self.n_failed += 1
            value = 10.0 * self.worst
        else:
            self.add_warm_start(alpha5, sol)
            value = dtw_distance(sol.wrist_m, self.target)
            self.worst = max(self.worst, value)
        self.cache[key] = (value, sol)
        return value, sol


class _BoundReached(Exception):
    """Stops a COBYQA run early: its best point put a free weight at 1."""


def _one_hot(name: str) -> np.ndarray:
    return np.array([float(c == name) for c in BASIC_COSTS])


def _full_alpha(free: np.ndarray, fixed_index: int) -> np.ndarray:
    return np.insert(np.asarray(free, dtype=float), fixed_index, 1.0)


def _run_upper_level(evaluator: _Evaluator, config: IocConfig, radius: float
                     ) -> tuple[IocRun, OcpSolution | None]:
    """One COBYQA run with the paper's restart rule; the run and its best optimum."""
    started = time.perf_counter()
    alpha = np.asarray(config.start, dtype=float)
    alpha = alpha / alpha.max()
    fixed_index = int(np.argmax(alpha))
    fixed_names: list[str] = [BASIC_COSTS[fixed_index]]
    best: tuple[float, np.ndarray] | None = None
    budget = config.max_ocp_per_run
    for attempt in range(config.max_restarts + 1):
        free0 = np.delete(alpha, fixed_index)
        full0 = _full_alpha(np.clip(free0, 0.0, 1.0), fixed_index)
        # Weights at the bound from the start (the previous fixed one) do not count.
        watch = [i for i in range(len(full0))
                 if i != fixed_index and full0[i] < 1.0 - config.bound_tol]
        early = config.restart == 'on_bound' and attempt < config.max_restarts
        state = {'best': np.inf, 'stop': None}

        def objective(free, fixed_index=fixed_index, watch=watch, early=early,
                      state=state):
            full = _full_alpha(np.clip(free, 0.0, 1.0), fixed_index)
            value = evaluator.solve(full)[0]
            if value < state['best']:
                if early and np.isfinite(state['best']) and any(
                        full[i] >= 1.0 - config.bound_tol for i in watch):
                    state['stop'] = (value, full)
                    raise _BoundReached
                state['best'] = value
            return value

        remaining = budget - evaluator.n_ocp
        if remaining < 2 * len(free0) + 2:
            break
        try:
            result = minimize(objective, free0, method='COBYQA',
                              bounds=[(0.0, 1.0)] * len(free0),
                              options={'initial_tr_radius': radius,
                                       'final_tr_radius': config.final_radius,
                                       'maxfev': remaining})
            alpha = _full_alpha(np.clip(result.x, 0.0, 1.0), fixed_index)
            value = float(result.fun)
            candidates = range(len(alpha))
        except _BoundReached:
            value, alpha = state['stop']
            candidates = watch
        if best is None or value < best[0]:
            best = (value, alpha.copy())
        at_bound = [i for i in candidates
                    if i != fixed_index and alpha[i] >= 1.0 - config.bound_tol]
        if not at_bound:
            break
        # The paper: a weight that exceeds 1 becomes the fixed one; rescale the rest.
        fixed_index = max(at_bound, key=lambda i: alpha[i])
        fixed_names.append(BASIC_COSTS[fixed_index])
        alpha = alpha / alpha[fixed_index]
    if best is None:
        msg = f'upper level made no evaluation within {budget} lower-level solves'
        raise IocError(msg)
    value, alpha = best
    solution = evaluator.cache.get(tuple(np.round(alpha, 12)), (None, None))[1]
    run = IocRun(radius=radius, alpha=alpha / alpha.sum(), dtw_m=value,
                 n_ocp=evaluator.n_ocp, fixed=tuple(fixed_names),
                 wall_time_s=time.perf_counter() - started)
    return run, solution


# Worker-process state: one OCP per process, built on first use.
_WORKER_OCP: dict[tuple, ReachingOcp] = {}


def _worker_ocp(params: ArmParams, config: OcpConfig) -> ReachingOcp:
    key = (repr(params), repr(config))
    if key not in _WORKER_OCP:
        _WORKER_OCP[key] = ReachingOcp(params, config)
    return _WORKER_OCP[key]


def _worker_run(params: ArmParams, config: IocConfig, reach: ObservedReach,
                scales: np.ndarray, radius: float) -> tuple[IocRun, OcpSolution | None]:
    os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
    evaluator = _Evaluator(_worker_ocp(params, config.ocp), reach, scales,
                           tol=config.search_tol)
    return _run_upper_level(evaluator, config, radius)


class InverseOptimalControl:
    """Bi-level IOC for one arm (eq. 2, 7, 8).

    ``params``' lengths draw t_obs and t*_alpha; its dynamics enter the costs.
    """

    def __init__(self, params: ArmParams, config: IocConfig = IocConfig()):
        """Build the lower-level OCP once; worker processes start on the first solve."""
        self.params = params
        self.config = config
        self.ocp = _worker_ocp(params, config.ocp)
        self._pool: ProcessPoolExecutor | None = None

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            # One process per run even on fewer cores: similar-length runs end together.
            workers = len(self.config.radii)
            self._pool = ProcessPoolExecutor(
                max_workers=workers, mp_context=multiprocessing.get_context('spawn'))
        return self._pool

    def close(self) -> None:
        """Shut down the worker processes (they are started on the first solve)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> InverseOptimalControl:
        """Return self; the pool is closed on exit."""
        return self

    def __exit__(self, *exc) -> None:
        """Close the worker pool."""
        self.close()

    def solve(self, reach: ObservedReach) -> IocResult:
        """Find alpha* for an observed reach; return an :class:`IocResult`."""
        started = time.perf_counter()
        # Single-cost optima give S (eq. 6) and are candidates (one-hot alpha): the
        # result is never worse than the best single cost.
        optima = self.ocp.single_cost_optima(reach.x_start, reach.x_end, reach.duration_s,
                                             warm_start=self.config.warm_single_costs)
        scales = scale_factors_from_optima(optima, normalise=True)
        n_scale_solves = len(optima)
        if self.config.parallel and len(self.config.radii) > 1:
            pool = self._executor()
            futures = [pool.submit(_worker_run, self.params, self.config, reach, scales, r)
                       for r in self.config.radii]
            outcomes = [f.result() for f in futures]
        else:
            outcomes = []
            for radius in self.config.radii:
                evaluator = _Evaluator(self.ocp, reach, scales, tol=self.config.search_tol)
                outcomes.append(_run_upper_level(evaluator, self.config, radius))
        runs = [run for run, _ in outcomes]
        # Now the OCP's own tolerance, warm started from the runs' and single-cost optima.
        evaluator = _Evaluator(self.ocp, reach, scales)
        for run, run_solution in outcomes:
            if run_solution is not None:
                evaluator.add_warm_start(run.alpha / run.alpha.max(), run_solution)
        for name, single in optima.items():
            evaluator.add_warm_start(_one_hot(name), single)
        best = min(runs, key=lambda r: r.dtw_m)
        best_alpha = best.alpha / best.alpha.max()
        dtw_best, solution = evaluator.solve(best_alpha)
        for name, single in optima.items():
            if dtw_distance(single.wrist_m, evaluator.target) < dtw_best:
                one_hot = _one_hot(name)
                value, candidate = evaluator.solve(one_hot)
                if candidate is not None and value < dtw_best:
                    dtw_best, solution, best_alpha = value, candidate, one_hot
        if solution is None:
            msg = f'the lower level failed at the best weights {best.alpha} of all runs'
            raise IocError(msg)
        best = IocRun(radius=best.radius, alpha=best_alpha / best_alpha.sum(),
                      dtw_m=dtw_best, n_ocp=best.n_ocp, fixed=best.fixed,
                      wall_time_s=best.wall_time_s)
        identifiability = self._identifiability(evaluator, best, runs)
        n_ocp = n_scale_solves + sum(r.n_ocp for r in runs) + evaluator.n_ocp
        return IocResult(
            alpha=best.alpha,
            dtw_m=dtw_best,
            averaged_dtw_m=averaged_dtw(solution.wrist_m, evaluator.target),
            solution=solution,
            scales=scales,
            runs=runs,
            n_ocp=n_ocp,
            wall_time_s=time.perf_counter() - started,
            identifiability=identifiability,
        )

    def _identifiability(self, evaluator: _Evaluator, best: IocRun,
                         runs: list[IocRun]) -> dict:
        """DTW increase when each weight moves, and the spread of the runs."""
        base = best.alpha / best.alpha.max()
        base_value = evaluator.solve(base)[0]
        spread = np.std(np.array([r.alpha for r in runs]), axis=0)
        step = self.config.identifiability_step
        report = {}
        for i, name in enumerate(BASIC_COSTS):
            increases = []
            for delta in (-step, step):
                moved = base.copy()
                moved[i] = np.clip(moved[i] + delta, 0.0, 1.0)
                if moved[i] == base[i] or moved.max() <= 0:
                    continue
                increases.append(evaluator.solve(moved)[0] - base_value)
            report[name] = {
                'dtw_increase_m': float(min(increases)) if increases else float('nan'),
                'spread': float(spread[i]),
            }
        return report


def compare_with_single_costs(ocp: ReachingOcp, reach: ObservedReach,
                              result: IocResult) -> dict:
    """End-effector and joint-angle errors of the composite vs each single-cost model.

    As the paper's Fig. 6: averaged DTW to the observation. Returns {model name:
    {'end_effector_m': m, 'joint_rad': rad}}, 'composite' included.
    """
    n = ocp.n_intervals + 1
    target_ee = resample(reach.t_s, reach.end_effector_m, n)
    target_q = resample(reach.t_s, reach.q_rad, n)
    models = {'composite': result.solution}
    models.update(ocp.single_cost_optima(reach.x_start, reach.x_end, reach.duration_s))
    return {name: {'end_effector_m': averaged_dtw(sol.wrist_m, target_ee),
                   'joint_rad': averaged_dtw(sol.q_rad, target_q)}
            for name, sol in models.items()}


def weight_covariance(ocp: ReachingOcp, reach: ObservedReach, result: IocResult,
                      step: float = 0.02) -> dict:
    """Gauss-Newton covariance of alpha* (eq. 8 with its warping path held fixed).

    The weights relative to the largest (which stays 1) move one at a time by ``step``;
    the wrist's change gives the Jacobian J of the matched model points, and
    ``sigma^2 (J^T J)^-1`` the covariance, with sigma the residual per matched point and
    axis (``D / sqrt(3 n_path)``: the misfit taken as white noise). Mapped to alpha*
    (normalised to sum 1), it holds the correlations that moving one weight at a time
    misses (two weights trading off along a flat valley) and the variance of sums such as
    TC + Enr. A direction the wrist does not see gets a variance of about 1e12.

    Returns
    -------
    dict
        ``covariance`` of alpha* and ``relative_covariance`` of alpha* / max(alpha*) (5 x
        5 lists, ``BASIC_COSTS`` order), ``se`` {name: standard error of alpha*},
        ``noise_m`` (sigma) and ``n_path``.
    """
    n = ocp.n_intervals + 1
    evaluator = _Evaluator(ocp, reach, result.scales)
    best = result.solution
    path = dtw_path(best.wrist_m, evaluator.target)
    multiplicity = np.bincount(path[:, 0], minlength=n).astype(float)
    residual = best.wrist_m[path[:, 0]] - evaluator.target[path[:, 1]]
    noise = float(np.sqrt(np.sum(residual ** 2) / (3 * len(path))))
    base = result.alpha / result.alpha.max()
    free = [i for i in range(len(BASIC_COSTS)) if i != int(np.argmax(base))]
    jacobian = np.zeros((n, 3, len(free)))
    for k, i in enumerate(free):
        delta = step if base[i] + step <= 1.0 else -step
        moved = base.copy()
        moved[i] += delta
        solution = ocp.solve(reach.x_start, reach.x_end, reach.duration_s,
                             evaluator.weights(moved), result.scales, warm_start=best)
        jacobian[:, :, k] = (solution.wrist_m - best.wrist_m) / delta
    flat = (jacobian * np.sqrt(multiplicity)[:, None, None]).reshape(3 * n, len(free))
    values, vectors = np.linalg.eigh(flat.T @ flat)
    values = np.maximum(values, 1e-12 * max(values.max(), 1e-300))
    cov_free = noise ** 2 * (vectors / values) @ vectors.T
    cov_base = np.zeros((len(base), len(base)))
    cov_base[np.ix_(free, free)] = cov_free
    # alpha = b / sum(b): d alpha_i / d b_k = (delta_ik - alpha_i) / sum(b).
    gradient = (np.eye(len(base)) - result.alpha[:, None]) / base.sum()
    cov = gradient @ cov_base @ gradient.T
    return {'covariance': cov.tolist(), 'relative_covariance': cov_base.tolist(),
            'se': {name: float(np.sqrt(max(cov[i, i], 0.0)))
                   for i, name in enumerate(BASIC_COSTS)},
            'noise_m': noise, 'n_path': int(len(path))}
