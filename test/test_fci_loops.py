"""The sim's compiled arithmetic (_fci_loops.c, sim_bridge/compiled.py) against its numpy
reference (command_path.py, panda_sim.py): the command path's torques and flags and the
wrench estimate to the bit, the ground truth's sums to rounding, a whole run's states to
the bit; clear errors for bad arguments; and make setup builds it."""

import numpy as np
import pytest

from sim_bridge import compiled
from sim_bridge.command_path import CommandPath
from sim_bridge.disturbances import PushProfile
from sim_bridge.panda_sim import PandaSim, SimConfig

LIMITS = np.array([87.0] * 4 + [12.0] * 3)


def _reference(call, *args):
    """call(*args) with the numpy reference (the compiled loops switched off)."""
    loops = compiled.loops
    try:
        compiled.loops = None
        return call(*args)
    finally:
        compiled.loops = loops


def test_make_setup_builds_the_sims_loops():
    assert compiled.loops is not None, "sim_bridge/_fci_loops.c is built by make setup " \
        "(setup.py's ext_modules; it needs a C compiler)"


@pytest.mark.parametrize("cutoff_hz, rate", [(0.0, 0.0), (100.0, 0.0), (0.0, 1000.0),
                                             (100.0, 1000.0)])
def test_the_command_path_is_the_references_to_the_bit(cutoff_hz, rate):
    path = CommandPath(LIMITS, rate, 1e-3, cutoff_hz)
    rng = np.random.default_rng(3)
    flags = set()
    for k in range(3000):
        previous = rng.uniform(-LIMITS, LIMITS)
        u = rng.normal(size=7) * LIMITS * (0.5, 1.5)[k % 2]
        if k % 5 == 0:  # on the box's faces and the rate limit's, where a tie decides
            u[:3] = (LIMITS[0], -LIMITS[1], previous[2] + rate * 1e-3)
        fast, ref = path.apply(u, previous), _reference(path.apply, u, previous)
        assert fast.torque.tobytes() == ref.torque.tobytes(), k
        assert (fast.saturated, fast.rate_limited) == (ref.saturated, ref.rate_limited), k
        flags.add((fast.saturated, fast.rate_limited))
    assert {saturated for saturated, _ in flags} == {True, False}
    assert any(rate_limited for _, rate_limited in flags) == (rate > 0)


def _sim(**overrides) -> PandaSim:
    config = dict(wrench_noise_std=(0.5,) * 6, wrench_bias=(1.0, -2.0, 0.5, 0.1, 0.0, -0.1),
                  wrench_cutoff_hz=30.0, seed=4)
    return PandaSim(SimConfig(**{**config, **overrides}))


def _run(sim: PandaSim, steps: int) -> list:
    """``steps`` steps of a swinging command under a push: every published number."""
    sim.add_disturbance(PushProfile(0.05, 0.2, [20.0, -10.0, 5.0]))
    sim.set_applied_wrench([0.0, 3.0, 0.0, 0.0, 0.0, 0.5])
    out = []
    for k in range(steps):
        info = sim.step(np.sin(k * 0.01 + np.arange(7)) * 15.0)
        out.append((sim.q, sim.dq, info.applied_torque, info.saturated, info.rate_limited,
                    sim.wrench_estimate(), sim.ground_truth()))
    return out


@pytest.mark.parametrize("cutoff_hz", [0.0, 30.0])
def test_a_run_is_the_references_to_the_bit_and_its_truth_to_rounding(cutoff_hz):
    fast = _run(_sim(wrench_cutoff_hz=cutoff_hz), 400)
    ref = _reference(lambda: _run(_sim(wrench_cutoff_hz=cutoff_hz), 400))
    for k, (a, b) in enumerate(zip(fast, ref, strict=True)):
        for x, y in zip(a[:6], b[:6], strict=True):  # the states, torques, flags, estimate
            assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), k
        np.testing.assert_allclose(a[6], b[6], rtol=1e-12, atol=1e-12, err_msg=str(k))
    energies = np.array([row[6][0] for row in fast])
    assert energies.max() > 0.01  # the arm moved: the sums were of something


def test_bad_buffers_are_refused_with_the_argument_named():
    out = np.empty(7)
    with pytest.raises(TypeError, match="previous"):
        compiled.loops.command_path(np.zeros(7), np.zeros(6), LIMITS, 1.0, 0.0, out)
    with pytest.raises(TypeError, match="u must be"):
        compiled.loops.command_path(np.zeros(7, dtype=np.float32), np.zeros(7), LIMITS, 1.0,
                                    0.0, out)
    with pytest.raises(TypeError, match="filtered"):
        compiled.loops.estimate(np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), 0.5,
                                np.zeros(6)[::-1])
    with pytest.raises(TypeError, match="jacobian"):
        compiled.loops.truth(*[np.zeros(7)] * 4, np.zeros((7, 6))[:5], np.zeros(6),
                             np.zeros(6), None)
