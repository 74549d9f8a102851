"""Arm model timings: observation transform G per sample and the dynamics functions.

Prints medians over repeats; the baseline for the batch dynamics is the per-call
casadi.Function in the same process.
"""

import time

import numpy as np

from ioc_worker.arm_model import (
    arm_dynamics, arm_params_from_anthropometry, forward_kinematics, observe_joint_angles,
)


def median_time_s(fn, repeats=7):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main():
    params = arm_params_from_anthropometry(1.75, 75.0)
    dynamics = arm_dynamics(params)
    rng = np.random.default_rng(0)
    n = 10000
    q = rng.uniform([0.5, -0.5, 0.3], [2.2, 1.0, 2.0], size=(n, 3))
    qd, qdd = rng.normal(size=(2, n, 3))
    elbow, wrist = forward_kinematics(q, params.lengths_m)
    shoulder = np.zeros_like(elbow)

    t_g = median_time_s(lambda: observe_joint_angles(shoulder, elbow, wrist))
    t_fk = median_time_s(lambda: forward_kinematics(q, params.lengths_m))
    t_single = median_time_s(lambda: [dynamics.inverse_dynamics(*s) for s in
                                      zip(q[:1000], qd[:1000], qdd[:1000])])
    t_batch = median_time_s(lambda: dynamics.inverse_dynamics_batch(q, qd, qdd))
    print(f'observation transform G: {1e6 * t_g / n:.2f} us/sample ({n} samples)')
    print(f'forward kinematics (numpy, vectorised): {1e9 * t_fk / n:.0f} ns/sample')
    print(f'inverse dynamics, one casadi call per state: {1e6 * t_single / 1000:.2f} us/state')
    print(f'inverse dynamics, batch (Function.map): {1e6 * t_batch / n:.3f} us/state, '
          f'{(t_single / 1000) / (t_batch / n):.1f}x faster than per call')


if __name__ == '__main__':
    main()
