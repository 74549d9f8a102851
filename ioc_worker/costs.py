"""Basic cost functions of human reaching (paper Sec. 3.2.2, Table 1) on a discretised path.

Trajectory representation
-------------------------
A reach of duration ``T`` has ``N`` intervals of ``h = T / N``; node states are
``x_k = (q_k, q'_k, q''_k)`` (9,) and the joint jerk ``j_k`` (3,) is constant per interval.
The triple integrator makes the motion inside interval k the exact cubic

    q(t_k + s) = q_k + s q'_k + s^2/2 q''_k + s^3/6 j_k,    0 <= s <= h,

so ``x_{k+1} = A(h) x_k + B(h) j_k`` (:func:`propagate`) is an exact shooting condition.

Cost integrands
---------------
- ``tau(q, q', q'')`` is the inverse dynamics of eq. 1;
- time derivatives are exact chain rules along the state chain (``q'''' = 0`` inside an
  interval), so ``tau'`` and the hand jerk are true derivatives, not finite differences;
- ``|P|`` (absolute work) and the geodesic's square root, not differentiable at rest, are
  smoothed as ``sqrt(y^2 + eps^2) - eps``: zero at zero, within ``eps`` of the exact
  integrand (:class:`CostSmoothing`).

Integrals use Gauss-Legendre quadrature per interval (two points by default: exact for the
joint acceleration and jerk integrands).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from ioc_worker.arm_model import ArmDynamics, ArmParams, N_JOINTS
from ioc_worker.errors import OcpInputError
from reach_common.settings import check_settings, setting

N_STATES = 3 * N_JOINTS

# Table 1 in the paper's order; the keys are the paper's subscripts.
COST_NAMES = ('HJ', 'JA', 'JJ', 'TC', 'Tor', 'Enr', 'Geo')
COST_LABELS = {
    'HJ': 'hand jerk',
    'JA': 'joint angle acceleration',
    'JJ': 'joint angle jerk',
    'TC': 'torque change',
    'Tor': 'torque',
    'Enr': 'absolute work (energy)',
    'Geo': 'geodesic',
}
# The five basic costs of the composite eq. 4 / 5.
BASIC_COSTS = ('HJ', 'JJ', 'TC', 'Geo', 'Enr')
N_COSTS = len(COST_NAMES)


def cost_index(name: str) -> int:
    """Return the position of a cost in :data:`COST_NAMES`, raising OcpInputError if unknown."""
    try:
        return COST_NAMES.index(name)
    except ValueError:
        msg = f'unknown cost {name!r}; expected one of {COST_NAMES}'
        raise OcpInputError(msg) from None


def check_vector(value, size: int, what: str, hint: str = '') -> np.ndarray:
    """Return ``value`` as a finite float array of shape (size,), else raise OcpInputError."""
    array = np.asarray(value, dtype=float)
    if array.shape != (size,):
        msg = f'{what} must have shape ({size},){hint}, got {array.shape}'
        raise OcpInputError(msg)
    if not np.all(np.isfinite(array)):
        msg = f'{what} must be finite, got {array}'
        raise OcpInputError(msg)
    return array


def cost_vector(values: Mapping[str, float] | Sequence[float] | np.ndarray,
                what: str = 'weights') -> np.ndarray:
    """Turn a {cost name: value} mapping or a (7,) sequence into a (7,) array.

    Sequences are in :data:`COST_NAMES` order; names missing from a mapping are 0; values
    must be non-negative. ``what`` names the argument in errors (:class:`OcpInputError`).
    """
    if isinstance(values, Mapping):
        vector = np.zeros(N_COSTS)
        for name, value in values.items():
            vector[cost_index(name)] = value
        values = vector
    vector = check_vector(values, N_COSTS, what, f' in the order {COST_NAMES}')
    if np.any(vector < 0.0):
        msg = f'{what} must be non-negative, got {vector}'
        raise OcpInputError(msg)
    return vector


def default_weights() -> np.ndarray:
    """Equal weights on the paper's five basic costs (eq. 4), shape (7,), summing to 1."""
    return cost_vector({name: 1.0 / len(BASIC_COSTS) for name in BASIC_COSTS})


@dataclass(frozen=True)
class CostSmoothing:
    """Smoothing constants of the non-differentiable integrands (eq. 2: energy, geodesic).

    ``|P|``, ``P = q'^T tau``, becomes ``sqrt(P^2 + eps^2) - eps``; ``sqrt(K2)``,
    ``K2 = q'^T M q'``, becomes ``sqrt(K2 + eps^2) - eps``.
    """

    energy_eps_w: float = setting(1e-3, 'Smoothing of |P| in the energy cost', unit='W',
                                  low=0.0, low_open=True)
    geodesic_eps: float = setting(1e-3, 'Smoothing of sqrt(K2) in the geodesic cost',
                                  unit='sqrt(J)', low=0.0, low_open=True)

    def __post_init__(self) -> None:
        """Check both constants; raise :class:`OcpInputError` naming a bad one."""
        check_settings(self, OcpInputError, 'ocp.smoothing.')


def _smooth_abs(value, eps: float):
    """Differentiable |value|: sqrt(value^2 + eps^2) - eps (zero at zero, error <= eps)."""
    return ca.sqrt(value ** 2 + eps ** 2) - eps


def _smooth_sqrt(value, eps: float):
    """Differentiable sqrt(value) for value >= 0: sqrt(value + eps^2) - eps."""
    return ca.sqrt(value + eps ** 2) - eps


# The arm's physical parameters as one NLP parameter vector: one compiled NLP for everyone.
ARM_PARAMETER_NAMES = (
    'upper_arm_m', 'forearm_m', 'upper_mass_kg', 'upper_com_m', 'upper_ixx_kgm2',
    'upper_iyy_kgm2', 'upper_izz_kgm2', 'fore_mass_kg', 'fore_com_m', 'fore_ixx_kgm2',
    'fore_iyy_kgm2', 'fore_izz_kgm2', 'gravity_mps2',
)
N_ARM_PARAMETERS = len(ARM_PARAMETER_NAMES)


def arm_parameter_vector(params: ArmParams) -> np.ndarray:
    """Flatten the arm's physical parameters in :data:`ARM_PARAMETER_NAMES` order, (13,)."""
    ua, fa = params.upper_arm, params.forearm
    return np.array([ua.length_m, fa.length_m, ua.mass_kg, ua.com_m, *ua.inertia_kgm2,
                     fa.mass_kg, fa.com_m, *fa.inertia_kgm2, params.gravity_mps2], dtype=float)


def _compact_dynamics_expr(q, qd, qdd, arm):
    """Torque (eq. 1), mass matrix and wrist position of the arm, see compact_dynamics."""
    l1, l2, m_u, c_u = arm[0], arm[1], arm[2], arm[3]
    inertia_u, m_f, c_f, inertia_f, gravity = arm[4:7], arm[7], arm[8], arm[9:12], arm[12]
    s1, c1 = ca.sin(q[0]), ca.cos(q[0])
    s2, c2 = ca.sin(q[1]), ca.cos(q[1])
    s23, c23 = ca.sin(q[1] + q[2]), ca.cos(q[1] + q[2])
    c3 = ca.cos(q[2])
    w_fore = qd[1] + qd[2]
    omega_upper = ca.vertcat(c2 * qd[0], -s2 * qd[0], qd[1])
    omega_fore = ca.vertcat(c23 * qd[0], -s23 * qd[0], w_fore)
    kinetic = (0.5 * ca.dot(omega_upper, inertia_u * omega_upper)
               + 0.5 * ca.dot(omega_fore, inertia_f * omega_fore))
    # CoM speeds: in-plane motion plus the plane's swing about x (lever: in-plane -y coord).
    kinetic += 0.5 * m_u * c_u ** 2 * (qd[1] ** 2 + (c2 * qd[0]) ** 2)
    lever_fore = l1 * c2 + c_f * c23
    kinetic += 0.5 * m_f * (l1 ** 2 * qd[1] ** 2 + c_f ** 2 * w_fore ** 2
                            + 2.0 * l1 * c_f * c3 * qd[1] * w_fore + (lever_fore * qd[0]) ** 2)
    potential = -gravity * s1 * (m_u * c_u * c2 + m_f * lever_fore)
    mass = ca.hessian(kinetic, qd)[0]
    momentum = mass @ qd
    tau = (mass @ qdd + ca.jtimes(momentum, q, qd) - ca.gradient(kinetic, q)
           + ca.gradient(potential, q))
    in_plane = ca.vertcat(l1 * s2 + l2 * s23, -(l1 * c2 + l2 * c23))
    wrist = ca.vertcat(in_plane[0], c1 * in_plane[1], s1 * in_plane[1])
    return tau, mass, wrist


def _cmul(a, b):
    """Multiply complex numbers held as (real, imaginary) pairs of expressions."""
    return (a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0])


def _unit_derivative_factors(rate, accel, jerk):
    """Return h_m with d^m/dt^m exp(i phi) = h_m exp(i phi), m = 0..3, as (re, im) pairs.

    ``rate, accel, jerk`` are phi', phi'', phi'''.
    """
    return [
        (1.0, 0.0),
        (0.0, rate),
        (-rate ** 2, accel),
        (-3.0 * rate * accel, jerk - rate ** 3),
    ]


def _hand_jerk_expr(q, qd, qdd, jerk, l1, l2):
    """Third time derivative of the model-frame wrist position, and its squared norm.

    With ``r_x - i r_y = i (l1 exp(-i q2) + l2 exp(-i (q2 + q3)))`` and
    ``p_y + i p_z = r_y exp(i q1)``, derivatives of ``exp(i phi)`` are short polynomials in
    phi', phi'', phi''' times itself: same values as nested ``jtimes``, a smaller Hessian.
    """
    point = [[0.0, 0.0] for _ in range(4)]  # (r_x^(m), r_y^(m)), m = 0..3
    for length, angle, rate, accel, jerk_phi in (
            (l1, q[1], qd[1], qdd[1], jerk[1]),
            (l2, q[1] + q[2], qd[1] + qd[2], qdd[1] + qdd[2], jerk[1] + jerk[2])):
        # phi = -angle; d^m/dt^m (i l exp(i phi)) = i l h_m exp(i phi).
        factors = _unit_derivative_factors(-rate, -accel, -jerk_phi)
        unit = (ca.cos(angle), -ca.sin(angle))
        for m in range(4):
            value = _cmul(_cmul((0.0, length), factors[m]), unit)
            point[m][0] += value[0]
            point[m][1] -= value[1]
    g = _unit_derivative_factors(qd[0], qdd[0], jerk[0])
    binomial = (1.0, 3.0, 3.0, 1.0)
    v_re, v_im = 0.0, 0.0
    for k in range(4):
        # Leibniz: (r_y exp(i q1))''' = exp(i q1) sum_k C(3, k) r_y^(k) g_(3-k).
        v_re += binomial[k] * point[k][1] * g[3 - k][0]
        v_im += binomial[k] * point[k][1] * g[3 - k][1]
    c1, s1 = ca.cos(q[0]), ca.sin(q[0])
    vector = ca.vertcat(point[3][0], c1 * v_re - s1 * v_im, s1 * v_re + c1 * v_im)
    return vector, point[3][0] ** 2 + v_re ** 2 + v_im ** 2


def compact_dynamics(params: ArmParams | None = None) -> ca.Function:
    """Derive eq. 1 of the arm in a compact symbolic form, for use inside the OCP.

    Same equations as :func:`ioc_worker.arm_model.arm_dynamics`, from the Lagrangian in
    the arm-plane frame, where products like ``c2 c23 + s2 s23 = c3`` collapse by hand
    (CasADi does not simplify them, and the cost derivatives grow with ``tau``):
    ``tau = M q'' + M' q' - dT/dq + dV/dq``.

    Without ``params`` the physical parameters are a fourth input ``arm`` (13,)
    (:func:`arm_parameter_vector`). Returns ``(q, qd, qdd[, arm]) -> (tau (3,), M (3, 3),
    wrist (3,))``, wrist in the model frame.
    """
    q = ca.SX.sym('q', N_JOINTS)
    qd = ca.SX.sym('qd', N_JOINTS)
    qdd = ca.SX.sym('qdd', N_JOINTS)
    arm = ca.SX.sym('arm', N_ARM_PARAMETERS)
    if params is not None:
        outputs = _compact_dynamics_expr(q, qd, qdd, ca.DM(arm_parameter_vector(params)))
        return ca.Function('compact_dynamics', [q, qd, qdd], list(outputs),
                           ['q', 'qd', 'qdd'], ['tau', 'M', 'wrist'])
    outputs = _compact_dynamics_expr(q, qd, qdd, arm)
    return ca.Function('compact_dynamics', [q, qd, qdd, arm], list(outputs),
                       ['q', 'qd', 'qdd', 'arm'], ['tau', 'M', 'wrist'])


def integrand_function(smoothing: CostSmoothing = CostSmoothing()) -> ca.Function:
    """Build the pointwise integrands of Table 1 and the derived signals.

    Returns ``(q (3,), qd (3,), qdd (3,), jerk (3,), arm (13,)) -> (integrands (7,),
    tau (3,), tau_dot (3,), wrist (3,), wrist_jerk (3,))``, integrands in :data:`COST_NAMES`
    order: ``|p'''|^2, |q''|^2, |q'''|^2, |tau'|^2, |tau|^2, |q'^T tau|, sqrt(q'^T M q')``
    (the last two smoothed).
    """
    q = ca.SX.sym('q', N_JOINTS)
    qd = ca.SX.sym('qd', N_JOINTS)
    qdd = ca.SX.sym('qdd', N_JOINTS)
    jerk = ca.SX.sym('jerk', N_JOINTS)
    arm = ca.SX.sym('arm', N_ARM_PARAMETERS)
    chain = ca.vertcat(q, qd, qdd)
    chain_dot = ca.vertcat(qd, qdd, jerk)

    def time_derivative(expr):
        # Exact d/dt along the state chain; q'''' = 0 inside an interval.
        return ca.jtimes(expr, chain, chain_dot)

    tau, mass, wrist = _compact_dynamics_expr(q, qd, qdd, arm)
    tau_dot = time_derivative(tau)
    wrist_jerk, wrist_jerk_sq = _hand_jerk_expr(q, qd, qdd, jerk, arm[0], arm[1])
    power = ca.dot(qd, tau)
    speed_sq = ca.dot(qd, mass @ qd)
    integrands = ca.vertcat(
        wrist_jerk_sq,                                      # HJ
        ca.sumsqr(qdd),                                     # JA
        ca.sumsqr(jerk),                                    # JJ
        ca.sumsqr(tau_dot),                                 # TC
        ca.sumsqr(tau),                                     # Tor
        _smooth_abs(power, smoothing.energy_eps_w),         # Enr
        _smooth_sqrt(speed_sq, smoothing.geodesic_eps),     # Geo
    )
    # Common-subexpression elimination: fewer operations in the NLP's Hessian.
    outputs = ca.cse([integrands, tau, tau_dot, wrist, wrist_jerk])
    return ca.Function('reach_integrands', [q, qd, qdd, jerk, arm], outputs,
                       ['q', 'qd', 'qdd', 'jerk', 'arm'],
                       ['integrands', 'tau', 'tau_dot', 'wrist', 'wrist_jerk'])


def propagate(x, jerk, step_s):
    """Advance the triple integrator exactly over one interval of constant jerk.

    ``x`` (9,) is ``(q, q', q'')``, ``jerk`` (3,), ``0 <= step_s <= h``; numbers or CasADi
    expressions alike. Returns the state (9,), same type as ``x``.
    """
    q, qd, qdd = x[0:3], x[3:6], x[6:9]
    s = step_s
    q_new = q + s * qd + s ** 2 / 2 * qdd + s ** 3 / 6 * jerk
    qd_new = qd + s * qdd + s ** 2 / 2 * jerk
    qdd_new = qdd + s * jerk
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return ca.vertcat(q_new, qd_new, qdd_new)
    return np.concatenate([q_new, qd_new, qdd_new])


def gauss_legendre(n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1], shapes (n_points,), weights sum to 1."""
    nodes, weights = np.polynomial.legendre.leggauss(n_points)
    return 0.5 * (nodes + 1.0), 0.5 * weights


def interval_cost_function(n_quadrature: int = 2,
                           smoothing: CostSmoothing = CostSmoothing()) -> ca.Function:
    """Build the seven cost integrals of Table 1 over one interval of constant jerk.

    Returns ``(x (9,), jerk (3,), step_s, arm (13,)) -> costs (7,)``: integrals over
    ``[t_k, t_k + step_s]`` from state ``x`` at ``t_k``, :data:`COST_NAMES` order.
    """
    if n_quadrature < 1:
        msg = f'need n_quadrature >= 1, got {n_quadrature}'
        raise OcpInputError(msg)
    integrands = integrand_function(smoothing)
    x = ca.SX.sym('x', N_STATES)
    jerk = ca.SX.sym('jerk', N_JOINTS)
    step = ca.SX.sym('step_s')
    arm = ca.SX.sym('arm', N_ARM_PARAMETERS)
    total = ca.SX.zeros(N_COSTS)
    for node, weight in zip(*gauss_legendre(n_quadrature)):
        point = propagate(x, jerk, node * step)
        total += weight * integrands(point[0:3], point[3:6], point[6:9], jerk, arm)[0]
    return ca.Function('interval_costs', [x, jerk, step, arm], [step * total],
                       ['x', 'jerk', 'step_s', 'arm'], ['costs'])


def discretised_cost_function(n_intervals: int, n_quadrature: int = 2,
                              smoothing: CostSmoothing = CostSmoothing()) -> ca.Function:
    """Build the seven cost integrals of Table 1 as a function of the discretised trajectory.

    Returns ``(x (9, N+1), jerk (3, N), duration_s, arm (13,)) -> costs (7,)``
    (:data:`COST_NAMES` order); column k of ``x`` is the state at ``t_k = k T / N``, of
    ``jerk`` the jerk on ``[t_k, t_k+1)``.
    """
    if n_intervals < 1:
        msg = f'need n_intervals >= 1, got {n_intervals}'
        raise OcpInputError(msg)
    interval = interval_cost_function(n_quadrature, smoothing)
    x = ca.SX.sym('x', N_STATES, n_intervals + 1)
    jerk = ca.SX.sym('jerk', N_JOINTS, n_intervals)
    duration = ca.SX.sym('duration_s')
    arm = ca.SX.sym('arm', N_ARM_PARAMETERS)
    per_interval = interval.map(n_intervals)(x[:, :n_intervals], jerk, duration / n_intervals,
                                             arm)
    return ca.Function('reach_costs', [x, jerk, duration, arm], [ca.sum2(per_interval)],
                       ['x', 'jerk', 'duration_s', 'arm'], ['costs'])


def evaluate_costs(params: ArmParams | ArmDynamics, x_nodes: np.ndarray, jerk: np.ndarray,
                   duration_s: float, n_quadrature: int = 2,
                   smoothing: CostSmoothing = CostSmoothing()) -> dict[str, float]:
    """Evaluate all seven costs of Table 1 on a numeric discretised trajectory.

    ``x_nodes`` (N+1, 9): node states ``(q, q', q'')``; ``jerk`` (N, 3): piecewise-constant
    joint jerk. Returns {cost name: value} for all :data:`COST_NAMES`.
    """
    if isinstance(params, ArmDynamics):
        params = params.params
    x_nodes = np.asarray(x_nodes, dtype=float)
    jerk = np.asarray(jerk, dtype=float)
    n = len(jerk)
    if x_nodes.shape != (n + 1, N_STATES) or jerk.shape != (n, N_JOINTS):
        msg = f'expected x_nodes (N+1, 9) and jerk (N, 3), got {x_nodes.shape}, {jerk.shape}'
        raise OcpInputError(msg)
    function = discretised_cost_function(n, n_quadrature, smoothing)
    values = np.asarray(function(x_nodes.T, jerk.T, float(duration_s),
                                 arm_parameter_vector(params))).ravel()
    return dict(zip(COST_NAMES, (float(v) for v in values)))
