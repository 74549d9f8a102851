"""The study's work items: board reaches, real reaches and the GPR update groups.

Every item runs on a worker (a Dask task) and returns a JSON-ready result with its own
CPU and wall time, so that the command can store it atomically and resume; the CPU times
summed over the items are what one worker would have needed.
"""

from __future__ import annotations

from dataclasses import dataclass
import time

from ioc_worker.batch import IocCase, run_case
from ioc_worker.ioc import IocConfig
from ioc_worker.ocp import OcpConfig
from reach_eval.ioc_cases import trial_cases
from reach_study.board import board_reaches, Observation, PlantedRule, run_board_case

# The subjects the defaults were tuned on (reach_evaluate's held-out ones are ADL005-008).
DEV_SUBJECTS = ('ADL001', 'ADL002', 'ADL003', 'ADL004')
QUICK_TARGETS = (1, 9)


@dataclass(frozen=True)
class StudyPlan:
    """What the study runs: the board design, the real reaches and the IOC settings."""

    rule: PlantedRule
    observation: Observation
    board_targets: tuple[int, ...]
    subjects: tuple[str, ...]
    trial_subjects: tuple[str, ...]
    tasks: tuple[str, ...]
    sides: tuple[str, ...]
    ioc: IocConfig

    def to_dict(self) -> dict:
        """Return the plan as JSON-ready data."""
        return {'rule': self.rule.to_dict(), 'observation': self.observation.to_dict(),
                'board_targets': list(self.board_targets), 'subjects': list(self.subjects),
                'trial_subjects': list(self.trial_subjects),
                'tasks': list(self.tasks), 'sides': list(self.sides),
                'ioc_radii': list(self.ioc.radii),
                'ocp_intervals': self.ioc.ocp.n_intervals}


def study_plan(quick: bool = False, subjects=None, codegen: bool = True) -> StudyPlan:
    """Return the full plan, or the quick subset for CI.

    Quick: 2 of the 9 targets, the forward task with the right arm, the trials of the first
    subject and the mean reaches of the first two (the second one's is the population of
    the GPR update), one upper-level IOC run per case instead of three.
    """
    ocp = OcpConfig(codegen=codegen)
    subjects = tuple(subjects or DEV_SUBJECTS)
    if quick:
        subjects = subjects[:2]
        return StudyPlan(PlantedRule(), Observation(), QUICK_TARGETS, subjects,
                         subjects[:1], ('F',), ('R',),
                         IocConfig(parallel=False, radii=(0.3,), ocp=ocp))
    return StudyPlan(PlantedRule(), Observation(), tuple(range(1, 10)), subjects, subjects,
                     ('F', 'A'), ('R', 'L'), IocConfig(parallel=False, ocp=ocp))


def timed(function, *args) -> dict:
    """Call ``function(*args)`` and add its ``cpu_time_s`` and ``task_wall_s``."""
    wall, cpu = time.perf_counter(), time.process_time()
    result = function(*args)
    result['cpu_time_s'] = time.process_time() - cpu
    result['task_wall_s'] = time.perf_counter() - wall
    return result


def board_items(plan: StudyPlan) -> list[tuple[str, tuple]]:
    """Return (case id, arguments of :func:`run_board_item`) of the board cases."""
    items = []
    for index, reach in enumerate(board_reaches(plan.rule)):
        if reach.target in plan.board_targets:
            items.append((reach.case_id, (reach, plan.ioc, plan.observation, 1000 + index)))
    return items


def run_board_item(reach, config, observation, seed) -> dict:
    """Run one board case with its times (a worker task)."""
    return timed(run_board_case, reach, config, observation, seed)


def real_cases(plan: StudyPlan, root=None) -> list[IocCase]:
    """Return the trials and per-target means of the plan's subjects (UE-ADL)."""
    kwargs = {'tasks': plan.tasks, 'sides': plan.sides}
    return (trial_cases(root, subjects=plan.trial_subjects, **kwargs)
            + trial_cases(root, subjects=plan.subjects, per_target_mean=True, **kwargs))


def run_real_item(case: IocCase, config: IocConfig) -> dict:
    """Run one real case with its times (a worker task)."""
    return timed(run_case, case, config, True)
