"""Seed a ProMP for a new task from the composite model (paper Sec. 4.3.1, Fig. 4).

From the observed start posture and a known target wrist position (world frame):

1. ``q_s = G(t_s, t_e, t_w)`` (Sec. 3.2.3, :func:`ioc_worker.arm_model.observe_joint_angles`);
2. ``q_e``: inverse kinematics for the target relative to the shoulder
   (:func:`inverse_kinematics`);
3. ``alpha* = GPR(q_s, q_e)`` (eq. 9): the person model's mean, else default weights;
4. ``T``: given, the mean of previous durations, or :class:`DurationModel`;
5. the OCP (eq. 3, 5) with the task's scale factors (eq. 6, as in the IOC) gives
   ``q*_alpha(t)``, drawn in the world frame by forward kinematics;
6. :meth:`hybrid_predictor.promp.ProMP.from_seed` centres a wide prior on it.

The ProMP has nine world-frame coordinates, shoulder, elbow, wrist xyz (points 0-2 of
``prediction/distribution``), sampled evenly from onset (0) to T.

Shoulder (a documented deviation): the model has no torso, but real shoulders move and
targets often lie beyond the arm from the start shoulder. The shoulder therefore moves by
``shoulder_lean_ratio * (target - start wrist)`` (least-squares fit on observed reaches)
with a minimum-jerk profile; 0 keeps it fixed, as in the paper. A target still beyond
``reach_limit_ratio`` of the reach is handled by ``out_of_reach``: ``'lean'`` (the shoulder
moves further, the wrist ends at the target), ``'clamp'`` (the target moves onto the
reachable sphere, see ``Seed.target_shortfall_m``) or ``'raise'``
(:class:`UnreachableTargetError`).

Elbow swivel: the 3-DoF model fixes the elbow by the wrist; a real one also turns about the
shoulder-wrist axis. ``elbow_swivel='least_motion'`` turns each seed elbow to the point of
that circle nearest the observed start elbow (:func:`least_motion_elbow`).

Start anchoring (``anchor_start``): the observed-minus-model start offsets of elbow and
wrist (measured vs. observed segment lengths) are added with weight ``1 - s(t / T)``, so the
seed starts at the observed posture and still ends at the target.

Inverse kinematics: the wrist fixes the elbow angle (law of cosines) and the arm plane;
of the in-limit candidates (two elbow branches, ``q1 + pi`` descriptions) the one with the
least squared joint change from the start posture is taken, keeping the elbow's side.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import math
import time
from typing import Any, Sequence

import numpy as np

from hybrid_predictor.errors import SeedingError, UnreachableTargetError
from hybrid_predictor.minimum_jerk import normalised_profile
from hybrid_predictor.promp import ProMP
from ioc_worker.arm_model import (
    ArmParams, check_side, forward_kinematics, mirror_for_side, observe_joint_angles,
    world_from_model,
)
from ioc_worker.costs import arm_parameter_vector, BASIC_COSTS, cost_index, N_COSTS
from ioc_worker.errors import ArmModelError, OcpSolveError
from ioc_worker.gpr import posture_inputs
from ioc_worker.ioc import basic_weights, sample_solution
from ioc_worker.ocp import OcpConfig, OcpSolution, ReachingOcp
from ioc_worker.person_model import PersonModel
from reach_common.settings import check_settings, setting

SEED_DIMS = 9
# The wrist's coordinates (the known target).
WRIST_DIMS = (6, 7, 8)
OUT_OF_REACH_POLICIES = ('lean', 'clamp', 'raise')
ELBOW_SWIVEL_POLICIES = ('least_motion', 'model')
# Distance tolerance of the reachability test (floating-point slack of |p|), m.
_REACH_TOL_M = 1e-9
# Distance from the shoulder-wrist axis below which an elbow has no swivel direction, m.
_SWIVEL_TOL_M = 1e-9


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DurationModel:
    """Reach duration from the wrist travel: ``T = a + b * d`` (Sec. 4.3.1).

    Prefer a person's previous durations when there are some.
    """

    # a and b: least-squares fit on the UE-ADL reach windows (docs/tuning/prediction.md).
    intercept_s: float = setting(0.497, 'Duration a of a reach over no distance', unit='s')
    slope_s_per_m: float = setting(1.793, 'Duration b per metre of wrist travel', unit='s/m')
    min_duration_s: float = setting(0.3, 'Shortest predicted duration', unit='s', low=0.0,
                                    low_open=True)
    max_duration_s: float = setting(3.0, 'Longest predicted duration', unit='s', low=0.0,
                                    low_open=True)

    def __post_init__(self) -> None:
        """Check every setting and that the clip range is ordered."""
        check_settings(self, SeedingError, 'duration.')
        if self.min_duration_s > self.max_duration_s:
            msg = (f'duration.min_duration_s: expected <= max_duration_s '
                   f'({self.max_duration_s}), got {self.min_duration_s}')
            raise SeedingError(msg)

    def duration_s(self, distance_m: float) -> float:
        """Return the predicted duration of a reach over ``distance_m``, s."""
        value = self.intercept_s + self.slope_s_per_m * float(distance_m)
        return float(np.clip(value, self.min_duration_s, self.max_duration_s))


@dataclass(frozen=True)
class SeedConfig:
    """Settings of :class:`CompositeModelSeeder` (``seeding.seed.*``).

    ``spread_samples`` n > 0 (with a person model): the RMS deviation of the OCP solutions
    of n GPR weight samples (``Seed.weight_spread_m``) is added to ``prior_std_m`` in
    quadrature.
    """

    # About the spread of repetitions plus the seed's error (docs/tuning/prediction.md).
    prior_std_m: float = setting(0.03, 'Prior std of the ProMP around the seed', unit='m',
                                 low=0.0, low_open=True)
    n_basis: int = setting(10, 'ProMP basis functions per coordinate', low=2)
    n_samples: int = setting(101, 'Samples of the seed trajectory, evenly spaced from 0 to T',
                             low=2)
    duration: DurationModel = setting(description='Duration without a given one and without '
                                                  'previous durations',
                                      default_factory=DurationModel)
    # Torque change with a little joint jerk: the IOC finds TC-dominated weights on UE-ADL.
    default_weights: tuple[float, ...] = setting((0.0, 0.02, 0.98, 0.0, 0.0),
                                                 'alpha (HJ, JJ, TC, Geo, Enr) without a '
                                                 'person model', low=0.0)
    shoulder_lean_ratio: float = setting(0.230, 'Shoulder over wrist displacement of the seed '
                                                '(0: fixed shoulder)', low=0.0, high=1.0,
                                         high_open=True)
    # The largest final wrist-shoulder distance observed on UE-ADL, in arm lengths.
    reach_limit_ratio: float = setting(0.98, 'Largest wrist-shoulder distance of the target '
                                             "posture over the arm's reach", low=0.0,
                                       low_open=True, high=1.0)
    out_of_reach: str = setting('lean', 'What to do with a target beyond reach_limit_ratio',
                                choices=OUT_OF_REACH_POLICIES)
    anchor_start: bool = setting(True, 'Blend the observed-minus-model start offset out over '
                                       'the reach')
    elbow_swivel: str = setting('least_motion', 'Elbow on its circle about the shoulder-wrist '
                                                'axis: nearest the observed start elbow or the '
                                                "model's", choices=ELBOW_SWIVEL_POLICIES)
    task_scales: bool = setting(True, 'Scale factors S of eq. 6 for the task (five single-cost '
                                      'OCPs); false: S = 1, faster')
    ocp: OcpConfig = setting(description="The OCP's discretisation (built once per arm and "
                                         'process)',
                             default_factory=lambda: OcpConfig(codegen=True))
    promp_options: tuple[tuple[str, Any], ...] = setting((), 'Further ProMP constructor '
                                                             'arguments as (name, value) pairs')
    # Off: the weights' spread is negligible next to what the model lacks.
    spread_samples: int = setting(0, 'GPR weight samples whose OCP spread widens the prior '
                                     '(0: prior_std_m alone)', low=0)
    spread_random_state: int = setting(0, 'Seed of the weight samples')
    # About the scatter of the final wrist position between repetitions of a task.
    target_std_m: float | None = setting(0.01, "Prior std of the wrist's end at the known "
                                               'target (None: unconstrained)',
                                         unit='m', low=0.0, low_open=True, optional=True)

    def __post_init__(self) -> None:
        """Check every setting; raise :class:`SeedingError` naming the first bad one."""
        check_settings(self, SeedingError, 'seeding.seed.')
        weights = self.default_weights
        if len(weights) != len(BASIC_COSTS) or not any(w > 0.0 for w in weights):
            msg = (f'seeding.seed.default_weights: expected {len(BASIC_COSTS)} weights '
                   f'{BASIC_COSTS}, not all zero, got {weights!r}')
            raise SeedingError(msg)


@dataclass(frozen=True)
class Seed:
    """A ProMP prior for one task and how it was made (Sec. 4.3.1).

    Attributes
    ----------
    promp : ProMP
        9 world-frame coordinates, no demonstration yet.
    q_start_rad, q_end_rad : ndarray, shape (3,)
        ``q_s`` (clipped into the joint limits) and ``q_e``.
    alpha : ndarray, shape (5,)
        ``alpha*`` in ``BASIC_COSTS`` order, on the simplex.
    duration_s : float
    duration_source : str
        ``'given'``, ``'previous'`` or ``'model'``.
    t_s : ndarray, shape (n,)
        0 to T, s.
    positions_m : ndarray, shape (n, 9)
        ``t*_alpha``, world frame.
    target_m, shoulder_end_m : ndarray, shape (3,)
        The wrist end used (the target or its clamp) and the final shoulder.
    target_shortfall_m : float
        Distance from the requested target to ``target_m`` (0 unless clamped).
    scales : ndarray, shape (7,)
        S (eq. 6).
    solution : OcpSolution
    prior_std_m, weight_spread_m : float
        The ProMP's prior std and the weight spread added to it (0 if off), m.
    solve_time_s, total_time_s : float
        Wall time of the OCP solves and of the whole seed, s.
    """

    promp: ProMP
    q_start_rad: np.ndarray
    q_end_rad: np.ndarray
    alpha: np.ndarray
    duration_s: float
    duration_source: str
    t_s: np.ndarray
    positions_m: np.ndarray
    target_m: np.ndarray
    target_shortfall_m: float
    shoulder_end_m: np.ndarray
    scales: np.ndarray
    solution: OcpSolution = field(repr=False)
    prior_std_m: float = 0.1
    weight_spread_m: float = 0.0
    solve_time_s: float = 0.0
    total_time_s: float = 0.0

    @property
    def wrist_m(self) -> np.ndarray:
        """Return the seed wrist trajectory, (n, 3) world frame."""
        return self.positions_m[:, 6:9]

    @property
    def elbow_m(self) -> np.ndarray:
        """Return the seed elbow trajectory, (n, 3) world frame."""
        return self.positions_m[:, 3:6]

    @property
    def shoulder_m(self) -> np.ndarray:
        """Return the seed shoulder trajectory, (n, 3) world frame."""
        return self.positions_m[:, 0:3]


# --------------------------------------------------------------------------------------
# Inverse kinematics
# --------------------------------------------------------------------------------------

def _check_point(value: Any, what: str) -> np.ndarray:
    point = np.asarray(value, dtype=float)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        msg = f'{what}: expected a finite position of shape (3,), got {np.shape(value)} {value!r}'
        raise SeedingError(msg)
    return point


def reach_range_m(params: ArmParams) -> tuple[float, float]:
    """Return the (smallest, largest) shoulder-wrist distance the limits allow, m.

    The distance ``sqrt(l1^2 + l2^2 + 2 l1 l2 cos q3)`` depends on the elbow angle only.
    """
    l1, l2 = params.lengths_m
    lo, hi = float(params.q_min_rad[2]), float(params.q_max_rad[2])
    straightest = 0.0 if lo <= 0.0 <= hi else min(abs(lo), abs(hi))
    most_bent = min(max(abs(lo), abs(hi)), math.pi)

    def distance(q3: float) -> float:
        return math.sqrt(max(l1 ** 2 + l2 ** 2 + 2.0 * l1 * l2 * math.cos(q3), 0.0))

    return distance(most_bent), distance(straightest)


def _representatives(angle: float, low: float, high: float, tol: float) -> list[float]:
    """Return the values ``angle + 2 pi k`` inside ``[low - tol, high + tol]``."""
    base = (angle + math.pi) % (2.0 * math.pi) - math.pi
    out = []
    for k in (-2, -1, 0, 1, 2):
        value = base + 2.0 * math.pi * k
        if low - tol <= value <= high + tol:
            out.append(float(np.clip(value, low, high)))
    return out


def ik_candidates(wrist_model_m: Any, params: ArmParams, q1_free_rad: float = math.pi / 2,
                  tol_rad: float = 1e-9) -> np.ndarray:
    """Return all in-limit arm-model postures, (m, 3) (possibly empty), with the wrist there.

    ``wrist_model_m`` (3,) is in the model frame (shoulder origin, right arm);
    ``q1_free_rad`` is q1 when undetermined (wrist on the forward axis); ``tol_rad`` is
    the slack on the joint limits.

    Raises
    ------
    UnreachableTargetError
        The point is nearer or farther than the segment lengths allow.
    """
    p = _check_point(wrist_model_m, 'wrist_model_m')
    l1, l2 = params.lengths_m
    r = float(np.linalg.norm(p))
    cos_q3 = (r ** 2 - l1 ** 2 - l2 ** 2) / (2.0 * l1 * l2)
    slack = _REACH_TOL_M * (l1 + l2) / (l1 * l2)
    if not -1.0 - slack <= cos_q3 <= 1.0 + slack:
        msg = (f'wrist position {p} m is {r:.4f} m from the shoulder; the arm reaches '
               f'[{abs(l1 - l2):.4f}, {l1 + l2:.4f}] m (upper arm {l1:.4f} m, '
               f'forearm {l2:.4f} m)')
        raise UnreachableTargetError(msg)
    q3_abs = math.acos(float(np.clip(cos_q3, -1.0, 1.0)))
    rho = math.hypot(p[1], p[2])
    # The plane of q1 has the in-plane unit vector (0, -cos q1, -sin q1) normal to x.
    theta = math.atan2(-p[2], -p[1]) if rho > 1e-12 else float(q1_free_rad)
    q_min, q_max = params.q_min_rad, params.q_max_rad
    found = []
    for q1_raw in (theta, theta + math.pi):
        c1, s1 = math.cos(q1_raw), math.sin(q1_raw)
        down = -(c1 * p[1] + s1 * p[2])
        phi = math.atan2(p[0], down)
        for q3 in {q3_abs, -q3_abs}:
            q2_raw = phi - math.atan2(l2 * math.sin(q3), l1 + l2 * math.cos(q3))
            for q1 in _representatives(q1_raw, q_min[0], q_max[0], tol_rad):
                for q2 in _representatives(q2_raw, q_min[1], q_max[1], tol_rad):
                    if q_min[2] - tol_rad <= q3 <= q_max[2] + tol_rad:
                        found.append((q1, q2, float(np.clip(q3, q_min[2], q_max[2]))))
    if not found:
        return np.empty((0, 3))
    return np.unique(np.round(np.array(found), 12), axis=0)


def inverse_kinematics(wrist_model_m: Any, params: ArmParams,
                       q_reference_rad: Any | None = None) -> np.ndarray:
    """Return the (3,) posture with the wrist there closest to ``q_reference_rad``.

    ``wrist_model_m`` (3,) in the model frame (shoulder origin, right arm: mirror a left
    arm with :func:`ioc_worker.arm_model.mirror_for_side`); the reference defaults to
    ``(pi/2, 0, pi/2)`` (arm hanging, elbow at a right angle). Least squared joint change
    among :func:`ik_candidates`.

    Raises
    ------
    UnreachableTargetError
        Out of the arm's reach, or no solution inside the joint limits.
    """
    q_ref = np.array([math.pi / 2, 0.0, math.pi / 2]) if q_reference_rad is None else (
        _check_point(q_reference_rad, 'q_reference_rad'))
    candidates = ik_candidates(wrist_model_m, params, q1_free_rad=float(q_ref[0]))
    if len(candidates) == 0:
        msg = (f'wrist position {np.asarray(wrist_model_m, dtype=float)} m: no posture '
               f'inside the joint limits [{params.q_min_rad}, {params.q_max_rad}] rad '
               f'reaches it')
        raise UnreachableTargetError(msg)
    cost = np.sum((candidates - q_ref) ** 2, axis=1)
    return candidates[int(np.argmin(cost))].copy()


# --------------------------------------------------------------------------------------
# OCP cache
# --------------------------------------------------------------------------------------

_OCP_CACHE: dict[tuple, ReachingOcp] = {}


def least_motion_elbow(shoulder_m: np.ndarray, elbow_m: np.ndarray, wrist_m: np.ndarray,
                       reference_m: np.ndarray) -> np.ndarray:
    """Turn each elbow about its shoulder-wrist axis to the point nearest ``reference_m``.

    Segment lengths and wrist stay (Rodrigues rotation towards the reference's normal
    component); an elbow on the axis (within 1 nm) stays. Inputs (n, 3) and reference
    (3,), same frame; returns (n, 3).
    """
    axis = wrist_m - shoulder_m
    axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    arm = elbow_m - shoulder_m
    ref = reference_m[None, :] - shoulder_m
    normal_arm = arm - axis * np.sum(axis * arm, axis=1, keepdims=True)
    normal_ref = ref - axis * np.sum(axis * ref, axis=1, keepdims=True)
    angle = np.arctan2(np.sum(np.cross(normal_arm, normal_ref) * axis, axis=1),
                       np.sum(normal_arm * normal_ref, axis=1))
    # No direction to turn to (a point on the axis, to rounding): stay.
    degenerate = ((np.linalg.norm(normal_ref, axis=1) <= _SWIVEL_TOL_M)
                  | (np.linalg.norm(normal_arm, axis=1) <= _SWIVEL_TOL_M))
    angle = np.where(degenerate, 0.0, angle)[:, None]
    cos, sin = np.cos(angle), np.sin(angle)
    turned = (arm * cos + np.cross(axis, arm) * sin
              + axis * np.sum(axis * arm, axis=1, keepdims=True) * (1.0 - cos))
    return shoulder_m + turned


def shared_ocp(params: ArmParams, config: OcpConfig) -> ReachingOcp:
    """Return a ReachingOcp for this arm and configuration, built once per process."""
    key = (tuple(arm_parameter_vector(params)), tuple(params.q_min_rad),
           tuple(params.q_max_rad), float(params.gravity_mps2), config)
    ocp = _OCP_CACHE.get(key)
    if ocp is None:
        ocp = _OCP_CACHE[key] = ReachingOcp(params, config)
    return ocp


# --------------------------------------------------------------------------------------
# Seeder
# --------------------------------------------------------------------------------------

class CompositeModelSeeder:
    """Seed ProMPs of one person's arm from the composite model (Sec. 4.3.1).

    Parameters
    ----------
    arm_params : ArmParams
        The person's arm (segment lengths, masses, joint limits).
    ocp : ReachingOcp, optional
        An OCP of this arm; default one from the per-process cache (:func:`shared_ocp`).
    config : SeedConfig
    """

    def __init__(self, arm_params: ArmParams, ocp: ReachingOcp | None = None,
                 config: SeedConfig = SeedConfig()) -> None:
        """Take the arm and its OCP (built now if not given and not cached)."""
        if not isinstance(arm_params, ArmParams):
            msg = f'arm_params: expected ArmParams, got {type(arm_params).__name__}'
            raise SeedingError(msg)
        if ocp is not None and not np.allclose(arm_parameter_vector(ocp.params),
                                               arm_parameter_vector(arm_params)):
            msg = ('ocp: expected a ReachingOcp of the same arm, got one with parameters '
                   f'{arm_parameter_vector(ocp.params)} instead of '
                   f'{arm_parameter_vector(arm_params)}')
            raise SeedingError(msg)
        self.arm_params = arm_params
        self.config = config
        self.ocp = shared_ocp(arm_params, config.ocp) if ocp is None else ocp
        self._last_solution: OcpSolution | None = None

    # ----------------------------------------------------------------------------------

    def start_posture(self, shoulder_m: np.ndarray, elbow_m: np.ndarray, wrist_m: np.ndarray,
                      side: str) -> np.ndarray:
        """Return q_s = G(shoulder, elbow, wrist), clipped into the joint limits (3,)."""
        try:
            q = observe_joint_angles(shoulder_m[None], elbow_m[None], wrist_m[None],
                                     side=side).q_rad[0]
        except ArmModelError as error:
            msg = f'start posture: {error}'
            raise SeedingError(msg) from error
        return np.clip(q, self.arm_params.q_min_rad, self.arm_params.q_max_rad)

    def place_target(self, shoulder_m: np.ndarray, wrist_m: np.ndarray,
                     target_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Return the final shoulder (3,), the wrist target used (3,) and the shortfall, m."""
        cfg = self.config
        shoulder_end = shoulder_m + cfg.shoulder_lean_ratio * (target_m - wrist_m)
        r_min, r_max = reach_range_m(self.arm_params)
        limit = cfg.reach_limit_ratio * r_max
        offset = target_m - shoulder_end
        r = float(np.linalg.norm(offset))
        if r <= limit and r >= r_min:
            return shoulder_end, target_m.copy(), 0.0
        if r > limit and cfg.out_of_reach == 'lean':
            shoulder_end = shoulder_end + (r - limit) * offset / r
            return shoulder_end, target_m.copy(), 0.0
        if cfg.out_of_reach == 'clamp' and r > 1e-9:
            radius = min(max(r, r_min * (1.0 + 1e-9)), limit)
            used = shoulder_end + radius * offset / r
            return shoulder_end, used, float(np.linalg.norm(used - target_m))
        msg = (f'target {target_m} m is {r:.4f} m from the shoulder at the end of the reach '
               f'{shoulder_end} m; the arm reaches [{r_min:.4f}, {limit:.4f}] m '
               f'(reach_limit_ratio {cfg.reach_limit_ratio} of {r_max:.4f} m, '
               f"out_of_reach='{cfg.out_of_reach}')")
        raise UnreachableTargetError(msg)

    def weights(self, q_start_rad: np.ndarray, q_end_rad: np.ndarray,
                person_model: Any | None) -> np.ndarray:
        """Return alpha* (5,), the mean of the weight model at (q_s, q_e) (eq. 9)."""
        if person_model is None:
            alpha = np.asarray(self.config.default_weights, dtype=float)
        elif isinstance(person_model, PersonModel):
            alpha = np.asarray(person_model.predict(q_start_rad, q_end_rad))[0]
        elif hasattr(person_model, 'predict'):
            alpha = np.asarray(person_model.predict(posture_inputs(q_start_rad, q_end_rad)))[0]
        else:
            msg = ('person_model: expected a PersonModel, a WeightGpr/PersonGpr or None, '
                   f'got {type(person_model).__name__}')
            raise SeedingError(msg)
        if alpha.shape != (len(BASIC_COSTS),) or not np.all(np.isfinite(alpha)):
            msg = f'person_model: expected a (5,) weight vector, got {alpha!r}'
            raise SeedingError(msg)
        return alpha / alpha.sum()

    def duration(self, distance_m: float, duration_s: float | None,
                 previous_durations_s: Sequence[float] | None) -> tuple[float, str]:
        """Return T and where it came from: given, previous durations' mean, or model."""
        if duration_s is not None:
            value = float(duration_s)
            if not (math.isfinite(value) and value > 0.0):
                msg = f'duration_s: expected a finite positive duration, got {duration_s!r}'
                raise SeedingError(msg)
            return value, 'given'
        if previous_durations_s is not None and len(previous_durations_s) > 0:
            values = np.asarray(previous_durations_s, dtype=float)
            if values.ndim != 1 or not np.all(np.isfinite(values)) or np.any(values <= 0):
                msg = ('previous_durations_s: expected finite positive durations, got '
                       f'{previous_durations_s!r}')
                raise SeedingError(msg)
            return float(values.mean()), 'previous'
        return self.config.duration.duration_s(distance_m), 'model'

    def _solve(self, q_start: np.ndarray, q_end: np.ndarray, duration_s: float,
               alpha: np.ndarray, scales: np.ndarray | None = None
               ) -> tuple[OcpSolution, np.ndarray]:
        weights = basic_weights(alpha)
        # Energy or geodesic alone leave the timing free: the IOC's joint-jerk floor.
        jj = cost_index('JJ')
        floor = self.ocp.config.single_cost_regularization * max(float(alpha.max()), 1e-12)
        weights[jj] = max(weights[jj], floor)
        if scales is None:
            scales = (self.ocp.scale_factors(q_start, q_end, duration_s, normalise=True)
                      if self.config.task_scales else np.ones(N_COSTS))
        solution = None
        starts = (self._last_solution, None) if self._last_solution is not None else (None,)
        for warm in starts:
            try:
                solution = self.ocp.solve(q_start, q_end, duration_s, weights, scales,
                                          warm_start=warm)
                break
            except OcpSolveError:
                if warm is None:
                    raise
        self._last_solution = solution
        return solution, scales

    def _positions(self, solution: OcpSolution, t_s: np.ndarray,
                   start: tuple[np.ndarray, np.ndarray, np.ndarray], shoulder_end: np.ndarray,
                   side: str) -> np.ndarray:
        """Seed positions (n, 9): q*(t) drawn in the world frame (Sec. 3.2.3 in reverse)."""
        shoulder, elbow, wrist = start
        q_t = sample_solution(solution, t_s)
        elbow_model, wrist_model = forward_kinematics(q_t, self.arm_params.lengths_m)
        s = normalised_profile(t_s / t_s[-1])[:, None]
        shoulder_t = shoulder + s * (shoulder_end - shoulder)
        elbow_t = world_from_model(elbow_model, shoulder_t, side)
        wrist_t = world_from_model(wrist_model, shoulder_t, side)
        if self.config.elbow_swivel == 'least_motion':
            elbow_t = least_motion_elbow(shoulder_t, elbow_t, wrist_t, elbow)
        if self.config.anchor_start:
            elbow_t = elbow_t + (1.0 - s) * (elbow - elbow_t[0])
            wrist_t = wrist_t + (1.0 - s) * (wrist - wrist_t[0])
        return np.hstack([shoulder_t, elbow_t, wrist_t])

    def _weight_spread(self, person_model: Any, q_start: np.ndarray, q_end: np.ndarray,
                       duration_s: float, scales: np.ndarray, positions: np.ndarray,
                       t_s: np.ndarray, start: tuple[np.ndarray, np.ndarray, np.ndarray],
                       shoulder_end: np.ndarray, side: str) -> float:
        """RMS deviation (m) from the seed of the OCP reaches of sampled GPR weights."""
        gpr = person_model.gpr if isinstance(person_model, PersonModel) else person_model
        if not hasattr(gpr, 'sample'):
            msg = (f'person_model: spread_samples needs a model with sample(), got '
                   f'{type(person_model).__name__}')
            raise SeedingError(msg)
        samples = np.asarray(gpr.sample(posture_inputs(q_start, q_end),
                                        self.config.spread_samples,
                                        random_state=self.config.spread_random_state))[0]
        squared = []
        for alpha in samples:
            try:
                solution, _ = self._solve(q_start, q_end, duration_s, alpha / alpha.sum(),
                                          scales)
            except OcpSolveError:
                continue  # a sample IPOPT cannot solve adds no spread information
            drawn = self._positions(solution, t_s, start, shoulder_end, side)
            squared.append(np.mean((drawn - positions) ** 2))
        return float(math.sqrt(np.mean(squared))) if squared else 0.0

    def seed(self, start_shoulder_m: Any, start_elbow_m: Any, start_wrist_m: Any,
             target_wrist_m: Any, side: str, person_model: Any | None = None,
             duration_s: float | None = None,
             previous_durations_s: Sequence[float] | None = None) -> Seed:
        """Build the ProMP prior of a new task (Sec. 4.3.1).

        Parameters
        ----------
        start_shoulder_m, start_elbow_m, start_wrist_m, target_wrist_m : array_like, shape (3,)
            World frame, m.
        side : {'R', 'L'}
            A left arm is mirrored into the right-arm model.
        person_model : PersonModel or WeightGpr or PersonGpr, optional
            None takes ``config.default_weights``.
        duration_s : float, optional
            T; default the mean of ``previous_durations_s`` (s), else ``config.duration``.
        previous_durations_s : sequence of float, optional

        Raises
        ------
        SeedingError
            Malformed arguments.
        UnreachableTargetError
            The target is out of reach under ``config.out_of_reach``.
        OcpSolveError
            IPOPT failed on the task.
        """
        started = time.perf_counter()
        try:
            side = check_side(side)
        except ArmModelError as error:
            raise SeedingError(str(error)) from error
        shoulder = _check_point(start_shoulder_m, 'start_shoulder_m')
        elbow = _check_point(start_elbow_m, 'start_elbow_m')
        wrist = _check_point(start_wrist_m, 'start_wrist_m')
        target = _check_point(target_wrist_m, 'target_wrist_m')
        cfg = self.config

        q_start = self.start_posture(shoulder, elbow, wrist, side)
        shoulder_end, target_used, shortfall = self.place_target(shoulder, wrist, target)
        q_end = inverse_kinematics(mirror_for_side(target_used - shoulder_end, side),
                                   self.arm_params, q_reference_rad=q_start)
        alpha = self.weights(q_start, q_end, person_model)
        travel_m = float(np.linalg.norm(target_used - wrist))
        duration, source = self.duration(travel_m, duration_s, previous_durations_s)

        solve_started = time.perf_counter()
        solution, scales = self._solve(q_start, q_end, duration, alpha)
        solve_time = time.perf_counter() - solve_started

        t_s = np.linspace(0.0, duration, cfg.n_samples)
        start = (shoulder, elbow, wrist)
        positions = self._positions(solution, t_s, start, shoulder_end, side)
        spread = 0.0
        if cfg.spread_samples > 0 and person_model is not None:
            spread_started = time.perf_counter()
            spread = self._weight_spread(person_model, q_start, q_end, duration, scales,
                                         positions, t_s, start, shoulder_end, side)
            solve_time += time.perf_counter() - spread_started
        prior_std = math.hypot(cfg.prior_std_m, spread)
        options = dict(cfg.promp_options)
        if cfg.target_std_m is not None:
            options.setdefault('end_std_m', cfg.target_std_m)
            options.setdefault('end_dims', WRIST_DIMS)
        promp = ProMP.from_seed(positions, duration, prior_std_m=prior_std,
                                n_basis=cfg.n_basis, **options)
        return Seed(
            promp=promp, q_start_rad=q_start, q_end_rad=q_end, alpha=alpha,
            duration_s=duration, duration_source=source, t_s=t_s, positions_m=positions,
            target_m=target_used, target_shortfall_m=shortfall, shoulder_end_m=shoulder_end,
            scales=scales, solution=solution, prior_std_m=prior_std, weight_spread_m=spread,
            solve_time_s=solve_time,
            total_time_s=time.perf_counter() - started,
        )
