"""Inverse optimal control on synthetic ground truth and on a real reach."""

import numpy as np
import pytest

from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.costs import BASIC_COSTS
from ioc_worker.errors import IocError
from ioc_worker.ioc import (
    basic_weights, compare_with_single_costs, InverseOptimalControl, IocConfig,
    observed_reach, reach_window, synthetic_observation,
)
from reach_eval.ue_adl import default_dataset_root, load_person

X_START = np.r_[1.6, 0.1, 1.4, np.zeros(6)]
X_END = np.r_[1.5, 0.8, 0.6, np.zeros(6)]
TRUTH = np.array([0.25, 0.3, 0.25, 0.1, 0.1])


@pytest.fixture(scope='module')
def params():
    return arm_params_from_anthropometry(1.75, 75.0)


@pytest.fixture(scope='module')
def ioc(params):
    with InverseOptimalControl(params, IocConfig()) as solver:
        yield solver


@pytest.fixture(scope='module')
def noise_free(ioc, params):
    syn = synthetic_observation(ioc.ocp, X_START, X_END, 1.0, TRUTH)
    reach = observed_reach(syn['t_s'], syn['shoulder_m'], syn['elbow_m'], syn['wrist_m'],
                           'R', params, window=syn['window'])
    return syn, reach, ioc.solve(reach)


def test_noise_free_synthetic_alpha_recovered(noise_free):
    syn, reach, result = noise_free
    np.testing.assert_allclose(reach.x_start, X_START, atol=1e-9)
    assert result.alpha.sum() == pytest.approx(1.0)
    # Absolute work equals the change of mechanical energy wherever the joint power keeps
    # its sign, so on this reach the energy weight barely moves the trajectory and DTW
    # cannot see it: the identifiability report must say so.
    report = result.identifiability
    assert report['Enr']['dtw_increase_m'] < 1e-6
    identifiable = [i for i, name in enumerate(BASIC_COSTS)
                    if report[name]['dtw_increase_m'] > 1e-5]
    assert [BASIC_COSTS[i] for i in identifiable] == ['HJ', 'JJ', 'TC', 'Geo']
    # Every identifiable weight is recovered within 0.03 (normalised over those weights).
    got = result.alpha[identifiable] / result.alpha[identifiable].sum()
    truth = TRUTH[identifiable] / TRUTH[identifiable].sum()
    assert np.all(np.abs(got - truth) <= 0.03), (got, truth)
    # The optimum reproduces the observation (DTW of 51 points, metres).
    assert result.averaged_dtw_m < 2e-4
    assert len(result.runs) == 3
    assert {r.radius for r in result.runs} == {0.15, 0.3, 0.45}
    assert result.n_ocp > 3 * 10


def test_noisy_synthetic_wrist_reconstructed(ioc, params):
    # 0.6 s of rest on each side, as before a real reach (UE-ADL median onset 0.61 s).
    syn = synthetic_observation(ioc.ocp, X_START, X_END, 1.0, TRUTH, noise_m=0.005,
                                rng=np.random.default_rng(7), shoulder_m=(0.1, -0.2, 0.3),
                                rest_s=0.6)
    reach = observed_reach(syn['t_s'], syn['shoulder_m'], syn['elbow_m'], syn['wrist_m'],
                           'R', params, window=syn['window'])
    result = ioc.solve(reach)
    # Reconstructed wrist trajectory vs the noise-free truth, at the truth's nodes.
    truth_wrist = syn['solution'].wrist_m
    rms = np.sqrt(np.mean(np.sum((result.solution.wrist_m - truth_wrist) ** 2, axis=1)))
    assert rms < 1.5e-3


@pytest.mark.parametrize('restart', ['converged', 'on_bound'])
def test_weight_above_joint_jerk_restarts_the_run(params, restart):
    # Torque change dominates: its weight reaches 1 (relative to the fixed joint jerk),
    # so the run must restart with TC fixed (Sec. 3.2.3), either after convergence or
    # as soon as a best point reaches the bound; both reproduce the observed reach.
    truth = np.array([0.1, 0.2, 0.5, 0.1, 0.1])
    config = IocConfig(parallel=False, radii=(0.3,), restart=restart)
    with InverseOptimalControl(params, config) as solver:
        syn = synthetic_observation(solver.ocp, X_START, X_END, 1.0, truth)
        reach = observed_reach(syn['t_s'], syn['shoulder_m'], syn['elbow_m'],
                               syn['wrist_m'], 'R', params, window=syn['window'])
        result = solver.solve(reach)
    assert result.runs[0].fixed[:2] == ('JJ', 'TC')
    assert np.argmax(result.alpha) == BASIC_COSTS.index('TC')
    assert result.averaged_dtw_m < 1e-4
    # Measured: 77 solves in the run when restarting after convergence, 57 on the bound.
    assert result.runs[0].n_ocp < {'converged': 90, 'on_bound': 70}[restart]


def test_composite_beats_single_costs_on_synthetic(ioc, noise_free):
    _, reach, result = noise_free
    errors = compare_with_single_costs(ioc.ocp, reach, result)
    assert set(errors) == {'composite', *BASIC_COSTS}
    composite = errors['composite']['end_effector_m']
    assert all(composite < errors[name]['end_effector_m'] for name in BASIC_COSTS)


def test_real_reach_runs_and_reports(ioc, params):
    trial = load_person('ADL003', default_dataset_root())[0]
    reach = observed_reach(trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m,
                           trial.side, params)
    assert 0.5 < reach.duration_s < 2.0
    result = ioc.solve(reach)
    assert result.alpha.min() >= 0 and result.alpha.sum() == pytest.approx(1.0)
    # A composite-model reach is within a few centimetres of the real one (averaged DTW).
    assert result.averaged_dtw_m < 0.03


def test_input_errors():
    with pytest.raises(IocError, match='non-negative'):
        basic_weights([0.1, -0.2, 0.3, 0.4, 0.5])
    with pytest.raises(IocError, match='no reach'):
        reach_window(np.arange(50) * 0.01, np.zeros((50, 3)))
    with pytest.raises(IocError, match="ioc.restart: expected one of 'converged', 'on_bound'"):
        IocConfig(restart='never')
    with pytest.raises(IocError, match='ioc.search_tol: expected > 0'):
        IocConfig(search_tol=0.0)
