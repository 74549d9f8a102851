"""The board experiment of Sec. 5.1.1 with a planted weight rule (Table 3, Fig. 5).

Twelve start postures (3 q1 x 2 q2 x 2 q3, Table 3's means), nine targets on a vertical
board at 80 % of the arm length in front of the shoulder, 108 reaches. Each reach is the
composite OCP's optimum (eq. 3-6) under weights from a planted rule, observed as a Vicon-
like joint-centre estimate: white noise on shoulder, elbow and wrist. The IOC then has to
find the planted weights again.

The paper gives the board's spacing only in its Fig. 5B, not in its text: here the nine
targets form a 3 x 3 grid, 12 cm apart, the reference point RP (straight ahead of the
shoulder) at the corner shared by the four middle-side targets, so that no target lies on
the shoulder's forward axis, where the 3-DoF model's inverse kinematics is not unique.
Targets are numbered down the columns, T1-T3 the medial column, as the paper's "top row:
T1, T4, T7" implies.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from ioc_worker.arm_model import (
    arm_params_from_anthropometry, ArmParams, forward_kinematics, within_limits,
)
from ioc_worker.batch import case_solver, IocCase, RESULT_SCHEMA, run_case
from ioc_worker.costs import BASIC_COSTS
from ioc_worker.ioc import IocConfig, synthetic_observation
from reach_study.errors import StudyError

# Table 3: mean start angles (q1, q2, q3) of postures P1-P12, degrees.
TABLE_3_DEG = (
    (10.95, 6.58, 12.72), (11.21, 8.78, 33.39), (11.93, 31.90, 13.15), (13.00, 34.45, 37.92),
    (-22.29, 12.46, 14.11), (-23.47, 15.82, 37.88), (-22.89, 37.31, 16.10),
    (-23.64, 41.07, 35.75),
    (42.15, 6.98, 12.28), (40.22, 7.08, 35.40), (35.36, 36.14, 10.06), (35.14, 36.88, 43.44),
)
# Factor levels (Fig. 5A): P1-P4 q1 middle, P5-P8 up, P9-P12 down; within each, q2 side
# for the first two, q3 straight for the odd ones.
Q1_LEVELS = ('middle', 'up', 'down')
Q2_LEVELS = ('side', 'middle')
Q3_LEVELS = ('straight', 'middle')


def level_of(posture: int) -> tuple[int, int, int]:
    """Return the indices of the (q1, q2, q3) levels of posture P1-P12 (1-based)."""
    p = posture - 1
    return p // 4, (p % 4) // 2, p % 2


def level_means_deg() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean angle of every level of q1, q2 and q3 over Table 3's postures, degrees."""
    table = np.array(TABLE_3_DEG)
    levels = np.array([level_of(p) for p in range(1, 13)])
    return tuple(np.array([table[levels[:, j] == k, j].mean() for k in range(n)])
                 for j, n in enumerate((3, 2, 2)))


def start_postures_deg() -> np.ndarray:
    """Return the 12 start postures (12, 3), deg: every combination of the level means.

    Table 3's postures are measured means: q2 differs a little between the two q3 levels
    (by 2.1 deg on average), so q3 would carry part of q2's effect. The level means make
    the 3 x 2 x 2 design exactly factorial, and an absent factor truly absent.
    """
    q1, q2, q3 = level_means_deg()
    return np.array([[q1[a], q2[b], q3[c]] for a, b, c in map(level_of, range(1, 13))])


# The paper's subjects on average (Sec. 5.1.1): 172 cm, 67 kg.
BOARD_ARM = {'height_m': 1.72, 'mass_kg': 67.0, 'sex': 'M'}
BOARD_DISTANCE_FRACTION = 0.8
TARGET_SPACING_M = 0.12
# Grid columns (medial to lateral, model y) and rows (top to bottom, model z) about RP, m.
TARGET_COLUMNS_M = (0.18, 0.06, -0.06)
TARGET_ROWS_M = (0.06, -0.06, -0.18)


@dataclass(frozen=True)
class PlantedRule:
    """The weight rule the synthetic reaches are made with (the truth the IOC must find).

    The dynamics share grows with the discomfort of eq. 13, as the paper reports::

        Dis = (90 - q1S) / 180 + beta1 q2S / 180 + beta2 (q1E - q1S) / 180   (degrees)
        Dyn = dyn_offset + dyn_slope Dis + e,  e ~ N(0, variability^2) per reach
        TC, Enr = (1 - enr_fraction, enr_fraction) Dyn;  HJ, JJ, Geo = kinematic_split (1 - Dyn)

    It depends on q1S, q2S and the target (through q1E), not on q3S: q3S is the absent
    factor the ANOVA must not find. ``e`` is the person's variability from reach to reach
    (without it the planted weights would fit the ANOVA model exactly, and its F tests
    would divide by zero). The energy share is 0 by default: absolute work equals the
    change of potential energy while the joint power keeps its sign, so on many of these
    reaches the energy weight does not change the optimum and a planted share would be
    unobservable; with 0 the IOC must find none where it can see the cost.
    """

    beta1: float = 0.8
    beta2: float = -0.45
    dyn_offset: float = 0.05
    dyn_slope: float = 0.9
    variability: float = 0.02
    enr_fraction: float = 0.0
    kinematic_split: tuple[float, float, float] = (0.3, 0.45, 0.25)
    seed: int = 0

    def discomfort(self, q_start_rad: np.ndarray, q_end_rad: np.ndarray) -> np.ndarray:
        """Return eq. 13 with this rule's betas; postures (..., 3) in rad, result (...)."""
        return discomfort(q_start_rad, q_end_rad, self.beta1, self.beta2)

    def weights(self, q_start_rad: np.ndarray, q_end_rad: np.ndarray,
                variation: np.ndarray | float = 0.0) -> np.ndarray:
        """Return the planted alpha (..., 5), ``BASIC_COSTS`` order, of postures (..., 3).

        Postures in rad; ``variation``: the reach's ``e`` (added to the dynamics share).
        """
        dyn = (self.dyn_offset + self.dyn_slope * self.discomfort(q_start_rad, q_end_rad)
               + variation)
        if np.any((dyn <= 0.0) | (dyn >= 1.0)):
            msg = f'the planted dynamics share leaves (0, 1): {np.min(dyn)}..{np.max(dyn)}'
            raise StudyError(msg)
        kin = 1.0 - dyn
        hj, jj, geo = (share * kin for share in self.kinematic_split)
        by_name = {'HJ': hj, 'JJ': jj, 'TC': (1.0 - self.enr_fraction) * dyn,
                   'Geo': geo, 'Enr': self.enr_fraction * dyn}
        return np.stack([by_name[name] for name in BASIC_COSTS], axis=-1)

    def to_dict(self) -> dict:
        """Return the rule as JSON-ready numbers and its formula."""
        return {'beta1': self.beta1, 'beta2': self.beta2, 'dyn_offset': self.dyn_offset,
                'dyn_slope': self.dyn_slope, 'variability': self.variability,
                'enr_fraction': self.enr_fraction,
                'kinematic_split_hj_jj_geo': list(self.kinematic_split), 'seed': self.seed,
                'formula': 'Dyn = dyn_offset + dyn_slope Dis (eq. 13) + N(0, variability^2); '
                           'TC, Enr = (1 - enr_fraction, enr_fraction) Dyn; HJ, JJ, Geo = '
                           'kinematic_split (1 - Dyn)'}


def discomfort(q_start_rad, q_end_rad, beta1: float, beta2: float) -> np.ndarray:
    """Discomfort of eq. 13 from start and end postures (..., 3), rad; result (...).

    ``Dis = (90 - q1S) / 180 + beta1 q2S / 180 + beta2 (q1E - q1S) / 180`` with angles in
    degrees (q1 = 90 deg: the arm hangs down, the comfortable posture).
    """
    q_s = np.degrees(np.asarray(q_start_rad, dtype=float))
    q_e = np.degrees(np.asarray(q_end_rad, dtype=float))
    return ((90.0 - q_s[..., 0]) / 180.0 + beta1 * q_s[..., 1] / 180.0
            + beta2 * (q_e[..., 0] - q_s[..., 0]) / 180.0)


@dataclass(frozen=True)
class BoardReach:
    """One of the 108 reaches: posture, target, postures in rad and planted weights."""

    case_id: str
    posture: int
    target: int
    q1_level: str
    q2_level: str
    q3_level: str
    q_start_rad: np.ndarray
    q_end_rad: np.ndarray
    target_m: np.ndarray
    alpha: np.ndarray


def board_params() -> ArmParams:
    """Arm of the board study: the paper's mean subject (de Leva's male table)."""
    return arm_params_from_anthropometry(**BOARD_ARM)


def target_positions(params: ArmParams) -> np.ndarray:
    """Return the nine targets in the model frame (shoulder at the origin), shape (9, 3), m."""
    distance = BOARD_DISTANCE_FRACTION * sum(params.lengths_m)
    return np.array([[distance, y, z] for y in TARGET_COLUMNS_M for z in TARGET_ROWS_M])


def inverse_kinematics(wrist_m: np.ndarray, params: ArmParams) -> np.ndarray:
    """Return the posture (3,) that puts the wrist at ``wrist_m`` (model frame), rad.

    The arm plane contains the forward axis and the wrist, so there are two solutions (the
    plane and its opposite); this keeps the one within the joint limits whose elbow is
    lower (less lifted against gravity). Raises :class:`StudyError` if none is reachable.
    """
    w = np.asarray(wrist_m, dtype=float)
    l1, l2 = params.lengths_m
    r = float(np.linalg.norm(w))
    lateral = math.hypot(w[1], w[2])
    if not abs(l1 - l2) < r < l1 + l2 or lateral < 1e-3:
        msg = f'target {w} is out of reach or on the forward axis of the {l1 + l2:.3f} m arm'
        raise StudyError(msg)
    q3 = math.acos((r * r - l1 * l1 - l2 * l2) / (2.0 * l1 * l2))
    found = []
    for sign in (1.0, -1.0):
        q1 = math.atan2(-w[2] / sign, -w[1] / sign)
        q1 = (q1 + math.pi / 2.0) % (2.0 * math.pi) - math.pi / 2.0
        q2 = math.atan2(w[0], sign * lateral) - math.atan2(l2 * math.sin(q3),
                                                           l1 + l2 * math.cos(q3))
        q = np.array([q1, q2, q3])
        elbow, wrist = forward_kinematics(q, params.lengths_m)
        if within_limits(q, params).all() and np.linalg.norm(wrist - w) < 1e-9:
            found.append((float(elbow[2]), q))
    if not found:
        msg = f'no posture within the joint limits reaches {w}'
        raise StudyError(msg)
    return min(found, key=lambda item: item[0])[1]


def board_reaches(rule: PlantedRule = PlantedRule(),
                  params: ArmParams | None = None) -> list[BoardReach]:
    """Return the 108 cases (12 postures x 9 targets) with their planted weights."""
    params = board_params() if params is None else params
    targets = target_positions(params)
    ends = [inverse_kinematics(t, params) for t in targets]
    variation = np.random.default_rng(rule.seed).normal(
        scale=rule.variability, size=(12, len(targets)))
    reaches = []
    for p, start_deg in enumerate(start_postures_deg()):
        q_start = np.radians(start_deg)
        levels = level_of(p + 1)
        for t, (target, q_end) in enumerate(zip(targets, ends)):
            reaches.append(BoardReach(
                case_id=f'board_P{p + 1:02d}_T{t + 1}', posture=p + 1, target=t + 1,
                q1_level=Q1_LEVELS[levels[0]], q2_level=Q2_LEVELS[levels[1]],
                q3_level=Q3_LEVELS[levels[2]], q_start_rad=q_start, q_end_rad=q_end,
                target_m=target, alpha=rule.weights(q_start, q_end, variation[p, t])))
    return reaches


@dataclass(frozen=True)
class Observation:
    """How the synthetic reaches are recorded: a Vicon-like joint-centre estimate.

    White Gaussian noise per axis on shoulder, elbow and wrist (joint centres estimated
    from skin markers scatter by about a millimetre from frame to frame), at ``rate_hz``,
    with rest before and after the reach at the boundary postures.
    """

    noise_m: float = 1e-3
    rate_hz: float = 100.0
    rest_s: float = 0.5
    duration_s: float = 1.0
    shoulder_m: tuple[float, float, float] = (0.0, -0.2, 1.3)

    def to_dict(self) -> dict:
        """Return the recording settings as JSON-ready numbers."""
        return {'noise_m': self.noise_m, 'rate_hz': self.rate_hz, 'rest_s': self.rest_s,
                'duration_s': self.duration_s, 'shoulder_m': list(self.shoulder_m)}


def board_case(reach: BoardReach, ocp, observation: Observation, seed: int) -> IocCase:
    """Synthesise one board reach (the planted optimum, then noise) as an IOC case."""
    x_start = np.concatenate([reach.q_start_rad, np.zeros(6)])
    x_end = np.concatenate([reach.q_end_rad, np.zeros(6)])
    syn = synthetic_observation(ocp, x_start, x_end, observation.duration_s, reach.alpha,
                                rate_hz=observation.rate_hz, rest_s=observation.rest_s,
                                shoulder_m=observation.shoulder_m)
    rng = np.random.default_rng(seed)
    joints = [syn[k] + rng.normal(scale=observation.noise_m, size=syn[k].shape)
              for k in ('shoulder_m', 'elbow_m', 'wrist_m')]
    return IocCase(case_id=reach.case_id, subject='board', side='R', task='board',
                   t_s=syn['t_s'], shoulder_m=joints[0], elbow_m=joints[1],
                   wrist_m=joints[2], window=syn['window'], arm=dict(BOARD_ARM))


def run_board_case(reach: BoardReach, config: IocConfig, observation: Observation,
                   seed: int, compare: bool = True) -> dict:
    """Synthesise and explain one board reach (runs on a worker); return its result.

    The result is :func:`ioc_worker.batch.run_case`'s with the planted weights and the
    design (posture, target, levels, postures) under ``board``.
    """
    solver = case_solver(board_params(), config)
    try:
        case = board_case(reach, solver.ocp, observation, seed)
    except Exception as err:  # noqa: BLE001 - a failing case is reported, not fatal
        return {'schema': RESULT_SCHEMA, 'case_id': reach.case_id, 'status': 'failed',
                'error': f'{type(err).__name__}: {err}'}
    result = run_case(case, config, compare)
    result['board'] = {
        'posture': reach.posture, 'target': reach.target, 'q1_level': reach.q1_level,
        'q2_level': reach.q2_level, 'q3_level': reach.q3_level,
        'q_start_rad': reach.q_start_rad.tolist(), 'q_end_rad': reach.q_end_rad.tolist(),
        'target_m': reach.target_m.tolist(),
        'planted': dict(zip(BASIC_COSTS, reach.alpha.tolist())), 'noise_seed': seed}
    return result
