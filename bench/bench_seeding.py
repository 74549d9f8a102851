"""Composite-model seeding (Sec. 4.3.1): time of one seed and its parts, and seed accuracy.

Timings (median and p90 over repeats, one process, BLAS single-threaded): the OCP build
(compiled library from the disk cache), inverse kinematics, the GPR mean, the scale
factors (five single-cost OCPs), the composite OCP cold and warm started, the ProMP prior,
and a whole seed with and without the task's scale factors.

Accuracy (with the UE-ADL dataset): the first trial of every subject, task and arm seeded
with its observed start posture, final wrist position and duration; averaged DTW of the
seed's wrist mean to the observed reach (onset to offset) against a minimum-jerk straight
line to the same target, for the default configuration, the paper's start weights, a
fixed shoulder and the arm model's own elbow swivel; the elbow's averaged DTW and final
error for each.

Measured: wrist 1.45 cm mean (minimum-jerk line 1.67 cm); elbow 2.31 cm mean, 2.24 cm
median, final elbow 3.05 cm off (the model's elbow swivel: 5.32 / 4.60 cm, 6.13 cm off).
"""

import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from hybrid_predictor.minimum_jerk import normalised_profile
from hybrid_predictor.promp import ProMP
from hybrid_predictor.seeding import CompositeModelSeeder, inverse_kinematics, SeedConfig
from ioc_worker.arm_model import (
    arm_params_from_anthropometry, forward_kinematics, observe_joint_angles,
)
from ioc_worker.dtw import averaged_dtw
from ioc_worker.gpr import PAPER_START_WEIGHTS, posture_inputs, WeightGpr
from ioc_worker.ioc import basic_weights, reach_window
from reach_eval.errors import DatasetError
from reach_eval.ue_adl import load_person, load_subjects

REPEATS = 15


def timings_s(fn, repeats=REPEATS):
    values = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        values.append(time.perf_counter() - start)
    return np.array(values)


def summary(label, values_s):
    median, p90 = np.median(values_s), np.percentile(values_s, 90)
    print(f'{label:<44s} median {median * 1e3:9.2f} ms   p90 {p90 * 1e3:9.2f} ms')


def tasks(arm, n, rng):
    """Random reaches (start joints, target wrist) of the arm at a fixed shoulder."""
    shoulder = np.array([0.0, -0.2, 1.3])
    out = []
    for _ in range(n):
        q_s = np.array([1.45, 0.0, 1.5]) + rng.normal(0.0, 0.08, 3)
        q_e = np.array([1.7, 0.6, 0.8]) + rng.normal(0.0, 0.15, 3)
        elbow, wrist = forward_kinematics(q_s, arm.lengths_m)
        target = forward_kinematics(q_e, arm.lengths_m)[1]
        out.append((shoulder, shoulder + elbow, shoulder + wrist, shoulder + target))
    return out


def bench_timings():
    arm = arm_params_from_anthropometry(1.75, 75.0, 'M', 0.30, 0.27)
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    seeder = CompositeModelSeeder(arm)
    elapsed = time.perf_counter() - started
    print(f'{"OCP build (cached library, once per arm)":<44s} {elapsed:.2f} s')
    work = tasks(arm, REPEATS + 1, rng)
    ocp = seeder.ocp

    shoulder, elbow, wrist, target = work[0]
    q_s = seeder.start_posture(shoulder, elbow, wrist, 'R')
    summary('IK (q_e)', timings_s(lambda: inverse_kinematics(target - shoulder, arm, q_s),
                                  200))
    x = np.hstack([rng.normal([1.45, 0.0, 1.5], 0.1, (20, 3)),
                   rng.normal([1.7, 0.6, 0.8], 0.1, (20, 3))])
    gpr = WeightGpr(optimize=False).fit(x, rng.dirichlet([1, 1, 8, 1, 1], size=20))
    q_e = inverse_kinematics(target - shoulder, arm, q_s)
    summary('GPR mean alpha* (20 training points)',
            timings_s(lambda: gpr.predict(posture_inputs(q_s, q_e)), 200))
    summary('scale factors S (5 single-cost OCPs)',
            timings_s(lambda: ocp.scale_factors(q_s, q_e, 1.0, normalise=True), 5))
    weights = basic_weights(SeedConfig().default_weights)
    scales = ocp.scale_factors(q_s, q_e, 1.0, normalise=True)
    summary('composite OCP, cold', timings_s(lambda: ocp.solve(q_s, q_e, 1.0, weights, scales)))
    previous = ocp.solve(q_s, q_e, 1.0, weights, scales)
    other = [(seeder.start_posture(s, e, w, 'R'),
              inverse_kinematics(t - s, arm, seeder.start_posture(s, e, w, 'R')))
             for s, e, w, t in work[1:]]
    warm_times = []
    for qs_k, qe_k in other:
        start = time.perf_counter()
        ocp.solve(qs_k, qe_k, 1.0, weights, scales, warm_start=previous)
        warm_times.append(time.perf_counter() - start)
    summary('composite OCP, warm (from another task)', np.array(warm_times))
    positions = np.zeros((101, 9)) + np.linspace(0, 0.3, 101)[:, None]
    summary('ProMP prior (from_seed, 9 x 10 weights)',
            timings_s(lambda: ProMP.from_seed(positions, 1.0, prior_std_m=0.1), 50))
    for label, config in (('whole seed, task scales (default)', SeedConfig()),
                          ('whole seed, S = 1', SeedConfig(task_scales=False))):
        fresh = CompositeModelSeeder(arm, config=config)
        cold = timings_s(lambda: CompositeModelSeeder(arm, config=config).seed(
            *work[0], 'R', duration_s=1.0), 3)
        summary(label + ', cold', cold)
        totals = [fresh.seed(*task, 'R').total_time_s for task in work]
        summary(label + ', warm', np.array(totals[1:]))


def bench_accuracy():
    try:
        infos = load_subjects()
    except DatasetError as error:
        print(f'no UE-ADL dataset ({error}); accuracy skipped')
        return
    variants = {
        'default': SeedConfig(),
        'paper start weights': SeedConfig(default_weights=tuple(PAPER_START_WEIGHTS)),
        'fixed shoulder (clamp)': SeedConfig(shoulder_lean_ratio=0.0, out_of_reach='clamp'),
        "model's elbow swivel": SeedConfig(elbow_swivel='model'),
    }
    rows = {name: [] for name in variants}
    min_jerk_cm, points_cm, q_end_error_deg = [], [], []
    for subject, info in infos.items():
        for trial in load_person(subject):
            if trial.index != 1:
                continue
            valid = trial.valid_mask
            t_s = trial.t_s[valid]
            joints = [trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]]
            first, last = reach_window(t_s, joints[2])
            side = trial.side
            arm = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                                info.upper_arm_m[side], info.forearm_m[side])
            observed = joints[2][first:last + 1]
            s = normalised_profile(np.linspace(0.0, 1.0, len(observed)))[:, None]
            min_jerk = observed[0] + s * (observed[-1] - observed[0])
            min_jerk_cm.append(100 * averaged_dtw(min_jerk, observed))
            for name, config in variants.items():
                seed = CompositeModelSeeder(arm, config=config).seed(
                    joints[0][first], joints[1][first], joints[2][first], joints[2][last],
                    side, duration_s=t_s[last] - t_s[first])
                mean = seed.promp.mean_trajectory(np.linspace(0.0, 1.0, len(observed)))
                elbow = joints[1][first:last + 1]
                rows[name].append((100 * averaged_dtw(mean[:, 6:9], observed),
                                   100 * np.linalg.norm(mean[-1, 6:9] - observed[-1]),
                                   100 * averaged_dtw(mean[:, 3:6], elbow),
                                   100 * np.linalg.norm(mean[-1, 3:6] - elbow[-1])))
                if name == 'default':
                    points_cm.append([100 * averaged_dtw(mean[:, 3 * j:3 * j + 3],
                                                         joints[j][first:last + 1])
                                      for j in range(3)])
                    q_obs = observe_joint_angles(*(j[last] for j in joints), side=side)
                    q_end_error_deg.append(np.degrees(np.abs(seed.q_end_rad
                                                             - q_obs.q_rad[0])))
            print(f'{subject} {trial.name}: seed {rows["default"][-1][0]:5.2f} cm, '
                  f'min-jerk {min_jerk_cm[-1]:5.2f} cm', file=sys.stderr)
    min_jerk_cm = np.array(min_jerk_cm)
    print(f'\n{len(min_jerk_cm)} first trials; averaged DTW of the wrist to the observed reach')
    print(f'{"minimum-jerk straight line":<28s} mean {min_jerk_cm.mean():5.2f} cm  '
          f'median {np.median(min_jerk_cm):5.2f} cm')
    for name, values in rows.items():
        values = np.array(values)
        ratio = values[:, 0] / min_jerk_cm
        print(f'{name:<28s} mean {values[:, 0].mean():5.2f} cm  median '
              f'{np.median(values[:, 0]):5.2f} cm  seed/min-jerk median {np.median(ratio):.2f} '
              f'max {ratio.max():.2f} (<= 1.10: {np.mean(ratio <= 1.10):.0%})  '
              f'end error max {values[:, 1].max():.2f} cm; elbow mean {values[:, 2].mean():.2f} '
              f'cm, median {np.median(values[:, 2]):.2f} cm, final elbow off by '
              f'{values[:, 3].mean():.2f} cm mean')
    points = np.array(points_cm)
    print('default, averaged DTW per point (shoulder, elbow, wrist): median '
          f'{np.round(np.median(points, axis=0), 2)} cm, max {np.round(points.max(axis=0), 2)} cm')
    q_err = np.array(q_end_error_deg)
    print(f'default, |q_e (IK) - G(observed end)| median {np.round(np.median(q_err, axis=0), 1)} '
          f'deg, max {np.round(q_err.max(axis=0), 1)} deg (q1, q2, q3)')


def main():
    with threadpool_limits(1):
        bench_timings()
        bench_accuracy()


if __name__ == '__main__':
    main()
