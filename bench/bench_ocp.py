"""Benchmark of the reaching OCP: cold and warm solves of the composite cost at N = 50.

Warm solves re-solve the same task after perturbing the weights slightly, from the previous
solution, as the IOC upper level does. Prints median and p90 wall times and their ratio.
Run: ``.venv/bin/python bench/bench_ocp.py [--codegen] [--repeats 10]``.
"""

import argparse
import time

import numpy as np

from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.costs import COST_NAMES, default_weights
from ioc_worker.ocp import OcpConfig, ReachingOcp

Q_REST = np.array([np.pi / 2, 0.1, 1.4])
# (start posture, target posture, duration): realistic reaches of the recordings.
TASKS = [
    (Q_REST, np.array([1.4, 0.8, 0.7]), 1.0),
    (Q_REST, np.array([1.2, 0.9, 0.5]), 0.8),
    (np.array([1.5, 0.2, 1.2]), np.array([1.6, 0.6, 1.0]), 1.2),
    (np.array([1.7, 0.0, 1.5]), np.array([1.3, 0.7, 0.4]), 1.5),
    (Q_REST, np.array([1.5, 0.75, 0.9]), 0.7),
]


def percentiles(values_s):
    values_ms = 1e3 * np.asarray(values_s)
    return np.median(values_ms), np.percentile(values_ms, 90)


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument('--codegen', action='store_true', help='compiled NLP functions')
    parser.add_argument('--repeats', type=int, default=10, help='warm re-solves per task')
    parser.add_argument('--quadrature', type=int, default=2, help='Gauss points per interval')
    parser.add_argument('--normalise', action='store_true',
                        help='S = J_JJ,max / J_i,max instead of eq. 6 as printed')
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    params = arm_params_from_anthropometry(height_m=1.78, mass_kg=75.0, sex='M')
    started = time.perf_counter()
    config = OcpConfig(n_intervals=50, n_quadrature=args.quadrature, codegen=args.codegen)
    ocp = ReachingOcp(params, config)
    print(f'build: {time.perf_counter() - started:.2f} s (codegen library: '
          f'{ocp.codegen_library})')
    cold_s, warm_s, cold_it, warm_it, scale_s = [], [], [], [], []
    for x_start, x_end, duration_s in TASKS:
        started = time.perf_counter()
        scales = ocp.scale_factors(x_start, x_end, duration_s, normalise=args.normalise)
        scale_s.append(time.perf_counter() - started)
        weights = default_weights()
        for _ in range(3):
            cold = ocp.solve(x_start, x_end, duration_s, weights, scales=scales)
            cold_s.append(cold.solve_time_s)
            cold_it.append(cold.iterations)
        previous = cold
        for _ in range(args.repeats):
            perturbed = np.clip(weights * (1.0 + 0.05 * rng.standard_normal(len(COST_NAMES))),
                                0.0, None)
            warm = ocp.solve(x_start, x_end, duration_s, perturbed, scales=scales,
                             warm_start=previous)
            warm_s.append(warm.solve_time_s)
            warm_it.append(warm.iterations)
            previous = warm
    cold_med, cold_p90 = percentiles(cold_s)
    warm_med, warm_p90 = percentiles(warm_s)
    print(f'cold: median {cold_med:.1f} ms, p90 {cold_p90:.1f} ms, '
          f'median {np.median(cold_it):.0f} iterations ({len(cold_s)} solves)')
    print(f'warm: median {warm_med:.1f} ms, p90 {warm_p90:.1f} ms, '
          f'median {np.median(warm_it):.0f} iterations ({len(warm_s)} solves)')
    print(f'warm / cold (medians): {warm_med / cold_med:.2f}')
    print(f'scale factors (eq. 6, five single-cost solves): median '
          f'{1e3 * np.median(scale_s):.0f} ms per task')
    print(f'time per iteration: cold {cold_med / np.median(cold_it):.1f} ms, '
          f'warm {warm_med / max(np.median(warm_it), 1):.1f} ms')


if __name__ == '__main__':
    main()
