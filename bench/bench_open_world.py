"""Open-world prediction settings chosen leave-one-subject-out on the online evaluation.

Each candidate setting (``--grid name=v1,v2,...``, dotted ``PredictorConfig`` names, the
product of all axes) runs the evaluation of ``reach_evaluate --online`` on every dev subject
and arm (fresh predictor per arm, alternating F1, A1, F2, ... order, no targets given). For
each subject the setting is chosen on the other seven by the mean over the fractions of the
mean wrist DTW (all k; a reach without a prediction counts ``--failure-cm``), and the
subject's rows are taken from that setting. The pooled held-out table, the chosen setting
per subject and the worst subject are printed; with ``--out`` the rows go to a JSON file.

Run: ``.venv/bin/python bench/bench_open_world.py --grid
prediction.target_onset_window_s=0,0.02,0.05 [--jobs 2]``
"""

import argparse
from concurrent.futures import ProcessPoolExecutor
import dataclasses
import itertools
import json
import time

import numpy as np

from hybrid_predictor.config import PredictorConfig
from reach_eval.open_world import evaluate_arm, format_report, FRACTIONS
from reach_eval.ue_adl import load_subjects


def with_overrides(config, overrides):
    """Return ``config`` with dotted ``{name: value}`` replaced (nested dataclasses)."""
    for name, value in overrides.items():
        head, _, rest = name.partition('.')
        if rest:
            inner = with_overrides(getattr(config, head), {rest: value})
            config = dataclasses.replace(config, **{head: inner})
        else:
            current = getattr(config, head)
            if isinstance(current, bool):
                value = value in (True, 'true', 'True', '1')
            elif isinstance(current, int):
                value = int(value)
            elif isinstance(current, float):
                value = float(value)
            config = dataclasses.replace(config, **{head: value})
    return config


def run_setting(overrides):
    config = with_overrides(PredictorConfig(), overrides)
    rows = []
    for subject in sorted(load_subjects()):
        for side in ('R', 'L'):
            rows.extend(evaluate_arm(subject, side, config))
    return rows


def criterion(rows, failure_cm):
    """Mean over fractions of the mean wrist DTW over reaches, failures at ``failure_cm``."""
    values = []
    for fraction in FRACTIONS:
        key = f'{round(fraction * 100)}%'
        cells = [r[key]['ours'] for r in rows if key in r]
        values.append(np.mean([c['wrist_dtw_cm'] if c else failure_cm for c in cells]))
    return float(np.mean(values))


def _name(setting):
    return ', '.join(f'{k} = {v}' for k, v in setting.items()) or 'defaults'


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--grid', nargs='*', default=[],
                        help='axes name=v1,v2,... (dotted PredictorConfig names)')
    parser.add_argument('--failure-cm', type=float, default=15.0,
                        help='score of a reach without a prediction (default %(default)s)')
    parser.add_argument('--jobs', type=int, default=2, help='processes (default %(default)s)')
    parser.add_argument('--out', help='JSON file for the held-out rows and the choices')
    parser.add_argument('--markdown', help='markdown file for the same report')
    args = parser.parse_args()
    axes = [(a.split('=')[0], a.split('=')[1].split(',')) for a in args.grid]
    settings = [dict(zip([n for n, _ in axes], values))
                for values in itertools.product(*[v for _, v in axes])] or [{}]
    started = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(run_setting, settings))
    print(f'{len(settings)} settings in {time.perf_counter() - started:.0f} s')
    subjects = sorted({r['subject'] for r in results[0]})
    for setting, rows in zip(settings, results):
        print(f'{setting or "defaults"}: all subjects {criterion(rows, args.failure_cm):.3f}')
    lines = [f'{len(settings)} settings, criterion: mean over 10/20/30/50 % of the mean wrist '
             f'DTW over every reach (no prediction: {args.failure_cm} cm), cm', '',
             '| setting | all subjects |', '|---|---|']
    for setting, rows in zip(settings, results):
        lines.append(f'| {_name(setting)} | {criterion(rows, args.failure_cm):.3f} |')
    lines += ['', '| held-out subject | chosen on the other seven |', '|---|---|']
    held_rows, choices = [], {}
    for held in subjects:
        train = [[r for r in rows if r['subject'] != held] for rows in results]
        best = min(range(len(settings)),
                   key=lambda i: criterion(train[i], args.failure_cm))
        choices[held] = settings[best]
        held_rows.extend(r for r in results[best] if r['subject'] == held)
        print(f'{held}: chosen on the others {settings[best] or "defaults"}')
        lines.append(f'| {held} | {_name(settings[best])} |')
    report = format_report(held_rows)
    print('\nHeld-out (each subject with the setting chosen without it):\n')
    print(report)
    if args.markdown:
        text = ('# Open-world settings chosen leave-one-subject-out\n\nGenerated by '
                '`.venv/bin/python bench/bench_open_world.py '
                + '--grid ' + ' '.join(args.grid) + f' --markdown {args.markdown}`.'
                '\n\n' + '\n'.join(lines) + '\n\n## Held out: each subject with the '
                'setting chosen without it\n\n' + report)
        with open(args.markdown, 'w', encoding='utf-8') as handle:
            handle.write(text)
    if args.out:
        with open(args.out, 'w', encoding='utf-8') as handle:
            json.dump({'settings': settings, 'choices': choices, 'rows': held_rows}, handle)


if __name__ == '__main__':
    main()
