"""The study's report: one JSON document, a markdown page and the figures, from results."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from ioc_worker.costs import BASIC_COSTS
from reach_common.persistence import atomic_write_json, atomic_write_text
from reach_study import analysis, figures
from reach_study.statistics import PAPER_BETA

REPORT_SCHEMA = 'reach_study/1'
# Table 4's findings (Sec. 5.1.3.2): the factors with p < 0.05 per response.
PAPER_EFFECTS = {'HJ': ('q1S', 'q2S'), 'JJ': ('q1S',), 'TC': ('q1S',), 'Geo': (),
                 'Enr': ('q1S', 'q2S'), 'Dyn': ('q1S', 'q2S', 'T')}


def analyse(board: Sequence[dict], real: Sequence[dict], updates: Sequence[dict],
            plan: dict, timing: dict) -> tuple[dict, dict]:
    """Return the report document and the per-case rows it was computed from."""
    board_rows = analysis.case_rows(board)
    real_rows = analysis.case_rows(real)
    trial_rows = [r for r in real_rows if not r['case_id'].endswith('_mean')]
    mean_rows = [r for r in real_rows if r['case_id'].endswith('_mean')]
    enr_fraction = plan['rule']['enr_fraction']
    tables = analysis.board_anova(board_rows)
    doc = {
        'schema': REPORT_SCHEMA, 'plan': plan, 'timing': timing,
        'board': {
            'n_cases': len(board), 'n_ok': len(board_rows),
            'failed': [r['case_id'] for r in board if r.get('status') != 'ok'],
            'recovery': analysis.recovery(board_rows),
            'identification': analysis.identification_summary(board_rows),
            'anova': tables,
            'anova_verdict': analysis.anova_verdict(
                tables, analysis.planted_effects(enr_fraction)),
            'discomfort': analysis.board_discomfort(board_rows),
            'single_cost': analysis.single_cost_tests(board_rows),
        },
        'real': {
            'n_cases': len(real), 'n_ok': len(real_rows),
            'failed': [r['case_id'] for r in real if r.get('status') != 'ok'],
            'identification': analysis.identification_summary(trial_rows),
            'single_cost_trials': analysis.single_cost_tests(trial_rows),
            'single_cost_means': analysis.single_cost_tests(mean_rows),
            'anova': analysis.real_anova(trial_rows),
            'discomfort': analysis.discomfort_fits(trial_rows),
        },
        'gpr_update': _update_summary(updates),
    }
    doc['findings'] = findings(doc)
    return doc, {'board': board_rows, 'trials': trial_rows, 'means': mean_rows}


def _update_summary(updates: Sequence[dict]) -> dict:
    ok = [u for u in updates if u.get('status') == 'ok' and len(u['steps']) > 1]
    closer = sum(u['steps'][-1]['to_observation_m'] < u['steps'][0]['to_observation_m']
                 for u in ok)
    return {'n_groups': len(ok), 'closer_to_observation': int(closer),
            'mean_to_population_last_m': _mean([u['steps'][-1]['to_population_m']
                                                for u in ok]),
            'mean_to_observation_first_m': _mean([u['steps'][0]['to_observation_m']
                                                  for u in ok]),
            'mean_to_observation_last_m': _mean([u['steps'][-1]['to_observation_m']
                                                 for u in ok]),
            'groups': [{k: u[k] for k in ('group_id', 'subject', 'task', 'side', 'steps')}
                       for u in ok]}


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def findings(doc: dict) -> list[str]:
    """Plain sentences: which of the paper's findings hold here and which do not."""
    out = []
    real = doc['real']
    pooled = real['single_cost_trials'].get('all')
    if pooled:
        ps = [pooled[m]['p'] for m in BASIC_COSTS]
        holds = all(p < 0.05 for p in ps)
        out.append(
            f'Fig. 6 (the composite model describes reaches better than every single cost): '
            f'{"holds" if holds else "does not hold for every cost"} on the '
            f'{pooled["n"]} real trials (Wilcoxon p from {min(ps):.1g} to {max(ps):.1g}; '
            f'no worse than every single cost in {pooled["no_worse_than_all"]} of '
            f'{pooled["n"]}).')
    ident = real['identification']
    if ident:
        parts = ', '.join(f'{n} {v["n_identified"]}/{v["n_cases"]}'
                          for n, v in ident.items() if n in (*BASIC_COSTS, 'Dyn'))
        out.append(f'Identified contributions on the real trials (standard error <= 0.025): '
                   f'{parts}; Table 4 and eq. 16 weight each trial by the precision of its '
                   'contribution, so the unidentified ones hardly count.')
    for name, table in real['anova'].items():
        significant = sorted(r['factor'] for r in table if r['p'] < 0.05)
        paper = sorted(PAPER_EFFECTS[name])
        if not table:
            out.append(f'Table 4, {name}: too few real trials that see the cost to test.')
            continue
        starts = [f for f in significant if f in ('q1S', 'q2S', 'q3S')]
        agree = sorted(f for f in paper if f in ('q1S', 'q2S', 'q3S')) == starts
        out.append(
            f'Table 4, {name} on real trials (n = {table[0]["n"]}): factors at p < 0.05: '
            f'{", ".join(significant) or "none"}; the paper found '
            f'{", ".join(paper) or "none"} (start-angle effects '
            f'{"agree" if agree else "differ"}; the real reaches have no board targets, '
            'so T is replaced by task, subject and arm).')
    fit = real['discomfort']
    if fit:
        out.append(f'Discomfort metric (eq. 16) on real trials: beta* = ({fit["beta1"]:.3f}, '
                   f'{fit["beta2"]:.3f}) at R^2 = {fit["r2"]:.2f} over {fit["n"]} trials '
                   f'(weighted){" at the search bound" if fit["at_bound"] else ""}; the '
                   f'paper: ({PAPER_BETA[0]}, {PAPER_BETA[1]}).'
                   + (' The dynamics share grows with discomfort here too.'
                      if fit['theta2'] > 0 else
                      ' Here the dynamics share falls with discomfort: the trend does not '
                      'hold.'))
    update = doc['gpr_update']
    if update['n_groups']:
        out.append(f'Fig. 11 (the person GPR update brings the model reach closer): after '
                   f'the last update the OCP reach is closer to the observed mean reach in '
                   f'{update["closer_to_observation"]} of {update["n_groups"]} subject-target '
                   f'groups (mean averaged DTW '
                   f'{100 * update["mean_to_observation_first_m"]:.2f} -> '
                   f'{100 * update["mean_to_observation_last_m"]:.2f} cm).')
    return out


def _number(value, digits=4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:.{digits}f}'


def _anova_markdown(tables: dict) -> list[str]:
    lines = ['| RV:factor | Sum Sq | Mean Sq | df | df resid | F | p | n |',
             '|---|---|---|---|---|---|---|---|']
    for name, table in tables.items():
        if not table:
            lines.append(f'| {name} | no variation or too few identified cases | | | | | | |')
        for row in table:
            lines.append(f'| {name}:{row["factor"]} | {_number(row["sum_sq"])} | '
                         f'{_number(row["mean_sq"])} | {row["df"]:.0f} | '
                         f'{row["df_resid"]:.0f} | {_number(row["F"], 2)} | '
                         f'{_number(row["p"])} | {row["n"]} |')
    return lines


def _single_markdown(tests: dict) -> list[str]:
    lines = ['| task | n | composite cm | ' + ' | '.join(f'{m} cm (p)' for m in BASIC_COSTS)
             + ' | no worse than all |', '|---' * (4 + len(BASIC_COSTS)) + '|']
    for task, block in tests.items():
        first = block[BASIC_COSTS[0]]
        cells = [f'{100 * block[m]["mean_single"]:.2f} ({block[m]["p"]:.1g})'
                 for m in BASIC_COSTS]
        lines.append(f'| {task} | {block["n"]} | {100 * first["mean_composite"]:.2f} | '
                     + ' | '.join(cells) + f' | {block["no_worse_than_all"]} |')
    return lines


def markdown(doc: dict) -> str:
    """Return the report page."""
    plan, board, real = doc['plan'], doc['board'], doc['real']
    rule, obs = plan['rule'], plan['observation']
    lines = ['# The understanding side: board study, Table 4, discomfort, Fig. 6 and 11', '',
             'Regenerated by `reach_study` (see `--help`); numbers in `study.json`; on a '
             'real cluster: [cluster.md](cluster.md).', '',
             "## Which of the paper's findings hold", '']
    lines += [f'- {f}' for f in doc['findings']]
    verdict = board['anova_verdict']
    fit = board['discomfort']
    rec = board['recovery']
    lines += ['', '## Board experiment (Sec. 5.1.1, Table 3, Fig. 5) with a planted rule', '',
              f'{board["n_ok"]} of {board["n_cases"]} synthetic reaches explained '
              f'(targets {plan["board_targets"]}, IOC radii {plan["ioc_radii"]}). Start '
              "postures: every combination of Table 3's level means; nine targets on a "
              'vertical board at 80 % of the arm length, 12 cm apart (the paper gives the '
              'spacing only in Fig. 5B). Planted rule: '
              f'`{rule["formula"]}` with beta = ({rule["beta1"]}, {rule["beta2"]}), '
              f'dyn_offset {rule["dyn_offset"]}, dyn_slope {rule["dyn_slope"]}, '
              f'variability {rule["variability"]}, enr_fraction {rule["enr_fraction"]}, '
              f'(HJ, JJ, Geo) split {rule["kinematic_split_hj_jj_geo"]}. Observation: white '
              f'noise {1000 * obs["noise_m"]:.1f} mm per axis on shoulder, elbow and wrist at '
              f'{obs["rate_hz"]:.0f} Hz, reach {obs["duration_s"]} s.', '',
              '![recovery](recovery.png)', '',
              '### Recovery per weight', '',
              'Error = recovered - planted contribution, both over the weights the case sees; '
              'identified: standard error <= 0.025 (Gauss-Newton covariance of the weights '
              'with the DTW path held fixed).', '',
              '| weight | identified | unseen | MAE identified | max abs identified | '
              'MAE all seen |', '|---|---|---|---|---|---|']
    for name, block in rec.items():
        lines.append(f'| {name} | {block["n_identified"]}/{block["n_cases"]} | '
                     f'{block["n_unseen"]} | {_number(block["mae"], 3)} | '
                     f'{_number(block["max_abs"], 3)} | {_number(block["mae_seen"], 3)} |')
    lines += ['', '### Table 4 on the recovered contributions (weighted by their precision)', '']
    lines += _anova_markdown(board['anova']['recovered'])
    lines += ['', f'Planted effects found at p < 0.01: {", ".join(verdict["found"]) or "none"}. '
              f'Missed: {", ".join(verdict["missed"]) or "none"}. Absent effects found at '
              f'p < 0.05: {", ".join(verdict["spurious"]) or "none"}. Target '
              f'{"met" if verdict["holds"] else "not met"}.', '',
              '### Table 4 on the planted contributions (control)', '']
    lines += _anova_markdown(board['anova']['planted'])
    lines += ['', '### Discomfort metric (eq. 13-16)', '',
              '| fit on | beta1* | beta2* | R^2 | n |', '|---|---|---|---|---|',
              f'| paper | {PAPER_BETA[0]} | {PAPER_BETA[1]} | | 108 |',
              f'| planted rule | {rule["beta1"]} | {rule["beta2"]} | | |']
    for label, key in (('planted contributions', 'planted'),
                       ('recovered contributions', 'recovered')):
        f = fit.get(key)
        if f:
            lines.append(f'| {label} | {f["beta1"]:.4f} | {f["beta2"]:.4f} | {f["r2"]:.3f} | '
                         f'{f["n"]} |')
    lines += ['', '![Fig. 8C/D](fig8_discomfort.png)', '',
              '### Composite vs single costs on the board', '']
    lines += _single_markdown(board['single_cost'])
    lines += ['', '## Real reaches (UE-ADL, dev subjects)', '',
              f'{real["n_ok"]} of {real["n_cases"]} cases (every trial and every per-target '
              f'mean of {", ".join(plan["subjects"])}, tasks {plan["tasks"]}, arms '
              f'{plan["sides"]}).', '', '![Fig. 6](fig6_real.png)', '',
              '### Fig. 6: composite vs single costs, per trial (Wilcoxon, one-sided)', '']
    lines += _single_markdown(real['single_cost_trials'])
    lines += ['', 'Per subject-target mean reach:', '']
    lines += _single_markdown(real['single_cost_means'])
    lines += ['', '### Identification on real trials', '',
              '| contribution | seen | identified | median se |', '|---|---|---|---|']
    for name, block in real['identification'].items():
        lines.append(f'| {name} | {block["n_seen"]}/{block["n_cases"]} | '
                     f'{block["n_identified"]} | {_number(block["median_se"], 3)} |')
    lines += ['', '### Table 4 on real trials (start angles in deg, linear; weighted)', '']
    lines += _anova_markdown(real['anova'])
    f = real['discomfort']
    lines += ['', 'Discomfort fit on real trials: '
              + (f'beta* = ({f["beta1"]:.4f}, {f["beta2"]:.4f}), R^2 = {f["r2"]:.3f}, '
                 f'n = {f["n"]}.' if f else 'too few identified trials.'),
              '', '## Fig. 11: the person GPR update', '',
              "Population GPR from the other dev subjects' per-target mean reaches, then the "
              "subject's trials added one at a time; the OCP reach of the predicted weights "
              "for the subject's mean reach against the population one (top) and the "
              'predicted contributions (bottom).', '', '![Fig. 11](fig11_gpr_update.png)', '']
    update = doc['gpr_update']
    if update['n_groups']:
        lines.append(f'Mean averaged DTW to the observed mean reach: '
                     f'{100 * update["mean_to_observation_first_m"]:.2f} cm with the population '
                     f'weights, {100 * update["mean_to_observation_last_m"]:.2f} cm after the '
                     f'last update (closer in {update["closer_to_observation"]} of '
                     f'{update["n_groups"]} groups); the updated reach differs from the '
                     f'population one by {100 * update["mean_to_population_last_m"]:.2f} cm.')
    timing = doc['timing']
    lines += ['', '## Time', '',
              f'Wall time {timing.get("total_s", math.nan):.0f} s on {timing.get("workers")} '
              f'worker(s) ({timing.get("scheduler")}); IOC cases run '
              f'{timing.get("n_run")}, CPU time of the cases '
              f'{timing.get("cpu_s", math.nan):.0f} s.', '']
    return '\n'.join(lines)


def json_ready(value):
    """Return ``value`` with every non-finite float replaced by None (strict JSON)."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_report(doc: dict, rows: dict, out: Path, updates: Sequence[dict]) -> list[Path]:
    """Write ``study.json``, ``study.md`` and the figures into ``out``; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [figures.recovery_figure(rows['board'], out / 'recovery.png')]
    panels = [('board, recovered', rows['board'], doc['board']['discomfort']['recovered']),
              ('real trials', rows['trials'], doc['real']['discomfort'])]
    paths.append(figures.discomfort_figure(panels, out / 'fig8_discomfort.png'))
    groups = []
    tests = doc['real']['single_cost_trials']
    for task in sorted({r['task'] for r in rows['trials']}):
        part = [r for r in rows['trials'] if r['task'] == task and 'dtw_composite_m' in r]
        groups.append((f'real trials, task {task}', part, tests.get(task, {})))
    board = [r for r in rows['board'] if 'dtw_composite_m' in r]
    groups.append(('board (synthetic)', board, doc['board']['single_cost'].get('all', {})))
    paths.append(figures.single_cost_figure(groups, out / 'fig6_real.png'))
    ok = [u for u in updates if u.get('status') == 'ok']
    paths.append(figures.gpr_update_figure(ok, out / 'fig11_gpr_update.png'))
    atomic_write_json(out / 'study.json', json_ready(doc))
    atomic_write_text(out / 'study.md', markdown(doc))
    return paths + [out / 'study.json', out / 'study.md']
