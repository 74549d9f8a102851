"""Fig. 11: the person GPR updated reach by reach, and what it changes (Sec. 5.2.2.2).

For one subject and one target (a task and arm): a population GPR (eq. 9) from the other
subjects' per-target mean reaches, then the subject's own IOC results added one reach at a
time (:meth:`ioc_worker.PersonModel.update`). After every update the weights predicted for
the target's mean reach drive the OCP; reported are the distance (averaged DTW) between the
OCP reach under the population weights and under the updated ones, each one's distance to
the observed mean reach, and the predicted contributions.

Training weights are the IOC contributions over the weights the reach sees (an unseen one
enters as 0, the GPR's floor), stored with their identified flags, so that the model and
its training data carry what the IOC did and did not identify.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ioc_worker.batch import case_solver, IocCase
from ioc_worker.costs import BASIC_COSTS
from ioc_worker.dtw import averaged_dtw
from ioc_worker.gpr import posture_inputs, WeightGpr
from ioc_worker.ioc import basic_weights, IocConfig, observed_reach, resample
from ioc_worker.ocp import scale_factors_from_optima
from ioc_worker.person_model import PersonModel

GPR_SCHEMA = 'gpr_update/1'


def training_weights(row: dict) -> list[float]:
    """Return a case's contributions as a GPR target (unseen weights 0), sum 1."""
    shares = np.array([row[f'{c}_all'] or 0.0 for c in BASIC_COSTS])
    return (shares / shares.sum()).tolist()


def training_point(row: dict) -> dict:
    """Return the GPR training record of one case: postures, weights and flags."""
    return {'case_id': row['case_id'], 'q_start_rad': row['q_start_rad'],
            'q_end_rad': row['q_end_rad'], 'alpha': training_weights(row),
            'identified': {c: row[f'{c}_identified'] for c in BASIC_COSTS},
            'unseen': row['unseen']}


def run_update(group_id: str, mean_case: IocCase, population: Sequence[dict],
               person: Sequence[dict], config: IocConfig) -> dict:
    """Run Fig. 11's update sequence of one subject and target (on a worker).

    Parameters
    ----------
    group_id : str
        File-name safe, e.g. ``'ADL001_FR'``.
    mean_case : IocCase
        The subject's per-target mean reach (the task to predict).
    population, person : sequence of dict
        :func:`training_point` records: the other subjects' and this subject's, in the
        order the reaches were made.
    config : IocConfig
        Its OCP settings solve the predicted reaches.

    Returns
    -------
    dict
        ``steps``: per number of reaches added (0 = population), the predicted alpha, the
        distance of its OCP reach to the population one and to the observation (m).
    """
    params = mean_case.params()
    ocp = case_solver(params, config).ocp
    reach = observed_reach(mean_case.t_s, mean_case.shoulder_m, mean_case.elbow_m,
                           mean_case.wrist_m, mean_case.side, params,
                           window=mean_case.window)
    optima = ocp.single_cost_optima(reach.x_start, reach.x_end, reach.duration_s)
    scales = scale_factors_from_optima(optima, normalise=True)
    target = resample(reach.t_s, reach.end_effector_m, ocp.n_intervals + 1)
    x_pop = posture_inputs(np.array([p['q_start_rad'] for p in population]),
                           np.array([p['q_end_rad'] for p in population]))
    model = PersonModel.new(group_id, WeightGpr().fit(
        x_pop, np.array([p['alpha'] for p in population])), *params.lengths_m)
    q_s, q_e = reach.x_start[:3], reach.x_end[:3]
    steps, reference = [], None
    for k in range(len(person) + 1):
        if k > 0:
            point = person[k - 1]
            model = model.update(point['q_start_rad'], point['q_end_rad'], point['alpha'],
                                 stamp=float(k))
        alpha = model.predict(q_s, q_e)[0]
        solution = ocp.solve(reach.x_start, reach.x_end, reach.duration_s,
                             basic_weights(alpha), scales,
                             warm_start=None if reference is None else reference)
        if reference is None:
            reference = solution
        steps.append({
            'n_reaches': k, 'alpha': dict(zip(BASIC_COSTS, alpha.tolist())),
            'to_population_m': averaged_dtw(solution.wrist_m, reference.wrist_m),
            'to_observation_m': averaged_dtw(solution.wrist_m, target),
            'added': None if k == 0 else person[k - 1]['case_id']})
    return {'schema': GPR_SCHEMA, 'group_id': group_id, 'subject': mean_case.subject,
            'task': mean_case.task, 'side': mean_case.side, 'status': 'ok',
            'population_training': list(population), 'person_training': list(person),
            'steps': steps}
