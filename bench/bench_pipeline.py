"""Per-sample cost of ``PredictorCore.push_sample`` on the real stream, and its accuracy.

The bundled bag's ``/adl003/right`` stream (ADL003 FR1-5, AR1-5 on one timeline with 2 s
gaps) is fed sample by sample, twice (the second pass is a bag loop: time jumps back, the
learned models are kept). Seeds run synchronously (they are timed separately, see
``bench_seeding.py``; the calls that ran one are listed apart), so the other figures are
those of the per-sample path only. Printed:
median, p99 and max of ``push_sample`` during movements and between movements, per policy
and target evidence, and the wrist RMSE at 30 % of every movement whose target was known;
then the per-sample cost while the background seed thread is busy all the time (it shares
the GIL and the two cores with the per-sample path); last, the cost of single settings
(the minimum-jerk mixture, kappa 1 and 0; the onset window of the target evidence), two
cores fed the same samples interleaved. BLAS runs single-threaded, as in the product
nodes. ``--only-settings`` runs the last comparisons alone.
"""

import argparse
from concurrent.futures import Executor, Future
from pathlib import Path
import threading
import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.config import PredictionConfig, PredictorConfig
from hybrid_predictor.core import PredictorCore
from hybrid_predictor.seeding import CompositeModelSeeder
from hybrid_predictor.segmentation import segment_recording
from hybrid_predictor.targets import TargetConfig
from ioc_worker.arm_model import arm_params_from_anthropometry
from msg_adapters.bag_io import read_pose_bag
from reach_eval.ue_adl import load_subjects

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'ue_adl_adl003_adl008'
NAMESPACE = '/adl003/right'


class InlineExecutor(Executor):
    """Run every task inside ``submit``."""

    def submit(self, fn, /, *args, **kwargs):
        future = Future()
        future.set_result(fn(*args, **kwargs))
        return future


def load_stream():
    topics = [f'{NAMESPACE}/{p}/pose' for p in ('shoulder', 'elbow', 'wrist')]
    streams = read_pose_bag(BAG, topics)
    t = streams[topics[0]].stamps_ns * 1e-9
    return t, np.stack([streams[k].positions_m for k in topics], axis=1)


def summary_ms(values_s):
    values = np.asarray(values_s) * 1e3
    if values.size == 0:
        return 'none'
    return (f'median {np.median(values):6.2f} ms, p99 {np.percentile(values, 99):6.2f} ms, '
            f'max {values.max():6.2f} ms (n = {values.size})')


def rmse_at(outputs, movement, fraction=0.3):
    when = movement.t_onset_s + fraction * movement.duration_s
    chosen = [o for o in outputs
              if movement.t_onset_s <= o.stamp_s <= movement.t_end_s and o.stamp_s >= when]
    if not chosen:
        return float('nan')
    out = chosen[0]
    times = out.stamp_s + out.t_s
    observed = np.stack([np.interp(times, movement.t_s, movement.wrist_m[:, j])
                         for j in range(3)], axis=1)
    return float(np.sqrt(np.mean(np.sum((out.wrist_m - observed) ** 2, axis=1))))


def run(label, config, arm, t, x, movements):
    core = PredictorCore('adl003', 'R', arm, config=config, executor=InlineExecutor())
    for loop in range(2):
        moving, resting, seeding, outputs = [], [], [], []
        for i in range(t.shape[0]):
            was_moving = core.in_movement
            requested = core.stats.get('seeds_requested', 0)
            started = time.perf_counter()
            out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
            elapsed = time.perf_counter() - started
            if core.stats.get('seeds_requested', 0) > requested:
                seeding.append(elapsed)   # the synchronous seed ran inside this call
            else:
                (moving if (out is not None or was_moving) else resting).append(elapsed)
            if out is not None:
                outputs.append(out)
        known = movements[1:5] + movements[6:] if loop == 0 else movements
        errors = np.array([rmse_at(outputs, m) for m in known]) * 100
        print(f'{label}, pass {loop + 1}:')
        print(f'  push_sample during movements: {summary_ms(moving)}')
        print(f'  push_sample between movements: {summary_ms(resting)}')
        print(f'  calls that ran a synchronous seed (background in the node): '
              f'{summary_ms(seeding)}')
        print(f'  wrist RMSE at 30 %, cm: {np.round(errors, 2)} '
              f'(mean {np.nanmean(errors):.2f})')
    print(f'  stats: {core.stats}')


def run_with_busy_seeder(arm, t, x):
    """Per-sample cost while the background thread seeds without pause (GIL sharing)."""
    seeder = CompositeModelSeeder(arm)
    core = PredictorCore('adl003', 'R', arm, seeder=seeder)
    for i in range(t.shape[0]):
        core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
    while core.pending_seeds():
        time.sleep(0.1)
        core.push_sample(t[-1] + 0.01, x[-1, 0], x[-1, 1], x[-1, 2])
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            seeder.seed(x[0, 0], x[0, 1], x[0, 2], x[100, 2], 'R')

    thread = threading.Thread(target=spin)
    thread.start()
    moving, resting = [], []
    for i in range(t.shape[0]):
        started = time.perf_counter()
        out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
        (moving if out is not None else resting).append(time.perf_counter() - started)
    stop.set()
    thread.join()
    core.close()
    print('mixture, phase evidence, second pass while a seed thread runs without pause:')
    print(f'  push_sample during movements: {summary_ms(moving)}')
    print(f'  push_sample between movements: {summary_ms(resting)}')


def feed_interleaved(cores, t, x):
    """Feed the stream twice to every core, sample by sample, rotating who goes first.

    Returns the second pass's per-sample costs (s) and outputs per core, leaving out the
    calls that requested a seed (they run it inline here).
    """
    costs = {name: [] for name in cores}
    outputs = {name: [] for name in cores}
    names = list(cores)
    for loop in range(2):
        for i in range(t.shape[0]):
            shift = i % len(names)   # rotate who goes first (cache, turbo)
            for name in names[shift:] + names[:shift]:
                core = cores[name]
                requested = core.stats.get('seeds_requested', 0)
                started = time.perf_counter()
                out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
                elapsed = time.perf_counter() - started
                if (loop == 1 and out is not None
                        and core.stats.get('seeds_requested', 0) == requested):
                    costs[name].append(elapsed)
                    outputs[name].append(out)
    return costs, outputs


def compare_setting(arm, t, x, name, values, note=''):
    """Cost of one ``prediction.<name>``: two cores (``values``) fed the same samples."""
    cores = {value: PredictorCore('adl003', 'R', arm, executor=InlineExecutor(),
                                  config=PredictorConfig(prediction=PredictionConfig(
                                      **{name: value})))
             for value in values}
    costs, _ = feed_interleaved(cores, t, x)
    new, old = (np.asarray(costs[v]) for v in values)
    print(f'{note or name} (prediction.{name} {values[0]} against {values[1]}, interleaved, '
          'second pass):')
    print(f'  {values[0]}: {summary_ms(new)}')
    print(f'  {values[1]}: {summary_ms(old)}')
    print(f'  ratio: median {np.median(new) / np.median(old):.2f}, p99 '
          f'{np.percentile(new, 99) / np.percentile(old, 99):.2f}')


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--only-settings', action='store_true',
                        help='only the interleaved comparisons of single settings')
    args = parser.parse_args()
    info = load_subjects()['ADL003']
    arm = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                        info.upper_arm_m['R'], info.forearm_m['R'])
    t, x = load_stream()
    movements = segment_recording(t, x[:, 0], x[:, 1], x[:, 2])
    print(f'{NAMESPACE}: {t.shape[0]} samples, {len(movements)} movements')
    with threadpool_limits(1):
        if args.only_settings:
            compare_setting(arm, t, x, 'minimum_jerk_kappa', (1.0, 0.0), 'minimum-jerk mixture')
            compare_setting(arm, t, x, 'target_onset_window_s', (0.05, 0.0),
                            'target evidence conditional on the onset')
            return
        run('mixture, phase evidence (default)', PredictorConfig(), arm, t, x, movements)
        run('most likely, phase evidence',
            PredictorConfig(targets=TargetConfig(policy='most_likely')), arm, t, x, movements)
        run('mixture, TargetPosterior evidence',
            PredictorConfig(prediction=PredictionConfig(target_evidence='posterior')),
            arm, t, x, movements)
        run_with_busy_seeder(arm, t, x)
        compare_setting(arm, t, x, 'minimum_jerk_kappa', (1.0, 0.0), 'minimum-jerk mixture')
        compare_setting(arm, t, x, 'target_onset_window_s', (0.05, 0.0),
                        'target evidence conditional on the onset')


if __name__ == '__main__':
    main()
