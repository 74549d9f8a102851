"""One full IOC (three upper-level runs) on real UE-ADL reaches: wall time per trajectory.

Target of the issue: <= 5 s median per trajectory on a 2-core machine. The baseline in
the same process is the same IOC with the three runs one after another.
"""

import time

import numpy as np

from ioc_worker.arm_model import arm_params_from_anthropometry
from ioc_worker.ioc import InverseOptimalControl, IocConfig, observed_reach
from ioc_worker.ue_adl import default_dataset_root, load_person, load_subjects

CASES = [('ADL001', 'FR', 2), ('ADL003', 'AL', 1), ('ADL005', 'FL', 3),
         ('ADL006', 'AR', 4), ('ADL008', 'FR', 1), ('ADL002', 'AL', 5)]


def reaches(params):
    # One arm model for all reaches (its lengths draw t_obs and the OCP's t*_alpha alike),
    # so one solver serves the whole run, as in a per-person batch.
    root = default_dataset_root()
    for subject, name, k in CASES:
        trial = next(t for t in load_person(subject, root)
                     if t.name == f'{name}{k}')
        yield f'{subject} {trial.name}', observed_reach(
            trial.t_s, trial.shoulder_m, trial.elbow_m, trial.wrist_m, trial.side, params)


def main():
    info = load_subjects(default_dataset_root())['ADL003']
    params = arm_params_from_anthropometry(info.height_m, info.mass_kg, info.gender,
                                           upper_arm_m=info.upper_arm_m['R'],
                                           forearm_m=info.forearm_m['R'])
    cases = list(reaches(params))
    timings = {}
    for parallel in (False, True):
        with InverseOptimalControl(params, IocConfig(parallel=parallel)) as ioc:
            # Warm-up: worker processes start and load the compiled OCP once.
            ioc.solve(cases[0][1])
            times = []
            for label, reach in cases:
                start = time.perf_counter()
                result = ioc.solve(reach)
                times.append(time.perf_counter() - start)
                print(f'{"parallel" if parallel else "serial  "} {label}: '
                      f'{times[-1]:5.2f} s, {result.n_ocp} OCPs '
                      f'({1000 * times[-1] / result.n_ocp:.1f} ms each), '
                      f'averaged DTW {100 * result.averaged_dtw_m:.2f} cm, alpha '
                      + ', '.join(f'{a:.2f}' for a in result.alpha))
            timings[parallel] = np.array(times)
    serial, parallel = np.median(timings[False]), np.median(timings[True])
    print(f'median IOC wall time per trajectory: serial {serial:.2f} s, three runs in '
          f'parallel processes {parallel:.2f} s (speed-up {serial / parallel:.2f}x; '
          f'target <= 5 s)')


if __name__ == '__main__':
    main()
