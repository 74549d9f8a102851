"""One full IOC (three upper-level runs) on real UE-ADL reaches: time per trajectory.

Target: <= 5 s median per trajectory on a 2-core machine. Compares, in the same
process and interleaved case by case (so that the load of a shared machine hits both
alike), the settings before the speed-up (``OLD``) with the current defaults
(``IocConfig()``), each with the three runs one after another (as the worker node and the
batch IOC run them) and in three parallel processes. Prints per case and as medians: wall
time, CPU time of this process (serial only: robust against other load), lower-level
solves, and the differences of the results (alpha*, D of eq. 8, averaged DTW).

Run: ``.venv/bin/python bench/bench_ioc.py [--cases 6] [--no-parallel] [--restart on_bound]``
(``--restart`` sets ``IocConfig.restart`` of the new settings).

Measured 2026-12-13, 6 cases, shared machine (load average 2.6-3.7 from other sessions):
serial median 7.95 -> 6.15 s wall, CPU 7.92 -> 6.14 s (1.29x); parallel 5.60 -> 4.84 s
(1.16x; median of per-case ratios 1.36x); 280 -> 264 solves; alpha* within 0.0008, D
within 1.3e-6 m. Both columns already have the overhead fixes of the same commit (warm
final solves, one process per run: 3 instead of 2 workers measured 4.13 -> 3.43 s); the
code before it took a median 9.02 s CPU serial on 8 cases (8.45 s for ``OLD`` here).
``--restart on_bound`` (8 cases, load ~5): CPU 8.78 -> 4.54 s (1.93x), see
``IocConfig.restart`` for what it changes.
"""

import argparse
import time

import numpy as np

from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.ioc import InverseOptimalControl, IocConfig, observed_reach
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects

CASES = [('ADL001', 'FR', 2), ('ADL003', 'AL', 1), ('ADL005', 'FL', 3),
         ('ADL006', 'AR', 4), ('ADL008', 'FR', 1), ('ADL002', 'AL', 5),
         ('ADL004', 'FR', 3), ('ADL007', 'AL', 2)]
# The defaults before the speed-up: COBYQA down to a radius of 2e-3, every lower-level
# solve at the OCP's tolerance (1e-8), cold single-cost solves for S.
OLD = {'final_radius': 2e-3, 'search_tol': None, 'warm_single_costs': False}


def reaches(params, n_cases):
    # One arm model for all reaches (its lengths draw t_obs and the OCP's t*_alpha alike),
    # so one solver serves the whole run, as in a per-person batch.
    root = default_dataset_root()
    for subject, name, k in CASES[:n_cases]:
        trial = next(t for t in load_person(subject, root)
                     if t.name == f'{name}{k}')
        yield f'{subject} {trial.name}', observed_reach(
            trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m, trial.side, params)


def timed(ioc, reach):
    wall, cpu = time.perf_counter(), time.process_time()
    result = ioc.solve(reach)
    return result, time.perf_counter() - wall, time.process_time() - cpu


def compare(mode, cases, solvers):
    rows = []
    for label, reach in cases:
        row = {}
        for name, ioc in solvers.items():
            row[name] = timed(ioc, reach)
        (old, old_s, old_cpu), (new, new_s, new_cpu) = row['old'], row['new']
        d_alpha = float(np.max(np.abs(new.alpha - old.alpha)))
        rows.append({'old_s': old_s, 'new_s': new_s, 'old_cpu': old_cpu, 'new_cpu': new_cpu,
                     'old_n': old.n_ocp, 'new_n': new.n_ocp, 'd_alpha': d_alpha,
                     'd_dtw': new.dtw_m - old.dtw_m,
                     'd_avg': new.averaged_dtw_m - old.averaged_dtw_m})
        cpu = (f', CPU {old_cpu:5.2f} -> {new_cpu:5.2f} s' if mode == 'serial' else '')
        print(f'{mode:8s} {label}: wall {old_s:5.2f} -> {new_s:5.2f} s{cpu}, OCPs '
              f'{old.n_ocp} -> {new.n_ocp}; D {old.dtw_m:.6f} -> {new.dtw_m:.6f} m, '
              f'averaged DTW {100 * old.averaged_dtw_m:.3f} -> '
              f'{100 * new.averaged_dtw_m:.3f} cm, alpha* '
              + ', '.join(f'{a:.3f}' for a in new.alpha) + f' (max |change| {d_alpha:.4f})',
              flush=True)
    return rows


def summary(mode, rows):
    def med(key):
        return float(np.median([r[key] for r in rows]))

    ratios = [r['old_s'] / r['new_s'] for r in rows]
    print(f'{mode}: median wall per IOC old {med("old_s"):.2f} s, new {med("new_s"):.2f} s '
          f'(ratio of medians {med("old_s") / med("new_s"):.2f}x, median of per-case '
          f'ratios {np.median(ratios):.2f}x); target <= 5 s')
    if mode == 'serial':
        print(f'{mode}: median CPU per IOC old {med("old_cpu"):.2f} s, new '
              f'{med("new_cpu"):.2f} s (ratio {med("old_cpu") / med("new_cpu"):.2f}x)')
    print(f'{mode}: median OCP solves per IOC old {med("old_n"):.0f}, new {med("new_n"):.0f};'
          f' max |alpha* change| {max(r["d_alpha"] for r in rows):.4f}, D change '
          f'{min(r["d_dtw"] for r in rows):+.2e} .. {max(r["d_dtw"] for r in rows):+.2e} m, '
          f'averaged DTW change {1e3 * min(r["d_avg"] for r in rows):+.4f} .. '
          f'{1e3 * max(r["d_avg"] for r in rows):+.4f} mm')


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--cases', type=int, default=6, help=f'reaches (<= {len(CASES)})')
    parser.add_argument('--no-parallel', action='store_true',
                        help='only the serial comparison')
    parser.add_argument('--restart', choices=('converged', 'on_bound'), default=None,
                        help='IocConfig.restart of the new settings (default: its default)')
    args = parser.parse_args()
    new = {} if args.restart is None else {'restart': args.restart}
    info = load_subjects(default_dataset_root())['ADL003']
    params = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                           upper_arm_m=info.upper_arm_m['R'],
                                           forearm_m=info.forearm_m['R'])
    cases = list(reaches(params, args.cases))
    print(f'new settings: {IocConfig(**new)}')
    modes = ('serial',) if args.no_parallel else ('serial', 'parallel')
    results = {}
    for mode in modes:
        parallel = mode == 'parallel'
        solvers = {'old': InverseOptimalControl(params, IocConfig(parallel=parallel, **OLD)),
                   'new': InverseOptimalControl(params, IocConfig(parallel=parallel, **new))}
        try:
            # Warm-up: worker processes start and load the compiled OCP once.
            for ioc in solvers.values():
                ioc.solve(cases[0][1])
            results[mode] = compare(mode, cases, solvers)
        finally:
            for ioc in solvers.values():
                ioc.close()
    for mode, rows in results.items():
        summary(mode, rows)


if __name__ == '__main__':
    main()
