"""Per-sample cost of the online segmenter and of the target posterior update.

Prints median and p99 of ``OnlineSegmenter.push`` over every sample of a real stream
(UE-ADL ADL003, right arm, all trials on one timeline with 2 s gaps, as in the bundled
bag), and of ``TargetPosterior.update`` (add a sample, return the probabilities) over real
movements with two targets: ProMP evidence for both (elbow + wrist, fitted on the other
four repetitions), and the geometric fallback only. The ProMP evidence is recomputed over
the whole prefix, so its cost grows with the samples since the onset; the figures are also
given per prefix length. BLAS runs single-threaded, as in the product nodes.
"""

import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.promp import ProMP
from hybrid_predictor.segmentation import MovementEnded, OnlineSegmenter, segment_recording
from hybrid_predictor.targets import TargetPosterior
from reach_eval.ue_adl import load_person

GAP_S = 2.0


def stream():
    """Concatenate ADL003's right-arm trials: (t_s (n,), shoulder, elbow, wrist (n, 3))."""
    trials = [t for t in load_person('ADL003') if t.side == 'R']
    parts, start_s = [], 0.0
    for trial in trials:
        parts.append((start_s + trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m))
        start_s += trial.t_s[-1] + 0.01 + GAP_S
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4)), len(trials)


def summary_us(values_s):
    values = np.asarray(values_s) * 1e6
    return f'median {np.median(values):7.1f} us, p99 {np.percentile(values, 99):7.1f} us'


def bench_push():
    (t_s, shoulder, elbow, wrist), n_trials = stream()
    costs = []
    n_movements = 0
    for _ in range(3):
        segmenter = OnlineSegmenter()
        for i in range(t_s.size):
            begin = time.perf_counter()
            events = segmenter.push(t_s[i], shoulder[i], elbow[i], wrist[i])
            costs.append(time.perf_counter() - begin)
            n_movements += sum(isinstance(e, MovementEnded) for e in events)
    print(f'push: {t_s.size} samples x 3 runs, {n_movements // 3} movements of {n_trials} '
          f'trials: {summary_us(costs)}')


def movements_by_task():
    found = {}
    for trial in load_person('ADL003'):
        if trial.side == 'R':
            found[(trial.task, trial.index)] = segment_recording(
                trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m)[0]
    return found


def bench_posterior():
    found = movements_by_task()
    targets = np.array([np.mean([found[(task, k)].end.wrist_m for k in range(1, 6)], axis=0)
                        for task in ('F', 'A')])
    for label, with_models in (('ProMP x 2', True), ('geometric x 2', False)):
        costs, lengths = [], []
        for k in range(1, 6):
            models = [None, None]
            if with_models:
                models = []
                for task in ('F', 'A'):
                    demos = [found[(task, j)] for j in range(1, 6) if j != k]
                    models.append(ProMP(6).fit([d.t_s for d in demos],
                                               [d.positions() for d in demos]))
            for task in ('F', 'A'):
                movement = found[(task, k)]
                posterior = TargetPosterior(targets, models)
                posterior.start(movement.t_onset_s)
                for j in range(movement.n_samples):
                    begin = time.perf_counter()
                    posterior.update(movement.t_s[j], movement.shoulder_m[j],
                                     movement.elbow_m[j], movement.wrist_m[j])
                    costs.append(time.perf_counter() - begin)
                    lengths.append(j + 1)
        costs, lengths = np.array(costs), np.array(lengths)
        print(f'posterior update, {label}: {costs.size} samples: {summary_us(costs)}')
        if with_models:
            for lo, hi in ((1, 30), (31, 60), (61, 100), (101, 200)):
                mask = (lengths >= lo) & (lengths <= hi)
                if np.any(mask):
                    print(f'    prefix {lo:3d}-{hi:3d} samples: {summary_us(costs[mask])}')


def main():
    with threadpool_limits(1):
        bench_push()
        bench_posterior()


if __name__ == '__main__':
    main()
