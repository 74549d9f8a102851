"""The open-world online evaluation (reach_eval.open_world) on a real subject."""

import json

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from reach_eval import open_world
from reach_eval.open_world import HeldPrediction, OpenWorldConfig
from reach_eval.ue_adl import load_person


@pytest.fixture(scope='module')
def rows():
    with threadpool_limits(1):
        return open_world.evaluate_arm('ADL003', 'R')


def held(stamp_s):
    return HeldPrediction(stamp_s, np.array([stamp_s + 0.1]), np.zeros((1, 3, 3)),
                          np.zeros((1, 3, 3, 3)), None)


def test_trials_alternate_between_the_tasks():
    order = open_world.alternating_order(t for t in load_person('ADL003') if t.side == 'R')
    assert [t.name for t in order] == ['FR1', 'AR1', 'FR2', 'AR2', 'FR3', 'AR3', 'FR4',
                                       'AR4', 'FR5', 'AR5']


def test_a_planner_holds_the_latest_prediction_at_or_before_the_cut():
    outputs = [held(1.0), held(1.01), held(1.02)]
    assert open_world.held_at(outputs, 1.015).stamp_s == 1.01
    assert open_world.held_at(outputs, 1.02).stamp_s == 1.02
    assert open_world.held_at(outputs, 0.99) is None


def test_every_trial_is_scored_and_a_missing_prediction_is_a_failure(rows):
    assert [(r['trial'], r['k']) for r in rows] == [
        ('FR1', 1), ('AR1', 1), ('FR2', 2), ('AR2', 2), ('FR3', 3), ('AR3', 3), ('FR4', 4),
        ('AR4', 4), ('FR5', 5), ('AR5', 5)]
    first = rows[0]
    # The first reach of the stream: no earlier reach, so no inferred target and no task.
    for key in ('10%', '20%', '30%', '50%'):
        assert first[key]['minjerk_online'] is None
        assert first[key]['minjerk_told_task'] is None
        assert first[key]['constant_velocity']['wrist_dtw_cm'] > 0.0
    summary = open_world.summarise(rows)
    entry = summary['k=2..5']['50%']['ours']
    assert entry['n'] == 8 and entry['predicted'] == 8
    assert 0.0 < entry['wrist_dtw_cm_mean'] < 3.0
    assert 0.0 <= entry['wrong_target_share'] <= 1.0
    assert summary['k=1']['10%']['minjerk_online']['predicted'] == 1
    # Every reach predicted from 10 % on, the first of the stream and of a task included.
    for key in ('10%', '20%', '30%', '50%'):
        for group in ('k=1', 'k=2..5'):
            assert summary[group][key]['ours']['predicted'] == summary[group][key]['ours']['n']
    first_reach = summary['k=1']['30%']['ours']
    assert 0.0 < first_reach['wrist_dtw_cm_mean'] < 12.0
    wrong = summary['k=1']['30%']['ours']
    assert wrong['wrong_target_n'] == 0 or 0.0 <= wrong['wrong_target_coverage_mean'] <= 1.0


def test_the_report_names_the_worst_subject(rows):
    text = open_world.format_report(rows)
    assert 'Worst subject at 30 %, k = 2..5: ADL003' in text
    assert '| this package | 2..5 |' in text


def test_the_inferred_target_baseline_heads_for_the_cluster_in_its_direction(rows):
    # On AR2 the earlier ends are FR1 and AR1 (two clusters); heading picks AR1's.
    cell = rows[3]['30%']['minjerk_online']
    assert cell is not None and cell['wrong_target'] is False
    assert OpenWorldConfig().wrong_target_m == pytest.approx(0.08)


def test_reach_evaluate_online_writes_the_report(tmp_path, capsys):
    from reach_tools.evaluate import main
    assert main(['--online', '--subjects', 'ADL003', '--out', str(tmp_path)]) == 0
    document = json.loads((tmp_path / 'open_world.json').read_text())
    assert document['schema'] == 'reach_open_world/1'
    assert {r['side'] for r in document['rows']} == {'R', 'L'} and len(document['rows']) == 20
    assert (tmp_path / 'open_world.md').read_text() in capsys.readouterr().out
