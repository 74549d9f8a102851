"""Tests of the UE_ADL dataset reader (reach_eval.ue_adl)."""

import csv
from pathlib import Path

import numpy as np
import pytest

from reach_eval.errors import DatasetError
from reach_eval.ue_adl import (
    default_dataset_root, list_trials, load_person, load_subjects, load_trial, recorded_order,
    ROOT_ENV_VAR, TRIAL_HEADER,
)

HEADER_LINE = ','.join(TRIAL_HEADER)
SHEET_COLUMNS = ('Participant', 'Age', 'Gender', 'Height', 'Weight', 'HandtoStart', 'Task1',
                 'Task2', 'Task3', 'Task4', 'measured_RUA_m', 'measured_RLA_m',
                 'measured_LUA_m', 'measured_LLA_m')


@pytest.fixture(scope='module')
def root() -> Path:
    return default_dataset_root()


def write_trial(path: Path, values: np.ndarray, header: str = HEADER_LINE) -> Path:
    """Write rows (t + 12 coordinates) in the dataset's format, NaN as 'nan'."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [header]
    for row in values:
        lines.append(','.join('nan' if np.isnan(v) else f'{v:.5f}' for v in row))
    path.write_text('\n'.join(lines) + '\n', encoding='utf-8')
    return path


def synthetic_values(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    values = np.empty((n, 13))
    values[:, 0] = np.arange(n) / 100.0
    values[:, 1:] = np.round(rng.uniform(-0.5, 0.5, size=(n, 12)), 5)
    return values


def write_sheet(root: Path, rows: list[dict[str, str]]) -> None:
    with (root / 'subjects.csv').open('w', newline='', encoding='utf-8') as stream:
        writer = csv.DictWriter(stream, fieldnames=SHEET_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def sheet_row(subject: str, hand: str, tasks: tuple[str, str, str, str]) -> dict[str, str]:
    return {'Participant': subject, 'Age': '30', 'Gender': 'F', 'Height': '1.70',
            'Weight': '65.5', 'HandtoStart': hand, 'Task1': tasks[0], 'Task2': tasks[1],
            'Task3': tasks[2], 'Task4': tasks[3], 'measured_RUA_m': '0.3',
            'measured_RLA_m': '0.25', 'measured_LUA_m': '0.29', 'measured_LLA_m': '0.24'}


def test_load_trial_shapes_and_values(root: Path) -> None:
    path = root / 'ADL003' / 'FR1.csv'
    trial = load_trial(path)
    raw = np.loadtxt(path, delimiter=',', skiprows=1)
    n = raw.shape[0]
    assert (trial.subject, trial.task, trial.side, trial.index) == ('ADL003', 'F', 'R', 1)
    assert trial.name == 'FR1'
    assert trial.rate_hz == 100.0
    assert trial.path == path
    assert trial.t_s.shape == (n,)
    for array in (trial.shoulder_m, trial.elbow_m, trial.wrist_m, trial.fingertip_m):
        assert array.shape == (n, 3)
        assert array.dtype == np.float64
    assert np.all(np.diff(trial.t_s) > 0.0)
    np.testing.assert_array_equal(trial.frame_index, np.arange(n))
    np.testing.assert_array_equal(trial.shoulder_m, raw[:, 1:4])
    np.testing.assert_array_equal(trial.wrist_m, raw[:, 7:10])
    np.testing.assert_array_equal(trial.fingertip_m, raw[:, 10:13])
    assert trial.valid_mask.shape == (n,)
    assert trial.valid_mask.all()


def test_all_trials_have_increasing_stamps(root: Path) -> None:
    paths = list_trials(root, subjects=['ADL003', 'ADL008'])
    assert len(paths) == 40
    for path in paths:
        trial = load_trial(path)
        assert trial.n_samples > 100
        assert np.all(np.diff(trial.t_s) > 0.0)


def test_list_trials_filters_and_sorting(root: Path) -> None:
    assert len(list_trials(root)) == 160
    paths = list_trials(root, subjects=['ADL008'], tasks=['A'], sides=['L'])
    assert [p.name for p in paths] == [f'AL{k}.csv' for k in range(1, 6)]
    everything = list_trials(root, subjects=['ADL001', 'ADL002'])
    assert everything == sorted(everything)
    with pytest.raises(DatasetError, match='subject .ADL999.: expected a folder'):
        list_trials(root, subjects=['ADL999'])
    with pytest.raises(DatasetError, match='tasks: expected values among F, A, got D'):
        list_trials(root, tasks=['D'])


def test_load_subjects(root: Path) -> None:
    infos = load_subjects(root)
    assert list(infos) == [f'ADL00{i}' for i in range(1, 9)]
    adl003 = infos['ADL003']
    assert adl003.height_m == pytest.approx(1.8)
    assert adl003.mass_kg == pytest.approx(100.0)
    assert adl003.gender == 'M'
    assert adl003.hand_to_start == 'R'
    assert adl003.task_order == ('F', 'A')
    assert adl003.upper_arm_m['R'] == pytest.approx(0.3108)
    assert adl003.forearm_m['L'] == pytest.approx(0.2660)
    assert infos['ADL001'].task_order == ('A', 'F')  # Comb, Across, Forward, Drink


def test_recorded_order(root: Path) -> None:
    infos = load_subjects(root)
    ks = range(1, 6)
    # ADL003: HandtoStart R, tasks Forward, Comb, Drink, Across.
    expected_003 = ([f'FR{k}' for k in ks] + [f'FL{k}' for k in ks]
                    + [f'AR{k}' for k in ks] + [f'AL{k}' for k in ks])
    assert recorded_order(infos['ADL003']) == expected_003
    # ADL008: HandtoStart L, tasks Drink, Forward, Across, Comb.
    expected_008 = ([f'FL{k}' for k in ks] + [f'FR{k}' for k in ks]
                    + [f'AL{k}' for k in ks] + [f'AR{k}' for k in ks])
    assert recorded_order(infos['ADL008']) == expected_008
    trials = load_person('ADL008', root)
    assert [t.name for t in trials] == expected_008
    assert {t.subject for t in trials} == {'ADL008'}


def test_load_person_filters_and_unknown_subject(root: Path) -> None:
    trials = load_person('ADL003', root, tasks=['A'], sides=['L'])
    assert [t.name for t in trials] == [f'AL{k}' for k in range(1, 6)]
    with pytest.raises(DatasetError, match='subject .ADL042.: expected one of ADL001'):
        load_person('ADL042', root)


def test_nan_rows_are_missing(tmp_path: Path) -> None:
    values = synthetic_values(12, seed=1)
    values[2, 4] = np.nan  # elbow_x
    values[5, 1:4] = np.nan  # shoulder
    values[7, 9] = np.nan  # wrist_z
    values[9, 10:13] = np.nan  # fingertip only: still valid
    trial = load_trial(write_trial(tmp_path / 'ADL900' / 'AL3.csv', values))
    assert (trial.task, trial.side, trial.index) == ('A', 'L', 3)
    expected_mask = np.ones(12, dtype=bool)
    expected_mask[[2, 5, 7]] = False
    np.testing.assert_array_equal(trial.valid_mask, expected_mask)
    assert np.isnan(trial.elbow_m[2, 0]) and np.isfinite(trial.elbow_m[2, 1:]).all()
    assert np.isnan(trial.fingertip_m[9]).all()
    np.testing.assert_allclose(trial.wrist_m[0], values[0, 7:10], rtol=0, atol=1e-12)


@pytest.mark.parametrize(('text', 'pattern'), [
    ('t,shoulder_x\n0.0,1.0\n', 'expected the header'),
    (HEADER_LINE.replace('elbow_y', 'elbow_q') + '\n', 'expected the header'),
    ('', 'got an empty file'),
    (HEADER_LINE + '\n', 'expected at least one data row'),
    (HEADER_LINE + '\n0.0' + ',0.1' * 11 + '\n', 'line 2: expected 13 columns, got 12'),
    (HEADER_LINE + '\n0.0' + ',0.1' * 12 + '\n0.01' + ',0.1' * 5 + ',abc' + ',0.1' * 6 + '\n',
     "line 3, column 'elbow_z': expected a number or nan, got 'abc'"),
    (HEADER_LINE + '\n0.01' + ',0.1' * 12 + '\n0.01' + ',0.1' * 12 + '\n',
     'expected strictly increasing t'),
    (HEADER_LINE + '\n0.02' + ',0.1' * 12 + '\n0.01' + ',0.1' * 12 + '\n',
     'expected strictly increasing t'),
    (HEADER_LINE + '\nnan' + ',0.1' * 12 + '\n', 'expected a finite t'),
    (HEADER_LINE + '\n0.0' + ',0.1' * 12 + '\n0.015' + ',0.1' * 12 + '\n',
     'expected t on the 100 Hz frame grid'),
])
def test_load_trial_rejects_bad_files(tmp_path: Path, text: str, pattern: str) -> None:
    path = tmp_path / 'ADL900' / 'FR1.csv'
    path.parent.mkdir()
    path.write_text(text, encoding='utf-8')
    with pytest.raises(DatasetError, match=pattern):
        load_trial(path)


def test_load_trial_rejects_bad_names(tmp_path: Path) -> None:
    path = write_trial(tmp_path / 'ADL900' / 'DR1.csv', synthetic_values(3, seed=2))
    with pytest.raises(DatasetError, match="expected a trial file name .*got 'DR1.csv'"):
        load_trial(path)
    with pytest.raises(DatasetError, match='expected a readable UTF-8 CSV'):
        load_trial(tmp_path / 'ADL900' / 'FR9.csv')


def test_synthetic_person_order_and_missing_files(tmp_path: Path) -> None:
    write_sheet(tmp_path, [sheet_row('ADL900', 'L', ('Across', 'Drink', 'Forward', 'Comb'))])
    for seed, name in enumerate(['FR2', 'FL1', 'AR1', 'AL2', 'AL1']):
        write_trial(tmp_path / 'ADL900' / f'{name}.csv', synthetic_values(4, seed=seed))
    info = load_subjects(tmp_path)['ADL900']
    assert info.task_order == ('A', 'F')
    assert recorded_order(info)[:6] == ['AL1', 'AL2', 'AL3', 'AL4', 'AL5', 'AR1']
    trials = load_person('ADL900', tmp_path)
    assert [t.name for t in trials] == ['AL1', 'AL2', 'AR1', 'FL1', 'FR2']


def test_subjects_sheet_errors(tmp_path: Path) -> None:
    row = sheet_row('ADL900', 'X', ('Across', 'Drink', 'Forward', 'Comb'))
    write_sheet(tmp_path, [row])
    with pytest.raises(DatasetError, match='HandtoStart.: expected R or L, got .X.'):
        load_subjects(tmp_path)
    row = sheet_row('ADL900', 'R', ('Across', 'Drink', 'Forward', 'Juggle'))
    write_sheet(tmp_path, [row])
    with pytest.raises(DatasetError, match="column 'Task4': expected one of .*got 'Juggle'"):
        load_subjects(tmp_path)
    row = sheet_row('ADL900', 'R', ('Across', 'Drink', 'Forward', 'Comb'))
    row['Height'] = 'tall'
    write_sheet(tmp_path, [row])
    with pytest.raises(DatasetError, match="column 'Height': expected a number, got 'tall'"):
        load_subjects(tmp_path)
    (tmp_path / 'empty').mkdir()
    with pytest.raises(DatasetError, match='expected a readable UTF-8 CSV participant sheet'):
        load_subjects(tmp_path / 'empty')


def test_default_dataset_root_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ROOT_ENV_VAR, str(tmp_path))
    assert default_dataset_root() == tmp_path
    monkeypatch.setenv(ROOT_ENV_VAR, str(tmp_path / 'missing'))
    with pytest.raises(DatasetError, match=ROOT_ENV_VAR):
        default_dataset_root()
    monkeypatch.delenv(ROOT_ENV_VAR)
    assert (default_dataset_root() / 'subjects.csv').is_file()
