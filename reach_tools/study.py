"""Console script ``reach_study``: the paper's understanding side, run and reported.

Runs the board experiment (108 synthetic reaches under a planted weight rule, Sec. 5.1)
and the IOC of every dev-subject reach of UE-ADL on a Dask cluster (a local one by
default, ``--scheduler`` for a running one), then the person-GPR update sequences (Fig.
11), and writes the report (``study.md``, ``study.json``, figures) to ``--report``. Each
finished case is stored atomically under ``--out``; a rerun skips it, so an interrupted
study resumes where it stopped. ``--quick`` runs a subset in about a minute (CI).
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import sys
import time

from ioc_worker.batch import CaseStore
from reach_common.persistence import atomic_write_json
from reach_eval.errors import DatasetError
from reach_study import cases as study_cases
from reach_study.analysis import case_rows
from reach_study.gpr_update import GPR_SCHEMA, run_update, training_point
from reach_study.report import analyse, json_ready, write_report


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_study',
        description='Run the board study with a planted weight rule, the IOC of the dev '
                    "subjects' real reaches and the person-GPR updates on a Dask cluster; "
                    'write the report (markdown, PNG, JSON). Resumes from stored cases.')
    parser.add_argument('--out', type=Path, default=Path('out/study'),
                        help='folder of the per-case results (default out/study)')
    parser.add_argument('--report', type=Path, default=None,
                        help='folder of the report (default: OUT/report)')
    parser.add_argument('--quick', action='store_true',
                        help='a subset for CI: 3 targets, 2 subjects, forward task, right '
                             'arm, one IOC run per case')
    parser.add_argument('--dataset-root', type=Path, default=None,
                        help='UE-ADL folder (default: $HRP_UE_ADL_ROOT or '
                             '../shared/datasets/ue_adl)')
    parser.add_argument('--subjects', nargs='+', default=None,
                        help='real subjects (default: the dev subjects ADL001-ADL004)')
    parser.add_argument('--scheduler', default=None,
                        help='address of a running Dask scheduler, e.g. tcp://host:8786 '
                             '(default: start a local cluster)')
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1,
                        help='worker processes of the local cluster (default: all cores)')
    parser.add_argument('--no-codegen', action='store_true',
                        help="use CasADi's virtual machine instead of compiled C code")
    parser.add_argument('--limit', type=int, default=None,
                        help='only the first N board and N real cases (for a quick look)')
    parser.add_argument('--rerun-failed', action='store_true',
                        help='also run cases whose stored result is a failure')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    return parser


def study_client(scheduler: str | None, workers: int):
    """Return a Dask client and the local cluster it started (None with a scheduler)."""
    from dask.distributed import Client, LocalCluster
    if scheduler:
        return Client(scheduler), None
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=':0',
                           env={'OPENBLAS_NUM_THREADS': '1', 'OMP_NUM_THREADS': '1'})
    return Client(cluster), cluster


def _pending(store: CaseStore, items, rerun_failed: bool):
    todo = []
    for case_id, function, args in items:
        stored = store.load(case_id)
        if stored is not None and (stored.get('status') == 'ok' or not rerun_failed):
            continue
        todo.append((case_id, function, args))
    return todo


def run_items(client, items, label: str, progress: bool) -> int:
    """Submit (case id, function, args, store) items, store results as they finish.

    Returns the number of failed items.
    """
    from dask.distributed import as_completed
    from tqdm import tqdm
    if not items:
        return 0
    futures = {}
    for case_id, function, args, store in items:
        future = client.submit(function, *args, key=f'{label}-{case_id}', pure=False)
        futures[future] = store
    failed = 0
    with tqdm(total=len(futures), desc=label, unit='case', disable=not progress,
              file=sys.stderr) as bar:
        for future in as_completed(futures):
            result = future.result()
            futures[future].save(result)
            failed += result.get('status') != 'ok'
            bar.set_postfix_str(f'{result["case_id"]} {result.get("status")}')
            bar.update()
    return failed


class _GroupStore(CaseStore):
    """Results of the GPR update groups, one JSON per group (same atomic store)."""

    def load(self, case_id: str) -> dict | None:
        """Return a stored group result, or None if there is none or it is unreadable."""
        try:
            data = json.loads(self.path(case_id).read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) and data.get('schema') == GPR_SCHEMA else None


def update_items(plan, real_results, real_cases, store: _GroupStore, rerun_failed: bool):
    """Return the GPR update items: one per subject and target with a stored mean case."""
    rows = {r['case_id']: r for r in case_rows(real_results)}
    means = {c.case_id: c for c in real_cases if c.case_id.endswith('_mean')}
    items = []
    for mean_id, case in sorted(means.items()):
        if mean_id not in rows:
            continue
        group = f'{case.subject}_{case.task}{case.side}'
        population = [training_point(rows[m]) for m, other in sorted(means.items())
                      if other.subject != case.subject and m in rows]
        trials = sorted((r for cid, r in rows.items()
                         if cid.startswith(f'{case.subject}_{case.task}{case.side}')
                         and not cid.endswith('_mean')), key=lambda r: r['case_id'])
        if not population or not trials:
            continue
        stored = store.load(group)
        if stored is not None and (stored.get('status') == 'ok' or not rerun_failed):
            continue
        items.append((group, _run_update_item,
                      (group, case, population, [training_point(r) for r in trials],
                       plan.ioc), store))
    return items


def _run_update_item(group, case, population, person, config) -> dict:
    try:
        result = run_update(group, case, population, person, config)
    except Exception as err:  # noqa: BLE001 - a failing group is reported, not fatal
        result = {'schema': GPR_SCHEMA, 'group_id': group, 'status': 'failed',
                  'error': f'{type(err).__name__}: {err}'}
    result['case_id'] = group
    return result


def main(argv: list[str] | None = None) -> int:
    """Run the study and write its report; return 1 if any case failed."""
    parser = build_parser()
    args = parser.parse_args(argv)
    plan = study_cases.study_plan(args.quick, args.subjects, codegen=not args.no_codegen)
    try:
        real_cases = study_cases.real_cases(plan, args.dataset_root)
    except DatasetError as err:
        parser.error(str(err))
    report_dir = args.report or args.out / 'report'
    board_store, real_store = CaseStore(args.out / 'board'), CaseStore(args.out / 'real')
    group_store = _GroupStore(args.out / 'gpr_update')
    if args.limit is not None:
        real_cases = real_cases[:args.limit]
    board = [(cid, study_cases.run_board_item, a)
             for cid, a in study_cases.board_items(plan)[:args.limit]]
    real = [(c.case_id, study_cases.run_real_item, (c, plan.ioc)) for c in real_cases]
    todo = ([(*item, board_store) for item in _pending(board_store, board, args.rerun_failed)]
            + [(*item, real_store) for item in _pending(real_store, real, args.rerun_failed)])
    print(f'{len(board)} board and {len(real)} real cases, {len(todo)} to run', file=sys.stderr)
    started = time.perf_counter()
    failed, workers = 0, 0
    wanted = {cid for cid, _, _ in real}
    client = cluster = None
    try:
        if todo:
            client, cluster = study_client(args.scheduler, args.workers)
            workers = len(client.scheduler_info()['workers'])
            failed += run_items(client, todo, 'IOC', not args.no_progress)
        ioc_done = time.perf_counter()
        real_results = [r for r in real_store.results() if r['case_id'] in wanted]
        groups = update_items(plan, real_results, real_cases, group_store, args.rerun_failed)
        if groups:
            if client is None:
                client, cluster = study_client(args.scheduler, args.workers)
                workers = len(client.scheduler_info()['workers'])
            failed += run_items(client, groups, 'GPR update', not args.no_progress)
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    n_groups = len(groups)
    finished = time.perf_counter()
    board_ids = {cid for cid, _, _ in board}
    board_results = [r for r in board_store.results() if r['case_id'] in board_ids]
    updates = [g for g in (group_store.load(p.stem)
                           for p in sorted(group_store.directory.glob('*.json'))) if g]
    run_ids = {item[0] for item in todo}
    cpu = sum(r.get('cpu_time_s', 0.0) for r in board_results + real_results
              if r['case_id'] in run_ids)
    timing = {'total_s': finished - started, 'ioc_s': ioc_done - started,
              'gpr_update_s': finished - ioc_done, 'n_run': len(todo),
              'n_groups_run': n_groups, 'cpu_s': cpu, 'workers': workers,
              'scheduler': args.scheduler or 'local cluster',
              'speed_up': cpu / (ioc_done - started) if todo else math.nan}
    # The time is the run's that computed the cases; a rerun that only reports keeps it.
    timing_path = args.out / 'timing.json'
    if todo:
        atomic_write_json(timing_path, json_ready(timing))
    elif timing_path.exists():
        timing = {**json.loads(timing_path.read_text()), 'from_earlier_run': True}
    doc, rows = analyse(board_results, real_results, updates, plan.to_dict(), timing)
    paths = write_report(doc, rows, report_dir, updates)
    for line in doc['findings']:
        print(f'- {line}')
    print(f'\nstudy wall time {timing["total_s"]:.0f} s ({len(todo)} IOC cases, '
          f'{n_groups} GPR groups, {workers} workers); report: '
          + ', '.join(str(p) for p in paths))
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main())
