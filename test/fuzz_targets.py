"""Fuzz targets shared by test_fuzz (a bounded run in CI) and bench/bench_fuzz (a long run).

Each target is a ``hypothesis`` strategy and a check that feeds one drawn input to the
code under test and asserts the properties:

- no exception escapes but the documented error class (a decoder's
  :class:`~msg_adapters.errors.MessageError`, a validator's own error), and every refusal
  maps to the diagnostics key a node counts it under;
- nothing non-finite comes out;
- state stays bounded;
- every rejection is counted under its diagnostics key (assembler and core counters).

Inputs are valid messages, records and pose streams with random damage (bytes flipped,
truncated, fields replaced by random JSON, NaN/Inf, huge numbers, stamps reordered,
duplicated, jumping or missing), so that most of them get deep into the checks.
"""

from __future__ import annotations

from concurrent.futures import Executor, Future
import copy
import json
import math

from hypothesis import strategies as st
import numpy as np

from hybrid_predictor.assembly import JOINTS, SampleAssembler
from hybrid_predictor.config import PredictorConfig
from hybrid_predictor.core import PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.converged import ConvergedMovement
from ioc_worker.errors import ConvergedError, GprFitError, IocJobError, PersonModelError
from ioc_worker.gpr import WeightGpr
from ioc_worker.person_model import check_person_model_dict as person_model_content
from ioc_worker.person_model import PersonModel
from ioc_worker.worker import job_id_for
from msg_adapters import (
    distribution_from_point_cloud, path_from_trajectory, point_cloud_from_distribution,
    pose_sample_from_serialized, pose_stamped_from_position, position_from_pose_stamped,
    trajectory_from_path,
)
from msg_adapters.errors import MessageError
from msg_adapters.json_messages import (
    converged_from_json, drop_reason, person_model_from_json, prediction_info_from_json,
)
from msg_adapters.stamps import MAX_STAMP_NS

DROP_REASONS = ('oversized', 'schema_version', 'unknown_fields', 'invalid_message')
ASSEMBLY_REASONS = {'non_finite', 'duplicate', 'out_of_order', 'incomplete', 'unmatched',
                    'implausible_arm', 'teleport', 'stamp_jump'}
MS = 1_000_000

# --------------------------------------------------------------------------- JSON

NUMBERS = (st.integers(min_value=-2**70, max_value=2**70)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.sampled_from([1e300, -1e300, 2.0**31, 2**53, 0, -1, 1e-320, 10**25]))
JSON_LEAVES = st.none() | st.booleans() | NUMBERS | st.text(max_size=12)
JSON_VALUES = st.recursive(
    JSON_LEAVES, lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=20)


def _paths(data, prefix=()):
    """Every key path of a JSON document (lists by index)."""
    yield prefix
    if isinstance(data, dict):
        for key, value in data.items():
            yield from _paths(value, prefix + (key,))
    elif isinstance(data, list):
        for i, value in enumerate(data[:4]):
            yield from _paths(value, prefix + (i,))


@st.composite
def damaged_json(draw, base):
    """JSON text of ``base`` with a few random changes, or random text, or deep nesting."""
    kind = draw(st.sampled_from(['damaged'] * 6 + ['random', 'bytes', 'deep', 'truncated']))
    if kind == 'random':
        return json.dumps(draw(JSON_VALUES))
    if kind == 'bytes':
        return draw(st.binary(max_size=200))
    if kind == 'deep':
        depth = draw(st.integers(1, 200_000))
        return '[' * depth + ']' * draw(st.sampled_from([depth, 0]))
    data = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(data) if p]
        path = draw(st.sampled_from(paths))
        parent = data
        for key in path[:-1]:
            parent = parent[key]
        action = draw(st.sampled_from(['replace', 'replace', 'delete', 'add']))
        if action == 'replace':
            parent[path[-1]] = draw(JSON_VALUES)
        elif action == 'delete':
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(JSON_VALUES)
        else:
            parent.append(draw(JSON_VALUES))
    text = json.dumps(data, allow_nan=True)
    if kind == 'truncated':
        text = text[:draw(st.integers(0, len(text)))]
    return text


def base_converged():
    """Return a valid converged/1 document (5 samples)."""
    t = [0.0, 0.1, 0.2, 0.3, 0.4]
    rows = [[0.1 * k, -0.2, 1.1] for k in range(5)]
    return {'schema': 'converged/1', 'person_id': 'p01', 'target_id': 2,
            'q_start': [1.5, 0.1, 1.4], 'q_end': [1.5, 0.6, 0.8], 'duration_s': 0.4,
            'samples': {'t': t, 'shoulder': [[0.0, -0.2, 1.4]] * 5,
                        'elbow': [[0.0, -0.2, 1.1]] * 5, 'wrist': rows},
            'n_observations': 3, 'kl_last': 0.01, 'stamp': 1.7e9}


def base_person_model():
    """Return a valid person_model/2 document (one personal point)."""
    population = WeightGpr(optimize=False).fit(
        np.array([[1.5, 0.1, 1.4, 1.5, 0.6, 0.8], [1.9, 0.3, 1.2, 1.7, 0.5, 0.9]]),
        np.array([[0.1, 0.5, 0.2, 0.1, 0.1], [0.05, 0.6, 0.15, 0.1, 0.1]]))
    model = PersonModel.new('p01', population, 0.3, 0.28, stamp=1.0).update(
        [1.5, 0.1, 1.4], [1.5, 0.6, 0.8], [0.1, 0.5, 0.2, 0.1, 0.1], stamp=2.0)
    return model.to_dict()


def base_prediction_info():
    return {'schema': 'prediction_info/1', 'person_id': 'p01', 'movement_id': 4,
            'phase': 0.42, 'target_probabilities': [0.1, 0.9], 'model_version': 3,
            'status': 'predicting', 'stamp': 1.7e9}


def _finite(*arrays):
    for array in arrays:
        assert np.all(np.isfinite(np.asarray(array, dtype=float)))


def _refused(exc):
    assert isinstance(exc, MessageError)
    assert drop_reason(exc) in DROP_REASONS


def check_converged_text(text):
    """converged/1 text: a finite movement the worker can name a job after, or refused."""
    try:
        movement = converged_from_json(text)
    except MessageError as exc:
        _refused(exc)
        return
    _finite(movement.t_s, movement.shoulder_m, movement.elbow_m, movement.wrist_m,
            movement.q_start_rad, movement.q_end_rad, movement.stamp_s, movement.duration_s)
    job_id_for(movement.person_id, movement.target_id, movement.stamp_s, movement.side)


def check_converged_dict(data):
    """Check the converged validator on decoded data: a movement or a ConvergedError."""
    try:
        movement = ConvergedMovement.from_dict(data)
    except ConvergedError:
        return
    _finite(movement.t_s, movement.wrist_m, movement.stamp_s)
    try:
        job_id_for(movement.person_id, movement.target_id, movement.stamp_s, movement.side)
    except IocJobError as exc:  # documented for a job, but no movement should get here
        raise AssertionError(f'a valid movement has no job id: {exc}') from exc


def check_person_model_text(text):
    """person_model/2 text: a model that predicts finite weights, or refused."""
    try:
        model = person_model_from_json(text)
    except MessageError as exc:
        _refused(exc)
        return
    assert 0 <= model.version <= 2**53 - 1 and math.isfinite(model.stamp)
    _finite(model.predict([1.5, 0.1, 1.4], [1.5, 0.6, 0.8]))


def check_person_model_dict(data):
    """Check the person_model validator on decoded data: content or a PersonModelError."""
    try:
        content = person_model_content(data)
    except PersonModelError:
        return
    _finite(content['inputs_rad'], content['outputs'], content['stamp'])
    try:
        PersonModel.from_dict(data)
    except GprFitError:
        pass  # documented: well-formed data can give an ill-conditioned fit


def check_prediction_info_text(text):
    try:
        info = prediction_info_from_json(text)
    except MessageError as exc:
        _refused(exc)
        return
    _finite(info.target_probabilities, info.stamp_s)


# --------------------------------------------------------------------------- messages


def _serialized_pose():
    from rclpy.serialization import serialize_message
    return serialize_message(pose_stamped_from_position(1.7e9, [0.1, -0.2, 1.3], 'world'))


@st.composite
def damaged_bytes(draw, base):
    """Draw ``base`` with bytes overwritten, cut or appended, or random bytes."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=160))
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        action = draw(st.sampled_from(['set', 'set', 'double', 'cut', 'append']))
        if action == 'set' and data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        elif action == 'double' and len(data) >= 8:
            at = draw(st.integers(0, len(data) - 8))
            value = draw(st.floats(allow_nan=True, allow_infinity=True))
            data[at:at + 8] = np.float64(value).tobytes()
        elif action == 'cut':
            del data[draw(st.integers(0, len(data))):]
        else:
            data += draw(st.binary(max_size=16))
    return bytes(data)


def check_serialized_pose(data):
    try:
        stamp_ns, position, frame_id = pose_sample_from_serialized(data)
    except MessageError:
        return
    assert 0 <= stamp_ns <= MAX_STAMP_NS and isinstance(frame_id, str) and frame_id
    _finite(position)


FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@st.composite
def pose_messages(draw):
    from geometry_msgs.msg import PoseStamped
    msg = PoseStamped()
    msg.header.stamp.sec = draw(st.integers(-2**31, 2**31 - 1))
    msg.header.stamp.nanosec = draw(st.integers(0, 2**32 - 1))
    msg.header.frame_id = draw(st.sampled_from(['world', '', ' world', 'a b']) | st.text(
        max_size=8))
    p = msg.pose.position
    p.x, p.y, p.z = (draw(FLOATS) for _ in range(3))
    return msg


def check_pose_message(msg):
    try:
        t_s, position, _ = position_from_pose_stamped(msg)
    except MessageError:
        return
    _finite(t_s, position)


def _valid_distribution(n_steps):
    t = 0.05 * np.arange(1, n_steps + 1)
    means = np.zeros((n_steps, 3, 3)) + [0.1, -0.2, 1.2]
    cov = np.broadcast_to(np.eye(3) * 1e-4, (n_steps, 3, 3, 3)).copy()
    return t, means, cov


@st.composite
def point_clouds(draw):
    """Draw a valid prediction/distribution cloud, with its data or layout damaged."""
    t, means, cov = _valid_distribution(draw(st.integers(1, 4)))
    msg = point_cloud_from_distribution(1.7e9, 'world', t, means, cov)
    action = draw(st.sampled_from(['data', 'data', 'data', 'width', 'row_step',
                                   'point_step', 'height', 'field', 'none']))
    if action == 'data':
        msg.data = draw(damaged_bytes(bytes(msg.data)))
    elif action in ('width', 'row_step', 'point_step', 'height'):
        setattr(msg, action, draw(st.integers(0, 2**32 - 1)))
    elif action == 'field':
        field = msg.fields[draw(st.integers(0, len(msg.fields) - 1))]
        setattr(field, draw(st.sampled_from(['offset', 'count'])), draw(st.integers(0, 2**32 - 1)))
    return msg


def check_point_cloud(msg):
    try:
        stamp_s, _, t_s, means, cov, points = distribution_from_point_cloud(msg)
    except MessageError:
        return
    _finite(stamp_s, t_s, means, cov)
    assert means.shape[0] == t_s.shape[0] == cov.shape[0] and len(points) == means.shape[1]


@st.composite
def paths(draw):
    n = draw(st.integers(1, 4))
    msg = path_from_trajectory(1.7e9, 'world', 0.05 * np.arange(1, n + 1),
                               np.zeros((n, 3)) + [0.1, -0.2, 1.2])
    for pose in msg.poses:
        if draw(st.booleans()):
            pose.header.stamp.sec = draw(st.integers(-2**31, 2**31 - 1))
            pose.header.stamp.nanosec = draw(st.integers(0, 2**32 - 1))
        if draw(st.booleans()):
            pose.pose.position.x = draw(FLOATS)
        if draw(st.integers(0, 4)) == 0:
            pose.header.frame_id = draw(st.text(max_size=6))
    return msg


def check_path(msg):
    try:
        stamp_s, _, t_s, positions = trajectory_from_path(msg)
    except MessageError:
        return
    _finite(stamp_s, t_s, positions)


# --------------------------------------------------------------------------- pose streams

ARM = np.array([[0.0, -0.2, 1.4], [0.0, -0.2, 1.1], [0.28, -0.2, 1.1]])
PERIOD_NS = 10 * MS
STREAM_START_NS = 1_700_000_000 * 10**9


def reach_stream(n_samples):
    """Return a rest, a minimum-jerk reach 0.3 m forward, a rest: (stamps, (n, 3, 3))."""
    t = np.arange(n_samples) * PERIOD_NS
    s = np.clip((t * 1e-9 - 0.3) / 0.8, 0.0, 1.0)
    profile = 10 * s**3 - 15 * s**4 + 6 * s**5
    moved = np.array([0.05, 0.0, 0.0]), np.array([0.18, 0.0, 0.05]), np.array([0.3, 0.05, 0.1])
    positions = ARM[None] + profile[:, None, None] * np.stack(moved)[None]
    return STREAM_START_NS + t, positions


@st.composite
def pose_streams(draw):
    """Per-joint messages (joint, stamp ns, position) of a reach, damaged at random."""
    stamps, positions = reach_stream(draw(st.integers(40, 160)))
    messages = [(joint, int(stamp), frame[k].copy()) for stamp, frame in zip(stamps, positions)
                for k, joint in enumerate(JOINTS)]
    for _ in range(draw(st.integers(0, 8))):
        i = draw(st.integers(0, len(messages) - 1))
        joint, stamp, position = messages[i]
        action = draw(st.sampled_from(['nan', 'inf', 'swap', 'duplicate', 'jump', 'gap',
                                       'stamp', 'huge', 'offset']))
        if action in ('nan', 'inf'):
            position = position.copy()
            position[draw(st.integers(0, 2))] = np.nan if action == 'nan' else -np.inf
            messages[i] = (joint, stamp, position)
        elif action == 'swap' and i + 3 < len(messages):
            k = i + draw(st.integers(1, 3))
            messages[i], messages[k] = messages[k], messages[i]
        elif action == 'duplicate':
            messages.insert(i, messages[i])
        elif action == 'jump':  # the clock jumps and stays (a bag loop, a pause)
            shift = draw(st.sampled_from([-60, -2, 3, 10, 3600])) * 10**9
            messages[i:] = [(j, max(0, s + shift), p) for j, s, p in messages[i:]]
        elif action == 'gap':
            del messages[i:i + draw(st.integers(1, 60))]
        elif action == 'stamp':  # one stray stamp
            messages[i] = (joint, draw(st.sampled_from([0, 2**31 * 10**9 - 1, stamp + 1])),
                           position)
        elif action == 'huge':
            messages[i] = (joint, stamp, position * draw(st.sampled_from([1e6, 1e300])))
        elif action == 'offset':  # this joint stamped on its own
            offset = draw(st.integers(-8, 8)) * MS
            messages = [(j, s + offset if j == joint else s, p) for j, s, p in messages]
    return messages


class NeverSeeds(Executor):
    """An executor whose seeds never arrive: the core predicts unseeded (fast, no OCP)."""

    def submit(self, fn, *args, **kwargs):
        return Future()

    def shutdown(self, wait=True, cancel_futures=False):
        pass


_ARM_PARAMS = arm_params_from_anthropometry(1.75, 75.0, 'M')
MAX_TARGETS = 64


PREDICT_EVERY = 4


def check_pose_stream(messages):
    """Check the node's path: assembler -> core; bounded, finite, every drop counted."""
    assembler = SampleAssembler(expected_lengths_m=_ARM_PARAMS.lengths_m)
    core = PredictorCore('fuzz', 'R', _ARM_PARAMS, PredictorConfig(), executor=NeverSeeds())
    non_finite = 0
    try:
        for n, (joint, stamp, position) in enumerate(messages):
            if not np.all(np.isfinite(position)):
                non_finite += 1
            before = sum(assembler.dropped.values())
            result = assembler.add(joint, stamp, position)
            if result.dropped is not None:
                assert result.dropped in ASSEMBLY_REASONS
                assert sum(assembler.dropped.values()) > before
            if result.reset:
                core.reset('time_backwards')
            for k, sample in enumerate(result.samples):
                _finite(sample.shoulder_m, sample.elbow_m, sample.wrist_m)
                output = core.push_sample(sample.t_s, sample.shoulder_m, sample.elbow_m,
                                          sample.wrist_m, predict=n % PREDICT_EVERY == 0)
                if output is not None:
                    _finite(output.t_s, output.means_m, output.covariances_m2,
                            output.target_probabilities, output.stamp_s)
            assert assembler.n_pending <= 1000 and assembler.n_held <= len(messages)
            assert core.pending_seeds() <= MAX_TARGETS
        assert set(assembler.dropped) <= ASSEMBLY_REASONS
        assert assembler.dropped['non_finite'] == non_finite
        assert core.targets.n_targets <= MAX_TARGETS
        for event in core.pop_events():
            job_id_for(event.person_id, event.target_id, event.stamp_s, event.side)
    finally:
        core.close()


@st.composite
def raw_samples(draw):
    """Draw samples straight to the core (no assembler): NaN, Inf, reorders, duplicates."""
    stamps, positions = reach_stream(draw(st.integers(30, 120)))
    samples = [(s * 1e-9, p) for s, p in zip(stamps, positions)]
    for _ in range(draw(st.integers(0, 8))):
        i = draw(st.integers(0, len(samples) - 1))
        t, p = samples[i]
        action = draw(st.sampled_from(['nan', 'inf', 'back', 'duplicate', 'huge']))
        if action in ('nan', 'inf'):
            p = p.copy()
            p[draw(st.integers(0, 2)), draw(st.integers(0, 2))] = (
                np.nan if action == 'nan' else np.inf)
            samples[i] = (t, p)
        elif action == 'back':
            samples[i] = (t - draw(st.floats(0.001, 100.0)), p)
        elif action == 'duplicate':
            samples.insert(i, samples[i])
        else:
            samples[i] = (t, p * 1e6)
    return samples


def check_raw_samples(samples):
    """Check the core on its own: every non-finite sample counted."""
    core = PredictorCore('fuzz', 'R', _ARM_PARAMS, PredictorConfig(), executor=NeverSeeds())
    try:
        non_finite = 0
        for n, (t, posture) in enumerate(samples):
            non_finite += not np.all(np.isfinite(posture))
            output = core.push_sample(t, posture[0], posture[1], posture[2],
                                      predict=n % PREDICT_EVERY == 0)
            if output is not None:
                _finite(output.t_s, output.means_m, output.covariances_m2,
                        output.target_probabilities)
        assert core.stats.get('dropped_nonfinite', 0) == non_finite
        assert core.targets.n_targets <= MAX_TARGETS
    finally:
        core.close()


# --------------------------------------------------------------------------- the table


def targets():
    """Return {name: (strategy, check)} of every fuzz target."""
    return {
        'converged_json': (damaged_json(base_converged()), check_converged_text),
        'converged_dict': (damaged_json(base_converged()).map(_decode), check_converged_dict),
        'person_model_json': (damaged_json(base_person_model()), check_person_model_text),
        'person_model_dict': (damaged_json(base_person_model()).map(_decode),
                              check_person_model_dict),
        'prediction_info_json': (damaged_json(base_prediction_info()),
                                 check_prediction_info_text),
        'pose_serialized': (damaged_bytes(_serialized_pose()), check_serialized_pose),
        'pose_message': (pose_messages(), check_pose_message),
        'point_cloud': (point_clouds(), check_point_cloud),
        'path': (paths(), check_path),
        'pose_stream': (pose_streams(), check_pose_stream),
        'core_samples': (raw_samples(), check_raw_samples),
    }


def _decode(text):
    """Return decoded JSON for the validators (what the wire check passes on), or the text."""
    try:
        return json.loads(text)
    except (ValueError, RecursionError, TypeError):
        return text
