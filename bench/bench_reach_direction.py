"""The early-direction (lift) priors of the new-target component, fitted leave-one-subject-out.

For every UE-ADL reach window the displacement direction ``u(f)`` at travelled fractions
``f`` is compared with the final direction ``u_end`` (:func:`direction_offsets`). The
open-set priors model the vertical offset as ``b exp(-decay f)`` and the angular scatter
as ``theta exp(-decay f)``, ``theta`` split into a within-person part (around the person's
own mean offset, one per person and arm) and a between-person part. Per held-out subject
the constants are fitted on the other seven (least squares of ``log`` mean offset and of
``log`` RMS scatter against ``f``) and printed beside the defaults of
:class:`~hybrid_predictor.open_set.NewTargetConfig`, with the held-out subject's own RMS
scatter and the share of its offsets within twice the fitted scatter.

Run: ``.venv/bin/python bench/bench_reach_direction.py``
"""

import math

import numpy as np

from hybrid_predictor.open_set import _LIFT_FRACTIONS, direction_offsets, NewTargetConfig
from ioc_worker.ioc import reach_window
from reach_eval.ue_adl import load_person, load_subjects


def offsets_by_arm():
    """{(subject, side): [offsets (6, 3) per reach]} over every trial of the dataset."""
    out = {}
    for subject in sorted(load_subjects()):
        for trial in load_person(subject):
            valid = trial.valid_mask
            t = trial.t_s[valid] - trial.t_s[valid][0]
            wrist = trial.wrist_m[valid]
            first, last = reach_window(t, wrist)
            offsets = direction_offsets(wrist[first:last + 1])
            if offsets is not None:
                out.setdefault((subject, trial.side), []).append(offsets)
    return out


def fit(arms):
    """Return (b, decay, theta_within, theta_between) fitted on ``arms``' reaches."""
    every = np.concatenate([np.stack(v) for v in arms.values()])      # (r, 6, 3)
    mean_up = every[:, :, 2].mean(axis=0)                               # (6,)
    slope, intercept = np.polyfit(_LIFT_FRACTIONS, np.log(np.maximum(mean_up, 1e-6)), 1)
    decay = -slope
    within = np.concatenate([(np.stack(v) - np.stack(v).mean(axis=0)) for v in arms.values()])
    grow = np.exp(decay * _LIFT_FRACTIONS)
    rms_within = np.sqrt((np.linalg.norm(within, axis=2) ** 2).mean(axis=0)) * grow
    rms_all = np.sqrt((np.linalg.norm(every - [0.0, 0.0, 1.0] * (
        math.exp(intercept) * np.exp(-decay * _LIFT_FRACTIONS))[:, None], axis=2) ** 2
        ).mean(axis=0)) * grow
    theta_within = float(np.mean(rms_within))
    theta_between = math.sqrt(max(float(np.mean(rms_all)) ** 2 - theta_within ** 2, 0.0))
    return math.exp(intercept), decay, theta_within, theta_between


def main():
    arms = offsets_by_arm()
    subjects = sorted({s for s, _ in arms})
    config = NewTargetConfig()
    print(f'{sum(len(v) for v in arms.values())} reaches, {len(arms)} arms; defaults: lift '
          f'{config.lift_prior[2]:.2f} rad up, decay {config.lift_decay:.2f}, scatter within '
          f'{config.lift_scatter_prior_rad:.2f} rad, between {config.lift_between_rad:.2f} rad')
    print('| held out | b | decay | theta within | theta between | its own RMS scatter at '
          'f = 0 | its offsets within 2 theta |')
    print('|---|---|---|---|---|---|---|')
    for held in subjects:
        train = {k: v for k, v in arms.items() if k[0] != held}
        b, decay, within, between = fit(train)
        own = np.concatenate([np.stack(v) for k, v in arms.items() if k[0] == held])
        lift = np.array([0.0, 0.0, b])[None, None, :] * np.exp(
            -decay * _LIFT_FRACTIONS)[None, :, None]
        angles = np.linalg.norm(own - lift, axis=2) * np.exp(decay * _LIFT_FRACTIONS)
        total = math.hypot(within, between)
        print(f'| {held} | {b:.2f} | {decay:.2f} | {within:.2f} | {between:.2f} | '
              f'{np.sqrt((angles ** 2).mean()):.2f} | {np.mean(angles <= 2 * total):.2f} |')


if __name__ == '__main__':
    main()
