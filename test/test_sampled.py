"""The sampled-data energy barrier (kecbf_ros/sampled.py): the hold-interval condition and
the delay predictor, without ROS."""

from collections import deque

import numpy as np
import pytest

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams, solve_energy_cbf
from kecbf_ros.core.impedance import CartesianImpedance, ImpedanceGains, SquareWave
from kecbf_ros.core.sampled import CommandHistory, condition, sampled_state, solve_sampled
from kecbf_ros.errors import InvalidParameter

NO_LIMITER = (0.0,) * 7


def random_state(rng):
    return np.array(PANDA_HOME) + rng.normal(size=7) * 0.3, rng.normal(size=7) * 0.5


def test_hold_energy_is_the_second_order_energy_change(arm_model):
    """Delta K over one held period from the exact dynamics (fine integration) against
    dt c^T w + dt^2/2 w^T D^-1 w: the error is third order, far below the second-order
    term the paper's condition leaves out."""
    rng = np.random.default_rng(3)
    dt = 1e-3
    for _ in range(10):
        q, dq = random_state(rng)
        w = rng.normal(size=7) * 5.0
        st = sampled_state(arm_model, q, dq)
        qi, dqi = q.copy(), dq.copy()
        for _ in range(100):  # 10 us substeps
            ddq = arm_model.forward_dynamics(qi, dqi, w, gravity=False)
            dqi = dqi + 1e-5 * ddq
            qi = qi + 1e-5 * dqi
        exact = arm_model.kinetic_energy(qi, dqi) - st.kinetic_energy
        c = dq - 0.5 * dt * st.inverse_mass @ st.coriolis
        second = dt * c @ w + 0.5 * dt**2 * w @ st.inverse_mass @ w
        first = dt * dq @ w
        assert abs(exact - second) < 0.05 * abs(exact - first) + 1e-9


def test_without_hold_and_delay_the_solution_is_the_papers(arm_model):
    rng = np.random.default_rng(4)
    params = FilterParams.paper(gamma=10.0, k_max=0.2, velocity_rate_limit=NO_LIMITER)
    for _ in range(50):
        q, dq = random_state(rng)
        u_nom = 5.0 * dq + rng.normal(size=7)
        paper = solve_energy_cbf(dq, arm_model.mass_matrix(q), u_nom, params)
        ours = solve_sampled(sampled_state(arm_model, q, dq), u_nom, 10.0, 0.2, hold=0.0)
        np.testing.assert_allclose(ours.torque, paper.torque, rtol=1e-10, atol=1e-10)


def test_the_filter_with_every_compensation_off_is_the_papers_bit_for_bit(arm_model):
    rng = np.random.default_rng(5)
    params = FilterParams.paper(gamma=10.0, k_max=0.2, velocity_rate_limit=NO_LIMITER,
                          hold_condition=False, command_delay=0.0)
    core = EnergyFilter(arm_model, params)
    for k in range(50):
        q, dq = random_state(rng)
        u_nom = 5.0 * dq + rng.normal(size=7)
        paper = solve_energy_cbf(dq, arm_model.mass_matrix(q), u_nom, params)
        np.testing.assert_array_equal(core.step(q, dq, u_nom, k * 1e-3).torque, paper.torque)


@pytest.mark.parametrize("hold", [0.0, 1e-3])
def test_sampled_solution_is_the_least_correction_that_meets_the_condition(arm_model, hold):
    """Finite, G <= 0 when active, only takes energy out (safety power <= 0), and no
    feasible torque nearer to u_nom (checked against random feasible points)."""
    rng = np.random.default_rng(6)
    for _ in range(200):
        q, dq = random_state(rng)
        u_nom = rng.normal(size=7) * 20.0
        st = sampled_state(arm_model, q, dq)
        k_max = rng.uniform(0.0, 0.5)
        sol = solve_sampled(st, u_nom, 10.0, k_max, hold)
        assert np.all(np.isfinite(sol.torque))
        assert sol.safety_power <= 1e-9
        if sol.status == "inactive":
            np.testing.assert_array_equal(sol.torque, u_nom)
        if sol.status != "active":
            continue
        assert abs(sol.condition) <= 1e-6 * max(1.0, abs(sol.condition_nominal))
        G = condition(st, 10.0, k_max, hold)
        distance = np.linalg.norm(sol.torque - u_nom)
        for _ in range(20):
            other = sol.torque + rng.normal(size=7) * 0.3 * distance
            if G(other) <= 0.0:
                assert np.linalg.norm(other - u_nom) >= distance - 1e-9


@pytest.mark.parametrize("code", ["c", "python"])
def test_where_the_nominal_meets_the_condition_it_is_the_command_bit_for_bit(arm_model,
                                                                           monkeypatch, code):
    """With an external torque (or gravity) shifting w = u + shift, an inactive step's
    command is u_nom itself, not (u_nom + shift) - shift, which rounding moves by up to
    1e-14 Nm (6 of 300 of test_gate's random aware runs did before this test)."""
    from kecbf_ros.core import compiled

    if code == "python":
        monkeypatch.setattr(compiled, "loops", None)
    rng = np.random.default_rng(21)
    state = sampled_state(arm_model, np.array(PANDA_HOME), np.full(7, 0.1))
    moved = inactive = 0
    for _ in range(300):
        u_nom = rng.normal(size=7) * 3.0
        shift = rng.normal(size=7) * 5.0
        sol = solve_sampled(state, u_nom, 10.0, 50.0, 1e-3, tau_ext=shift)
        if sol.status == "inactive":
            inactive += 1
            assert sol.torque is not u_nom and np.array_equal(sol.torque, u_nom)
            moved += not np.array_equal((u_nom + shift) - shift, u_nom)
    assert inactive > 250 and moved > 0  # rounding would have shown here


def test_command_history_gives_what_acts_after_the_delay():
    h = CommandHistory()
    for k in range(5):
        h.add(k * 1e-3, np.full(7, float(k)))
    assert h.acting_at(4e-3, 0.0)[0] == 4.0
    assert h.acting_at(4e-3, 2e-3)[0] == 2.0  # the command of t - d
    assert h.acting_at(0.5e-3, 2e-3) is None  # before the first command acts
    h.add(0.0, np.zeros(7))  # time went back: a restart
    assert h.acting_at(4e-3, 2e-3)[0] == 0.0


def test_bad_compensation_parameters_are_refused():
    with pytest.raises(InvalidParameter, match="command_delay.*in \\[0, 1\\]"):
        FilterParams.paper(command_delay=-0.001).validate()
    with pytest.raises(InvalidParameter, match="control_period"):
        FilterParams.paper(control_period=0.0).validate()
    with pytest.raises(InvalidParameter, match="torque_rate_limit.*>= 0 \\[Nm/s\\]"):
        FilterParams.paper(torque_rate_limit=-1.0).validate()


def test_the_applied_torque_estimate_is_what_the_rate_limited_robot_applies():
    """The filter's estimate of the applied torque, from the commands alone, equals the
    ideal plant's applied torque (FCI box and 1000 Nm/s rate limit, no low-pass) command
    for command, also across a missed cycle and a restart of time."""
    from kecbf_ros.core.energy_filter import AppliedTorque
    from sim_bridge.panda_sim import PandaSim, SimConfig

    sim = PandaSim(SimConfig(plant="ideal"))
    limits = np.asarray(FilterParams().torque_limits)
    estimate, rng = AppliedTorque(), np.random.default_rng(4)
    for k in range(200):
        command = rng.normal(size=7) * 40.0 * (k % 50 < 25)  # steps up and down
        estimate.add(sim.time, command, 1000.0, 1e-3, limits)
        sim.step(command)
        assert np.allclose(estimate.torque, sim.applied_torque, atol=1e-12), k
    lower, upper = estimate.box(1000.0, 1e-3, limits, stamp=sim.time + 2e-3)  # 2 cycles late
    assert np.allclose(upper - estimate.torque, np.minimum(3.0, limits - estimate.torque))
    estimate.add(0.0, np.full(7, 5.0), 1000.0, 1e-3, limits)  # time went back: from zero
    assert np.allclose(estimate.torque, 1.0)



def test_the_box_asked_twice_a_step_is_computed_once_and_never_stale():
    """The condition and then add() ask for the box of one stamp: the second answer is the
    first (read-only arrays), and any other stamp, rate, limit or a new command gives the
    box a fresh estimate computes."""
    from kecbf_ros.core.energy_filter import AppliedTorque

    limits = FilterParams().torque_limit_array
    assert not limits.flags.writeable and limits.tolist() == list(FilterParams().torque_limits)
    estimate, rng = AppliedTorque(), np.random.default_rng(9)
    for k in range(50):
        stamp = k * 1e-3 + (2e-3 if k % 7 == 0 else 0.0)  # now and then a missed cycle
        box = estimate.box(1000.0, 1e-3, limits, stamp)
        assert estimate.box(1000.0, 1e-3, limits, stamp) is box
        assert not box[0].flags.writeable and not box[1].flags.writeable
        fresh = AppliedTorque()
        fresh.torque, fresh._stamp = estimate.torque, estimate._stamp
        for asked in ((1000.0, 1e-3, limits, stamp), (500.0, 1e-3, limits, stamp),
                      (1000.0, 1e-3, limits, stamp + 1e-3), (1000.0, 1e-3, limits / 2, stamp)):
            expected = AppliedTorque.box(fresh, *asked)
            fresh._box = None
            got = estimate.box(*asked)
            assert got[0].tobytes() == expected[0].tobytes(), (k, asked[:2])
            assert got[1].tobytes() == expected[1].tobytes(), (k, asked[:2])
        estimate.add(stamp, rng.normal(size=7) * 30.0, 1000.0, 1e-3, limits)

def test_with_the_rate_limit_modelled_a_true_step_at_high_gamma_holds_k_max():
    """The sweep's one case over K_max + 3 %: the ideal plant, a true setpoint step, K_max
    0.3 J, gamma 50; the FCI's rate limit delays the braking torque (8 % over). With
    torque_rate_limit = the robot's, the braking starts early enough (docs/method.md) with a
    cautious reserve: beta 0.02 holds it, the default 0.1 is about 4 % over."""
    base = dict(gamma=50.0, k_max=0.3, velocity_rate_limit=NO_LIMITER, hold_condition=True)
    assert step_peak("ideal", 0, FilterParams.paper(**base), alpha=1.0, steps=3500) > 0.3 * 1.05
    modelled = FilterParams.paper(**base, torque_rate_limit=1000.0, rate_reserve_fraction=0.02)
    assert step_peak("ideal", 0, modelled, alpha=1.0, steps=3500) <= 0.3 * 1.001
    default = modelled.with_changes(rate_reserve_fraction=0.1)
    assert 0.3 * 1.02 < step_peak("ideal", 0, default, alpha=1.0, steps=3500) < 0.3 * 1.06


def test_the_reserve_at_beta_one_is_what_the_fastest_ramp_adds_with_dq_held():
    """docs/method.md's derivation of beta's range: each joint's torque ramped at r against
    its velocity (dq held) takes a positive power to 0 adding R(u) with beta = 1; a beta
    below 1 counts more (R / beta), a beta above 1 would count less and is refused."""
    from kecbf_ros.core.rate_limit import reserve_of

    rng, rate, dt = np.random.default_rng(5), 1000.0, 1e-6
    for _ in range(5):
        dq, start = rng.normal(size=7), rng.normal(size=7) * 20.0
        start = start if dq @ start > 0.0 else -start
        speed, u, added = float(np.abs(dq).sum()), start.copy(), 0.0
        while (power := float(dq @ u)) > 0.0:  # it falls at r ||dq||_1 on that ramp
            added += power * dt
            u -= rate * dt * np.sign(dq)
        assert added == pytest.approx(reserve_of(dq, start, rate * speed), rel=1e-3)
        assert reserve_of(dq, start, 0.1 * rate * speed) == \
            pytest.approx(reserve_of(dq, start, rate * speed) / 0.1)
    with pytest.raises(InvalidParameter, match="rate_reserve_fraction"):
        FilterParams(rate_reserve_fraction=1.5).validate()


def test_the_rate_limit_condition_costs_no_speed_where_nothing_needs_it():
    """Ideal plant, the default setpoint filter, K_max 1 J, gamma 10: the reserve never
    binds, the peak is the plain hold condition's (a reserve per joint held it at 0.76 J)."""
    base = dict(gamma=10.0, k_max=1.0, velocity_rate_limit=NO_LIMITER, hold_condition=True)
    plain = step_peak("ideal", 0, FilterParams.paper(**base), steps=1500)
    limited = step_peak("ideal", 0, FilterParams.paper(**base, torque_rate_limit=1000.0),
                        steps=1500)
    assert plain > 0.99
    assert limited == pytest.approx(plain, rel=1e-3)


def test_the_rate_limited_command_stays_within_what_the_robot_can_apply(arm_model):
    """Random states and nominal torques after a random applied torque: the command is
    finite, in the torque box, and meets the rate-limit condition at the torque the robot
    applies of it (its clip into the rate box, 1 Nm of the torque applied before) unless it
    is flagged infeasible, and then it lies in the rate box."""
    rng = np.random.default_rng(8)
    limits = np.asarray(FilterParams().torque_limits)
    params = FilterParams.paper(gamma=50.0, k_max=0.2, hold_condition=True,
                                torque_rate_limit=1000.0,
                                velocity_rate_limit=NO_LIMITER)
    boxed = 0
    for _ in range(100):
        q, dq = random_state(rng)
        core = EnergyFilter(arm_model, params)
        previous = np.clip(rng.normal(size=7) * 10.0, -limits, limits)
        core.applied.add(0.0, previous, 1e9, 1e-3, limits)  # the robot applies this now
        result = core.step(q, dq, rng.normal(size=7) * 30.0, 1e-3)
        u = result.torque
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= limits)
        assert result.condition_value <= 1e-6 or result.status == "infeasible"
        inside = np.all(u >= np.maximum(previous - 1.0, -limits) - 1e-9) and \
            np.all(u <= np.minimum(previous + 1.0, limits) + 1e-9)
        if result.status == "infeasible":  # the most braking torque of the rate box
            assert inside
        boxed += bool(inside)
    assert boxed > 30


def test_the_projection_onto_a_quadric_meets_the_optimality_conditions():
    """project_onto_quadric on random convex quadrics: on the boundary, and the correction
    x - x_nom points against the constraint's gradient (KKT, lambda >= 0), which for a
    convex problem is the minimiser."""
    from kecbf_ros.core.qp import project_onto_quadric

    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(300):
        M = rng.normal(size=(7, 7))
        P = M @ M.T + 0.1 * np.eye(7)
        c, x_nom, offset = rng.normal(size=7), rng.normal(size=7) * 5.0, rng.uniform(0, 2)

        def q(x, P=P, c=c, offset=offset):
            return 0.5 * float(x @ P @ x) + float(c @ x) - offset

        g0 = q(x_nom)
        if g0 <= 0.0:
            continue
        x, met = project_onto_quadric(x_nom, P, c, offset, g0)
        assert met  # P > 0 and offset > 0: x = argmin q meets it
        assert abs(q(x)) <= 1e-8 * max(1.0, g0)
        correction, gradient = x - x_nom, P @ x + c
        cosine = float(correction @ gradient) / (np.linalg.norm(correction)
                                                 * np.linalg.norm(gradient))
        assert cosine <= -1.0 + 1e-9
        checked += 1
    assert checked > 100


def test_the_rate_limit_conditions_closed_form_is_never_further_than_osqps(arm_model):
    """On a smooth motion (the rate box rarely binds) the rate-limit condition's minimiser
    in closed form replaces OSQP: each answer meets the condition in the rate box and is no
    further from the nominal than OSQP's answer to the same problem (OSQP works on tangent
    planes, to a tolerance)."""
    import kecbf_ros.core.rate_limit as rl
    from kecbf_ros.core.qp import QpSolver
    from kecbf_ros.core.stacking import solve_on_tangent_planes

    params = FilterParams.paper(k_max=1.0, hold_condition=True, torque_rate_limit=1000.0,
                                velocity_rate_limit=NO_LIMITER)
    core = EnergyFilter(arm_model, params)
    compared, original = [], rl._rate_closed_form

    def both(*args):
        answer = original(*args)
        if answer is not None:
            compared.append((answer, args))
        return answer

    def osqp_answer(args):
        """OSQP's answer to the same problem: what solve_rate_limited asks the tangent
        planes."""
        rc, u_nom, lower, upper = args
        start = np.clip(u_nom, lower, upper)
        return solve_on_tangent_planes([], rc, u_nom, start, upper, rc.dq, QpSolver(7),
                                       lower, closed_form=False).torque

    rl._rate_closed_form = both
    try:
        for k in range(1500):
            q = np.array(PANDA_HOME) + 0.1 * np.sin(k * 1e-3)
            dq = np.full(7, 0.5) * np.cos(k * 1e-3)
            core.step(q, dq, 5.0 * dq, k * 1e-3)
    finally:
        rl._rate_closed_form = original
    assert len(compared) > 100
    for answer, args in compared[::10]:
        rc, u_nom, lower, upper = args
        assert rc.value(answer) <= 1e-6
        assert np.all(answer <= upper + 1e-6) and np.all(answer >= lower - 1e-6)
        other = osqp_answer(args)
        if other is not None:
            assert np.sum((answer - u_nom) ** 2) <= np.sum((other - u_nom) ** 2) + 1e-9


def step_peak(plant: str, delay_steps: int, params: FilterParams, alpha=0.005, steps=2500,
              safety_powers: list | None = None):
    """Peak links' energy [J] of the step scenario: sim core + impedance law + filter core,
    the command of the state of step k applied from step k + delay_steps; each step's
    safety power [W] is appended to ``safety_powers`` when given."""
    from kecbf_ros.core.impedance import SetpointFilter
    from kecbf_ros.core.robot_model import ArmModel
    from sim_bridge.panda_sim import PandaSim, SimConfig

    sim = PandaSim(SimConfig(plant=plant))
    model = ArmModel()
    controller = CartesianImpedance(model, ImpedanceGains(), np.array(PANDA_HOME))
    wave, setpoint = SquareWave("y", 0.4, 6.0, 0.5), SetpointFilter(alpha)
    core = EnergyFilter(model, params)
    pipe = deque([None] * delay_steps)
    peak = 0.0
    for _ in range(steps):
        q, dq, t = sim.q, sim.dq, sim.time
        if not setpoint.started:
            setpoint.reset(t, *model.ee_pose(q))
        position, rotation = setpoint.update(t, controller.home_position + wave.offset(t),
                                             controller.home_rotation)
        result = core.step(q, dq, controller.torque(q, dq, position, rotation), t)
        if safety_powers is not None:
            safety_powers.append(result.safety_power)
        pipe.append(result.torque)
        sim.step(pipe.popleft())
        peak = max(peak, sim.kinetic_energy())
    return peak


@pytest.mark.parametrize("delay_steps", [1, 2, 5])
def test_a_compensated_delay_keeps_k_max_on_the_ideal_plant(delay_steps):
    """Without compensation 1 ms of delay already breaks the limit on the rotor-free arm;
    with command_delay = the delay the predictor keeps it, with the rate-limit condition
    (the node's default) too (docs/method.md has the table)."""
    base = dict(gamma=10.0, k_max=1.0, velocity_rate_limit=NO_LIMITER)
    compensated = FilterParams.paper(**base, command_delay=delay_steps * 1e-3, hold_condition=True)
    assert step_peak("ideal", delay_steps, compensated) <= 1.05
    defaults, powers = compensated.with_changes(torque_rate_limit=1000.0), []
    assert step_peak("ideal", delay_steps, defaults, safety_powers=powers) <= 1.05
    assert max(powers) <= 1e-9  # it only brakes
    if delay_steps == 2:
        assert step_peak("ideal", delay_steps, FilterParams.paper(**base)) > 1.5


def test_the_hold_condition_holds_where_the_papers_overshoots():
    """Ideal plant, a true setpoint step, K_max 0.3 J, gamma 5: the continuous-time
    condition overshoots by more than 10 %, the hold-interval one stays within 3 %."""
    base = dict(gamma=5.0, k_max=0.3, velocity_rate_limit=NO_LIMITER)
    assert step_peak("ideal", 0, FilterParams.paper(**base), alpha=1.0) > 0.33
    held = FilterParams.paper(**base, hold_condition=True)
    assert step_peak("ideal", 0, held, alpha=1.0) <= 0.309


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning",
                            "ignore:invalid value:RuntimeWarning")
def test_an_absurd_state_gives_a_finite_zero_torque_not_an_exception(arm_model):
    """Finite but absurd velocities overflow the Coriolis terms and the prediction (a
    non-finite D(q) at the predicted state): zero torque, flagged, never an exception."""
    for params in (FilterParams.paper(hold_condition=True),
                   FilterParams.paper(hold_condition=True, command_delay=0.002)):
        core = EnergyFilter(arm_model, params)
        result = core.step(np.array(PANDA_HOME), np.full(7, 1e200), np.ones(7), 0.0)
        assert np.all(np.isfinite(result.torque))
        assert result.status == "solver_failed" and np.all(result.torque == 0.0)
