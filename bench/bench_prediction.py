"""Timings of the hybrid predictor as the evaluation runs it (reach_evaluate, ours).

1. Per sample during a real trial: add the sample to the phase estimator, estimate the
   duration, predict the remaining elbow + wrist motion (100 steps, mean + 3x3 blocks);
   median and p99 over the samples of the reach; without and with the minimum-jerk
   completion (``OursConfig.minimum_jerk_kappa``), and their ratio (same process). Then the
   online core's hot path (add_sample, map_conditioned, roll_out_targets) on the same time
   grids, with the largest difference of its means from ``predict``'s.
2. Condition a 9-coordinate ProMP on the 30 % prefix of elbow and wrist (known phases)
   and roll out 100 future steps of elbow and wrist: median and p99 over repeats.
3. One whole ``predict_ours`` call at 30 % (estimator built from scratch, batch prefix).

Data: UE-ADL ADL003, forward reach with the right arm; the ProMP is the stand-in seed
updated with k = 1..4 (as in the evaluation at k = 5, defaults of ``OursConfig``); trial
k = 5 is streamed. BLAS single-threaded, as in the product nodes.
"""

import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.mixture import roll_out_targets
from hybrid_predictor.phase import PhaseEstimator
from reach_eval import load_sequences, OursConfig, POINTS, predict_ours, straight_line_seed

N_FUTURE = 100
REPEATS = 200


def stats_ms(values_s):
    values = 1e3 * np.asarray(values_s)
    return f'median {np.median(values):7.3f} ms   p99 {np.percentile(values, 99):7.3f} ms'


def estimator_for(promp, dims, config, kappa):
    """Return the evaluation's phase estimator with the completion's worth ``kappa``."""
    return PhaseEstimator(promp, 0.0, dims=dims, n_candidates=config.n_candidates,
                          span_sd=config.span_sd, evidence_weight=config.evidence_weight,
                          minimum_jerk_kappa=kappa, minimum_jerk_rise=config.minimum_jerk_rise)


def hot_path_per_sample(promp, trial, observed, dims, config, median_s, references):
    """Part 1 again through the online core's hot path, on the predictions' time grids.

    add_sample + map_conditioned + roll_out_targets (what PredictorCore runs per sample
    for one target), 100 steps, the same completion, on the time grids of ``predict``'s
    predictions (``references``, one per sample). Prints the median, its ratio to
    ``predict``'s (``median_s``, same process) and how far the two predictions differ.
    """
    kappa = config.minimum_jerk_kappa
    estimator = estimator_for(promp, dims, config, kappa)
    per_sample, worst = [], 0.0
    for i, reference in enumerate(references):
        start = time.perf_counter()
        estimator.add_sample(float(trial.t_s[i]), observed[i])
        conditioned, duration = estimator.map_conditioned()
        means, _ = roll_out_targets([estimator], [conditioned], [duration], reference.times_s)
        per_sample.append(time.perf_counter() - start)
        worst = max(worst, float(np.abs(means[0] - reference.mean_m).max()))
    print(f"per sample, the online core's hot path (minimum_jerk_kappa {kappa:g}): "
          f'{stats_ms(per_sample)}; / predict {np.median(per_sample) / median_s:.2f};'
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
    references, medians = {}, {}
    with threadpool_limits(1):
        for kappa in (0.0, config.minimum_jerk_kappa):
            estimator = estimator_for(promp, dims, config, kappa)
            per_sample, add_only, predictions = [], [], []
            for i in range(trial.t_s.size - 1):
                start = time.perf_counter()
                estimator.add_sample(float(trial.t_s[i]), observed[i])
                middle = time.perf_counter()
                estimator.estimate()
                predictions.append(estimator.predict(N_FUTURE))
                per_sample.append(time.perf_counter() - start)
                add_only.append(middle - start)
            medians[kappa] = float(np.median(per_sample))
            references[kappa] = predictions
            print(f'per sample (minimum_jerk_kappa {kappa:g}): add + estimate + '
                  f'predict {N_FUTURE} steps  {stats_ms(per_sample)}')
            print(f'            of which add_sample                  {stats_ms(add_only)}')
        kappa = config.minimum_jerk_kappa
        print(f'minimum-jerk completion / ProMP alone, median per sample: '
              f'{medians[kappa] / medians[0.0]:.2f}')
        hot_path_per_sample(promp, trial, observed, dims, config, medians[kappa],
                            references[kappa])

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
