"""Tests of the 3-DoF arm model: kinematics, observation transform G, dynamics (eq. 1)."""

import numpy as np
import pinocchio as pin
import pytest

from ioc_worker.arm_model import (
    arm_dynamics, arm_params_from_anthropometry, ArmParams, forward_kinematics,
    observe_joint_angles, relative_end_effector, Segment, within_limits, world_from_model,
)
from ioc_worker.errors import ArmModelError


@pytest.fixture(scope='module')
def params() -> ArmParams:
    return arm_params_from_anthropometry(height_m=1.80, mass_kg=80.0, sex='M')


@pytest.fixture(scope='module')
def dynamics(params):
    return arm_dynamics(params)


def random_postures(rng, n, margin_rad=0.15):
    """Postures inside the limits, away from the straight arm and the q2 = pi/2 axis."""
    low = np.array([-0.9, -0.9, margin_rad + 0.1])
    high = np.array([2.4, 1.3, 2.5])
    return rng.uniform(low, high, size=(n, 3))


def test_zero_posture_is_arm_stretched_out_to_the_side(params):
    elbow, wrist = forward_kinematics(np.zeros(3), params.lengths_m)
    np.testing.assert_allclose(elbow, [0.0, -params.upper_arm.length_m, 0.0], atol=1e-15)
    np.testing.assert_allclose(wrist, [0.0, -sum(params.lengths_m), 0.0], atol=1e-15)
    # q1 = pi/2 lowers the straight arm to hang down; q3 > 0 flexes the forearm forward.
    elbow, wrist = forward_kinematics([np.pi / 2, 0.0, np.pi / 2], params.lengths_m)
    np.testing.assert_allclose(elbow, [0.0, 0.0, -params.upper_arm.length_m], atol=1e-15)
    np.testing.assert_allclose(wrist - elbow, [params.forearm.length_m, 0.0, 0.0],
                               atol=1e-15)


@pytest.mark.parametrize('side', ['R', 'L'])
def test_observation_transform_inverts_forward_kinematics(params, side):
    rng = np.random.default_rng(1)
    q = random_postures(rng, 2000)
    elbow, wrist = forward_kinematics(q, params.lengths_m)
    shoulder = rng.normal(scale=0.5, size=(len(q), 3))
    obs = observe_joint_angles(shoulder, world_from_model(elbow, shoulder, side),
                               world_from_model(wrist, shoulder, side), side=side)
    np.testing.assert_allclose(obs.q_rad, q, atol=1e-9, rtol=0)
    assert obs.residual_m.max() < 1e-9
    assert obs.out_of_plane_rad.max() < 1e-9
    np.testing.assert_allclose(obs.upper_arm_m, params.upper_arm.length_m, atol=1e-12)
    np.testing.assert_allclose(obs.forearm_m, params.forearm.length_m, atol=1e-12)
    assert not obs.singular.any()


def test_left_arm_is_the_mirror_image_of_the_right(params):
    q = np.array([[1.2, 0.4, 1.0]])
    elbow, wrist = forward_kinematics(q, params.lengths_m)
    right = world_from_model(wrist, np.zeros(3), 'R')
    left = world_from_model(wrist, np.zeros(3), 'L')
    np.testing.assert_allclose(left, right * [1, -1, 1])
    # The right wrist of a hanging arm with the forearm forward is right of the shoulder
    # only through the yaw: here simply check y signs for a lateral posture.
    lateral = world_from_model(forward_kinematics([0.0, 0.0, 0.0], params.lengths_m)[1],
                               np.zeros(3), 'L')
    assert lateral[1] > 0.5  # a left arm stretched out points to +y (left)


def test_straight_arm_keeps_plane_and_continuity(params):
    # A straight arm sweeping down from the side: the plane is still defined by the arm's
    # line; q3 stays 0 and q1 follows the arm without branch flips.
    q1 = np.linspace(0.1, 2.0, 50)
    q = np.stack([q1, np.full_like(q1, 0.3), np.zeros_like(q1)], axis=1)
    elbow, wrist = forward_kinematics(q, params.lengths_m)
    obs = observe_joint_angles(np.zeros_like(elbow), elbow, wrist)
    np.testing.assert_allclose(obs.q_rad, q, atol=1e-9)
    assert np.all(np.abs(np.diff(obs.q_rad[:, 0])) < 0.1)


def test_singular_arm_along_pitch_axis_carries_q1_over(params):
    # Elbow and wrist on the forward axis: q1 is unobservable and carried over.
    q = np.array([[1.0, 0.6, 0.5], [0.0, np.pi / 2, 0.0], [1.0, 0.6, 0.5]])
    elbow, wrist = forward_kinematics(q, params.lengths_m)
    obs = observe_joint_angles(np.zeros((3, 3)), elbow, wrist)
    assert obs.singular.tolist() == [False, True, False]
    np.testing.assert_allclose(obs.q_rad[1], [1.0, np.pi / 2, 0.0], atol=1e-9)
    assert obs.residual_m[1] < 1e-9


def test_off_model_posture_reports_residual(params):
    # Rotate the forearm out of the model's arm plane (a humeral roll the model neglects).
    q = np.array([[np.pi / 2, 0.3, 1.2]])
    elbow, wrist = forward_kinematics(q, params.lengths_m)
    forearm = wrist - elbow
    axis = elbow[0] / np.linalg.norm(elbow[0])
    angle = np.radians(20.0)
    rolled = (forearm[0] * np.cos(angle) + np.cross(axis, forearm[0]) * np.sin(angle)
              + axis * axis.dot(forearm[0]) * (1 - np.cos(angle)))
    obs = observe_joint_angles(np.zeros((1, 3)), elbow, elbow + rolled)
    assert 0.01 < obs.residual_m[0] < 0.1
    assert np.radians(5.0) < obs.out_of_plane_rad[0] < np.radians(25.0)
    np.testing.assert_allclose(obs.forearm_m, params.forearm.length_m)


def test_observation_rejects_bad_input(params):
    with pytest.raises(ArmModelError, match='finite'):
        observe_joint_angles(np.zeros(3), [np.nan, 0, 0], [0, 0, 1])
    with pytest.raises(ArmModelError, match='zero-length'):
        observe_joint_angles(np.zeros(3), np.zeros(3), [0, 0, 1])
    with pytest.raises(ArmModelError, match='same shape'):
        observe_joint_angles(np.zeros((2, 3)), np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ArmModelError, match='side'):
        observe_joint_angles(np.zeros(3), [0, 0, -0.3], [0.3, 0, -0.3], side='up')


def test_relative_end_effector_uses_model_lengths(params):
    q = np.array([[1.4, 0.2, 0.9]])
    short = params.with_lengths(0.25, 0.22)
    wrist = relative_end_effector(q, short)
    assert np.linalg.norm(forward_kinematics(q, short.lengths_m)[0]) == pytest.approx(0.25)
    np.testing.assert_allclose(wrist, forward_kinematics(q, (0.25, 0.22))[1])


def test_anthropometry_and_overrides():
    female = arm_params_from_anthropometry(1.60, 55.0, 'F', upper_arm_m=0.27,
                                           forearm_m=0.24)
    assert female.lengths_m == (0.27, 0.24)
    # de Leva (1996): upper arm 2.55 % and forearm + hand 1.38 + 0.56 % of body mass.
    assert female.upper_arm.mass_kg == pytest.approx(0.0255 * 55.0)
    assert female.forearm.mass_kg == pytest.approx((0.0138 + 0.0056) * 55.0)
    assert female.upper_arm.com_m == pytest.approx(0.5754 * 0.27)
    # The hand beyond the wrist moves the forearm's centre of mass distally.
    assert female.forearm.com_m > 0.4559 * 0.24
    with pytest.raises(ArmModelError, match='sex'):
        arm_params_from_anthropometry(sex='X')
    with pytest.raises(ArmModelError, match='length'):
        arm_params_from_anthropometry(upper_arm_m=0.0)
    with pytest.raises(ArmModelError, match='height'):
        arm_params_from_anthropometry(height_m=np.nan)


def test_joint_limits(params):
    inside = within_limits([np.pi / 2, 0.3, 1.0], params)
    assert inside.all()
    outside = within_limits([np.pi / 2, 0.3, -0.2], params)
    assert outside.tolist() == [True, True, False]
    assert within_limits([np.pi / 2, 0.3, -0.2], params, tol_rad=0.3).all()


def test_mass_matrix_symmetric_positive_definite(dynamics):
    rng = np.random.default_rng(2)
    for q in random_postures(rng, 500, margin_rad=0.0):
        mass = np.asarray(dynamics.mass_matrix(q))
        np.testing.assert_allclose(mass, mass.T, atol=1e-15)
        assert np.linalg.eigvalsh(mass).min() > 1e-4


def pinocchio_model(params: ArmParams) -> pin.Model:
    """Build the same arm as an independent Pinocchio model: RX, RZ, RZ joints."""
    model = pin.Model()
    model.gravity.linear = np.array([0.0, 0.0, -params.gravity_mps2])
    shoulder_pitch = model.addJoint(0, pin.JointModelRX(), pin.SE3.Identity(), 'q1')
    shoulder_yaw = model.addJoint(shoulder_pitch, pin.JointModelRZ(), pin.SE3.Identity(),
                                  'q2')

    def body_inertia(segment: Segment) -> pin.Inertia:
        return pin.Inertia(segment.mass_kg, np.array([0.0, -segment.com_m, 0.0]),
                           np.diag(segment.inertia_kgm2))

    model.appendBodyToJoint(shoulder_yaw, body_inertia(params.upper_arm), pin.SE3.Identity())
    elbow_placement = pin.SE3(np.eye(3), np.array([0.0, -params.upper_arm.length_m, 0.0]))
    elbow = model.addJoint(shoulder_yaw, pin.JointModelRZ(), elbow_placement, 'q3')
    model.appendBodyToJoint(elbow, body_inertia(params.forearm), pin.SE3.Identity())
    return model


def test_inverse_dynamics_matches_pinocchio(params, dynamics):
    model = pinocchio_model(params)
    data = model.createData()
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, size=(1000, 3))
    qd = rng.normal(scale=3.0, size=(1000, 3))
    qdd = rng.normal(scale=20.0, size=(1000, 3))
    ours = dynamics.inverse_dynamics_batch(q, qd, qdd)
    theirs = np.array([pin.rnea(model, data, *state) for state in zip(q, qd, qdd)])
    np.testing.assert_allclose(ours, theirs, atol=1e-9, rtol=0)
    # Mass matrix and gravity separately, so a compensating error cannot hide.
    for qi in q[:100]:
        np.testing.assert_allclose(np.asarray(dynamics.mass_matrix(qi)),
                                   pin.crba(model, data, qi), atol=1e-12)
        np.testing.assert_allclose(np.asarray(dynamics.gravity_torque(qi)).ravel(),
                                   pin.computeGeneralizedGravity(model, data, qi),
                                   atol=1e-12)
    # The model's wrist is Pinocchio's forearm frame origin moved by the forearm length.
    elbow, wrist = forward_kinematics(q[:50], params.lengths_m)
    for qi, ei in zip(q[:50], elbow):
        pin.forwardKinematics(model, data, qi)
        np.testing.assert_allclose(data.oMi[3].translation, ei, atol=1e-12)


def test_forward_dynamics_inverts_inverse_dynamics(dynamics):
    rng = np.random.default_rng(4)
    for _ in range(50):
        q, qd, qdd = rng.normal(size=(3, 3))
        tau = dynamics.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(np.asarray(dynamics.forward_dynamics(q, qd, tau)).ravel(),
                                   qdd, atol=1e-9)


def test_power_balance_along_random_trajectory(dynamics):
    """d/dt (kinetic + potential energy) = qd . tau along a smooth random trajectory."""
    rng = np.random.default_rng(5)
    amplitude = rng.uniform(0.2, 0.8, size=(4, 3))
    omega = rng.uniform(1.0, 6.0, size=(4, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(4, 3))
    offset = np.array([1.2, 0.3, 1.0])

    def state(t):
        arg = omega * t + phase
        q = offset + np.sum(amplitude * np.sin(arg), axis=0)
        qd = np.sum(amplitude * omega * np.cos(arg), axis=0)
        qdd = -np.sum(amplitude * omega ** 2 * np.sin(arg), axis=0)
        return q, qd, qdd

    def total_energy(t):
        q, qd, _ = state(t)
        kinetic, potential = dynamics.energy(q, qd)
        return float(kinetic) + float(potential)

    h = 1e-3
    for t in np.linspace(0.0, 3.0, 61):
        q, qd, qdd = state(t)
        power = float(np.dot(qd, np.asarray(dynamics.inverse_dynamics(q, qd, qdd)).ravel()))
        # Fourth-order central difference of the total energy.
        energy_rate = (-total_energy(t + 2 * h) + 8 * total_energy(t + h)
                       - 8 * total_energy(t - h) + total_energy(t - 2 * h)) / (12 * h)
        assert energy_rate == pytest.approx(power, rel=1e-6, abs=1e-6)


def test_coriolis_makes_mass_derivative_minus_2c_skew(dynamics):
    rng = np.random.default_rng(6)
    h = 1e-6
    for _ in range(20):
        q, qd = rng.normal(size=(2, 3))
        mass_dot = (np.asarray(dynamics.mass_matrix(q + h * qd))
                    - np.asarray(dynamics.mass_matrix(q - h * qd))) / (2 * h)
        skew = mass_dot - 2 * np.asarray(dynamics.coriolis_matrix(q, qd))
        np.testing.assert_allclose(skew, -skew.T, atol=1e-7)
