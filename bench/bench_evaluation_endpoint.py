"""The end-point study: estimators of the end, ours with them, and oracle bounds.

Part 1 (``end``, pure numpy, a second): :func:`reach_eval.endpoint.end_study`: each
trial's final wrist position (k >= 2) predicted from the trials before it by every
estimator of that module, mean distance in cm on the tuning subjects (ADL001-ADL004) and
the held-out ones (ADL005-ADL008), per k on the tuning ones.

Part 2 (``ours``, about 6-15 s per variant on the tuning subjects): the offline protocol
of :mod:`reach_eval.evaluation` (composite seed, 30 % observed, ours only) with
every ``OursConfig.end_estimator`` and a few stds of the pinned end, printed as wrist and
elbow averaged DTW / RMSE on k = 2..5, the wrist per k, and the ratio of the wrist DTW to
the default run in the same process. Two diagnostic bounds, not predictors (they read
what ours may not): ``oracle`` pins the current trial's true final wrist position,
``leave-one-out`` the mean of the sequence's OTHER trials' ends (later trials included),
i.e. the best a perfect estimate of the sequence's mean end could do.

Part 3 (``knobs``): other OursConfig settings, one at a time.

Part 4 (``ridge``, a second): whether the whole prefix predicts the end's offset from the
mean earlier end: ridge regression, pooled over the tuning subjects, on the deviation of
shoulder, elbow and wrist from the earlier trials at 6 times up to the cut, against the
plain mean. Findings: ``docs/tuning/evaluation.md``.

Usage::

    python bench/bench_evaluation_endpoint.py [--parts end,ridge,ours,knobs]
        [--subjects ADL001,ADL002,ADL003,ADL004] [--fraction 0.3]
"""

import argparse
import dataclasses
import time

import numpy as np
from threadpoolctl import threadpool_limits

import reach_eval as ev
from reach_eval.endpoint import end_study
from reach_eval.ue_adl import default_dataset_root

TUNE = ('ADL001', 'ADL002', 'ADL003', 'ADL004')
HELD = ('ADL005', 'ADL006', 'ADL007', 'ADL008')


def part_end(sequences, fraction):
    study = end_study(sequences, fraction, {'tune': TUNE, 'held': HELD})
    print(f'\nEnd-point estimators, wrist, {fraction:g} observed: mean |estimate - true end|, '
          'cm (k = 2..5)')
    print(f'{"estimator":58s} {"tune":>6s} {"held":>6s}   tune k = 2..5')
    for name, row in study.items():
        tune, held = row.get('tune'), row.get('held')
        per_k = ' '.join(f'{v:.2f}' for v in tune['per_k'].values()) if tune else ''
        print(f'{name:58s} {tune["mean_cm"] if tune else float("nan"):6.3f} '
              f'{held["mean_cm"] if held else float("nan"):6.3f}   {per_k}')


def _at(trial, times_s):
    flat = trial.joints_m.reshape(-1, 9)
    return np.stack([np.interp(times_s, trial.t_s, flat[:, j]) for j in range(9)], axis=1)


def part_ridge(sequences, fraction, n_times=6):
    """Ridge regression of the end offset on the whole prefix (pooled over subjects)."""
    rows = {'tune': [], 'held': []}
    for trials in sequences.values():
        for position in range(1, len(trials)):
            current, earlier = trials[position], trials[:position]
            group = 'tune' if current.subject in TUNE else 'held'
            times = np.linspace(0.0, current.t_s[current.cut_index(fraction)], n_times)
            # Deviation of every joint from the earlier trials' mean at the same times.
            deviation = _at(current, times) - np.mean([_at(t, times) for t in earlier], 0)
            ends = np.array([t.joints_m[-1, 2] for t in earlier])
            rows[group].append((deviation.ravel(), current.joints_m[-1, 2] - ends.mean(0)))
    x_tune, y_tune = (np.array(v) for v in zip(*rows['tune']))
    x_held, y_held = (np.array(v) for v in zip(*rows['held']))
    centre, scale = x_tune.mean(0), x_tune.std(0) + 1e-12
    z_tune, z_held = (x_tune - centre) / scale, (x_held - centre) / scale
    print(f'\nRidge regression of the end offset from the mean earlier end on the prefix '
          f'(deviation of shoulder, elbow, wrist from the earlier trials at {n_times} times '
          f'up to the cut, {z_tune.shape[1]} features), fitted on ADL001-ADL004: mean '
          'distance from the true end, cm (tune: leave-one-out)')
    print(f'{"lambda":>8s} {"tune":>6s} {"held":>6s}')
    print(f'{"mean":>8s} {100 * np.linalg.norm(y_tune, axis=1).mean():6.3f} '
          f'{100 * np.linalg.norm(y_held, axis=1).mean():6.3f}')
    for lam in (1.0, 10.0, 100.0, 1000.0, 3000.0):
        loo = []
        for i in range(z_tune.shape[0]):
            keep = np.arange(z_tune.shape[0]) != i
            gram = z_tune[keep].T @ z_tune[keep] + lam * np.eye(z_tune.shape[1])
            weights = np.linalg.solve(gram, z_tune[keep].T @ y_tune[keep])
            loo.append(np.linalg.norm(y_tune[i] - z_tune[i] @ weights))
        gram = z_tune.T @ z_tune + lam * np.eye(z_tune.shape[1])
        weights = np.linalg.solve(gram, z_tune.T @ y_tune)
        held = np.linalg.norm(y_held - z_held @ weights, axis=1).mean()
        print(f'{lam:8g} {100 * np.mean(loo):6.3f} {100 * held:6.3f}')


def run_ours(name, sequences, seed, fraction, ours, end_fn=None, reference=None):
    config = ev.EvaluationConfig(fractions=(fraction,), main_fraction=fraction,
                                 methods=(ev.OURS,), ours=ours)
    start = time.perf_counter()
    result = ev.evaluate(sequences, seed, config, targets=False, end_fn=end_fn)
    elapsed = time.perf_counter() - start
    summary = ev.summarise(result)
    row = summary['pooled_k2plus'][ev.OURS]
    wrist, elbow = row['wrist'], row['elbow']
    per_k = ' '.join(f'{summary["per_k"][ev.OURS][k]["wrist"]["dtw_cm"]:.2f}'
                     for k in sorted(summary['per_k'][ev.OURS]) if k != '1')
    ratio = '' if reference is None else f'x{wrist["dtw_cm"] / reference:.3f}'
    print(f'{name:42s} {wrist["dtw_cm"]:.3f} {wrist["rmse_cm"]:.3f} {elbow["dtw_cm"]:.3f} '
          f'{elbow["rmse_cm"]:.3f} {wrist["coverage"]:.2f}  {per_k}  {ratio:7s} '
          f'({elapsed:.0f} s)', flush=True)
    return wrist['dtw_cm']


def oracle_end(earlier, trial):
    return trial.joints_m[-1, 2]


def leave_one_out_end(sequences):
    def end_fn(earlier, trial):
        others = [t for t in sequences[(trial.subject, trial.side, trial.task)]
                  if t.index != trial.index]
        return np.mean([t.joints_m[-1, 2] for t in others], axis=0)
    return end_fn


def header(subjects, fraction):
    print(f'\nOurs on {",".join(subjects)}, {fraction:g} observed, k = 2..5: wrist DTW, RMSE, '
          'elbow DTW, RMSE (cm), wrist 95 % coverage, wrist DTW per k = 2..5, ratio of the '
          'wrist DTW to the default')


def part_ours(sequences, seed, fraction, subjects):
    header(subjects, fraction)
    base = ev.OursConfig()
    reference = run_ours("default (end: the ProMP's)", sequences, seed, fraction, base)
    for estimator in ('mean', 'ewma', 'last'):
        for std in (0.003, 0.01):
            ours = dataclasses.replace(base, end_estimator=estimator, end_std_m=std)
            run_ours(f'end {estimator} (decay {base.end_decay:g}) std {1000 * std:g} mm'
                     if estimator == 'ewma' else f'end {estimator} std {1000 * std:g} mm',
                     sequences, seed, fraction, ours, reference=reference)
    ours = dataclasses.replace(base, end_estimator='ewma', end_decay=0.5)
    run_ours('end ewma (decay 0.5) std 3 mm', sequences, seed, fraction, ours,
             reference=reference)
    # The best of parts ours and knobs on ADL001-ADL004, together.
    ours = dataclasses.replace(base, end_estimator='ewma', duration_prior_std_s=0.25)
    run_ours('end ewma 0.3 std 3 mm + duration_prior_std_s 0.25', sequences, seed, fraction,
             ours, reference=reference)
    for std in (0.001, 0.003):
        ours = dataclasses.replace(base, end_std_m=std)
        run_ours(f'BOUND oracle end std {1000 * std:g} mm', sequences, seed, fraction, ours,
                 oracle_end, reference)
        run_ours(f'BOUND leave-one-out mean end std {1000 * std:g} mm', sequences, seed,
                 fraction, ours, leave_one_out_end(sequences), reference)


KNOBS = (('kappa_0', (0.03, 0.3)), ('prior_std_m', (0.02, 0.045)),
         ('prior_strength', (0.5, 2.0)), ('prior_length_scale', (0.15, 0.4)),
         ('duration_prior_std_s', (0.1, 0.2, 0.25, 0.35)), ('evidence_weight', (0.3, 0.5)),
         ('mixture', (True,)), ('minimum_jerk_kappa', (0.5, 2.0)))


def part_knobs(sequences, seed, fraction, subjects):
    header(subjects, fraction)
    base = ev.OursConfig()
    reference = run_ours('default', sequences, seed, fraction, base)
    for name, values in KNOBS:
        for value in values:
            run_ours(f'{name} {value}', sequences, seed, fraction,
                     dataclasses.replace(base, **{name: value}), reference=reference)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--parts', default='end,ridge,ours',
                        help='comma-separated: end, ridge, ours, knobs')
    parser.add_argument('--subjects', default=','.join(TUNE),
                        help='subjects of parts ours and knobs (default the tuning ones)')
    parser.add_argument('--fraction', type=float, default=0.3)
    args = parser.parse_args()
    parts = [p for p in args.parts.split(',') if p]
    subjects = [s for s in args.subjects.split(',') if s]
    root = default_dataset_root()
    with threadpool_limits(1):
        everything = ev.load_sequences(root)
        if 'end' in parts:
            part_end(everything, args.fraction)
        if 'ridge' in parts:
            part_ridge(everything, args.fraction)
        chosen = {k: v for k, v in everything.items() if k[0] in subjects}
        seed = ev.CompositeSeed(root)
        if 'ours' in parts:
            part_ours(chosen, seed, args.fraction, subjects)
        if 'knobs' in parts:
            part_knobs(chosen, seed, args.fraction, subjects)


if __name__ == '__main__':
    main()
