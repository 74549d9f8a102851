"""Accuracy of recorded online predictions per reach of a bag (the main job's scoring).

A bag's ``trials.json`` sidecar lists the reaches per person namespace: task (target) and
``k``, the k-th reach of that namespace to that target in recorded order, with the first
and last stamp. Per reach and fraction ``f`` of :data:`FRACTIONS`:

1. the reach window is onset..offset of the observed wrist speed
   (:func:`ioc_worker.ioc.reach_window`, as the offline experiment, paper Sec. 5.2.2.1), the
   cut is sample :meth:`~reach_eval.trials.ReachTrial.cut_index` of the window;
2. the scored prediction is the first recorded one whose header stamp is at or after the
   cut sample's stamp and before the window's last sample; none there: the reach has no
   prediction at ``f``;
3. it is scored against the observed remainder after its stamp
   (:func:`reach_eval.scoring.score`: averaged DTW and time-aligned RMSE of elbow and wrist,
   cm; 95 % ellipsoid coverage);
4. the baseline on the same cut is :data:`BASELINE`, minimum jerk from the state at the cut
   to the mean end point of the earlier reaches of the same namespace and target (so only
   for k >= 2).

Pooled figures are means over reaches per namespace, per target and over all; ``k >= 2``
pools the reaches where both ours and the baseline ran, ``all`` every scored prediction of
ours.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import json
from pathlib import Path
import textwrap
from typing import Any

import numpy as np

from ioc_worker.errors import IocError
from ioc_worker.ioc import reach_window
from reach_eval.baselines import PointPrediction
from reach_eval.errors import EvaluationError
from reach_eval.evaluation import EvaluationConfig, predict_baseline
from reach_eval.recordings import ObservedArm, RecordedPrediction
from reach_eval.scoring import score
from reach_eval.trials import ReachTrial

FRACTIONS = (0.3, 0.5)
BASELINE = 'minjerk_mean_end'
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class TrialTruth:
    """One reach of ``trials.json`` (the ground-truth segmentation of the bag).

    ``k`` is the repetition: the k-th reach of ``namespace`` to target ``task``.
    """

    namespace: str
    subject: str
    side: str
    task: str
    k: int
    name: str
    first_stamp_ns: int
    last_stamp_ns: int


def load_trials(path: Path) -> list[TrialTruth]:
    """Read a ``trials.json`` sidecar (``human_reach_prediction/ue_adl_trials/1``)."""
    try:
        data = json.loads(path.read_text())
        return [TrialTruth(t['namespace'], t['subject'], t['side'], t['task'], int(t['k']),
                           t['name'], int(t['first_stamp_ns']), int(t['last_stamp_ns']))
                for t in data['trials']]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise EvaluationError(f'{path}: expected a trials.json with trials[].namespace, task, '
                              f'k, first_stamp_ns, last_stamp_ns: {err}') from err


def observed_reach(arm: ObservedArm, truth: TrialTruth
                   ) -> tuple[ReachTrial, np.ndarray] | None:
    """Cut a reach's observed samples to its reach window; return it and its stamps (ns).

    None when the listed stretch has fewer than 20 samples or its window fewer than 10.
    """
    keep = (arm.stamps_ns >= truth.first_stamp_ns) & (arm.stamps_ns <= truth.last_stamp_ns)
    stamps, joints = arm.stamps_ns[keep], arm.joints_m[keep]
    if stamps.size < 20:
        return None
    t = (stamps - stamps[0]) / _NS_PER_S
    try:
        first, last = reach_window(t, joints[:, 2])
    except IocError:
        return None
    if last - first < 10:
        return None
    stamps = stamps[first:last + 1]
    trial = ReachTrial(truth.subject, truth.side, truth.task, truth.k,
                       (stamps - stamps[0]) / _NS_PER_S, joints[first:last + 1].copy())
    return trial, stamps


def prediction_at(predictions: Sequence[RecordedPrediction], stamps_ns: Sequence[int],
                  cut_stamp_ns: int, end_stamp_ns: int) -> RecordedPrediction | None:
    """Return the first prediction with ``cut <= stamp < end`` (stamps sorted), else None."""
    i = int(np.searchsorted(np.asarray(stamps_ns), cut_stamp_ns, side='left'))
    if i < len(predictions) and predictions[i].stamp_ns < end_stamp_ns:
        return predictions[i]
    return None


def point_prediction(prediction: RecordedPrediction, onset_ns: int) -> PointPrediction:
    """Convert a recorded prediction to elbow + wrist on the reach's time axis."""
    columns = [prediction.point(1), prediction.point(2)]
    times = (prediction.stamp_ns - onset_ns) / _NS_PER_S + prediction.t_s
    return PointPrediction(times, prediction.means_m[:, columns],
                           prediction.covariances_m2[:, columns])


def _score_entry(result: dict[str, Any]) -> dict[str, float]:
    out = {'elbow_dtw_cm': result['dtw_cm'][0], 'wrist_dtw_cm': result['dtw_cm'][1],
           'elbow_rmse_cm': result['rmse_cm'][0], 'wrist_rmse_cm': result['rmse_cm'][1]}
    if result.get('coverage') is not None:
        out['elbow_coverage'] = result['coverage'][0]
        out['wrist_coverage'] = result['coverage'][1]
    return out


def accuracy(trials: Sequence[TrialTruth], namespaces: Sequence[str],
             arms: Mapping[str, ObservedArm],
             predictions: Mapping[str, Sequence[RecordedPrediction]]) -> dict[str, Any]:
    """Score the predictions (per namespace, sorted by stamp) per reach (module docs).

    Returns
    -------
    dict
        ``trials``: one row per reach (namespace, trial, task, k and per fraction ``'30%'``
        the scores of ``ours`` and :data:`BASELINE`, None where absent); ``pooled``:
        :func:`pool_accuracy` of the rows.

    """
    config = EvaluationConfig()
    reaches: dict[TrialTruth, tuple[ReachTrial, np.ndarray]] = {}
    for truth in trials:
        reach = observed_reach(arms[truth.namespace], truth)
        if reach is not None:
            reaches[truth] = reach
    rows = []
    for truth in trials:
        row: dict[str, Any] = {'namespace': truth.namespace, 'trial': truth.name,
                               'task': truth.task, 'k': truth.k}
        rows.append(row)
        if truth not in reaches:
            row['error'] = 'no reach window'
            continue
        trial, stamps = reaches[truth]
        recorded = predictions.get(truth.namespace, [])
        pred_stamps = [p.stamp_ns for p in recorded]
        earlier = [reaches[t][0] for t in trials
                   if t.namespace == truth.namespace and t.task == truth.task
                   and t.k < truth.k and t in reaches]
        for fraction in FRACTIONS:
            cell: dict[str, Any] = {}
            row[f'{round(fraction * 100)}%'] = cell
            cut = trial.cut_index(fraction)
            found = prediction_at(recorded, pred_stamps, int(stamps[cut]), int(stamps[-2]))
            if found is not None:
                cut_used = int(np.searchsorted(stamps, found.stamp_ns, side='right')) - 1
                cell['delay_after_cut_ms'] = (found.stamp_ns - int(stamps[cut])) / 1e6
                cell['ours'] = _score_entry(score(point_prediction(found, int(stamps[0])),
                                                  trial, cut_used))
            else:
                cut_used = cut
                cell['ours'] = None
            if earlier:
                fraction_used = float(trial.t_s[cut_used] / trial.duration_s)
                try:
                    baseline = predict_baseline(BASELINE, earlier, trial, cut_used,
                                                fraction_used, config)
                    cell[BASELINE] = _score_entry(score(baseline, trial, cut_used))
                except EvaluationError as err:
                    cell[BASELINE] = None
                    cell['baseline_error'] = str(err)
            else:
                cell[BASELINE] = None
    return {'trials': rows, 'pooled': pool_accuracy(rows, namespaces)}


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def pool_accuracy(rows: Sequence[dict[str, Any]],
                  namespaces: Sequence[str]) -> dict[str, Any]:
    """Means over reaches per namespace, per task and pooled, per fraction, both methods."""
    metrics = ('wrist_dtw_cm', 'wrist_rmse_cm', 'elbow_dtw_cm', 'elbow_rmse_cm',
               'wrist_coverage')
    pooled: dict[str, Any] = {}
    tasks = sorted({r['task'] for r in rows})
    scopes = {ns: [r for r in rows if r['namespace'] == ns] for ns in namespaces}
    scopes.update({f'task {t}': [r for r in rows if r['task'] == t] for t in tasks})
    scopes['all'] = list(rows)
    for scope, scoped in scopes.items():
        pooled[scope] = {}
        for fraction in FRACTIONS:
            key = f'{round(fraction * 100)}%'
            cells = [r[key] for r in scoped if key in r]
            both = [c for c in cells if c.get('ours') and c.get(BASELINE)]
            ours_all = [c['ours'] for c in cells if c.get('ours')]
            entry: dict[str, Any] = {
                'trials': len(scoped), 'predicted': len(ours_all), 'k>=2 both': len(both)}
            for m in metrics:
                entry[f'ours_all.{m}'] = _mean([c[m] for c in ours_all if m in c])
                entry[f'ours_k>=2.{m}'] = _mean([c['ours'][m] for c in both if m in c['ours']])
                if m != 'wrist_coverage':
                    entry[f'{BASELINE}_k>=2.{m}'] = _mean([c[BASELINE][m] for c in both])
            pooled[scope][key] = entry
    return pooled


def _cell(value: float | None, digits: int = 2) -> str:
    return '-' if value is None else f'{value:.{digits}f}'


def format_accuracy(result: Mapping[str, Any], scopes: Sequence[str] | None = None
                    ) -> list[str]:
    """Return the accuracy of :func:`accuracy` as markdown lines, terms defined.

    ``scopes`` picks rows of ``result['pooled']`` (default: all of them). Every error of
    ours stands beside the baseline's on the same reaches; a figure that is absent says why.
    """
    pooled = result['pooled']
    lines = [textwrap.fill(
        'A reach is one movement listed in trials.json; k is its repetition, the k-th reach '
        'of that person and arm to that target. At a cut of 30 % the first 30 % of the reach '
        'window (wrist speed onset to offset) was observed; ours is the first prediction '
        'published at or after the cut, the baseline is minimum jerk from the state at the '
        'cut to the mean end of the earlier reaches to the same target, so it needs k >= 2. '
        'Errors against the observed remainder, cm, smaller is better: averaged DTW (shape) '
        'and time-aligned RMSE; each cell is ours / baseline, means over the reaches with '
        'k >= 2 that both predicted. Inside 95 %: fraction of the observed wrist remainder '
        "inside ours' 95 % ellipsoids (the baseline has no covariance).", 99), '',
        '| scope | cut | reaches: listed / predicted / scored with baseline '
        '| wrist DTW | wrist RMSE | elbow DTW | elbow RMSE | wrist inside 95 % |',
        '|---|---|---|---|---|---|---|---|']
    for scope in pooled if scopes is None else scopes:
        for cut, e in pooled[scope].items():
            cells = []
            for metric in ('wrist_dtw_cm', 'wrist_rmse_cm', 'elbow_dtw_cm', 'elbow_rmse_cm'):
                ours, base = e[f'ours_k>=2.{metric}'], e[f'{BASELINE}_k>=2.{metric}']
                cells.append('none: no reach with k >= 2 predicted' if ours is None
                             else f'{ours:.2f} / {base:.2f}')
            lines.append(f'| {scope} | {cut} | {e["trials"]} / {e["predicted"]} / '
                         f'{e["k>=2 both"]} | {" | ".join(cells)} '
                         f'| {_cell(e["ours_k>=2.wrist_coverage"])} |')
    if 'all' in pooled:
        text = '; '.join(f'{cut} {_cell(e["ours_all.wrist_dtw_cm"])} / '
                         f'{_cell(e["ours_all.wrist_rmse_cm"])} cm ({e["predicted"]} reaches)'
                         for cut, e in pooled['all'].items())
        lines += ['', 'Ours on every predicted reach, k = 1 included (no baseline there: it '
                  f'needs an earlier reach), wrist DTW / RMSE: {text}.']
    missing = []
    for row in result['trials']:
        name = f'{row["namespace"]} {row["trial"]} (k = {row["k"]})'
        if 'error' in row:
            missing.append(f'- {name}: no reach window in the observed samples')
            continue
        cuts = [f'{round(f * 100)}%' for f in FRACTIONS]
        unpredicted = [cut for cut in cuts if row[cut]['ours'] is None]
        if unpredicted:
            why = ('a first reach, before the predictor had discovered a target to predict '
                   'towards' if row['k'] == 1 else 'nothing published between the cut and '
                   'the end of the reach')
            missing.append(f'- {name} at {", ".join(unpredicted)}: no prediction of ours ({why})')
        missing += [f'- {name} at {cut}: no baseline ({row[cut]["baseline_error"]})'
                    for cut in cuts if 'baseline_error' in row[cut]]
    if missing:
        lines += ['', 'Absent from the means:', ''] + missing
    return lines
