"""The study's figures (matplotlib, Agg): recovery, Fig. 6, Fig. 8C/D and Fig. 11."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ioc_worker.costs import BASIC_COSTS
from reach_study.board import discomfort
from reach_study.statistics import line_fit

DPI = 90
MODELS = ('composite', *BASIC_COSTS)


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)
    return path


def recovery_figure(rows: Sequence[dict], path: Path) -> Path:
    """Planted against recovered contribution per weight and Dyn (board study)."""
    plt = _pyplot()
    names = (*BASIC_COSTS, 'Dyn')
    fig, axes = plt.subplots(2, 3, figsize=(9, 6))
    for ax, name in zip(axes.ravel(), names):
        for identified, style in ((True, {'color': 'C0'}),
                                  (False, {'facecolors': 'none', 'edgecolors': 'C3'})):
            part = [r for r in rows if r[f'{name}_all'] is not None
                    and r[f'{name}_identified'] == identified]
            ax.scatter([r[f'planted_{name}'] for r in part],
                       [r[f'{name}_all'] for r in part], s=14,
                       label='identified' if identified else 'not identified', **style)
        top = max([0.05] + [r[f'{name}_all'] or 0 for r in rows]
                  + [r[f'planted_{name}'] for r in rows])
        ax.plot([0, top], [0, top], 'k-', lw=0.8)
        ax.set_title(name)
        ax.set_xlabel('planted contribution')
        ax.set_ylabel('recovered contribution')
    axes[0, 0].legend(fontsize=8)
    fig.suptitle('Board study: IOC recovery of the planted weights')
    return _save(fig, path)


def _ellipse(ax, x, y, color):
    """Draw the 2-sigma ellipse of the (x, y) covariance about the mean."""
    cov = np.cov(np.vstack([x, y]))
    values, vectors = np.linalg.eigh(cov)
    angle = np.linspace(0.0, 2.0 * np.pi, 100)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    points = vectors @ (2.0 * np.sqrt(np.maximum(values, 0.0))[:, None] * circle)
    ax.plot(np.mean(x) + points[0], np.mean(y) + points[1], '--', color=color, lw=1)


def discomfort_figure(panels: Sequence[tuple[str, Sequence[dict], dict | None]],
                      path: Path) -> Path:
    """Fig. 8C/D: discomfort (eq. 13 at beta*) against Dyn and Kin, line and ellipse.

    ``panels``: (title, rows, fit) per row of the figure; ``fit`` from
    :func:`reach_study.statistics.fit_discomfort` on Dyn.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(len(panels), 2, figsize=(9, 3.6 * len(panels)), squeeze=False)
    for (title, rows, fit), row_axes in zip(panels, axes):
        for ax, key, label in zip(row_axes, ('Dyn', 'Kin'),
                                  ('dynamics (TC + Enr)', 'kinematics (HJ + JJ)')):
            used = [r for r in rows if r.get(f'{key}_all') is not None]
            if fit is None or len(used) < 3:
                ax.set_title(f'{title}: too few cases')
                continue
            dis = discomfort(np.array([r['q_start_rad'] for r in used]),
                             np.array([r['q_end_rad'] for r in used]),
                             fit['beta1'], fit['beta2'])
            c = np.array([r[f'{key}_all'] for r in used])
            weight = np.array([r[f'{key}_weight'] for r in used])
            ident = np.array([r[f'{key}_identified'] for r in used], dtype=bool)
            ax.scatter(dis[ident], c[ident], s=12, color='C0', label='identified')
            ax.scatter(dis[~ident], c[~ident], s=12, facecolors='none', edgecolors='C7',
                       label='not identified')
            offset, slope, r2 = line_fit(dis, c, weight)
            line = np.linspace(dis.min(), dis.max(), 2)
            ax.plot(line, offset + slope * line, 'r-', label=f'weighted fit, R^2 = {r2:.2f}')
            _ellipse(ax, dis, c, 'C2')
            ax.set_xlabel(f'Dis (beta* = {fit["beta1"]:.2f}, {fit["beta2"]:.2f})')
            ax.set_ylabel(f'{label} contribution')
            ax.set_title(f'{title}: {key}')
            ax.legend(fontsize=8)
    return _save(fig, path)


def single_cost_figure(groups: Sequence[tuple[str, Sequence[dict], dict]], path: Path) -> Path:
    """Fig. 6: mean averaged DTW of the composite and each single-cost model, cm.

    ``groups``: (title, rows, tests) with tests from
    :func:`reach_study.analysis.single_cost_tests` for that group.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(groups), figsize=(3.6 * len(groups), 3.6), squeeze=False)
    for ax, (title, rows, tests) in zip(axes[0], groups):
        values = [[100 * r[f'dtw_{m}_m'] for r in rows] for m in MODELS]
        ax.bar(range(len(MODELS)), [np.mean(v) for v in values],
               yerr=[np.std(v) for v in values], color=['C3'] + ['C0'] * len(BASIC_COSTS),
               capsize=3)
        ax.set_xticks(range(len(MODELS)))
        ax.set_xticklabels(['comp.', *BASIC_COSTS], fontsize=8)
        for i, model in enumerate(BASIC_COSTS, start=1):
            p = tests.get(model, {}).get('p', float('nan'))
            ax.text(i, np.mean(values[i]) + np.std(values[i]), f'{p:.0e}', ha='center',
                    va='bottom', fontsize=6, rotation=90)
        ax.set_ylabel('averaged DTW, end effector (cm)')
        ax.set_title(f'{title} (n = {len(rows)})', fontsize=9)
    fig.suptitle('Composite vs single-cost models (Wilcoxon p above the bars)', fontsize=10)
    return _save(fig, path)


def gpr_update_figure(updates: Sequence[dict], path: Path) -> Path:
    """Fig. 11: per target, distance to the population reach and contributions by update."""
    plt = _pyplot()
    targets = sorted({(u['task'], u['side']) for u in updates})
    fig, axes = plt.subplots(2, max(1, len(targets)), figsize=(3.4 * max(1, len(targets)), 6.4),
                             squeeze=False)
    for column, (task, side) in enumerate(targets):
        group = sorted((u for u in updates if (u['task'], u['side']) == (task, side)),
                       key=lambda u: u['subject'])
        top, bottom = axes[0, column], axes[1, column]
        for i, update in enumerate(group):
            steps = update['steps']
            top.plot([s['n_reaches'] for s in steps],
                     [100 * s['to_population_m'] for s in steps], 'o-', ms=3,
                     label=update['subject'])
            width = 0.8 / len(group)
            base = np.zeros(len(steps))
            x = np.array([s['n_reaches'] for s in steps]) + (i - len(group) / 2) * width
            for k, name in enumerate(BASIC_COSTS):
                share = np.array([s['alpha'][name] for s in steps])
                bottom.bar(x, share, width, bottom=base, color=f'C{k}',
                           label=name if i == 0 else None, edgecolor='white', lw=0.3)
                base += share
        top.set_title(f'{task}{side}: OCP reach vs population', fontsize=9)
        top.set_xlabel('reaches added')
        top.set_ylabel('averaged DTW (cm)')
        top.legend(fontsize=7)
        bottom.set_title(f'{task}{side}: predicted contributions', fontsize=9)
        bottom.set_xlabel('reaches added (one bar per subject)')
        bottom.set_ylim(0, 1)
    if targets:
        axes[1, 0].legend(fontsize=7, loc='lower left')
    else:
        axes[0, 0].set_title('no subject with both own and population reaches')
    return _save(fig, path)
