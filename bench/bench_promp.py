"""ProMP timings: conditioning + roll-out, and the per-sample phase estimate + prediction.

Prints median and p90 over repeats, and the ratio of the standard (gain) form of the
conditioning against the information form in the same process. Uses the UE-ADL dataset
(ADL003, forward reach with the right arm: ProMP of k = 1..4, movement k = 5 streamed) when
it is available, else synthetic reaches. BLAS runs single-threaded, as in the product
nodes (a small Cholesky is much slower with threads on these 2-core machines).
"""

import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.phase import PhaseEstimator
from hybrid_predictor.promp import ProMP
from reach_eval.errors import DatasetError
from reach_eval.ue_adl import default_dataset_root, load_person

N_FUTURE = 100


def movements():
    """Return (times_s, elbow+wrist positions (n, 6)) of five reaches and their source."""
    try:
        trials = load_person('ADL003', default_dataset_root(), tasks=['F'], sides=['R'])
    except DatasetError:
        trials = None
    if trials:
        result = []
        for trial in trials:
            speed = np.linalg.norm(np.gradient(trial.wrist_m, trial.t_s, axis=0), axis=1)
            moving = np.flatnonzero(speed > 0.05)
            first, last = moving[0], moving[-1]
            joints = np.hstack([trial.elbow_m, trial.wrist_m])
            result.append((trial.t_s[first:last + 1], joints[first:last + 1]))
        return result, 'UE-ADL ADL003 FR1..FR5'
    rng = np.random.default_rng(0)
    result = []
    for duration in (0.9, 1.0, 0.95, 1.05, 0.85):
        times = np.arange(0.0, duration, 0.01)
        z = times / times[-1]
        profile = (10 * z ** 3 - 15 * z ** 4 + 6 * z ** 5)[:, None]
        start = np.array([0.0, -0.25, 0.0, 0.2, -0.25, 0.03]) + 0.005 * rng.normal(size=6)
        end = np.array([0.1, -0.25, 0.1, 0.45, -0.25, 0.12]) + 0.005 * rng.normal(size=6)
        result.append((times, start + (end - start) * profile))
    return result, 'synthetic minimum-jerk reaches'


def timings_s(fn, repeats):
    values = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        values.append(time.perf_counter() - start)
    return np.array(values)


def summary(label, values_s):
    median, p90 = np.median(values_s), np.percentile(values_s, 90)
    print(f'{label}: median {1e3 * median:.3f} ms, p90 {1e3 * p90:.3f} ms')
    return median


def bench_conditioning(promp, times, joints):
    duration = times[-1] - times[0]
    phases_all = (times - times[0]) / duration
    print(f'condition on the observed prefix + roll out {N_FUTURE} future steps '
          f'(6 dims, mean + 3x3 blocks), D*K = {promp.n_weights}:')
    promp.weight_precision()  # cached once per learned ProMP, not per sample
    for fraction in (0.3, 0.6, 0.9):
        n_seen = int(round(fraction * (times.size - 1))) + 1
        observed, values = phases_all[:n_seen], joints[:n_seen]
        future = np.linspace(observed[-1], 1.0, N_FUTURE + 1)[1:]
        medians = {}
        for method in ('information', 'standard'):
            def run(method=method):
                conditioned = promp.condition_position(observed, values, method=method)
                conditioned.rollout(future)
            run()
            medians[method] = summary(f'  {fraction:.0%} seen ({n_seen} samples), {method}',
                                      timings_s(run, 300))
        stride = max(1, n_seen // 10)

        def run_subsampled():
            conditioned = promp.condition_position(observed[::stride], values[::stride],
                                                   method='standard')
            conditioned.rollout(future)
        summary(f'  {fraction:.0%} seen, standard on every {stride}th sample',
                timings_s(run_subsampled, 300))
        print(f'  -> standard / information = '
              f'{medians["standard"] / medians["information"]:.2f}')


def bench_phase(promp, times, joints):
    print(f'per-sample phase estimate + prediction ({N_FUTURE} steps), streaming a movement '
          f'of {times.size} samples:')
    for n_candidates in (9, 15, 25):
        step_s = []
        for _ in range(3):
            estimator = PhaseEstimator(promp, times[0], n_candidates=n_candidates)
            for t, y in zip(times, joints):
                start = time.perf_counter()
                estimator.step(t, y, N_FUTURE)
                step_s.append(time.perf_counter() - start)
        summary(f'  {n_candidates} candidate durations', np.array(step_s))


def main():
    data, source = movements()
    print(f'data: {source}')
    train = data[:4]
    promp = ProMP(6).fit([t for t, _ in train], [y for _, y in train])
    times, joints = data[4]
    with threadpool_limits(limits=1):
        bench_conditioning(promp, times, joints)
        bench_phase(promp, times, joints)


if __name__ == '__main__':
    main()
