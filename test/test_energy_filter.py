"""The filter core: properties over random problems (no ROS)."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core.energy_filter import (
    EnergyFilter,
    FilterParams,
    OsqpEnergyQP,
    VelocityRateLimiter,
    kinetic_energy,
    solve_energy_cbf,
)
from kecbf_ros.errors import InvalidInput, InvalidParameter

from .problems import exact_box_projection, random_spd

SETTINGS = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])
NO_LIMITS = (1e9,) * 7


@st.composite
def problems(draw, limits=NO_LIMITS):
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    speed = draw(st.sampled_from([1e-3, 0.1, 1.0, 3.0]))
    dq = rng.normal(size=7) * speed
    mass = random_spd(rng)
    u_nom = rng.normal(size=7) * draw(st.sampled_from([0.1, 5.0, 50.0]))
    tau_ext = rng.normal(size=7) * 3.0
    params = FilterParams.paper(
        gamma=draw(st.floats(0.1, 100.0)), k_max=draw(st.floats(0.0, 5.0)),
        interaction_aware=draw(st.booleans()), torque_limits=limits,
        velocity_rate_limit=(0.0,) * 7)
    return dq, mass, u_nom, tau_ext, params


def psi(result_u, dq, mass, tau_ext, params):
    """Psi(u) recomputed from scratch (g = 0: gravity compensated)."""
    h = params.k_max - 0.5 * dq @ mass @ dq
    ext = tau_ext if params.interaction_aware else np.zeros(7)
    return -dq @ result_u - dq @ ext + params.gamma * h


@SETTINGS
@given(problems())
def test_closed_form_properties(problem):
    dq, mass, u_nom, tau_ext, params = problem
    r = solve_energy_cbf(dq, mass, u_nom, params, tau_ext_hat=tau_ext)
    assert np.all(np.isfinite(r.torque))
    psi_nom = psi(u_nom, dq, mass, tau_ext, params)
    if psi_nom >= 0:
        assert np.array_equal(r.torque, u_nom)  # minimally invasive: bit-identical
        assert not r.active
    else:
        assert r.active
    assert psi(r.torque, dq, mass, tau_ext, params) >= -1e-9 * max(1.0, abs(psi_nom))
    assert r.safety_power <= 1e-9  # damping only (Theorem 1)
    assert r.safety_power == pytest.approx(dq @ (r.torque - u_nom), abs=1e-9)
    assert r.kinetic_energy == pytest.approx(kinetic_energy(dq, mass))


@SETTINGS
@given(problems())
def test_closed_form_equals_osqp_without_limits(problem):
    dq, mass, u_nom, tau_ext, params = problem
    closed = solve_energy_cbf(dq, mass, u_nom, params, tau_ext_hat=tau_ext)
    qp = solve_energy_cbf(dq, mass, u_nom, params.with_changes(solver="osqp"),
                          tau_ext_hat=tau_ext, qp=_QP)
    assert qp.status == closed.status
    np.testing.assert_allclose(qp.torque, closed.torque, atol=1e-6, rtol=1e-6)


_QP = OsqpEnergyQP(7)  # one problem, updated in place across examples, as in the node


@SETTINGS
@given(problems(limits=(87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)))
def test_osqp_with_limits_is_the_box_projection(problem):
    dq, mass, u_nom, tau_ext, params = problem
    limits = np.array(params.torque_limits)
    u_nom = np.clip(u_nom, -limits, limits)
    r = solve_energy_cbf(dq, mass, u_nom, params.with_changes(solver="osqp"),
                         tau_ext_hat=tau_ext, qp=_QP)
    assert np.all(np.isfinite(r.torque))
    assert np.all(np.abs(r.torque) <= limits + 1e-9)
    assert r.safety_power <= 1e-9
    if r.status == "infeasible":
        np.testing.assert_array_equal(r.torque, -limits * np.sign(dq))
        return
    assert psi(r.torque, dq, mass, tau_ext, params) >= -1e-6
    if r.status == "active":
        ext = tau_ext if params.interaction_aware else np.zeros(7)
        offset = -dq @ ext + params.gamma * (params.k_max - 0.5 * dq @ mass @ dq)
        reference = exact_box_projection(dq, u_nom, offset, limits)
        np.testing.assert_allclose(r.torque, reference, atol=1e-5)


def test_infeasible_gives_the_most_braking_box_torque():
    dq = np.array([1.0, -2.0, 0.5, 0.0, 1.0, -1.0, 2.0])
    mass = np.eye(7) * 10.0  # K = 55 J
    params = FilterParams.paper(gamma=100.0, k_max=0.0, torque_limits=(1.0,) * 7)
    for solver in ("closed_form", "osqp"):
        r = solve_energy_cbf(dq, mass, np.zeros(7), params.with_changes(solver=solver))
        assert r.status == "infeasible" and r.infeasible
        np.testing.assert_array_equal(r.torque, -np.sign(dq))


def test_zero_velocity_passes_the_nominal_without_dividing_by_zero():
    params = FilterParams.paper(k_max=0.0)
    u_nom = np.full(7, 10.0)
    r = solve_energy_cbf(np.zeros(7), np.eye(7), u_nom, params)
    assert r.status == "zero_velocity"
    np.testing.assert_array_equal(r.torque, u_nom)
    # beyond the box (12 Nm on the wrist) the nominal is clipped into it: saturated
    r = solve_energy_cbf(np.zeros(7), np.eye(7), np.full(7, 30.0), params)
    assert r.status == "saturated"
    np.testing.assert_array_equal(r.torque, [30.0] * 4 + [12.0] * 3)


def test_disabled_is_pass_through_with_status():
    dq = np.ones(7)
    r = solve_energy_cbf(dq, np.eye(7) * 10, np.ones(7) * 5, FilterParams.paper(enabled=False))
    assert r.status == "disabled"
    np.testing.assert_array_equal(r.torque, np.ones(7) * 5)
    assert r.psi_nominal < 0  # it would have acted
    # disabled, the nominal is still brought inside the box
    r = solve_energy_cbf(dq, np.eye(7), np.full(7, -50.0), FilterParams.paper(enabled=False))
    np.testing.assert_array_equal(r.torque, [-50.0] * 4 + [-12.0] * 3)


def test_gravity_enters_when_not_compensated():
    dq = np.array([0.5, 0, 0, 0, 0, 0, 0])
    g = np.array([10.0, 0, 0, 0, 0, 0, 0])
    params = FilterParams.paper(gamma=1.0, k_max=0.0, gravity_compensated=False)
    r = solve_energy_cbf(dq, np.eye(7), np.zeros(7), params, gravity=g)
    # Psi(0) = dq.g + gamma h = 5 - 0.125 > 0: gravity does the braking here
    assert r.status == "inactive"
    assert r.psi_nominal == pytest.approx(5.0 - 0.125)


def test_extra_constraint_rows_are_respected():
    qp = OsqpEnergyQP(7, extra_rows=1)
    G = np.zeros((1, 7))
    G[0, 0] = 1.0
    qp.set_extra_constraints(G, np.array([-2.0]))  # u_0 <= -2
    u = qp.solve(np.ones(7) * 0.1, np.zeros(7), 100.0, np.full(7, 87.0))
    assert u[0] == pytest.approx(-2.0, abs=1e-6)
    with pytest.raises(InvalidInput, match=r"G \(1, 7\)"):
        qp.set_extra_constraints(np.zeros((2, 7)), np.zeros(2))


def test_a_plane_alone_in_a_box_is_answered_exactly_as_osqp_answers_it():
    """QpSolver.project of one live row (a rate-limited robot's tangent plane) in a torque
    box or a rate box: where the box binds, the exact least change (boxed.py) and not
    OSQP, the same bits with void rows (b inf) stacked on it; OSQP's polished answer to
    the same problem within 1e-9 where it polished it, never nearer the nominal; no
    answer exactly where no box torque meets the row."""
    from kecbf_ros.core.qp import STACKED, Projection, QpSolver

    rng = np.random.default_rng(41)
    qp, limits = QpSolver(7), np.array([87.0] * 4 + [12.0] * 3)
    kinds, polished = {"answered": 0, "none": 0}, 0
    for k in range(600):
        r, x_nom, rhs = rng.normal(size=7), rng.normal(size=7) * 30.0, rng.normal() * 60.0
        lower, upper = -limits, limits
        if k % 2:
            applied = rng.uniform(-limits, limits)
            lower, upper = np.maximum(applied - 1.0, -limits), np.minimum(applied + 1.0, limits)
        problem = Projection(x_nom, r[None, :], np.array([rhs]), upper, lower)
        exact, osqp = qp.project(problem), qp.project(problem, closed_form=False)
        stacked = qp.project(Projection(x_nom, np.array([r, rng.normal(size=7)]),
                                        np.array([rhs, np.inf]), upper, lower))
        assert exact.solver == stacked.solver == "closed_form" and osqp.solver == "osqp"
        if not exact.found:
            kinds["none"] += 1
            assert not stacked.found and not osqp.found
            assert float(np.where(r > 0, lower, upper).dot(r)) > rhs  # the box holds none
            continue
        kinds["answered"] += 1
        np.testing.assert_array_equal(exact.x, stacked.x)
        assert float(r @ exact.x) <= rhs + 1e-9 and np.all(exact.x >= lower)
        assert np.all(exact.x <= upper)
        if qp.workspace(0, STACKED)._solver.info.status_polish == 1:  # polished: exact too
            np.testing.assert_allclose(exact.x, osqp.x, rtol=0, atol=1e-9)
            polished += 1
        assert np.linalg.norm(exact.x - x_nom) <= np.linalg.norm(osqp.x - x_nom) + 1e-12
    assert min(kinds.values()) >= 100 and polished >= 300, (kinds, polished)


def test_the_direct_osqp_calls_give_the_public_wrappers_answer():
    """OsqpEnergyQP drives OSQP's compiled solver object (the wrapper's checks cost more
    than the solve): the same problems through osqp's public update/solve give the same
    torque, and an unreachable row is refused, not answered."""
    import osqp
    import scipy.sparse as sp

    rng = np.random.default_rng(3)
    qp = OsqpEnergyQP(7, extra_rows=2, eps=1e-9)
    limits = np.full(7, 20.0)
    for _ in range(30):
        dq, u_nom, G = rng.normal(size=7), rng.normal(size=7) * 30, rng.normal(size=(2, 7))
        offset, b = float(rng.normal()), rng.normal(size=2)
        qp.set_extra_constraints(G, b)
        u = qp.solve(dq, u_nom, offset, limits)
        public = osqp.OSQP()
        public.setup(P=sp.csc_matrix(sp.eye(7)), q=-u_nom,
                     A=sp.csc_matrix(np.vstack([dq, np.eye(7), G])),
                     l=np.concatenate(([-np.inf], -limits, [-np.inf] * 2)),
                     u=np.concatenate(([offset], limits, b)), eps_abs=1e-9, eps_rel=1e-9,
                     max_iter=20000, polishing=True, verbose=False)
        res = public.solve(raise_error=False)
        if res.info.status == "solved":
            assert u is not None and np.allclose(u, res.x, atol=1e-5)
    qp.set_extra_constraints(np.vstack([np.eye(7)[0], -np.eye(7)[0]]), np.array([-1.0, -1.0]))
    assert qp.solve(np.zeros(7), np.zeros(7), 1.0, limits) is None  # u0 <= -1 and u0 >= 1
    assert qp.last_status != "solved"


@pytest.mark.parametrize("changes, text", [
    (dict(gamma=0.0), "parameter 'gamma' = 0.0 rejected: must be a finite number > 0 [1/s]"),
    (dict(gamma=float("nan")), "parameter 'gamma' = nan rejected"),
    (dict(k_max=-1.0), "parameter 'k_max' = -1.0 rejected: must be a finite number >= 0 [J]"),
    (dict(solver="qp"), "parameter 'solver' = 'qp' rejected: must be one of "
                        "['closed_form', 'osqp']"),
    (dict(torque_limits=(1.0,) * 6), "parameter 'torque_limits' = [1.0, 1.0, 1.0, 1.0, 1.0, "
                                     "1.0] rejected: must be 7 finite numbers > 0"),
    (dict(velocity_rate_limit=(-1.0,) * 7), "parameter 'velocity_rate_limit'"),
])
def test_invalid_parameters_say_what_and_why(changes, text):
    with pytest.raises(InvalidParameter) as err:
        FilterParams.paper(**changes).validate()
    assert str(err.value).startswith(text)


def test_velocity_rate_limiter():
    limiter = VelocityRateLimiter([10.0, 0.0])
    np.testing.assert_array_equal(limiter(np.array([0.0, 0.0]), 0.0), [0.0, 0.0])
    # a 1 ms step may change joint 0 by at most 10 rad/s^2 * 1 ms; joint 1 is off
    np.testing.assert_allclose(limiter(np.array([1.0, 1.0]), 0.001), [0.01, 1.0])
    np.testing.assert_allclose(limiter(np.array([1.0, 1.0]), 0.002), [0.02, 1.0])
    # a stamp that does not advance restarts from the raw value
    np.testing.assert_allclose(limiter(np.array([1.0, 1.0]), 0.002), [1.0, 1.0])



def test_a_state_prepared_but_never_answered_leaves_the_velocity_limiter_as_it_was(arm_model):
    """The node prepares each state as it comes; one that goes stale gets no command, and
    the next command is the one it would have been without that state (so a replay of the
    commands meets it)."""
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    dq = np.full(7, 0.3)
    u_nom = np.full(7, 5.0)
    params = FilterParams.paper(gamma=10.0, k_max=0.05)
    seen, replay = EnergyFilter(arm_model, params), EnergyFilter(arm_model, params)
    for core in (seen, replay):
        core.step(q, dq, u_nom, 0.000)
    seen.prepare(q, dq - 5.0, 0.001)  # a spike the limiter clips; it goes stale
    answered = seen.step(q, dq + 0.1, u_nom, 0.002).torque
    np.testing.assert_array_equal(answered, replay.step(q, dq + 0.1, u_nom, 0.002).torque)
    # the spike in a state answered does move the limiter (so the check above can fail)
    moved = EnergyFilter(arm_model, params)
    moved.step(q, dq, u_nom, 0.000)
    moved.step(q, dq - 5.0, u_nom, 0.001)
    assert np.max(np.abs(moved.step(q, dq + 0.1, u_nom, 0.002).torque - answered)) > 1e-6

def test_node_parameters_map_to_filter_params_and_an_absent_name_is_the_nodes_default():
    """The one mapping of the filter node and of `kecbf refilter`: the node's names, the
    rate limit only with rate_limit_condition; a name absent takes the node's default, and
    the core's own defaults are the node's (one source: the table)."""
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults

    node_defaults = FilterParams.from_node_parameters(defaults(FILTER_PARAMETERS))
    assert FilterParams() == node_defaults == FilterParams.from_node_parameters({})
    assert FilterParams().hold_condition and FilterParams().torque_rate_limit == 1000.0
    assert not FilterParams.paper().sampled  # the paper's filter: every compensation off
    node = FilterParams.from_node_parameters({
        "hold_condition": True, "command_delay": 0.002, "rate_limit_condition": True,
        "robot_torque_rate_limit": 800, "contact_frames": ["panda_hand_tcp"],
        "contact_body_regions": ["hand"], "contact_energy_limits": []}).validate()
    assert node.torque_rate_limit == 800.0 and node.hold_condition
    assert node.command_delay == 0.002
    assert [(p.frame, p.region) for p in node.contact_points] == [("panda_hand_tcp", "hand")]
    off = FilterParams.from_node_parameters({"rate_limit_condition": False,
                                             "robot_torque_rate_limit": 800})
    assert off.torque_rate_limit == 0.0


@pytest.mark.parametrize("base", [
    FilterParams(k_max=0.05),  # the node's defaults: hold and rate-limit conditions
    FilterParams.paper(k_max=0.05, solver="osqp"),
    FilterParams(k_max=0.05, solver="osqp"),
], ids=["defaults", "paper_osqp", "defaults_osqp"])
def test_after_warm_up_no_step_builds_a_qp_workspace(arm_model, monkeypatch, base):
    """EnergyFilter.warm_up builds every OSQP workspace the filter's steps ask for (two
    contact points, the rate limit's tangent plane, the paper's QP) and solves one
    epigraph problem (Clarabel's first): states that push energy in, with and without
    binding rows, take OSQP's path and build none."""
    from kecbf_ros.core import boxed
    from kecbf_ros.core import qp as qp_module
    from kecbf_ros.core.contact_energy import contact_points

    solves = []
    solve = qp_module.OsqpEnergyQP.solve
    monkeypatch.setattr(qp_module.OsqpEnergyQP, "solve",
                        lambda self, *a, **k: solves.append(1) or solve(self, *a, **k))
    params = base.with_changes(
        contact_points=contact_points(["panda_hand_tcp", "panda_link4"], [0.05, 0.05]))
    epigraphs = []
    epigraph = boxed._epigraph
    monkeypatch.setattr(boxed, "_epigraph",
                        lambda *a, **k: epigraphs.append(1) or epigraph(*a, **k))
    boxed.warm_up_epigraph.cache_clear()  # as in a fresh process
    core = EnergyFilter(arm_model, params)
    core.warm_up()
    core.warm_up()  # a live change: Clarabel's first solve is done once a process
    assert epigraphs == [1]  # Clarabel's first solve, the braking fallback's with rows
    built = dict(core.qp._projections)
    rng = np.random.default_rng(8)
    for k in range(600):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
        dq = rng.normal(size=7)
        core.step(q, dq, 5.0 * dq + rng.normal(size=7) * (1.0, 30.0)[k % 2], k * 1e-3)
    assert solves, "no step took OSQP's path: the test shows nothing"
    assert core.qp._projections == built


def test_a_filter_that_never_needs_osqp_never_imports_it():
    """osqp (and its scipy.sparse, a tenth of a second of a start) is imported with the
    first QP workspace: a process whose steps never need one does without, warmed up as
    the node is, the node's defaults included on states that push energy in (the rate
    limit's tangent plane in the rate box answered exactly, not by OSQP)."""
    import subprocess
    import sys

    script = (
        "import sys, numpy as np\n"
        "from kecbf_ros.contract import PANDA_HOME\n"
        "from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams\n"
        "from kecbf_ros.core.robot_model import ArmModel\n"
        "rng = np.random.default_rng(5)\n"
        "for params in (FilterParams.paper(), FilterParams(k_max=0.05)):\n"
        "    core = EnergyFilter(ArmModel(), params)\n"
        "    core.warm_up()\n"
        "    for k in range(50):\n"
        "        core.step(np.array(PANDA_HOME), np.full(7, 0.1), np.zeros(7), k * 1e-3)\n"
        "    for k in range(50, 1500):\n"
        "        dq = rng.normal(size=7)\n"
        "        core.step(np.array(PANDA_HOME) + rng.normal(size=7) * 0.1, dq,\n"
        "                  5.0 * dq + rng.normal(size=7), k * 1e-3)\n"
        "print(sorted(m for m in ('osqp', 'scipy') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip().splitlines()[-1] == "[]", out
