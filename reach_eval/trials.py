"""The reach trials of the prediction experiment (paper Sec. 5.2.2.1) and their cuts.

A trial is cut to its reach window, onset..offset of :func:`ioc_worker.ioc.reach_window`
(wrist speed above 0.05 m/s, the dataset README's definition), rows with a missing joint
dropped first, times re-zeroed at the onset. For a fraction ``f`` observed the cut is
sample ``c = round(f * (n - 1))`` of the window: the prefix is samples ``0..c``, the
observed remainder ``c + 1 .. n - 1``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ioc_worker.ioc import reach_window
from reach_eval.errors import EvaluationError
from reach_eval.ue_adl import default_dataset_root, load_person, load_subjects, Trial

POINTS = ('shoulder', 'elbow', 'wrist')
# Points whose prediction is scored, and their indices into POINTS.
SCORED_POINTS = ('elbow', 'wrist')
SCORED_INDICES = (1, 2)


@dataclass(frozen=True, eq=False)
class ReachTrial:
    """The reach window of one trial (onset..offset), times from the onset.

    Attributes
    ----------
    subject, side, task : str
    index : int
        Repetition k in recorded order (1-based).
    t_s : numpy.ndarray, shape (n,)
        Times since the onset, s (0 first, strictly increasing).
    joints_m : numpy.ndarray, shape (n, 3, 3)
        Shoulder, elbow, wrist positions per sample, world frame, m.

    """

    subject: str
    side: str
    task: str
    index: int
    t_s: NDArray[np.float64]
    joints_m: NDArray[np.float64]

    @property
    def duration_s(self) -> float:
        """Onset-to-offset duration, s."""
        return float(self.t_s[-1])

    @property
    def flat_m(self) -> NDArray[np.float64]:
        """Positions as ProMP coordinates (shoulder xyz, elbow xyz, wrist xyz), (n, 9) m."""
        return self.joints_m.reshape(self.t_s.size, 9)

    def cut_index(self, fraction: float) -> int:
        """Return the last prefix sample for ``fraction`` of the window observed."""
        if not 0.0 < fraction < 1.0:
            msg = f'fraction: expected a value in (0, 1), got {fraction!r}'
            raise EvaluationError(msg)
        n = self.t_s.size
        return int(min(max(round(fraction * (n - 1)), 2), n - 2))


def reach_trial(trial: Trial, index: int | None = None) -> ReachTrial:
    """Cut a dataset trial to its reach window (rows with a missing joint dropped first)."""
    valid = trial.valid_mask
    t = trial.t_s[valid]
    joints = np.stack([trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]],
                      axis=1)
    first, last = reach_window(t, joints[:, 2])
    if last - first < 10:
        msg = f'{trial.subject} {trial.name}: expected a reach window of >= 10 samples'
        raise EvaluationError(msg)
    return ReachTrial(trial.subject, trial.side, trial.task,
                      trial.index if index is None else index,
                      t[first:last + 1] - t[first], joints[first:last + 1].copy())


def load_sequences(root: Path | str | None = None, subjects: Iterable[str] | None = None
                   ) -> dict[tuple[str, str, str], list[ReachTrial]]:
    """Load the UE-ADL trials as sequences per (subject, side, task) in recorded order.

    Returns
    -------
    dict
        ``(subject, side, task) -> [ReachTrial k = 1, 2, ...]``.

    """
    root = default_dataset_root() if root is None else Path(root)
    names = list(load_subjects(root)) if subjects is None else list(subjects)
    sequences: dict[tuple[str, str, str], list[ReachTrial]] = {}
    for subject in names:
        for trial in load_person(subject, root):
            key = (subject, trial.side, trial.task)
            seq = sequences.setdefault(key, [])
            seq.append(reach_trial(trial, len(seq) + 1))
    return sequences
