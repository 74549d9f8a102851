"""Open-world online evaluation: each dev subject replayed live through the predictor core.

What a new user meets: one person's arm, the reaches of both tasks in the alternating order
F1, A1, F2, A2, ... on one continuous stream (2 s without samples between trials, as in the
bundled bag), no targets given, a fresh :class:`PredictorCore` per subject and arm, and
composite-model seeds that arrive ``seed_delay_s`` of stream time after they are asked for
(as the node's seed process delivers them).

Scoring is what a planner would hold at the cut: at a fraction ``f`` of a trial's reach
window (onset..offset of :func:`ioc_worker.ioc.reach_window`), the latest prediction
whose stamp is at or before the stamp of the last observed sample and not before the
trial's first sample; none is a failure, counted. Each held prediction is scored on the
rest of the reach (elbow and wrist averaged DTW and time-aligned RMSE, 95 % coverage) with
:func:`reach_eval.evaluation.score`, and its most likely target is wrong when that
target lies more than ``wrong_target_m`` from the trial's end wrist position (when the
new-target component outweighs every known target, its predicted end is the target).

Baselines on the same cut, each told the true onset:

- ``minjerk_online``: minimum jerk from the state at the cut to the mean end of the
  cluster of earlier end points (of this subject and arm, any task) whose direction from
  the wrist best matches the wrist's velocity, over that cluster's mean duration; no
  earlier reach: no prediction. Its target is inferred online, as ours.
- ``minjerk_told_task``: minimum jerk to the mean end of the same task's earlier reaches
  over their mean duration (told the task; k >= 2 only).
- ``constant_velocity``: the velocity at the cut held up to the true end (told the end time).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
from typing import Any, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from hybrid_predictor.config import PredictorConfig
from hybrid_predictor.core import PredictorCore
from hybrid_predictor.minimum_jerk import quintic
from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.errors import IocError
from ioc_worker.ioc import reach_window
from reach_eval.baselines import constant_velocity, PointPrediction, state_at_cut
from reach_eval.online_replay import BagTimeExecutor
from reach_eval.scoring import score
from reach_eval.trials import ReachTrial
from reach_eval.ue_adl import load_person, load_subjects, SubjectInfo, Trial

FRACTIONS = (0.1, 0.2, 0.3, 0.5)
METHODS = ('ours', 'minjerk_online', 'minjerk_told_task', 'constant_velocity')
# Stream time between the last sample of a trial and the first of the next, s.
TRIAL_GAP_S = 2.0
# Step of the baselines' predicted time axes, s (the dataset's 100 Hz).
_DT_S = 0.01
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class OpenWorldConfig:
    """Settings of the open-world evaluation.

    Attributes
    ----------
    fractions : tuple of float
        Observed fractions of each reach window at which predictions are scored.
    seed_delay_s : float
        Stream time between a seed request and its arrival, s.
    wrong_target_m : float
        A most likely target farther than this from the trial's end wrist is wrong, m.
    cluster_radius_m : float
        End points of earlier reaches within this radius form one target of the
        ``minjerk_online`` baseline, m.
    n_fit : int
        Samples of the baselines' state estimate at the cut.

    """

    fractions: tuple[float, ...] = FRACTIONS
    seed_delay_s: float = 1.0
    wrong_target_m: float = 0.08
    cluster_radius_m: float = 0.08
    n_fit: int = 9


@dataclass(frozen=True, eq=False)
class HeldPrediction:
    """One output of the core as a planner holds it.

    Attributes
    ----------
    stamp_s : float
        Stamp of the newest sample used, stream time, s.
    times_s : numpy.ndarray, shape (m,)
        Predicted step times, stream time, s.
    means_m, covariances_m2 : numpy.ndarray, shapes (m, 3, 3) and (m, 3, 3, 3)
        Shoulder, elbow, wrist mean and covariance per step, m and m^2.
    most_likely_m : numpy.ndarray, shape (3,), or None
        Position of the most likely target, m.

    """

    stamp_s: float
    times_s: NDArray[np.float64]
    means_m: NDArray[np.float64]
    covariances_m2: NDArray[np.float64]
    most_likely_m: NDArray[np.float64] | None


@dataclass
class StreamTrial:
    """A trial on the stream: its reach window, stamps and the core's outputs meanwhile."""

    trial: Trial
    k: int
    reach: ReachTrial | None
    onset_s: float
    stamps_s: NDArray[np.float64]
    outputs: list[HeldPrediction] = field(default_factory=list)


def alternating_order(trials: Iterable[Trial]) -> list[Trial]:
    """Order one arm's trials F1, A1, F2, A2, ... (a task that runs out is skipped)."""
    trials = list(trials)
    by_task = {task: sorted((t for t in trials if t.task == task), key=lambda t: t.index)
               for task in ('F', 'A')}
    out = []
    for i in range(max(len(v) for v in by_task.values())):
        out.extend(by_task[task][i] for task in ('F', 'A') if i < len(by_task[task]))
    return out


def arm_of(info: SubjectInfo, side: str) -> Any:
    """Return the arm model of a subject's side from the participant sheet."""
    return arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                         info.upper_arm_m[side], info.forearm_m[side])


def replay_arm(trials: Sequence[Trial], core: PredictorCore,
               executor: BagTimeExecutor) -> list[StreamTrial]:
    """Feed one arm's trials to ``core`` as one stream; keep each trial's outputs."""
    stream, start_s, counts = [], 0.0, {}
    for trial in trials:
        counts[trial.task] = counts.get(trial.task, 0) + 1
        valid = trial.valid_mask
        t = trial.t_s[valid] - trial.t_s[valid][0] + start_s
        joints = np.stack([trial.shoulder_m[valid], trial.elbow_m[valid],
                           trial.wrist_m[valid]], axis=1)
        reach, onset = _reach_window(trial, counts[trial.task], t, joints)
        entry = StreamTrial(trial, counts[trial.task], reach, onset, t)
        for t_s, posture in zip(t, joints):
            executor.advance(float(t_s))
            out = core.push_sample(float(t_s), posture[0], posture[1], posture[2])
            if out is None or out.status == 'resting':
                continue
            entry.outputs.append(HeldPrediction(
                out.stamp_s, out.stamp_s + out.t_s, out.means_m.copy(),
                out.covariances_m2.copy(), _most_likely_end(out, core.targets.positions_m)))
        stream.append(entry)
        start_s = float(t[-1]) + TRIAL_GAP_S + _DT_S
    return stream


def _most_likely_end(out: Any, positions_m: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """Where the output's most likely target is: a known target, or the new one's end.

    The new-target component is the most likely when its weight exceeds the best known
    target's share; its target is the predicted end of the wrist.
    """
    best = out.most_likely_target
    known = (0.0 if best is None or best >= positions_m.shape[0]
             else (1.0 - out.new_target_probability) * float(out.target_probabilities[best]))
    if out.new_target_probability > known:
        return out.means_m[-1, 2].copy()
    return None if best is None or best >= positions_m.shape[0] else positions_m[best].copy()


def _reach_window(trial: Trial, k: int, t: NDArray[np.float64], joints: NDArray[np.float64]
                  ) -> tuple[ReachTrial | None, float]:
    """Return the trial's reach window (as ``reach_trial`` cuts it) and its onset time."""
    try:
        first, last = reach_window(t, joints[:, 2])
    except IocError:
        return None, math.nan
    if last - first < 10:
        return None, math.nan
    reach = ReachTrial(trial.subject, trial.side, trial.task, k,
                       t[first:last + 1] - t[first], joints[first:last + 1].copy())
    return reach, float(t[first])


def held_at(outputs: Sequence[HeldPrediction], cut_stamp_s: float) -> HeldPrediction | None:
    """Return the latest output stamped at or before the cut, or None."""
    held = None
    for out in outputs:
        if out.stamp_s <= cut_stamp_s + 1e-9:
            held = out
        else:
            break
    return held


def ours_prediction(held: HeldPrediction, onset_s: float) -> PointPrediction:
    """Return the held output's elbow and wrist on the reach window's time axis."""
    return PointPrediction(held.times_s - onset_s, held.means_m[:, 1:3],
                           held.covariances_m2[:, 1:3])


@dataclass
class _Cluster:
    wrist_end_m: list[NDArray[np.float64]]
    ends_m: list[NDArray[np.float64]]
    durations_s: list[float]

    @property
    def center_m(self) -> NDArray[np.float64]:
        return np.mean(self.wrist_end_m, axis=0)


def _clusters(earlier: Sequence[ReachTrial], radius_m: float) -> list[_Cluster]:
    """Leader clustering of earlier end points (wrist), in stream order."""
    clusters: list[_Cluster] = []
    for reach in earlier:
        wrist = reach.joints_m[-1, 2]
        near = [c for c in clusters if np.linalg.norm(c.center_m - wrist) <= radius_m]
        if near:
            cluster = min(near, key=lambda c: float(np.linalg.norm(c.center_m - wrist)))
        else:
            cluster = _Cluster([], [], [])
            clusters.append(cluster)
        cluster.wrist_end_m.append(wrist)
        cluster.ends_m.append(reach.joints_m[-1, 1:3])
        cluster.durations_s.append(reach.duration_s)
    return clusters


def minjerk_online(earlier: Sequence[ReachTrial], reach: ReachTrial, cut: int,
                   config: OpenWorldConfig) -> tuple[PointPrediction, NDArray] | None:
    """Minimum jerk to the earlier end cluster that the wrist is heading for, or None."""
    clusters = _clusters(earlier, config.cluster_radius_m)
    if not clusters:
        return None
    times = reach.t_s[:cut + 1]
    prefix = reach.joints_m[:cut + 1, 1:3]
    position, velocity, _ = state_at_cut(times, prefix, config.n_fit)
    heading = velocity[1] / max(float(np.linalg.norm(velocity[1])), 1e-9)

    def alignment(cluster: _Cluster) -> float:
        to_end = cluster.center_m - position[1]
        return float(heading @ to_end / max(float(np.linalg.norm(to_end)), 1e-9))

    chosen = max(clusters, key=alignment)
    return _minjerk(times, position, velocity, np.mean(chosen.ends_m, axis=0),
                    float(np.mean(chosen.durations_s))), chosen.center_m


def minjerk_told_task(earlier_same_task: Sequence[ReachTrial], reach: ReachTrial,
                      cut: int, config: OpenWorldConfig) -> PointPrediction | None:
    """Minimum jerk to the mean end of the same task's earlier reaches, or None."""
    if not earlier_same_task:
        return None
    times = reach.t_s[:cut + 1]
    position, velocity, _ = state_at_cut(times, reach.joints_m[:cut + 1, 1:3], config.n_fit)
    end = np.mean([r.joints_m[-1, 1:3] for r in earlier_same_task], axis=0)
    duration = float(np.mean([r.duration_s for r in earlier_same_task]))
    return _minjerk(times, position, velocity, end, duration)


def _minjerk(times: NDArray[np.float64], position: NDArray[np.float64],
             velocity: NDArray[np.float64], end: NDArray[np.float64],
             duration_s: float) -> PointPrediction:
    remaining = max(duration_s - float(times[-1]), _DT_S)
    future = times[-1] + np.arange(1, max(int(round(remaining / _DT_S)), 1) + 1) * _DT_S
    mean = quintic(position, velocity, np.zeros_like(position), end, remaining,
                   future - times[-1])
    return PointPrediction(future, mean)


def _cell(result: dict[str, Any] | None, wrong: bool | None = None) -> dict[str, Any] | None:
    if result is None:
        return None
    out = {'elbow_dtw_cm': result['dtw_cm'][0], 'wrist_dtw_cm': result['dtw_cm'][1],
           'elbow_rmse_cm': result['rmse_cm'][0], 'wrist_rmse_cm': result['rmse_cm'][1]}
    if result.get('coverage') is not None:
        out['elbow_coverage'], out['wrist_coverage'] = result['coverage']
    if wrong is not None:
        out['wrong_target'] = wrong
    return out


def score_stream(stream: Sequence[StreamTrial], config: OpenWorldConfig) -> list[dict]:
    """Score every method on every trial of one arm's stream at every fraction."""
    rows = []
    for i, entry in enumerate(stream):
        row = {'subject': entry.trial.subject, 'side': entry.trial.side,
               'task': entry.trial.task, 'k': entry.k, 'trial': entry.trial.name,
               'order': i + 1}
        rows.append(row)
        reach = entry.reach
        if reach is None:
            row['error'] = 'no reach window'
            continue
        earlier = [e.reach for e in stream[:i] if e.reach is not None]
        same_task = [r for r in earlier if r.task == reach.task]
        truth_end = reach.joints_m[-1, 2]
        for fraction in config.fractions:
            cut = reach.cut_index(fraction)
            cut_stamp = entry.onset_s + float(reach.t_s[cut])
            cell: dict[str, Any] = {}
            row[f'{round(fraction * 100)}%'] = cell
            held = held_at(entry.outputs, cut_stamp)
            if held is None:
                cell['ours'] = None
            else:
                wrong = (None if held.most_likely_m is None else
                         bool(np.linalg.norm(held.most_likely_m - truth_end)
                              > config.wrong_target_m))
                cell['ours'] = _cell(score(ours_prediction(held, entry.onset_s), reach, cut),
                                     True if wrong is None else wrong)
                cell['ours']['delay_before_cut_ms'] = 1e3 * (cut_stamp - held.stamp_s)
            online = minjerk_online(earlier, reach, cut, config)
            if online is None:
                cell['minjerk_online'] = None
            else:
                prediction, target = online
                cell['minjerk_online'] = _cell(
                    score(prediction, reach, cut),
                    bool(np.linalg.norm(target - truth_end) > config.wrong_target_m))
            told = minjerk_told_task(same_task, reach, cut, config)
            cell['minjerk_told_task'] = None if told is None else _cell(score(told, reach, cut))
            cv = constant_velocity(reach.t_s[:cut + 1], reach.joints_m[:cut + 1, 1:3],
                                   reach.duration_s, dt_s=_DT_S)
            cell['constant_velocity'] = _cell(score(cv, reach, cut))
    return rows


def evaluate_arm(subject: str, side: str, predictor: PredictorConfig | None = None,
                 config: OpenWorldConfig | None = None, root: Any = None) -> list[dict]:
    """Replay one subject's arm through a fresh core and score it (see the module doc)."""
    config = config or OpenWorldConfig()
    info = load_subjects(root)[subject]
    trials = alternating_order(t for t in load_person(subject, root) if t.side == side)
    executor = BagTimeExecutor(config.seed_delay_s)
    core = PredictorCore(subject.lower(), side, arm_of(info, side), predictor,
                         executor=executor)
    try:
        stream = replay_arm(trials, core, executor)
    finally:
        core.close()
    return score_stream(stream, config)


def _values(rows: Iterable[dict], key: str, method: str, metric: str) -> list[float]:
    return [r[key][method][metric] for r in rows
            if key in r and r[key].get(method) and metric in r[key][method]]


def summarise(rows: Sequence[dict], fractions: Sequence[float] = FRACTIONS) -> dict[str, Any]:
    """Pool rows by k group (1, 2-5) and fraction: per method means, medians, failures."""
    groups = {'k=1': [r for r in rows if r['k'] == 1 and 'error' not in r],
              'k=2..5': [r for r in rows if r['k'] >= 2 and 'error' not in r]}
    out: dict[str, Any] = {}
    for group, scoped in groups.items():
        out[group] = {}
        for fraction in fractions:
            key = f'{round(fraction * 100)}%'
            entry = {}
            for method in METHODS:
                wrist = _values(scoped, key, method, 'wrist_dtw_cm')
                wrong = _values(scoped, key, method, 'wrong_target')
                entry[method] = {
                    'n': len(scoped), 'predicted': len(wrist),
                    'wrist_dtw_cm_mean': _mean(wrist), 'wrist_dtw_cm_median': _median(wrist),
                    'elbow_dtw_cm_mean': _mean(_values(scoped, key, method, 'elbow_dtw_cm')),
                    'wrist_rmse_cm_mean': _mean(_values(scoped, key, method,
                                                        'wrist_rmse_cm')),
                    'wrist_coverage_mean': _mean(_values(scoped, key, method,
                                                         'wrist_coverage')),
                    'wrong_target_share': _mean([float(w) for w in wrong]),
                    'wrong_target_coverage_mean': _mean(_wrong_coverages(scoped, key, method)),
                    'wrong_target_n': len(_wrong_coverages(scoped, key, method)),
                }
            out[group][key] = entry
    return out


def _wrong_coverages(rows: Iterable[dict], key: str, method: str) -> list[float]:
    """Wrist 95 % coverage of the reaches whose most likely target is wrong at ``key``."""
    return [r[key][method]['wrist_coverage'] for r in rows
            if key in r and r[key].get(method) and r[key][method].get('wrong_target')
            and 'wrist_coverage' in r[key][method]]


def per_subject(rows: Sequence[dict], fraction: float = 0.3) -> dict[str, dict[str, Any]]:
    """Mean wrist DTW per subject at ``fraction``, k >= 2, per method (None: no value)."""
    key = f'{round(fraction * 100)}%'
    out = {}
    for subject in sorted({r['subject'] for r in rows}):
        scoped = [r for r in rows if r['subject'] == subject and r['k'] >= 2]
        out[subject] = {m: _mean(_values(scoped, key, m, 'wrist_dtw_cm')) for m in METHODS}
        out[subject]['failures'] = sum(1 for r in scoped if key in r and not r[key]['ours'])
    return out


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


_LABELS = {'ours': 'this package', 'minjerk_online': 'minimum jerk, target inferred online',
           'minjerk_told_task': 'minimum jerk, told the task',
           'constant_velocity': 'constant velocity to the true end'}


def _fmt(value: float | None, digits: int = 2) -> str:
    return '-' if value is None else f'{value:.{digits}f}'


def format_report(rows: Sequence[dict], fractions: Sequence[float] = FRACTIONS) -> str:
    """Return the evaluation as markdown: pooled tables, per subject, the worst subject."""
    summary = summarise(rows, fractions)
    keys = [f'{round(f * 100)}%' for f in fractions]
    head = '| method | k | ' + ' | '.join(k.replace('%', ' %') for k in keys) + ' |'
    rule = '|' + '---|' * (2 + len(keys))
    lines = ['Wrist averaged DTW, cm: mean / median (reaches with a prediction / reaches). '
             'k is the number of the reach to its target, 1 = the first.', '', head, rule]
    for method in METHODS:
        for group in summary:
            cells = []
            for key in keys:
                e = summary[group][key][method]
                cells.append(f'{_fmt(e["wrist_dtw_cm_mean"])} / {_fmt(e["wrist_dtw_cm_median"])}'
                             f' ({e["predicted"]}/{e["n"]})')
            lines.append(f'| {_LABELS[method]} | {group[2:]} | ' + ' | '.join(cells) + ' |')
    lines += ['', 'This package, other measures (mean over reaches with a prediction): elbow '
              'DTW cm / wrist RMSE cm / wrist 95 % coverage / share whose most likely target '
              'is wrong (the new-target component counts as a target: its predicted end) / '
              'wrist 95 % coverage of those reaches (their number).', '', head, rule]
    for group in summary:
        cells = []
        for key in keys:
            e = summary[group][key]['ours']
            cells.append(f'{_fmt(e["elbow_dtw_cm_mean"])} / {_fmt(e["wrist_rmse_cm_mean"])} / '
                         f'{_fmt(e["wrist_coverage_mean"])} / {_fmt(e["wrong_target_share"])} / '
                         f'{_fmt(e["wrong_target_coverage_mean"])} ({e["wrong_target_n"]})')
        lines.append(f'| {_LABELS["ours"]} | {group[2:]} | ' + ' | '.join(cells) + ' |')
    subjects = per_subject(rows)
    lines += ['', 'Per subject, 30 % observed, k = 2..5, wrist DTW mean, cm:', '',
              '| subject | ' + ' | '.join(_LABELS[m] for m in METHODS) + ' | no prediction |',
              '|' + '---|' * (len(METHODS) + 2)]
    for subject, entry in subjects.items():
        lines.append(f'| {subject} | ' + ' | '.join(_fmt(entry[m]) for m in METHODS)
                     + f' | {entry["failures"]} |')
    scored = {s: e for s, e in subjects.items() if e['ours'] is not None}
    if scored:
        worst = max(scored, key=lambda s: scored[s]['ours'])
        lines += ['', f'Worst subject at 30 %, k = 2..5: {worst}, '
                  f'{_fmt(scored[worst]["ours"])} cm against '
                  f'{_fmt(scored[worst]["minjerk_online"])} cm for minimum jerk with the target '
                  'inferred online.']
    return '\n'.join(lines) + '\n'
