"""The impedance controller's math (no ROS)."""

import numpy as np
import pytest

from kecbf_ros.errors import InvalidParameter
from kecbf_ros.impedance import CartesianImpedance, ImpedanceGains, SquareWave
from kecbf_ros.robot_model import PANDA_HOME


@pytest.fixture(scope="module")
def controller(arm_model):
    return CartesianImpedance(arm_model, ImpedanceGains(), np.array(PANDA_HOME))


def test_no_torque_at_the_setpoint_at_rest(controller):
    u = controller.torque(np.array(PANDA_HOME), np.zeros(7), controller.home_position,
                          controller.home_rotation)
    np.testing.assert_allclose(u, 0.0, atol=1e-9)


def test_task_torque_is_the_spring_force_through_the_jacobian(controller, arm_model):
    q = np.array(PANDA_HOME)
    offset = np.array([0.0, 0.1, 0.0])
    u = controller.torque(q, np.zeros(7), controller.home_position + offset,
                          controller.home_rotation)
    J = arm_model.ee_jacobian(q)
    expected_task = J.T @ np.concatenate((200.0 * offset, np.zeros(3)))
    # the null-space part is orthogonal to what the end effector feels
    wrench_felt = np.linalg.pinv(J.T) @ u
    np.testing.assert_allclose(wrench_felt, np.linalg.pinv(J.T) @ expected_task, atol=1e-6)
    np.testing.assert_allclose(wrench_felt[:3], [0.0, 20.0, 0.0], atol=1e-6)


def test_damping_opposes_the_motion(controller, arm_model):
    q = np.array(PANDA_HOME)
    dq = np.array([0.3, 0, 0, 0, 0, 0, 0])
    u = controller.torque(q, dq, controller.home_position, controller.home_rotation)
    assert dq @ u < 0  # at the setpoint, the controller only dissipates


def test_square_wave():
    wave = SquareWave("y", 0.4, 6.0, 0.5)
    assert wave.offset(0.4).tolist() == [0, 0, 0]
    assert wave.offset(0.5).tolist() == [0, 0.4, 0]
    assert wave.offset(3.49).tolist() == [0, 0.4, 0]
    assert wave.offset(3.5).tolist() == [0, 0, 0]
    assert wave.offset(6.6).tolist() == [0, 0.4, 0]
    assert SquareWave("z", 0.25, 0.0, 0.0).offset(100.0).tolist() == [0, 0, 0.25]


def test_gains_are_validated():
    with pytest.raises(InvalidParameter, match="translational_damping"):
        ImpedanceGains(translational_damping=-1.0).validate()
