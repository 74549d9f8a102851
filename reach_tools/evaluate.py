"""Console script ``reach_evaluate``: the paper's prediction experiment on the UE-ADL data.

Runs :func:`reach_eval.evaluation.evaluate` (ours and the baselines on the same
trials, per subject, arm and task in recorded order; see that module for the protocol),
then writes to the output folder:

- ``results.json``: every per-trial record, the KL per update, the alternating-target
  cases, the configuration and the summary (schema ``reach_evaluation/1``);
- ``summary.md``: the pooled tables (all subjects and, with ``--held-out``, the held-out
  ones), per k, per fraction, the target accuracy, KL per update;
- ``per_k.png`` (Fig. 10A-D), ``kl.png`` (Fig. 10E), ``per_fraction.png``,
  ``calibration.png``.

Every file is written atomically (temporary file, fsync, rename). Progress goes to
stderr; the pooled table is printed at the end.
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from reach_common.persistence import atomic_write_bytes
import reach_eval as ev
from reach_eval import open_world
from reach_eval.errors import DatasetError, EvaluationError
from reach_eval.ue_adl import default_dataset_root
from reach_tools.rerun_view import observed_arms_from_bag, ViewError

DEFAULT_HELD_OUT = ('ADL005', 'ADL006', 'ADL007', 'ADL008')


def load_bag_sequences(bag_dir: Path, subjects: list[str] | None = None
                       ) -> dict[tuple[str, str, str], list[ev.ReachTrial]]:
    """Cut a bag into reach trials with its ``trials.json`` sidecar (see ``bags/README.md``).

    Each listed trial is cut as the online scoring cuts it (:func:`reach_eval.observed_reach`);
    sequences per (subject, side, task) are ordered by the listed repetition k.

    Raises
    ------
    EvaluationError
        No or malformed ``trials.json``, or a listed trial without a reach in the bag.
    ViewError
        The bag cannot be read or has no pose topics.

    """
    truths = sorted((t for t in ev.load_trials(Path(bag_dir) / 'trials.json')
                     if subjects is None or t.subject in subjects),
                    key=lambda t: (t.subject, t.side, t.task, t.k))
    arms = observed_arms_from_bag(bag_dir)
    sequences: dict[tuple[str, str, str], list[ev.ReachTrial]] = {}
    for truth in truths:
        arm = arms.get(truth.namespace)
        reach = None if arm is None else ev.observed_reach(arm, truth)
        if reach is None:
            msg = f'{truth.subject} {truth.name}: expected a reach on {truth.namespace} in the bag'
            raise EvaluationError(msg)
        sequences.setdefault((truth.subject, truth.side, truth.task), []).append(reach[0])
    return sequences


def _save_figure(figure: Any, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format='png', dpi=110)
    atomic_write_bytes(path, buffer.getvalue())


def plot_per_k(result: ev.EvaluationResult, fraction: float, path: Path) -> None:
    """Plot the error per update index k (Fig. 10A-D): mean per method, ours per sequence."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    ks = sorted({r['k'] for r in result.records})
    methods = [m for m in ev.METHODS if any(r['method'] == m for r in result.records)]
    sequences = sorted({(r['subject'], r['side'], r['task']) for r in result.records})
    for row, measure in enumerate(('dtw_cm', 'rmse_cm')):
        for col, point in enumerate(ev.SCORED_POINTS):
            ax = axes[row, col]
            for key in sequences:
                values = [next((r[measure][col] for r in result.records
                                if (r['subject'], r['side'], r['task']) == key
                                and r['k'] == k and r['method'] == ev.OURS
                                and np.isclose(r['fraction'], fraction)), np.nan) for k in ks]
                ax.plot(ks, values, color='0.8', linewidth=0.7)
            for method in methods:
                values = [ev.pooled(result.records, method, fraction, [k])[point][measure]
                          for k in ks]
                ax.plot(ks, [np.nan if v is None else v for v in values], marker='o',
                        label=method, linewidth=2.0 if method == ev.OURS else 1.2)
            ax.set_title(f'{point}, {measure.replace("_cm", "")} '
                         f'({int(round(100 * fraction))} % observed)')
            ax.set_ylabel('cm')
            ax.set_yscale('log')
            ax.set_xlabel('update index k')
            ax.set_xticks(ks)
    axes[0, 0].legend(fontsize=7)
    figure.suptitle('Error per update (grey: ours per sequence)')
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)


def plot_kl(result: ev.EvaluationResult, path: Path) -> None:
    """Plot KL(new || previous) per update and sequence (Fig. 10E)."""
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(7, 4.5))
    sequences = sorted({(r['subject'], r['side'], r['task']) for r in result.kl})
    for key in sequences:
        rows = [r for r in result.kl if (r['subject'], r['side'], r['task']) == key]
        ax.plot([r['update'] for r in rows], [r['kl_nats'] for r in rows], color='0.75',
                linewidth=0.8)
    summary = ev.summarise(result).get('kl_per_update', {})
    ax.plot([int(u) for u in summary], list(summary.values()), color='C0', marker='o',
            linewidth=2.0, label='mean')
    ax.set_yscale('log')
    ax.set_xlabel('update i (trial i added)')
    ax.set_ylabel('KL(new || previous), nats')
    ax.set_title('ProMP convergence per sequence')
    ax.legend()
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)


def plot_per_fraction(summary: dict[str, Any], path: Path) -> None:
    """Plot the pooled error (k >= 2) against the fraction observed, per method."""
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    for method, curve in summary['per_fraction'].items():
        fractions = [float(f) for f in curve]
        for row, measure in enumerate(('dtw_cm', 'rmse_cm')):
            for col, point in enumerate(ev.SCORED_POINTS):
                values = [curve[f][point][measure] for f in curve]
                axes[row, col].plot(fractions, [np.nan if v is None else v for v in values],
                                    marker='o', label=method,
                                    linewidth=2.0 if method == ev.OURS else 1.2)
                axes[row, col].set_title(f'{point}, {measure.replace("_cm", "")} (k >= 2)')
                axes[row, col].set_xlabel('fraction of the reach observed')
                axes[row, col].set_ylabel('cm')
                axes[row, col].set_yscale('log')
    axes[0, 0].legend(fontsize=7)
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)


def plot_calibration(summary: dict[str, Any], path: Path) -> None:
    """Plot the empirical coverage of ours' ellipsoids against the nominal level."""
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(5, 5))
    levels = summary['calibration']['levels']
    ax.plot([0, 1], [0, 1], color='0.6', linestyle='--', label='ideal')
    for point in ev.SCORED_POINTS:
        values = summary['calibration'][point]
        ax.plot(levels, [np.nan if v is None else v for v in values], marker='o', label=point)
    ax.set_xlabel('nominal level (chi-square, 3 dof)')
    ax.set_ylabel('observed remainder points inside')
    ax.set_title(f'Calibration of ours (k >= 2, {int(round(100 * summary["main_fraction"]))} %)')
    ax.legend()
    figure.tight_layout()
    _save_figure(figure, path)
    plt.close(figure)


def markdown_report(result: ev.EvaluationResult, held_out: list[str]) -> str:
    """Return the markdown summary: pooled tables, per k, per fraction, KL."""
    summary = ev.summarise(result)
    lines = ['# Prediction experiment (paper Sec. 5.2.2.1)', '',
             f'Seed of ours: `{result.seed}`; subjects: {", ".join(summary["subjects"])}.', '',
             '## All subjects', '', ev.format_table(summary), '']
    if held_out:
        part = ev.summarise(ev.subset(result, held_out))
        lines += [f'## Held-out subjects ({", ".join(held_out)})', '', ev.format_table(part), '']
    lines += ['## Per update index k (wrist / elbow averaged DTW, cm)', '',
              '| method | ' + ' | '.join(f'k = {k}' for k in next(iter(
                  summary['per_k'].values()))) + ' |',
              '|---|' + '---|' * len(next(iter(summary['per_k'].values())))]
    for method, per_k in summary['per_k'].items():
        cells = []
        for row in per_k.values():
            w, e = row['wrist']['dtw_cm'], row['elbow']['dtw_cm']
            cells.append('-' if w is None else f'{w:.2f} / {e:.2f}')
        lines.append(f'| {ev.LABELS[method]} | ' + ' | '.join(cells) + ' |')
    lines += ['', '## Per fraction observed (k >= 2, wrist averaged DTW, cm)', '']
    fractions = list(next(iter(summary['per_fraction'].values())))
    lines += ['| method | ' + ' | '.join(f'{float(f):.1f}' for f in fractions) + ' |',
              '|---|' + '---|' * len(fractions)]
    for method, curve in summary['per_fraction'].items():
        cells = ['-' if curve[f]['wrist']['dtw_cm'] is None
                 else f'{curve[f]["wrist"]["dtw_cm"]:.2f}' for f in fractions]
        lines.append(f'| {ev.LABELS[method]} | ' + ' | '.join(cells) + ' |')
    cal = summary['calibration']
    lines += ['', '## Calibration of ours (k >= 2)', '',
              '| nominal | ' + ' | '.join(f'{q:.2f}' for q in cal['levels']) + ' |',
              '|---|' + '---|' * len(cal['levels'])]
    for point in ev.SCORED_POINTS:
        lines.append(f'| {point} | ' + ' | '.join(
            '-' if v is None else f'{v:.3f}' for v in cal[point]) + ' |')
    if summary.get('kl_per_update'):
        lines += ['', '## Mean KL(new || previous) per update (nats)', '',
                  ', '.join(f'{u}: {v:.1f}' for u, v in summary['kl_per_update'].items())]
    return '\n'.join(lines) + '\n'


def online_accuracy(bag: Path, progress: Any) -> tuple[dict[str, Any], np.ndarray]:
    """Replay every arm of ``bag`` through the online core; score as the main job does.

    Returns the :func:`reach_eval.accuracy` result and the core's cost per predicting
    sample, s.
    """
    trials = ev.load_trials(bag / 'trials.json')
    arms = observed_arms_from_bag(bag)
    replayed = {}
    for ns, arm in arms.items():
        with threadpool_limits(1):
            replayed[ns] = ev.replay_arm(arm)
        progress(f'online core: {ns}, {len(replayed[ns].predictions)} predictions')
    result = ev.accuracy([t for t in trials if t.namespace in arms], sorted(arms), arms,
                         {ns: r.predictions for ns, r in replayed.items()})
    return result, np.concatenate([r.cost_s for r in replayed.values()])


def open_world_rows(root: Path, subjects: list[str] | None, progress: Any) -> list[dict]:
    """Run :mod:`reach_eval.open_world` on every (subject, arm) of the dataset."""
    chosen = sorted(ev.load_subjects(root)) if subjects is None else subjects
    rows: list[dict] = []
    with threadpool_limits(1):
        for subject in chosen:
            for side in ('R', 'L'):
                rows += open_world.evaluate_arm(subject, side, root=root)
            progress(f'open world: {subject} both arms')
    return rows


def results_page(command: str, bag: Path, document: dict[str, Any],
                 online: dict[str, Any], cost_s: np.ndarray, tuning: list[Path],
                 open_rows: list[dict]) -> str:
    """Return the results page (markdown): open world, offline, online accuracy, latency."""
    scopes = [s for s in online['pooled'] if s.startswith('task')] + ['all']
    lines = ['# Results', '',
             f'Generated by `{command}` on {time.strftime("%Y-%m-%d %H:%M %Z")}; run it again '
             'to regenerate this page (a minute or two). Data: the bundled bag '
             f'`{bag.name}` (UE_ADLdatabase, two subjects, both arms) and, for the open world, '
             'all eight subjects of the dataset.', '',
             '## Open world: each subject replayed live, no targets given', '',
             'Per subject and arm a fresh `PredictorCore`, the reaches in the order F1, A1, '
             'F2, A2, ... on one stream; at each fraction of a reach, the prediction a planner '
             'holds (the latest at or before the cut; none counts as a failure). See '
             '`reach_eval.open_world`.', '',
             open_world.format_report(open_rows), '',
             "## Offline: the paper's prediction experiment (Sec. 5.2.2.1)", '',
             'Per subject, arm and task the trials in recorded order; each method predicts '
             'the rest of every reach from its start, ours with a ProMP seeded by the '
             'composite model and updated after every trial.', '',
             ev.format_table(document['summary']), '',
             '## Online: the predictor core over the bag, as the predictor node runs it', '',
             'Every sample of each arm through one `PredictorCore` with its default settings, '
             'no targets given (they are discovered), scored as `./run_main.sh` scores the '
             'predictions of the nodes.', '']
    lines += ev.format_accuracy(online, scopes)
    lines += ['', '## Latency', '',
              f'The core per sample that produced a prediction, on the machine that wrote this '
              f'page: median {1e3 * np.median(cost_s):.2f} ms, p99 '
              f'{1e3 * np.percentile(cost_s, 99):.2f} ms ({cost_s.size} samples). Through ROS:',
              '', '- `./run_main.sh`: end to end through DDS and inside the nodes, in '
              '`out/pipeline/summary.md`;',
              '- `.venv/bin/python bench/bench_node_latency.py`: pose stamp to published '
              'prediction at 3 x 250 Hz;',
              '- `.venv/bin/python bench/bench_prediction.py`: the phase estimator and the '
              'roll-out per sample.']
    if tuning:
        lines += ['', '## How the defaults were chosen', '']
        lines += [f'- [{p.stem}](tuning/{p.name})' for p in tuning]
    return '\n'.join(lines) + '\n'


def build_parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    parser = argparse.ArgumentParser(
        prog='reach_evaluate',
        description='Offline reproduction of the prediction experiment of the paper (Sec. '
                    '5.2.2.1, Fig. 10) on the UE-ADL dataset: per subject, arm and task, '
                    'predict each trial from a fraction of its reach window with the '
                    'hybrid predictor (ProMP seeded by the composite model, updated with '
                    'every trial, phase estimated online) and the baselines, score elbow '
                    'and wrist (averaged DTW, time-aligned RMSE, 95 % coverage), infer '
                    'the target in the alternating variant, and write JSON, markdown and '
                    'PNG plots to the output folder.')
    parser.add_argument('--dataset', type=Path, default=None,
                        help='UE-ADL dataset folder (default: HRP_UE_ADL_ROOT or the shared '
                             'dataset next to the repository)')
    parser.add_argument('--bag', type=Path, default=None,
                        help='evaluate on a rosbag2 bag with a trials.json sidecar (e.g. '
                             'bags/ue_adl_adl003_adl008) instead of the CSV dataset; the '
                             'composite seed still reads subjects.csv from the dataset')
    parser.add_argument('--subjects', nargs='+', default=None, metavar='ID',
                        help='subject ids, e.g. ADL003 ADL008 (default: all in subjects.csv)')
    parser.add_argument('--held-out', nargs='*', default=list(DEFAULT_HELD_OUT), metavar='ID',
                        help='subjects of a second pooled table (the ones the defaults were '
                             'not tuned on; default: %(default)s; none: no second table)')
    parser.add_argument('--seed', choices=('composite', 'straight_line'), default='composite',
                        help='k = 1 prior of ours: the composite model (OCP, about 0.5 s '
                             'per sequence) or a minimum-jerk straight-line stand-in '
                             '(default %(default)s)')
    parser.add_argument('--fractions', nargs='+', type=float, default=ev.DEFAULT_FRACTIONS,
                        metavar='F', help='fractions of the reach window observed '
                                          '(default: %(default)s)')
    parser.add_argument('--main-fraction', type=float, default=0.3,
                        help='fraction of the pooled tables (default %(default)s)')
    parser.add_argument('--methods', nargs='+', default=ev.METHODS, choices=ev.METHODS,
                        metavar='METHOD', help='methods to run (default: all: %(default)s)')
    parser.add_argument('--end-estimator', choices=('promp',) + ev.END_ESTIMATORS,
                        default=ev.OursConfig.end_estimator,
                        help='end of the wrist of ours: that of the conditioned ProMP '
                             '(promp) or pinned on an estimate from the final wrist '
                             'positions of the earlier trials (see reach_eval.endpoint; '
                             'default %(default)s)')
    parser.add_argument('--end-decay', type=float, default=ev.OursConfig.end_decay,
                        help='decay of the ewma end estimator (default %(default)s)')
    parser.add_argument('--end-std-m', type=float, default=ev.OursConfig.end_std_m,
                        help='std of the pinned end, m (default %(default)s)')
    parser.add_argument('--no-targets', action='store_true',
                        help='skip the alternating-target variant')
    parser.add_argument('--no-plots', action='store_true', help='write no PNG files')
    parser.add_argument('--online', action='store_true',
                        help='instead of the offline experiment, the open-world online '
                             'evaluation: every subject and arm of the dataset replayed '
                             'through a fresh predictor core, no targets given, scored on '
                             'the prediction held at 10/20/30/50 %% of each reach; writes '
                             'open_world.json and open_world.md (about half a minute)')
    parser.add_argument('--results', type=Path, default=None, metavar='FILE',
                        help='also replay --bag through the online predictor core, score it '
                             'as the main job does, and write the results page FILE (e.g. '
                             'docs/results.md) with both experiments')
    parser.add_argument('--out', type=Path, default=Path('reach_evaluation'),
                        help='output folder (default %(default)s)')
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; return the exit status."""
    args = build_parser().parse_args(argv)
    started = time.perf_counter()
    if args.results is not None and args.bag is None:
        print('reach_evaluate: error: --results needs --bag (the online replay runs on a bag)',
              file=sys.stderr)
        return 2
    if args.online:
        return run_open_world(args, started)
    try:
        ours = ev.OursConfig(end_estimator=args.end_estimator, end_decay=args.end_decay,
                             end_std_m=args.end_std_m)
        config = ev.EvaluationConfig(fractions=tuple(args.fractions),
                                     main_fraction=args.main_fraction,
                                     methods=tuple(args.methods), ours=ours)
        root = default_dataset_root() if args.dataset is None else args.dataset
        subjects = args.subjects
        print(f'loading {args.bag or root} ...', file=sys.stderr)
        sequences = (ev.load_sequences(root, subjects) if args.bag is None
                     else load_bag_sequences(args.bag, subjects))
        seed_fn = (ev.CompositeSeed(root) if args.seed == 'composite'
                   else ev.straight_line_seed)

        def progress(line: str) -> None:
            print(f'{time.perf_counter() - started:7.1f} s  {line}', file=sys.stderr,
                  flush=True)

        with threadpool_limits(1):
            result = ev.evaluate(sequences, seed_fn, config, targets=not args.no_targets,
                                 progress=progress)
        if args.results is not None:
            online, cost_s = online_accuracy(args.bag, progress)
            open_rows = open_world_rows(root, None, progress)
    except (EvaluationError, DatasetError, ViewError, ValueError) as error:
        print(f'reach_evaluate: error: {error}', file=sys.stderr)
        return 2
    present = {key[0] for key in sequences}
    held_out = [s for s in args.held_out if s in present]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    document = result.to_dict()
    document['held_out'] = held_out
    if held_out:
        document['summary_held_out'] = ev.summarise(ev.subset(result, held_out))
    atomic_write_bytes(out / 'results.json', json.dumps(document, indent=1).encode())
    atomic_write_bytes(out / 'summary.md', markdown_report(result, held_out).encode())
    if not args.no_plots:
        import matplotlib
        matplotlib.use('Agg')
        summary = document['summary']
        plot_per_k(result, config.main_fraction, out / 'per_k.png')
        plot_kl(result, out / 'kl.png')
        plot_per_fraction(summary, out / 'per_fraction.png')
        plot_calibration(summary, out / 'calibration.png')
    progress(f'wrote {out}')
    if args.results is not None:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        command = ' '.join(['reach_evaluate'] + list(sys.argv[1:] if argv is None else argv))
        tuning = sorted((args.results.parent / 'tuning').glob('*.md'))
        atomic_write_bytes(args.results, results_page(command, args.bag, document, online,
                                                      cost_s, tuning, open_rows).encode())
        progress(f'wrote {args.results}')
    print(ev.format_table(document['summary']))
    if held_out:
        print(f'\nHeld-out subjects ({", ".join(held_out)}):')
        print(ev.format_table(document['summary_held_out']))
    return 0


def run_open_world(args: argparse.Namespace, started: float) -> int:
    """Run ``--online``: the open-world evaluation, its files and its printed report."""
    root = default_dataset_root() if args.dataset is None else args.dataset

    def progress(line: str) -> None:
        print(f'{time.perf_counter() - started:7.1f} s  {line}', file=sys.stderr, flush=True)

    try:
        rows = open_world_rows(root, args.subjects, progress)
    except (EvaluationError, DatasetError, KeyError) as error:
        print(f'reach_evaluate: error: {error}', file=sys.stderr)
        return 2
    report = open_world.format_report(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / 'open_world.json', json.dumps(
        {'schema': 'reach_open_world/1', 'rows': rows, 'summary': open_world.summarise(rows),
         'per_subject': open_world.per_subject(rows)}, indent=1).encode())
    atomic_write_bytes(args.out / 'open_world.md', report.encode())
    progress(f'wrote {args.out}')
    print(report)
    return 0


if __name__ == '__main__':
    sys.exit(main())
