"""The MuJoCo Panda core: the same arm as Pinocchio, and the FCI's behaviours."""

from pathlib import Path

import numpy as np
import pytest

from kecbf_ros.errors import InvalidInput, InvalidParameter
from sim_bridge.command_path import CommandWatchdog
from sim_bridge.disturbances import PowerInjection, PushProfile, StringHold
from sim_bridge.panda_sim import PandaSim, SimConfig
from sim_bridge.plants import PLANTS

DATA = Path(__file__).parent / "data"


def ideal(**kwargs) -> SimConfig:
    return SimConfig(plant="ideal", **kwargs)


@pytest.fixture(scope="module")
def sim():
    return PandaSim(ideal())


def test_mass_matrix_energy_and_jacobian_match_pinocchio(sim, arm_model):
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-2.5, 2.5, 7)
        dq = rng.normal(size=7)
        sim.reset(q, dq)
        np.testing.assert_allclose(sim.mass_matrix(), arm_model.mass_matrix(q), atol=1e-9)
        assert sim.kinetic_energy() == pytest.approx(arm_model.kinetic_energy(q, dq), abs=1e-9)
        np.testing.assert_allclose(sim.ee_jacobian(), arm_model.ee_jacobian(q), atol=1e-9)
        np.testing.assert_allclose(sim.ee_position(), arm_model.ee_pose(q)[0], atol=1e-9)


def test_gravity_compensation_holds_the_arm_still(sim):
    sim.reset()
    q0 = sim.q
    for _ in range(2000):
        sim.step(np.zeros(7))
    assert np.abs(sim.q - q0).max() < 1e-9
    assert sim.kinetic_energy() < 1e-15


def test_energy_is_conserved_in_free_motion():
    """RK4 at 1 ms: the drift over 10 s from a moving start (README states the number)."""
    s = PandaSim(ideal())
    s.reset(dq=[0.05, -0.03, 0.04, 0.03, 0.05, -0.05, 0.05])
    k0 = s.kinetic_energy()
    for _ in range(10000):
        s.step(np.zeros(7))
    assert abs(s.kinetic_energy() - k0) / k0 < 1e-9


def test_torque_limits_and_rate_limit(sim):
    sim.reset()
    big = np.array([200.0, -200.0, 0, 0, 50.0, 0, 0])
    info = sim.step(big)
    # rate limit first: 1000 Nm/s for 1 ms is 1 Nm per step
    np.testing.assert_allclose(info.applied_torque, [1.0, -1.0, 0, 0, 1.0, 0, 0])
    assert info.saturated and info.rate_limited
    for _ in range(200):
        info = sim.step(big)
    np.testing.assert_allclose(info.applied_torque, [87.0, -87.0, 0, 0, 12.0, 0, 0])
    no_rate = PandaSim(ideal(torque_rate_limit=0.0))
    info = no_rate.step(big)
    np.testing.assert_allclose(info.applied_torque, [87.0, -87.0, 0, 0, 12.0, 0, 0])
    assert not info.rate_limited


@pytest.mark.parametrize("bad, text", [
    ([np.nan] * 7, "non-finite"), ([1.0] * 6, "must have 7 values; got 6"),
    ([np.inf] + [0.0] * 6, "non-finite")])
def test_bad_commands_are_refused_never_applied(sim, bad, text):
    sim.reset()
    with pytest.raises(InvalidInput, match=text):
        sim.step(np.array(bad))
    np.testing.assert_array_equal(sim.applied_torque, np.zeros(7))


def test_watchdog_fires_after_the_timeout_and_recovers():
    dog = CommandWatchdog(7, timeout=0.02)
    u = np.ones(7)
    dog.accept(u, 0.0)
    assert dog.command_for(0.02) is u and not dog.violated
    assert dog.command_for(0.021) is None and dog.violated
    assert dog.violations == 1
    dog.accept(u, 0.05)
    assert dog.command_for(0.05) is u and not dog.violated


def test_lockstep_core_is_deterministic():
    def trajectory():
        s = PandaSim(SimConfig(wrench_noise_std=[1.0] * 6, seed=3))
        s.add_disturbance(PushProfile(0.0, 0.3, [0.0, 10.0, 0.0]))
        out = []
        for k in range(300):
            s.step(np.sin(np.arange(7) + k * 0.01))
            out.append(np.concatenate((s.q, s.wrench_estimate())))
        return np.array(out)

    np.testing.assert_array_equal(trajectory(), trajectory())


def test_wrench_estimate_matches_a_known_applied_wrench():
    noise = np.array([0.5, 0.5, 0.5, 0.05, 0.05, 0.05])
    s = PandaSim(ideal(wrench_noise_std=noise, seed=1, torque_rate_limit=0.0))
    wrench = np.array([3.0, -2.0, 5.0, 0.1, 0.0, -0.2])
    s.set_applied_wrench(wrench)
    estimates = []
    for _ in range(2000):
        s.step(None)
        estimates.append(s.wrench_estimate())
    estimates = np.array(estimates)
    # mean within 4 standard errors, spread equal to the configured noise
    np.testing.assert_array_less(np.abs(estimates.mean(axis=0) - wrench),
                                 4 * noise / np.sqrt(len(estimates)))
    np.testing.assert_allclose(estimates.std(axis=0), noise, rtol=0.1)
    np.testing.assert_allclose(s.external_joint_torque(), s.ee_jacobian().T @ wrench)


def test_string_holds_then_releases():
    s = PandaSim(ideal(torque_rate_limit=0.0))
    s.add_disturbance(StringHold(release_time=0.3))
    z0 = s.ee_position()[2]
    lift = s.ee_jacobian()[:3].T @ np.array([0, 0, 50.0])  # 50 N up
    for _ in range(300):
        s.step(lift)
    assert s.ee_position()[2] - z0 < 0.005  # held (2.5 mm of string stretch)
    for _ in range(100):
        s.step(lift)
    assert s.ee_position()[2] - z0 > 0.01  # released


def test_power_injection_is_exact_along_the_motion():
    s = PandaSim(ideal(torque_rate_limit=0.0))
    s.add_disturbance(PowerInjection(power=0.5))
    for _ in range(400):
        s.step(None)
    external, unmodelled = s.powers()
    assert unmodelled == pytest.approx(0.5, rel=1e-9)
    assert external == pytest.approx(0.5, rel=1e-9)


def test_offscreen_render(sim):
    sim.reset()
    image = sim.render(160, 120)
    assert image.shape == (120, 160, 3)
    assert image.std() > 5  # not a blank frame


# --- the plants ---------------------------------------------------------------------------
def test_ideal_plant_gives_the_trajectories_of_the_armature_free_sim():
    """Bit for bit what the sim gave before plants existed (reference recorded from that
    code: 600 steps of a sine command, a push and a noisy estimate). The kinetic energy,
    the last column, to its last bits: it is a numpy dot product, whose OpenBLAS kernel is
    chosen by the CPU (on this AMD EPYC 163 of the 600 differ from the recording machine's
    by at most 3e-16 relative, the trajectory itself not at all)."""
    reference = np.load(DATA / "ideal_plant_reference.npy")
    s = PandaSim(ideal(wrench_noise_std=[0.5] * 6, seed=7))
    s.add_disturbance(PushProfile(0.05, 0.3, [0.0, 10.0, 0.0]))
    rows = []
    for k in range(600):
        s.step(3.0 * np.sin(np.arange(7) + k * 0.02))
        rows.append(np.concatenate((s.q, s.dq, s.applied_torque, s.wrench_estimate(),
                                    [s.kinetic_energy()])))
    rows = np.array(rows)
    np.testing.assert_array_equal(rows[:, :-1], reference[:, :-1])
    np.testing.assert_allclose(rows[:, -1], reference[:, -1], rtol=4 * np.finfo(float).eps,
                               atol=0.0)


def test_panda_plant_mass_matrix_is_pinocchio_plus_rotor_inertia(arm_model):
    s = PandaSim()
    assert s.config.plant == "panda"
    np.testing.assert_array_equal(s.armature, PLANTS["panda"].armature)
    rng = np.random.default_rng(1)
    for _ in range(30):
        q, dq = rng.uniform(-2.5, 2.5, 7), rng.normal(size=7)
        s.reset(q, dq)
        np.testing.assert_allclose(s.mass_matrix(),
                                   arm_model.mass_matrix(q) + np.diag(s.armature), atol=1e-9)
        # K stays the links' energy; the rotors' is reported apart
        assert s.kinetic_energy() == pytest.approx(arm_model.kinetic_energy(q, dq), abs=1e-9)
        assert s.rotor_kinetic_energy() == pytest.approx(0.5 * s.armature @ dq**2, rel=1e-12)


def test_friction_power_is_never_positive_and_brakes_free_motion():
    s = PandaSim()
    rng = np.random.default_rng(2)
    for _ in range(200):
        s.reset(dq=rng.normal(size=7) * rng.choice([1e-4, 1e-2, 1.0]))
        assert s.friction_power() <= 0.0
    s.reset(dq=[0.3] * 7)
    total = [s.kinetic_energy() + s.rotor_kinetic_energy()]
    for _ in range(300):
        assert s.friction_power() <= 0.0
        s.step(None)
        total.append(s.kinetic_energy() + s.rotor_kinetic_energy())
    assert np.all(np.diff(total) <= 1e-12)  # friction only removes energy
    assert total[-1] < 0.2 * total[0]
    assert PandaSim(ideal()).friction_power() == 0.0


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_ground_truth_is_the_separate_methods_to_the_last_bit(plant):
    """The one-read ground truth the node publishes every step: the numbers of
    kinetic_energy, powers, rotor_kinetic_energy and friction_power, exactly, along a motion
    with a held wrench and an injected power (friction on the panda plant)."""
    sim = PandaSim(SimConfig(plant=plant))
    sim.set_applied_wrench([3.0, -2.0, 1.0, 0.1, 0.2, -0.1])
    sim.add_disturbance(PowerInjection(0.5, push_duration=0.05))
    rng = np.random.default_rng(3)
    for _ in range(300):
        sim.step(rng.normal(size=7) * 3.0)
        external, unmodelled = sim.powers()
        want = (sim.kinetic_energy(), external, unmodelled, sim.rotor_kinetic_energy(),
                sim.friction_power())
        truth = sim.ground_truth()
        assert truth[:5] == want
        assert np.isnan(truth[5:]).all()  # no body in the way: contact_force, body_energy
    assert want[1] != 0.0 and want[2] != 0.0 and (want[4] < 0.0) == (plant == "panda")


def test_command_lowpass_has_the_configured_time_constant():
    """libfranka's first-order low-pass: the step response of y = a x + (1 - a) y_last,
    a = dt / (dt + tau), tau = 1 / (2 pi f)."""
    for cutoff in (100.0, 20.0):
        s = PandaSim(SimConfig(command_cutoff_hz=cutoff, torque_rate_limit=0.0))
        tau = 1.0 / (2 * np.pi * cutoff)
        response = [s.step(np.full(7, 5.0)).applied_torque[0] for _ in range(60)]
        k = np.arange(1, 61)
        np.testing.assert_allclose(response, 5.0 * (1 - (tau / (0.001 + tau)) ** k),
                                   rtol=1e-12)
    off = PandaSim(SimConfig(command_cutoff_hz=0.0, torque_rate_limit=0.0))
    assert off.step(np.full(7, 5.0)).applied_torque[0] == 5.0


@pytest.mark.parametrize("field, value, rule", [
    ("plant", "franka", "one of ['panda', 'ideal']"),
    ("armature", [0.1] * 6, "7 numbers >= 0 [kg m^2]"),
    ("joint_friction", -1.0, "7 numbers >= 0 [Nm]"),
    ("command_cutoff_hz", -5.0, ">= 0 [Hz]"),
])
def test_bad_plant_settings_are_refused_with_the_rule(field, value, rule):
    with pytest.raises(InvalidParameter, match=field) as err:
        SimConfig(**{field: value}).validate()
    assert rule in str(err.value)


def test_command_delay_applies_each_command_d_steps_later():
    from sim_bridge.command_path import CommandDelay

    delay = CommandDelay(2)
    applied = [delay.apply(k, np.full(7, float(k))) for k in range(6)]
    assert [a[1] for a in applied] == [-1, -1, 0, 1, 2, 3]  # the state each answers
    assert applied[0][0] is None and applied[4][0][0] == 2.0
    jittered = CommandDelay(1, jitter=2, seed=4)
    answered = [jittered.apply(k, np.full(7, float(k)))[1] for k in range(200)]
    assert all(k - 3 <= a <= k - 1 for k, a in enumerate(answered) if a >= 0)
    assert answered == sorted(answered)  # never an older command after a newer one
    again = CommandDelay(1, jitter=2, seed=4)
    assert [again.apply(k, np.zeros(7))[1] for k in range(200)] == answered  # seeded
