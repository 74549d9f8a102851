"""Statistics of the study: Table 4's N-way ANOVA, the discomfort fit (eq. 13-16), Fig. 6.

The ANOVA is statsmodels' ``anova_lm`` (type II sums of squares: the cases that see a
weight need not be balanced) on a weighted least-squares model of one response, each case
weighted by the precision of its contribution, so that a weight the IOC did not pin down
hardly counts; the paired test of Fig. 6 is scipy's Wilcoxon signed-rank test.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
from scipy.optimize import minimize
from scipy.stats import wilcoxon

from reach_study.board import discomfort
from reach_study.errors import StudyError

# The paper's optimum of eq. 16 (Sec. 5.1.3.3), and the box the search stays in: where
# the q1S term of eq. 13 explains nothing, R^2 grows without bound in beta.
PAPER_BETA = (0.8150, -0.4477)
BETA_BOUND = 10.0


def anova_table(rows: Sequence[Mapping], response: str, factors: Sequence[str],
                categorical: Sequence[str], weight: str | None = None) -> list[dict]:
    """N-way ANOVA of one response on main effects (Table 4's layout).

    Parameters
    ----------
    rows : sequence of mappings
        One per case, with the response and every factor; rows whose response is None or
        not finite are left out.
    response : str
    weight : str, optional
        Column of the case weights (weighted least squares); None: equal weights.
    factors : sequence of str
        Column names; those in ``categorical`` enter as categories ``C(name)``, the others
        as linear covariates.
    categorical : sequence of str

    Returns
    -------
    list of dict
        Per factor: ``factor``, ``sum_sq``, ``mean_sq``, ``df``, ``df_resid``, ``F``, ``p``
        and ``n`` (cases used); empty if too few cases or no variation.
    """
    import pandas as pd
    from statsmodels.formula.api import wls
    from statsmodels.stats.anova import anova_lm
    used = [r for r in rows if r.get(response) is not None
            and math.isfinite(float(r[response]))]
    frame = pd.DataFrame({'y': [float(r[response]) for r in used],
                          **{f: [r[f] for r in used] for f in factors}})
    terms = [f'C({f})' if f in categorical else f for f in factors]
    present = [t for t, f in zip(terms, factors) if frame[f].nunique() > 1]
    n_params = 1 + sum(frame[f].nunique() - 1 if f in categorical else 1
                       for t, f in zip(terms, factors) if t in present)
    if not present or len(frame) <= n_params or frame['y'].std() == 0.0:
        return []
    # Weights of mean 1: Sum Sq stays in the response's units squared, as in Table 4.
    weights = np.ones(len(frame)) if weight is None else np.array(
        [float(r[weight]) for r in used])
    weights = weights / weights.mean()
    model = wls('y ~ ' + ' + '.join(present), data=frame, weights=weights).fit()
    table = anova_lm(model, typ=2)
    df_resid = float(table.loc['Residual', 'df'])
    out = []
    for term, factor in zip(terms, factors):
        if term not in table.index:
            continue
        row = table.loc[term]
        out.append({'factor': factor, 'sum_sq': float(row['sum_sq']),
                    'mean_sq': float(row['sum_sq'] / row['df']), 'df': float(row['df']),
                    'df_resid': df_resid, 'F': float(row['F']), 'p': float(row['PR(>F)']),
                    'n': len(frame)})
    return out


def line_fit(x, y, weights=None) -> tuple[float, float, float]:
    """Return (theta1, theta2, R^2) of the least-squares line y = theta1 + theta2 x.

    Eq. 14 and 15; with ``weights``, the weighted line and weighted R^2 (equal weights give
    the paper's).
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    w = np.ones_like(x) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mx, my = w @ x, w @ y
    sxx, syy, sxy = w @ (x - mx) ** 2, w @ (y - my) ** 2, w @ ((x - mx) * (y - my))
    if sxx == 0.0 or syy == 0.0:
        return float(my), 0.0, 0.0
    theta2 = sxy / sxx
    return float(my - theta2 * mx), float(theta2), float(sxy * sxy / (sxx * syy))


def fit_discomfort(q_start_rad: np.ndarray, q_end_rad: np.ndarray,
                   contribution: np.ndarray, weights: np.ndarray | None = None,
                   start: Sequence[float] = PAPER_BETA) -> dict:
    """Eq. 16: the (beta1, beta2) of eq. 13 that maximise R^2 of C ~ Dis (eq. 14-15).

    Parameters
    ----------
    q_start_rad, q_end_rad : ndarray, shape (n, 3)
    contribution : ndarray, shape (n,)
        The dynamics contribution C_i of each case.
    weights : ndarray, shape (n,), optional
        Case weights of the line and of R^2 (default equal, as the paper).
    start : (float, float)
        Start of the search (default: the paper's optimum).

    Returns
    -------
    dict
        ``beta1``, ``beta2``, ``r2``, ``theta1``, ``theta2`` (the line of eq. 14), ``n`` and
        ``at_bound`` (a beta at +-BETA_BOUND: the maximum is not inside the box).
    """
    q_s, q_e = np.asarray(q_start_rad, dtype=float), np.asarray(q_end_rad, dtype=float)
    c = np.asarray(contribution, dtype=float)
    if len(c) < 4 or q_s.shape != (len(c), 3) or q_e.shape != (len(c), 3):
        msg = f'need >= 4 cases with (n, 3) postures, got {len(c)} and {q_s.shape}'
        raise StudyError(msg)

    def loss(beta):
        return -line_fit(discomfort(q_s, q_e, beta[0], beta[1]), c, weights)[2]

    best = minimize(loss, np.asarray(start, dtype=float), method='Nelder-Mead',
                    bounds=[(-BETA_BOUND, BETA_BOUND)] * 2,
                    options={'xatol': 1e-6, 'fatol': 1e-12, 'maxiter': 4000})
    beta = best.x
    theta1, theta2, r2 = line_fit(discomfort(q_s, q_e, beta[0], beta[1]), c, weights)
    return {'beta1': float(beta[0]), 'beta2': float(beta[1]), 'r2': r2,
            'theta1': theta1, 'theta2': theta2, 'n': int(len(c)),
            'at_bound': bool(np.any(np.abs(beta) >= BETA_BOUND - 1e-6))}


def paired_test(composite: Sequence[float], single: Sequence[float]) -> dict:
    """Wilcoxon signed-rank test of composite against one single-cost model (Fig. 6).

    Returns ``n``, the means, the median difference (composite - single), the number of
    cases where the composite is no worse (within 0.01 mm), ``statistic`` and the
    one-sided ``p`` (alternative: the composite's error is smaller).
    """
    a, b = np.asarray(composite, dtype=float), np.asarray(single, dtype=float)
    diff = a - b
    out = {'n': int(len(a)), 'mean_composite': float(np.mean(a)) if len(a) else math.nan,
           'mean_single': float(np.mean(b)) if len(b) else math.nan,
           'median_difference': float(np.median(diff)) if len(a) else math.nan,
           'no_worse': int(np.sum(diff <= 1e-5)), 'statistic': math.nan, 'p': math.nan}
    if len(a) >= 2 and np.any(np.abs(diff) > 0):
        test = wilcoxon(a, b, alternative='less', zero_method='zsplit')
        out.update(statistic=float(test.statistic), p=float(test.pvalue))
    return out
