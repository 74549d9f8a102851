"""The IOC worker's store keeps its history: bad files kept aside, one worker per folder."""

from concurrent.futures import ProcessPoolExecutor
import json
import multiprocessing

from ioc_worker_params import converged_from_trial
import pytest

from ioc_worker.errors import IocJobError, IocWorkerError
from ioc_worker.ioc import IocConfig
from ioc_worker.ocp import OcpConfig
from ioc_worker.store_guard import quarantined_versions, version_in_text
from ioc_worker.worker import IocWorkerConfig, IocWorkerCore, job_id_for, SUBMIT_QUEUED

TEST_IOC = IocConfig(parallel=False, radii=(0.3,), ocp=OcpConfig(n_intervals=20, codegen=True))
TIMEOUT_S = 60.0
DEEP = '[' * 100_000 + ']' * 100_000


@pytest.fixture(scope='module')
def pool():
    executor = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context('spawn'))
    yield executor
    executor.shutdown(wait=True, cancel_futures=True)


def make_core(path, params, executor):
    return IocWorkerCore(path, IocWorkerConfig(ioc=TEST_IOC),
                         arm_params_for=lambda person: params, executor=executor)


def learn_one(core, trial, stamp):
    """Submit one reach, wait for its model; return (model key, version)."""
    assert core.submit(converged_from_trial(trial, person_id='hist', stamp=stamp)) == \
        SUBMIT_QUEUED
    assert core.wait_idle(TIMEOUT_S)
    stats = core.stats()
    assert stats.n_failed == 0, stats.last_error
    (key, version), = stats.model_versions.items()
    return key, version


def test_a_huge_finite_stamp_is_a_bad_job_not_a_crash(tmp_path, adl003, pool):
    params, trials = adl003
    with pytest.raises(IocJobError, match='below 2'):
        job_id_for('p', 0, 1e300)
    core = make_core(tmp_path, params, pool)
    try:
        with pytest.raises(IocJobError, match=r'stamp below 2\*\*31 s, got 1e\+300'):
            core.submit(converged_from_trial(trials[0], stamp=1e300))
        assert core.stats().queue_length == 0
    finally:
        core.close()


def test_a_second_worker_on_the_folder_refuses_to_start_and_says_why(tmp_path, adl003, pool):
    params, _ = adl003
    first = make_core(tmp_path, params, pool)
    try:
        with pytest.raises(IocWorkerError, match=r'in use by another IOC worker \(pid \d+'):
            make_core(tmp_path, params, pool)
    finally:
        first.close()
    # The lock is the flock, not the file: a closed (or killed) holder leaves none.
    assert (tmp_path / '.worker.lock').exists()
    make_core(tmp_path, params, pool).close()


def test_deeply_nested_files_do_not_stop_the_start(tmp_path, adl003, pool):
    params, _ = adl003
    (tmp_path / 'pending').mkdir()
    (tmp_path / 'pending' / 'deep.json').write_text(DEEP)
    (tmp_path / 'deep.json').write_text(DEEP)
    (tmp_path / 'ledger').mkdir()
    (tmp_path / 'ledger' / 'deep.json').write_text(DEEP)
    core = make_core(tmp_path, params, pool)
    try:
        problems = core.stats().problems
        assert 'nesting depth' in problems['pending/deep.json']
        assert 'moved to quarantine/deep.vunknown.' in problems['deep.json']
        assert 'moved to quarantine/ledger.deep.vunknown.' in problems['ledger/deep.json']
        assert not (tmp_path / 'deep.json').exists()
        assert (tmp_path / 'failed' / 'deep.json').exists()
    finally:
        core.close()


def test_a_corrupt_model_is_quarantined_and_the_next_version_continues(tmp_path, adl003,
                                                                       pool):
    params, trials = adl003
    core = make_core(tmp_path, params, pool)
    try:
        key, version = learn_one(core, trials[0], 100.0)
        assert version == 1
        key, version = learn_one(core, trials[1], 101.0)
        assert version == 2
    finally:
        core.close()
    model_path = tmp_path / f'{key}.json'
    text = model_path.read_bytes()
    # Truncated by a disk error: unreadable, but its version is still in the text.
    model_path.write_bytes(text[:len(text) // 2])
    again = make_core(tmp_path, params, pool)
    try:
        assert again.stats().model_versions == {}
        assert f'moved to quarantine/{key}.v2.' in again.stats().problems[f'{key}.json']
        assert quarantined_versions(tmp_path) == {key: 2}
        # The history is kept, byte for byte, and the next model is version 3, not 1.
        kept, = (tmp_path / 'quarantine').iterdir()
        assert kept.read_bytes() == text[:len(text) // 2]
        assert learn_one(again, trials[0], 102.0) == (key, 3)
        # Corrupted while the worker runs: the next write keeps it aside too.
        model_path.write_text('{"schema": "person_model/2", "version": 3, "gpr": ')
        assert learn_one(again, trials[1], 103.0) == (key, 4)
        assert sorted(p.name.split('.v')[1][0] for p in (tmp_path / 'quarantine').iterdir()) \
            == ['2', '3']
        assert json.loads(model_path.read_text())['version'] == 4
    finally:
        again.close()


def test_version_in_text_reads_a_truncated_record():
    assert version_in_text(b'{"schema": "person_model/2", "version": 17, "gpr": {"ke') == 17
    assert version_in_text(b'\x00\xff garbage') is None
