"""Fixtures shared by the test modules."""

import pytest

from ioc_worker.arm_model import arm_params_from_anthropometry
from reach_eval.ue_adl import load_person, load_subjects


@pytest.fixture(scope='module')
def adl003():
    """ADL003's right arm model and its first two right-arm trials (UE-ADL)."""
    info = load_subjects()['ADL003']
    trials = [t for t in load_person('ADL003') if t.side == 'R'][:2]
    params = arm_params_from_anthropometry(
        height_m=info.height_m, mass_kg=info.mass_kg, upper_arm_m=info.upper_arm_m['R'],
        forearm_m=info.forearm_m['R'])
    return params, trials
