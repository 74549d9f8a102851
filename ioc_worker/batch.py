"""Batch IOC over observed reaches: a case, one case's run, a result store.

The cases of a dataset come from :mod:`reach_eval.ioc_cases`, the scheduling (a Dask
cluster) from :mod:`reach_tools.batch_ioc`; this module is pure: it runs the IOC of one
case in the calling process and keeps results on disk as one JSON file per case, written
atomically, so that a rerun skips finished cases and a crash loses at most the cases in
flight.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import json
import os
from pathlib import Path
import time
import traceback

import numpy as np

from ioc_worker.arm_model import arm_params_from_anthropometry, ArmParams
from ioc_worker.costs import BASIC_COSTS
from ioc_worker.errors import OcpSolveError
from ioc_worker.ioc import (
    compare_with_single_costs, InverseOptimalControl, IocConfig, observed_reach,
    reach_window, weight_covariance,
)
from reach_common.persistence import atomic_write_json

RESULT_SCHEMA = 'ioc_case/1'


@dataclass(frozen=True)
class IocCase:
    """One observed reach to explain, with everything a worker needs.

    Attributes
    ----------
    case_id : str
        Unique and file-name safe, e.g. ``'ADL003_FR2'`` or ``'ADL003_FR_mean'``.
    subject, side, task : str
    t_s : ndarray, shape (n,)
    shoulder_m, elbow_m, wrist_m : ndarray, shape (n, 3)
        World positions of the whole recording (rest included).
    window : (int, int) or None
        First and last sample of the reach; None: found by
        :func:`ioc_worker.ioc.reach_window` when the case runs (so that a recording
        without a detectable reach fails as a case, not the whole batch).
    arm : dict
        Keyword arguments of :func:`arm_params_from_anthropometry`.
    """

    case_id: str
    subject: str
    side: str
    task: str
    t_s: np.ndarray
    shoulder_m: np.ndarray
    elbow_m: np.ndarray
    wrist_m: np.ndarray
    window: tuple[int, int] | None
    arm: dict

    def params(self) -> ArmParams:
        """Return the arm parameters of this case's person and side."""
        return arm_params_from_anthropometry(**self.arm)


# Per-process IOC solvers, one per arm: building the OCP costs seconds, solving it less.
_SOLVERS: dict[str, InverseOptimalControl] = {}


def case_solver(params: ArmParams, config: IocConfig) -> InverseOptimalControl:
    """Return this process's IOC solver for an arm and settings, built on first use."""
    key = repr((params, config))
    if key not in _SOLVERS:
        _SOLVERS[key] = InverseOptimalControl(params, config)
    return _SOLVERS[key]


def run_case(case: IocCase, config: IocConfig | None = None,
             compare: bool = True) -> dict:
    """Run the IOC of one case in this process and return its JSON-ready result.

    Never raises for a failing case: the result then has ``status = 'failed'`` and the
    error text, so that a batch goes on.
    """
    config = IocConfig(parallel=False) if config is None else config
    started = time.perf_counter()
    base = {'schema': RESULT_SCHEMA, 'case_id': case.case_id, 'subject': case.subject,
            'side': case.side, 'task': case.task, 'worker_pid': os.getpid()}
    try:
        params = case.params()
        solver = case_solver(params, config)
        window = case.window or reach_window(case.t_s, case.wrist_m)
        reach = observed_reach(case.t_s, case.shoulder_m, case.elbow_m, case.wrist_m,
                               case.side, params, window=window)
        result = solver.solve(reach)
        errors = compare_with_single_costs(solver.ocp, reach, result) if compare else {}
        try:
            covariance = weight_covariance(solver.ocp, reach, result)
        except OcpSolveError as err:
            covariance = {'error': str(err)}
    except Exception as err:  # noqa: BLE001 - a failing case is reported, not fatal
        return {**base, 'status': 'failed', 'error': f'{type(err).__name__}: {err}',
                'traceback': traceback.format_exc(limit=5),
                'wall_time_s': time.perf_counter() - started}
    return {
        **base,
        'status': 'ok',
        'alpha': dict(zip(BASIC_COSTS, result.alpha.tolist())),
        'dtw_m': result.dtw_m,
        'averaged_dtw_m': result.averaged_dtw_m,
        'q_start_rad': reach.x_start[:3].tolist(),
        'q_end_rad': reach.x_end[:3].tolist(),
        'duration_s': reach.duration_s,
        'model_residual_m': reach.residual_m,
        'n_ocp': result.n_ocp,
        'ioc_time_s': result.wall_time_s,
        'wall_time_s': time.perf_counter() - started,
        'runs': [{k: (v.tolist() if isinstance(v, np.ndarray) else v)
                  for k, v in asdict(run).items()} for run in result.runs],
        'identifiability': result.identifiability,
        'weight_covariance': covariance,
        'single_cost_comparison': errors,
    }


class CaseStore:
    """One JSON file per finished case under ``directory/cases``, written atomically."""

    def __init__(self, directory: Path | str):
        """Create the store's folder if needed."""
        self.directory = Path(directory) / 'cases'
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, case_id: str) -> Path:
        """Return the result file of a case."""
        return self.directory / f'{case_id}.json'

    def done(self, case_id: str) -> bool:
        """Return whether a successful result of the case is stored (and readable)."""
        result = self.load(case_id)
        return result is not None and result.get('status') == 'ok'

    def load(self, case_id: str) -> dict | None:
        """Return a stored result, or None if there is none or it is unreadable."""
        try:
            data = json.loads(self.path(case_id).read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get('schema') != RESULT_SCHEMA:
            return None
        return data

    def save(self, result: dict) -> Path:
        """Write a result atomically (temp file, fsync, rename, fsync the folder)."""
        path = self.path(result['case_id'])
        atomic_write_json(path, result)
        return path

    def results(self) -> list[dict]:
        """Return every readable stored result, sorted by case id."""
        found = []
        for path in sorted(self.directory.glob('*.json')):
            data = self.load(path.stem)
            if data is not None:
                found.append(data)
        return found


def summary_rows(results: list[dict]) -> list[dict]:
    """Per-case rows and per-subject means of what the batch found."""
    rows = []
    for r in results:
        if r.get('status') != 'ok':
            rows.append({'case': r['case_id'], 'status': 'failed', 'error': r.get('error')})
            continue
        single = r.get('single_cost_comparison', {})
        best_single = min((v['end_effector_m'] for k, v in single.items()
                           if k != 'composite'), default=float('nan'))
        rows.append({
            'case': r['case_id'], 'status': 'ok', 'subject': r['subject'],
            'alpha': [round(r['alpha'][c], 3) for c in BASIC_COSTS],
            'averaged_dtw_cm': 100 * r['averaged_dtw_m'],
            'composite_cm': 100 * single.get('composite', {}).get('end_effector_m',
                                                                  float('nan')),
            'best_single_cm': 100 * best_single,
            'n_ocp': r['n_ocp'], 'ioc_time_s': r['ioc_time_s'],
        })
    return rows
