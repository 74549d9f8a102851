"""Tests of the reaching OCP (Sec. 3.2.1-3.2.2): costs of Table 1, solutions, errors."""

import shutil

import numpy as np
import pytest

from ioc_worker.arm_model import arm_dynamics, arm_params_from_anthropometry, forward_kinematics
from ioc_worker.costs import (
    arm_parameter_vector, BASIC_COSTS, compact_dynamics, COST_NAMES, cost_vector,
    default_weights, evaluate_costs, integrand_function, propagate,
)
from ioc_worker.errors import OcpInputError, OcpSolveError
from ioc_worker.ocp import OcpConfig, OcpSolution, ReachingOcp, scale_factors_from_optima

Q_REST = np.array([np.pi / 2, 0.1, 1.4])
# Realistic reach targets (Sec. 3.2 data: q2 ~ 0.6-0.9 rad, q3 ~ 0.4-1.0 rad).
TARGETS = [np.array([1.4, 0.8, 0.7]), np.array([1.2, 0.9, 0.5]), np.array([1.6, 0.6, 1.0])]
MIN_JERK = (lambda s: 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)


@pytest.fixture(scope='module')
def params():
    return arm_params_from_anthropometry(height_m=1.80, mass_kg=80.0, sex='M')


@pytest.fixture(scope='module')
def dynamics(params):
    return arm_dynamics(params)


@pytest.fixture(scope='module')
def ocp(dynamics):
    return ReachingOcp(dynamics, OcpConfig(n_intervals=50))


@pytest.fixture(scope='module')
def single_optima(ocp):
    return ocp.single_cost_optima(Q_REST, TARGETS[0], 1.0, costs=COST_NAMES)


def random_states(rng, n):
    q = rng.uniform([-0.5, -0.5, 0.2], [2.2, 1.3, 2.4], size=(n, 3))
    return q, rng.normal(size=(n, 3)), rng.normal(scale=3.0, size=(n, 3))


def test_compact_dynamics_equal_the_arm_model(params, dynamics):
    rng = np.random.default_rng(0)
    function = compact_dynamics(params)
    parametric = compact_dynamics()
    for q, qd, qdd in zip(*random_states(rng, 200)):
        tau, mass, wrist = (np.asarray(v).ravel() for v in function(q, qd, qdd))
        tau_p = np.asarray(parametric(q, qd, qdd, arm_parameter_vector(params))[0]).ravel()
        np.testing.assert_allclose(tau_p, tau, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(tau, np.asarray(dynamics.inverse_dynamics(q, qd, qdd)).ravel(),
                                   atol=1e-10)
        np.testing.assert_allclose(mass, np.asarray(dynamics.mass_matrix(q)).ravel(),
                                   atol=1e-12)
        np.testing.assert_allclose(wrist, forward_kinematics(q, params.lengths_m)[1],
                                   atol=1e-14)


def test_chain_rule_derivatives_match_finite_differences(dynamics, params):
    """The torque change and the hand jerk are exact time derivatives of the motion."""
    rng = np.random.default_rng(1)
    integrands = integrand_function()
    arm = arm_parameter_vector(params)
    q, qd, qdd = random_states(rng, 5)
    for x, jerk in zip(np.hstack([q, qd, qdd]), rng.normal(scale=20.0, size=(5, 3))):
        step = 1e-3
        samples = [propagate(x, jerk, s) for s in (-2 * step, -step, 0.0, step, 2 * step)]
        tau = [np.asarray(dynamics.inverse_dynamics(s[0:3], s[3:6], s[6:9])).ravel()
               for s in samples]
        wrist = [forward_kinematics(s[0:3], params.lengths_m)[1] for s in samples]
        values, _, tau_dot, _, wrist_jerk = (
            np.asarray(v).ravel() for v in integrands(x[0:3], x[3:6], x[6:9], jerk, arm))
        assert values[COST_NAMES.index('HJ')] == pytest.approx(np.sum(wrist_jerk ** 2),
                                                               rel=1e-12)
        assert values[COST_NAMES.index('TC')] == pytest.approx(np.sum(tau_dot ** 2), rel=1e-12)
        np.testing.assert_allclose(tau_dot, (tau[3] - tau[1]) / (2 * step), rtol=1e-5,
                                   atol=1e-4)
        fd_jerk = (wrist[4] - 2 * wrist[3] + 2 * wrist[1] - wrist[0]) / (2 * step ** 3)
        np.testing.assert_allclose(wrist_jerk, fd_jerk, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize('target', TARGETS)
@pytest.mark.parametrize('duration_s', [0.7, 1.5])
def test_joint_jerk_optimum_is_the_minimum_jerk_polynomial(ocp, target, duration_s):
    sol = ocp.solve(Q_REST, target, duration_s, {'JJ': 1.0})
    reference = Q_REST + np.outer(MIN_JERK(sol.t_s / duration_s), target - Q_REST)
    # The piecewise-constant-jerk optimum converges with h^2; at N = 50 it is within
    # 1.1e-4 of the polynomial per radian of displacement.
    np.testing.assert_allclose(sol.q_rad, reference, atol=5e-4, rtol=0)
    # Rest-to-rest optimum: the continuous cost is 720 |dq|^2 / T^5; the piecewise-constant
    # jerk needs slightly more (0.2 % at N = 50, again O(h^2)).
    expected = 720.0 * np.sum((target - Q_REST) ** 2) / duration_s ** 5
    assert expected <= sol.cost_terms['JJ'] <= expected * 1.005


@pytest.mark.parametrize('target', TARGETS)
def test_hand_jerk_optimum_is_a_straight_minimum_jerk_hand_path(ocp, target):
    """Flash and Hogan (1985): straight hand path with the minimum-jerk speed profile."""
    sol = ocp.solve(Q_REST, target, 1.0, {'HJ': 1.0})
    start, end = sol.wrist_m[0], sol.wrist_m[-1]
    length = np.linalg.norm(end - start)
    direction = (end - start) / length
    along = (sol.wrist_m - start) @ direction
    off_line = np.linalg.norm(sol.wrist_m - start - np.outer(along, direction), axis=1)
    # Tolerances 1e-3 of the path length: the joint-space analogue above shows the
    # discretisation error at N = 50 is about 1e-4 of the displacement; 1e-3 leaves a
    # margin for the nonlinear map to the hand (measured: 1.5e-4 to 2.6e-4).
    assert off_line.max() < 1e-3 * length
    np.testing.assert_allclose(along / length, MIN_JERK(sol.t_s / sol.t_s[-1]), atol=1e-3)


def check_solution(sol: OcpSolution, dynamics, params, x_start, x_end, tol=1e-6):
    tau = dynamics.inverse_dynamics_batch(sol.q_rad, sol.qd_rad_s, sol.qdd_rad_s2)
    np.testing.assert_allclose(sol.tau_nm, tau, atol=1e-9, rtol=0)
    x = sol.x_nodes
    step = sol.t_s[1] - sol.t_s[0]
    propagated = np.array([propagate(x[k], sol.jerk_rad_s3[k], step)
                           for k in range(len(sol.jerk_rad_s3))])
    assert np.abs(propagated - x[1:]).max() < tol, 'continuity (multiple shooting) violated'
    assert np.all(sol.q_rad >= params.q_min_rad - tol)
    assert np.all(sol.q_rad <= params.q_max_rad + tol)
    np.testing.assert_allclose(x[0], x_start, atol=tol, rtol=0)
    np.testing.assert_allclose(x[-1], x_end, atol=tol, rtol=0)
    np.testing.assert_allclose(sol.wrist_m, forward_kinematics(sol.q_rad, params.lengths_m)[1],
                               atol=1e-12)
    assert set(sol.cost_terms) == set(COST_NAMES)
    assert all(np.isfinite(v) and v >= 0.0 for v in sol.cost_terms.values())


@pytest.mark.parametrize('name', COST_NAMES)
def test_single_cost_solutions_are_feasible(single_optima, dynamics, params, name):
    rest = np.zeros(6)
    check_solution(single_optima[name], dynamics, params, np.r_[Q_REST, rest],
                   np.r_[TARGETS[0], rest])


def test_composite_solution_is_feasible_and_reports_its_costs(ocp, dynamics, params):
    x_start = np.r_[Q_REST, 0.1, -0.2, 0.0, 0.5, 0.0, -1.0]
    x_end = np.r_[TARGETS[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    sol = ocp.solve(x_start, x_end, 1.2, default_weights())
    check_solution(sol, dynamics, params, x_start, x_end)
    assert sol.status in ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
    recomputed = evaluate_costs(dynamics, sol.x_nodes, sol.jerk_rad_s3, 1.2)
    for name in COST_NAMES:
        assert recomputed[name] == pytest.approx(sol.cost_terms[name], rel=1e-10)
    weighted = sum(default_weights()[i] * sol.cost_terms[n] for i, n in enumerate(COST_NAMES))
    assert sol.objective == pytest.approx(weighted, rel=1e-9)


def test_warm_start_needs_fewer_iterations(ocp):
    rng = np.random.default_rng(2)
    scales = cost_vector({'HJ': 20.0, 'JJ': 1.0, 'TC': 20.0, 'Geo': 2000.0, 'Enr': 300.0})
    cold = ocp.solve(Q_REST, TARGETS[0], 1.0, default_weights(), scales=scales)
    weights = default_weights() * (1.0 + 0.05 * rng.standard_normal(len(COST_NAMES)))
    weights = np.clip(weights, 0.0, None)
    fresh = ocp.solve(Q_REST, TARGETS[0], 1.0, weights, scales=scales)
    warm = ocp.solve(Q_REST, TARGETS[0], 1.0, weights, scales=scales, warm_start=cold)
    assert warm.warm_started and not fresh.warm_started
    assert warm.iterations < fresh.iterations
    np.testing.assert_allclose(warm.q_rad, fresh.q_rad, atol=1e-6)


def test_loose_tolerance_takes_fewer_iterations_and_stays_close(ocp):
    # The IOC's search solves (IocConfig.search_tol): a looser IPOPT tolerance, warm
    # started from other weights, ends within micrometres of the accurate optimum.
    rng = np.random.default_rng(3)
    previous = ocp.solve(Q_REST, TARGETS[1], 0.9, default_weights())
    tight_iterations, loose_iterations = 0, 0
    for _ in range(4):
        weights = np.clip(default_weights() * (1.0 + 0.3 * rng.standard_normal(7)), 0, None)
        tight = ocp.solve(Q_REST, TARGETS[1], 0.9, weights, warm_start=previous)
        loose = ocp.solve(Q_REST, TARGETS[1], 0.9, weights, warm_start=previous, tol=1e-4)
        tight_iterations += tight.iterations
        loose_iterations += loose.iterations
        assert np.max(np.abs(loose.wrist_m - tight.wrist_m)) < 1e-6
    assert loose_iterations < tight_iterations


def test_warm_single_cost_optima_give_the_same_scale_factors(ocp, single_optima):
    cold = ocp.single_cost_optima(Q_REST, TARGETS[0], 1.0, warm_start=False)
    warm = {name: single_optima[name] for name in BASIC_COSTS}
    assert not any(cold[name].warm_started for name in BASIC_COSTS)
    assert all(warm[name].warm_started for name in BASIC_COSTS if name != 'JJ')
    np.testing.assert_allclose(scale_factors_from_optima(warm, normalise=True),
                               scale_factors_from_optima(cold, normalise=True), rtol=1e-4)
    for name in BASIC_COSTS:
        np.testing.assert_allclose(warm[name].wrist_m, cold[name].wrist_m, atol=1e-4)
    assert (sum(warm[name].iterations for name in BASIC_COSTS)
            < sum(cold[name].iterations for name in BASIC_COSTS))


def test_scale_factors_follow_eq_6(ocp, single_optima):
    scales = ocp.scale_factors(Q_REST, TARGETS[0], 1.0)
    assert scales.shape == (len(COST_NAMES),)
    assert scales[COST_NAMES.index('JJ')] == pytest.approx(1.0)
    assert np.all(scales > 0.0)
    optima = {name: single_optima[name] for name in BASIC_COSTS}
    j_max = {n: max(sol.cost_terms[n] for sol in optima.values()) for n in COST_NAMES}
    for i, name in enumerate(COST_NAMES):
        assert scales[i] == pytest.approx(j_max[name] / j_max['JJ'], rel=1e-6)
    balanced = scale_factors_from_optima(optima, normalise=True)
    np.testing.assert_allclose(balanced * scales, 1.0, rtol=1e-6)
    with pytest.raises(OcpInputError, match="must include 'JJ'"):
        ocp.scale_factors(Q_REST, TARGETS[0], 1.0, costs=('HJ', 'TC'))


def test_iteration_limit_raises_with_the_status(params):
    small = ReachingOcp(params, OcpConfig(n_intervals=5, max_iter=1))
    with pytest.raises(OcpSolveError, match='Maximum_Iterations_Exceeded') as info:
        small.solve(Q_REST, TARGETS[0], 1.0, {'JJ': 1.0})
    assert info.value.status == 'Maximum_Iterations_Exceeded'


def test_infeasible_problem_raises_with_the_status(params):
    # 0.7 rad in 0.5 s cannot be done below 0.2 rad/s.
    slow = ReachingOcp(params, OcpConfig(n_intervals=5, qd_limit_rad_s=0.2))
    with pytest.raises(OcpSolveError, match='Infeasible_Problem_Detected'):
        slow.solve(Q_REST, TARGETS[0], 0.5, {'JJ': 1.0})


@pytest.mark.parametrize('kwargs, match', [
    ({'x_start': [np.nan, 0.1, 1.4]}, 'x_start must be finite'),
    ({'x_start': np.zeros(4)}, r'x_start must have shape \(9,\), got \(4,\)'),
    ({'x_end': [1.4, 0.8, 3.0]}, r'x_end joint angles .* outside the joint limits'),
    ({'x_start': [-2.0, 0.1, 1.4]}, r'x_start joint angles .* outside the joint limits'),
    ({'duration_s': 0.0}, 'duration_s must be finite and > 0'),
    ({'duration_s': -1.0}, 'duration_s must be finite and > 0'),
    ({'duration_s': float('inf')}, 'duration_s must be finite and > 0'),
    ({'weights': -default_weights()}, 'weights must be non-negative'),
    ({'weights': np.zeros(7)}, 'at least one weight must be positive'),
    ({'weights': np.ones(5)}, r'weights must have shape \(7,\)'),
    ({'weights': {'XX': 1.0}}, "unknown cost 'XX'"),
    ({'scales': np.full(7, np.inf)}, 'scales must be finite'),
    ({'scales': np.zeros(7)}, 'positive weight need a positive scale'),
    ({'warm_start': 'previous'}, 'warm_start must be an OcpSolution'),
    ({'tol': 0.0}, 'tol must be finite and > 0'),
])
def test_invalid_input_raises(ocp, kwargs, match):
    args = {'x_start': Q_REST, 'x_end': TARGETS[0], 'duration_s': 1.0,
            'weights': default_weights()}
    args.update(kwargs)
    with pytest.raises(OcpInputError, match=match):
        ocp.solve(**args)
    assert issubclass(OcpInputError, ValueError)


def test_codegen_falls_back_without_a_compiler(params, tmp_path):
    config = OcpConfig(n_intervals=5, codegen=True, cache_dir=str(tmp_path),
                       compiler=str(tmp_path / 'no-such-cc'))
    with pytest.warns(RuntimeWarning, match='code generation unavailable'):
        fallback = ReachingOcp(params, config)
    assert fallback.codegen_library is None
    sol = fallback.solve(Q_REST, TARGETS[0], 1.0, {'JJ': 1.0})
    assert sol.status == 'Solve_Succeeded'
    assert list(tmp_path.iterdir()) == []


def test_codegen_library_is_compiled_once_and_gives_the_same_solution(params, tmp_path):
    if shutil.which('gcc') is None:
        pytest.skip('no gcc')
    # -O0 keeps the one-off compilation short in the test (a few seconds).
    config = OcpConfig(n_intervals=5, codegen=True, cache_dir=str(tmp_path),
                       compiler_flags=('-O0',))
    compiled = ReachingOcp(params, config)
    assert compiled.codegen_library is not None and compiled.codegen_library.is_file()
    assert [p.name for p in tmp_path.iterdir()] == [compiled.codegen_library.name]
    mtime = compiled.codegen_library.stat().st_mtime_ns
    again = ReachingOcp(params, config)
    assert again.codegen_library == compiled.codegen_library
    assert again.codegen_library.stat().st_mtime_ns == mtime
    reference = ReachingOcp(params, OcpConfig(n_intervals=5))
    for ocp in (compiled, reference):
        sol = ocp.solve(Q_REST, TARGETS[0], 1.0, default_weights())
        warm = ocp.solve(Q_REST, TARGETS[0], 1.0, default_weights() * 1.1, warm_start=sol)
        if ocp is compiled:
            expected = (sol.q_rad, warm.q_rad)
    np.testing.assert_allclose(sol.q_rad, expected[0], atol=1e-8)
    np.testing.assert_allclose(warm.q_rad, expected[1], atol=1e-8)
