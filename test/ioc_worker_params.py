"""Shared by the IOC worker tests: converged movements from real reaches, node parameters."""

import numpy as np

from ioc_worker.arm_model import observe_joint_angles
from ioc_worker.ioc import reach_window


def ioc_worker_overrides(model_dir, population_model_path=None):
    """Return the parameter overrides of an in-process IOC worker node storing in model_dir."""
    from rclpy.parameter import Parameter
    population = ([] if population_model_path is None
                  else [Parameter('population_model_path', value=str(population_model_path))])
    return [Parameter('model_dir', value=str(model_dir)), *population,
            Parameter('max_persons', value=4),
            Parameter('ioc.n_intervals', value=20),
            Parameter('ioc.radii', Parameter.Type.DOUBLE_ARRAY, [0.3]),
            Parameter('poll_period_s', value=0.05),
            Parameter('diagnostics_period_s', value=0.2),
            Parameter('arm.height_m', value=1.8), Parameter('arm.mass_kg', value=100.0),
            Parameter('arm.upper_arm_m', value=0.3108),
            Parameter('arm.forearm_m', value=0.2903)]


def converged_from_trial(trial, person_id='ADL003', target_id=0, stamp=100.0,
                         n_samples=50):
    """Build a converged/1 movement: one real reach resampled to ``n_samples`` points."""
    valid = trial.valid_mask
    t = trial.t_s[valid]
    joints = [trial.shoulder_m[valid], trial.elbow_m[valid], trial.wrist_m[valid]]
    first, last = reach_window(t, joints[2])
    grid = np.linspace(t[first], t[last], n_samples)
    points = [np.stack([np.interp(grid, t, j[:, i]) for i in range(3)], axis=1)
              for j in joints]
    q = observe_joint_angles(*points, side=trial.side).q_rad
    return {
        'schema': 'converged/1', 'person_id': person_id, 'target_id': target_id,
        'q_start': q[0].tolist(), 'q_end': q[-1].tolist(),
        'duration_s': float(grid[-1] - grid[0]),
        'samples': {'t': (grid - grid[0]).tolist(), 'shoulder': points[0].tolist(),
                    'elbow': points[1].tolist(), 'wrist': points[2].tolist()},
        'n_observations': 30, 'kl_last': 0.001, 'stamp': stamp,
    }
