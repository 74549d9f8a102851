"""Fuzzing of every decoder, the JSON validators and the pose path (bounded, in CI).

The targets and their properties are :mod:`fuzz_targets` (shared with
``bench/bench_fuzz.py``, the long run). Examples are derandomized, so a run is the same
every time; a failing input found by the long run stays here as an ``@example``.
"""

import json

from fuzz_targets import (
    base_converged, base_person_model, check_converged_dict, check_converged_text,
    check_person_model_dict, check_person_model_text, check_pose_stream,
    check_prediction_info_text, check_raw_samples, MS, reach_stream, targets,
)
from hypothesis import example, given, HealthCheck, settings
import pytest

from hybrid_predictor.assembly import JOINTS

TARGETS = targets()
# Per target; the pose streams run the predictor core and cost more per example.
EXAMPLES = {'pose_stream': 200, 'core_samples': 200}
DEFAULT_EXAMPLES = 300


def fuzz_settings(name):
    return settings(max_examples=EXAMPLES.get(name, DEFAULT_EXAMPLES), deadline=None,
                    derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.parametrize('name', sorted(TARGETS))
def test_fuzz(name):
    strategy, check = TARGETS[name]
    given(strategy)(fuzz_settings(name)(check))()


# Regressions: inputs that once broke a target (the probes' and the fuzzer's).


@given(text=TARGETS['converged_json'][0])
@example(text=json.dumps({**base_converged(), 'stamp': 1e300}))       # OverflowError
@example(text=json.dumps({**base_converged(), 'target_id': 10**30}))
@example(text=json.dumps({**base_converged(), 'person_id': 'p01\n'}))  # a file name
@example(text='[' + '9' * 5000 + ']')                                 # bare ValueError
@example(text='[' * 100_000)                                          # RecursionError
@settings(max_examples=1, deadline=None, database=None)
def test_converged_regressions(text):
    check_converged_text(text)
    check_converged_dict(json.loads(text) if text.startswith('{') else text)


@given(text=TARGETS['person_model_json'][0])
@example(text=json.dumps({**base_person_model(), 'version': 2**60}))
@example(text=json.dumps({**base_person_model(), 'stamp': 1e300}))
@settings(max_examples=1, deadline=None, database=None)
def test_person_model_regressions(text):
    check_person_model_text(text)
    check_person_model_dict(json.loads(text))


@given(text=TARGETS['prediction_info_json'][0])
@example(text=json.dumps({'schema': 'prediction_info/1', 'person_id': 'p', 'movement_id': 1,
                          'phase': 0.5, 'target_probabilities': [1.0], 'model_version': 1,
                          'status': 'predicting\n', 'stamp': 1.0}))
@settings(max_examples=1, deadline=None, database=None)
def test_prediction_info_regressions(text):
    check_prediction_info_text(text)


def _stream(n, stray=None, offsets=None):
    stamps, positions = reach_stream(n)
    offsets = offsets or {}
    messages = [(j, int(s) + offsets.get(j, 0), p[k]) for s, p in zip(stamps, positions)
                for k, j in enumerate(JOINTS)]
    if stray is not None:
        messages[stray[0]] = (messages[stray[0]][0], stray[1], messages[stray[0]][2])
    return messages


@given(messages=TARGETS['pose_stream'][0])
@example(messages=_stream(120, stray=(90, 2**31 * 10**9 - 1)))   # blinded the predictor
@example(messages=_stream(120, stray=(90, 0)))                   # reset the movement
@example(messages=_stream(120, offsets={'shoulder': -6 * MS, 'elbow': -3 * MS}))
@settings(max_examples=1, deadline=None, database=None)
def test_pose_stream_regressions(messages):
    check_pose_stream(messages)


@given(samples=TARGETS['core_samples'][0])
@settings(max_examples=1, deadline=None, database=None)
def test_core_samples_smoke(samples):
    check_raw_samples(samples)
