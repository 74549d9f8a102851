"""IOC worker: the pure core (jobs, persistence, resume) and the lifecycle node."""

from concurrent.futures import Future, ProcessPoolExecutor
import json
import multiprocessing
import os
import signal
import time

from ioc_worker_params import ioc_worker_overrides
import numpy as np
import pytest

from ioc_worker.arm_model import arm_params_from_anthropometry, observe_joint_angles
from ioc_worker.errors import IocJobError, IocWorkerError
from ioc_worker.ioc import IocConfig, reach_window
from ioc_worker.ocp import OcpConfig
from ioc_worker.person_model import load_person_models, PersonModel, WeightGpr
from ioc_worker.worker import (
    IocWorkerConfig, IocWorkerCore, job_id_for, population_from_file, SUBMIT_DUPLICATE,
    SUBMIT_QUEUED, SUBMIT_TOO_MANY_PERSONS,
)
from reach_eval.ue_adl import load_person, load_subjects

# Coarse IOC for tests: 20 intervals, one trust-region run (about 2 s a job).
TEST_IOC = IocConfig(parallel=False, radii=(0.3,),
                     ocp=OcpConfig(n_intervals=20, codegen=True))
TIMEOUT_S = 60.0


@pytest.fixture(scope='module')
def adl003():
    info = load_subjects()['ADL003']
    trials = [t for t in load_person('ADL003') if t.side == 'R'][:2]
    params = arm_params_from_anthropometry(
        height_m=info.height_m, mass_kg=info.mass_kg, upper_arm_m=info.upper_arm_m['R'],
        forearm_m=info.forearm_m['R'])
    return params, trials


def converged_from_trial(trial, person_id='ADL003', target_id=0, stamp=100.0,
                         n_samples=50):
    """Build a converged/1 movement: one real reach resampled to ``n_samples`` points."""
    valid = trial.valid_mask
    t = trial.t_s[valid]
    joints = [trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]]
    first, last = reach_window(t, joints[2])
    grid = np.linspace(t[first], t[last], n_samples)
    points = [np.stack([np.interp(grid, t, j[:, i]) for i in range(3)], axis=1)
              for j in joints]
    q = observe_joint_angles(*points, side=trial.side).q_rad
    return {
        'schema': 'converged/1', 'person_id': person_id, 'target_id': target_id,
        'q_start': q[0].tolist(), 'q_end': q[-1].tolist(),
        'duration_s': float(grid[-1] - grid[0]),
        'samples': {'t': (grid - grid[0]).tolist(), 'shoulder': points[0].tolist(),
                    'elbow': points[1].tolist(), 'wrist': points[2].tolist()},
        'n_observations': 30, 'kl_last': 0.001, 'stamp': stamp,
    }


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
        assert problems == {} and stored['ADL003'].version == 1
        assert stored['ADL003'].upper_arm_m == pytest.approx(params.lengths_m[0])
        stats = core.stats()
        assert stats.n_applied == 1 and stats.queue_length == 0
        assert 0.0 < stats.last_ioc_wall_time_s < TIMEOUT_S
        assert 0.0 < stats.last_averaged_dtw_m < 0.05
        assert 0.0 < stats.last_dtw_m and 0.0 <= time.time() - stats.last_applied_wall_s < 5.0
        assert stats.model_versions == {'ADL003': 1}

        # The same movement again (a replayed TRANSIENT_LOCAL history) is not applied.
        assert core.submit(first) == SUBMIT_DUPLICATE
        assert core.submit(converged_from_trial(trials[1], stamp=101.0)) == SUBMIT_QUEUED
        assert core.wait_idle(TIMEOUT_S)
        assert [m.version for m in core.poll()] == [2]
        model = core.models()['ADL003']
        assert model.inputs_rad.shape == (2, 6)
        np.testing.assert_allclose(model.inputs_rad[0, :3], first['q_start'])
        assert core.stats().n_duplicate == 1
    finally:
        core.close()
    # A new core (a restarted node) knows both models and still refuses the duplicate.
    again = make_core(tmp_path, params, pool)
    try:
        assert again.models()['ADL003'].version == 2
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
    # No close(): the process died mid-IOC. A bad file is left next to the good job.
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
        assert again.models()['p3'].version == 1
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
        assert core.stats().model_versions == {'p5': 1}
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
        assert stats.model_versions == {'p7': 1}
    finally:
        core.close()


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


# --------------------------------------------------------------------------- node


class RosHarness:
    """An own context, executor and probe node; spin until a condition, bounded."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.probe = rclpy.create_node('ioc_worker_probe', context=self.context)
        self.executor.add_node(self.probe)

    def spin_until(self, condition, timeout_s):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def close(self):
        import rclpy
        self.executor.shutdown()
        self.probe.destroy_node()
        rclpy.try_shutdown(context=self.context)


def model_versions(messages):
    from msg_adapters.json_messages import person_model_dict_from_json
    return [(d['person_id'], d['version'])
            for d in (person_model_dict_from_json(m.data) for m in messages)]


def test_node_learns_publishes_latched_and_republishes_after_restart(tmp_path, adl003):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.lifecycle import TransitionCallbackReturn
    from std_msgs.msg import String

    from reach_ros.ioc_worker_node import converged_qos, IocWorkerNode, models_qos
    _, trials = adl003
    ros = RosHarness()
    node = None
    try:
        node = IocWorkerNode(context=ros.context,
                             parameter_overrides=ioc_worker_overrides(tmp_path))
        ros.executor.add_node(node)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        diagnostics = []
        ros.probe.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
        publisher = ros.probe.create_publisher(String, 'converged', converged_qos())
        assert ros.spin_until(lambda: publisher.get_subscription_count() >= 1, 10.0)
        movement = converged_from_trial(trials[0], person_id='node_p1', stamp=5.0)
        started = time.monotonic()
        publisher.publish(String(data='{"schema": "converged/1", "person_id": 3'))
        publisher.publish(String(data=json.dumps(movement)))
        assert ros.spin_until(lambda: node.core.stats().n_applied == 1, TIMEOUT_S)
        # A subscriber that joins after the publication still gets the model (latched).
        late = []
        ros.probe.create_subscription(String, 'models', late.append, models_qos(4))
        assert ros.spin_until(lambda: late, 10.0)
        latency_s = time.monotonic() - started
        assert model_versions(late) == [('node_p1', 1)]
        assert latency_s < TIMEOUT_S

        def diag_values():
            if not diagnostics:
                return {}
            return {kv.key: kv.value for kv in diagnostics[-1].status[0].values}
        assert ros.spin_until(lambda: diag_values().get('model_version.node_p1') == '1',
                              10.0)
        values = diag_values()
        assert values['dropped.invalid_message'] == '1'
        assert values['queue_length'] == '0' and float(values['last_ioc_wall_time_s']) > 0
        # Diagnostics of the last IOC: when it finished, how long ago, its DTW (eq. 8).
        finished = float(values['last_ioc_finished_wall_s'])
        assert 0.0 <= time.time() - finished < TIMEOUT_S
        assert 0.0 <= float(values['last_ioc_age_s']) < TIMEOUT_S
        assert 0.0 < float(values['last_dtw_m']) and 0.0 < float(values['last_averaged_dtw_m'])
        # The same movement again is a duplicate: counted, not learned twice.
        publisher.publish(String(data=json.dumps(movement)))
        assert ros.spin_until(lambda: diag_values().get('dropped.duplicate') == '1', 10.0)
        assert node.core.models()['node_p1'].version == 1
        # Warm latency: the worker process and its solver exist now.
        warm_started = time.monotonic()
        publisher.publish(String(data=json.dumps(
            converged_from_trial(trials[1], person_id='node_p1', stamp=6.0))))
        assert ros.spin_until(lambda: diag_values().get('model_version.node_p1') == '2',
                              TIMEOUT_S)
        warm_latency_s = time.monotonic() - warm_started

        assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
        ros.executor.remove_node(node)
        node.destroy_node()
        node = None

        # A new instance on the same store republishes the model at activation.
        node = IocWorkerNode(context=ros.context,
                             parameter_overrides=ioc_worker_overrides(tmp_path))
        ros.executor.add_node(node)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        after = []
        ros.probe.create_subscription(String, 'models', after.append, models_qos(4))
        assert ros.spin_until(lambda: after, 10.0)
        assert model_versions(after) == [('node_p1', 2)]
        # The probe's latched converged history reaches the new instance: all duplicates.
        assert ros.spin_until(lambda: node.core.stats().n_duplicate == 3, 10.0)
        assert node.core.stats().n_submitted == 0
        print(f'converged -> models latency: cold {latency_s:.2f} s, '
              f'warm {warm_latency_s:.2f} s')
    finally:
        if node is not None:
            node.destroy_node()
        ros.close()


def test_a_publish_cut_off_by_shutdown_is_told_from_a_failure():
    """What both nodes' main() let pass: an rcl call failing because the context is down.

    Fresh-clone CI once caught the worker's diagnostics timer publishing after SIGINT had
    shut the context down ("publisher's context is invalid"): exit code 1 with a traceback
    for a clean stop. The same publish on a live context is a failure and is raised.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from std_msgs.msg import String

    from reach_ros.shutdown import cut_off_by_shutdown, RCLError

    context, live = Context(), Context()
    rclpy.init(context=context)
    rclpy.init(context=live)
    try:
        node = Node('cut_off_probe', context=context)
        publisher = node.create_publisher(String, 'cut_off_probe', 1)
        publisher.publish(String(data='while up'))
        rclpy.shutdown(context=context)   # what rclpy's SIGINT handler does
        with pytest.raises(RCLError, match='context is invalid') as info:
            publisher.publish(String(data='after the shutdown'))
        assert cut_off_by_shutdown(info.value, context)
        assert not cut_off_by_shutdown(info.value, live)
        assert not cut_off_by_shutdown(ValueError('not rcl'), context)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        rclpy.try_shutdown(context=live)


def test_main_runs_the_node_and_stops_on_sigint(tmp_path):
    import subprocess
    import sys

    from std_msgs.msg import String

    from reach_ros.ioc_worker_node import models_qos
    population = empty_population()
    model = PersonModel.new('stored_p', population, 0.3, 0.28, stamp=1.0).update(
        [1.5, 0.1, 1.4], [1.5, 0.6, 0.8], [0.1, 0.5, 0.2, 0.1, 0.1], stamp=2.0)
    (tmp_path / 'stored_p.json').write_text(model.to_json())
    ros = RosHarness()
    process = subprocess.Popen(
        [sys.executable, '-m', 'reach_ros.ioc_worker_node', '--ros-args', '-p',
         f'model_dir:={tmp_path}', '-p', 'max_persons:=4'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        received = []
        ros.probe.create_subscription(String, 'models', received.append, models_qos(4))
        assert ros.spin_until(lambda: received, 30.0), 'no model from the node process'
        assert model_versions(received) == [('stored_p', 1)]
        # The model is published inside on_activate, before main() logs 'active after':
        # give the log line a moment, or SIGINT can overtake it.
        time.sleep(1.0)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=20.0)
        assert process.returncode == 0, output
        assert 'active after' in output
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        ros.close()


def empty_population():
    return WeightGpr().fit(np.empty((0, 6)), np.empty((0, 5)))


def test_node_refuses_bad_parameters_and_stays_alive(tmp_path):
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from reach_ros.ioc_worker_node import IocWorkerNode
    ros = RosHarness()
    node = None
    try:
        node = IocWorkerNode(context=ros.context, parameter_overrides=[
            Parameter('model_dir', value=str(tmp_path)), Parameter('arm.side', value='X')])
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node.core is None
        assert list(tmp_path.iterdir()) == []
    finally:
        if node is not None:
            node.destroy_node()
        ros.close()


def test_latched_history_keeps_every_persons_latest_model(tmp_path):
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from reach_ros.ioc_worker_node import IocWorkerNode, LatchedHistory, models_qos
    history = LatchedHistory(2)
    assert history.record('a') == [] and history.record('b') == []
    assert history.record('b') == ['a']  # 'a' fell out of the last two messages
    assert history.record('a') == []

    def model(person, version):
        out = PersonModel.new(person, empty_population(), 0.3, 0.28, stamp=1.0)
        for k in range(version):
            out = out.update([1.5, 0.1, 1.4 + 0.1 * k], [1.5, 0.6, 0.8],
                             [0.1, 0.5, 0.2, 0.1, 0.1], stamp=2.0 + k)
        return out
    for person in ('A', 'B'):
        (tmp_path / f'{person}.json').write_text(model(person, 1).to_json())
    ros = RosHarness()
    node = None
    try:
        node = IocWorkerNode(context=ros.context, parameter_overrides=[
            Parameter('model_dir', value=str(tmp_path)), Parameter('max_persons', value=2)])
        ros.executor.add_node(node)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        # B is updated twice: without republishing A, A would leave the depth-2 history.
        node._publish_model(model('B', 2))
        node._publish_model(model('B', 3))
        late = []
        ros.probe.create_subscription(String, 'models', late.append, models_qos(2))
        assert ros.spin_until(lambda: len(late) >= 2, 10.0)
        assert sorted(model_versions(late)) == [('A', 1), ('B', 3)]
    finally:
        if node is not None:
            node.destroy_node()
        ros.close()
