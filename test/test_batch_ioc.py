"""Batch IOC: cases from the dataset, the per-case store, and the Dask command end to end."""

import json
import shutil

import numpy as np
import pytest

from ioc_worker.batch import CaseStore
from reach_common.persistence import atomic_write_json
from reach_eval.ioc_cases import trial_cases
from reach_eval.ue_adl import default_dataset_root
from reach_tools import batch_ioc


def test_cases_cover_the_dataset():
    cases = trial_cases()
    assert len(cases) == 160
    assert len({c.case_id for c in cases}) == 160
    means = trial_cases(per_target_mean=True)
    assert len(means) == 32
    mean = next(c for c in means if c.case_id == 'ADL003_FR_mean')
    # The mean reach is time-normalised: 101 samples over the mean duration, at rest-free
    # window edges.
    assert mean.window == (0, 100)
    assert 0.5 < mean.t_s[-1] < 2.0


def test_store_is_atomic_and_skips_unreadable(tmp_path):
    store = CaseStore(tmp_path)
    store.save({'schema': 'ioc_case/1', 'case_id': 'a', 'status': 'ok'})
    assert store.done('a')
    (store.directory / 'b.json').write_text('{"schema": "ioc_case/1", "case_id": "b", ')
    assert store.load('b') is None and not store.done('b')
    assert [r['case_id'] for r in store.results()] == ['a']
    assert not list(store.directory.glob('*.tmp'))
    with pytest.raises(ValueError, match='not JSON compliant'):
        atomic_write_json(tmp_path / 'x.json', {'bad': float('nan')})


@pytest.fixture()
def small_dataset(tmp_path):
    """ADL003 with two real forward-right trials and one recording without a reach."""
    source = default_dataset_root()
    root = tmp_path / 'ue_adl'
    (root / 'ADL003').mkdir(parents=True)
    shutil.copy(source / 'subjects.csv', root / 'subjects.csv')
    for name in ('FR1', 'FR2'):
        shutil.copy(source / 'ADL003' / f'{name}.csv', root / 'ADL003' / f'{name}.csv')
    # FR3: the arm holds still (the rest posture of FR1 repeated): no reach to explain.
    rows = (source / 'ADL003' / 'FR1.csv').read_text().splitlines()
    header, first = rows[0], rows[1].split(',')
    still = [header] + [','.join([f'{0.01 * i:.5f}'] + first[1:]) for i in range(200)]
    (root / 'ADL003' / 'FR3.csv').write_text('\n'.join(still) + '\n')
    return root


def test_batch_on_dask_persists_reports_failures_and_skips_on_rerun(small_dataset, tmp_path,
                                                                    capsys):
    out = tmp_path / 'out'
    argv = [str(out), '--dataset-root', str(small_dataset), '--subjects', 'ADL003',
            '--tasks', 'F', '--sides', 'R', '--workers', '2']
    assert batch_ioc.main(argv) == 1  # one case failed
    captured = capsys.readouterr()
    assert '3 cases, 0 already done, 3 to run' in captured.err
    assert 'ADL003_FR3: FAILED' in captured.err
    results = {r['case_id']: r for r in CaseStore(out).results()}
    assert set(results) == {'ADL003_FR1', 'ADL003_FR2', 'ADL003_FR3'}
    assert results['ADL003_FR3']['status'] == 'failed'
    assert 'no reach found' in results['ADL003_FR3']['error']
    ok = results['ADL003_FR1']
    assert ok['status'] == 'ok'
    assert np.isclose(sum(ok['alpha'].values()), 1.0)
    assert ok['averaged_dtw_m'] < 0.05
    assert set(ok['single_cost_comparison']) == {'composite', 'HJ', 'JJ', 'TC', 'Geo', 'Enr'}
    # Two cases ran on two worker processes of the local cluster.
    assert 'Composite vs single-cost models' in captured.out
    assert (out / 'population_model.json').exists()
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['n_run'] == 3

    # A rerun skips the finished cases and retries nothing else unless asked.
    stamp = (out / 'cases' / 'ADL003_FR1.json').stat().st_mtime_ns
    assert batch_ioc.main(argv) == 0
    assert '3 cases, 3 already done, 0 to run' in capsys.readouterr().err
    assert (out / 'cases' / 'ADL003_FR1.json').stat().st_mtime_ns == stamp
