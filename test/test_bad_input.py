"""Bad input, one test each: the nodes keep running, count it, and never publish NaN.

In-process over DDS: one rclpy.Context for the module (the run_tests.sh domain id), one
predictor node (namespace ``/adl003/right``) fed real reaches of the bundled bag (ADL003's
right arm, forward reaches FR1-FR5 and across reaches AR1-AR5, re-stamped onto one
increasing time line, 220 samples = 2.2 s each, which holds the whole movement and its end)
and one IOC worker node. Every test injects its bad input into or next to a real reach and
asserts, on the real topics:

- the drop is counted under its named reason in ``/diagnostics`` (``dropped.<reason>``,
  read from the topic, not from the node object);
- the node still predicts on the good data that follows (new ``prediction/distribution``
  messages);
- no published distribution has a NaN or Inf (every message decoded with
  ``distribution_from_point_cloud``, which refuses non-finite values).

Semantics tested (implemented in :mod:`hybrid_predictor.assembly`, the predictor node and
:mod:`hybrid_predictor.segmentation`):

- NaN/Inf position: refused by the pose adapter, ``invalid_pose``; its frame then lacks a
  joint and is given up (``incomplete``).
- Missing joint (only the wrist arriving): nothing reaches the predictor core, so nothing
  is predicted for those stamps; the waiting frames are given up after
  ``assembly.max_pending_ns`` (``incomplete``), so the pending buffer stays bounded.
- Occlusion gap (no samples for 0.5 s mid-movement): longer than
  ``segmentation.max_gap_s``, so the segmenter resets (``core.reset:gap``) and the running
  movement ENDS without being learned (it is not held); prediction resumes at the next
  onset.
- Out-of-order stamp (older than the newest assembled frame): ``out_of_order``; an exact
  duplicate (same stamp again): ``duplicate`` (also a late message that the node took in
  one batch with its original). Published stamps stay strictly increasing.
- Time jumping back by more than ``assembly.backward_jump_ns`` (a bag loop): the transient
  state is reset (``core.reset:time_backwards``), the learned targets and models are kept.
- Teleport (a joint faster than ``assembly.max_speed_mps``): ``teleport``; the frame never
  reaches segmentation (the reach is still one movement).
- Wrong frame_id: ``wrong_frame``.
- Implausible arm (zero or 1.5 m segment): ``implausible_arm``.
- One stray stamp (a wrist at 2**31 - 1 s, a shoulder at 0): ``stamp_jump``; predicting
  goes on and nothing is reset.
- Joints stamped separately (shoulder, elbow, wrist 3 ms apart): assembled at the wrist's
  stamps (interpolated), predicted as usual.
- ``models``: malformed, oversized, older schema version (``invalid_model`` and
  ``invalid_model:<kind>``), another person's model (``other_person``), an older model
  version (``old_model_version``); the newest own version is used.
- IOC worker ``converged``: malformed (``invalid_message``), oversized (``oversized``),
  older schema version (``schema_version``), unknown fields (``unknown_fields``); a valid
  one of a person without a model creates that person's model from the population prior.
"""

import json
import threading
import time

from conftest import ReceivedMessages
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from ioc_worker_params import ioc_worker_overrides
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String

from ioc_worker.arm_model import observe_joint_angles
from ioc_worker.gpr import WeightGpr
from ioc_worker.ioc import reach_window
from ioc_worker.person_model import PersonModel
from msg_adapters import distribution_from_point_cloud, stamp_from_nanoseconds
from msg_adapters.bag_io import read_pose_bag
from msg_adapters.json_messages import prediction_info_from_string
from reach_ros.ioc_worker_node import IocWorkerNode
from reach_ros.predictor_node import PredictorNode
from reach_ros.qos import CONVERGED_QOS, INFO_QOS, models_qos, POSE_QOS
from reach_tools.arm_report import default_bag_path
from reach_tools.ros_common import wait_until as ros_wait_until

NAMESPACE = '/adl003/right'
PERSON = 'adl003'
JOINTS = ('shoulder', 'elbow', 'wrist')
SAMPLES_PER_TRIAL = 220
PERIOD_NS = 10_000_000
TRIAL_GAP_NS = 2_000_000_000
MS = 1_000_000
# Feeding pace: twice real time (the node coalesces what queues up; a faster feed would
# leave few predictions per reach).
FEED_PERIOD_S = 0.005


def wait_until(condition, timeout_s=20.0):
    return ros_wait_until(condition, timeout_s)


def pose(stamp_ns, position, frame_id='world'):
    msg = PoseStamped()
    msg.header.stamp = stamp_from_nanoseconds(int(stamp_ns))
    msg.header.frame_id = frame_id
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (
        float(v) for v in position)
    msg.pose.orientation.w = 1.0
    return msg


def load_trials():
    """ADL003 right-arm trials of the bundled bag: name -> (n, 3, 3) positions."""
    bag = default_bag_path()
    meta = json.loads((bag / 'trials.json').read_text())
    streams = read_pose_bag(bag, topics=[f'{NAMESPACE}/{j}/pose' for j in JOINTS])
    stamps = streams[f'{NAMESPACE}/wrist/pose'].stamps_ns
    positions = np.stack([streams[f'{NAMESPACE}/{j}/pose'].positions_m for j in JOINTS],
                         axis=1)
    trials = {}
    for trial in meta['trials']:
        if trial['namespace'] == NAMESPACE:
            inside = (stamps >= trial['first_stamp_ns']) & (stamps <= trial['last_stamp_ns'])
            trials[trial['name']] = positions[inside]
    return trials


class Harness(ReceivedMessages):
    """The nodes, a feeder/probe node, an executor thread and what was received."""

    def __init__(self, model_dir):
        self.context = rclpy.Context()
        rclpy.init(context=self.context, args=[
            '--ros-args', '-r', f'reach_predictor:__ns:={NAMESPACE}',
            '-p', 'diagnostics.period_s:=0.2'])
        self.node = PredictorNode(context=self.context)
        self.worker = IocWorkerNode(context=self.context, namespace='/',
                                    parameter_overrides=ioc_worker_overrides(
                                        model_dir, model_dir.parent / 'population.json'))
        self.probe = Node('bad_input_probe', context=self.context, namespace=NAMESPACE)
        self.executor = SingleThreadedExecutor(context=self.context)
        for node in (self.node, self.worker, self.probe):
            self.executor.add_node(node)
        super().__init__()
        self.clouds, self.infos, self.models_seen = [], [], []
        self.publishers = {j: self.probe.create_publisher(PoseStamped, f'{j}/pose', POSE_QOS)
                           for j in JOINTS}
        self.models_pub = self.probe.create_publisher(String, 'models', models_qos(16))
        self.converged_pub = self.probe.create_publisher(String, '/converged', CONVERGED_QOS)
        self.probe.create_subscription(
            PointCloud2, 'prediction/distribution', self.keep(self.clouds),
            QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))
        self.probe.create_subscription(String, 'prediction/info', self.keep(self.infos),
                                       QoSProfile(depth=2000, reliability=INFO_QOS.reliability))
        self.probe.create_subscription(String, '/models', self.keep(self.models_seen),
                                       models_qos(16))
        self.probe.create_subscription(DiagnosticArray, '/diagnostics', self.on_diagnostics,
                                       100)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()
        self.trials = load_trials()
        self.cursor_ns = 1_609_459_200_000_000_000
        self.published = 0
        self.checked_clouds = 0

    def close(self):
        self.executor.shutdown(timeout_sec=5.0)
        for node in (self.node, self.worker, self.probe):
            node.destroy_node()
        rclpy.shutdown(context=self.context)
        self.thread.join(timeout=5.0)

    # ------------------------------------------------------------------ reading

    def predictor_diag(self):
        """Return the predictor's first /diagnostics values published after this call."""
        name = f'{NAMESPACE}/reach_predictor'
        asked = time.monotonic()
        wait_until(lambda: self.diagnostics_received.get(name, 0.0) > asked, 5.0)
        return self.diag(name)

    def wait_count(self, key, at_least, worker=False, timeout_s=10.0):
        """Wait until /diagnostics reports ``key`` >= ``at_least``; return the value."""
        values = {}

        def reached():
            nonlocal values
            values = self.diag('IOC worker') if worker else self.predictor_diag()
            return int(values.get(key, '0')) >= at_least
        wait_until(reached, timeout_s)
        return int(values.get(key, '0'))

    def n_clouds(self):
        with self.lock:
            return len(self.clouds)

    def clouds_since(self, start):
        with self.lock:
            return list(self.clouds[start:])

    def check_all_clouds_finite(self):
        """Decode every distribution not yet checked; return how many were new."""
        with self.lock:
            new = self.clouds[self.checked_clouds:]
            self.checked_clouds = len(self.clouds)
        for msg in new:
            _, _, t_s, means, covariances, _ = distribution_from_point_cloud(msg)
            assert np.all(np.isfinite(t_s)) and np.all(np.isfinite(means))
            assert np.all(np.isfinite(covariances))
        return len(new)

    # ------------------------------------------------------------------ feeding

    def trial_stamps(self, n=SAMPLES_PER_TRIAL):
        return self.cursor_ns + PERIOD_NS * np.arange(n)

    def feed(self, name, corrupt=None, n=SAMPLES_PER_TRIAL):
        """Publish a real trial on the next stretch of the time line; return its stamps.

        ``corrupt(i, messages)`` may replace the list of (joint, PoseStamped) of sample i.
        """
        data = self.trials[name][:n]
        stamps = self.trial_stamps(len(data))
        started = time.monotonic()
        for i, (stamp, frame) in enumerate(zip(stamps, data)):
            pause_s = started + i * FEED_PERIOD_S - time.monotonic()
            if pause_s > 0.0:
                time.sleep(pause_s)
            messages = [(j, pose(stamp, frame[k])) for k, j in enumerate(JOINTS)]
            if corrupt is not None:
                messages = corrupt(i, messages)
            for joint, msg in messages:
                self.publishers[joint].publish(msg)
                self.published += 1
            if i % 20 == 0:
                wait_until(lambda: sum(self.node.received.values()) >= self.published - 30,
                           5.0)
        assert wait_until(lambda: sum(self.node.received.values()) >= self.published, 10.0), (
            f'the node received {sum(self.node.received.values())} of {self.published}')
        self.cursor_ns = int(stamps[-1]) + TRIAL_GAP_NS
        # Let the last callbacks and one diagnostics period pass.
        time.sleep(0.25)
        return stamps

    def feed_and_expect_predictions(self, name, corrupt=None, min_clouds=3):
        start = self.n_clouds()
        stamps = self.feed(name, corrupt)
        assert wait_until(lambda: self.n_clouds() - start >= min_clouds, 10.0), (
            f'no predictions on {name}: {self.node.core.stats} {dict(self.node.dropped)}')
        self.check_all_clouds_finite()
        return stamps, self.clouds_since(start)


POPULATION_X = np.array([[1.5, 0.1, 1.4, 1.5, 0.6, 0.8], [1.9, 0.3, 1.2, 1.7, 0.5, 0.9],
                         [1.4, 0.0, 1.5, 1.3, 0.4, 1.1]])
POPULATION_ALPHA = np.array([[0.1, 0.5, 0.2, 0.1, 0.1], [0.05, 0.6, 0.15, 0.1, 0.1],
                             [0.2, 0.4, 0.2, 0.1, 0.1]])


@pytest.fixture(scope='module')
def ros(tmp_path_factory):
    root = tmp_path_factory.mktemp('bad_input')
    (root / 'population.json').write_text(json.dumps(
        {'inputs_rad': POPULATION_X.tolist(), 'outputs': POPULATION_ALPHA.tolist()}))
    harness = Harness(root / 'models')
    try:
        assert harness.worker.trigger_configure() == TransitionCallbackReturn.SUCCESS
        assert harness.worker.trigger_activate() == TransitionCallbackReturn.SUCCESS
        assert wait_until(
            lambda: all(p.get_subscription_count() for p in harness.publishers.values())
            and harness.models_pub.get_subscription_count()
            and harness.converged_pub.get_subscription_count()
            and harness.node.distribution_pub.get_subscription_count(), 20.0)
        # The worker's input goes first: its IOC runs while the predictor tests run.
        for text in bad_converged_messages(harness.trials['FR1']):
            harness.converged_pub.publish(String(data=text))
        # The first reach discovers the forward target; later ones are predicted.
        harness.feed('FR1')
        assert wait_until(lambda: harness.node.core.targets.n_targets >= 1, 10.0)
        yield harness
        assert harness.check_all_clouds_finite() >= 0
    finally:
        harness.close()


def replace(joint, make):
    """Corruption: replace ``joint``'s message by ``make(msg)``."""
    def change(messages):
        return [(j, make(m) if j == joint else m) for j, m in messages]
    return change


def with_position(msg, position):
    stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
    return pose(stamp, position, msg.header.frame_id)


def position_of(msg):
    p = msg.pose.position
    return np.array([p.x, p.y, p.z])


# --------------------------------------------------------------------------- predictor


def test_nan_and_inf_positions(ros):
    bad = {20: ('wrist', np.nan), 22: ('elbow', np.inf), 24: ('shoulder', -np.inf),
           100: ('wrist', np.nan), 103: ('elbow', np.nan)}  # 103: mid-movement
    before = ros.wait_count('dropped.invalid_pose', 0)

    def corrupt(i, messages):
        if i not in bad:
            return messages
        joint, value = bad[i]

        def make(msg):
            msg.pose.position.y = value
            return msg
        return replace(joint, make)(messages)
    stamps, clouds = ros.feed_and_expect_predictions('FR2', corrupt)
    assert ros.wait_count('dropped.invalid_pose', before + len(bad)) == before + len(bad)
    assert ros.wait_count('dropped.incomplete', 1) >= 1
    # Predicting goes on after the mid-movement NaN.
    assert any(c.header.stamp.sec * 10**9 + c.header.stamp.nanosec > stamps[103]
               for c in clouds)


def test_missing_joint_only_wrist_arriving(ros):
    window = range(75, 115)  # 0.4 s mid-movement: only the wrist is published
    before = ros.wait_count('dropped.incomplete', 0)
    pending = []

    def corrupt(i, messages):
        if i in window:
            pending.append(ros.node.assembler.n_pending)
            return [(j, m) for j, m in messages if j == 'wrist']
        return messages
    start = ros.n_clouds()
    stamps = ros.feed('FR3', corrupt)
    # Nothing was predicted from the stamps without a complete arm ...
    for cloud in ros.clouds_since(start):
        stamp = cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec
        assert not stamps[window[0]] <= stamp <= stamps[window[-1]]
    # ... the waiting frames were given up and the pending buffer stayed bounded
    # (assembly.max_pending_ns = 100 ms = about 10 frames at 100 Hz).
    assert ros.wait_count('dropped.incomplete', before + 30) >= before + 30
    assert max(pending) <= 12 and ros.node.assembler.n_pending <= 12
    ros.check_all_clouds_finite()
    ros.feed_and_expect_predictions('FR4')


def test_occlusion_gap_ends_the_running_movement(ros):
    gap = range(85, 135)  # 0.5 s without any sample, mid-movement
    diag = ros.predictor_diag()
    resets = int(diag.get('core.reset:gap', '0'))
    ended = int(diag.get('core.movements_ended', '0'))
    ros.feed('FR5', lambda i, messages: [] if i in gap else messages)
    # Two gap resets: the 2 s between trials and the occlusion.
    assert ros.wait_count('core.reset:gap', resets + 2) == resets + 2
    # The interrupted reach is not learned as a movement (the gap ends it, not held).
    assert int(ros.predictor_diag().get('core.movements_ended', '0')) == ended
    ros.check_all_clouds_finite()
    ros.feed_and_expect_predictions('FR2')


def test_out_of_order_and_duplicated_stamps(ros):
    late = {}

    def corrupt(i, messages):
        late[i] = messages
        if 60 <= i < 140 and i % 4 == 0:
            # The same three messages again (duplicates) and those of 0.2 s ago (late).
            return messages + messages + late[i - 20]
        return messages
    n_injected = 3 * len([i for i in range(60, 140) if i % 4 == 0])
    duplicates = ros.wait_count('dropped.duplicate', 0)
    out_of_order = ros.wait_count('dropped.out_of_order', 0)
    _, clouds = ros.feed_and_expect_predictions('FR3', corrupt)
    # Every re-sent message is a duplicate. A late one is out of order, or a duplicate when
    # the node took it in one batch with its original (it assembles a batch in stamp
    # order): all 2 x n_injected are dropped, none is used.
    assert ros.wait_count('dropped.duplicate', duplicates + n_injected) >= (
        duplicates + n_injected)
    assert ros.wait_count('dropped.out_of_order', out_of_order + 1) >= out_of_order + 1
    values = ros.predictor_diag()
    assert (int(values['dropped.duplicate']) - duplicates
            + int(values['dropped.out_of_order']) - out_of_order) == 2 * n_injected
    stamps = [c.header.stamp.sec * 10**9 + c.header.stamp.nanosec for c in clouds]
    assert np.all(np.diff(stamps) > 0), 'a prediction was published out of stamp order'


def test_time_jumping_backwards_resets_and_keeps_the_models(ros):
    resets = int(ros.predictor_diag().get('core.reset:time_backwards', '0'))
    n_targets = ros.node.core.targets.n_targets
    promp = ros.node.core.target_promp(0)
    assert promp is not None
    # A bag loop: the time line starts again 60 s earlier.
    ros.cursor_ns -= 60 * 10**9
    start_infos = len(ros.infos)
    ros.feed_and_expect_predictions('FR4')
    assert ros.wait_count('core.reset:time_backwards', resets + 1) == resets + 1
    assert ros.node.core.targets.n_targets >= n_targets
    # The first prediction after the jump already uses the learned targets.
    info = prediction_info_from_string(ros.infos[start_infos])
    assert len(info.target_probabilities) >= n_targets
    assert info.status in ('predicting', 'predicting_unseeded')


def test_teleport_jumps(ros):
    diag = ros.predictor_diag()
    before = int(diag.get('dropped.teleport', '0'))
    started = int(diag.get('core.movements_started', '0'))
    ended = int(diag.get('core.movements_ended', '0'))
    offset = np.array([0.0, 0.3, 0.0])  # the whole arm 0.3 m aside within 10 ms

    def corrupt(i, messages):
        if i in (100, 101, 130):
            return [(j, with_position(m, position_of(m) + offset)) for j, m in messages]
        return messages
    ros.feed_and_expect_predictions('FR5', corrupt)
    assert ros.wait_count('dropped.teleport', before + 3) == before + 3
    # Segmentation was not poisoned: the reach is exactly one movement.
    diag = ros.predictor_diag()
    assert int(diag['core.movements_started']) == started + 1
    assert int(diag['core.movements_ended']) == ended + 1


def test_wrong_frame_id(ros):
    before = ros.wait_count('dropped.wrong_frame', 0)

    def corrupt(i, messages):
        if i in (10, 30, 110):
            return replace('elbow', lambda m: pose(
                m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, position_of(m),
                'map'))(messages)
        return messages
    ros.feed_and_expect_predictions('FR2', corrupt)
    assert ros.wait_count('dropped.wrong_frame', before + 3) == before + 3


def test_implausible_arm(ros):
    before = ros.wait_count('dropped.implausible_arm', 0)

    def corrupt(i, messages):
        positions = {j: position_of(m) for j, m in messages}
        if i in (20, 90):  # zero upper arm: the elbow on the shoulder
            return replace('elbow', lambda m: with_position(m, positions['shoulder']))(
                messages)
        if i in (40, 110):  # a 1.5 m forearm
            return replace('wrist', lambda m: with_position(
                m, positions['elbow'] + [1.5, 0.0, 0.0]))(messages)
        return messages
    ros.feed_and_expect_predictions('FR3', corrupt)
    assert ros.wait_count('dropped.implausible_arm', before + 4) == before + 4


def test_one_stray_stamp_neither_blinds_nor_resets(ros):
    diag = ros.predictor_diag()
    before = int(diag.get('dropped.stamp_jump', '0'))
    resets = int(diag.get('core.reset:time_backwards', '0'))

    def restamp(stamp_ns):
        return lambda m: pose(stamp_ns, position_of(m))

    def corrupt(i, messages):
        if i == 60:
            return replace('wrist', restamp(2**31 * 10**9 - 1))(messages)
        if i == 120:
            return replace('shoulder', restamp(0))(messages)
        return messages
    stamps, clouds = ros.feed_and_expect_predictions('FR2', corrupt)
    assert ros.wait_count('dropped.stamp_jump', before + 2) == before + 2
    assert ros.predictor_diag().get('core.reset:time_backwards', '0') == str(resets)
    # Predicted after both, with stamps of the stream's own clock.
    after = [c.header.stamp.sec * 10**9 + c.header.stamp.nanosec for c in clouds]
    assert max(after) > stamps[120] and max(after) <= stamps[-1]


def test_separately_stamped_joints_are_predicted(ros):
    before = ros.predictor_diag()
    offsets = {'shoulder': -6 * MS, 'elbow': -3 * MS, 'wrist': 0}

    def corrupt(i, messages):
        return [(j, pose(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec + offsets[j],
                         position_of(m))) for j, m in messages]
    start = ros.n_clouds()
    ros.feed_and_expect_predictions('FR3', corrupt, min_clouds=20)
    after = ros.predictor_diag()
    # Frames complete (a few at the edges of the stretch at most are given up).
    assert int(after.get('dropped.incomplete', '0')) - int(
        before.get('dropped.incomplete', '0')) <= 2
    assert ros.n_clouds() - start >= 20
    assert int(after['assembly.messages_since_frame']) < 10


def test_frames_that_never_complete_are_reported(ros):
    statuses = []
    subscription = ros.probe.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda msg: statuses.extend((s.level, s.message) for s in msg.status), 100)

    def corrupt(i, messages):
        # The shoulder 300 ms ahead of the others: no wrist stamp ever finds it.
        return replace('shoulder', lambda m: pose(
            m.header.stamp.sec * 10**9 + m.header.stamp.nanosec + 300 * MS,
            position_of(m)))(messages)
    try:
        start = ros.n_clouds()
        ros.feed('AR1', corrupt, n=150)
        assert wait_until(lambda: any(level == DiagnosticStatus.WARN and 'no complete frame'
                                      in message for level, message in statuses), 5.0)
        assert int(ros.predictor_diag()['assembly.messages_since_frame']) >= 300
        assert ros.n_clouds() == start
    finally:
        ros.probe.destroy_subscription(subscription)
    ros.feed_and_expect_predictions('AR2')


def person_model(person_id, version):
    population = WeightGpr(optimize=False).fit(POPULATION_X, POPULATION_ALPHA)
    model = PersonModel.new(person_id, population, 0.3108, 0.2903, stamp=1.0)
    for k in range(version):
        model = model.update([1.5, 0.1, 1.4 + 0.05 * k], [1.5, 0.6, 0.8],
                             [0.1, 0.5, 0.2, 0.1, 0.1], stamp=2.0 + k)
    return model


def test_bad_models_are_ignored_and_counted(ros):
    good = json.loads(person_model(PERSON, 2).to_json())
    messages = [
        '{"schema": "person_model/1", "person_id": ',                     # malformed
        json.dumps({**good, 'pad': ' ' * 5_000_000}),                     # oversized
        json.dumps({**good, 'schema': 'person_model/0'}),                 # older schema
        person_model('stranger', 1).to_json(),                            # unknown person
        json.dumps(good),                                                 # version 2: used
        person_model(PERSON, 1).to_json(),                                # older version
    ]
    keys = ['dropped.invalid_model:invalid_message', 'dropped.invalid_model:oversized',
            'dropped.invalid_model:schema_version', 'dropped.other_person',
            'dropped.old_model_version']
    before = {k: ros.wait_count(k, 0) for k in keys + ['dropped.invalid_model']}
    for text in messages:
        ros.models_pub.publish(String(data=text))
    for key in keys:
        assert ros.wait_count(key, before[key] + 1) == before[key] + 1, key
    assert ros.wait_count('dropped.invalid_model', before['dropped.invalid_model'] + 3) == (
        before['dropped.invalid_model'] + 3)
    assert wait_until(lambda: ros.predictor_diag().get('model_version') == '2', 5.0)
    ros.feed_and_expect_predictions('FR4')


# --------------------------------------------------------------------------- IOC worker


def converged_message(trial, person_id, stamp, n_samples=50):
    """Build a converged/1 of one real reach, resampled to ``n_samples``."""
    t = np.arange(trial.shape[0]) * 0.01
    first, last = reach_window(t, trial[:, 2])
    grid = np.linspace(t[first], t[last], n_samples)
    points = [np.stack([np.interp(grid, t, trial[:, j, i]) for i in range(3)], axis=1)
              for j in range(3)]
    q = observe_joint_angles(*points, side='R').q_rad
    return {
        'schema': 'converged/1', 'person_id': person_id, 'target_id': 0,
        'q_start': q[0].tolist(), 'q_end': q[-1].tolist(),
        'duration_s': float(grid[-1] - grid[0]),
        'samples': {'t': (grid - grid[0]).tolist(), 'shoulder': points[0].tolist(),
                    'elbow': points[1].tolist(), 'wrist': points[2].tolist()},
        'n_observations': 5, 'kl_last': 0.001, 'stamp': stamp,
    }


def bad_converged_messages(trial):
    good = converged_message(trial, 'newcomer', stamp=7.0)
    return [
        '{"schema": "converged/1", "person_id": 3',                       # malformed
        json.dumps({**good, 'pad': ' ' * 1_000_000}),                     # oversized
        json.dumps({**good, 'schema': 'converged/0'}),                    # older schema
        json.dumps({**good, 'confidence': 0.9}),                          # unknown field
        json.dumps(good),                                                 # a new person
    ]


def test_ioc_worker_bad_converged_and_a_new_person(ros):
    # The messages of bad_converged_messages were published at the fixture's start.
    for key in ('dropped.invalid_message', 'dropped.oversized', 'dropped.schema_version',
                'dropped.unknown_fields'):
        assert ros.wait_count(key, 1, worker=True) == 1, key
    # The worker is alive and learns: the unknown person gets a model, version 1 ...
    assert ros.wait_count('model_version.newcomer.R', 1, worker=True, timeout_s=90.0) == 1
    values = ros.diag('IOC worker')
    assert values['queue_length'] == '0' and float(values['last_dtw_m']) > 0.0

    def published():
        with ros.lock:
            return [json.loads(m.data) for m in ros.models_seen]
    assert wait_until(lambda: any(m['person_id'] == 'newcomer' for m in published()), 10.0)
    model = [m for m in published() if m['person_id'] == 'newcomer'][-1]
    assert model['version'] == 1
    # ... started from the population prior: the population file's data are embedded.
    population = model['gpr']['population']
    np.testing.assert_allclose(population['inputs_rad'], POPULATION_X)
    np.testing.assert_allclose(population['outputs'], POPULATION_ALPHA)
