"""What an IOC result identifies: cost contributions with standard errors and flags.

The IOC's alpha* (eq. 2, normalised to sum 1) mixes what the observation pins down with
what it does not see at all: a cost that leaves the optimal reach unchanged (absolute work
equals the change of potential energy while the joint power keeps its sign) keeps its
weight at the optimiser's start, and through the normalisation it shifts every other
share. From the Gauss-Newton covariance of the weights relative to the largest one
(:func:`ioc_worker.ioc.weight_covariance`) this module

- drops from the normalisation the weights the wrist does not see (standard error of the
  share above ``unseen_se``), one at a time, the least seen first;
- normalises the others to sum 1 (the contributions) and gives each its standard error;
- flags a contribution as identified when its standard error is at most ``identified_se``;
- does the same for sums of contributions, such as Dyn = TC + Enr (Table 4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ioc_worker.costs import BASIC_COSTS
from reach_common.settings import check_settings, setting
from reach_study.errors import StudyError

# Sums of contributions the study reports besides the five costs (Table 4: Dyn).
GROUPS = {'Dyn': ('TC', 'Enr'), 'Kin': ('HJ', 'JJ')}


@dataclass(frozen=True)
class IdentifyConfig:
    """Thresholds of the identifiability rule, in units of a contribution (a share)."""

    identified_se: float = setting(0.025, 'Largest standard error of an identified '
                                          'contribution (2 se = 0.05)', low=0.0,
                                   low_open=True)
    unseen_se: float = setting(0.25, 'Standard error above which a weight is taken as '
                                     'unseen and left out of the normalisation',
                               low=0.0, low_open=True)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`StudyError` naming the first bad one."""
        check_settings(self, StudyError, 'identify.')


def _share_covariance(relative: np.ndarray, cov_relative: np.ndarray,
                      members: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Shares over ``members`` (zero elsewhere) and their covariance (5 x 5)."""
    total = relative[members].sum()
    share = np.zeros_like(relative)
    share[members] = relative[members] / total
    gradient = np.zeros((len(relative), len(relative)))
    for i in members:
        for k in members:
            gradient[i, k] = (float(i == k) - share[i]) / total
    return share, gradient @ cov_relative @ gradient.T


def identified_contributions(alpha, relative_covariance,
                             config: IdentifyConfig = IdentifyConfig()) -> dict:
    """Contributions an IOC result identifies, with standard errors and flags.

    Parameters
    ----------
    alpha : array_like, shape (5,)
        alpha*, ``BASIC_COSTS`` order (any positive scale).
    relative_covariance : array_like, shape (5, 5)
        Covariance of alpha* / max(alpha*) (``weight_covariance``'s
        ``relative_covariance``).
    config : IdentifyConfig

    Returns
    -------
    dict
        ``share`` {name: contribution among the seen weights, None if unseen}, ``se``
        {name: its standard error, None if unseen}, ``identified`` {name: bool}, and the
        same three for :data:`GROUPS` (a group is unseen if all its members are), and
        ``unseen`` (the names left out of the normalisation).
    """
    a = np.asarray(alpha, dtype=float)
    cov = np.asarray(relative_covariance, dtype=float)
    if a.shape != (len(BASIC_COSTS),) or cov.shape != (len(a), len(a)) or a.max() <= 0:
        msg = f'expected 5 weights and a 5 x 5 covariance, got {a.shape} and {cov.shape}'
        raise StudyError(msg)
    relative = a / a.max()
    fixed = int(np.argmax(relative))
    members = list(range(len(a)))
    while True:
        share, share_cov = _share_covariance(relative, cov, members)
        se = np.sqrt(np.maximum(np.diag(share_cov), 0.0))
        candidates = [i for i in members if i != fixed and se[i] > config.unseen_se]
        if not candidates:
            break
        members.remove(max(candidates, key=lambda i: se[i]))
    out = {'share': {}, 'se': {}, 'identified': {},
           'unseen': [BASIC_COSTS[i] for i in range(len(a)) if i not in members]}
    for i, name in enumerate(BASIC_COSTS):
        seen = i in members
        out['share'][name] = float(share[i]) if seen else None
        out['se'][name] = float(se[i]) if seen else None
        out['identified'][name] = bool(seen and se[i] <= config.identified_se)
    for group, names in GROUPS.items():
        index = [BASIC_COSTS.index(n) for n in names if BASIC_COSTS.index(n) in members]
        if not index:
            out['share'][group] = out['se'][group] = None
            out['identified'][group] = False
            continue
        value = float(share[index].sum())
        spread = float(np.sqrt(max(share_cov[np.ix_(index, index)].sum(), 0.0)))
        out['share'][group] = value
        out['se'][group] = spread
        out['identified'][group] = spread <= config.identified_se
    return out
