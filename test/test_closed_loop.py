"""Closed loops without ROS: the filter on the Pinocchio dynamics integrated at 1 kHz."""

import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams

DT = 0.001  # [s]


def rollout(model, params, steps, nominal, disturbance=None, dq0=None, q0=PANDA_HOME):
    """Semi-implicit Euler on D ddq + C dq = u + tau_d (gravity compensated by the robot).
    Returns the kinetic energies [J] after each step."""
    core = EnergyFilter(model, params)
    q, dq = np.array(q0, dtype=float), np.array(dq0 if dq0 is not None else np.zeros(7))
    energies = []
    for k in range(steps):
        u = core.step(q, dq, nominal(k, q, dq), k * DT).torque
        tau_d = disturbance(q, dq) if disturbance else np.zeros(7)
        ddq = model.forward_dynamics(q, dq, u + tau_d, gravity=False)
        dq = dq + DT * ddq
        q = q + DT * dq
        energies.append(model.kinetic_energy(q, dq))
    return np.array(energies)


@pytest.mark.parametrize("gamma", [1.0, 10.0, 50.0])
def test_energy_stays_under_the_limit_under_a_pushing_nominal(arm_model, gamma):
    k_max = 0.5
    rng = np.random.default_rng(int(gamma))
    direction = rng.normal(size=7)
    direction /= np.linalg.norm(direction)
    # from a safe, moving start, a constant nominal torque that keeps pushing energy in:
    # unfiltered it reaches several times K_max within 0.8 s
    push = lambda k, q, dq: 5.0 * direction  # noqa: E731
    dq0 = direction * 0.2
    assert arm_model.kinetic_energy(np.array(PANDA_HOME), dq0) < k_max
    unfiltered = rollout(arm_model, FilterParams.paper(enabled=False), 800, push, dq0=dq0)
    assert unfiltered.max() > 4 * k_max
    energies = rollout(arm_model, FilterParams.paper(gamma=gamma, k_max=k_max,
                                               velocity_rate_limit=(0.0,) * 7), 800, push,
                       dq0=dq0)
    # discretisation tolerance: one step of the largest power the nominal can inject
    assert energies.max() <= k_max + 0.01


@pytest.mark.parametrize("gamma, power", [(5.0, 0.5), (10.0, 0.5), (10.0, 1.0)])
def test_steady_error_is_power_over_gamma(arm_model, gamma, power):
    """Theorem 2: a constant unmodelled inflow P gives K - K_max = P / gamma."""
    k_max = 0.05

    def inject(q, dq):  # exactly P watts along the motion
        return power * dq / (dq @ dq)

    energies = rollout(arm_model, FilterParams.paper(gamma=gamma, k_max=k_max,
                                               velocity_rate_limit=(0.0,) * 7),
                       2000, lambda k, q, dq: np.zeros(7), disturbance=inject,
                       dq0=np.full(7, 0.05))
    steady = energies[-300:].mean()
    assert steady - k_max == pytest.approx(power / gamma, rel=0.02)


def test_rotor_inertia_in_the_model_matches_the_plant_and_tolerates_a_cycle_of_delay():
    """With the plant's armature in the filter's model, K is the plant's and one 1 ms cycle
    of command delay (a real robot's) keeps the limit; without armature the light wrist
    links make the delayed braking oscillate (README, "Benchmarks")."""
    from collections import deque

    from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains, SquareWave
    from kecbf_ros.core.robot_model import ArmModel
    from sim_bridge.panda_sim import PandaSim, SimConfig

    rotor = 0.05
    model = ArmModel(armature=rotor)
    controller = CartesianImpedance(model, ImpedanceGains(), np.array(PANDA_HOME))
    wave = SquareWave("y", 0.4, 6.0, 0.2)

    def peak(plant_armature, delay_steps):
        sim = PandaSim(SimConfig(plant="ideal", armature=plant_armature))
        core = EnergyFilter(ArmModel(armature=plant_armature),
                            FilterParams.paper(gamma=10.0, k_max=1.0,
                                               velocity_rate_limit=(0.0,) * 7))
        pipe = deque([np.zeros(7)] * delay_steps)
        energies = []
        for _ in range(1200):
            q, dq = sim.q, sim.dq
            u = controller.torque(q, dq, controller.home_position + wave.offset(sim.time),
                                  controller.home_rotation)
            pipe.append(core.step(q, dq, u, sim.time).torque)
            sim.step(pipe.popleft())
            energies.append(sim.kinetic_energy())
        return max(energies)

    np.testing.assert_allclose(PandaSim(SimConfig(plant="ideal", armature=rotor)).mass_matrix(),
                               model.mass_matrix(np.array(PANDA_HOME)), atol=1e-9)
    assert peak(rotor, 1) <= 1.0 + 0.01
    assert peak(0.0, 1) > 2.0  # the same delay without rotor inertia
