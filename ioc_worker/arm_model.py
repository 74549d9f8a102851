"""3-DoF human arm model (paper Sec. 3.1): kinematics, observation transform, dynamics.

Joints and frames
-----------------
Model frame: origin at the shoulder, world axes (REP-103: x forward, y left, z up). The
model is a right arm; a left arm is mirrored (y -> -y) in and out. All angles zero: arm
stretched horizontally to the side (along -y).

- ``q1`` shoulder pitch: arm plane about the forward axis; positive lowers the arm,
  ``pi/2`` hangs down.
- ``q2`` shoulder yaw: upper arm within the plane; positive swings it forward.
- ``q3`` elbow flexion within the same plane; 0 is the straight arm.

Shoulder roll is neglected, as in the paper. Of the chains fitting the paper's joint names
this one fits the UE-ADL recordings best; its only singularity (``q2 = +-pi/2``, upper arm
straight forward) lies outside the recorded reaches.

Dynamics
--------
``tau = M(q) q'' + C(q, q') q' + G(q)`` (eq. 1) of two rigid links (upper arm; forearm with
the hand rigidly attached), segment parameters from de Leva (1996) scaled by body mass and
segment length; measured lengths override the stature-based ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import casadi as ca
import numpy as np

from ioc_worker.errors import ArmModelError

GRAVITY_MPS2 = 9.81
N_JOINTS = 3

# de Leva (1996), Table 4: reference length (mm), mass (% body mass), centre of mass (%
# length from the proximal joint), radii of gyration (% length) about the sagittal, transverse
# and long axes. Hand: wrist joint centre to the third metacarpale.
_DE_LEVA_1996 = {
    'M': {
        'stature_mm': 1741.0,
        'upper_arm': (281.7, 2.71, 57.72, 28.5, 26.9, 15.8),
        'forearm': (268.9, 1.62, 45.74, 27.6, 26.5, 12.1),
        'hand': (86.2, 0.61, 79.00, 62.8, 51.3, 40.1),
    },
    'F': {
        'stature_mm': 1735.0,
        'upper_arm': (275.1, 2.55, 57.54, 27.8, 26.0, 14.8),
        'forearm': (264.3, 1.38, 45.59, 26.1, 25.7, 9.4),
        'hand': (78.0, 0.56, 74.74, 53.1, 45.4, 33.5),
    },
}

# Joint limits (rad): q1 60 deg above horizontal to 60 deg past hanging down; q2 60 deg
# extension to 150 deg flexion; q3 straight to 150 deg flexion (no hyperextension).
DEFAULT_Q_MIN_RAD = np.radians([-60.0, -60.0, 0.0])
DEFAULT_Q_MAX_RAD = np.radians([150.0, 150.0, 150.0])


@dataclass(frozen=True)
class Segment:
    """Rigid-body parameters of one link, expressed in its joint frame.

    The link lies along -y from its proximal joint; z is the flexion axis, x transverse.
    ``com_m``: centre of mass from the proximal joint; ``inertia_kgm2``: principal moments
    about it, (I_x transverse, I_y long axis, I_z flexion axis).
    """

    length_m: float
    mass_kg: float
    com_m: float
    inertia_kgm2: tuple[float, float, float]


@dataclass(frozen=True)
class ArmParams:
    """Parameters of the 3-DoF arm model.

    ``forearm`` includes the hand's mass and inertia; ``q_min_rad``, ``q_max_rad`` have
    shape (3,); gravity acts along -z.
    """

    upper_arm: Segment
    forearm: Segment
    q_min_rad: np.ndarray = field(default_factory=lambda: DEFAULT_Q_MIN_RAD.copy())
    q_max_rad: np.ndarray = field(default_factory=lambda: DEFAULT_Q_MAX_RAD.copy())
    gravity_mps2: float = GRAVITY_MPS2

    @property
    def lengths_m(self) -> tuple[float, float]:
        """(upper-arm length, forearm length) in metres."""
        return (self.upper_arm.length_m, self.forearm.length_m)

    def with_lengths(self, upper_arm_m: float, forearm_m: float) -> ArmParams:
        """Return a copy with new segment lengths, centres and inertias rescaled."""
        return replace(
            self,
            upper_arm=_rescale(self.upper_arm, upper_arm_m),
            forearm=_rescale(self.forearm, forearm_m),
        )


def _rescale(segment: Segment, length_m: float) -> Segment:
    check_length(length_m, 'segment length')
    ratio = length_m / segment.length_m
    return Segment(
        length_m=float(length_m),
        mass_kg=segment.mass_kg,
        com_m=segment.com_m * ratio,
        inertia_kgm2=tuple(i * ratio ** 2 for i in segment.inertia_kgm2),
    )


def check_length(length_m: float, what: str) -> None:
    """Raise ArmModelError unless ``length_m`` is a plausible human segment length."""
    if not np.isfinite(length_m) or not 0.05 <= length_m <= 0.8:
        msg = f'{what} must be a finite length in [0.05, 0.8] m, got {length_m!r}'
        raise ArmModelError(msg)


def arm_params_from_anthropometry(
    height_m: float = 1.75,
    mass_kg: float = 75.0,
    sex: str = 'M',
    upper_arm_m: float | None = None,
    forearm_m: float | None = None,
) -> ArmParams:
    """Build arm parameters from body height and mass with de Leva's (1996) tables.

    ``sex`` ('M' or 'F') selects the table. Measured ``upper_arm_m``, ``forearm_m`` (joint
    centres) replace the stature-based lengths; centres of mass and radii of gyration stay
    the same fractions. The forearm includes the hand. Raises :class:`ArmModelError`.
    """
    if sex not in _DE_LEVA_1996:
        msg = f"sex must be 'M' or 'F', got {sex!r}"
        raise ArmModelError(msg)
    if not (np.isfinite(height_m) and 1.0 <= height_m <= 2.5):
        msg = f'height_m must be in [1.0, 2.5] m, got {height_m!r}'
        raise ArmModelError(msg)
    if not (np.isfinite(mass_kg) and 20.0 <= mass_kg <= 250.0):
        msg = f'mass_kg must be in [20, 250] kg, got {mass_kg!r}'
        raise ArmModelError(msg)
    table = _DE_LEVA_1996[sex]
    scale = height_m * 1000.0 / table['stature_mm']

    def segment(name: str, length_m: float | None) -> tuple[float, float, float, np.ndarray]:
        ref_mm, mass_pct, com_pct, r_sag, r_trans, r_long = table[name]
        length = ref_mm * scale / 1000.0 if length_m is None else float(length_m)
        check_length(length, f'{name} length')
        mass = mass_pct / 100.0 * mass_kg
        radii = np.array([r_trans, r_long, r_sag]) / 100.0 * length
        return length, mass, com_pct / 100.0 * length, mass * radii ** 2

    l1, m1, c1, i1 = segment('upper_arm', upper_arm_m)
    l2, m2, c2, i2 = segment('forearm', forearm_m)
    hand_ref_mm = table['hand'][0]
    # The hand keeps its stature-based length, scaled like the forearm if that was measured.
    hand_scale = 1.0 if forearm_m is None else l2 / (table['forearm'][0] * scale / 1000.0)
    lh, mh, ch, ih = segment('hand', hand_ref_mm * scale / 1000.0 * hand_scale)

    # Forearm + hand as one body: combined CoM, parallel-axis theorem on transverse axes.
    m_fh = m2 + mh
    hand_com = l2 + ch
    c_fh = (m2 * c2 + mh * hand_com) / m_fh
    shift_f, shift_h = c_fh - c2, hand_com - c_fh
    i_fh = i2 + ih + np.array([
        m2 * shift_f ** 2 + mh * shift_h ** 2,
        0.0,
        m2 * shift_f ** 2 + mh * shift_h ** 2,
    ])
    del lh
    return ArmParams(
        upper_arm=Segment(l1, m1, c1, tuple(float(v) for v in i1)),
        forearm=Segment(l2, m_fh, c_fh, tuple(float(v) for v in i_fh)),
    )


# --------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------

def _directions(q1, q2, q3, sin: Callable, cos: Callable):
    """Return the unit vectors of upper arm and forearm in the model frame (any backend).

    u = Rx(q1) Rz(q2) (0, -1, 0) and f = Rx(q1) Rz(q2 + q3) (0, -1, 0).
    """
    s1, c1 = sin(q1), cos(q1)
    s2, c2 = sin(q2), cos(q2)
    s23, c23 = sin(q2 + q3), cos(q2 + q3)
    upper = (s2, -c2 * c1, -c2 * s1)
    fore = (s23, -c23 * c1, -c23 * s1)
    return upper, fore


def forward_kinematics(q_rad: np.ndarray, lengths_m: tuple[float, float]
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and wrist positions in the model frame (the function delta of Sec. 3.2.3).

    ``q_rad`` has shape (..., 3); returns elbow and wrist, each (..., 3).
    """
    q = np.asarray(q_rad, dtype=float)
    upper, fore = _directions(q[..., 0], q[..., 1], q[..., 2], np.sin, np.cos)
    elbow = lengths_m[0] * np.stack(upper, axis=-1)
    wrist = elbow + lengths_m[1] * np.stack(fore, axis=-1)
    return elbow, wrist


def mirror_for_side(points_m: np.ndarray, side: str) -> np.ndarray:
    """Map world-axis points of an arm side to the right-arm model (y -> -y for L; involution)."""
    side = check_side(side)
    points = np.asarray(points_m, dtype=float)
    if side == 'R':
        return points.copy()
    return points * np.array([1.0, -1.0, 1.0])


def check_side(side: str) -> str:
    """Return 'R' or 'L' for the accepted spellings of an arm side, else raise."""
    normalized = {'r': 'R', 'right': 'R', 'l': 'L', 'left': 'L'}.get(str(side).lower())
    if normalized is None:
        msg = f"side must be 'R'/'right' or 'L'/'left', got {side!r}"
        raise ArmModelError(msg)
    return normalized


@dataclass(frozen=True)
class Observation:
    """Result of the observation transform q_obs = G(t_s, t_e, t_w).

    Attributes
    ----------
    q_rad : ndarray, shape (n, 3)
        Joint angles of the model posture closest to each observed posture.
    upper_arm_m, forearm_m : ndarray, shape (n,)
        Observed segment lengths |shoulder-elbow|, |elbow-wrist| per sample.
    residual_m : ndarray, shape (n,)
        RMS distance of observed elbow and wrist from ``q_rad`` drawn with observed lengths.
    out_of_plane_rad : ndarray, shape (n,)
        Angle of the observed arm plane to the nearest reachable one.
    singular : ndarray, shape (n,) of bool
        q1 unobservable (arm along the pitch axis), carried over from the previous sample.
    """

    q_rad: np.ndarray
    upper_arm_m: np.ndarray
    forearm_m: np.ndarray
    residual_m: np.ndarray
    out_of_plane_rad: np.ndarray
    singular: np.ndarray


def observe_joint_angles(
    shoulder_m: np.ndarray,
    elbow_m: np.ndarray,
    wrist_m: np.ndarray,
    side: str = 'R',
    q1_initial_rad: float = np.pi / 2,
    singular_tol_m: float = 1e-3,
) -> Observation:
    """Observation transform q_obs = G(t_s, t_e, t_w) (Sec. 3.2.3, step 2).

    q1 is the plane through the forward axis nearest (least squares) to elbow and wrist;
    q2, q3 the in-plane angles projected onto it (exact for reachable postures). A bent arm
    takes the branch with q3 >= 0, a near-straight one the branch nearest the previous q1;
    with elbow and wrist within ``singular_tol_m`` of the pitch axis q1 is carried over
    (``q1_initial_rad`` before the first observable sample).

    Parameters
    ----------
    shoulder_m, elbow_m, wrist_m : array_like, shape (n, 3) or (3,)
        World positions of the joint centres, finite.
    side : {'R', 'L'}
        The observed arm; a left arm is mirrored into the right-arm model.
    """
    s = np.atleast_2d(np.asarray(shoulder_m, dtype=float))
    e_w = np.atleast_2d(np.asarray(elbow_m, dtype=float))
    w_w = np.atleast_2d(np.asarray(wrist_m, dtype=float))
    if not (s.shape == e_w.shape == w_w.shape and s.shape[-1] == 3):
        msg = (f'shoulder, elbow and wrist must have the same shape (n, 3), got '
               f'{s.shape}, {e_w.shape}, {w_w.shape}')
        raise ArmModelError(msg)
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(e_w)) and np.all(np.isfinite(w_w))):
        msg = 'observed positions must be finite; drop missing samples before the transform'
        raise ArmModelError(msg)
    e = mirror_for_side(e_w - s, side)
    w = mirror_for_side(w_w - s, side)
    f = w - e
    upper_len = np.linalg.norm(e, axis=1)
    fore_len = np.linalg.norm(f, axis=1)
    if np.any(upper_len < 1e-6) or np.any(fore_len < 1e-6):
        msg = 'zero-length arm segment in the observation (coincident joint positions)'
        raise ArmModelError(msg)

    # Nearest plane through x: major axis of sum(p p^T), p in {e_yz, w_yz} (closed form).
    syy = e[:, 1] ** 2 + w[:, 1] ** 2
    szz = e[:, 2] ** 2 + w[:, 2] ** 2
    syz = e[:, 1] * e[:, 2] + w[:, 1] * w[:, 2]
    major = 0.5 * np.arctan2(2.0 * syz, syy - szz)
    # In-plane direction Rx(q1) (0, -1, 0) = (0, -cos q1, -sin q1): q1 = m + pi (mod pi).
    q1_mod_pi = np.mod(major + np.pi, np.pi)
    observable = np.sqrt(np.maximum(syy + szz, 0.0)) > singular_tol_m

    n = len(e)
    q = np.empty((n, 3))
    # q1 is reported in the 2 pi window centred on the middle of the default limits.
    q1_centre = 0.5 * (DEFAULT_Q_MIN_RAD[0] + DEFAULT_Q_MAX_RAD[0])
    singular = ~observable
    previous_q1 = float(q1_initial_rad)
    for i in range(n):
        if observable[i]:
            candidates = (q1_centre + _wrap(q1_mod_pi[i] - q1_centre),
                          q1_centre + _wrap(q1_mod_pi[i] - np.pi - q1_centre))
            best = None
            for q1 in candidates:
                q2, q3 = _in_plane_angles(q1, e[i], f[i])
                bent = abs(q3) > np.radians(5.0)
                key = (0 if (not bent or q3 >= 0.0) else 1,
                       abs(_wrap(q1 - previous_q1)))
                if best is None or key < best[0]:
                    best = (key, q1, q2, q3)
            _, q1, q2, q3 = best
        else:
            q1 = previous_q1
            q2, q3 = _in_plane_angles(q1, e[i], f[i])
        q[i] = (q1, q2, q3)
        previous_q1 = q1

    upper, fore = _directions(q[:, 0], q[:, 1], q[:, 2], np.sin, np.cos)
    e_model = upper_len[:, None] * np.stack(upper, axis=-1)
    w_model = e_model + fore_len[:, None] * np.stack(fore, axis=-1)
    residual = np.sqrt(0.5 * (np.sum((e_model - e) ** 2, axis=1)
                              + np.sum((w_model - w) ** 2, axis=1)))
    normal_obs = np.cross(e, f)
    normal_len = np.linalg.norm(normal_obs, axis=1)
    normal_model = np.stack([np.zeros(n), -np.sin(q[:, 0]), np.cos(q[:, 0])], axis=-1)
    dot = np.abs(np.sum(normal_obs * normal_model, axis=1))
    cross = np.linalg.norm(np.cross(normal_obs, normal_model), axis=1)
    bent = normal_len > 1e-9 * upper_len * fore_len
    out_of_plane = np.where(bent, np.arctan2(cross, dot), 0.0)
    return Observation(q, upper_len, fore_len, residual, out_of_plane, singular)


def _in_plane_angles(q1: float, e: np.ndarray, f: np.ndarray) -> tuple[float, float]:
    """q2, q3 of elbow vector e and forearm vector f projected into the plane of q1."""
    c1, s1 = np.cos(q1), np.sin(q1)
    # Coordinates in frame 1 = Rx(q1)^T p: x stays, in-plane "-y" axis is (0, c1, s1).
    ex, ey = e[0], -(c1 * e[1] + s1 * e[2])
    fx, fy = f[0], -(c1 * f[1] + s1 * f[2])
    q2 = np.arctan2(ex, ey)
    q3 = _wrap(np.arctan2(fx, fy) - q2)
    return float(q2), float(q3)


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2.0 * np.pi) - np.pi)


def relative_end_effector(q_rad: np.ndarray, params: ArmParams) -> np.ndarray:
    """Relative end-effector trajectory t = delta(q) with the model's lengths (step 3).

    ``q_rad`` (n, 3) -> model-frame wrist positions (n, 3), shoulder at the origin.
    """
    return forward_kinematics(q_rad, params.lengths_m)[1]


def world_from_model(points_m: np.ndarray, shoulder_m: np.ndarray, side: str) -> np.ndarray:
    """Map model-frame points back to the world frame at the given shoulder position."""
    return mirror_for_side(points_m, side) + np.asarray(shoulder_m, dtype=float)


def within_limits(q_rad: np.ndarray, params: ArmParams, tol_rad: float = 0.0) -> np.ndarray:
    """Boolean mask (..., 3): joint angles inside the model's limits (with tolerance)."""
    q = np.asarray(q_rad, dtype=float)
    return (q >= params.q_min_rad - tol_rad) & (q <= params.q_max_rad + tol_rad)


# --------------------------------------------------------------------------------------
# Dynamics (eq. 1) as CasADi expressions and fast numeric functions
# --------------------------------------------------------------------------------------

def _rot_x(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


def _rot_z(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


@dataclass(frozen=True)
class ArmDynamics:
    """Symbolic and numeric rigid-body dynamics of the arm model.

    Build with :func:`arm_dynamics`. The CasADi functions take and return column vectors,
    symbolic (inside an OCP) or numeric.

    Attributes
    ----------
    mass_matrix : casadi.Function
        ``M(q) -> (3, 3)``.
    coriolis_matrix : casadi.Function
        ``C(q, qd) -> (3, 3)`` from the Christoffel symbols of M, so that
        ``M' - 2 C`` is skew-symmetric.
    gravity_torque : casadi.Function
        ``G(q) -> (3,)``.
    inverse_dynamics : casadi.Function
        ``tau(q, qd, qdd) = M qdd + C qd + G`` (eq. 1).
    forward_dynamics : casadi.Function
        ``qdd(q, qd, tau) = M^-1 (tau - C qd - G)``.
    energy : casadi.Function
        ``(q, qd) -> (kinetic, potential)``, potential zero at shoulder height.
    wrist_position : casadi.Function
        ``q -> (3,)`` model-frame wrist position.
    """

    params: ArmParams
    mass_matrix: ca.Function
    coriolis_matrix: ca.Function
    gravity_torque: ca.Function
    inverse_dynamics: ca.Function
    forward_dynamics: ca.Function
    energy: ca.Function
    wrist_position: ca.Function

    def inverse_dynamics_batch(self, q: np.ndarray, qd: np.ndarray,
                               qdd: np.ndarray) -> np.ndarray:
        """Joint torques for many states at once, arrays of shape (n, 3) -> (n, 3)."""
        q, qd, qdd = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, qd, qdd))
        mapped = self.inverse_dynamics.map(len(q))
        return np.asarray(mapped(q.T, qd.T, qdd.T)).T


def arm_dynamics(params: ArmParams) -> ArmDynamics:
    """Derive the arm's equations of motion (paper eq. 1) with CasADi.

    The two links' centre-of-mass Jacobians and angular-velocity Jacobians give
    ``M = sum_i m_i Jv_i^T Jv_i + Jw_i^T R_i I_i R_i^T Jw_i``; C follows from the
    Christoffel symbols of M, G from the gradient of the potential energy.
    """
    q = ca.SX.sym('q', N_JOINTS)
    qd = ca.SX.sym('qd', N_JOINTS)
    qdd = ca.SX.sym('qdd', N_JOINTS)
    tau = ca.SX.sym('tau', N_JOINTS)

    r1 = _rot_x(q[0])
    r2 = r1 @ _rot_z(q[1])
    r3 = r2 @ _rot_z(q[2])
    ex, ez = ca.DM([1, 0, 0]), ca.DM([0, 0, 1])
    down = ca.DM([0, -1, 0])
    ua, fa = params.upper_arm, params.forearm
    elbow = r2 @ (ua.length_m * down)
    com_upper = r2 @ (ua.com_m * down)
    com_fore = elbow + r3 @ (fa.com_m * down)
    wrist = elbow + r3 @ (fa.length_m * down)

    axis1, axis2 = ex, r1 @ ez  # joint 3's axis equals joint 2's (parallel, same plane)
    zero = ca.DM.zeros(3, 1)
    jw_upper = ca.horzcat(axis1, axis2, zero)
    jw_fore = ca.horzcat(axis1, axis2, axis2)

    mass = ca.SX.zeros(3, 3)
    for m_kg, com, rot, jw, inertia in (
        (ua.mass_kg, com_upper, r2, jw_upper, ua.inertia_kgm2),
        (fa.mass_kg, com_fore, r3, jw_fore, fa.inertia_kgm2),
    ):
        jv = ca.jacobian(com, q)
        inertia_world = rot @ ca.diag(ca.DM(inertia)) @ rot.T
        mass += m_kg * (jv.T @ jv) + jw.T @ inertia_world @ jw
    mass = 0.5 * (mass + mass.T)

    g = params.gravity_mps2
    potential = g * (ua.mass_kg * com_upper[2] + fa.mass_kg * com_fore[2])
    kinetic = 0.5 * ca.dot(qd, mass @ qd)
    gravity = ca.gradient(potential, q)

    # Christoffel symbols of the first kind: C_kj = sum_i c_ijk qd_i with
    # c_ijk = (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) / 2.
    dmass = [ca.jacobian(mass[:, j], q) for j in range(N_JOINTS)]  # dmass[j][k, i]
    coriolis = ca.SX.zeros(3, 3)
    for k in range(N_JOINTS):
        for j in range(N_JOINTS):
            acc = 0
            for i in range(N_JOINTS):
                acc += 0.5 * (dmass[j][k, i] + dmass[i][k, j] - dmass[j][i, k]) * qd[i]
            coriolis[k, j] = acc

    # Common-subexpression elimination: cheaper evaluations inside an OCP.
    torque = ca.cse(mass @ qdd + coriolis @ qd + gravity)
    accel = ca.cse(ca.solve(mass, tau - coriolis @ qd - gravity))
    mass, coriolis, gravity = ca.cse(mass), ca.cse(coriolis), ca.cse(gravity)
    return ArmDynamics(
        params=params,
        mass_matrix=ca.Function('mass_matrix', [q], [mass], ['q'], ['M']),
        coriolis_matrix=ca.Function('coriolis_matrix', [q, qd], [coriolis],
                                    ['q', 'qd'], ['C']),
        gravity_torque=ca.Function('gravity_torque', [q], [gravity], ['q'], ['G']),
        inverse_dynamics=ca.Function('inverse_dynamics', [q, qd, qdd], [torque],
                                     ['q', 'qd', 'qdd'], ['tau']),
        forward_dynamics=ca.Function('forward_dynamics', [q, qd, tau], [accel],
                                     ['q', 'qd', 'tau'], ['qdd']),
        energy=ca.Function('energy', [q, qd], [kinetic, potential],
                           ['q', 'qd'], ['kinetic', 'potential']),
        wrist_position=ca.Function('wrist_position', [q], [wrist], ['q'], ['wrist']),
    )
