"""The impedance controller's math (no ROS)."""

import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains, SetpointFilter, SquareWave
from kecbf_ros.errors import InvalidParameter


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


def test_setpoint_filter_moves_alpha_of_the_way_each_cycle(controller):
    """franka_ros' example controllers: 0.005 of the remaining distance per 1 ms cycle; a
    missed state does not slow the equilibrium down (cycles come from the stamps)."""
    p0, R0 = controller.home_position, controller.home_rotation
    target = p0 + np.array([0.0, 0.4, 0.0])
    smooth = SetpointFilter(0.005)
    smooth.reset(0.0, p0, R0)
    positions = [smooth.update(k * 1e-3, target, R0)[0] for k in range(1, 201)]
    remaining = np.array([np.linalg.norm(target - p) for p in positions])
    np.testing.assert_allclose(remaining, 0.4 * 0.995 ** np.arange(1, 201), rtol=1e-9)
    skipping = SetpointFilter(0.005)
    skipping.reset(0.0, p0, R0)
    for k in range(2, 201, 2):  # every other state lost
        p = skipping.update(k * 1e-3, target, R0)[0]
    np.testing.assert_allclose(p, positions[-1], rtol=1e-12)
    step = SetpointFilter(1.0)
    step.reset(0.0, p0, R0)
    np.testing.assert_array_equal(step.update(1e-3, target, R0)[0], target)


def test_setpoint_filter_turns_the_orientation_along_the_shortest_arc(controller):
    import pinocchio as pin

    R0 = controller.home_rotation
    turn = pin.exp3(np.array([0.0, 0.0, 0.5])) @ R0
    f = SetpointFilter(0.1)
    f.reset(0.0, controller.home_position, R0)
    _, R = f.update(1e-3, controller.home_position, turn)
    angle = np.linalg.norm(pin.log3(R @ R0.T))
    assert angle == pytest.approx(0.05, rel=1e-6)


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan")])
def test_setpoint_filter_refuses_values_outside_0_1(alpha):
    with pytest.raises(InvalidParameter, match=r"setpoint_filter.*in \(0, 1\]"):
        SetpointFilter(alpha)


def test_the_setpoint_filter_does_not_leak(arm_model):
    """Found by the soak: a pin.Quaternion built from a matrix every cycle leaked ~80 B
    (the controller grew 39 MB in 10 minutes). 30 000 cycles must not grow the process by
    1 MB (the leak made it 2.4 MB)."""
    import numpy as np

    from kecbf_ros.contract import PANDA_HOME
    from kecbf_ros.core.impedance import SetpointFilter

    def rss_mb() -> float:
        for line in open("/proc/self/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
        raise AssertionError("no VmRSS")

    position, rotation = arm_model.ee_pose(np.array(PANDA_HOME))
    setpoint = SetpointFilter(0.005)
    setpoint.reset(0.0, position, rotation)
    far = rotation @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for k in range(3000):  # warm up numpy's and Python's caches
        setpoint.update(k * 1e-3, position, far if k % 2 else rotation)
    before = rss_mb()
    for k in range(3000, 33000):
        setpoint.update(k * 1e-3, position, far if (k // 500) % 2 else rotation)
    assert rss_mb() - before < 1.0
