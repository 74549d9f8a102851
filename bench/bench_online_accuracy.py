"""Online accuracy of :class:`PredictorCore` on a real bag, without ROS.

Replays every namespace of a pose bag (default the bundled ``bags/ue_adl_adl003_adl008``)
through :func:`reach_eval.online_replay.replay_arm` (the node's default arm,
``PredictorConfig()`` defaults or ``--set`` overrides, no targets configured, seeds
delivered ``--seed-delay-s`` of bag time late) and scores every prediction as the main job
does (:func:`reach_eval.online_scoring.accuracy`).

Printed: per task and pooled, wrist and elbow DTW / RMSE (cm) at 30 % and 50 %, ours and
the baseline on k >= 2; per trial the posterior probability of the true target (the
discovered target nearest to the mean observed end point of the trial's task) at 30 %;
the shoulder (not scored by the main job, and not observed by the phase estimator with
``prediction.phase_observed_points`` elbow and wrist): time-aligned RMSE and the fraction
of observed points inside the 95 % ellipsoid at 30 %, k >= 2, against holding the
shoulder where it was at the cut.

``--passes N`` replays each namespace N times back to back (3 s apart, as ``reach_replay
--loop``; the core keeps what it learned); the trials of pass p count as k + 5 (p - 1).
Then also printed per pass: wrist DTW at 30 % (k >= 2), and how honest the target
posterior is, per fraction observed (10, 20, 30, 50 %, k >= 2): mean P(true target),
the number of trials whose most likely target is wrong, and two proper scores of
P(true), the log loss ``-mean log P`` and the Brier score ``mean (1 - P)^2`` (0 = certain
and right; a posterior that is too timid or too bold scores worse).

Usage::

    python bench/bench_online_accuracy.py [--bag DIR] [--namespaces NS ...]
        [--set prediction.phase_evidence_weight=1.0 ...] [--seed-delay-s 1.0] [--per-trial]
        [--passes 2]
"""

import argparse
import ast
import dataclasses
from pathlib import Path
import time

import numpy as np
from scipy.stats import chi2
from threadpoolctl import threadpool_limits

from hybrid_predictor.config import PredictorConfig
from reach_eval.online_replay import replay_arm
from reach_eval.online_scoring import (
    accuracy, format_accuracy, load_trials, observed_reach, prediction_at,
)
from reach_tools.rerun_view import observed_arms_from_bag

BAG = Path(__file__).resolve().parents[1] / 'bags' / 'ue_adl_adl003_adl008'


def parse_value(text):
    """Python literal (number, bool, None, tuple), else the string itself."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def with_overrides(config, assignments):
    """Return ``config`` with dotted ``group.name=value`` assignments applied."""
    for item in assignments:
        key, value = item.split('=', 1)
        parts = key.split('.')

        def apply(obj, path):
            if len(path) == 1:
                return dataclasses.replace(obj, **{path[0]: parse_value(value)})
            return dataclasses.replace(obj, **{path[0]: apply(getattr(obj, path[0]), path[1:])})
        config = apply(config, parts)
    return config


def true_target_probabilities(trials, arms, recorded, probabilities, cores, fraction=0.3):
    """Per trial: (truth, P(true target), whether it is the most likely) at the cut.

    P is None while the true target is not known yet (or no prediction came in the
    window); the most likely flag is then None too.
    """
    reaches = {t: observed_reach(arms[t.namespace], t) for t in trials}
    ends = {}
    for t, reach in reaches.items():
        if reach is not None:
            ends.setdefault((t.namespace, t.task), []).append(reach[0].joints_m[-1, 2])
    rows = []
    for truth in trials:
        reach = reaches[truth]
        if reach is None:
            rows.append((truth, None, None))
            continue
        trial, stamps = reach
        preds = recorded[truth.namespace]
        found = prediction_at(preds, [p.stamp_ns for p in preds],
                              int(stamps[trial.cut_index(fraction)]), int(stamps[-2]))
        targets = cores[truth.namespace].targets.positions_m
        if found is None or not targets.shape[0]:
            rows.append((truth, None, None))
            continue
        mean_end = np.mean(ends[(truth.namespace, truth.task)], axis=0)
        index = int(np.argmin(np.linalg.norm(targets - mean_end, axis=1)))
        probs = probabilities[truth.namespace][found.stamp_ns]
        if index >= probs.size:
            rows.append((truth, None, None))
            continue
        rows.append((truth, float(probs[index]), int(np.argmax(probs)) == index))
    return rows


def looped(arms, trials, passes, gap_ns=3_000_000_000):
    """Each namespace's samples ``passes`` times back to back, and the trials of each pass.

    Pass p is shifted by (p - 1) times the namespace's span plus ``gap_ns``; its trials
    keep their task and count as k + 5 (p - 1), named with p - 1 primes.
    """
    out_arms, out_trials = {}, []
    for ns, arm in arms.items():
        span = int(arm.stamps_ns[-1] - arm.stamps_ns[0]) + gap_ns
        out_arms[ns] = dataclasses.replace(
            arm, stamps_ns=np.concatenate([arm.stamps_ns + p * span for p in range(passes)]),
            joints_m=np.concatenate([arm.joints_m] * passes))
        for p in range(passes):
            out_trials += [dataclasses.replace(t, k=t.k + 5 * p, name=t.name + "'" * p,
                                               first_stamp_ns=t.first_stamp_ns + p * span,
                                               last_stamp_ns=t.last_stamp_ns + p * span)
                           for t in trials if t.namespace == ns]
    return out_arms, out_trials


def print_passes(trials, arms, recorded, probabilities, cores, result, passes):
    """Per pass: wrist DTW at 30 % (k >= 2) and the target posterior's scores."""
    by_name = {(r['namespace'], r['trial']): r for r in result['trials']}
    fractions = (0.1, 0.2, 0.3, 0.5)
    posteriors = {fraction: true_target_probabilities(trials, arms, recorded, probabilities,
                                                      cores, fraction)
                  for fraction in fractions}
    for p in range(passes):
        mine = [t for t in trials if 5 * p < t.k <= 5 * (p + 1)]
        dtw = [(by_name[(t.namespace, t.name)].get('30%', {}).get('ours') or {})
               .get('wrist_dtw_cm') for t in mine if t.k >= 2]
        dtw = [v for v in dtw if v is not None]
        cells = []
        for fraction in fractions:
            rows = [(prob, top) for t, prob, top in posteriors[fraction]
                    if t in mine and t.k >= 2 and prob is not None]
            prob = np.array([r[0] for r in rows])
            wrong = sum(not r[1] for r in rows)
            log_loss = max(0.0, float(-np.mean(np.log(np.clip(prob, 1e-6, 1.0)))))
            cells.append(f'{round(fraction * 100)} %: P {prob.mean():.3f}, wrong {wrong}/'
                         f'{prob.size}, log loss {log_loss:.3f}, Brier '
                         f'{np.mean((1.0 - prob) ** 2):.4f}')
        print(f'pass {p + 1}: wrist DTW at 30 %, k >= 2 {np.mean(dtw):.3f} cm (n = {len(dtw)});'
              f' P(true target), k >= 2:')
        for cell in cells:
            print(f'    {cell}')


def shoulder_check(trials, arms, recorded, fraction=0.3):
    """Shoulder at ``fraction``, k >= 2: RMSE ours and hold-at-cut (cm), 95 % coverage."""
    ours, hold, inside = [], [], []
    level = chi2.ppf(0.95, 3)
    for truth in trials:
        reach = observed_reach(arms[truth.namespace], truth)
        if reach is None or truth.k < 2:
            continue
        trial, stamps = reach
        preds = recorded[truth.namespace]
        cut = trial.cut_index(fraction)
        found = prediction_at(preds, [p.stamp_ns for p in preds], int(stamps[cut]),
                              int(stamps[-2]))
        if found is None:
            continue
        now = int(np.searchsorted(stamps, found.stamp_ns, side='right')) - 1
        times = (found.stamp_ns - int(stamps[0])) * 1e-9 + found.t_s
        keep = times <= trial.t_s[-1]
        if not np.any(keep):
            continue
        observed = np.stack([np.interp(times[keep], trial.t_s, trial.joints_m[:, 0, j])
                             for j in range(3)], axis=1)
        error = found.means_m[keep, 0] - observed
        ours.append(np.sqrt(np.mean(np.sum(error ** 2, axis=1))))
        held = observed - trial.joints_m[now, 0]
        hold.append(np.sqrt(np.mean(np.sum(held ** 2, axis=1))))
        cov = found.covariances_m2[keep, 0]
        d2 = np.einsum('ni,nij,nj->n', error, np.linalg.inv(cov), error)
        inside.append(np.mean(d2 <= level))
    return 100 * np.mean(ours), 100 * np.mean(hold), np.mean(inside), len(ours)


def fmt(value):
    return '  -  ' if value is None else f'{value:5.2f}'


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--bag', type=Path, default=BAG)
    parser.add_argument('--namespaces', nargs='*', default=None)
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='GROUP.NAME=VALUE')
    parser.add_argument('--seed-delay-s', type=float, default=1.0)
    parser.add_argument('--per-trial', action='store_true')
    parser.add_argument('--passes', type=int, default=1,
                        help='replay each namespace this many times back to back')
    args = parser.parse_args(argv)
    if args.passes < 1:
        parser.error(f'--passes: expected >= 1, got {args.passes}')
    config = with_overrides(PredictorConfig(), args.overrides)
    trials = load_trials(args.bag / 'trials.json')
    arms = observed_arms_from_bag(args.bag, args.namespaces)
    namespaces = sorted(arms)
    arms, trials = looped(arms, [t for t in trials if t.namespace in arms], args.passes)
    started = time.perf_counter()
    with threadpool_limits(1):
        replayed = {ns: replay_arm(arms[ns], config, args.seed_delay_s) for ns in namespaces}
    recorded = {ns: r.predictions for ns, r in replayed.items()}
    probabilities = {ns: r.probabilities for ns, r in replayed.items()}
    cores = {ns: r.core for ns, r in replayed.items()}
    elapsed = time.perf_counter() - started
    result = accuracy(trials, namespaces, arms, recorded)
    cost_ms = np.concatenate([r.cost_s for r in replayed.values()]) * 1e3
    print(f'{args.bag.name}: {len(namespaces)} namespaces, {len(trials)} trials, '
          f'overrides {args.overrides or "none"}, seed delay {args.seed_delay_s} s; '
          f'{elapsed:.0f} s; push_sample with output median {np.median(cost_ms):.2f} ms, '
          f'p99 {np.percentile(cost_ms, 99):.2f} ms')
    rows = true_target_probabilities(trials, arms, recorded, probabilities, cores)
    by_name = {(r['namespace'], r['trial']): r for r in result['trials']}
    if args.per_trial:
        for truth, p, _ in rows:
            row = by_name[(truth.namespace, truth.name)]
            cell = row.get('30%', {}).get('ours') or {}
            print(f'  {truth.namespace:16s} {truth.name:4s} P(true) at 30 % {fmt(p)}  '
                  f'wrist dtw {fmt(cell.get("wrist_dtw_cm"))} cm')
    for task in sorted({t.task for t in trials}):
        values = [p for t, p, _ in rows if t.task == task and t.k >= 2 and p is not None]
        print(f'task {task}: P(true target) at 30 %, k >= 2: mean {np.mean(values):.2f}, '
              f'< 0.5 in {sum(v < 0.5 for v in values)} of {len(values)}')
    scopes = [s for s in result['pooled'] if s.startswith('task')] + ['all']
    print('\n'.join(format_accuracy(result, scopes)))
    if args.passes > 1:
        print_passes(trials, arms, recorded, probabilities, cores, result, args.passes)
    rmse, held, coverage, n = shoulder_check(trials, arms, recorded)
    print(f'shoulder at 30 %, k >= 2 (n = {n}): RMSE {rmse:.2f} cm (held at the cut '
          f'{held:.2f} cm), 95 % coverage {coverage:.2f}')
    return result


if __name__ == '__main__':
    main()
