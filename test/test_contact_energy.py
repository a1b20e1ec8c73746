"""Contact-energy barriers: the ISO/TS 15066 table, the effective-mass energy and its
analytic derivative (against a numerical one), the rows in the filter, and the 40 cm step
in a closed loop without ROS (the stack's run is in test_stack)."""

import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core import compiled
from kecbf_ros.core.contact_energy import (
    ISO_TS_15066_REGIONS,
    ContactPoint,
    contact_points,
    contact_row,
    point_energy,
    project_onto_row,
)
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
from kecbf_ros.core.qp import project_onto_rows
from kecbf_ros.errors import InvalidInput, InvalidParameter

TCP = "panda_hand_tcp"
ELBOW = "panda_link4"


def test_the_iso_table_follows_e_equals_f_squared_over_2k():
    assert len(ISO_TS_15066_REGIONS) == 12
    for region in ISO_TS_15066_REGIONS.values():
        from_force = region.force ** 2 / (2 * region.spring)
        assert region.energy == pytest.approx(from_force, rel=0.10), region.name
    cited = {"hand": 0.49, "lower_arm": 1.3, "upper_arm": 1.5, "chest": 1.6}
    assert {name: ISO_TS_15066_REGIONS[name].energy for name in cited} == cited
    assert not ISO_TS_15066_REGIONS["face"].transient_permitted
    assert not ISO_TS_15066_REGIONS["skull_forehead"].transient_permitted


def _state(seed):
    rng = np.random.default_rng(seed)
    q = np.array(PANDA_HOME) + rng.normal(0, 0.3, 7)
    return q, rng.normal(0, 0.8, 7), rng.normal(0, 5, 7)


def _terms(model, q, dq, frame):
    (p, J, dJ), = model.point_kinematics(q, dq, [model.frame_id(frame)])[0]
    _, C = model.point_kinematics(q, dq, [model.frame_id(frame)])
    return p, J, dJ, C, np.linalg.inv(model.mass_matrix(q))


@pytest.mark.parametrize("seed", range(20))
def test_contact_energy_never_exceeds_the_kinetic_energy(arm_model, seed):
    """Cauchy-Schwarz in the mass metric: E_u <= K for every point and direction."""
    q, dq, _ = _state(seed)
    K = arm_model.kinetic_energy(q, dq)
    rng = np.random.default_rng(100 + seed)
    for frame in (TCP, ELBOW, "panda_link6"):
        _, J, _, _, Mi = _terms(arm_model, q, dq, frame)
        assert point_energy(J, Mi, dq) <= K * (1 + 1e-12)
        u = rng.normal(size=3)
        assert point_energy(J, Mi, dq, u / np.linalg.norm(u)) <= K * (1 + 1e-12)
        assert point_energy(J, Mi, dq, human_mass=0.6) < point_energy(J, Mi, dq)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("aim, human_mass", [(False, None), (False, 0.6), (True, None),
                                             (True, 2.0)])
def test_the_analytic_energy_rate_matches_a_numerical_one(arm_model, seed, aim, human_mass):
    """dE/dt = r^T u - b + gamma (E_max - E) along the dynamics, against a central
    difference of E along D ddq + C dq = u (no finite differences in the code)."""
    q, dq, u = _state(seed)
    p, J, dJ, C, Mi = _terms(arm_model, q, dq, TCP)
    human = p + np.array([0.3, 0.4, -0.2]) if aim else None
    if aim and (human - p) @ (J @ dq) <= 0:
        human = p - np.array([0.3, 0.4, -0.2])  # make the point approach the person
    point = ContactPoint(TCP, 1.0, human_mass)
    row = contact_row(point, J, dJ, p, Mi, C, dq, 0.0, -(C @ dq), human)
    assert row.live

    def energy(q_, dq_):
        p_, J_, _, _, Mi_ = _terms(arm_model, q_, dq_, TCP)
        d = None if human is None else (human - p_) / np.linalg.norm(human - p_)
        return point_energy(J_, Mi_, dq_, d, human_mass)

    assert row.energy == pytest.approx(energy(q, dq), rel=1e-12)
    ddq = arm_model.forward_dynamics(q, dq, u, gravity=False)
    h = 1e-6
    numerical = (energy(q + h * dq + 0.5 * h * h * ddq, dq + h * ddq)
                 - energy(q - h * dq + 0.5 * h * h * ddq, dq - h * ddq)) / (2 * h)
    assert float(row.r @ u) - row.b == pytest.approx(numerical, rel=1e-5, abs=1e-7)


def _reference_row(*args, **kwargs):
    """contact_row by its numpy reference (the compiled loops switched off)."""
    loops = compiled.loops
    compiled.loops = None
    try:
        return contact_row(*args, **kwargs)
    finally:
        compiled.loops = loops


def test_the_compiled_row_is_the_numpy_reference_within_rounding(arm_model):
    """_loops.contact_row against the numpy on random states, points and people: the same
    rows live and void, the same energy, r and b within rounding of their size; with the
    human's mass, the friction bound, a person behind the point (void), and one at the
    point (the motion's direction, as the reference falls back to)."""
    assert compiled.which() == "c"
    rng = np.random.default_rng(21)
    lives = []
    for k in range(300):
        q, dq, _ = _state(1000 + k)
        dq = dq * (1e-10 if k % 50 == 7 else 1.0)  # now and then a still point: void
        frame = (TCP, ELBOW, "panda_link6")[k % 3]
        p, J, dJ, C, Mi = _terms(arm_model, q, dq, frame)
        drift = rng.normal(size=7) * 5.0 - C @ dq
        human = (None, p + rng.normal(size=3) * 0.4, p.copy())[k % 3]
        point = ContactPoint(frame, rng.uniform(0.0, 0.5), (None, 0.6, 2.0)[k % 3 - 1])
        uncertainty = None if k % 4 == 0 else rng.uniform(0.0, 2.0, 7)
        args = (point, J, dJ, p, Mi, C, dq, rng.uniform(0.0, 50.0), drift, human, uncertainty)
        row, ref = contact_row(*args), _reference_row(*args)
        assert row.live == ref.live, k
        lives.append(row.live)
        if not ref.live:
            assert (row.energy, row.b, row.r.tolist()) == (0.0, np.inf, [0.0] * 7), k
            continue
        assert row.energy == pytest.approx(ref.energy, rel=1e-12), k
        scale = np.abs(ref.r).max()
        np.testing.assert_allclose(row.r, ref.r, rtol=0, atol=1e-12 * scale)
        assert row.b == pytest.approx(ref.b, rel=1e-11, abs=1e-11 * (1.0 + scale)), k
    assert 150 < sum(lives) < 300, sum(lives)  # both kinds were compared


def test_the_compiled_row_refuses_a_bad_buffer_by_name():
    with pytest.raises(TypeError, match="mass_inv must be 49"):
        compiled.loops.contact_row(*(np.zeros(21),) * 2, np.zeros(3), np.zeros(48),
                                   np.zeros(49), np.zeros(7), np.zeros(7), None, None,
                                   np.zeros(7), 1.0, 1.0, 0.0, 1e-9)


def test_receding_from_the_person_carries_no_energy(arm_model):
    q, dq, _ = _state(3)
    p, J, dJ, C, Mi = _terms(arm_model, q, dq, TCP)
    behind = p - 0.5 * (J @ dq) / np.linalg.norm(J @ dq)
    row = contact_row(ContactPoint(TCP, 1.0), J, dJ, p, Mi, C, dq, 10.0, -(C @ dq), behind)
    assert not row.live and row.energy == 0.0 and row.holds(np.full(7, 1e3))


def test_one_row_has_a_closed_form(arm_model):
    q, dq, u = _state(4)
    p, J, dJ, C, Mi = _terms(arm_model, q, dq, TCP)
    row = contact_row(ContactPoint(TCP, 1e-3), J, dJ, p, Mi, C, dq, 10.0, -(C @ dq))
    assert not row.holds(u)
    fixed = project_onto_row(u, row)
    assert float(row.r @ fixed) == pytest.approx(row.b, abs=1e-9)
    # least norm: the change is along r
    change = fixed - u
    assert np.linalg.norm(change - row.r * (change @ row.r) / (row.r @ row.r)) < 1e-9



def _osqp_projection(u_nom, R, b):
    """The least change of u_nom meeting R u <= b by OSQP's public interface, polished."""
    import osqp
    import scipy.sparse as sp

    solver = osqp.OSQP()
    solver.setup(P=sp.csc_matrix(np.eye(len(u_nom))), q=-u_nom, A=sp.csc_matrix(R),
                 l=np.full(len(b), -np.inf), u=b, eps_abs=1e-10, eps_rel=1e-10,
                 polishing=True, max_iter=100000, verbose=False)
    result = solver.solve(raise_error=True)
    assert result.info.status == "solved"
    return result.x


@pytest.mark.parametrize("rows", [1, 2, 3])
def test_several_rows_have_a_closed_form_where_the_box_does_not_bind(rows):
    """The least change meeting 1-3 rows, exact: OSQP's answer, and the KKT conditions
    (every row met, multipliers >= 0 on the rows at equality and the change along them)."""
    rng = np.random.default_rng(rows)
    active_sizes = set()
    for _ in range(300):
        R = rng.normal(size=(rows, 7))
        u_nom = rng.normal(size=7) * 5.0
        b = R @ u_nom - rng.normal(size=rows) * 3.0  # some rows violated, some not
        u = project_onto_rows(u_nom, R, b)
        np.testing.assert_allclose(u, _osqp_projection(u_nom, R, b), atol=1e-6)
        assert np.all(R @ u <= b + 1e-9)
        at_equality = np.abs(R @ u - b) <= 1e-9
        active_sizes.add(int(at_equality.sum()))
        if at_equality.any():
            lam, *_ = np.linalg.lstsq(R[at_equality].T, u_nom - u, rcond=None)
            np.testing.assert_allclose(R[at_equality].T @ lam, u_nom - u, atol=1e-9)
            assert np.all(lam >= -1e-9)
        else:
            np.testing.assert_array_equal(u, u_nom)
    assert active_sizes == set(range(rows + 1))  # every kind of answer was met


def test_the_rows_closed_form_with_dependent_or_contradicting_rows():
    rng = np.random.default_rng(7)
    r, u_nom = rng.normal(size=7), rng.normal(size=7)
    twice = np.array([r, 2.0 * r, rng.normal(size=7)])  # the first two are one row
    b = twice @ u_nom - np.array([1.0, 2.0, -5.0])
    np.testing.assert_allclose(project_onto_rows(u_nom, twice, b),
                               _osqp_projection(u_nom, twice, b), atol=1e-6)
    # r u <= -1 and -r u <= -1 cannot both hold: no answer (the filter then asks OSQP)
    assert project_onto_rows(u_nom, np.array([r, -r]), np.array([-1.0, -1.0])) is None
    with pytest.raises(ValueError, match="1-3 rows; got 4"):
        project_onto_rows(u_nom, np.ones((4, 7)), np.zeros(4))


def test_the_compiled_rows_projection_is_the_python_references():
    """_loops.rows_projection against project_onto_rows' Python: the same answer or the
    same None on 1-3 random rows, dependent and contradicting ones among them, within
    rounding of the nominal's size."""
    rng = np.random.default_rng(17)
    kinds = {"nominal": 0, "projected": 0, "none": 0}
    loops = compiled.loops
    for k in range(600):
        m = 1 + k % 3
        R = rng.normal(size=(m, 7))
        if k % 5 == 0 and m > 1:  # a dependent or an opposite row
            R[1] = R[0] * rng.choice([2.0, -1.0])
        u_nom = rng.normal(size=7) * 5.0
        b = R @ u_nom - rng.normal(size=m) * 3.0
        u = project_onto_rows(u_nom, R, b)
        compiled.loops = None
        try:
            ref = project_onto_rows(u_nom, R, b)
        finally:
            compiled.loops = loops
        assert (u is None) == (ref is None), k
        if ref is None:
            kinds["none"] += 1
            continue
        kinds["nominal" if np.array_equal(ref, u_nom) else "projected"] += 1
        np.testing.assert_allclose(u, ref, rtol=0, atol=1e-11 * (1.0 + np.abs(u_nom).max()))
    assert min(kinds.values()) >= 10, kinds


def test_the_stacked_rows_answer_in_closed_form_as_osqp_does(arm_model):
    """The filter's stacked problem (total condition's tangent + two binding contact rows):
    the closed form answers where the box does not bind, with OSQP's answer; a box that
    binds goes to OSQP."""
    from kecbf_ros.core.qp import QpSolver
    from kecbf_ros.core.sampled import condition, sampled_state, solve_sampled
    from kecbf_ros.core.stacking import solve_on_tangent_planes

    base = FilterParams.paper(solver="osqp", hold_condition=True,
                              contact_points=contact_points([TCP, ELBOW], [1.0, 1.0]))
    core = EnergyFilter(arm_model, base)
    qp = QpSolver(7)
    limits = np.asarray(base.torque_limits)
    compared = 0
    for seed in range(60):
        q, dq, _ = _state(seed)
        dq *= 0.5
        u_nom = 5.0 * dq
        state = sampled_state(arm_model, q, dq)
        energies = [r.energy for r in core.contact_rows(q, dq, base, state.inverse_mass)]
        if min(energies) <= 0.0:
            continue
        params = base.with_changes(k_max=0.9 * state.kinetic_energy, contact_points=tuple(
            ContactPoint(p.frame, 0.8 * e)
            for p, e in zip(base.contact_points, energies, strict=True)))
        total = condition(state, params.gamma, params.k_max,
                          params.control_period).on_command(np.zeros(7))
        rows = core.contact_rows(q, dq, params, state.inverse_mass)
        first = solve_sampled(state, u_nom, params.gamma, params.k_max,
                              params.control_period).torque
        answers = []
        for closed_form in (True, False):
            u, status, solver = solve_on_tangent_planes(rows, total, u_nom, first, limits,
                                                        state.mass @ dq, qp,
                                                        closed_form=closed_form)
            answers.append(u)
            assert status == "active" and total.value(u) <= 1e-6
            assert all(r.holds(u) for r in rows)
            assert solver == ("closed_form" if closed_form else "osqp")
        np.testing.assert_allclose(answers[0], answers[1], atol=1e-4)  # OSQP's eps 1e-4
        compared += 1
        tight = np.abs(answers[0]) * 0.5 + 1e-3  # a box that cuts the closed form's answer
        answer = solve_on_tangent_planes(rows, total, u_nom, first, tight, state.mass @ dq, qp)
        assert answer.solver == "osqp"
    assert compared >= 20


@pytest.mark.parametrize("kwargs, message", [
    (dict(frames=[TCP], limits=[0.5], regions=["hand"]), "exactly one of"),
    (dict(frames=[TCP]), "exactly one of"),
    (dict(frames=[TCP, ELBOW], limits=[0.5]), "2 values, one per contact_frames"),
    (dict(frames=[TCP], regions=["elbow"]), "'elbow' is not one"),
    (dict(frames=[TCP], regions=["face"]), "'face' is not one"),
    (dict(frames=[TCP], limits=[-1.0]), ">= 0 [J]"),
    (dict(frames=[TCP], limits=[float("nan")]), ">= 0 [J]"),
    (dict(frames=[TCP, TCP], limits=[1.0, 1.0]), "distinct frames"),
    (dict(frames=[TCP], limits=[1.0], reduced_mass=True), "comes with a body region"),
    (dict(frames=[], limits=[1.0]), "one frame per contact limit"),
])
def test_bad_contact_settings_are_refused_with_the_reason(kwargs, message):
    with pytest.raises(InvalidParameter) as err:
        contact_points(**kwargs)
    assert message in str(err.value)


def test_regions_give_their_limits_and_human_masses():
    points = contact_points([TCP, ELBOW], regions=["hand", "upper_arm"], reduced_mass=True)
    assert [(p.limit, p.human_mass, p.region) for p in points] == [
        (0.49, 0.6, "hand"), (1.5, 3.0, "upper_arm")]


def test_an_unknown_frame_is_refused_and_the_running_configuration_stays(arm_model):
    core = EnergyFilter(arm_model, FilterParams.paper(contact_points=contact_points([TCP], [0.5])))
    with pytest.raises(InvalidParameter, match="contact_frames.*known:"):
        core.set_params(FilterParams.paper(contact_points=contact_points(["panda_nose"], [0.5])))
    assert core.params.contact_points[0].frame == TCP
    with pytest.raises(InvalidParameter, match="contact_frames"):
        EnergyFilter(arm_model, FilterParams.paper(contact_points=contact_points(["x"], [0.5])))


def test_a_non_finite_human_point_is_refused(arm_model):
    core = EnergyFilter(arm_model, FilterParams.paper(contact_points=contact_points([TCP], [0.5])))
    q, dq, u = _state(1)
    with pytest.raises(InvalidInput, match="human_point"):
        core.step(q, dq, u, 0.0, human_point=np.array([0.0, np.nan, 1.0]))


@pytest.mark.parametrize("solver, hold", [("closed_form", False), ("closed_form", True),
                                          ("osqp", True)])
def test_every_row_holds_at_the_filtered_torque(arm_model, solver, hold):
    """Total + two contact rows + the box: the torque is in the box and meets every row, or
    it is the gate's most braking box torque (the smallest largest violation), flagged."""
    params = FilterParams.paper(k_max=0.6, solver=solver, hold_condition=hold,
                          velocity_rate_limit=(0.0,) * 7,
                          contact_points=contact_points([TCP, ELBOW], [0.05, 0.02]))
    core = EnergyFilter(arm_model, params)
    statuses = set()
    for seed in range(30):
        q, dq, u = _state(seed)
        dq *= 0.3
        result = core.step(q, dq, 20 * u, float(seed))
        statuses.add(result.status)
        limits = np.array(params.torque_limits)
        assert np.all(np.abs(result.torque) <= limits)
        rows = core.contact_rows(q, dq, params)
        if result.status == "solver_failed":  # the gate's fallback meets every row
            assert all(row.holds(result.torque, 1e-5) for row in rows), seed
        if result.status in ("infeasible", "solver_failed"):  # (test_gate: its optimality)
            continue
        assert all(row.holds(result.torque, 1e-5) for row in rows), seed
        assert result.psi >= -1e-4  # [W]: OSQP's accuracy on the boxed hold condition
        assert result.safety_power <= 1e-4  # damping only: the rows add no energy either
        assert result.contact_point in (0, 1)
        assert result.contact_energy / result.contact_energy_limit == pytest.approx(max(
            r.energy / r.limit for r in rows))  # limits > 0 here
    assert "active" in statuses


def _step_run(params, human_point=None, steps=2600, plant="ideal"):
    """The 40 cm step of `kecbf run --scenario step` without ROS: the sim's plant, the
    impedance controller with its setpoint filter, the filter. Returns (peak TCP contact
    energy along its motion [J], along the direction to ``human_point`` [J], time from the
    step to 90 % of its travel [s])."""
    from kecbf_ros.core.impedance import (
        CartesianImpedance,
        ImpedanceGains,
        SetpointFilter,
        SquareWave,
    )
    from kecbf_ros.core.robot_model import ArmModel
    from sim_bridge.panda_sim import PandaSim, SimConfig

    model = ArmModel()
    sim = PandaSim(SimConfig(plant=plant))
    controller = CartesianImpedance(model, ImpedanceGains(), np.array(PANDA_HOME))
    wave, setpoint = SquareWave("y", 0.4, 6.0, 0.5), SetpointFilter(0.005)
    core = EnergyFilter(model, params)
    fid = model.frame_id(TCP)
    motion, towards, y, statuses = [], [], [], set()
    for _ in range(steps):
        q, dq, t = sim.q.copy(), sim.dq.copy(), sim.time
        if not setpoint.started:
            setpoint.reset(t, *model.ee_pose(q))
        target = setpoint.update(t, controller.home_position + wave.offset(t),
                                 controller.home_rotation)
        u = controller.torque(q, dq, *target)
        result = core.step(q, dq, u, t, human_point=human_point)
        statuses.add(result.status)
        sim.step(result.torque)
        (p, J, _), = model.point_kinematics(sim.q, sim.dq, [fid])[0]
        Mi = np.linalg.inv(model.mass_matrix(sim.q))
        motion.append(point_energy(J, Mi, sim.dq))
        if human_point is not None:
            d = human_point - p
            towards.append(point_energy(J, Mi, sim.dq, d / np.linalg.norm(d)))
        y.append(p[1])
    travel = np.array(y) - y[0]
    reached = int(np.argmax(travel >= 0.9 * 0.4))
    assert travel[reached] >= 0.9 * 0.4, "the step never reached 90 % of its travel"
    assert not statuses & {"infeasible", "solver_failed"}, statuses  # every row met
    return max(motion), max(towards, default=0.0), reached * 0.001 - 0.5


FRICTIONLESS = (0.0,) * 7


@pytest.mark.parametrize("plant, uncertainty", [("panda", None), ("ideal", FRICTIONLESS)])
def test_the_step_under_a_contact_limit_keeps_it_and_arrives_sooner(arm_model, plant,
                                                                    uncertainty):
    """The hand's limit at the TCP against the same number as a total limit. On the panda
    plant (friction) with the default uncertainty (its Coulomb friction), on the ideal one
    with none."""
    E = ISO_TS_15066_REGIONS["hand"].energy
    extra = {} if uncertainty is None else {"contact_torque_uncertainty": uncertainty}
    off = FilterParams.paper(velocity_rate_limit=(0.0,) * 7, enabled=False)
    unfiltered, _, _ = _step_run(off, plant=plant)
    assert unfiltered > E * 1.05  # the step breaks the limit without the filter
    total, _, t_total = _step_run(FilterParams.paper(k_max=E, velocity_rate_limit=(0.0,) * 7),
                                  plant=plant)
    contact, _, t_contact = _step_run(FilterParams.paper(
        k_max=1000.0, velocity_rate_limit=(0.0,) * 7,
        contact_points=contact_points([TCP], regions=["hand"]), **extra), plant=plant)
    assert total <= E * 1.02 and contact <= E * 1.02
    assert t_contact < 0.7 * t_total  # the total limit brakes for energy no contact has


def test_without_the_friction_bound_friction_breaks_the_contact_limit(arm_model):
    """Why the bound exists: friction only takes energy from K, but it turns the motion,
    and the contact rows' model (D^-1) does not see it: 10 % over on the panda plant."""
    contact, _, _ = _step_run(FilterParams.paper(
        k_max=1000.0, velocity_rate_limit=(0.0,) * 7, contact_torque_uncertainty=FRICTIONLESS,
        contact_points=contact_points([TCP], regions=["hand"])), plant="panda")
    assert contact > ISO_TS_15066_REGIONS["hand"].energy * 1.05


@pytest.mark.parametrize("person", [(0.307, 0.6, 0.59), (0.307, 0.5, 0.3)])
def test_the_rows_aim_at_a_person_when_given_one(arm_model, person):
    """Towards a person ahead of the step. The total row stays on (2 J) as the backstop:
    a row towards a person leaves the motion across that direction free, and without any
    total limit the arm runs into its joint limits (13 J in this step), whose impacts no
    filter without a contact sensor sees."""
    E, person = 0.2, np.array(person)
    off = FilterParams.paper(enabled=False, velocity_rate_limit=(0.0,) * 7)
    _, unfiltered, _ = _step_run(off, human_point=person)
    assert unfiltered > 1.5 * E
    params = FilterParams.paper(k_max=2.0, velocity_rate_limit=(0.0,) * 7,
                          contact_torque_uncertainty=FRICTIONLESS,
                          contact_points=contact_points([TCP], [E]))
    _, towards, _ = _step_run(params, human_point=person)
    assert towards <= E * 1.02
