"""End to end in separate processes: bag -> both nodes -> predictions, and one model round trip.

``reach_bringup`` (one predictor for ``/adl003/right`` and the IOC worker, on a temporary
model store) and ``reach_replay`` (the bundled bag, ADL003's right-arm topics, at rate 2)
run as their own processes; this test listens on the real topics. The replay is played in
two parts: the forward reaches FR1-FR5 (bag time 0-26 s), then, once the predictor reports
the new person model, the across reaches AR1-AR5 (bag time 53-81 s; the left-arm trials in
between hold no sample of this arm, so skipping them changes nothing but the wall time).

The round trip observed (paper Sec. 4.3.3, Fig. 4): the forward target's ProMP converges ->
``converged/2`` on ``/converged`` -> the worker's IOC (its ``/diagnostics``: applied job,
IOC wall time, DTW) -> ``person_model/2`` version 1 of ``adl003`` on ``/models`` -> the
predictor's ``/diagnostics`` ``model_version`` = 1 -> the across target, discovered at the
end of AR1, is seeded with that model, and ``prediction/info`` of a later movement reports
``model_version`` 1.

To converge within the bag (five reaches per target), THIS TEST loosens the convergence
test through ``--ros-args -p``: ``promp.kl_threshold:=1000.0`` (nats per weight; default
0.01) and ``promp.kl_n_consecutive:=1`` (default 3), so the first update after the seeded
prior counts as converged. The IOC runs with the worker's defaults (``config/``).

Accuracy (decoded ``prediction/distribution``): per trial, the wrist end point of the first
distribution received that is stamped at or after 30 % of the reach (and before its end;
onset and end from :func:`ioc_worker.ioc.reach_window` on the bag, the dataset's
definition) against the observed wrist at the trial's last sample (trials.json
``last_stamp_ns``: the finger on the target). Measured in six runs before the online
predictor's new-target fix (2-core machine shared with other work, load 4-7; ``-s`` prints
it): 8-9 of 10 trials predicted (FR1 only discovers the first target; under load the
predictor coalesces samples and the listener may miss a distribution of a reach); FR2-FR5
0.6-1.9 cm; AR1 23.0-23.2 cm (its target is unknown until AR1 ends: predicted towards the
forward target, 23 cm away), AR2 19.2-21.5 cm, AR3 6.0-20.5, AR4 0.4-3.0, AR5 0.6-5.8 cm;
median 1.0-1.9 cm. After the fix (a new target's prior as tight as the evaluated one,
uniform prior over targets): AR2 1.1 cm, AR3 0.7 cm. Bounds, with margin: at least
:data:`MIN_PREDICTED_TRIALS` trials predicted, at least :data:`MIN_CLOSE_FRACTION` of them
within :data:`CLOSE_END_ERROR_M`, the median below :data:`MAX_MEDIAN_END_ERROR_M`, none
beyond :data:`MAX_END_ERROR_M` (the distance between the two targets plus margin). Timing:
35-60 s to the last prediction (bringup 3-16 s, IOC 6-17 s wall), then the test waits for
the IOC of the across target (it converges during part 2) so that the stop is clean; 40-90
s in all.
"""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

from conftest import ReceivedMessages
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from ioc_worker.ioc import reach_window
from msg_adapters import distribution_from_point_cloud
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.json_messages import (
    converged_from_string, person_model_dict_from_json, prediction_info_from_string,
)
from reach_ros.qos import CONVERGED_QOS, models_qos
from reach_tools.arm_report import default_bag_path
from reach_tools.ros_common import wait_until

NAMESPACE = '/adl003/right'
PERSON = 'adl003'
RATE = 2.0
# Bounds from what was measured (see the module docstring), with margin.
MIN_PREDICTED_TRIALS = 8
CLOSE_END_ERROR_M = 0.08
MIN_CLOSE_FRACTION = 0.6
MAX_END_ERROR_M = 0.35
MAX_MEDIAN_END_ERROR_M = 0.05
LOOSE_CONVERGENCE = ['promp.kl_threshold:=1000.0', 'promp.kl_n_consecutive:=1']


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Listener(ReceivedMessages):
    """Everything the test needs from the live topics, with receipt times."""

    def __init__(self):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node('round_trip_listener', context=self.context)
        super().__init__()
        self.converged, self.models, self.infos, self.clouds = [], [], [], []
        reliable = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
        node = self.node
        node.create_subscription(String, '/converged', self.keep(self.converged, stamped=True),
                                 CONVERGED_QOS)
        node.create_subscription(String, '/models', self.keep(self.models, stamped=True),
                                 models_qos(16))
        node.create_subscription(String, f'{NAMESPACE}/prediction/info',
                                 self.keep(self.infos, stamped=True), reliable)
        node.create_subscription(PointCloud2, f'{NAMESPACE}/prediction/distribution',
                                 self.keep(self.clouds, stamped=True), reliable)
        node.create_subscription(DiagnosticArray, '/diagnostics', self.on_diagnostics, 100)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def snapshot(self, items):
        with self.lock:
            return list(items)

    def close(self):
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        self.thread.join(timeout=5.0)


def replay(*window):
    command = [sys.executable, '-m', 'reach_tools.replay', str(default_bag_path()),
               '--rate', str(RATE), '--topics', f'{NAMESPACE}/*',
               '--wait-for-subscribers', '1', '--progress-interval-s', '0', *window]
    result = subprocess.run(command, capture_output=True, text=True, timeout=90)
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout + result.stderr


def trial_reaches():
    """Per trial of the arm: name, reach onset and end stamps (ns), observed wrist end (3,).

    Onset and end of the reach: :func:`ioc_worker.ioc.reach_window` on the bag's wrist
    (the dataset's definition, speed above 0.05 m/s); the observed end is the wrist at the
    trial's last sample (trials.json ``last_stamp_ns``: the finger on the target).
    """
    bag = default_bag_path()
    trials = [t for t in json.loads((bag / 'trials.json').read_text())['trials']
              if t['namespace'] == NAMESPACE]
    wrist = read_pose_bag(bag, topics=[f'{NAMESPACE}/wrist/pose'])[f'{NAMESPACE}/wrist/pose']
    out = []
    for trial in trials:
        inside = ((wrist.stamps_ns >= trial['first_stamp_ns'])
                  & (wrist.stamps_ns <= trial['last_stamp_ns']))
        stamps, positions = wrist.stamps_ns[inside], wrist.positions_m[inside]
        first, last = reach_window(stamps * 1e-9, positions)
        out.append((trial['name'], int(stamps[first]), int(stamps[last]), positions[-1]))
    return out


def end_point_errors(clouds):
    """Per predicted trial: error of the wrist end point predicted from 30 % of the reach, m.

    The first distribution stamped at or after 30 % of the reach (and before its end) counts.
    """
    stamped = sorted((stamp_ns(msg), msg) for _, msg in clouds)
    errors = {}
    for name, onset_ns, end_ns, observed in trial_reaches():
        early = onset_ns + 0.3 * (end_ns - onset_ns)
        late = end_ns
        chosen = [msg for stamp, msg in stamped if early <= stamp <= late]
        if chosen:
            _, _, _, means, _, _ = distribution_from_point_cloud(chosen[0])
            errors[name] = float(np.linalg.norm(means[-1, 2] - observed))
    return errors


def test_round_trip(tmp_path):
    log_path = tmp_path / 'bringup.log'
    predictor_args = []
    for item in LOOSE_CONVERGENCE + ['diagnostics.period_s:=0.5']:
        predictor_args += ['--predictor-arg=-p', f'--predictor-arg={item}']
    started = time.monotonic()
    with open(log_path, 'w') as log:
        bringup = subprocess.Popen(
            [sys.executable, '-m', 'reach_tools.bringup', '--namespaces', NAMESPACE,
             '--model-dir', str(tmp_path / 'models'), *predictor_args],
            env=dict(os.environ), stdout=log, stderr=subprocess.STDOUT, text=True)
    listener = Listener()
    failure = None
    try:
        node = listener.node
        assert wait_until(
            lambda: node.count_subscribers(f'{NAMESPACE}/wrist/pose')
            and node.count_subscribers('/converged')
            and listener.diag('IOC worker') and listener.diag(f'{NAMESPACE}/reach_predictor'),
            60.0), 'bringup did not come up'
        up_s = time.monotonic() - started

        # Part 1: the forward reaches. The forward target converges after its 2nd reach.
        replay('--duration-s', '26.0')
        forward_s = time.monotonic() - started
        assert wait_until(lambda: listener.snapshot(listener.converged), 10.0), (
            'no converged message; predictor: '
            f'{listener.diag(NAMESPACE + "/reach_predictor")}')
        converged = converged_from_string(listener.snapshot(listener.converged)[0][1])
        assert converged.person_id == PERSON and converged.n_observations >= 2
        # converged/2: the predictor names its arm and the anthropometrics it used.
        assert converged.side == 'R' and converged.anthropometry is not None

        # The worker's IOC, then the new model version on /models and at the predictor.
        def model_versions():
            return [(t, person_model_dict_from_json(m.data))
                    for t, m in listener.snapshot(listener.models)]
        assert wait_until(lambda: any(d['person_id'] == PERSON and d['version'] == 1
                                      for _, d in model_versions()), 90.0), (
            f'no model from the worker: {listener.diag("IOC worker")}')
        model_s = time.monotonic() - started
        assert wait_until(lambda: int(listener.diag('IOC worker')['applied']) >= 1, 5.0)
        worker = listener.diag('IOC worker')
        assert float(worker['last_ioc_wall_time_s']) > 0.0
        assert 0.0 < float(worker['last_dtw_m']) < 0.5
        assert wait_until(lambda: listener.diag(f'{NAMESPACE}/reach_predictor').get(
            'model_version') == '1', 10.0)
        movements_before = {prediction_info_from_string(m).movement_id
                            for _, m in listener.snapshot(listener.infos)}

        # Part 2: the across reaches. Their target is new: seeded with model version 1.
        replay('--start-offset-s', '53.0')
        # The replay ends when the messages are delivered; let the predictor finish them
        # (its sample count stops growing).
        counts = []

        def settled():
            counts.append(listener.diag(f'{NAMESPACE}/reach_predictor').get('core.samples'))
            time.sleep(0.5)
            return len(counts) > 3 and len(set(counts[-3:])) == 1
        assert wait_until(settled, 20.0)
        assert wait_until(lambda: any(
            prediction_info_from_string(m).model_version == 1
            for _, m in listener.snapshot(listener.infos)), 10.0), (
            'the predictor never reported model version 1 in prediction/info')
        later = [info for info in (prediction_info_from_string(m)
                                   for _, m in listener.snapshot(listener.infos))
                 if info.model_version == 1]
        assert later[0].movement_id > max(m for m in movements_before if m is not None)
        total_s = time.monotonic() - started

        # Accuracy of the decoded distributions.
        clouds = listener.snapshot(listener.clouds)
        for _, msg in clouds:
            _, frame_id, t_s, means, covariances, _ = distribution_from_point_cloud(msg)
            assert frame_id == 'world' and np.all(np.isfinite(means))
        errors = end_point_errors(clouds)
        print(f'\nround trip: bringup up {up_s:.1f} s, forward part done {forward_s:.1f} s, '
              f'model v1 at the listener {model_s:.1f} s, total {total_s:.1f} s; '
              f'IOC wall {worker["last_ioc_wall_time_s"]} s, DTW {worker["last_dtw_m"]} m; '
              f'{len(clouds)} distributions')
        print('wrist end-point error from 30 % of the reach (cm): '
              + ', '.join(f'{k} {100 * v:.1f}' for k, v in errors.items()))
        assert len(errors) >= MIN_PREDICTED_TRIALS, errors
        close = sum(e < CLOSE_END_ERROR_M for e in errors.values())
        assert close >= MIN_CLOSE_FRACTION * len(errors), errors
        assert float(np.median(list(errors.values()))) < MAX_MEDIAN_END_ERROR_M, errors
        assert max(errors.values()) < MAX_END_ERROR_M, errors
        # The across target converges too: let its IOC finish, so that the stop is clean
        # (bringup exits 1 when it has to kill a node that does not stop in 20 s).
        assert wait_until(lambda: listener.diag('IOC worker').get('queue_length') == '0',
                          120.0), listener.diag('IOC worker')
    except AssertionError as err:
        failure = err
    finally:
        listener.close()
        bringup.send_signal(signal.SIGINT)
        try:
            bringup.wait(timeout=60)
        except subprocess.TimeoutExpired:
            bringup.kill()
            bringup.wait()
    output = Path(log_path).read_text()
    if failure is not None:
        raise AssertionError(f'{failure}\nbringup output:\n{output[-4000:]}') from failure
    assert bringup.returncode == 0, f'bringup exit code {bringup.returncode}:\n{output[-4000:]}'
    # The worker persisted the model it published.
    stored = json.loads((tmp_path / 'models' / f'{PERSON}.R.json').read_text())
    assert stored['schema'] == 'person_model/2' and stored['version'] >= 1
    assert stored['side'] == 'R'
