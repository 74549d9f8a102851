"""From stored IOC results to the study's findings: recovery, Table 4, eq. 16, Fig. 6.

Every function takes the rows of :func:`case_rows` (from the per-case results of
:func:`ioc_worker.batch.run_case`; board cases also carry ``board``) and returns JSON-ready
dicts; the report and the figures are drawn from these alone.

Table 4 and eq. 16 use every case that sees a weight, weighted by ``1 / (se^2 +
identified_se^2)``: an identified contribution counts fully, one known only to +-0.1 about
a twentieth, an unseen one not at all.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ioc_worker.costs import BASIC_COSTS
from reach_study.identify import GROUPS, identified_contributions, IdentifyConfig
from reach_study.statistics import anova_table, fit_discomfort, paired_test

RESPONSES = (*BASIC_COSTS, 'Dyn')
BOARD_FACTORS = ('q1S', 'q2S', 'q3S', 'T')
# Planted effects of the default rule: every weight but Enr depends on q1S, q2S and T.
PLANTED_FACTORS = ('q1S', 'q2S', 'T')
REAL_FACTORS = ('q1S', 'q2S', 'q3S', 'task', 'subject', 'side')
REAL_CATEGORICAL = ('task', 'subject', 'side')
SINGLE_MODELS = BASIC_COSTS


def _group_share(shares: dict, group: str) -> float:
    return float(sum(shares[name] for name in GROUPS[group]))


def case_rows(results: Sequence[dict], config: IdentifyConfig = IdentifyConfig()
              ) -> list[dict]:
    """One row per successful case: design, contributions, flags and planted shares.

    Recovered shares are over the weights the case sees (see
    :func:`reach_study.identify.identified_contributions`); ``<name>`` is the share if
    identified, else None, ``<name>_all`` the share whether identified or not; planted
    shares (``planted_<name>``) are renormalised over the same seen weights.
    """
    rows = []
    for r in results:
        cov = r.get('weight_covariance') or {}
        if r.get('status') != 'ok' or 'relative_covariance' not in cov:
            continue
        alpha = np.array([r['alpha'][c] for c in BASIC_COSTS])
        found = identified_contributions(alpha, cov['relative_covariance'], config)
        q_s, q_e = np.degrees(r['q_start_rad']), np.degrees(r['q_end_rad'])
        row = {'case_id': r['case_id'], 'subject': r['subject'], 'side': r['side'],
               'task': r['task'], 'q1S': float(q_s[0]), 'q2S': float(q_s[1]),
               'q3S': float(q_s[2]), 'q1E': float(q_e[0]), 'q_start_rad': r['q_start_rad'],
               'q_end_rad': r['q_end_rad'], 'unseen': found['unseen'],
               'averaged_dtw_m': r['averaged_dtw_m']}
        for name in RESPONSES + ('Kin',):
            share, se = found['share'][name], found['se'][name]
            row[f'{name}_all'] = share
            row[f'{name}_se'] = se
            row[f'{name}_identified'] = found['identified'][name]
            row[f'{name}_weight'] = (None if se is None
                                     else 1.0 / (se ** 2 + config.identified_se ** 2))
            row[name] = share if found['identified'][name] else None
        board = r.get('board')
        if board is not None:
            row.update(posture=board['posture'], T=board['target'], q1_level=board['q1_level'],
                       q2_level=board['q2_level'], q3_level=board['q3_level'])
            # Board factors are the design's levels (Table 4), not the measured angles.
            row.update(q1S=board['q1_level'], q2S=board['q2_level'], q3S=board['q3_level'])
            row['q1S_deg'], row['q2S_deg'] = float(q_s[0]), float(q_s[1])
            planted = np.array([board['planted'][c] for c in BASIC_COSTS])
            seen = [i for i, c in enumerate(BASIC_COSTS) if c not in found['unseen']]
            renormalised = np.zeros_like(planted)
            renormalised[seen] = planted[seen] / planted[seen].sum()
            truth = dict(zip(BASIC_COSTS, renormalised.tolist()))
            full = dict(zip(BASIC_COSTS, planted.tolist()))
            for name in BASIC_COSTS:
                row[f'planted_{name}'] = truth[name]
                row[f'planted_full_{name}'] = full[name]
            for group in GROUPS:
                row[f'planted_{group}'] = _group_share(truth, group)
                row[f'planted_full_{group}'] = _group_share(full, group)
        single = r.get('single_cost_comparison') or {}
        for model, errors in single.items():
            row[f'dtw_{model}_m'] = errors['end_effector_m']
            row[f'joint_{model}_rad'] = errors['joint_rad']
        rows.append(row)
    return rows


def recovery(rows: Sequence[dict]) -> dict:
    """Recovery error of every weight and of Dyn on the board cases.

    Per response: ``n_identified``, ``mae`` and ``max_abs`` over the identified cases
    (recovered share - planted share, both over the seen weights), ``mae_seen`` over every
    case that sees the weight, ``n_unseen`` and ``n_cases``.
    """
    out = {}
    for name in RESPONSES:
        seen = [r for r in rows if r[f'{name}_all'] is not None]
        ident = [r for r in seen if r[f'{name}_identified']]
        err_seen = np.array([r[f'{name}_all'] - r[f'planted_{name}'] for r in seen])
        err = np.array([r[name] - r[f'planted_{name}'] for r in ident])
        out[name] = {
            'n_cases': len(rows), 'n_unseen': len(rows) - len(seen),
            'n_identified': len(ident),
            'mae': float(np.mean(np.abs(err))) if len(err) else math.nan,
            'max_abs': float(np.max(np.abs(err))) if len(err) else math.nan,
            'mae_seen': float(np.mean(np.abs(err_seen))) if len(err_seen) else math.nan,
        }
    return out


def board_anova(rows: Sequence[dict]) -> dict:
    """Table 4 on the board: recovered (identified cases) and planted contributions."""
    tables = {'recovered': {}, 'planted': {}}
    for name in RESPONSES:
        tables['recovered'][name] = anova_table(rows, f'{name}_all', BOARD_FACTORS,
                                                BOARD_FACTORS, weight=f'{name}_weight')
        tables['planted'][name] = anova_table(rows, f'planted_full_{name}', BOARD_FACTORS,
                                              BOARD_FACTORS)
    return tables


def anova_verdict(tables: dict, planted_effects: dict) -> dict:
    """Whether the recovered ANOVA finds every planted effect and no absent one.

    ``planted_effects``: {response: factors the rule makes it depend on}. A planted effect
    counts as found at p < 0.01, an absent one as found at p < 0.05.
    """
    found, missed, spurious = [], [], []
    for name, table in tables['recovered'].items():
        for row in table:
            label = f'{name}:{row["factor"]}'
            if row['factor'] in planted_effects.get(name, ()):
                (found if row['p'] < 0.01 else missed).append(label)
            elif row['p'] < 0.05:
                spurious.append(label)
    untested = [f'{name}:{f}' for name, factors in planted_effects.items()
                for f in factors
                if not any(row['factor'] == f for row in tables['recovered'].get(name, []))]
    return {'found': found, 'missed': missed + untested, 'spurious': spurious,
            'holds': not missed and not spurious and not untested}


def planted_effects(enr_fraction: float) -> dict:
    """Factors each response depends on under the planted rule."""
    effects = {name: PLANTED_FACTORS for name in RESPONSES}
    if enr_fraction == 0.0:
        effects['Enr'] = ()
    return effects


def discomfort_fits(rows: Sequence[dict], key: str = 'Dyn_all',
                    weight: str | None = 'Dyn_weight') -> dict | None:
    """Eq. 16 on the cases whose ``key`` is not None, weighted; None if fewer than 4."""
    used = [r for r in rows if r.get(key) is not None]
    if len(used) < 4:
        return None
    return fit_discomfort(np.array([r['q_start_rad'] for r in used]),
                          np.array([r['q_end_rad'] for r in used]),
                          np.array([r[key] for r in used]),
                          None if weight is None else np.array([r[weight] for r in used]))


def board_discomfort(rows: Sequence[dict]) -> dict:
    """Eq. 16 fitted on the recovered and on the planted dynamics contributions."""
    return {'recovered': discomfort_fits(rows),
            'planted': discomfort_fits(rows, 'planted_full_Dyn', None)}


def single_cost_tests(rows: Sequence[dict]) -> dict:
    """Fig. 6: composite against each single cost, per task and pooled (Wilcoxon)."""
    out = {}
    tasks = sorted({r['task'] for r in rows})
    for task in [*tasks, 'all']:
        part = [r for r in rows if (task == 'all' or r['task'] == task)
                and 'dtw_composite_m' in r]
        if not part:
            continue
        composite = [r['dtw_composite_m'] for r in part]
        out[task] = {model: paired_test(composite, [r[f'dtw_{model}_m'] for r in part])
                     for model in SINGLE_MODELS}
        out[task]['no_worse_than_all'] = int(sum(
            all(r['dtw_composite_m'] <= r[f'dtw_{m}_m'] + 1e-5 for m in SINGLE_MODELS)
            for r in part))
        out[task]['n'] = len(part)
    return out


def real_anova(rows: Sequence[dict]) -> dict:
    """Table 4 on real reaches, factors start angles (linear), task, subject and arm."""
    factors = [f for f in REAL_FACTORS
               if f in REAL_CATEGORICAL or len({r[f] for r in rows}) > 1]
    return {name: anova_table(rows, f'{name}_all', factors, REAL_CATEGORICAL,
                              weight=f'{name}_weight') for name in RESPONSES}


def identification_summary(rows: Sequence[dict]) -> dict:
    """Per response: cases seeing it, cases identifying it, median standard error."""
    out = {}
    for name in RESPONSES + ('Kin',):
        se = [r[f'{name}_se'] for r in rows if r[f'{name}_se'] is not None]
        out[name] = {'n_cases': len(rows), 'n_seen': len(se),
                     'n_identified': int(sum(r[f'{name}_identified'] for r in rows)),
                     'median_se': float(np.median(se)) if se else math.nan}
    return out
