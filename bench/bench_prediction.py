"""Timings of the hybrid predictor as the evaluation runs it (reach_evaluate, ours).

1. Per sample during a real trial: add the sample to the phase estimator, estimate the
   duration, predict the remaining elbow + wrist motion (100 steps, mean + 3x3 blocks);
   median and p99 over the samples of the reach; without and with the minimum-jerk
   completion (``OursConfig.minimum_jerk_kappa``), and their ratio (same process). First
   with the reference :class:`PhaseEstimator`, then with the :class:`FastPhaseEstimator`
   that ``predict_ours`` (the evaluation) and the online core run, through the same API,
   with its ratio to the reference and the largest difference of their means. Then the
   online core's hot path (FastPhaseEstimator, map_conditioned, roll_out_targets) on the
   same time grid. Measured (2026-12-14, kappa 1, the default, four runs on the noisy
   shared machine): FastPhaseEstimator 1.15-1.38 ms median, 0.51-0.52 of the reference
   in the same run (2.19-2.66 ms), means equal to 3e-14 m; the hot path 1.14-1.35 ms;
   kappa 0: 0.98-1.11 ms, 0.54-0.56 of the reference.
2. Condition a 9-coordinate ProMP on the 30 % prefix of elbow and wrist (known phases)
   and roll out 100 future steps of elbow and wrist: median and p99 over repeats.
3. One whole ``predict_ours`` call at 30 % (estimator built from scratch, batch prefix):
   1.54-1.82 ms median (3.27 ms with the reference estimator).

Data: UE-ADL ADL003, forward reach with the right arm; the ProMP is the stand-in seed
updated with k = 1..4 (as in the evaluation at k = 5, defaults of ``OursConfig``); trial
k = 5 is streamed. BLAS single-threaded, as in the product nodes.
"""

import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.fast_path import FastPhaseEstimator, roll_out_targets
from hybrid_predictor.phase import PhaseEstimator
from reach_eval.evaluation import (
    load_sequences, OursConfig, POINTS, predict_ours, straight_line_seed,
)

N_FUTURE = 100
REPEATS = 200


def stats_ms(values_s):
    values = 1e3 * np.asarray(values_s)
    return f'median {np.median(values):7.3f} ms   p99 {np.percentile(values, 99):7.3f} ms'


def fast_path_per_sample(promp, trial, observed, dims, config, medians, references):
    """Part 1 again through the online core's hot path, on the reference's time grid.

    FastPhaseEstimator.add_sample + map_conditioned + roll_out_targets (what
    PredictorCore runs per sample for one target), 100 steps, the same completion, on the
    time grids of the reference's predictions (``references``, one per sample, from part
    1). Prints the median, its ratio to the reference's (same process) and how far the two
    predictions differ.
    """
    kappa = config.minimum_jerk_kappa
    fast = FastPhaseEstimator(promp, 0.0, dims=dims, n_candidates=config.n_candidates,
                              span_sd=config.span_sd, evidence_weight=config.evidence_weight,
                              minimum_jerk_kappa=kappa,
                              minimum_jerk_rise=config.minimum_jerk_rise)
    per_sample, worst = [], 0.0
    for i, reference in enumerate(references):
        start = time.perf_counter()
        fast.add_sample(float(trial.t_s[i]), observed[i])
        conditioned, duration = fast.map_conditioned()
        means, _ = roll_out_targets([fast], [conditioned], [duration], reference.times_s)
        per_sample.append(time.perf_counter() - start)
        worst = max(worst, float(np.abs(means[0] - reference.mean_m).max()))
    print(f"per sample, the online core's fast path (minimum_jerk_kappa {kappa:g}): "
          f'{stats_ms(per_sample)}; / PhaseEstimator '
          f'{np.median(per_sample) / medians[PhaseEstimator, kappa]:.2f};'
          f' largest mean difference {worst:.1e} m')


def main():
    config = OursConfig()
    trials = load_sequences(subjects=['ADL003'])[('ADL003', 'R', 'F')]
    promp = straight_line_seed(trials[0], config)
    for trial in trials[:4]:
        promp = promp.update(trial.t_s, trial.flat_m)
    trial = trials[4]
    dims = [3 * POINTS.index(p) + i for p in config.observed_points for i in range(3)]
    observed = trial.flat_m[:, dims]
    print(f'ADL003 FR5 streamed: {trial.t_s.size} samples, {trial.duration_s:.2f} s; ProMP '
          f'{promp.n_dims} coordinates x {promp.n_basis} basis, {len(dims)} observed, '
          f'{config.n_candidates} candidate durations')
    references = {}
    with threadpool_limits(1):
        medians = {}
        for estimator_class in (PhaseEstimator, FastPhaseEstimator):
            for kappa in (0.0, config.minimum_jerk_kappa):
                estimator = estimator_class(promp, 0.0, dims=dims,
                                            n_candidates=config.n_candidates,
                                            span_sd=config.span_sd,
                                            evidence_weight=config.evidence_weight,
                                            minimum_jerk_kappa=kappa,
                                            minimum_jerk_rise=config.minimum_jerk_rise)
                per_sample, add_only, predictions = [], [], []
                for i in range(trial.t_s.size - 1):
                    start = time.perf_counter()
                    estimator.add_sample(float(trial.t_s[i]), observed[i])
                    middle = time.perf_counter()
                    estimator.estimate()
                    prediction = estimator.predict(N_FUTURE)
                    per_sample.append(time.perf_counter() - start)
                    add_only.append(middle - start)
                    predictions.append(prediction)
                medians[estimator_class, kappa] = float(np.median(per_sample))
                name = estimator_class.__name__
                print(f'per sample, {name} (minimum_jerk_kappa {kappa:g}): add + estimate + '
                      f'predict {N_FUTURE} steps  {stats_ms(per_sample)}')
                print(f'            of which add_sample                  {stats_ms(add_only)}')
                if estimator_class is PhaseEstimator:
                    references[kappa] = predictions
                else:
                    worst = max(float(np.abs(a.mean_m - b.mean_m).max())
                                for a, b in zip(predictions, references[kappa]))
                    print(f'            / PhaseEstimator '
                          f'{medians[estimator_class, kappa] / medians[PhaseEstimator, kappa]:.2f}'
                          f'; largest mean difference {worst:.1e} m')
            ratio = (medians[estimator_class, config.minimum_jerk_kappa]
                     / medians[estimator_class, 0.0])
            print(f'{estimator_class.__name__}: minimum-jerk completion / ProMP alone, median '
                  f'per sample: {ratio:.2f}')
        fast_path_per_sample(promp, trial, observed, dims, config, medians,
                             references[config.minimum_jerk_kappa])

        cut = trial.cut_index(0.3)
        phases = trial.t_s[:cut + 1] / trial.duration_s
        future = np.linspace(phases[-1], 1.0, N_FUTURE + 1)[1:]
        rollout = []
        for _ in range(REPEATS):
            start = time.perf_counter()
            conditioned = promp.condition_position(phases, observed[:cut + 1], dims=dims)
            conditioned.rollout(future)
            rollout.append(time.perf_counter() - start)
        print(f'condition on {cut + 1} samples + roll-out {N_FUTURE} steps '
              f'{stats_ms(rollout)}')

        whole = []
        for _ in range(REPEATS // 4):
            start = time.perf_counter()
            predict_ours(promp, trial, cut, config)
            whole.append(time.perf_counter() - start)
        print(f'predict_ours at 30 % (estimator from scratch)     {stats_ms(whole)}')


if __name__ == '__main__':
    main()
