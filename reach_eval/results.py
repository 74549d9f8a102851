"""The records of the prediction experiment and their pooled figures (Sec. 5.2.2.1).

A record is one prediction: method, subject, side, task, k (the k-th trial of that
person, arm and task), fraction observed and its scores (:func:`reach_eval.scoring.score`).
Pooled figures are means over records of the per-trial values.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
import math
from typing import Any

import numpy as np

from reach_eval.scoring import CALIBRATION_LEVELS
from reach_eval.trials import SCORED_POINTS

OURS = 'ours'
BASELINES = ('constant_velocity', 'minjerk_mean_end', 'template', 'mp_promp',
             'minjerk_true_end', 'minjerk_known_target')
# Baselines that need no earlier trial (they also run at k = 1).
NO_HISTORY = ('constant_velocity', 'minjerk_true_end', 'minjerk_known_target')
METHODS = (OURS,) + BASELINES
# What each method is, for tables a person reads (the records keep the short names).
LABELS = {
    OURS: 'ours (hybrid: ProMP + phase + minimum-jerk completion)',
    'constant_velocity': 'constant velocity up to the true end time',
    'minjerk_mean_end': 'minimum jerk to the mean end of earlier reaches',
    'template': 'mean of earlier reaches, moved onto the cut',
    'mp_promp': 'movement_primitives ProMP of earlier reaches',
    'minjerk_true_end': 'minimum jerk to the true end (oracle)',
    'minjerk_known_target': 'minimum jerk to the known target',
}
SCHEMA = 'reach_evaluation/1'


@dataclass
class EvaluationResult:
    """Everything the experiment measured (JSON-serialisable through :meth:`to_dict`).

    Attributes
    ----------
    records : list of dict
        One per (method, sequence, k, fraction): subject, side, task, k, fraction, method,
        ``dtw_cm`` / ``rmse_cm`` per scored point, ``coverage`` (or None),
        ``predicted_end_s``, ``true_end_s``.
    kl : list of dict
        Per sequence and update i (trial i added): ``KL(new || previous)`` nats.
    targets : list of dict
        Alternating variant: subject, side, task, k, fraction, correct, probability.
    config : dict
    seed : str
        Name of the seed function.

    """

    records: list[dict[str, Any]] = field(default_factory=list)
    kl: list[dict[str, Any]] = field(default_factory=list)
    targets: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    seed: str = ''

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON document (schema ``reach_evaluation/1``)."""
        return {'schema': SCHEMA, 'seed': self.seed, 'config': self.config,
                'scored_points': list(SCORED_POINTS), 'records': self.records,
                'kl': self.kl, 'targets': self.targets, 'summary': summarise(self)}


def subset(result: EvaluationResult, subjects: Iterable[str]) -> EvaluationResult:
    """Return the part of ``result`` that belongs to ``subjects`` (same config and seed)."""
    keep = set(subjects)
    return EvaluationResult(
        records=[r for r in result.records if r['subject'] in keep],
        kl=[r for r in result.kl if r['subject'] in keep],
        targets=[r for r in result.targets if r['subject'] in keep],
        config=result.config, seed=result.seed)


def calibration_curve(records: Sequence[Mapping[str, Any]], method: str = OURS,
                      ks: Iterable[int] = (2, 3, 4, 5), fraction: float = 0.3
                      ) -> dict[str, list[float | None]]:
    """Mean empirical coverage per nominal level (:data:`CALIBRATION_LEVELS`) per point."""
    ks = set(ks)
    rows = [r for r in records if r['method'] == method and r['k'] in ks
            and math.isclose(r['fraction'], fraction) and r.get('calibration')]
    return {point: [_mean(r['calibration'][str(q)][p] for r in rows)
                    for q in CALIBRATION_LEVELS] for p, point in enumerate(SCORED_POINTS)}


def _mean(values: Iterable[float]) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def pooled(records: Sequence[Mapping[str, Any]], method: str, fraction: float,
           ks: Iterable[int]) -> dict[str, Any]:
    """Pooled means over the matching records: per scored point DTW, RMSE, coverage, n.

    ``inside_50`` is the mean fraction of observed points inside the predicted 50 %
    ellipsoids (None without a covariance): 0.5 when calibrated.
    """
    ks = set(ks)
    rows = [r for r in records if r['method'] == method and r['k'] in ks
            and math.isclose(r['fraction'], fraction)]
    out: dict[str, Any] = {'n': len(rows)}
    for p, point in enumerate(SCORED_POINTS):
        out[point] = {
            'dtw_cm': _mean(r['dtw_cm'][p] for r in rows),
            'rmse_cm': _mean(r['rmse_cm'][p] for r in rows),
            'coverage': _mean(r['coverage'][p] if r['coverage'] else None for r in rows),
            'inside_50': _mean(r['calibration']['0.5'][p] if r.get('calibration') else None
                               for r in rows)}
    return out


def summarise(result: EvaluationResult) -> dict[str, Any]:
    """Return the pooled figures: table (k = 2..5), k = 1, per k, curves, targets, KL."""
    cfg = result.config
    main = cfg.get('main_fraction', 0.3)
    methods = [m for m in METHODS if any(r['method'] == m for r in result.records)]
    ks = sorted({r['k'] for r in result.records})
    later = [k for k in ks if k >= 2]
    summary: dict[str, Any] = {
        'main_fraction': main,
        'pooled_k2plus': {m: pooled(result.records, m, main, later) for m in methods},
        'k1': {m: pooled(result.records, m, main, [1]) for m in (OURS,) + NO_HISTORY[1:]
               if m in methods},
        'per_k': {m: {str(k): pooled(result.records, m, main, [k]) for k in ks}
                  for m in methods},
        'per_fraction': {m: {str(f): pooled(result.records, m, f, later)
                             for f in cfg.get('fractions', [main])} for m in methods},
        'calibration': {'levels': list(CALIBRATION_LEVELS),
                        **calibration_curve(result.records, OURS, later, main)},
        'subjects': sorted({r['subject'] for r in result.records}),
    }
    if result.targets:
        summary['target_accuracy'] = {}
        for fraction in sorted({t['fraction'] for t in result.targets}):
            for label, keep in (('k1', lambda k: k == 1), ('k2plus', lambda k: k >= 2)):
                rows = [t for t in result.targets
                        if math.isclose(t['fraction'], fraction) and keep(t['k'])]
                if rows:
                    summary['target_accuracy'].setdefault(label, {})[str(fraction)] = {
                        'accuracy': float(np.mean([t['correct'] for t in rows])),
                        'n': len(rows)}
    if result.kl:
        updates = sorted({r['update'] for r in result.kl})
        summary['kl_per_update'] = {str(u): _mean(r['kl_nats'] for r in result.kl
                                                  if r['update'] == u) for u in updates}
    return summary


def format_table(summary: Mapping[str, Any]) -> str:
    """Format the pooled table (k >= 2, the main fraction) as markdown."""
    lines = [f'Means over the trials with k >= 2 (k: the k-th trial of that subject, arm and '
             f'task), {int(round(100 * summary["main_fraction"]))} % of each reach observed; '
             'errors in cm, smaller is better; cov = fraction of the observed remainder '
             'inside the 95 % ellipsoids, in50 = inside the 50 % ones (- : the method has no '
             'covariance)', '',
             '| method | n | wrist DTW | wrist RMSE | elbow DTW | elbow RMSE | wrist cov | '
             'elbow cov | wrist in50 | elbow in50 |', '|---|---|---|---|---|---|---|---|---|---|']

    def cell(value: float | None, digits: int = 2) -> str:
        return '-' if value is None else f'{value:.{digits}f}'

    for method, row in summary['pooled_k2plus'].items():
        w, e = row['wrist'], row['elbow']
        lines.append(f'| {LABELS[method]} | {row["n"]} | {cell(w["dtw_cm"])} | '
                     f'{cell(w["rmse_cm"])} | {cell(e["dtw_cm"])} | {cell(e["rmse_cm"])} | '
                     f'{cell(w["coverage"])} | {cell(e["coverage"])} | '
                     f'{cell(w.get("inside_50"))} | {cell(e.get("inside_50"))} |')
    if summary.get('k1'):
        lines += ['', 'k = 1 (ours from the seed only; minimum jerk to the true end over the '
                  'true remaining duration, and to the known target over the duration '
                  "model's):", '']
        for method, row in summary['k1'].items():
            w, e = row['wrist'], row['elbow']
            lines.append(f'- {LABELS[method]}: wrist DTW {cell(w["dtw_cm"])}, RMSE '
                         f'{cell(w["rmse_cm"])}; elbow DTW {cell(e["dtw_cm"])}, RMSE '
                         f'{cell(e["rmse_cm"])} (n = {row["n"]})')
    if summary.get('target_accuracy'):
        lines += ['', 'Alternating targets, right target (most likely):', '']
        for label, rows in summary['target_accuracy'].items():
            text = ', '.join(f'{int(round(100 * float(f)))} %: {100 * r["accuracy"]:.1f} % '
                             f'(n = {r["n"]})' for f, r in rows.items())
            lines.append(f'- {"k = 1" if label == "k1" else "k >= 2"}: {text}')
    return '\n'.join(lines)
