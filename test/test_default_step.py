"""The node's default step in one compiled call (default_step.py, _loops.c's
hold_rate_step) against the modules' path it shortcuts: the same FilterResult, field for
field and to the bit, on the bench's random states and on a smooth motion, the modules
answering wherever the shortcut does not (the rate-limit condition's own solve, an
infeasible hold, a number the gate would not pass); the configurations it serves; and on
arms of 2 to 32 joints the rate-limit condition's terms (numpy's pairwise sum from 8
joints on) as the modules make them; and the rate limit's tangent-plane step in one
compiled call (_loops.plane_step) against the modules' stack, to the bit."""

import dataclasses

import numpy as np
import pytest

from kecbf_ros.bringup.bench.cycle_math import default_params
from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core import compiled, default_step
from kecbf_ros.core.boxed import GATE_TOLERANCE
from kecbf_ros.core.conditions import Box
from kecbf_ros.core.contact_energy import ContactPoint
from kecbf_ros.core.continuous import ZERO_VELOCITY
from kecbf_ros.core.energy_filter import EnergyFilter
from kecbf_ros.core.qp import CONSTRAINT_TOLERANCE, QUADRIC_STEPS, QUADRIC_TOLERANCE
from kecbf_ros.core.rate_limit import RateTerms, rate_condition, reserve_of
from kecbf_ros.core.result import FilterStatus
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.core.sampled import SampledState, condition
from test.problems import random_spd

NODE = default_params().with_changes(k_max=0.05)


@pytest.fixture(scope="module")
def model():
    return ArmModel()


def _run(model, steps, shortcut: bool, monkeypatch, params=NODE):
    """The results of a filter with the node's defaults over ``steps`` (q, dq, u_nom), the
    shortcut on or off; and how many steps it answered."""
    served = []
    solve = default_step.solve

    def counted(*args):
        result = solve(*args)
        served.append(result is not None)
        return result

    monkeypatch.setattr(default_step, "solve", counted)
    if not shortcut:
        monkeypatch.setattr(default_step, "applies", lambda *args: False)
    core = EnergyFilter(model, params)
    core.warm_up()
    results = [core.step(q, dq, u, k * 1e-3) for k, (q, dq, u) in enumerate(steps)]
    monkeypatch.undo()
    return results, sum(served)


def _same(a, b) -> list[str]:
    """The fields of two FilterResults that differ in a bit (the solve time apart)."""
    differ = []
    for name, x in dataclasses.asdict(a).items():
        y = getattr(b, name)
        if name == "solve_time_us":
            continue
        if isinstance(x, np.ndarray):
            same = x.dtype == y.dtype and x.tobytes() == y.tobytes()
        elif isinstance(x, float):
            same = np.float64(x).tobytes() == np.float64(y).tobytes()
        else:
            same = x == y and type(x) is type(y)
        if not same:
            differ.append(f"{name}: {x!r} != {y!r}")
    return differ


def _random_steps(count: int, seed: int):
    """The bench's states: random, one after the other, nominals that push energy in."""
    rng = np.random.default_rng(seed)
    steps = []
    for _ in range(count):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
        dq = rng.normal(size=7)
        steps.append((q, dq, 5.0 * dq + rng.normal(size=7)))
    return steps


def test_the_shortcut_gives_the_modules_result_to_the_bit_where_it_answers(model,
                                                                            monkeypatch):
    smooth = [(np.array(PANDA_HOME) + 0.1 * np.sin(k * 1e-3), np.full(7, 0.5) *
               np.cos(k * 1e-3), 2.5 * np.cos(k * 1e-3) * np.ones(7)) for k in range(500)]
    # braking nominals past the box, with room under K_max: the robot clips them
    braking = [(q, dq, -20.0 * np.sign(dq)) for q, dq, _ in _random_steps(300, seed=4)]
    statuses, served, total = set(), 0, 0
    for params, steps in ((NODE, _random_steps(1500, seed=3) + smooth),
                          (NODE.with_changes(k_max=5.0), braking)):
        fast, answered = _run(model, steps, True, monkeypatch, params)
        reference, none = _run(model, steps, False, monkeypatch, params)
        assert none == 0
        for k, (a, b) in enumerate(zip(fast, reference, strict=True)):
            assert not _same(a, b), (k, _same(a, b))
        statuses |= {r.status for r in fast}
        served, total = served + answered, total + len(steps)
    # the shortcut answered most, every status it serves among them, the rest the modules'
    assert served > 0.8 * total, served
    assert served < total, "some steps need the rate-limit condition's own solve"
    assert {FilterStatus.INACTIVE, FilterStatus.ACTIVE, FilterStatus.SATURATED} <= statuses


def test_the_papers_checked_closed_form_gives_the_gated_result_to_the_bit(model,
                                                                          monkeypatch):
    """The paper's filter: where its compiled closed form answered and made the gate's
    check itself (continuous.solve_with_condition's value), the step's FilterResult is the
    one the gate gives it, field for field and to the bit."""
    from kecbf_ros.core import energy_filter
    from kecbf_ros.core.params import FilterParams

    solve = energy_filter.solve_with_condition
    checked = []

    def counted(*args):
        answer = solve(*args)
        checked.append(answer[2] is not None)
        return answer

    steps = _random_steps(1500, seed=6) + [(q, dq, 0.2 * u) for q, dq, u in
                                           _random_steps(500, seed=7)]
    results = {}
    for shortcut in (True, False):
        monkeypatch.setattr(energy_filter, "solve_with_condition", counted if shortcut else
                            lambda *args: solve(*args)[:2] + (None,))
        core = EnergyFilter(model, FilterParams.paper(k_max=0.05))
        results[shortcut] = [core.step(q, dq, u, k * 1e-3) for k, (q, dq, u) in
                             enumerate(steps)]
        monkeypatch.undo()
    for k, (a, b) in enumerate(zip(results[True], results[False], strict=True)):
        assert not _same(a, b), (k, _same(a, b))
    assert 0.3 * len(steps) < sum(checked) < len(steps), sum(checked)
    assert {r.status for r in results[True]} >= {FilterStatus.INACTIVE, FilterStatus.ACTIVE}


def test_the_shortcut_refuses_what_it_does_not_serve():
    p = NODE
    assert default_step.applies(p, None, 7)
    for changed in (dict(hold_condition=False), dict(torque_rate_limit=0.0),
                    dict(command_delay=0.002), dict(gravity_compensated=False),
                    dict(contact_points=(ContactPoint("panda_hand_tcp", 0.01),))):
        assert not default_step.applies(p.with_changes(**changed), None, 7), changed
    assert not default_step.applies(p, np.zeros(7), 7)  # an external torque used
    assert not default_step.applies(p, None, compiled.loops.MAX_JOINTS + 1)


def _kernel(state, u_nom, hold, gamma, k_max, applied, box, limits, gate_tolerance=None):
    u = np.array(u_nom)
    out = compiled.loops.hold_rate_step(
        state.inverse_mass, hold, state.coriolis, gamma, k_max, state.kinetic_energy,
        state.dq, applied, 0.1 * 1000.0, hold, ZERO_VELOCITY, box.lower, box.upper,
        -limits, limits, QUADRIC_TOLERANCE, QUADRIC_STEPS, CONSTRAINT_TOLERANCE,
        GATE_TOLERANCE if gate_tolerance is None else gate_tolerance, u)
    return out, u


@pytest.mark.parametrize("n", [2, 7, 8, 9, 16, 17, 32])
def test_the_rate_limit_conditions_terms_are_the_modules_on_any_arm(n):
    """Where the shortcut answers, the condition value the gate checks is the modules'
    rate-limit condition at the clip into the rate box, to the bit: the ramp from numpy's
    sum of |dq| (pairwise from 8 joints on) and the reserve of the torque applied now."""
    rng = np.random.default_rng(n)
    limits = np.full(n, 50.0)
    answered = 0
    for _ in range(300):
        D = random_spd(rng, n)
        dq = rng.normal(size=n) * rng.choice([1e-3, 1.0, 30.0], size=n)
        state = SampledState(np.zeros(n), dq, D, np.linalg.inv(D), rng.normal(size=n),
                             0.5 * float(dq.dot(D).dot(dq)), 0.0)
        applied = rng.uniform(-5.0, 5.0, size=n)
        box = Box(np.maximum(applied - 1.0, -limits), np.minimum(applied + 1.0, limits))
        u_nom = applied + rng.normal(size=n) * 0.5
        k_max = state.kinetic_energy + rng.uniform(0.0, 2.0)
        (code, *_, gate_value), u = _kernel(state, u_nom, 1e-3, 10.0, k_max, applied, box,
                                            limits)
        if code < 0:
            continue
        answered += 1
        ramp = 0.1 * 1000.0 * max(float(np.abs(dq).sum()), ZERO_VELOCITY)
        G = condition(state, 10.0, k_max, 1e-3)
        terms = RateTerms(G, np.zeros(n), dq, ramp, 1e-3, 10.0, reserve_of(dq, applied, ramp))
        reference = rate_condition(terms).value(box.clip(u))
        assert np.float64(gate_value).tobytes() == np.float64(reference).tobytes()
    assert answered > 50


def test_what_the_gate_would_not_pass_is_left_to_the_modules():
    rng = np.random.default_rng(5)
    D = random_spd(rng)
    dq = rng.normal(size=7)
    state = SampledState(np.zeros(7), dq, D, np.linalg.inv(D), rng.normal(size=7),
                         0.5 * float(dq.dot(D).dot(dq)), 0.0)
    limits, k_max = np.full(7, 50.0), state.kinetic_energy + 1.0  # zero torque meets it
    box = Box(-limits, limits)
    (code, *_), _ = _kernel(state, np.zeros(7), 1e-3, 10.0, k_max, None, box, limits)
    assert code == compiled.loops.HOLD_RATE_INACTIVE
    (code, *_), _ = _kernel(state, np.zeros(7), 1e-3, 10.0, k_max, None, box, limits,
                            gate_tolerance=-np.inf)
    assert code == compiled.loops.HOLD_RATE_OTHER
    (code, *_), _ = _kernel(state, np.full(7, np.nan), 1e-3, 10.0, k_max, None, box, limits)
    assert code == compiled.loops.HOLD_RATE_OTHER
    bad = state._replace(inverse_mass=np.full((7, 7), np.inf))
    (code, *_), _ = _kernel(bad, np.zeros(7), 1e-3, 10.0, k_max, None, box, limits)
    assert code == compiled.loops.HOLD_RATE_OTHER


def test_a_nominal_at_rest_of_a_still_arm_passes_as_the_modules_pass_it(model, monkeypatch):
    steps = [(np.array(PANDA_HOME), np.zeros(7), np.zeros(7))] * 5
    fast, served = _run(model, steps, True, monkeypatch)
    reference, _ = _run(model, steps, False, monkeypatch)
    assert served == 5 and all(r.status == FilterStatus.INACTIVE for r in fast)
    for a, b in zip(fast, reference, strict=True):
        assert not _same(a, b)


def test_the_reference_without_the_loops_takes_the_modules_path(monkeypatch):
    monkeypatch.setattr(compiled, "loops", None)
    assert not default_step.applies(NODE, None, 7)


class _Refusing:
    """compiled.loops whose ``refused`` loop always leaves the answer to the Python (its
    code for that, ``other``), its other loops compiled as they are."""

    def __init__(self, loops, refused: str = "plane_step", other: int = -1):
        self._loops, self._name, self._other, self.refused = loops, refused, other, 0

    def __getattr__(self, name):
        if name == self._name:
            return self._refuse
        return getattr(self._loops, name)

    def _refuse(self, *args):
        self.refused += 1
        return self._other


def _rate_terms(rng, k):
    """Random rate-limit terms, an applied torque, a rate box (1, 5 or 100 Nm wide) and a
    nominal near the applied torque that pushes energy in."""
    n = 7 if k % 4 else int(rng.integers(2, 12))
    limits = np.full(n, 50.0)
    D = random_spd(rng, n)
    dq = rng.normal(size=n) * rng.choice([0.1, 1.0, 3.0])
    state = SampledState(np.zeros(n), dq, D, np.linalg.inv(D), rng.normal(size=n),
                         0.5 * float(dq.dot(D).dot(dq)), 0.0)
    applied = rng.uniform(-10.0, 10.0, size=n)
    width = (1.0, 5.0, 100.0)[k % 3]
    box = Box(np.maximum(applied - width, -limits), np.minimum(applied + width, limits))
    ramp = 0.1 * 1000.0 * max(float(np.abs(dq).sum()), ZERO_VELOCITY)
    G = condition(state, 10.0, state.kinetic_energy + rng.uniform(-0.5, 1.0), 1e-3)
    shift = np.zeros(n) if k % 5 else rng.normal(size=n)
    terms = RateTerms(G, shift, dq, ramp, 1e-3, 10.0, reserve_of(dq, applied, ramp))
    u_nom = applied + rng.normal(size=n) * (0.5, 5.0)[k % 2] + 2.0 * dq
    return terms, u_nom, box, D, dq


def test_the_compiled_plane_step_is_the_stacks_answer_to_the_bit(monkeypatch):
    """stacking.solve_on_tangent_planes without rows on random rate-limit conditions (with
    and without a shift) in rate boxes, compiled in one call and through the modules: the
    same status, solver and torque to the bit, and every answer among them (the closing
    step's, its failure, no box torque on the plane)."""
    from kecbf_ros.core.qp import QpSolver
    from kecbf_ros.core.stacking import solve_on_tangent_planes

    rng = np.random.default_rng(9)
    loops, statuses = compiled.loops, {}
    for k in range(3000):
        terms, u_nom, box, D, dq = _rate_terms(rng, k)
        start = u_nom + rng.normal(size=len(u_nom))
        args = (rate_condition(terms), u_nom, start, box.upper, D.dot(dq), QpSolver(len(dq)),
                box.lower)
        fast = solve_on_tangent_planes([], *args)
        monkeypatch.setattr(compiled, "loops", _Refusing(loops))
        reference = solve_on_tangent_planes([], *args)
        monkeypatch.undo()
        assert (fast.status, fast.solver) == (reference.status, reference.solver), k
        if reference.torque is None:
            assert fast.torque is None, k
        else:
            assert fast.torque.tobytes() == reference.torque.tobytes(), k
        statuses[str(fast.status)] = statuses.get(str(fast.status), 0) + 1
    assert set(statuses) == {"active", "solver_failed", "infeasible"}, statuses
    assert min(statuses.values()) >= 20, statuses


_TWO_POINTS = (ContactPoint("panda_hand_tcp", 0.01), ContactPoint("panda_link4", 0.005))


@pytest.mark.parametrize("config", ["defaults", "defaults_two_points", "hold_two_points"])
def test_the_filter_with_the_plane_step_gives_the_modules_results(model, monkeypatch,
                                                                  config):
    """The filter on the bench's random states, the plane step compiled and not: every
    FilterResult the same to the bit. With the node's defaults, the 1 in 20 that reach the
    rate-limit condition's tangent plane; with two contact points most steps: the rows
    stacked on the hold and the rate-limit conditions' two planes, or on the hold
    condition's one (the paper's filter with the hold condition)."""
    from kecbf_ros.core.params import FilterParams

    params = {"defaults": NODE,
              "defaults_two_points": NODE.with_changes(contact_points=_TWO_POINTS),
              "hold_two_points": FilterParams.paper(k_max=0.05, solver="osqp",
                                                    hold_condition=True,
                                                    contact_points=_TWO_POINTS)}[config]
    contacts = bool(params.contact_points)
    steps = _random_steps(1000, seed=11)
    fast, _ = _run(model, steps, True, monkeypatch, params)
    without = _Refusing(compiled.loops)
    monkeypatch.setattr(compiled, "loops", without)
    reference, _ = _run(model, steps, True, monkeypatch, params)  # undoes the patch
    for k, (a, b) in enumerate(zip(fast, reference, strict=True)):
        assert not _same(a, b), (k, _same(a, b))
    assert without.refused > (500 if contacts else 30), without.refused


def test_the_compiled_rate_closed_form_is_the_modules_to_the_bit(monkeypatch):
    """rate_limit._rate_closed_form (G_rate's minimiser where its power is positive) on
    random rate-limit terms, with and without a shift, compiled in one call and through
    the modules: the same answer to the bit, or None for both; both kinds many times."""
    from kecbf_ros.core.rate_limit import _rate_closed_form

    rng = np.random.default_rng(13)
    kinds = {"answered": 0, "none": 0}
    for k in range(3000):
        terms, u_nom, box, _, _ = _rate_terms(rng, k)
        fast = _rate_closed_form(terms, u_nom, box.lower, box.upper)
        monkeypatch.setattr(compiled, "loops", _Refusing(compiled.loops, "rate_closed_form"))
        reference = _rate_closed_form(terms, u_nom, box.lower, box.upper)
        monkeypatch.undo()
        if reference is None:
            assert fast is None, k
            kinds["none"] += 1
        else:
            assert fast is not None and fast.tobytes() == reference.tobytes(), k
            kinds["answered"] += 1
    assert min(kinds.values()) >= 300, kinds


def test_the_filter_with_the_rate_closed_form_compiled_gives_the_modules_results(
        model, monkeypatch):
    """The node's defaults on the bench's random states and on a smooth motion (where the
    rate-limit condition's closed form answers), its closed form compiled and not: every
    FilterResult the same to the bit."""
    smooth = [(np.array(PANDA_HOME) + 0.1 * np.sin(k * 1e-3), np.full(7, 0.5) *
               np.cos(k * 1e-3), 2.5 * np.cos(k * 1e-3) * np.ones(7)) for k in range(800)]
    for params, steps in ((NODE, _random_steps(800, seed=12)),
                          (NODE.with_changes(k_max=1.0), smooth)):
        fast, _ = _run(model, steps, True, monkeypatch, params)
        without = _Refusing(compiled.loops, "rate_closed_form")
        monkeypatch.setattr(compiled, "loops", without)
        reference, _ = _run(model, steps, True, monkeypatch, params)  # undoes the patch
        for k, (a, b) in enumerate(zip(fast, reference, strict=True)):
            assert not _same(a, b), (k, _same(a, b))
        assert without.refused > 20, without.refused
