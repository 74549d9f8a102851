"""IOC worker: the pure core (jobs, persistence, resume) and the lifecycle node."""

from concurrent.futures import Future, ProcessPoolExecutor
import json
import multiprocessing
import os
import signal
import time

from ioc_worker_params import converged_from_trial
import numpy as np
import pytest

from ioc_worker.converged import ConvergedMovement
from ioc_worker.errors import (
    ConvergedError, ConvergedUnknownKeysError, IocJobError, IocWorkerError,
)
from ioc_worker.ioc import IocConfig
from ioc_worker.model_store import load_person_models
from ioc_worker.ocp import OcpConfig
from ioc_worker.person_model import PersonModel
from ioc_worker.worker import (
    IocWorkerConfig, IocWorkerCore, job_id_for, population_from_file, SUBMIT_DUPLICATE,
    SUBMIT_QUEUED, SUBMIT_TOO_MANY_PERSONS,
)

# Coarse IOC for tests: 20 intervals, one trust-region run (about 2 s a job).
TEST_IOC = IocConfig(parallel=False, radii=(0.3,),
                     ocp=OcpConfig(n_intervals=20, codegen=True))
TIMEOUT_S = 60.0


@pytest.fixture(scope='module')
def pool():
    """One spawn pool for the core tests: its process keeps the built solver."""
    executor = ProcessPoolExecutor(max_workers=1,
                                   mp_context=multiprocessing.get_context('spawn'))
    yield executor
    executor.shutdown(wait=True, cancel_futures=True)


class NeverRuns:
    """An executor whose jobs never finish: the worker is 'killed' mid-IOC."""

    def submit(self, fn, *args, **kwargs):
        return Future()

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def make_core(path, params, executor, **kwargs):
    config = IocWorkerConfig(ioc=TEST_IOC, **kwargs)
    return IocWorkerCore(path, config, arm_params_for=lambda person: params,
                         executor=executor)


def test_jobs_update_the_person_model_and_persist(tmp_path, adl003, pool):
    params, trials = adl003
    core = make_core(tmp_path, params, pool)
    try:
        first = converged_from_trial(trials[0], stamp=100.0)
        assert core.submit(first) == SUBMIT_QUEUED
        job_id = job_id_for('ADL003', 0, 100.0)
        # The job is on disk before its IOC has finished.
        pending = json.loads((tmp_path / 'pending' / f'{job_id}.json').read_text())
        assert pending['schema'] == 'ioc_job/1' and pending['converged']['stamp'] == 100.0
        assert core.wait_idle(TIMEOUT_S)
        updates = core.poll()
        assert [(m.person_id, m.version) for m in updates] == [('ADL003', 1)]
        assert not (tmp_path / 'pending' / f'{job_id}.json').exists()
        stored, problems = load_person_models(tmp_path)
        assert problems == {} and stored['ADL003.R'].version == 1
        assert stored['ADL003.R'].upper_arm_m == pytest.approx(params.lengths_m[0])
        stats = core.stats()
        assert stats.n_applied == 1 and stats.queue_length == 0
        assert 0.0 < stats.last_ioc_wall_time_s < TIMEOUT_S
        assert 0.0 < stats.last_averaged_dtw_m < 0.05
        assert 0.0 < stats.last_dtw_m and 0.0 <= time.time() - stats.last_applied_wall_s < 5.0
        assert stats.model_versions == {'ADL003.R': 1}

        # The same movement again (a replayed TRANSIENT_LOCAL history) is not applied.
        assert core.submit(first) == SUBMIT_DUPLICATE
        assert core.submit(converged_from_trial(trials[1], stamp=101.0)) == SUBMIT_QUEUED
        assert core.wait_idle(TIMEOUT_S)
        assert [m.version for m in core.poll()] == [2]
        model = core.models()['ADL003.R']
        assert model.inputs_rad.shape == (2, 6)
        np.testing.assert_allclose(model.inputs_rad[0, :3], first['q_start'])
        assert core.stats().n_duplicate == 1
    finally:
        core.close()
    # A new core (a restarted node) knows both models and still refuses the duplicate.
    again = make_core(tmp_path, params, pool)
    try:
        assert again.models()['ADL003.R'].version == 2
        assert again.submit(converged_from_trial(trials[0], stamp=100.0)) == SUBMIT_DUPLICATE
        assert again.stats().queue_length == 0 and again.poll() == []
    finally:
        again.close()


def test_pending_job_of_a_killed_worker_is_resumed(tmp_path, adl003, pool):
    params, trials = adl003
    killed = make_core(tmp_path, params, NeverRuns())
    assert killed.submit(converged_from_trial(trials[0], person_id='p2')) == SUBMIT_QUEUED
    assert killed.stats().queue_length == 1
    assert len(list((tmp_path / 'pending').glob('*.json'))) == 1
    # Closed mid-IOC, the job stays pending as after a kill (a real kill -9: test_faults).
    killed.close()
    # A bad file is left next to the good job.
    (tmp_path / 'pending' / 'garbage.json').write_text('{"schema": "ioc_job/1", ')
    core = make_core(tmp_path, params, pool)
    try:
        stats = core.stats()
        assert stats.n_resumed == 1
        assert 'pending/garbage.json' in stats.problems
        failed = json.loads((tmp_path / 'failed' / 'garbage.json').read_text())
        assert failed['schema'] == 'ioc_failed/1' and 'JSON' in failed['error']
        assert core.wait_idle(TIMEOUT_S)
        assert [(m.person_id, m.version) for m in core.poll()] == [('p2', 1)]
        assert list((tmp_path / 'pending').glob('*.json')) == []
    finally:
        core.close()


def test_crash_after_the_model_was_stored_does_not_apply_twice(tmp_path, adl003, pool):
    params, trials = adl003
    core = make_core(tmp_path, params, pool)
    movement = converged_from_trial(trials[0], person_id='p3')
    try:
        core.submit(movement)
        assert core.wait_idle(TIMEOUT_S)
    finally:
        core.close()
    # Simulate a crash between "model stored" and "pending file deleted".
    job_id = job_id_for('p3', 0, 100.0)
    job = {'schema': 'ioc_job/1', 'job_id': job_id, 'person_id': 'p3', 'target_id': 0,
           'stamp': 100.0, 'received_wall_s': time.time(), 'attempt': 0,
           'converged': movement}
    (tmp_path / 'pending' / f'{job_id}.json').write_text(json.dumps(job))
    again = make_core(tmp_path, params, NeverRuns())
    try:
        assert again.stats().n_resumed == 0 and again.stats().queue_length == 0
        assert again.models()['p3.R'].version == 1
        assert list((tmp_path / 'pending').glob('*.json')) == []
    finally:
        again.close()


def test_failing_job_is_kept_and_the_worker_goes_on(tmp_path, adl003, pool):
    params, trials = adl003
    core = make_core(tmp_path, params, pool, max_persons=1)
    try:
        # Six samples: too short for the IOC's boundary fit (IocError in the worker).
        short = converged_from_trial(trials[0], person_id='p4', n_samples=6)
        assert core.submit(short) == SUBMIT_QUEUED
        assert core.wait_idle(TIMEOUT_S)
        stats = core.stats()
        assert stats.n_failed == 1 and 'IocError' in stats.last_error
        record = json.loads((tmp_path / 'failed' / f'{job_id_for("p4", 0, 100.0)}.json')
                            .read_text())
        assert record['job']['person_id'] == 'p4' and 'IocError' in record['error']
        assert core.submit(short) == SUBMIT_DUPLICATE
        assert core.submit(converged_from_trial(trials[0], person_id='p5')) == SUBMIT_QUEUED
        third = converged_from_trial(trials[0], person_id='p6')
        assert core.wait_idle(TIMEOUT_S)
        assert core.submit(third) == SUBMIT_TOO_MANY_PERSONS
        assert core.stats().model_versions == {'p5.R': 1}
        with pytest.raises(IocJobError, match='person_id'):
            core.submit({**third, 'person_id': '../etc'})
        with pytest.raises(IocJobError, match='finite'):
            core.submit({**third, 'q_end': [0.0, float('nan'), 1.0]})
    finally:
        core.close()


def test_killed_worker_process_is_replaced_and_the_job_rerun(tmp_path, adl003):
    params, trials = adl003
    before = {child.pid for child in multiprocessing.active_children()}
    core = make_core(tmp_path, params, None)  # the core's own spawn pool
    try:
        assert core.submit(converged_from_trial(trials[0], person_id='p7')) == SUBMIT_QUEUED
        deadline = time.monotonic() + 20.0
        spawned = []
        while not spawned and time.monotonic() < deadline:
            spawned = [c for c in multiprocessing.active_children() if c.pid not in before]
            time.sleep(0.05)
        assert spawned, 'the pool started no worker process'
        # The worker runs worker_nice (10) below this process once its initializer ran.
        wanted = min(os.getpriority(os.PRIO_PROCESS, 0) + 10, 19)
        while (os.getpriority(os.PRIO_PROCESS, spawned[0].pid) != wanted
               and time.monotonic() < deadline):
            time.sleep(0.05)
        assert os.getpriority(os.PRIO_PROCESS, spawned[0].pid) == wanted
        os.kill(spawned[0].pid, signal.SIGKILL)
        assert core.wait_idle(TIMEOUT_S)
        stats = core.stats()
        assert stats.n_retried == 1 and stats.n_applied == 1 and stats.n_failed == 0
        assert stats.model_versions == {'p7.R': 1}
    finally:
        core.close()


def test_converged_movement_is_validated_on_construction(adl003):
    data = converged_from_trial(adl003[1][0])
    movement = ConvergedMovement.from_dict(data)
    assert movement.to_dict() == data and movement.t_s.shape == (50,)
    assert not movement.wrist_m.flags.writeable
    with pytest.raises(ConvergedUnknownKeysError, match=r"unknown key\(s\) \['extra'\]"):
        ConvergedMovement.from_dict({**data, 'extra': 1})
    with pytest.raises(ConvergedError, match="expected schema 'converged/2' or 'converged/1'"):
        ConvergedMovement.from_dict({**data, 'schema': 'converged/0'})
    fields = {name: getattr(movement, name) for name in ConvergedMovement.__dataclass_fields__}
    with pytest.raises(ConvergedError, match='at most 10000'):
        ConvergedMovement(**{**fields, 't_s': np.arange(10_001.0),
                             **{k: np.zeros((10_001, 3)) for k in ('shoulder_m', 'elbow_m',
                                                                   'wrist_m')}})
    with pytest.raises(ConvergedError, match='duration_s > 0'):
        ConvergedMovement(**{**fields, 'duration_s': 0.0})


def test_the_public_names_import_from_the_package():
    import ioc_worker
    assert {'InverseOptimalControl', 'IocConfig', 'ReachingOcp', 'OcpConfig', 'ArmParams',
            'arm_params_from_anthropometry', 'forward_kinematics', 'observe_joint_angles',
            'WeightGpr', 'PersonModel', 'IocWorkerCore', 'IocWorkerConfig',
            'ConvergedMovement', 'averaged_dtw'} <= set(ioc_worker.__all__)
    for name in ioc_worker.__all__:
        assert getattr(ioc_worker, name).__module__.startswith('ioc_worker.'), name


def test_worker_nice_is_checked():
    with pytest.raises(IocWorkerError, match='worker_nice'):
        IocWorkerConfig(worker_nice=20)


def test_population_from_file(tmp_path):
    x = np.array([[1.5, 0.1, 1.4, 1.5, 0.6, 0.8], [1.9, 0.3, 1.2, 1.7, 0.5, 0.9]])
    alpha = np.array([[0.1, 0.5, 0.2, 0.1, 0.1], [0.05, 0.6, 0.15, 0.1, 0.1]])
    path = tmp_path / 'population.json'
    path.write_text(json.dumps({'inputs_rad': x.tolist(), 'outputs': alpha.tolist()}))
    population = population_from_file(path)
    assert population.x_train_rad_.shape == (2, 6)
    # A person_model/1 record gives its embedded population back, hyperparameters kept.
    model = PersonModel.new('someone', population, 0.3, 0.28)
    record = tmp_path / 'someone.json'
    record.write_text(model.to_json())
    again = population_from_file(record)
    assert again.kernel_params_ == population.kernel_params_
    np.testing.assert_allclose(again.predict(x), population.predict(x))
    (tmp_path / 'bad.json').write_text('[1, 2')
    with pytest.raises(IocWorkerError, match='population'):
        population_from_file(tmp_path / 'bad.json')
    with pytest.raises(IocWorkerError, match='population'):
        IocWorkerCore(tmp_path / 'store', IocWorkerConfig(
            population_path=str(tmp_path / 'missing.json')), executor=NeverRuns())
