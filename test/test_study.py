"""The study command: its parts on known answers, and the quick run end to end."""

import json
import math

import numpy as np
import pytest
from scipy.stats import f_oneway

from ioc_worker.arm_model import forward_kinematics
from ioc_worker.costs import BASIC_COSTS
from reach_study.board import (
    board_params, board_reaches, inverse_kinematics, PlantedRule, start_postures_deg,
    target_positions,
)
from reach_study.errors import StudyError
from reach_study.identify import identified_contributions, IdentifyConfig
from reach_study.statistics import anova_table, fit_discomfort, line_fit
from reach_tools import study

REPORT_FILES = ('study.md', 'study.json', 'recovery.png', 'fig6_real.png',
                'fig8_discomfort.png', 'fig11_gpr_update.png')


def test_board_design_is_factorial_and_reachable():
    reaches = board_reaches()
    assert len(reaches) == 108 and len({r.case_id for r in reaches}) == 108
    postures = start_postures_deg()
    # q2 and q3 take two values each, whatever the other levels: no confounding.
    assert len(np.unique(postures[:, 1])) == 2 and len(np.unique(postures[:, 2])) == 2
    params = board_params()
    for target in target_positions(params):
        q = inverse_kinematics(target, params)
        np.testing.assert_allclose(forward_kinematics(q, params.lengths_m)[1], target,
                                   atol=1e-9)
    alpha = np.array([r.alpha for r in reaches])
    np.testing.assert_allclose(alpha.sum(axis=1), 1.0)
    assert np.all(alpha[:, BASIC_COSTS.index('Enr')] == 0.0)
    with pytest.raises(StudyError, match='out of reach'):
        inverse_kinematics(np.array([0.9, 0.0, 0.1]), params)


def test_planted_rule_follows_discomfort_and_ignores_q3():
    rule = PlantedRule(variability=0.0)
    q_end = np.radians([45.0, 60.0, 70.0])
    low = rule.weights(np.radians([40.0, 10.0, 13.0]), q_end)
    high = rule.weights(np.radians([-20.0, 35.0, 13.0]), q_end)
    tc = BASIC_COSTS.index('TC')
    assert high[tc] > low[tc]  # the dynamics share grows with discomfort
    same = rule.weights(np.radians([-20.0, 35.0, 40.0]), q_end)
    np.testing.assert_allclose(same, high)


def test_identification_drops_an_unseen_weight_and_keeps_the_rest():
    alpha = np.array([0.2, 0.4, 0.2, 0.1, 0.1])
    cov = np.diag([1e-5, 0.0, 1e-5, 1e-5, 1e6])  # relative weights; Enr unseen
    found = identified_contributions(alpha, cov)
    assert found['unseen'] == ['Enr'] and found['share']['Enr'] is None
    assert found['share']['JJ'] == pytest.approx(0.4 / 0.9)
    assert all(found['identified'][n] for n in ('HJ', 'JJ', 'TC', 'Geo', 'Dyn'))
    # A sum can be identified though its members trade off: TC and Enr anti-correlated.
    cov = np.zeros((5, 5))
    cov[2, 2] = cov[4, 4] = 0.04
    cov[2, 4] = cov[4, 2] = -0.04
    found = identified_contributions(alpha, cov)
    assert not found['identified']['TC'] and not found['identified']['Enr']
    assert found['identified']['Dyn']
    with pytest.raises(StudyError, match='identify.identified_se'):
        IdentifyConfig(identified_se=0.0)


def test_anova_is_statsmodels_and_matches_a_one_way_test():
    rng = np.random.default_rng(3)
    rows = [{'y': float(g == 'b') + rng.normal(0, 0.5), 'g': g, 'h': h}
            for g in 'abc' for h in 'xy' for _ in range(6)]
    one_way = anova_table(rows, 'y', ['g'], ['g'])[0]
    groups = [[r['y'] for r in rows if r['g'] == g] for g in 'abc']
    reference = f_oneway(*groups)
    assert one_way['F'] == pytest.approx(reference.statistic)
    assert one_way['p'] == pytest.approx(reference.pvalue)
    assert (one_way['df'], one_way['df_resid']) == (2, 33)
    two_way = {r['factor']: r for r in anova_table(rows, 'y', ['g', 'h'], ['g', 'h'])}
    assert two_way['g']['p'] < 0.01 and two_way['h']['p'] > 0.05


def test_discomfort_fit_recovers_the_betas_of_an_exact_rule():
    rule = PlantedRule(variability=0.0)
    reaches = board_reaches(rule)
    q_s = np.array([r.q_start_rad for r in reaches])
    q_e = np.array([r.q_end_rad for r in reaches])
    c = rule.dyn_offset + rule.dyn_slope * rule.discomfort(q_s, q_e)
    fit = fit_discomfort(q_s, q_e, c)
    assert fit['beta1'] == pytest.approx(rule.beta1, abs=1e-4)
    assert fit['beta2'] == pytest.approx(rule.beta2, abs=1e-4)
    assert fit['r2'] == pytest.approx(1.0) and not fit['at_bound']
    # Reference: maximising R^2 over the betas is least squares on the three terms of
    # eq. 13; the betas are the ratios of their coefficients to the first one's.
    deg_s, deg_e = np.degrees(q_s), np.degrees(q_e)
    terms = np.column_stack([np.ones(len(c)), (90 - deg_s[:, 0]) / 180, deg_s[:, 1] / 180,
                             (deg_e[:, 0] - deg_s[:, 0]) / 180])
    noisy = c + np.random.default_rng(0).normal(0, 0.02, len(c))
    coef = np.linalg.lstsq(terms, noisy, rcond=None)[0]
    fit = fit_discomfort(q_s, q_e, noisy)
    assert fit['beta1'] == pytest.approx(coef[2] / coef[1], abs=1e-3)
    assert fit['beta2'] == pytest.approx(coef[3] / coef[1], abs=1e-3)
    assert line_fit([0, 1, 2], [1, 3, 5])[1:] == pytest.approx((2.0, 1.0))


def _numbers(value, key=''):
    """Yield (key, number) of every number in a JSON document."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _numbers(v, k)
    elif isinstance(value, list):
        for v in value:
            yield from _numbers(v, key)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield key, value


@pytest.fixture(scope='module')
def quick_study(tmp_path_factory):
    out = tmp_path_factory.mktemp('study')
    code = study.main(['--quick', '--out', str(out), '--workers', '2', '--no-progress'])
    return out, code


def test_quick_study_writes_a_sane_report(quick_study, capsys):
    out, code = quick_study
    assert code == 0
    report = out / 'report'
    for name in REPORT_FILES:
        assert (report / name).stat().st_size > 0, name
    doc = json.loads((report / 'study.json').read_text())
    assert doc['board']['n_ok'] == 24 and doc['real']['n_ok'] == 7
    for key, value in _numbers(doc):
        assert math.isfinite(value), key
        if key == 'p':
            assert 0.0 <= value <= 1.0
        if key == 'r2':
            assert 0.0 <= value <= 1.0 + 1e-12
        if key in ('F', 'sum_sq', 'mae', 'max_abs'):
            assert value >= 0.0, key
    tables = doc['board']['anova']['recovered']
    assert {row['factor'] for row in tables['Dyn']} == {'q1S', 'q2S', 'q3S', 'T'}
    # Where the dynamics share is identified, it is the planted one.
    assert doc['board']['recovery']['Dyn']['n_identified'] > 0
    assert doc['board']['recovery']['Dyn']['mae'] < 0.05
    assert doc['gpr_update']['n_groups'] == 1
    assert '## Which of the paper' in (report / 'study.md').read_text()

    # A rerun finds every case stored and only rewrites the report.
    stamp = next((out / 'board' / 'cases').glob('*.json')).stat().st_mtime_ns
    assert study.main(['--quick', '--out', str(out), '--no-progress']) == 0
    assert '0 to run' in capsys.readouterr().err
    assert next((out / 'board' / 'cases').glob('*.json')).stat().st_mtime_ns == stamp
