"""The online predictions on the bundled bag stay what they were (a behaviour guard).

Two arms of the bundled real bag (``/adl003/right`` and ``/adl008/left``, a mirrored arm)
are replayed sample by sample through :class:`PredictorCore` with its default config, as
the node runs it, seeds delivered one second of bag time after they were asked for. Every
prediction is compared with the recording in ``test/golden/online_predictions.npz``:
means to 1e-9 m, covariances to 1e-12 m^2 (relative 1e-7), probabilities to 1e-9.

A change that means to change the predictions rewrites the recording on purpose::

    HRP_WRITE_GOLDEN=1 ./run_tests.sh test/test_golden_predictions.py

and says so in its commit.
"""

import os
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from hybrid_predictor.core import PredictorCore
from ioc_worker.arm_model import arm_params_from_anthropometry
from msg_adapters.bag_io import read_pose_bag
from reach_eval.online_replay import BagTimeExecutor

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'ue_adl_adl003_adl008'
GOLDEN = Path(__file__).resolve().parent / 'golden' / 'online_predictions.npz'
NAMESPACES = ('/adl003/right', '/adl008/left')
SEED_DELAY_S = 1.0
MAX_TARGETS = 8
STATUSES = ('predicting', 'predicting_unseeded', 'fallback', 'resting')


def record(namespace):
    """Replay one namespace; return a dict of stacked per-prediction arrays."""
    topics = [f'{namespace}/{p}/pose' for p in ('shoulder', 'elbow', 'wrist')]
    streams = read_pose_bag(BAG, topics)
    stamps_ns = streams[topics[0]].stamps_ns
    joints = np.stack([streams[t].positions_m for t in topics], axis=1)
    side = 'L' if namespace.endswith('left') else 'R'
    executor = BagTimeExecutor(SEED_DELAY_S)
    core = PredictorCore(namespace.strip('/').split('/')[0], side,
                         arm_params_from_anthropometry(1.75, 75.0, 'M'), executor=executor)
    rows = {k: [] for k in ('stamp_s', 'status', 'phase', 'duration_s', 'movement_id',
                            'most_likely', 'probabilities', 'means_m', 'mean_sums_m',
                            'cov_sums_m2', 'cov_last_m2', 't_s')}
    try:
        for stamp, posture in zip(stamps_ns, joints):
            t = int(stamp) * 1e-9
            executor.advance(t)
            out = core.push_sample(t, posture[0], posture[1], posture[2])
            if out is None:
                continue
            steps = np.array([0, out.t_s.size // 2, out.t_s.size - 1])
            upper = np.triu_indices(3)
            probs = np.full(MAX_TARGETS, -1.0)
            probs[:out.target_probabilities.size] = out.target_probabilities
            rows['stamp_s'].append(out.stamp_s)
            rows['status'].append(STATUSES.index(out.status))
            rows['phase'].append(np.nan if out.phase is None else out.phase)
            rows['duration_s'].append(np.nan if out.duration_s is None else out.duration_s)
            rows['movement_id'].append(-1 if out.movement_id is None else out.movement_id)
            rows['most_likely'].append(-1 if out.most_likely_target is None
                                       else out.most_likely_target)
            rows['probabilities'].append(probs)
            rows['means_m'].append(out.means_m[steps])
            rows['mean_sums_m'].append(out.means_m.sum(axis=0))
            cov = out.covariances_m2[..., upper[0], upper[1]]
            rows['cov_sums_m2'].append(cov.sum(axis=0))
            rows['cov_last_m2'].append(cov[-1])
            rows['t_s'].append(out.t_s[[0, -1]])
    finally:
        core.close()
    return {k: np.asarray(v) for k, v in rows.items()}


@pytest.fixture(scope='module')
def recorded():
    with threadpool_limits(1):
        return {ns: record(ns) for ns in NAMESPACES}


def _key(namespace, name):
    return f'{namespace.strip("/").replace("/", "_")}.{name}'


def test_online_predictions_match_the_recording(recorded):
    if os.environ.get('HRP_WRITE_GOLDEN') == '1':
        GOLDEN.parent.mkdir(exist_ok=True)
        arrays = {_key(ns, k): v for ns, rows in recorded.items() for k, v in rows.items()}
        tmp = GOLDEN.with_suffix('.tmp.npz')
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, GOLDEN)
        pytest.skip(f'wrote {GOLDEN.relative_to(ROOT)}')
    golden = np.load(GOLDEN)
    for ns, rows in recorded.items():
        assert rows['stamp_s'].size > 1000, f'{ns}: too few predictions to guard anything'
        np.testing.assert_array_equal(rows['stamp_s'], golden[_key(ns, 'stamp_s')],
                                      err_msg=f'{ns}: predictions at other samples')
        for name in ('status', 'movement_id', 'most_likely'):
            np.testing.assert_array_equal(rows[name], golden[_key(ns, name)],
                                          err_msg=f'{ns}: {name}')
        for name, rtol, atol in (
                ('phase', 0, 1e-9), ('duration_s', 0, 1e-9), ('probabilities', 0, 1e-9),
                ('t_s', 0, 1e-9), ('means_m', 0, 1e-9), ('mean_sums_m', 0, 5e-8),
                ('cov_sums_m2', 1e-7, 1e-12), ('cov_last_m2', 1e-7, 1e-13)):
            np.testing.assert_allclose(rows[name], golden[_key(ns, name)], rtol=rtol,
                                       atol=atol, err_msg=f'{ns}: {name}')
