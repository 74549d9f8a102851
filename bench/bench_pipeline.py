"""Per-sample cost of ``PredictorCore.push_sample`` on the real stream, and its accuracy.

The bundled bag's ``/adl003/right`` stream (ADL003 FR1-5, AR1-5 on one timeline with 2 s
gaps) is fed sample by sample, twice (the second pass is a bag loop: time jumps back, the
learned models are kept). Seeds run synchronously (they are timed separately, see
``bench_seeding.py``; the calls that ran one are listed apart), so the other figures are
those of the per-sample path only. Printed:
median, p99 and max of ``push_sample`` during movements and between movements, per policy
and target evidence, and the wrist RMSE at 30 % of every movement whose target was known;
then the per-sample cost while the background seed thread is busy all the time (it shares
the GIL and the two cores with the per-sample path); last, the hot path against the
general code it replaces (``hybrid_predictor.fast_path``, serialized paths and markers),
interleaved in this process, medians and ratios; and the cost of the minimum-jerk mixture
(two cores, kappa 1 and 0, fed the same samples interleaved). BLAS runs single-threaded, as
in the product nodes.
"""

from concurrent.futures import Executor, Future
from pathlib import Path
import threading
import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.pipeline import PredictionConfig, PredictorConfig, PredictorCore
from hybrid_predictor.seeding import CompositeModelSeeder
from hybrid_predictor.segmentation import segment_recording
from hybrid_predictor.targets import TargetConfig
from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.ue_adl import load_subjects
from msg_adapters.bag_io import read_pose_bag

BAG = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'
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


def compare_minimum_jerk(arm, t, x):
    """Cost of the minimum-jerk mixture: two cores (kappa 1 and 0) fed interleaved."""
    cores = {kappa: PredictorCore('adl003', 'R', arm, executor=InlineExecutor(),
                                  config=PredictorConfig(prediction=PredictionConfig(
                                      minimum_jerk_kappa=kappa)))
             for kappa in (1.0, 0.0)}
    costs = {kappa: [] for kappa in cores}
    for loop in range(2):
        for i in range(t.shape[0]):
            order = list(cores.items()) if i % 2 else list(cores.items())[::-1]
            for kappa, core in order:
                requested = core.stats.get('seeds_requested', 0)
                started = time.perf_counter()
                out = core.push_sample(t[i], x[i, 0], x[i, 1], x[i, 2])
                elapsed = time.perf_counter() - started
                if (loop == 1 and out is not None
                        and core.stats.get('seeds_requested', 0) == requested):
                    costs[kappa].append(elapsed)
    with_mj, without = np.asarray(costs[1.0]), np.asarray(costs[0.0])
    print('minimum-jerk mixture (prediction.minimum_jerk_kappa 1 against 0, interleaved, '
          'second pass):')
    print(f'  kappa 1: {summary_ms(with_mj)}')
    print(f'  kappa 0: {summary_ms(without)}')
    print(f'  ratio: median {np.median(with_mj) / np.median(without):.2f}, p99 '
          f'{np.percentile(with_mj, 99) / np.percentile(without, 99):.2f}')


def compare_hot_path(t, x, movements):
    """Median cost of each hot-path step against the general code, interleaved, ms."""
    from hybrid_predictor.fast_path import (
        FastPhaseEstimator, min_eigenvalue_below, rollout_point_blocks,
    )
    from hybrid_predictor.phase import PhaseEstimator
    from hybrid_predictor.promp import ProMP
    from msg_adapters.conversions import (
        marker_array_from_distribution, path_from_trajectory,
        serialized_marker_array_from_distribution, serialized_path_from_trajectory,
    )

    def demo(m):
        return m.t_s - m.t_onset_s, np.concatenate([m.shoulder_m, m.elbow_m, m.wrist_m], axis=1)

    promp = ProMP.from_seed(demo(movements[0])[1][::4], float(movements[0].duration_s),
                            prior_std_m=0.1, n_basis=10, noise_std_m=0.005)
    for m in movements[1:4]:
        promp = promp.update(*demo(m))
    times, y = demo(movements[4])
    half = times.size // 2
    slow, fast = (cls(promp, 0.0, n_candidates=9) for cls in (PhaseEstimator, FastPhaseEstimator))
    for est in (slow, fast):
        est.add_samples(times[:half], y[:half])
    mean, blocks = promp.rollout(np.linspace(0.3, 1.0, 50), 3)
    means = mean.reshape(50, 3, 3)
    offsets = np.linspace(0.01, 0.7, 50)

    def fresh(est):
        est._cache = None
        return est

    pairs = [
        ('add one sample', lambda: slow.add_samples(times[half:half + 1], y[half:half + 1]),
         lambda: fast.add_sample(times[half], y[half])),
        ('evaluate 9 candidates', lambda: fresh(slow).estimate(), lambda: fresh(fast).estimate()),
        ('MAP conditioned ProMP', lambda: fresh(slow).predict(1),
         lambda: fresh(fast).map_conditioned()),
        ('roll-out, 50 steps', lambda: promp.rollout(np.linspace(0.3, 1.0, 50), 3),
         lambda: rollout_point_blocks(promp, np.linspace(0.3, 1.0, 50))),
        ('PSD check, 150 blocks', lambda: np.min(np.linalg.eigvalsh(blocks)) < -1e-12,
         lambda: min_eigenvalue_below(blocks, 1e-12)),
        ('wrist Path, 50 poses', lambda: path_from_trajectory(1.7e9, 'world', offsets,
                                                              means[:, 2]),
         lambda: serialized_path_from_trajectory(1.7e9, 'world', offsets, means[:, 2])),
        ('MarkerArray', lambda: marker_array_from_distribution(1.7e9, 'world', means, blocks),
         lambda: serialized_marker_array_from_distribution(1.7e9, 'world', means, blocks)),
    ]
    print('hot path against the general code (median of 7 x 20 calls, interleaved):')
    for name, general, hot in pairs:
        costs = {general: [], hot: []}
        for _ in range(7):
            for f in (general, hot):
                started = time.perf_counter()
                for _ in range(20):
                    f()
                costs[f].append((time.perf_counter() - started) / 20 * 1e3)
        a, b = np.median(costs[general]), np.median(costs[hot])
        print(f'  {name:24s} general {a:7.3f} ms, hot path {b:7.3f} ms, ratio {a / b:5.1f}')


def main():
    info = load_subjects()['ADL003']
    arm = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                        info.upper_arm_m['R'], info.forearm_m['R'])
    t, x = load_stream()
    movements = segment_recording(t, x[:, 0], x[:, 1], x[:, 2])
    print(f'{NAMESPACE}: {t.shape[0]} samples, {len(movements)} movements')
    with threadpool_limits(1):
        run('mixture, phase evidence (default)', PredictorConfig(), arm, t, x, movements)
        run('most likely, phase evidence',
            PredictorConfig(targets=TargetConfig(policy='most_likely')), arm, t, x, movements)
        run('mixture, TargetPosterior evidence',
            PredictorConfig(prediction=PredictionConfig(target_evidence='posterior')),
            arm, t, x, movements)
        run_with_busy_seeder(arm, t, x)
        compare_minimum_jerk(arm, t, x)
        compare_hot_path(t, x, movements)


if __name__ == '__main__':
    main()
