"""Console script ``reach_batch_ioc``: IOC over a dataset of reaches on a Dask cluster.

Every case (a trial, or a person's per-target mean) runs the full bi-level IOC on a Dask
worker; results persist per case as they finish, a rerun skips finished cases, a failing
case is reported and the batch goes on. At the end: summary table, composite vs single-cost
comparison (paper Fig. 6), alpha per subject, and a population GPR (eq. 9) from the results.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys
import time

import numpy as np

from ioc_worker.batch import CaseStore, run_case, summary_rows
from ioc_worker.costs import BASIC_COSTS
from ioc_worker.ioc import IocConfig
from ioc_worker.ocp import OcpConfig
from reach_common.persistence import atomic_write_json
from reach_eval.errors import DatasetError
from reach_eval.ioc_cases import trial_cases


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_batch_ioc',
        description='Run inverse optimal control (paper eq. 2-8) over the UE-ADL reaches on '
                    'a Dask cluster; persist one JSON per case, skip finished cases on a '
                    'rerun, then print a summary and fit a population GPR (eq. 9).')
    parser.add_argument('output', type=Path,
                        help='result folder (cases/<case>.json, summary.json, '
                             'population_model.json)')
    parser.add_argument('--dataset-root', type=Path, default=None,
                        help='UE-ADL folder (default: $HRP_UE_ADL_ROOT or '
                             '../shared/datasets/ue_adl)')
    parser.add_argument('--subjects', nargs='+', default=None,
                        help='subjects to include (default: all)')
    parser.add_argument('--tasks', nargs='+', default=['F', 'A'], choices=['F', 'A'])
    parser.add_argument('--sides', nargs='+', default=['R', 'L'], choices=['R', 'L'])
    parser.add_argument('--per-target-mean', action='store_true',
                        help='one case per subject, side and task: the mean of its trials '
                             '(time-normalised), instead of every trial')
    parser.add_argument('--limit', type=int, default=None,
                        help='only the first N cases (for a quick look)')
    parser.add_argument('--scheduler', default=None,
                        help='address of an existing Dask scheduler (default: start a '
                             'local cluster)')
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                        help='worker processes of the local cluster (default: all cores)')
    parser.add_argument('--n-intervals', type=int, default=50,
                        help='OCP shooting intervals N (default 50)')
    parser.add_argument('--no-codegen', action='store_true',
                        help="use CasADi's virtual machine instead of compiled C code for "
                             'the OCP (about 4x slower; for machines without a compiler)')
    parser.add_argument('--no-compare', action='store_true',
                        help='skip the composite vs single-cost comparison')
    parser.add_argument('--rerun-failed', action='store_true',
                        help='also run cases whose stored result is a failure')
    return parser


def _client(args):
    from dask.distributed import Client, LocalCluster
    if args.scheduler:
        return Client(args.scheduler), None
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                           dashboard_address=':0',
                           env={'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'})
    return Client(cluster), cluster


def fit_population_model(results: list[dict], output: Path) -> str:
    """Fit the population GPR on the successful results and store it; return a summary."""
    from ioc_worker.gpr import posture_inputs, WeightGpr
    ok = [r for r in results if r.get('status') == 'ok']
    if len(ok) < 2:
        return 'population GPR: fewer than 2 results, not fitted'
    x = posture_inputs(np.array([r['q_start_rad'] for r in ok]),
                       np.array([r['q_end_rad'] for r in ok]))
    alpha = np.array([[r['alpha'][c] for c in BASIC_COSTS] for r in ok])
    model = WeightGpr().fit(x, alpha)
    payload = {'schema': 'population_gpr/1', 'n_training': len(ok), 'gpr': model.to_dict()}
    CaseStore(output)  # make sure the folder exists
    atomic_write_json(output / 'population_model.json', payload)
    predicted = model.predict(x)
    mae = float(np.mean(np.abs(predicted - alpha)))
    baseline = float(np.mean(np.abs(alpha.mean(axis=0) - alpha)))
    return (f'population GPR on {len(ok)} results: training mean |error| {mae:.3f} '
            f'(constant mean: {baseline:.3f}); saved {output / "population_model.json"}')


def print_summary(results: list[dict]) -> None:
    """Print the per-case table, Fig. 6 comparison and alpha per subject."""
    rows = summary_rows(results)
    header = f'{"case":<20} {"alpha (" + ", ".join(BASIC_COSTS) + ")":<40} ' \
             f'{"DTW cm":>7} {"best single cm":>14} {"OCPs":>5} {"time s":>7}'
    print(header)
    print('-' * len(header))
    for row in rows:
        if row['status'] != 'ok':
            print(f'{row["case"]:<20} FAILED: {row["error"]}')
            continue
        alpha = ', '.join(f'{a:.2f}' for a in row['alpha'])
        print(f'{row["case"]:<20} {alpha:<40} {row["averaged_dtw_cm"]:>7.2f} '
              f'{row["best_single_cm"]:>14.2f} {row["n_ocp"]:>5} {row["ioc_time_s"]:>7.1f}')
    ok = [r for r in results if r.get('status') == 'ok' and r.get('single_cost_comparison')]
    if ok:
        names = ['composite', *BASIC_COSTS]
        ee = {n: np.mean([100 * r['single_cost_comparison'][n]['end_effector_m'] for r in ok])
              for n in names}
        joint = {n: np.degrees(np.mean([r['single_cost_comparison'][n]['joint_rad']
                                        for r in ok])) for n in names}
        # A tie within 0.01 mm (the composite reduced to one cost) counts as not worse.
        wins = sum(all(r['single_cost_comparison']['composite']['end_effector_m']
                       <= r['single_cost_comparison'][n]['end_effector_m'] + 1e-5
                       for n in BASIC_COSTS) for r in ok)
        print('\nComposite vs single-cost models (paper Fig. 6), mean averaged DTW over '
              f'{len(ok)} cases:')
        for n in names:
            print(f'  {n:<10} end effector {ee[n]:6.2f} cm   joint angles {joint[n]:6.2f} deg')
        print(f'  composite no worse than every single cost (end effector, 0.01 mm) in '
              f'{wins} of {len(ok)} cases')
    by_subject: dict[str, list] = {}
    for r in results:
        if r.get('status') == 'ok':
            by_subject.setdefault(r['subject'], []).append(
                [r['alpha'][c] for c in BASIC_COSTS])
    if by_subject:
        print('\nMean alpha per subject (' + ', '.join(BASIC_COSTS) + '):')
        for subject, alphas in sorted(by_subject.items()):
            mean = np.mean(alphas, axis=0)
            print(f'  {subject}: ' + ', '.join(f'{a:.2f}' for a in mean)
                  + f'  ({len(alphas)} cases)')


def main(argv: list[str] | None = None) -> int:
    """Run the batch; return the process exit code (1 if any case failed)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cases = trial_cases(args.dataset_root, args.subjects, args.tasks, args.sides,
                            per_target_mean=args.per_target_mean)
    except DatasetError as err:
        parser.error(str(err))
    if args.limit is not None:
        cases = cases[:args.limit]
    store = CaseStore(args.output)
    todo = []
    for case in cases:
        stored = store.load(case.case_id)
        if stored is not None and (stored.get('status') == 'ok' or not args.rerun_failed):
            continue
        todo.append(case)
    print(f'{len(cases)} cases, {len(cases) - len(todo)} already done, {len(todo)} to run',
          file=sys.stderr)
    # Dask runs the cases in parallel, so each case's three upper-level runs go serially.
    config = IocConfig(parallel=False, ocp=OcpConfig(n_intervals=args.n_intervals,
                                                     codegen=not args.no_codegen))
    started = time.perf_counter()
    failed = 0
    if todo:
        from dask.distributed import as_completed
        client, cluster = _client(args)
        try:
            futures = [client.submit(run_case, case, config, not args.no_compare,
                                     key=f'ioc-{case.case_id}', pure=False)
                       for case in todo]
            for done, future in enumerate(as_completed(futures), start=1):
                result = future.result()
                store.save(result)
                elapsed = time.perf_counter() - started
                eta = elapsed / done * (len(todo) - done)
                status = 'ok' if result['status'] == 'ok' else 'FAILED'
                failed += result['status'] != 'ok'
                detail = (f'DTW {100 * result["averaged_dtw_m"]:.2f} cm in '
                          f'{result["ioc_time_s"]:.1f} s' if status == 'ok'
                          else result['error'])
                print(f'[{done}/{len(todo)}] {result["case_id"]}: {status} ({detail}); '
                      f'elapsed {elapsed:.0f} s, eta {eta:.0f} s', file=sys.stderr)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    wall = time.perf_counter() - started
    wanted = {case.case_id for case in cases}
    results = [r for r in store.results() if r['case_id'] in wanted]
    print_summary(results)
    print(f'\nbatch wall time {wall:.1f} s for {len(todo)} cases')
    print(fit_population_model(results, args.output))
    atomic_write_json(args.output / 'summary.json',
                      {'schema': 'ioc_batch_summary/1', 'rows': summary_rows(results),
                       'wall_time_s': wall, 'n_run': len(todo)})
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
