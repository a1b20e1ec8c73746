"""The output gate (core/gate.py) and its exact solvers (core/boxed.py): every command that
leaves the filter is finite, inside the torque box, and meets the active condition at the
torque the robot applies, or is the flagged most braking torque; the solvers against
independent references (OSQP, Clarabel, bisection)."""

import math
import zlib

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kecbf_ros.contract import PANDA_HOME, STATUS_FIELDS
from kecbf_ros.core import compiled
from kecbf_ros.core.boxed import (
    GATE_TOLERANCE,
    least_change,
    least_change_of,
    most_braking,
    most_braking_of,
)
from kecbf_ros.core.conditions import Box, linear, quadric, row, with_reserve
from kecbf_ros.core.contact_energy import contact_points
from kecbf_ros.core.energy_filter import EnergyFilter
from kecbf_ros.core.gate import Damping, GateCase, gate
from kecbf_ros.core.params import FilterParams
from kecbf_ros.core.qp import OsqpEnergyQP
from kecbf_ros.core.result import FilterStatus
from kecbf_ros.errors import InvalidParameter
from test.problems import exact_box_projection, random_spd

LIMITS = np.array([87.0] * 4 + [12.0] * 3)
BOX = Box.symmetric(LIMITS)
NO_LIMITER = (0.0,) * 7


@pytest.fixture(params=["c", "python"])
def solver_code(request, monkeypatch):
    """The convex solves by the compiled kernel, then by boxed.py's Python reference."""
    if request.param == "python":
        monkeypatch.setattr(compiled, "loops", None)
    return request.param


def _clarabel_least_change(c, u_nom, box):
    """min 1/2 ||u - u_nom||^2 s.t. c(u) <= 0, box: c as a rotated second-order cone
    (independent of boxed.py's multiplier search)."""
    n, r2 = len(u_nom), math.sqrt(2.0)
    size = n + 1  # u, z (the reserve's positive power)
    rows, rhs = [], []
    for i in range(n):
        for sign, bound in ((1.0, box.upper[i]), (-1.0, -box.lower[i])):
            r = np.zeros(size)
            r[i] = sign
            rows.append(r)
            rhs.append(bound)
    r = np.zeros(size)
    r[n] = -1.0
    rows.append(r)
    rhs.append(0.0)  # z >= 0
    if c.kappa > 0.0:
        r = np.zeros(size)
        r[:n], r[n] = c.d, -1.0
        rows.append(r)
        rhs.append(0.0)  # z >= d u
    cone = len(rows)
    w, V = np.linalg.eigh(c.P)
    L = V * np.sqrt(np.maximum(w, 0.0))
    for sign in (1.0, -1.0):
        r = np.zeros(size)
        r[:n] = c.b / r2
        rows.append(r)
        rhs.append((sign - c.e) / r2)
    for j in range(n):
        r = np.zeros(size)
        r[:n] = -L[:, j]
        rows.append(r)
        rhs.append(0.0)
    r = np.zeros(size)
    r[n] = -math.sqrt(c.kappa)
    rows.append(r)
    rhs.append(0.0)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    P = sp.csc_matrix(np.diag([1.0] * n + [0.0]))
    solution = clarabel.DefaultSolver(
        P, np.concatenate([-u_nom, [0.0]]), sp.csc_matrix(np.array(rows)), np.array(rhs),
        [clarabel.NonnegativeConeT(cone), clarabel.SecondOrderConeT(n + 3)],
        settings).solve()
    assert str(solution.status) in ("Solved", "AlmostSolved")
    return np.array(solution.x[:n])


def _random_condition(rng, k):
    D = random_spd(rng)
    dq = rng.normal(size=7)
    c = quadric(np.linalg.inv(D), dq, rng.uniform(-5.0, 40.0), (1e-3, 0.05)[k % 2],
                rng.normal(size=7))
    if k % 3 == 0:
        c = with_reserve(c, dq, 1.0 / (0.02 * 1000.0 * np.abs(dq).sum() * 1e-3),
                         rng.uniform(-5.0, 5.0))
    return c


def test_the_linear_least_change_is_exact_against_bisection_and_osqp():
    rng = np.random.default_rng(3)
    qp = OsqpEnergyQP(7)
    active = 0
    for _ in range(300):
        dq, u_nom, offset = rng.normal(size=7), rng.normal(size=7) * 80, rng.normal() * 30
        u, how = least_change(linear(dq, offset), u_nom, BOX)
        if how == "infeasible":
            np.testing.assert_array_equal(u, -LIMITS * np.sign(dq))
            continue
        reference = exact_box_projection(dq, u_nom, offset, LIMITS)
        np.testing.assert_allclose(u, reference, atol=1e-9)
        assert BOX.contains(u) and float(dq @ u) <= offset + 1e-9
        if how == "active":
            active += 1
            np.testing.assert_allclose(u, qp.solve(dq, u_nom, offset, LIMITS), atol=1e-5)
    assert active > 100


def test_the_convex_least_change_is_the_optimum_clarabel_finds(solver_code):
    """The hold and rate-limit conditions in a box: feasible, and no farther from the
    nominal than Clarabel's interior-point optimum (within its accuracy)."""
    rng = np.random.default_rng(4)
    active = 0
    for k in range(120):
        c, u_nom = _random_condition(rng, k), rng.normal(size=7) * 80
        u, how = least_change(c, u_nom, BOX)
        assert BOX.contains(u) and np.isfinite(u).all()
        if how == "infeasible":
            assert c.value(u) > 0.0
            continue
        assert c.value(u) <= GATE_TOLERANCE
        if how == "active":
            active += 1
            reference = _clarabel_least_change(c, u_nom, BOX)
            ours, theirs = np.sum((u - u_nom) ** 2), np.sum((reference - u_nom) ** 2)
            assert ours <= theirs * (1 + 1e-7) + 1e-6, k
            np.testing.assert_allclose(u, reference, atol=2e-2 * (1 + np.abs(u).max()))
    assert active > 40


def test_the_most_braking_torque_minimises_the_condition_on_the_box(solver_code):
    rng = np.random.default_rng(5)
    for k in range(60):
        c = _random_condition(rng, k)
        u = most_braking(c, BOX)
        assert BOX.contains(u)
        for trial in rng.uniform(-LIMITS, LIMITS, (300, 7)):
            assert c.value(u) <= c.value(trial) + 1e-9
        # along each box direction from u, nothing lower (first-order optimality)
        g = c.gradient(u)
        assert np.all(g[u < LIMITS - 1e-9] >= -1e-6 * (1 + np.abs(g).max()))
        assert np.all(g[u > -LIMITS + 1e-9] <= 1e-6 * (1 + np.abs(g).max()))


def test_several_rows_brake_on_the_smallest_largest_violation():
    rng = np.random.default_rng(6)
    for k in range(20):
        conditions = (_random_condition(rng, k), row(rng.normal(size=7), -400.0, "a"),
                      row(rng.normal(size=7), -300.0, "b"))
        u = most_braking_of(conditions, BOX)
        worst = max(c.value(u) for c in conditions)
        for trial in rng.uniform(-LIMITS, LIMITS, (400, 7)):
            assert worst <= max(c.value(trial) for c in conditions) + 1e-5


def _within_the_cap(cap, reference, trial):
    """The point of the segment from ``reference`` to ``trial`` nearest ``trial`` (halving)
    where ``cap`` holds: a trial of the capped problem (its set is convex)."""
    for t in 0.5 ** np.arange(12):
        point = reference + t * (trial - reference)
        if cap.value(point) <= 0.0:
            return point
    return reference


def test_a_stacks_most_braking_torque_adds_no_energy():
    """With contact rows stacked, the gate's most braking torque keeps the stack's
    damping-only bound (gate.Damping): the energy condition no higher than at the nominal
    as applied, and within that the rows' largest value smallest. These rows cannot be met
    and are braked hardest by torques that add energy: without the bound, the answer does."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        dq = rng.normal(size=7)
        energy = quadric(np.linalg.inv(random_spd(rng)), dq, 5000.0, 1e-3, np.zeros(7))
        rows = [row(-dq + 0.3 * rng.normal(size=7), -2000.0, name) for name in ("a", "b")]
        conditions = (energy, *rows)
        reference = rng.uniform(-0.3, 0.3, 7) * LIMITS
        damping = Damping(energy, reference, BOX)
        cap = damping.cap()
        free = most_braking_of(conditions, BOX)
        assert energy.value(free) > energy.value(reference) + 1.0  # it would add energy
        u = most_braking_of(conditions, BOX, cap, reference)
        assert BOX.contains(u) and cap.value(u) <= GATE_TOLERANCE
        worst = max(c.value(u) for c in rows)
        for trial in rng.uniform(-LIMITS, LIMITS, (300, 7)):
            point = _within_the_cap(cap, reference, trial)
            assert worst <= max(c.value(point) for c in rows) + 1e-5
        gated = gate(np.full(7, np.nan), FilterStatus.SOLVER_FAILED,
                     GateCase(conditions, BOX, None, damping))
        assert gated.status == FilterStatus.INFEASIBLE and gated.replaced
        np.testing.assert_allclose(gated.torque, u, atol=1e-9)


def test_the_exact_least_change_of_several_conditions_is_the_optimum():
    """boxed.least_change_of (Clarabel) against scipy's SLSQP on the same convex problem:
    a hold condition (with the rate reserve every third), two rows and the box, all
    binding at the nominal. The same distance to the nominal, every condition met to the
    solvers' tolerance."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(8)
    for k in range(30):
        energy = _random_condition(rng, k)
        rows = [row(rng.normal(size=7), -rng.uniform(0.0, 20.0), name) for name in "ab"]
        conditions = (energy, *rows)
        u_nom = rng.uniform(-0.8, 0.8, 7) * LIMITS
        u = least_change_of(conditions, u_nom, BOX)
        reference = minimize(
            lambda v, x=u_nom: float((v - x).dot(v - x)), BOX.clip(u_nom), method="SLSQP",
            jac=lambda v, x=u_nom: 2.0 * (v - x), bounds=list(zip(-LIMITS, LIMITS, strict=True)),
            constraints=[{"type": "ineq", "fun": lambda v, c=c: -c.value(v),
                          "jac": lambda v, c=c: -c.gradient(v)} for c in conditions],
            options={"ftol": 1e-12, "maxiter": 500})
        if u is None:  # Clarabel found it infeasible: so does SLSQP
            assert not reference.success or max(c.value(reference.x) for c in conditions) > 0
            continue
        assert BOX.contains(u, 1e-7)
        assert max(c.value(u) for c in conditions) <= 1e-4 * (1.0 + abs(energy.e))
        if reference.success:
            assert np.linalg.norm(u - u_nom) == pytest.approx(
                np.linalg.norm(reference.x - u_nom), rel=1e-4, abs=1e-4), k


def test_where_the_tangent_planes_find_nothing_the_stack_takes_the_exact_least_change(
        arm_model, monkeypatch):
    """Random states with two binding rows (the paper's hold condition, OSQP): where the
    tangent planes or their closing step give no answer, the stack's exact least change
    does, damping-only and meeting every row; no step ends in the gate's most braking
    torque (18 of these 300 did before)."""
    from kecbf_ros.core import stacking

    points = contact_points(["panda_hand_tcp", "panda_link4"], [0.01, 0.005])
    core = EnergyFilter(arm_model, FilterParams.paper(
        solver="osqp", hold_condition=True, k_max=1000.0, contact_points=points,
        velocity_rate_limit=NO_LIMITER))  # the rows at the state as given
    exact, answered = stacking._exact_least_change, []

    def counted(*args):
        u = exact(*args)
        answered.append(u is not None)
        return u

    monkeypatch.setattr(stacking, "_exact_least_change", counted)
    rng = np.random.default_rng(3)
    for k in range(300):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.2
        dq = rng.normal(size=7)
        result = core.step(q, dq, rng.normal(size=7) * 20.0, 0.001 * k)
        assert result.status != FilterStatus.SOLVER_FAILED, k
        assert result.safety_power <= GATE_TOLERANCE, k
        for r in core.contact_rows(q, dq, core.params):
            assert r.holds(result.torque, 1e-5), k
    assert len(answered) >= 10 and all(answered)


CONFIGURATIONS = {
    "paper": FilterParams.paper(velocity_rate_limit=NO_LIMITER),
    "paper_osqp": FilterParams.paper(velocity_rate_limit=NO_LIMITER, solver="osqp"),
    "defaults": FilterParams(),
    "delay": FilterParams(command_delay=0.003, velocity_rate_limit=NO_LIMITER),
    "contact_rate": FilterParams(velocity_rate_limit=NO_LIMITER,
                                 contact_points=contact_points(
                                     ["panda_hand_tcp", "panda_link4"], [0.05, 0.02])),
    "aware": FilterParams(interaction_aware=True),
    "hold_osqp": FilterParams(solver="osqp", velocity_rate_limit=NO_LIMITER),
}


def _hold_value(model, q, dq, u, params, tau_ext=None):
    """The hold condition at u [W], recomputed here in plain numpy (sampled.py's docstring)."""
    D = model.mass_matrix(q)
    Di = np.linalg.inv(D)
    w = u + (0.0 if tau_ext is None else tau_ext)
    dt = params.control_period
    c = dq - 0.5 * dt * Di @ model.coriolis(q, dq)
    return 0.5 * dt * w @ Di @ w + c @ w - params.gamma * (params.k_max -
                                                           0.5 * dq @ D @ dq)


@pytest.mark.parametrize("name", list(CONFIGURATIONS))
def test_every_command_leaving_the_gate_is_finite_boxed_and_safe(arm_model, name):
    """Random states, nominals up to 3 x the box, random limits and gains: finite, inside
    the box, the nominal bit for bit where inactive, and the condition met at the torque
    the robot applies (recomputed here for the paper's and the hold condition), or the
    most braking torque, flagged."""
    # a seed of the name's own (str hash() changes with every process: PYTHONHASHSEED)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    base = CONFIGURATIONS[name]
    core = EnergyFilter(arm_model, base)
    statuses = set()
    for k in range(120):
        params = base.with_changes(k_max=float(rng.uniform(0.0, 2.0)),
                                   gamma=float(rng.uniform(1.0, 200.0)))
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.5
        dq = rng.normal(size=7) * rng.choice([0.0, 0.01, 0.5, 2.0])
        u_nom = rng.uniform(-3.0, 3.0, 7) * LIMITS
        tau_ext = rng.normal(size=7) * 5.0 if params.interaction_aware else None
        stamp = 0.001 * (k + 1)
        applied = Box.symmetric(LIMITS)  # where the robot's rate limit is modelled: its box
        if params.torque_rate_limit > 0.0:
            applied = Box(*core.applied.box(params.torque_rate_limit, params.control_period,
                                            params.torque_limit_array, stamp))
        result = core.step(q, dq, u_nom, stamp, tau_ext_hat=tau_ext, params=params)
        u, status = result.torque, result.status
        statuses.add(status.value)
        assert np.isfinite(u).all(), (k, status)
        assert np.all(np.abs(u) <= LIMITS), (k, status, u)
        if status == "inactive":
            assert u is not u_nom and np.array_equal(u, u_nom)
        if status == "infeasible":
            assert result.condition_value > GATE_TOLERANCE
            continue
        assert result.condition_value <= GATE_TOLERANCE, (k, status)
        if not params.sampled:  # the paper's condition, independently: -Psi at u
            D = arm_model.mass_matrix(q)
            ext = 0.0 if tau_ext is None else float(dq @ tau_ext)
            value = float(dq @ u) + ext - params.gamma * (params.k_max - 0.5 * dq @ D @ dq)
            assert value <= 1e-6 * (1 + abs(value)), (k, status)
        elif params.torque_rate_limit == 0.0 and params.command_delay == 0.0:
            value = _hold_value(arm_model, q, dq, u, params, tau_ext)
            assert value <= 1e-6 * (1 + abs(value)), (k, status)
        if params.contact_points:  # at the torque the robot applies
            for r in core.contact_rows(q, dq, params):
                assert r.holds(applied.clip(u), 1e-5), (k, status)
    assert "active" in statuses or "saturated" in statuses


@pytest.mark.parametrize("name", ["hold", "defaults"])
def test_with_contact_rows_the_filter_never_adds_energy(arm_model, name):
    """Random states and nominals with two contact rows binding (K_max far above): the
    safety power, from what the robot would apply of the nominal to what it applies of the
    command, is never positive, the stack's exact least changes and (with the rate limit)
    the gate's most braking torques included (they are among these steps)."""
    points = contact_points(["panda_hand_tcp", "panda_link4"], [0.01, 0.005])
    params = FilterParams.paper(solver="osqp", hold_condition=True, k_max=1000.0,
                                contact_points=points) if name == "hold" else \
        FilterParams(k_max=1000.0, contact_points=points)
    core = EnergyFilter(arm_model, params)
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    statuses = []
    for k in range(300):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.2
        result = core.step(q, rng.normal(size=7), rng.normal(size=7) * 20.0, 0.001 * k)
        statuses.append(result.status)
        assert result.safety_power <= GATE_TOLERANCE, (k, result.status)
    if name == "defaults":
        assert FilterStatus.SOLVER_FAILED in statuses


def test_the_safety_power_counts_from_what_the_robot_applies_of_the_nominal(arm_model):
    """With the rate limit modelled, nominals far beyond the rate box: the safety power is
    the hold condition's change between the rate box's clips of the boxed nominal and of
    the command (recomputed here in plain numpy), not from the nominal the robot could
    not apply (which made it up to hundreds of watts positive)."""
    params = FilterParams(velocity_rate_limit=NO_LIMITER, k_max=0.2)
    core = EnergyFilter(arm_model, params)
    rng = np.random.default_rng(11)
    checked = 0
    for k in range(150):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.3
        dq = rng.normal(size=7)
        u_nom = rng.uniform(-3.0, 3.0, 7) * LIMITS
        stamp = 0.001 * (k + 1)
        applied = Box(*core.applied.box(1000.0, 0.001, LIMITS, stamp))
        result = core.step(q, dq, u_nom, stamp)
        if result.status in ("inactive", "saturated"):
            assert result.safety_power == 0.0
            continue
        expected = _hold_value(arm_model, q, dq, applied.clip(result.torque), params) - \
            _hold_value(arm_model, q, dq, applied.clip(np.clip(u_nom, -LIMITS, LIMITS)), params)
        assert result.safety_power == pytest.approx(expected, rel=1e-6, abs=1e-6), k
        # the rate-limit condition's least change may raise the hold condition a little
        # while it lowers the reserve more (docs/method.md): a fraction of a watt
        assert result.safety_power < 1.0, k
        checked += 1
    assert checked > 50


def test_with_the_rate_limit_the_condition_holds_at_the_applied_torque(arm_model):
    """The robot clips each command into its rate box: the gate checks the condition
    there, and an infeasible command is the most braking torque of the rate box."""
    core = EnergyFilter(arm_model, FilterParams(velocity_rate_limit=NO_LIMITER, k_max=0.1,
                                                gamma=50.0))
    rng = np.random.default_rng(9)
    for k in range(60):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.3
        dq = rng.normal(size=7)
        lower, upper = core.applied.box(1000.0, 0.001, LIMITS, 0.001 * (k + 1))
        result = core.step(q, dq, rng.uniform(-3, 3, 7) * LIMITS, 0.001 * (k + 1))
        assert np.all(np.abs(result.torque) <= LIMITS)
        if result.status == "infeasible":
            assert np.all(result.torque >= lower - 1e-12)
            assert np.all(result.torque <= upper + 1e-12)
        else:
            assert result.condition_value <= GATE_TOLERANCE


def test_gamma_times_the_period_must_stay_below_one(arm_model):
    with pytest.raises(InvalidParameter, match="gamma \\* control_period < 1"):
        EnergyFilter(arm_model, FilterParams(gamma=1000.0))
    with pytest.raises(InvalidParameter, match="gamma \\* control_period < 1"):
        FilterParams(gamma=60.0, control_period=0.02).validate()
    EnergyFilter(arm_model, FilterParams(gamma=999.0))


def test_the_command_history_covers_the_command_delay(arm_model):
    core = EnergyFilter(arm_model, FilterParams(command_delay=0.0))
    assert core.history._items.maxlen == 256
    core.set_params(FilterParams(command_delay=0.9))
    assert core.history._items.maxlen >= 900 + 16


def test_without_gravity_compensation_braking_holds_gravity(arm_model):
    """gravity_compensated false: the command includes gravity, so the fallback of a
    failed step and of a stale state is the gravity torque, not zero."""
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults
    from kecbf_ros.ros.filter_cycle import FilterCycle

    values = {**defaults(FILTER_PARAMETERS), "gravity_compensated": False}
    now = [0]
    cycle = FilterCycle(arm_model, values, lambda: now[0])
    q, dq = np.array(PANDA_HOME), np.full(7, 0.1)
    gravity = arm_model.gravity(q)
    cycle.on_state(1_000_000, q, dq)
    (command,) = cycle.on_nominal(1_000_000, gravity + 1.0)
    assert np.all(np.abs(command.torque) <= LIMITS)
    cycle.filter.step = None  # the next step raises: a fault
    cycle.on_state(2_000_000, q, dq)
    (fault,) = cycle.on_nominal(2_000_000, gravity)
    np.testing.assert_allclose(fault.torque, np.clip(gravity, -LIMITS, LIMITS))
    code = STATUS_FIELDS.index("status")
    assert fault.status[code] == FilterStatus.FAULT.code and cycle.stats["faults"] == 1
    assert cycle.fault[0] == "ERROR" and "fault in the filter step" in cycle.fault[1]
    now[0] = 1_000_000_000  # a second later: the state is stale
    (stale,) = cycle.check_stale()
    np.testing.assert_allclose(stale.torque, np.clip(gravity, -LIMITS, LIMITS))
    assert stale.status[code] == FilterStatus.STALE_STATE.code


@st.composite
def _arrivals(draw):
    """A filter node's inputs as DDS may deliver them: (kind, stamp [ms], a number) along a
    timeline that advances 0-2 ms an event or jumps past the 10 ms timeouts (a controller
    that dies, a robot that stalls), each event now and then swapped with the one before
    (topics are not ordered), a stale check now and then."""
    events, t = [], 1
    for _ in range(draw(st.integers(0, 40))):
        t += draw(st.sampled_from([0, 1, 1, 2, 12, 25]))
        kind = draw(st.sampled_from(["state", "state", "nominal", "nominal", "wrench",
                                     "stale_check"]))
        events.append((kind, t, draw(st.floats(-3.0, 3.0))))
        if len(events) > 1 and draw(st.booleans()):
            events[-2], events[-1] = events[-1], events[-2]
    return events


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(trigger=st.sampled_from(["nominal", "state"]), aware=st.booleans(),
       events=_arrivals())
def test_any_arrival_order_through_the_cycle_gives_boxed_commands_of_fresh_nominals(
        arm_model, trigger, aware, events):
    """The node's cycle with its real filter, both command triggers, interaction-aware or
    not: states, nominals and wrenches in any order, duplicated, late, or absent for longer
    than the 10 ms timeouts. Every command is finite and inside the torque box, and its
    status row says it applied a nominal of its state or at most nominal_timeout before it,
    or none (braking), and a wrench within state_timeout of its state, or none."""
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults
    from kecbf_ros.ros.filter_cycle import FilterCycle

    now, ms = [0], 1_000_000
    age, external = STATUS_FIELDS.index("nominal_age"), STATUS_FIELDS.index("external_age")
    cycle = FilterCycle(arm_model, {**defaults(FILTER_PARAMETERS), "command_trigger": trigger,
                                    "interaction_aware": aware}, lambda: now[0])
    for kind, t, x in events:
        now[0] = max(now[0], t * ms)
        if kind == "state":
            commands = cycle.on_state(t * ms, np.array(PANDA_HOME) + 0.05 * x,
                                      np.full(7, 0.3 * x))
        elif kind == "nominal":
            commands = cycle.on_nominal(t * ms, np.full(7, 20.0 * x))
        elif kind == "wrench":
            commands = cycle.on_external("wrench", t * ms, np.full(6, 5.0 * x))
        else:
            commands = cycle.check_stale()
        for c in commands:
            assert np.all(np.isfinite(c.torque)) and np.all(np.abs(c.torque) <= LIMITS)
            assert c.status[age] == -1.0 or 0.0 <= c.status[age] <= 0.010 + 1e-9, \
                (kind, t, c.status[age])
            assert c.status[external] == -1.0 or abs(c.status[external]) <= 0.010 + 1e-9, \
                (kind, t, c.status[external])
