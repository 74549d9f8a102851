"""Optimal control problem of a human reach (paper Sec. 3.2.1-3.2.2, eq. 3-6).

Problem: find the motion of the 3-DoF arm (eq. 1) from ``x(0) = x_s`` to ``x(T) = x_e``,
``x = (q, q', q'')``, within the joint limits, that minimises ``J = sum_i S_i alpha_i J_i``
(eq. 5) of the basic costs of Table 1.

Formulation: the control is the joint jerk ``q'''``, piecewise constant on ``N`` equal
intervals, instead of the paper's ``u = tau'``. For a given state ``tau' = M(q) q''' +
r(q, q', q'')`` with M invertible, so the admissible motions and every cost value are those
of the paper's problem. With jerk as control the state chain is a linear triple integrator,
so the multiple-shooting continuity ``x_{k+1} = A(h) x_k + B(h) j_k`` is exact and linear;
all nonlinearity sits in the costs (:mod:`ioc_worker.costs`).

NLP: variables ``w = (x_0, j_0, x_1, ..., j_{N-1}, x_N)`` (9 (N+1) + 3 N); the N linear
continuity conditions; node-wise joint limits, optional velocity and acceleration bounds
(the paper's "large range": unbounded by default), and ``x_0 = x_s``, ``x_N = x_e`` as
fixed variables. It is built once per configuration with ``alpha`` (7,), ``S`` (7,), ``T``
and the arm's 13 physical parameters as parameters, so a new task, weights or person need
no rebuild; re-solves are warm started, primal and dual; the Hessian is exact.
``OcpConfig(codegen=True)`` compiles the NLP functions to C once and caches them on disk.

Scale factors (eq. 6): ``S_i = J_i,max / J_JJ,max`` with ``J_i,max = max_k J_i(x_k*)`` over
the five single-cost optima (the paper leaves open which trajectories the maximum runs
over). Geodesic and energy alone leave the timing along the path free (degenerate), so
they get a small joint-jerk regulariser, ``single_cost_regularization`` times the cost
itself on the joint-jerk optimum.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import hashlib
import math
import os
from pathlib import Path
import subprocess
import tempfile
import time
from typing import Mapping, Sequence
import warnings

import casadi as ca
import numpy as np

from ioc_worker.arm_model import ArmDynamics, ArmParams, N_JOINTS
from ioc_worker.costs import (
    arm_parameter_vector, BASIC_COSTS, check_vector, cost_index, COST_NAMES, cost_vector,
    CostSmoothing, discretised_cost_function, integrand_function, interval_cost_function,
    N_ARM_PARAMETERS, N_COSTS, N_STATES, propagate,
)
from ioc_worker.errors import OcpInputError, OcpSolveError
from reach_common.settings import check_settings, setting

# IPOPT return statuses accepted as a solution.
_ACCEPTED_STATUS = ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
# Costs whose single-cost problem leaves the timing free and needs the regulariser.
_DEGENERATE_ALONE = ('Enr', 'Geo')


@dataclass(frozen=True)
class OcpConfig:
    """Discretisation and solver settings of the reaching OCP, fixed when the NLP is built.

    The joint velocity and acceleration limits are symmetric. ``ipopt_options`` are further
    IPOPT options (names without the ``ipopt.`` prefix) for
    both solvers. With ``codegen`` and no working compiler the solvers fall back to
    CasADi's virtual machine with a RuntimeWarning. Compiled libraries are kept under
    ``cache_dir`` (default ``$XDG_CACHE_HOME/human_reach_prediction`` or
    ``~/.cache/human_reach_prediction``), named by a hash of the generated code, the
    compiler and its flags.
    """

    n_intervals: int = setting(50, 'Shooting intervals N of equal length T / N', low=2)
    n_quadrature: int = setting(2, 'Gauss-Legendre points per interval for the cost '
                                   'integrals', low=1)
    smoothing: CostSmoothing = setting(
        description='Smoothing of the absolute work and geodesic integrands',
        default_factory=CostSmoothing)
    qd_limit_rad_s: float = setting(math.inf, 'Bound on every joint velocity (inf: none)',
                                    unit='rad/s', low=0.0, low_open=True, allow_inf=True)
    qdd_limit_rad_s2: float = setting(math.inf, 'Bound on every joint acceleration (inf: none)',
                                      unit='rad/s^2', low=0.0, low_open=True, allow_inf=True)
    tol: float = setting(1e-8, 'IPOPT tol and constr_viol_tol', low=0.0, low_open=True)
    max_iter: int = setting(500, 'IPOPT iteration limit', low=1)
    warm_mu_init: float = setting(1e-6, 'Initial barrier parameter of warm-started solves',
                                  low=0.0, low_open=True)
    single_cost_regularization: float = setting(
        1e-4, 'Relative weight of the joint-jerk regulariser of degenerate single-cost '
              'problems', low=0.0)
    ipopt_options: tuple[tuple[str, object], ...] = setting(
        (), 'Further IPOPT options as (name, value) pairs')
    codegen: bool = setting(False, 'Compile the NLP functions to C once and load the '
                                   'library (several times faster solves)')
    cache_dir: str | None = setting(None, 'Folder of the compiled libraries (None: the '
                                          'user cache)')
    compiler: str = setting('gcc', 'C compiler command')
    # -O1 compiles a 4 MB source in about a minute and solves about as fast as -O2/-O3.
    compiler_flags: tuple[str, ...] = setting(('-O1',), 'C compiler optimisation flags')

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`OcpInputError` naming the first bad one."""
        check_settings(self, OcpInputError, 'ocp.')


@dataclass(frozen=True)
class OcpSolution:
    """Optimal reach returned by :meth:`ReachingOcp.solve`.

    Attributes
    ----------
    t_s : ndarray, shape (N+1,)
        Node times.
    q_rad, qd_rad_s, qdd_rad_s2 : ndarray, shape (N+1, 3)
        Joint angles, velocities and accelerations at the nodes.
    jerk_rad_s3 : ndarray, shape (N, 3)
        Joint jerk, constant on each interval (the control).
    tau_nm : ndarray, shape (N+1, 3)
        Joint torques at the nodes (eq. 1).
    tau_dot_nm_s : ndarray, shape (N+1, 3)
        Torque derivative at the nodes, with the jerk of the interval that starts there
        (the last node takes the last interval's jerk: tau' jumps where the jerk does).
    wrist_m : ndarray, shape (N+1, 3)
        Model-frame wrist positions at the nodes.
    cost_terms : dict
        All seven basic cost values J_i (unweighted, unscaled) of this trajectory.
    objective : float
        ``sum_i S_i alpha_i J_i`` (eq. 5).
    weights, scales : ndarray, shape (7,)
        The alpha and S this was solved with, in ``COST_NAMES`` order.
    duration_s : float
    status : str
        IPOPT return status.
    iterations : int
    solve_time_s : float
        Wall time of the solver call.
    warm_started : bool
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    qdd_rad_s2: np.ndarray
    jerk_rad_s3: np.ndarray
    tau_nm: np.ndarray
    tau_dot_nm_s: np.ndarray
    wrist_m: np.ndarray
    cost_terms: dict[str, float]
    objective: float
    weights: np.ndarray
    scales: np.ndarray
    duration_s: float
    status: str
    iterations: int
    solve_time_s: float
    warm_started: bool
    # NLP primal and dual solution, for warm starts of the same problem.
    nlp_x: np.ndarray = field(repr=False)
    nlp_lam_x: np.ndarray = field(repr=False)
    nlp_lam_g: np.ndarray = field(repr=False)

    @property
    def x_nodes(self) -> np.ndarray:
        """States ``(q, q', q'')`` at the nodes, shape (N+1, 9)."""
        return np.hstack([self.q_rad, self.qd_rad_s, self.qdd_rad_s2])


def _ipopt_options(config: OcpConfig, warm: bool, expand: bool, tol: float | None = None
                   ) -> dict:
    tol = config.tol if tol is None else tol
    options = {
        'expand': expand,
        'ipopt.print_level': 0,
        'ipopt.sb': 'yes',
        'ipopt.linear_solver': 'mumps',
        'ipopt.tol': tol,
        'ipopt.constr_viol_tol': tol,
        'ipopt.max_iter': config.max_iter,
        'print_time': False,
    }
    if warm:
        # Start close to the central path of the previous solution: small barrier
        # parameter and little push of the warm point away from its active bounds.
        options.update({
            'ipopt.warm_start_init_point': 'yes',
            'ipopt.mu_init': config.warm_mu_init,
            'ipopt.warm_start_bound_push': 1e-9,
            'ipopt.warm_start_bound_frac': 1e-9,
            'ipopt.warm_start_slack_bound_push': 1e-9,
            'ipopt.warm_start_slack_bound_frac': 1e-9,
            'ipopt.warm_start_mult_bound_push': 1e-9,
        })
    options.update({f'ipopt.{name}': value for name, value in config.ipopt_options})
    return options


class CodegenUnavailable(RuntimeError):
    """The NLP's C code could not be compiled; callers fall back to the virtual machine."""


# Functions IPOPT's CasADi interface loads from a compiled NLP library.
_NLP_FUNCTIONS = ('nlp_grad_f', 'nlp_jac_g', 'nlp_hess_l', 'nlp_grad')


def default_cache_dir() -> Path:
    """Return the cache folder of compiled OCP libraries (XDG cache or ~/.cache)."""
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'human_reach_prediction'


def compiled_nlp_library(nlp: dict, config: OcpConfig) -> Path:
    """Generate C code of the NLP and its derivatives, compile it once, return the library.

    The library's name is a hash of the generated source, the CasADi version, the
    compiler and its flags, so a cached library is reused exactly when it would be
    compiled from the same code; it is written under a temporary name and renamed, so
    concurrent builds do not see half-written files.

    Raises
    ------
    CodegenUnavailable
        No compiler, or the compilation failed.
    """
    generator = ca.nlpsol('reach_ocp_codegen', 'ipopt', nlp, {'expand': False})
    with tempfile.TemporaryDirectory() as tmp:
        code = ca.CodeGenerator('reach_ocp_nlp.c', {'with_header': False})
        code.add(generator.oracle())
        for name in _NLP_FUNCTIONS:
            code.add(generator.get_function(name))
        code.generate(tmp + os.sep)
        source = Path(tmp, 'reach_ocp_nlp.c').read_bytes()
    key = b'\0'.join([source, ca.__version__.encode(), config.compiler.encode(),
                      ' '.join(config.compiler_flags).encode()])
    digest = hashlib.sha256(key).hexdigest()[:20]
    cache = Path(config.cache_dir) if config.cache_dir else default_cache_dir()
    library = cache / f'reach_ocp_{digest}.so'
    if library.is_file():
        return library
    source_path = cache / f'reach_ocp_{digest}.{os.getpid()}.c'
    partial = cache / f'reach_ocp_{digest}.{os.getpid()}.so.part'
    command = [config.compiler, '-fPIC', '-shared', *config.compiler_flags,
               str(source_path), '-o', str(partial), '-lm']
    try:
        cache.mkdir(parents=True, exist_ok=True)
        source_path.write_bytes(source)
        result = subprocess.run(command, capture_output=True, text=True, check=False)
    except OSError as error:
        raise CodegenUnavailable(f'cannot run {config.compiler!r}: {error}') from error
    finally:
        source_path.unlink(missing_ok=True)
    if result.returncode != 0:
        partial.unlink(missing_ok=True)
        msg = (f'{config.compiler} exited with status {result.returncode}: '
               f'{result.stderr.strip()[-500:]}')
        raise CodegenUnavailable(msg)
    os.replace(partial, library)
    return library


def quintic_guess(x_start: np.ndarray, x_end: np.ndarray, duration_s: float,
                  n_intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """Joint-space quintic through both boundary states: the joint-jerk optimum without limits.

    Parameters
    ----------
    x_start, x_end : ndarray, shape (9,)
    duration_s : float
    n_intervals : int

    Returns
    -------
    x_nodes : ndarray, shape (N+1, 9)
    jerk : ndarray, shape (N, 3)
        The quintic's jerk at the interval midpoints.
    """
    t_end = duration_s
    # q(t) = sum_k c_k t^k, k = 0..5, matching q, q', q'' at t = 0 and t = T.
    rows = []
    for t in (0.0, t_end):
        rows.append([t ** k for k in range(6)])
        rows.append([k * t ** (k - 1) if k >= 1 else 0.0 for k in range(6)])
        rows.append([k * (k - 1) * t ** (k - 2) if k >= 2 else 0.0 for k in range(6)])
    rows = np.array(rows)
    rhs = np.stack([x_start[0:3], x_start[3:6], x_start[6:9],
                    x_end[0:3], x_end[3:6], x_end[6:9]])
    coeff = np.linalg.solve(rows, rhs)  # (6, 3)
    t = np.linspace(0.0, t_end, n_intervals + 1)
    powers = np.arange(6)

    def derivative(times, order):
        factor = np.ones(6)
        for i in range(order):
            factor = factor * np.maximum(powers - i, 0)
        exps = np.maximum(powers - order, 0)
        basis = factor * times[:, None] ** exps
        return basis @ coeff

    x_nodes = np.hstack([derivative(t, 0), derivative(t, 1), derivative(t, 2)])
    midpoints = 0.5 * (t[:-1] + t[1:])
    return x_nodes, derivative(midpoints, 3)


class ReachingOcp:
    """The reaching OCP of one arm as a parametric NLP, built once and re-solved.

    Parameters
    ----------
    params : ArmParams or ArmDynamics
        The arm model (its joint limits are the path constraints).
    config : OcpConfig
    """

    def __init__(self, params: ArmParams | ArmDynamics, config: OcpConfig = OcpConfig()
                 ) -> None:
        """Build the NLP and its cold- and warm-start IPOPT solvers."""
        self.params = params.params if isinstance(params, ArmDynamics) else params
        self.config = config
        n = config.n_intervals
        self._n = n
        self._arm = arm_parameter_vector(self.params)
        self._integrands = integrand_function(config.smoothing)
        # Mapped once, not on every solve (Python overhead per solve).
        self._integrands_nodes = self._integrands.map(n + 1)
        self._costs = discretised_cost_function(n, config.n_quadrature, config.smoothing)
        nlp = self._build_nlp()
        self._n_w = nlp['x'].shape[0]
        # Index arrays to unpack w = (x_0, j_0, x_1, ..., x_N) into states and jerks.
        stride = N_STATES + N_JOINTS
        self._x_index = np.array([k * stride + np.arange(N_STATES) for k in range(n + 1)])
        self._u_index = np.array([k * stride + N_STATES + np.arange(N_JOINTS)
                                  for k in range(n)])
        self._lbx_base, self._ubx_base = self._path_bounds()

        self._nlp = nlp
        # IPOPT solvers by (warm start, tolerance); the default tolerance's pair is built
        # here, others (a looser search tolerance of the IOC) on first use.
        self._solvers: dict[tuple[bool, float], ca.Function] = {}
        self.codegen_library: Path | None = None
        if config.codegen:
            try:
                self.codegen_library = compiled_nlp_library(nlp, config)
            except CodegenUnavailable as error:
                warnings.warn(f'OCP code generation unavailable, using the CasADi virtual '
                              f'machine instead (slower): {error}', RuntimeWarning,
                              stacklevel=2)
        if self.codegen_library is not None:
            try:
                self._cold = self._solver(False, config.tol)
                self._warm = self._solver(True, config.tol)
            except RuntimeError as error:
                warnings.warn(f'cannot load the compiled OCP {self.codegen_library}, using '
                              f'the CasADi virtual machine instead (slower): {error}',
                              RuntimeWarning, stacklevel=2)
                self.codegen_library = None
                self._solvers.clear()
        if self.codegen_library is None:
            self._cold = self._solver(False, config.tol)
            self._warm = self._solver(True, config.tol)

    def _solver(self, warm: bool, tol: float) -> ca.Function:
        """Return the IPOPT solver for a start kind and tolerance (built once)."""
        key = (warm, float(tol))
        if key not in self._solvers:
            name = f'reach_ocp_{"warm" if warm else "cold"}'
            if self.codegen_library is not None:
                self._solvers[key] = ca.nlpsol(
                    name, 'ipopt', str(self.codegen_library),
                    _ipopt_options(self.config, warm, expand=False, tol=tol))
            else:
                self._solvers[key] = ca.nlpsol(
                    name, 'ipopt', self._nlp,
                    _ipopt_options(self.config, warm, expand=True, tol=tol))
        return self._solvers[key]

    def _build_nlp(self) -> dict:
        """Assemble the parametric NLP in MX, the interval costs mapped over the intervals.

        Parameters ``p = (alpha (7), S (7), T, arm (13))``. MX with
        one mapped interval function keeps the derivative code of a single interval (small
        generated C code); the in-memory solvers expand it to SX, whose virtual machine
        evaluates faster than MX's.
        """
        n = self._n
        interval = interval_cost_function(self.config.n_quadrature, self.config.smoothing)
        stride = N_STATES + N_JOINTS
        w = ca.MX.sym('w', stride * n + N_STATES)
        p = ca.MX.sym('p', 2 * N_COSTS + 1 + N_ARM_PARAMETERS)
        weights, scales = p[:N_COSTS], p[N_COSTS:2 * N_COSTS]
        duration, arm = p[2 * N_COSTS], p[2 * N_COSTS + 1:]
        stages = ca.reshape(w[:stride * n], stride, n)
        x = ca.horzcat(stages[:N_STATES, :], w[stride * n:])
        jerk = stages[N_STATES:, :]
        step = duration / n
        costs = ca.sum2(interval.map(n)(x[:, :n], jerk, step, arm))
        objective = ca.dot(scales * weights, costs)  # eq. 5
        # Multiple-shooting continuity with the exact triple-integrator map.
        g = ca.vertcat(*[x[:, k + 1] - propagate(x[:, k], jerk[:, k], step) for k in range(n)])
        return {'x': w, 'p': p, 'f': objective, 'g': g}

    @property
    def n_intervals(self) -> int:
        """N, the number of shooting intervals."""
        return self._n

    def _path_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lbx = np.full(self._n_w, -np.inf)
        ubx = np.full(self._n_w, np.inf)
        cfg = self.config
        low = np.concatenate([self.params.q_min_rad, np.full(3, -cfg.qd_limit_rad_s),
                              np.full(3, -cfg.qdd_limit_rad_s2)])
        high = np.concatenate([self.params.q_max_rad, np.full(3, cfg.qd_limit_rad_s),
                               np.full(3, cfg.qdd_limit_rad_s2)])
        for index in self._x_index:
            lbx[index], ubx[index] = low, high
        return lbx, ubx

    # ----------------------------------------------------------------------------------
    # Input checks
    # ----------------------------------------------------------------------------------

    def _boundary_state(self, value, what: str) -> np.ndarray:
        array = np.asarray(value, dtype=float)
        if array.shape == (N_JOINTS,):
            # A posture alone means the arm is at rest there.
            array = np.concatenate([array, np.zeros(2 * N_JOINTS)])
        state = check_vector(array, N_STATES, what)
        q = state[:N_JOINTS]
        outside = (q < self.params.q_min_rad) | (q > self.params.q_max_rad)
        if np.any(outside):
            msg = (f'{what} joint angles {q} rad are outside the joint limits '
                   f'[{self.params.q_min_rad}, {self.params.q_max_rad}] rad '
                   f'(joints {np.flatnonzero(outside).tolist()})')
            raise OcpInputError(msg)
        return state

    @staticmethod
    def _duration(duration_s) -> float:
        try:
            value = float(duration_s)
        except (TypeError, ValueError):
            msg = f'duration_s must be a number, got {duration_s!r}'
            raise OcpInputError(msg) from None
        if not (math.isfinite(value) and value > 0.0):
            msg = f'duration_s must be finite and > 0 s, got {duration_s!r}'
            raise OcpInputError(msg)
        return value

    # ----------------------------------------------------------------------------------
    # Solving
    # ----------------------------------------------------------------------------------

    def solve(self, x_start, x_end, duration_s: float,
              weights: Mapping[str, float] | Sequence[float] | np.ndarray,
              scales: Mapping[str, float] | Sequence[float] | np.ndarray | None = None,
              warm_start: OcpSolution | None = None, tol: float | None = None
              ) -> OcpSolution:
        """Solve the OCP for one task and cost (eq. 3 with the cost of eq. 5).

        Parameters
        ----------
        x_start, x_end : array_like, shape (9,) or (3,)
            Boundary states ``(q, q', q'')`` (rad, rad/s, rad/s^2); a (3,) posture means
            at rest.
        duration_s : float
            T, the duration of the reach.
        weights : mapping or array_like, shape (7,)
            alpha in ``COST_NAMES`` order, non-negative, not all zero.
        scales : mapping or array_like, shape (7,), optional
            S (eq. 6); default all ones.
        warm_start : OcpSolution, optional
            A previous solution of this ReachingOcp: its primal and dual values start
            IPOPT with the warm-start options. Without it the start is the joint-space
            quintic (:func:`quintic_guess`).
        tol : float, optional
            IPOPT ``tol`` and ``constr_viol_tol`` of this solve; default ``config.tol``
            (the IOC's search solves use a looser one, see ``IocConfig.search_tol``).

        Returns
        -------
        OcpSolution

        Raises
        ------
        OcpInputError
            Malformed or out-of-range arguments.
        OcpSolveError
            IPOPT did not converge; the message names its return status.
        """
        xs = self._boundary_state(x_start, 'x_start')
        xe = self._boundary_state(x_end, 'x_end')
        t_end = self._duration(duration_s)
        alpha = cost_vector(weights, 'weights')
        if not np.any(alpha > 0.0):
            msg = f'at least one weight must be positive, got {alpha}'
            raise OcpInputError(msg)
        scale = np.ones(N_COSTS) if scales is None else cost_vector(scales, 'scales')
        tol = self.config.tol if tol is None else float(tol)
        if not (math.isfinite(tol) and tol > 0.0):
            msg = f'tol must be finite and > 0, got {tol!r}'
            raise OcpInputError(msg)
        if np.any((alpha > 0.0) & (scale <= 0.0)):
            msg = f'costs with a positive weight need a positive scale, got S = {scale}'
            raise OcpInputError(msg)

        lbx, ubx = self._lbx_base.copy(), self._ubx_base.copy()
        lbx[self._x_index[0]] = ubx[self._x_index[0]] = xs
        lbx[self._x_index[-1]] = ubx[self._x_index[-1]] = xe
        args = {'p': np.concatenate([alpha, scale, [t_end], self._arm]), 'lbx': lbx, 'ubx': ubx,
                'lbg': 0.0, 'ubg': 0.0}
        if warm_start is not None:
            if not isinstance(warm_start, OcpSolution) or warm_start.nlp_x.shape != (self._n_w,):
                msg = (f'warm_start must be an OcpSolution of an OCP with N = {self._n} '
                       f'intervals, got {type(warm_start).__name__}')
                raise OcpInputError(msg)
            solver = self._solver(True, tol)
            args.update(x0=warm_start.nlp_x, lam_x0=warm_start.nlp_lam_x,
                        lam_g0=warm_start.nlp_lam_g)
        else:
            solver = self._solver(False, tol)
            args['x0'] = self._initial_guess(xs, xe, t_end)

        started = time.perf_counter()
        result = solver(**args)
        elapsed = time.perf_counter() - started
        stats = solver.stats()
        status = str(stats.get('return_status', 'unknown'))
        iterations = int(stats.get('iter_count', -1))
        if status not in _ACCEPTED_STATUS:
            msg = (f'IPOPT did not solve the reaching OCP: return status {status!r} after '
                   f'{iterations} iterations (T = {t_end} s, weights {alpha})')
            raise OcpSolveError(msg, status=status, iterations=iterations)
        return self._solution(result, alpha, scale, t_end, status, iterations, elapsed,
                              warm_start is not None)

    def _initial_guess(self, xs: np.ndarray, xe: np.ndarray, t_end: float) -> np.ndarray:
        x_nodes, jerk = quintic_guess(xs, xe, t_end, self._n)
        guess = np.zeros(self._n_w)
        guess[self._x_index] = x_nodes
        guess[self._u_index] = jerk
        # The quintic can overshoot the limits when the boundary velocities are not zero.
        return np.clip(guess, self._lbx_base, self._ubx_base)

    def _solution(self, result, alpha, scale, t_end, status, iterations, elapsed,
                  warm) -> OcpSolution:
        w = np.asarray(result['x']).ravel()
        x_nodes = w[self._x_index]
        jerk = w[self._u_index]
        node_jerk = np.vstack([jerk, jerk[-1:]])
        signals = self._integrands_nodes(
            x_nodes[:, 0:3].T, x_nodes[:, 3:6].T, x_nodes[:, 6:9].T, node_jerk.T, self._arm)
        costs = np.asarray(self._costs(x_nodes.T, jerk.T, t_end, self._arm)).ravel()
        return OcpSolution(
            t_s=np.linspace(0.0, t_end, self._n + 1),
            q_rad=x_nodes[:, 0:3].copy(),
            qd_rad_s=x_nodes[:, 3:6].copy(),
            qdd_rad_s2=x_nodes[:, 6:9].copy(),
            jerk_rad_s3=jerk.copy(),
            tau_nm=np.asarray(signals[1]).T,
            tau_dot_nm_s=np.asarray(signals[2]).T,
            wrist_m=np.asarray(signals[3]).T,
            cost_terms=dict(zip(COST_NAMES, (float(v) for v in costs))),
            objective=float(result['f']),
            weights=alpha.copy(),
            scales=scale.copy(),
            duration_s=t_end,
            status=status,
            iterations=iterations,
            solve_time_s=elapsed,
            warm_started=warm,
            nlp_x=w,
            nlp_lam_x=np.asarray(result['lam_x']).ravel(),
            nlp_lam_g=np.asarray(result['lam_g']).ravel(),
        )

    # ----------------------------------------------------------------------------------
    # Scale factors (eq. 6)
    # ----------------------------------------------------------------------------------

    def single_cost_optima(self, x_start, x_end, duration_s: float,
                           costs: Sequence[str] = BASIC_COSTS, warm_start: bool = True
                           ) -> dict[str, OcpSolution]:
        """Solve the single-cost OCP of each named cost (the x_i* of Sec. 3.2.2).

        The joint-jerk optimum is solved first, cold from the quintic guess; geodesic and
        energy alone are degenerate and get a joint-jerk regulariser of relative size
        ``config.single_cost_regularization`` (measured on the joint-jerk optimum). The
        torque alone ('Tor', not one of the five) is singular in the jerk (chattering
        controls between the nodes); it is solved as it is, without regulariser.

        Parameters
        ----------
        x_start, x_end : array_like, shape (9,) or (3,)
        duration_s : float
        costs : sequence of str
        warm_start : bool
            Start the other single-cost problems from the joint-jerk optimum (primal and
            dual) instead of the quintic guess, with a cold solve if that fails (far
            fewer IPOPT iterations for the same S).

        Returns
        -------
        dict
            {cost name: OcpSolution}.
        """
        for name in costs:
            cost_index(name)
        jj = cost_index('JJ')
        weights_jj = np.zeros(N_COSTS)
        weights_jj[jj] = 1.0
        base = self.solve(x_start, x_end, duration_s, weights_jj)
        optima = {}
        for name in costs:
            if name == 'JJ':
                optima[name] = base
                continue
            weights = np.zeros(N_COSTS)
            weights[cost_index(name)] = 1.0
            if name in _DEGENERATE_ALONE:
                ratio = base.cost_terms[name] / max(base.cost_terms['JJ'], 1e-300)
                weights[jj] = self.config.single_cost_regularization * ratio
            solution = None
            if warm_start:
                try:
                    solution = self.solve(x_start, x_end, duration_s, weights,
                                          warm_start=base)
                except OcpSolveError:
                    solution = None
            if solution is None:
                solution = self.solve(x_start, x_end, duration_s, weights)
            optima[name] = solution
        return optima

    def scale_factors(self, x_start, x_end, duration_s: float,
                      costs: Sequence[str] = BASIC_COSTS, normalise: bool = False
                      ) -> np.ndarray:
        """Scalar factors S of eq. 6 for one task.

        ``J_i,max`` is the largest value of ``J_i`` over the single-cost optima of
        ``costs`` (see the module docstring); ``S_i = J_i,max / J_JJ,max`` as printed in
        the paper. Note that as printed, multiplying J_i by this S_i widens the gap
        between the costs' ranges rather than closing it (``S_i J_i,max = J_i,max^2 /
        J_JJ,max``); with ``normalise=True`` the reciprocal ``J_JJ,max / J_i,max`` is
        returned, so that every ``S_i J_i`` spans the same range ``[0, J_JJ,max]``, which
        is the stated purpose of S.

        Parameters
        ----------
        x_start, x_end : array_like, shape (9,) or (3,)
        duration_s : float
        costs : sequence of str
            Costs whose single-cost optima form the candidate set; must include 'JJ'.
        normalise : bool

        Returns
        -------
        ndarray, shape (7,)
            S for all seven costs of ``COST_NAMES`` (also those not in ``costs``:
            their range over the same candidates); S_JJ = 1.
        """
        if 'JJ' not in costs:
            msg = f"the candidate costs must include 'JJ' (S_JJ = 1), got {tuple(costs)}"
            raise OcpInputError(msg)
        optima = self.single_cost_optima(x_start, x_end, duration_s, costs)
        return scale_factors_from_optima(optima, normalise)


def scale_factors_from_optima(optima: Mapping[str, OcpSolution], normalise: bool = False
                              ) -> np.ndarray:
    """Scalar factors S of eq. 6 from given single-cost optima (see ReachingOcp.scale_factors).

    Parameters
    ----------
    optima : mapping of str to OcpSolution
        The candidate trajectories, e.g. from :meth:`ReachingOcp.single_cost_optima`.
    normalise : bool
        Return ``J_JJ,max / J_i,max`` instead of ``J_i,max / J_JJ,max``.

    Returns
    -------
    ndarray, shape (7,)
    """
    if not optima:
        msg = 'need at least one single-cost optimum'
        raise OcpInputError(msg)
    values = np.array([[sol.cost_terms[name] for name in COST_NAMES]
                       for sol in optima.values()])
    j_max = values.max(axis=0)
    jj_max = j_max[cost_index('JJ')]
    if normalise:
        return jj_max / np.maximum(j_max, 1e-300)
    return j_max / jj_max
