"""The observation transform applied to the real recordings, and the report command."""

import json

import numpy as np
import pytest

from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.observed_arm import format_summary_table, summarize_observed_arm
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects
from reach_tools import arm_report


@pytest.fixture(scope='module')
def root():
    return default_dataset_root()


@pytest.mark.parametrize('subject', ['ADL003', 'ADL008'])
def test_real_arms_inside_limits_with_measured_lengths(root, subject):
    info = load_subjects(root)[subject]
    trials = load_person(subject, root)
    params = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender)
    for side in ('R', 'L'):
        movements = [(t.shoulder_m, t.elbow_m, t.wrist_m) for t in trials if t.side == side]
        summary = summarize_observed_arm(movements, side, params, f'{subject} {side}')
        assert summary.n_movements == 10
        # The recorded reaches stay inside the model's joint limits.
        assert min(summary.fraction_within_limits) == 1.0
        # Segment lengths agree with the dataset's own measurement (independent code).
        assert summary.upper_arm_m_mean == pytest.approx(info.upper_arm_m[side], abs=1e-3)
        assert summary.forearm_m_mean == pytest.approx(info.forearm_m[side], abs=2e-3)
        # The model neglects the shoulder roll: the real arm is off the model, but
        # typically by centimetres, not decimetres.
        assert 1.0 < summary.residual_mm_median < 40.0
        assert summary.out_of_plane_deg_median < 25.0
        assert 'model joint limits' in format_summary_table([summary])


def test_report_on_dataset_subset_writes_json(tmp_path, root, capsys, monkeypatch):
    out = tmp_path / 'report.json'
    assert arm_report.main(['--dataset', '--dataset-root', str(root), '--json', str(out)]) == 0
    printed = capsys.readouterr().out
    assert 'ADL001 R' in printed and 'ADL008 L' in printed
    report = json.loads(out.read_text())
    assert len(report['arms']) == 16
    assert sum(arm['n_movements'] for arm in report['arms']) == 160
    for arm in report['arms']:
        assert np.all(np.array(arm['q_min_deg']) >= np.array(arm['limit_min_deg']))
        assert np.all(np.array(arm['q_max_deg']) <= np.array(arm['limit_max_deg']))


def test_report_missing_bag_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        arm_report.main([str(tmp_path / 'nope')])
    assert info.value.code == 2
    assert 'reach_arm_report: error: ' in capsys.readouterr().err


def test_report_on_bundled_bag_equals_report_on_its_csv_trials(tmp_path, root):
    """The bag path (rosbags -> stamps matched -> movements) gives the CSV's figures."""
    out = tmp_path / 'bag.json'
    assert arm_report.main(['--json', str(out)]) == 0
    from_bag = {arm['label']: arm for arm in json.loads(out.read_text())['arms']}
    assert sorted(from_bag) == ['/adl003/left', '/adl003/right', '/adl008/left',
                                '/adl008/right']
    for subject in ('ADL003', 'ADL008'):
        info = load_subjects(root)[subject]
        params = arm_params_from_anthropometry(
            info.height_m, info.mass_kg, info.gender)
        trials = load_person(subject, root)
        for side, name in (('R', 'right'), ('L', 'left')):
            movements = [(t.shoulder_m, t.elbow_m, t.wrist_m) for t in trials
                         if t.side == side]
            expected = summarize_observed_arm(movements, side, params, name).to_dict()
            got = from_bag[f'/{subject.lower()}/{name}']
            for key in ('n_movements', 'n_samples', 'q_min_deg', 'q_max_deg',
                        'residual_mm_median', 'upper_arm_m_mean', 'forearm_m_mean'):
                assert got[key] == expected[key], key
