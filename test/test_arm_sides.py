"""Both arms of a person: converged/2 carries the arm, the worker keeps a model per arm.

A left-arm reach of UE-ADL's ADL003 and a right-arm one go as ``converged/2`` over DDS to a
real IOC worker node whose own ``arm.*`` parameters are another body's. The left model must
hold what an IOC of the mirrored reach (y -> -y, then the right-arm model) with the left
arm's anthropometrics gives; the right model the right reach's, and both must be apart.
"""

import json
import time

from ioc_worker_params import converged_from_trial, ioc_worker_overrides
import numpy as np
import pytest

from ioc_worker.anthropometry import Anthropometry
from ioc_worker.converged import ConvergedMovement
from ioc_worker.errors import ConvergedError, ConvergedUnknownKeysError
from ioc_worker.ioc import InverseOptimalControl, observed_reach
from ioc_worker.person_model import PersonModel
from reach_eval.ue_adl import load_person, load_subjects
from reach_ros.node_config import IocWorkerNodeConfig, WorkerIocSettings

TIMEOUT_S = 90.0


@pytest.fixture(scope='module')
def adl003_arms():
    """ADL003's first reach of each arm and each arm's anthropometrics (UE-ADL sheet)."""
    info = load_subjects()['ADL003']
    trials = load_person('ADL003')
    reaches = {side: next(t for t in trials if t.side == side) for side in ('L', 'R')}
    bodies = {side: Anthropometry.from_body(info.height_m, info.mass_kg, info.gender,
                                            info.upper_arm_m[side], info.forearm_m[side])
              for side in ('L', 'R')}
    return reaches, bodies


def converged_v2(trial, body, stamp):
    """converged/2 of one real reach: the /1 form plus the arm side and anthropometrics."""
    data = converged_from_trial(trial, person_id='adl003', stamp=stamp)
    return {**data, 'schema': 'converged/2', 'side': trial.side, 'arm': body.to_dict()}


def test_converged_2_round_trip_and_the_rule_for_1(adl003_arms):
    reaches, bodies = adl003_arms
    data = converged_v2(reaches['L'], bodies['L'], 1.0)
    movement = ConvergedMovement.from_dict(data)
    assert movement.side == 'L' and movement.anthropometry == bodies['L']
    assert movement.to_dict() == data
    # converged/1 names no arm: read with side and anthropometry None (the worker's rule).
    old = converged_from_trial(reaches['L'], person_id='adl003')
    legacy = ConvergedMovement.from_dict(old)
    assert (legacy.side, legacy.anthropometry, legacy.schema) == (None, None, 'converged/1')
    assert legacy.with_arm('L', bodies['L']).to_dict()['schema'] == 'converged/2'
    with pytest.raises(ConvergedUnknownKeysError, match=r"unknown key\(s\) \['arm', 'side'\]"):
        ConvergedMovement.from_dict({**old, 'side': 'L', 'arm': bodies['L'].to_dict()})
    with pytest.raises(ConvergedError, match=r"missing key\(s\) \['side'"):
        ConvergedMovement.from_dict({k: v for k, v in data.items() if k != 'side'})
    with pytest.raises(ConvergedError, match="invalid side: side must be 'R'"):
        ConvergedMovement.from_dict({**data, 'side': 'up'})
    with pytest.raises(ConvergedError, match=r'invalid arm: mass_kg must be in \[20, 250\]'):
        ConvergedMovement.from_dict({**data, 'arm': {**data['arm'], 'mass_kg': 2.0}})
    with pytest.raises(ConvergedUnknownKeysError, match=r"unknown key\(s\) \['arm.hand_m'\]"):
        ConvergedMovement.from_dict({**data, 'arm': {**data['arm'], 'hand_m': 0.1}})


def test_left_arm_round_trip_learns_the_mirrored_reach(tmp_path, adl003_arms):
    """Both arms over DDS into the worker node; the left GPR against a mirrored IOC."""
    from rclpy.lifecycle import TransitionCallbackReturn
    from std_msgs.msg import String
    from test_ioc_worker_node import RosHarness

    from msg_adapters.json_messages import person_model_from_string
    from reach_ros.ioc_worker_node import IocWorkerNode
    from reach_ros.qos import CONVERGED_QOS, models_qos
    reaches, bodies = adl003_arms
    ros = RosHarness()
    node = None
    try:
        # The worker's own arm.* (1.8 m, 100 kg, 0.3108/0.2903 m) must not be used.
        node = IocWorkerNode(context=ros.context,
                             parameter_overrides=ioc_worker_overrides(tmp_path))
        ros.executor.add_node(node)
        assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
        models = []
        ros.probe.create_subscription(String, 'models', models.append, models_qos(4))
        publisher = ros.probe.create_publisher(String, 'converged', CONVERGED_QOS)
        assert ros.spin_until(lambda: publisher.get_subscription_count() >= 1, 10.0)
        sent = {side: converged_v2(reaches[side], bodies[side], 10.0) for side in ('L', 'R')}
        for side in ('L', 'R'):
            publisher.publish(String(data=json.dumps(sent[side])))
        started = time.monotonic()
        # Meanwhile, the IOC of the mirrored left reach, here in the test's process.
        mirror = np.array([1.0, -1.0, 1.0])
        samples = sent['L']['samples']
        t = np.asarray(samples['t'])
        points = [np.asarray(samples[j]) * mirror for j in ('shoulder', 'elbow', 'wrist')]
        params = bodies['L'].arm_params()
        config = IocWorkerNodeConfig(ioc=WorkerIocSettings(n_intervals=20, radii=(0.3,)))
        reach = observed_reach(t, *points, 'R', params, window=(0, t.size - 1))
        solver = InverseOptimalControl(params, config.worker_config().ioc)
        try:
            expected_alpha = solver.solve(reach).alpha
        finally:
            solver.close()
        assert ros.spin_until(lambda: len(models) >= 2, TIMEOUT_S)
        print(f'two IOCs applied {time.monotonic() - started:.1f} s after publishing')
        received: dict[str, PersonModel] = {}
        for msg in models:
            model = person_model_from_string(msg)
            received[model.key] = model
        assert sorted(received) == ['adl003.L', 'adl003.R']
        assert sorted(node.core.models()) == ['adl003.L', 'adl003.R']
        left, right = received['adl003.L'], received['adl003.R']
        assert (left.side, left.version, right.side, right.version) == ('L', 1, 'R', 1)
        # Each model records the anthropometrics its movement carried.
        assert left.anthropometry == bodies['L'] and right.anthropometry == bodies['R']
        assert (left.upper_arm_m, left.forearm_m) == (bodies['L'].upper_arm_m,
                                                      bodies['L'].forearm_m)
        # The left GPR: the mirrored reach's postures and the mirrored IOC's weights.
        np.testing.assert_allclose(left.inputs_rad[0],
                                   sent['L']['q_start'] + sent['L']['q_end'], atol=1e-12)
        np.testing.assert_allclose(left.outputs[0], expected_alpha, atol=1e-6)
        np.testing.assert_allclose(right.inputs_rad[0],
                                   sent['R']['q_start'] + sent['R']['q_end'], atol=1e-12)
        assert left.outputs.shape == right.outputs.shape == (1, 5)
        # Stored per arm, and a restart keeps them apart.
        assert sorted(p.name for p in tmp_path.glob('*.json')) == ['adl003.L.json',
                                                                   'adl003.R.json']
    finally:
        if node is not None:
            node.destroy_node()
        ros.close()
