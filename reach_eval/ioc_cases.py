"""The UE-ADL reaches as IOC cases: every trial, or each person's per-target mean."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from ioc_worker.batch import IocCase
from ioc_worker.ioc import reach_window
from reach_eval.ue_adl import load_person, load_subjects, SubjectInfo


def _arm_kwargs(info: SubjectInfo, side: str) -> dict:
    return {'height_m': info.height_m, 'mass_kg': info.mass_kg,
            'sex': 'F' if info.gender == 'F' else 'M',
            'upper_arm_m': info.upper_arm_m[side], 'forearm_m': info.forearm_m[side]}


def trial_cases(root: Path | str | None = None, subjects: Iterable[str] | None = None,
                tasks: Iterable[str] = ('F', 'A'), sides: Iterable[str] = ('R', 'L'),
                per_target_mean: bool = False, n_mean_samples: int = 101) -> list[IocCase]:
    """Cases of the UE-ADL dataset: every reaching trial, or each person's per-target mean.

    Parameters
    ----------
    root : path, optional
        Dataset folder (default: :func:`reach_eval.ue_adl.default_dataset_root`).
    subjects : iterable of str, optional
        Default: all.
    tasks, sides : iterable of str
    per_target_mean : bool
        One case per (subject, side, task): the mean of its trials' reaches, each
        resampled to ``n_mean_samples`` points over its own duration (time-normalised)
        and placed on the mean duration, as the paper averages trajectories (Sec. 5.1.2).
    n_mean_samples : int

    Returns
    -------
    list of IocCase
    """
    infos = load_subjects(root)
    chosen = sorted(infos) if subjects is None else [s.upper() for s in subjects]
    tasks, sides = tuple(tasks), tuple(sides)
    cases = []
    for subject in chosen:
        trials = [t for t in load_person(subject, root)
                  if t.task in tasks and t.side in sides]
        if not per_target_mean:
            for trial in trials:
                valid = trial.valid_mask
                t = trial.t_s[valid]
                positions = (trial.shoulder_m[valid], trial.elbow_m[valid],
                             trial.wrist_m[valid])
                cases.append(IocCase(
                    case_id=f'{subject}_{trial.name}', subject=subject, side=trial.side,
                    task=trial.task, t_s=t, shoulder_m=positions[0], elbow_m=positions[1],
                    wrist_m=positions[2], window=None,
                    arm=_arm_kwargs(infos[subject], trial.side)))
            continue
        for task in tasks:
            for side in sides:
                group = [t for t in trials if t.task == task and t.side == side]
                if group:
                    cases.append(_mean_case(subject, side, task, group, infos[subject],
                                            n_mean_samples))
    return cases


def _mean_case(subject, side, task, trials, info, n_samples) -> IocCase:
    reaches, durations = [], []
    for trial in trials:
        valid = trial.valid_mask
        t = trial.t_s[valid]
        joints = [trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]]
        first, last = reach_window(t, joints[2])
        grid = np.linspace(t[first], t[last], n_samples)
        reaches.append([np.stack([np.interp(grid, t, j[:, i]) for i in range(3)], axis=1)
                        for j in joints])
        durations.append(t[last] - t[first])
    mean = [np.mean([r[j] for r in reaches], axis=0) for j in range(3)]
    duration = float(np.mean(durations))
    return IocCase(
        case_id=f'{subject}_{task}{side}_mean', subject=subject, side=side, task=task,
        t_s=np.linspace(0.0, duration, n_samples), shoulder_m=mean[0], elbow_m=mean[1],
        wrist_m=mean[2], window=(0, n_samples - 1), arm=_arm_kwargs(info, side))
