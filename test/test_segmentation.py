"""Tests of the online movement segmenter (hybrid_predictor.segmentation).

Real data: the UE-ADL trials (README table of onsets/offsets) and the bundled bag's
timeline. Synthetic: minimum-jerk reaches with a pause, rest with noise and tremor, stream
faults.
"""

import json
from pathlib import Path
import re

import numpy as np
import pytest

from hybrid_predictor.errors import SegmentationError
from hybrid_predictor.segmentation import (
    MovementCancelled, MovementEnded, MovementStarted, OnlineSegmenter, segment_recording,
    SegmentationConfig, SegmenterReset,
)
from msg_adapters.bag_io import read_pose_bag
from reach_eval.ue_adl import default_dataset_root, load_person

RATE_HZ = 100.0
REPO = Path(__file__).resolve().parents[1]
BAG = REPO / 'bags' / 'ue_adl_adl003_adl008'

# Tolerances against the README's offline onset/offset (wrist speed > 0.05 m/s from a
# centred 5-frame moving average, runs >= 10 frames). Both definitions put the speed at the
# window centre and use 0.05 m/s, so they agree to the frame (0.01 s) unless the speed
# hovers within a few mm/s of 0.05 m/s for several frames: then the two filters (moving
# average + difference vs 9-frame least-squares slope) cross at different frames of the
# hover. The worst such case in ADL001/003/007 is ADL001/AR2 (onset 0.06 s early, offset
# 0.19 s late: both speeds stay within 0.045-0.066 m/s over those stretches). With the onset
# detected at 0.05 m/s held 10 ms, a hover that touches 0.05 m/s before the README's crossing
# starts the movement there (ADL001/FR3: 0.05 s early). Hence a loose bound for every trial
# and a tight bound for the bulk (18 of ADL001's 20 trials).
ONSET_TOL_S = 0.07
OFFSET_TOL_S = 0.20
TIGHT_ONSET_TOL_S = 0.02
TIGHT_OFFSET_TOL_S = 0.03
TIGHT_FRACTION = 0.9

_ROW_RE = re.compile(r'^\| (ADL\d{3})/(\w+)\.csv \|.*\| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$',
                     re.M)


@pytest.fixture(scope='module')
def readme_onsets():
    """{(subject, trial name): (onset_s, offset_s)} from the dataset README table."""
    text = (default_dataset_root() / 'README.md').read_text(encoding='utf-8')
    table = {(m[1], m[2]): (float(m[3]), float(m[4])) for m in _ROW_RE.finditer(text)}
    assert len(table) == 160
    return table


def run_online(segmenter, t_s, shoulder, elbow, wrist):
    events = []
    for i in range(len(t_s)):
        events.extend(segmenter.push(t_s[i], shoulder[i], elbow[i], wrist[i]))
    return events


def of_type(events, kind):
    return [e for e in events if isinstance(e, kind)]


@pytest.mark.parametrize('subject', ['ADL001', 'ADL003', 'ADL007'])
def test_real_trials_give_one_movement_at_the_readme_onset_and_offset(subject, readme_onsets):
    onset_errors, offset_errors = [], []
    for trial in load_person(subject):
        events = run_online(OnlineSegmenter(), trial.t_s, trial.shoulder_m, trial.elbow_m,
                            trial.wrist_m)
        ended = of_type(events, MovementEnded)
        started = of_type(events, MovementStarted)
        assert len(ended) == 1, f'{subject}/{trial.name}: {len(ended)} movements'
        assert len(started) == 1 and started[0].t_onset_s == ended[0].t_onset_s
        assert started[0].latency_s > 0.0
        onset_s, offset_s = readme_onsets[(subject, trial.name)]
        onset_errors.append(ended[0].t_onset_s - onset_s)
        offset_errors.append(ended[0].t_end_s - offset_s)
        movement = ended[0].movement
        # The samples span onset to end and the postures are their first and last rows.
        assert movement.t_s[0] == pytest.approx(movement.t_onset_s, abs=0.006)
        assert movement.t_s[-1] == pytest.approx(movement.t_end_s, abs=0.006)
        np.testing.assert_array_equal(movement.end.wrist_m, movement.wrist_m[-1])
        np.testing.assert_array_equal(movement.start.elbow_m, movement.elbow_m[0])
        # Offline helper = the same online logic.
        offline = segment_recording(trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m)
        assert [(m.t_onset_s, m.t_end_s) for m in offline] == [
            (movement.t_onset_s, movement.t_end_s)]
    onset_errors, offset_errors = np.abs(onset_errors), np.abs(offset_errors)
    assert onset_errors.max() <= ONSET_TOL_S
    assert offset_errors.max() <= OFFSET_TOL_S
    assert np.mean(onset_errors <= TIGHT_ONSET_TOL_S) >= TIGHT_FRACTION
    assert np.mean(offset_errors <= TIGHT_OFFSET_TOL_S) >= TIGHT_FRACTION
    # Measured (default config): ADL001 onset |err| max 0.06 s (AR2; FR3 0.05 s), offset max
    # 0.19 s (AR2), all others <= 0.01 s; ADL003 and ADL007: every onset and offset within
    # 0.01 s.


def test_late_small_movement_is_not_merged_and_is_cancelled(readme_onsets):
    # ADL002/FL1: the reach ends at 1.47 s; 1.8 s later a 0.2 s adjustment (peak 0.17 m/s)
    # follows, which the README's offset (3.46 s) includes. Online it is a separate onset,
    # rejected as too short: one movement. The file ends 0.03 s after it, so 1 s of rest
    # (the last sample held) is appended for the segmenter to judge it.
    trial = next(t for t in load_person('ADL002') if t.name == 'FL1')
    n_hold = 100
    t_s = np.concatenate([trial.t_s, trial.t_s[-1] + np.arange(1, n_hold + 1) / RATE_HZ])
    joints = [np.vstack([j, np.tile(j[-1], (n_hold, 1))])
              for j in (trial.shoulder_m, trial.elbow_m, trial.wrist_m)]
    events = run_online(OnlineSegmenter(), t_s, *joints)
    ended = of_type(events, MovementEnded)
    assert len(ended) == 1
    assert ended[0].t_onset_s == pytest.approx(readme_onsets[('ADL002', 'FL1')][0], abs=0.02)
    assert ended[0].t_end_s == pytest.approx(1.47, abs=0.02)
    cancelled = of_type(events, MovementCancelled)
    assert [c.reason for c in cancelled] == ['too_short']
    assert cancelled[0].t_onset_s > 3.0


def test_bag_timeline_one_movement_per_trial_none_in_the_gaps():
    streams = read_pose_bag(BAG)
    sidecar = json.loads((BAG / 'trials.json').read_text(encoding='utf-8'))
    namespaces = sorted({trial['namespace'] for trial in sidecar['trials']})
    assert len(namespaces) == 4
    for namespace in namespaces:
        joints = [streams[f'{namespace}/{joint}/pose']
                  for joint in ('shoulder', 'elbow', 'wrist')]
        np.testing.assert_array_equal(joints[0].stamps_ns, joints[2].stamps_ns)
        t_s = joints[0].stamps_ns * 1e-9
        segmenter = OnlineSegmenter()
        events = run_online(segmenter, t_s, *(j.positions_m for j in joints))
        trials = [t for t in sidecar['trials'] if t['namespace'] == namespace]
        windows = np.array([(t['window_start_ns'] * 1e-9, t['window_end_ns'] * 1e-9)
                            for t in trials])
        ended = of_type(events, MovementEnded)
        inside = [np.flatnonzero((windows[:, 0] <= e.t_onset_s) & (e.t_end_s <= windows[:, 1]))
                  for e in ended]
        assert all(hits.size == 1 for hits in inside), 'a movement outside a trial window'
        assert sorted(int(h[0]) for h in inside) == list(range(len(trials)))
        # Each 2 s gap resets the segmenter; nothing was running at a gap.
        resets = of_type(events, SegmenterReset)
        assert len(resets) == len(trials) - 1
        assert all(r.reason == 'gap' and r.cancelled_onset_s is None for r in resets)


# ---------------------------------------------------------------------- synthetic


def minimum_jerk(phases):
    z = np.clip(phases, 0.0, 1.0)
    return 10 * z ** 3 - 15 * z ** 4 + 6 * z ** 5


SHOULDER = np.array([0.0, -0.2, 0.4])
ELBOW = np.array([0.0, -0.22, 0.12])
WRIST_START = np.array([0.05, -0.22, 0.0])
WRIST_END = np.array([0.35, -0.15, 0.08])


def synthetic_recording(profile, rest_before_s=0.6, rest_after_s=1.5, rng=None, noise_m=0.0):
    """Arm samples at 100 Hz: rest, the wrist following ``profile`` (0 -> 1), rest."""
    n_before = int(round(rest_before_s * RATE_HZ))
    n_after = int(round(rest_after_s * RATE_HZ))
    progress = np.concatenate([np.zeros(n_before), profile, np.ones(n_after)])
    t_s = np.arange(progress.size) / RATE_HZ
    wrist = WRIST_START + np.outer(progress, WRIST_END - WRIST_START)
    elbow = ELBOW + 0.4 * np.outer(progress, WRIST_END - WRIST_START)
    shoulder = np.tile(SHOULDER, (progress.size, 1))
    if rng is not None:
        wrist = wrist + noise_m * rng.normal(size=wrist.shape)
    return t_s, shoulder, elbow, wrist, n_before / RATE_HZ


def reach_profile(duration_s=1.0):
    n = int(round(duration_s * RATE_HZ))
    return minimum_jerk(np.arange(n + 1) / n)


def paused_profile(pause_s):
    """Two half reaches of 0.5 s with a full stop of ``pause_s`` between them."""
    half = 0.5 * minimum_jerk(np.arange(51) / 50)
    hold = np.full(int(round(pause_s * RATE_HZ)), 0.5)
    return np.concatenate([half, hold, 0.5 + half[1:]])


def test_synthetic_reach_onset_end_and_latency():
    t_s, shoulder, elbow, wrist, t_start = synthetic_recording(reach_profile(1.0))
    events = run_online(OnlineSegmenter(), t_s, shoulder, elbow, wrist)
    started, ended = of_type(events, MovementStarted), of_type(events, MovementEnded)
    assert len(started) == 1 and len(ended) == 1
    # True crossings of 0.05 m/s: minimum jerk over 0.31 m in 1 s is faster than that for
    # phases 0.076..0.924.
    assert ended[0].t_onset_s == pytest.approx(t_start + 0.076, abs=0.02)
    assert ended[0].t_end_s == pytest.approx(t_start + 0.924, abs=0.02)
    # Detection waits for 0.05 m/s held 0.01 s plus half the filter window (0.04 s).
    assert started[0].latency_s == pytest.approx(0.05, abs=0.011)
    # The event carries the backlog from onset to detection.
    backlog = started[0]
    assert backlog.t_s[0] == pytest.approx(backlog.t_onset_s, abs=0.006)
    assert backlog.t_s[-1] == backlog.t_detected_s
    np.testing.assert_array_equal(backlog.wrist_m[0], backlog.start.wrist_m)
    i = int(np.flatnonzero(t_s == backlog.t_detected_s)[0])
    np.testing.assert_array_equal(backlog.wrist_m[-1], wrist[i])
    assert backlog.elbow_m.shape == backlog.shoulder_m.shape == (backlog.t_s.size, 3)
    assert started[0].t_detected_s - t_start < 0.25
    movement = ended[0].movement
    assert np.linalg.norm(movement.end.wrist_m - WRIST_END) < 0.005
    assert movement.positions().shape == (movement.n_samples, 6)
    assert movement.peak_speed_mps == pytest.approx(1.875 * np.linalg.norm(
        WRIST_END - WRIST_START), rel=0.03)


def test_pause_of_150_ms_mid_reach_does_not_split_the_movement():
    t_s, shoulder, elbow, wrist, t_start = synthetic_recording(paused_profile(0.15))
    events = run_online(OnlineSegmenter(), t_s, shoulder, elbow, wrist)
    ended = of_type(events, MovementEnded)
    assert len(ended) == 1
    assert of_type(events, MovementCancelled) == []
    assert ended[0].movement.duration_s > 1.0
    assert np.linalg.norm(ended[0].end.wrist_m - WRIST_END) < 0.005
    # The merge is the pause rule at work: a dwell shorter than the pause splits it.
    short_dwell = SegmentationConfig(end_dwell_s=0.1)
    assert len(segment_recording(t_s, shoulder, elbow, wrist, short_dwell)) == 2


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_noise_and_tremor_at_rest_trigger_no_movement(seed):
    rng = np.random.default_rng(seed)
    n = int(30.0 * RATE_HZ)
    t_s = np.arange(n) / RATE_HZ
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    tremor = 0.002 * np.sin(2.0 * np.pi * 4.0 * t_s + rng.uniform(0, 2 * np.pi))
    wrist = WRIST_START + np.outer(tremor, direction) + 0.001 * rng.normal(size=(n, 3))
    elbow = ELBOW + 0.001 * rng.normal(size=(n, 3))
    shoulder = SHOULDER + 0.001 * rng.normal(size=(n, 3))
    segmenter = OnlineSegmenter()
    events = run_online(segmenter, t_s, shoulder, elbow, wrist)
    assert events == []
    # And a reach in the same noise is still found.
    t_r, s_r, e_r, w_r, _ = synthetic_recording(reach_profile(), rng=rng, noise_m=0.001)
    assert len(segment_recording(t_r, s_r, e_r, w_r)) == 1


def test_time_jump_backwards_resets_and_drops_the_running_movement():
    t_s, shoulder, elbow, wrist, t_start = synthetic_recording(reach_profile())
    segmenter = OnlineSegmenter()
    middle = int((t_start + 0.5) * RATE_HZ)
    events = run_online(segmenter, t_s[:middle], shoulder, elbow, wrist)
    assert len(of_type(events, MovementStarted)) == 1 and segmenter.in_movement
    # The stream restarts from zero (e.g. a bag looped): reset, then a clean full reach.
    events = run_online(segmenter, t_s, shoulder, elbow, wrist)
    assert isinstance(events[0], SegmenterReset)
    assert events[0].reason == 'time_backwards'
    assert events[0].cancelled_onset_s == pytest.approx(t_start + 0.076, abs=0.02)
    assert len(of_type(events, MovementEnded)) == 1
    assert segmenter.n_resets == 1


def test_gap_resets_and_missing_or_duplicate_samples_are_skipped():
    t_s, shoulder, elbow, wrist, t_start = synthetic_recording(reach_profile())
    segmenter = OnlineSegmenter()
    middle = int((t_start + 0.5) * RATE_HZ)
    events = run_online(segmenter, t_s[:middle], shoulder, elbow, wrist)
    assert segmenter.in_movement
    gap = segmenter.push(t_s[middle] + 0.5, shoulder[middle], elbow[middle], wrist[middle])
    assert len(gap) == 1 and gap[0].reason == 'gap' and gap[0].cancelled_onset_s is not None
    assert not segmenter.in_movement
    # NaN rows (missing markers) and repeated stamps neither reset nor count as samples.
    segmenter = OnlineSegmenter()
    wrist_nan = wrist.copy()
    wrist_nan[middle:middle + 5] = np.nan
    events = []
    for i in range(t_s.size):
        events += segmenter.push(t_s[i], shoulder[i], elbow[i], wrist_nan[i])
        events += segmenter.push(t_s[i], shoulder[i], elbow[i], wrist_nan[i] + 0.1)
    assert of_type(events, SegmenterReset) == []
    assert len(of_type(events, MovementEnded)) == 1
    # A 5-sample hole (0.06 s between valid samples) is below max_gap_s = 0.1 s.
    wrist_nan[middle:middle + 12] = np.nan
    events = run_online(OnlineSegmenter(), t_s, shoulder, elbow, wrist_nan)
    assert [e.reason for e in of_type(events, SegmenterReset)] == ['gap']


def test_too_long_movement_is_cancelled_then_waits_for_rest():
    # Slow sweeping motion of 6 s, then rest, then a normal reach.
    sweep = 0.5 - 0.5 * np.cos(np.linspace(0.0, 4.0 * np.pi, 600))
    profile = np.concatenate([sweep, np.zeros(100), reach_profile()])
    t_s, shoulder, elbow, wrist, _ = synthetic_recording(profile)
    config = SegmentationConfig(max_duration_s=3.0)
    events = run_online(OnlineSegmenter(config), t_s, shoulder, elbow, wrist)
    cancelled = of_type(events, MovementCancelled)
    assert [c.reason for c in cancelled] == ['too_long']
    assert len(of_type(events, MovementEnded)) == 1
    assert len(of_type(events, MovementStarted)) == 2


def test_small_bump_is_cancelled_and_target_assigner_is_called():
    # A 4 cm, 0.6 s movement: above the onset speed for 0.36 s but below min_displacement_m.
    t_s, shoulder, elbow, wrist, _ = synthetic_recording(0.13 * reach_profile(0.6))
    events = run_online(OnlineSegmenter(), t_s, shoulder, elbow, wrist)
    assert [c.reason for c in of_type(events, MovementCancelled)] == ['too_small']
    seen = []

    def assign(end_wrist_m):
        seen.append(end_wrist_m)
        return 7

    t_s, shoulder, elbow, wrist, _ = synthetic_recording(reach_profile())
    movements = segment_recording(t_s, shoulder, elbow, wrist, assign_target=assign)
    assert [m.target_id for m in movements] == [7]
    np.testing.assert_allclose(seen[0], WRIST_END, atol=0.005)


def test_epoch_stamps_and_stream_starting_in_motion():
    # Stamps since 1970 (as in a bag) and no rest before the movement.
    t_s, shoulder, elbow, wrist, _ = synthetic_recording(reach_profile(), rest_before_s=0.0)
    movements = segment_recording(t_s + 1.6e9, shoulder, elbow, wrist)
    assert len(movements) == 1
    # The speed needs a full filter window: the onset is its first effective time.
    assert movements[0].t_onset_s == pytest.approx(1.6e9 + 0.08, abs=0.011)


@pytest.mark.parametrize('field, value', [
    ('filter_window', 2), ('onset_speed_mps', 0.0), ('end_speed_mps', 0.2),
    ('backdate_speed_mps', 0.5), ('max_duration_s', 0.2), ('max_gap_s', float('nan')),
    ('speed_smoothing_tau_s', -1.0), ('end_dwell_s', True),
])
def test_config_validation_states_expected_and_actual(field, value):
    with pytest.raises(SegmentationError, match=f'segmentation.{field}: expected'):
        SegmentationConfig(**{field: value})
    assert issubclass(SegmentationError, ValueError)


def test_bad_inputs_raise():
    segmenter = OnlineSegmenter()
    with pytest.raises(SegmentationError, match=r'expected a position of shape \(3,\)'):
        segmenter.push(0.0, [0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(SegmentationError, match='finite stamp'):
        segmenter.push(float('inf'), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(SegmentationError, match=r'expected shape \(4, 3\)'):
        segment_recording(np.arange(4.0), np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((3, 3)))


def test_speed_smoothing_option_still_segments():
    t_s, shoulder, elbow, wrist, t_start = synthetic_recording(reach_profile())
    config = SegmentationConfig(speed_smoothing_tau_s=0.02)
    movements = segment_recording(t_s, shoulder, elbow, wrist, config)
    assert len(movements) == 1
    # The smoother's delay (about tau) is not compensated.
    assert movements[0].t_onset_s - (t_start + 0.076) == pytest.approx(0.02, abs=0.02)
