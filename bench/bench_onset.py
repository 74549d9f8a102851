"""Onset detection of the online segmenter on every UE-ADL reach, tuned leave-one-subject-out.

For each trial of the dataset (8 subjects, both arms, both tasks) the samples go one by one
into :class:`OnlineSegmenter`. The movement running at the reach window's onset
(:func:`ioc_worker.ioc.reach_window`, speed above 0.05 m/s), or else the first one detected
after it, gives the latency (detection time minus that onset; negative when the hand set
off slowly before it); a movement that ends or is cancelled before the onset is a false
start. A grid of (filter window,
onset speed, time above it) is scored per subject; for each subject the setting is chosen
on the other seven (the lowest p90 latency among those with at most ``--max-false`` false
starts per reach) and reported on the subject itself, with the worst subject last.

Run: ``.venv/bin/python bench/bench_onset.py [--max-false 0.03]``
"""

import argparse
import dataclasses
import itertools

import numpy as np

from hybrid_predictor.segmentation import MovementStarted, OnlineSegmenter, SegmentationConfig
from ioc_worker.ioc import reach_window
from reach_eval.ue_adl import load_person, load_subjects

SPEEDS_MPS = (0.03, 0.04, 0.05, 0.06, 0.08, 0.10)
ABOVE_S = (0.01, 0.02, 0.05)


def reaches():
    """(subject, t (n,), joints (n, 3, 3), onset time) of every trial."""
    out = []
    for subject in sorted(load_subjects()):
        for trial in load_person(subject):
            valid = trial.valid_mask
            t = trial.t_s[valid] - trial.t_s[valid][0]
            joints = np.stack([trial.shoulder_m[valid], trial.elbow_m[valid],
                               trial.wrist_m[valid]], axis=1)
            first, _ = reach_window(t, joints[:, 2])
            out.append((subject, t, joints, float(t[first])))
    return out


def config_for(window, speed, above_s):
    base = SegmentationConfig()
    return dataclasses.replace(base, filter_window=window, onset_speed_mps=speed,
                               onset_min_duration_s=above_s,
                               backdate_speed_mps=min(base.backdate_speed_mps, speed),
                               end_speed_mps=min(base.end_speed_mps, speed))


def movements(config, t, joints):
    """Return (detection time, end or drop time) of every detected movement, s."""
    segmenter = OnlineSegmenter(config)
    found = []
    for t_s, posture in zip(t, joints):
        for event in segmenter.push(t_s, *posture):
            if isinstance(event, MovementStarted):
                found.append([event.t_detected_s, np.inf])
            elif found and found[-1][1] == np.inf:
                found[-1][1] = t_s
    return found


def score(config, data):
    """Per subject: latencies after the onset (s) and false starts."""
    out = {}
    for subject, t, joints, onset in data:
        latencies, false = out.setdefault(subject, ([], [0]))
        found = movements(config, t, joints)
        false[0] += sum(1 for _, gone in found if gone <= onset)
        valid = [detected for detected, gone in found if gone > onset]
        latencies.append(valid[0] - onset if valid else np.inf)
    return out


def summary(per_subject, subjects):
    lat = np.concatenate([per_subject[s][0] for s in subjects])
    false = sum(per_subject[s][1][0] for s in subjects)
    return {'median_ms': 1e3 * np.median(lat), 'p90_ms': 1e3 * np.percentile(lat, 90),
            'max_ms': 1e3 * lat.max(), 'false_per_reach': false / lat.size,
            'missed': int(np.sum(~np.isfinite(lat))), 'n': lat.size}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--max-false', type=float, default=0.03,
                        help='largest false starts per reach a chosen setting may have')
    parser.add_argument('--filters', type=int, nargs='+', default=[9],
                        help='filter windows to try (samples; default %(default)s: shorter '
                             'ones detect earlier but the end detection that shares the '
                             'filter gets noisier)')
    args = parser.parse_args()
    data = reaches()
    subjects = sorted({d[0] for d in data})
    grid = list(itertools.product(args.filters, SPEEDS_MPS, ABOVE_S))
    scores = {g: score(config_for(*g), data) for g in grid}
    default = SegmentationConfig()
    base = score(default, data)
    print(f'{len(data)} reaches of {len(subjects)} subjects; {len(grid)} settings')
    print(f'defaults (window {default.filter_window}, {default.onset_speed_mps} m/s, '
          f'{default.onset_min_duration_s} s): {fmt(summary(base, subjects))}')
    rows = []
    for held in subjects:
        train = [s for s in subjects if s != held]
        allowed = [g for g in grid
                   if summary(scores[g], train)['false_per_reach'] <= args.max_false]
        best = min(allowed, key=lambda g: (summary(scores[g], train)['p90_ms'],
                                           summary(scores[g], train)['false_per_reach']))
        result = summary(scores[best], [held])
        rows.append((held, best, result))
        print(f'{held}: chosen on the others: window {best[0]}, {best[1]} m/s for {best[2]} s'
              f' -> {fmt(result)}')
    worst = max(rows, key=lambda r: r[2]['p90_ms'])
    pooled = {'median_ms': np.median([r[2]['median_ms'] for r in rows]),
              'max_ms': max(r[2]['max_ms'] for r in rows),
              'false': sum(r[2]['false_per_reach'] * r[2]['n'] for r in rows)}
    print(f'held-out pooled: median of subject medians {pooled["median_ms"]:.0f} ms, max '
          f'{pooled["max_ms"]:.0f} ms, false starts {pooled["false"]:.0f} of {len(data)}')
    print(f'worst subject (p90): {worst[0]}: {fmt(worst[2])}')
    every = summary(scores[max(set(r[1] for r in rows), key=[r[1] for r in rows].count)],
                    subjects)
    print(f'most chosen setting on all subjects: {fmt(every)}')


def fmt(s):
    return (f'latency median {s["median_ms"]:.0f} ms, p90 {s["p90_ms"]:.0f} ms, max '
            f'{s["max_ms"]:.0f} ms; false starts {s["false_per_reach"]:.3f} per reach; '
            f'missed {s["missed"]} of {s["n"]}')


if __name__ == '__main__':
    main()
