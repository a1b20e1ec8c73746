"""The online estimate of the command delay (kecbf_ros/core/delay_estimate.py), on the
sim core's reported torques in a ROS-free closed loop (no ROS)."""


import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core.delay_estimate import CommandDelayEstimator
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains, SetpointFilter, SquareWave
from sim_bridge.panda_sim import PandaSim, SimConfig


def closed_loop(arm_model, plant: str, delay_steps: int, steps: int = 900, jitter: int = 0,
                skip=lambda k: False):
    """Commands (by the stamp of the state each answered; None where ``skip(k)``: no
    command for that state, the robot keeps the one acting) and the reported torques (by
    state stamp) of the step scenario, the command of the state of step k acting from step
    k + delay (+ 0..jitter steps, seeded)."""
    sim = PandaSim(SimConfig(plant=plant))
    controller = CartesianImpedance(arm_model, ImpedanceGains(), np.array(PANDA_HOME))
    wave, setpoint = SquareWave("y", 0.4, 6.0, 0.5), SetpointFilter(0.005)
    core = EnergyFilter(arm_model, FilterParams.paper(hold_condition=True,
                                                velocity_rate_limit=(0.0,) * 7))
    rng = np.random.default_rng(2)
    waiting, acting, log = [], None, []
    for k in range(steps):
        q, dq, t = sim.q, sim.dq, sim.time
        reported = sim.applied_torque.copy()
        if not setpoint.started:
            setpoint.reset(t, *arm_model.ee_pose(q))
        position, rotation = setpoint.update(t, controller.home_position + wave.offset(t),
                                             controller.home_rotation)
        u = core.step(q, dq, controller.torque(q, dq, position, rotation), t).torque
        log.append((t, reported, None if skip(k) else u))
        delay = delay_steps + (int(rng.integers(0, jitter + 1)) if jitter else 0)
        if not skip(k):
            waiting.append((k + delay, k, u))
        due = [w for w in waiting if w[0] <= k]
        if due:
            newest = max(due, key=lambda w: w[1])
            if acting is None or newest[1] > acting[0]:
                acting = (newest[1], newest[2])
            waiting = [w for w in waiting if w[0] > k]
        sim.step(None if acting is None else acting[1])
    return log, sim.config.command_cutoff_hz


@pytest.mark.parametrize("plant", ["panda", "ideal"])
@pytest.mark.parametrize("delay_steps", [0, 1, 3, 7])
def test_a_fixed_delay_is_found_exactly(arm_model, plant, delay_steps):
    """With the robot's filters known (the panda plant's 100 Hz low-pass, the box, the rate
    limit), a fixed delay is found to the step, and its rebuilt torques are the reported
    ones (residual ~0), clearly ahead of the next candidate."""
    log, cutoff = closed_loop(arm_model, plant, delay_steps)
    estimator = CommandDelayEstimator(1e-3, FilterParams().torque_limits, max_steps=12,
                                      window=200, cutoff_hz=cutoff)
    found = []
    for t, reported, u in log:
        estimator.on_reported(t, reported)
        estimator.on_command(t, u)
        if len(found) < 3 and t > 0.4 and round(t * 1e3) % 150 == 0:
            found.append(estimator.estimate())
    assert len(found) == 3
    for estimate in found:
        assert estimate.steps == delay_steps and estimate.delay == pytest.approx(
            delay_steps * 1e-3)
        assert estimate.rms < 1e-9 and estimate.margin > 1e3 and estimate.samples == 200


def test_a_jittered_delay_gives_its_middle_and_says_the_fit_is_loose(arm_model):
    """Delay 2-5 steps (uniform): the best single delay is inside that range, and the
    residual is no longer zero."""
    log, cutoff = closed_loop(arm_model, "ideal", 2, jitter=3)
    estimator = CommandDelayEstimator(1e-3, FilterParams().torque_limits, cutoff_hz=cutoff)
    for t, reported, u in log:
        estimator.on_reported(t, reported)
        estimator.on_command(t, u)
    estimate = estimator.estimate()
    assert 2 <= estimate.steps <= 5 and estimate.rms > 1e-6


def test_no_estimate_until_the_window_holds_enough_states():
    estimator = CommandDelayEstimator(1e-3, (87.0,) * 7, window=50)
    for k in range(40):
        estimator.on_reported(k * 1e-3, np.zeros(7))
        estimator.on_command(k * 1e-3, np.ones(7))
    assert estimator.estimate() is None  # 40 of 51 steps
    for k in range(41, 100):  # state 40 never came: compared where there is one
        estimator.on_reported(k * 1e-3, np.zeros(7))
        estimator.on_command(k * 1e-3, np.ones(7))
    assert estimator.estimate().samples == 50
    for k in range(100, 150, 3):  # two of three states missing: too few
        estimator.on_reported(k * 1e-3, np.zeros(7))
    assert estimator.estimate() is None
    estimator.on_reported(0.0, np.zeros(7))  # time went back: start again
    assert estimator.estimate() is None and len(estimator._reported) == 1


def test_a_filter_that_skips_states_still_finds_the_delay(arm_model):
    """As in realtime, the filter sees only some states (here one in three dropped, and
    answers only those): the delay is still found to the step from the ones it saw."""
    log, cutoff = closed_loop(arm_model, "panda", 3, skip=lambda k: k % 3 == 1)
    estimator = CommandDelayEstimator(1e-3, FilterParams().torque_limits, cutoff_hz=cutoff)
    for t, reported, u in log:
        if u is not None:
            estimator.on_reported(t, reported)
            estimator.on_command(t, u)
    estimate = estimator.estimate()
    assert estimate.steps == 3 and estimate.samples >= 120 and estimate.rms < 1e-9


def test_duplicate_and_reordered_samples_are_ignored():
    estimator = CommandDelayEstimator(1e-3, (87.0,) * 7, window=10)
    for k in range(20):
        estimator.on_reported(k * 1e-3, np.full(7, float(k)))
        estimator.on_reported(k * 1e-3, np.full(7, -1.0))  # a duplicate
        if k > 2:
            estimator.on_reported((k - 2) * 1e-3, np.full(7, -2.0))  # an old one again
    assert [a[0] for _, a in estimator._reported] == [float(k) for k in range(20)]
