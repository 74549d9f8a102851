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
(two cores, kappa 1 and 0, fed the same samples interleaved); and the per-sample cost of
the hot path before the issue-4 work (commit b77a4ef, ``BASE_COMMIT``: 90 x 90 candidate
precisions, explicit inverse, ``polyfit``; its ``pipeline``, ``phase`` and ``fast_path``
modules loaded from git under another package name) against today's, fed the same samples
interleaved in this process: the default (elbow and wrist observed) and with all nine
coordinates observed (the base's model, whose outputs must equal the base's). BLAS runs
single-threaded, as in the product nodes. ``--only-base`` runs that last comparison alone
(about a minute).
"""

import argparse
from concurrent.futures import Executor, Future
import importlib.util
from pathlib import Path
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.pipeline import PredictionConfig, PredictorConfig, PredictorCore
from hybrid_predictor.seeding import CompositeModelSeeder
from hybrid_predictor.segmentation import segment_recording
from hybrid_predictor.targets import TargetConfig
from ioc_worker.arm_model import arm_params_from_anthropometry
from msg_adapters.bag_io import read_pose_bag
from reach_eval.ue_adl import load_subjects

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / 'bags' / 'ue_adl_adl003_adl008'
NAMESPACE = '/adl003/right'
BASE_COMMIT = 'b77a4ef'
BASE_MODULES = ('phase', 'fast_path', 'pipeline')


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


def load_base_pipeline(directory):
    """Import ``BASE_COMMIT``'s pipeline (with its phase and fast_path) as ``base_hp``."""
    package = Path(directory) / 'base_hp'
    package.mkdir()
    (package / '__init__.py').write_text('')
    for name in BASE_MODULES:
        source = subprocess.run(
            ['git', 'show', f'{BASE_COMMIT}:hybrid_predictor/{name}.py'], cwd=ROOT,
            check=True, capture_output=True, text=True).stdout
        for other in BASE_MODULES:
            source = source.replace(f'hybrid_predictor.{other} ', f'base_hp.{other} ')
        (package / f'{name}.py').write_text(source)
    sys.path.insert(0, str(directory))
    spec = importlib.util.find_spec('base_hp.pipeline')
    module = importlib.util.module_from_spec(spec)
    sys.modules['base_hp.pipeline'] = module
    spec.loader.exec_module(module)
    return module


def compare_with_base(arm, t, x):
    """Per-sample cost before (BASE_COMMIT) and now: three cores fed interleaved."""
    with tempfile.TemporaryDirectory() as directory:
        base = load_base_pipeline(directory)
        all_nine = PredictorConfig(prediction=PredictionConfig(
            phase_observed_points=('shoulder', 'elbow', 'wrist')))
        cores = {
            'base': base.PredictorCore('adl003', 'R', arm, executor=InlineExecutor()),
            'now, elbow and wrist observed (default)':
                PredictorCore('adl003', 'R', arm, executor=InlineExecutor()),
            'now, all nine observed': PredictorCore('adl003', 'R', arm, config=all_nine,
                                                    executor=InlineExecutor()),
        }
        costs, outputs = feed_interleaved(cores, t, x)
        names = list(cores)
    print(f'per-sample cost during movements, base ({BASE_COMMIT}) against now, fed '
          f'interleaved, second pass (two targets known):')
    reference = np.asarray(costs['base'])
    for name in names:
        values = np.asarray(costs[name])
        print(f'  {name:40s} {summary_ms(values)}; base / this: median '
              f'{np.median(reference) / np.median(values):.2f}, p99 '
              f'{np.percentile(reference, 99) / np.percentile(values, 99):.2f}')
    same = [max(float(np.max(np.abs(a.means_m - b.means_m))),
                float(np.max(np.abs(a.covariances_m2 - b.covariances_m2))))
            for a, b in zip(outputs['base'], outputs['now, all nine observed'])]
    print(f'  all nine observed against the base: max |difference| of means and '
          f'covariances {max(same):.2e} over {len(same)} outputs')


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
    # Elbow and wrist observed (prediction.phase_observed_points, the pipeline's default).
    dims = list(range(3, 9))
    slow6, fast6 = (cls(promp, 0.0, n_candidates=9, dims=dims, minimum_jerk_kappa=1.0)
                    for cls in (PhaseEstimator, FastPhaseEstimator))
    for est in (slow6, fast6):
        est.add_samples(times[:half], y[:half, dims])
    conditioned, duration = fast6.map_conditioned()
    grid = np.linspace(times[half - 1] + 0.01, duration, 50)
    grid_mean, grid_blocks = rollout_point_blocks(conditioned, grid / duration)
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
        ('evaluate, elbow+wrist', lambda: fresh(slow6).estimate(),
         lambda: fresh(fast6).estimate()),
        ('MAP cond., elbow+wrist', lambda: fresh(slow6).predict(1),
         lambda: fresh(fast6).map_conditioned()),
        ('minimum-jerk completion',
         lambda: slow6.complete_minimum_jerk(grid, grid_mean, grid_blocks, conditioned,
                                             duration),
         lambda: fast6.complete_minimum_jerk(grid, grid_mean, grid_blocks, conditioned,
                                             duration)),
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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--only-base', action='store_true',
                        help='only the comparison with the base commit')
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
        if args.only_base:
            compare_with_base(arm, t, x)
            return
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
        compare_hot_path(t, x, movements)
        compare_with_base(arm, t, x)


if __name__ == '__main__':
    main()
