"""The end-to-end main job on a real excerpt: nodes, recorder and replay as processes.

``reach_pipeline`` on the bundled bag, ADL008's right arm only, up to the end of its second
trial (about 8.5 s of bag time at rate 1), played twice (``--loops 2``): the summary has
finite accuracy and latency figures of the second loop, every recorded prediction is
assigned to its loop, the recorded bag reads back with rosbags and with the MCAP
library's ROS 2 decoder, and the Rerun file holds the last loop's predictions.
"""

import json
import math
import os
from pathlib import Path
import subprocess
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rosbags.rosbag2 import Reader

from reach_tools.rerun_view import rrd_entity_rows

BAG = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
NAMESPACE = '/adl008/right'
NS = 1_000_000_000


def run_job(*args, timeout=150):
    return subprocess.run([sys.executable, '-m', 'reach_tools.pipeline_job', *args],
                          env=dict(os.environ), capture_output=True, text=True,
                          timeout=timeout)


def finite(value):
    return isinstance(value, (int, float)) and math.isfinite(value)


@pytest.fixture(scope='module')
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp('pipeline') / 'out'
    result = run_job(str(BAG), '--out', str(out), '--namespaces', NAMESPACE,
                     '--max-trials', '2', '--loops', '2', '--ioc-wait-s', '0',
                     '--progress-interval-s', '2')
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return out, result.stdout


def test_summary_has_finite_accuracy_and_latency(job):
    out, stdout = job
    for step in range(1, 7):
        assert f'step {step}/6' in stdout
    assert 'replay: done' in stdout and '## Accuracy' in stdout
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['schema'] == 'reach_pipeline/1'
    assert summary['exit_codes'] == {'reach_bringup': 0, 'reach_record': 0}
    assert summary['tail']['predictors_idle'] is True
    assert [t['trial'] for t in summary['accuracy']['trials']] == ['FR1', 'FR2']
    assert summary['loops_played'] == 2
    per_loop = [loop[NAMESPACE] for loop in summary['predictions_per_loop']]
    assert min(per_loop) > 30
    pooled = summary['accuracy']['pooled']['all']['30%']
    # the second loop: the target is known from the first, so FR1 is predicted too
    # (no baseline at k = 1)
    assert pooled['predicted'] == 2 and pooled['k>=2 both'] == 1
    # the first loop: FR1 is the arm's first movement, no target known yet. The new-target
    # component predicts it when the replay's first samples reach the node before the reach
    # starts; when discovery is slow (a loaded machine) the stream starts mid-reach and FR1
    # is lost. FR2 is always predicted.
    assert summary['accuracy_first_loop']['all']['30%']['predicted'] in (1, 2)
    for key in ('ours_k>=2.wrist_dtw_cm', 'ours_k>=2.wrist_rmse_cm',
                'minjerk_mean_end_k>=2.wrist_dtw_cm', 'ours_k>=2.elbow_dtw_cm'):
        assert finite(pooled[key]) and 0.0 < pooled[key] < 10.0, key
    fr2 = summary['accuracy']['trials'][1]['30%']
    # the node predicts on the newest of the poses queued behind a slow step (coalescing),
    # so the first prediction at or after the cut may come a few samples later
    assert 0.0 <= fr2['delay_after_cut_ms'] < 250.0
    latency = summary['latency']['per_namespace'][NAMESPACE]
    assert latency['predictions_recorded'] == latency['predictions_node'] == sum(per_loop)
    assert latency['end_to_end']['n'] == latency['predictions_recorded']
    assert latency['end_to_end_unmatched'] == 0
    assert 0.0 < latency['end_to_end']['p50_ms'] <= latency['end_to_end']['p99_ms'] < 1000.0
    assert finite(latency['node_p50_ms']) and finite(latency['node_p99_ms'])
    assert latency['dropped'] == {}
    assert summary['model_round_trip']['converged_messages'] == 0
    assert (out / 'summary.md').read_text().startswith('# reach_pipeline summary')


def test_recorded_bag_reads_back_with_rosbags_and_mcap(job):
    out, _ = job
    summary = json.loads((out / 'summary.json').read_text())
    n_predictions = summary['latency']['per_namespace'][NAMESPACE]['predictions_recorded']
    with Reader(out / 'predictions') as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts[f'{NAMESPACE}/prediction/distribution'] == n_predictions
    assert counts[f'{NAMESPACE}/prediction/info'] == n_predictions
    assert counts['/clock'] == summary['replay']['clock_messages'] > 1000
    assert counts['/diagnostics'] > 10
    files = sorted((out / 'predictions').glob('*.mcap'))
    assert len(files) == 1
    decoded = {}
    with files[0].open('rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, _, ros_msg in reader.iter_decoded_messages(
                topics=[f'{NAMESPACE}/prediction/distribution', '/clock']):
            decoded[channel.topic] = decoded.get(channel.topic, 0) + 1
            if channel.topic.endswith('distribution'):
                assert ros_msg.header.frame_id == 'world' and ros_msg.width > 0
    assert decoded == {f'{NAMESPACE}/prediction/distribution': n_predictions,
                       '/clock': counts['/clock']}


def test_rrd_holds_observations_and_predictions(job):
    out, _ = job
    summary = json.loads((out / 'summary.json').read_text())
    n_last_loop = summary['predictions_per_loop'][-1][NAMESPACE]
    rows = rrd_entity_rows(out / 'pipeline.rrd')
    assert rows['adl008/right/prediction/wrist_mean'] == n_last_loop
    assert rows['adl008/right/prediction/ellipsoids'] == n_last_loop
    # one /clock per replayed stamp and loop, and every sample has all three joints
    assert 2 * rows['adl008/right/observed/arm'] == summary['replay']['clock_messages']
    assert not any(k.startswith('adl003') for k in rows)


def test_clear_errors_before_anything_starts(tmp_path, capsys):
    from reach_tools.pipeline_job import main

    assert main([str(tmp_path / 'no_bag'), '--out', str(tmp_path / 'out')]) == 2
    assert 'not found' in capsys.readouterr().err
    assert main([str(BAG), '--out', str(tmp_path / 'out'), '--namespaces', '/nobody']) == 2
    assert '/nobody not in the bag' in capsys.readouterr().err
    assert main([str(BAG), '--out', str(tmp_path / 'out'), '--loops', '0']) == 2
    assert '--loops' in capsys.readouterr().err
    assert not (tmp_path / 'out').exists()


def test_loop_clock_assigns_a_late_prediction_to_its_own_loop():
    from reach_tools.pipeline_job import LoopClock

    stamps = np.arange(10) * 10_000_000 + 1_000 * NS
    values = np.r_[stamps, stamps]
    recv = np.arange(20) * 10_000_000 + 5 * NS    # loop 2 starts 100 ms after loop 1
    clock = LoopClock(values, recv)
    assert len(clock.loops) == 2
    assert clock.match(int(stamps[5]) + 40, int(recv[5]) + 3_000_000) == (0, int(recv[5]))
    assert clock.match(int(stamps[5]), int(recv[15]) + 1) == (1, int(recv[15]))
    # the end of loop 1, received (late) while loop 2 plays its first stamps
    assert clock.match(int(stamps[9]), int(recv[12])) == (0, int(recv[9]))
    assert clock.match(int(stamps[5]) + 5_000_000, int(recv[19])) is None
    assert clock.match(int(stamps[0]), int(recv[0]) - 1) is None
