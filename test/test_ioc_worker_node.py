"""Tests of the IOC worker lifecycle node (reach_ros.ioc_worker_node) over DDS."""

import json
import signal
import time

from ioc_worker_params import converged_from_trial, ioc_worker_overrides
import numpy as np
import pytest

from ioc_worker.gpr import WeightGpr
from ioc_worker.person_model import PersonModel

TIMEOUT_S = 60.0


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

    from reach_ros.ioc_worker_node import IocWorkerNode
    from reach_ros.qos import CONVERGED_QOS, models_qos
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
        publisher = ros.probe.create_publisher(String, 'converged', CONVERGED_QOS)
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
        assert ros.spin_until(lambda: diag_values().get('model_version.node_p1.R') == '1',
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
        assert node.core.models()['node_p1.R'].version == 1
        # Warm latency: the worker process and its solver exist now.
        warm_started = time.monotonic()
        publisher.publish(String(data=json.dumps(
            converged_from_trial(trials[1], person_id='node_p1', stamp=6.0))))
        assert ros.spin_until(lambda: diag_values().get('model_version.node_p1.R') == '2',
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

    from reach_ros.node_main import cut_off_by_shutdown, RCLError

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

    from reach_ros.qos import models_qos
    population = empty_population()
    model = PersonModel.new('stored_p', population, 0.3, 0.28, stamp=1.0).update(
        [1.5, 0.1, 1.4], [1.5, 0.6, 0.8], [0.1, 0.5, 0.2, 0.1, 0.1], stamp=2.0)
    (tmp_path / 'stored_p.R.json').write_text(model.to_json())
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

    from reach_ros.ioc_worker_node import IocWorkerNode, LatchedHistory
    from reach_ros.qos import models_qos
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
        (tmp_path / f'{person}.R.json').write_text(model(person, 1).to_json())
    ros = RosHarness()
    node = None
    try:
        node = IocWorkerNode(context=ros.context, parameter_overrides=[
            Parameter('model_dir', value=str(tmp_path)), Parameter('max_persons', value=2)])
        ros.executor.add_node(node)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        # B is updated twice: without republishing A, A would leave the depth-2 history.
        node.publish_model(model('B', 2))
        node.publish_model(model('B', 3))
        late = []
        ros.probe.create_subscription(String, 'models', late.append, models_qos(2))
        assert ros.spin_until(lambda: len(late) >= 2, 10.0)
        assert sorted(model_versions(late)) == [('A', 1), ('B', 3)]
    finally:
        if node is not None:
            node.destroy_node()
        ros.close()
