"""The kinetic-energy safety filter on an arm model: measurements in, FilterResult out.

This module only orchestrates; each piece of math has its own module:

- ``continuous.py``: the paper's filter (its equations in the docstring), used when every
  compensation is off (``FilterParams.paper()``);
- ``sampled.py``: the hold-interval condition and the delay predictor;
- ``rate_limit.py``: the condition for a rate-limited robot, the velocity rate limiter;
- ``contact_energy.py`` and ``stacking.py``: contact-point energy rows on top;
- ``qp.py``: the quadratic programs (closed forms and OSQP) behind one call;
- ``params.py`` / ``result.py``: FilterParams in, FilterResult (with its FilterStatus) out;
- ``default_step.py``: the node's default step, where it is common, in one compiled call
  (the same result to the bit; the modules above answer every other case).

A step: the velocity rate limiter, D(q) (computed when the state comes, ``prepare``);
then the paper's filter, or the hold / delay condition at the state the command will
meet, then the rate-limit condition, then the contact rows on the strongest of those, all
inside the box; then the output gate (gate.py), which every returned torque passes.
"""

import time
from typing import NamedTuple

import numpy as np

from kecbf_ros.core import compiled, default_step
from kecbf_ros.core.boxed import least_change, warm_up_epigraph
from kecbf_ros.core.compiled import all_finite
from kecbf_ros.core.conditions import row as row_condition
from kecbf_ros.core.continuous import (  # noqa: F401 - the core's public names
    ZERO_VELOCITY,
    kinetic_energy,
    solve_energy_cbf,
    solve_with_condition,
)
from kecbf_ros.core.gate import Damping, GateCase, gate, hold_torque
from kecbf_ros.core.params import SOLVERS, FilterParams  # noqa: F401
from kecbf_ros.core.qp import EXACT, OsqpEnergyQP, QpSolver, max_braking_torque  # noqa: F401
from kecbf_ros.core.rate_limit import AppliedTorque, VelocityRateLimiter, solve_rate_limited
from kecbf_ros.core.result import FilterResult, FilterStatus
from kecbf_ros.core.sampled import (
    CommandHistory,
    SampledState,
    condition,
    predict,
    sampled_state,
    solve_sampled,
    torque_shift,
)
from kecbf_ros.core.stacking import rows_at, with_contact_rows
from kecbf_ros.errors import InvalidInput, InvalidParameter

# the model's terms of an absurd state overflow: the candidate is then the gate's fallback
_NUMERICAL_FAILURES = (np.linalg.LinAlgError, ValueError, FloatingPointError)
# boxed.least_change's answers as statuses
_STATUS_OF = {"inside": FilterStatus.INACTIVE, "saturated": FilterStatus.SATURATED,
              "active": FilterStatus.ACTIVE, "infeasible": FilterStatus.INFEASIBLE}


class PreparedState(NamedTuple):
    """What a state alone determines: stamp [s], q [rad], dq [rad/s] as measured, dq after
    the velocity rate limiter, D(q) [kg m^2], g(q) [Nm] (None: compensated by the robot)."""

    stamp: float
    q: np.ndarray
    dq: np.ndarray
    dq_limited: np.ndarray
    mass: np.ndarray
    gravity: np.ndarray | None


class _Imposed(NamedTuple):
    """The state a condition was imposed at, as the contact rows need it."""

    q: np.ndarray
    dq: np.ndarray
    mass: np.ndarray
    inverse_mass: np.ndarray


def _value_applied(condition, box, u: np.ndarray, value: float) -> float:
    """``condition`` [W] at u [Nm] as the robot applies it, clipped into ``box``:
    ``value``, its value at u, where u is inside."""
    return value if box.contains(u) else condition.value_in(box, u)


class Candidate(NamedTuple):
    """A solver's answer before the gate: the result, what the gate checks it against,
    the plain energy condition (the safety power's: the paper's or the hold one, without
    the rate reserve), the state it was imposed at (the contact rows'), and the most
    braking torque where the solver computed it. ``case`` None: a compiled answer that
    passed the gate's check where it was made (default_step.py; the paper's closed form,
    continuous.py), its condition_value the gate's."""

    result: FilterResult
    case: GateCase | None
    plain: object | None
    at: _Imposed | None
    braking: np.ndarray | None = None


def hold_result(dq: np.ndarray, mass: np.ndarray | None, params: FilterParams,
                status: FilterStatus, gravity: np.ndarray | None = None) -> FilterResult:
    """The braking command where no condition can be evaluated (a stale state, a fault):
    ``gate.hold_torque`` (zero, or the gravity torque without the robot's compensation),
    flagged ``status``; the energy where the state allows it (NaN else)."""
    with np.errstate(all="ignore"):
        energy = kinetic_energy(dq, mass) if mass is not None else float("nan")
    torque = hold_torque(params.torque_box,
                         None if params.gravity_compensated else gravity)
    return FilterResult(
        torque=torque, kinetic_energy=energy, k_max=params.k_max,
        h=params.k_max - energy, psi_nominal=float("nan"), safety_power=0.0,
        external_power=0.0, active=True, status=status, solve_time_us=0.0,
        gamma=params.gamma, psi=float("nan"), command_delay=params.command_delay,
        torque_rate_limit=params.torque_rate_limit)



class EnergyFilter:
    """The filter on an arm model (``kecbf_ros.core.robot_model.ArmModel``).

    Keeps between steps: the OSQP workspaces, the velocity rate limiter, the commands sent
    (the predictor's and the applied torque's input) and the newest state's model terms.
    """

    def __init__(self, model, params: FilterParams | None = None):
        if compiled.loops is not None and model.dof > compiled.loops.MAX_JOINTS:
            raise InvalidParameter("joint_names", model.dof, f"at most "
                                   f"{compiled.loops.MAX_JOINTS} joints (the compiled loops')")
        self.model = model
        self.params = (params or FilterParams()).validate(model.dof)
        self._contact_ids = self._frame_ids(self.params)
        self.rate_limiter = VelocityRateLimiter(self.params.velocity_rate_limit)
        self.qp = QpSolver(model.dof)
        self._prepared: PreparedState | None = None
        self._sampled: tuple[tuple, SampledState] | None = None  # (its key, the state)
        self.history = CommandHistory(self._history_length(self.params))
        self.applied = AppliedTorque()  # what the robot applies of it (torque_rate_limit)

    def _frame_ids(self, params: FilterParams) -> tuple[int, ...]:
        """The model's frame index of each contact point (InvalidParameter if unknown)."""
        ids = []
        for point in params.contact_points:
            try:
                ids.append(self.model.frame_id(point.frame))
            except InvalidParameter as err:
                raise InvalidParameter("contact_frames", [p.frame for p in
                                                          params.contact_points],
                                       err.rule) from None
        return tuple(ids)

    @staticmethod
    def _history_length(params: FilterParams) -> int:
        """Commands the predictor must remember: those acting within command_delay, every
        cycle (a missed one leaves room), and a margin of 16 cycles; at least 256."""
        return max(256, int(np.ceil(params.command_delay / params.control_period)) + 16)

    def set_params(self, params: FilterParams) -> None:
        """Swap in a new snapshot atomically (validated first)."""
        params.validate(self.model.dof)
        ids = self._frame_ids(params)
        self.params, self._contact_ids = params, ids
        self.history.resize(self._history_length(params))
        self.rate_limiter.a_max = params.velocity_rate_limit

    def warm_up(self) -> None:
        """Build now what a first constrained step would build (the OSQP workspaces of the
        solver 'osqp' and of contact points, osqp imported with them: a tenth of a second;
        with contact points, Clarabel's first solve, the gate's braking fallback), so that
        no step pays for it; the filter cycle (the node's, the in-process runner's) calls
        this at start and after each parameter change. The answers are the same either
        way."""
        self.qp.warm_up(len(self.params.contact_points), self.params.solver == "osqp")
        if self.params.contact_points:
            warm_up_epigraph(self.model.dof)  # once a process: a live change costs nothing

    def external_torque_from_wrench(self, q: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """J(q)^T F [Nm]: wrench (fx, fy, fz [N], tx, ty, tz [Nm]) in the base frame at the
        end-effector reference point."""
        return self.model.ee_jacobian(q).T.dot(wrench)

    def prepare(self, q: np.ndarray, dq: np.ndarray, stamp: float) -> None:
        """What a state alone determines (rate-limited velocity, D(q), g(q)), computed when
        the state arrives: the nominal answering it comes later, and then only the solve is
        left. ``step`` with the same state reuses it. q [rad], dq [rad/s], stamp [s]."""
        for name, v in (("q", q), ("dq", dq)):
            if v.shape != (self.model.dof,) or not all_finite(v):
                raise InvalidInput(f"{name} must be {self.model.dof} finite numbers; got {v!r}")
        gravity = None if self.params.gravity_compensated else self.model.gravity(q)
        # limited from the last state a command answered: the limiter's memory is that of
        # the commands (a state the node prepared but never answered, dropped by a stale
        # check, leaves no trace, so that a replay of the commands meets the same numbers)
        dq_limited = self.rate_limiter.limited(dq, stamp)
        mass = self.model.mass_matrix(q)
        self._prepared = PreparedState(stamp, q.copy(), dq.copy(), dq_limited, mass, gravity)
        self._sampled = None
        if self.params.sampled and self.params.enabled:  # the hold/delay terms too
            try:
                self._sampled_state(q, dq_limited, mass, stamp, self.params, None)
            except _NUMERICAL_FAILURES:
                self._sampled = None  # step tries again, and says so

    def _prepared_for(self, q: np.ndarray, dq: np.ndarray, stamp: float) -> PreparedState:
        p = self._prepared
        # the same bytes (a tenth of numpy's ==; a zero of the other sign prepares again)
        if p is None or p.stamp != stamp or p.q.tobytes() != np.asarray(q).tobytes() \
                or p.dq.tobytes() != np.asarray(dq).tobytes():
            self.prepare(q, dq, stamp)
        return self._prepared

    def step(self, q: np.ndarray, dq: np.ndarray, u_nom: np.ndarray, stamp: float,
             tau_ext_hat: np.ndarray | None = None, params: FilterParams | None = None,
             human_point: np.ndarray | None = None) -> FilterResult:
        """Filter one command. q [rad], dq [rad/s], u_nom [Nm], stamp [s] of the state;
        tau_ext_hat [Nm] the external joint torque estimate (used interaction-aware);
        ``human_point`` [m], base frame: contact rows aim at it (None: each point's own
        direction of motion); ``params``: this step's snapshot (default the filter's).
        The torque returned has passed the output gate (gate.py)."""
        params = params or self.params
        self._check_inputs(u_nom, tau_ext_hat, human_point)
        prepared = self._prepared_for(q, dq, stamp)
        dq_limited, mass = prepared.dq_limited, prepared.mass
        gravity = None if params.gravity_compensated else (
            prepared.gravity if prepared.gravity is not None else self.model.gravity(q))
        torque_box = params.torque_box
        if not params.enabled:  # no condition: the nominal, boxed
            result = solve_energy_cbf(dq_limited, mass, u_nom, params)
            candidate = Candidate(result, GateCase((), torque_box), None, None)
        elif params.sampled:
            try:
                candidate = self._solve_sampled(q, dq_limited, mass, u_nom, stamp, params,
                                                tau_ext_hat, gravity)
            except _NUMERICAL_FAILURES:
                candidate = self._failed(dq_limited, mass, params, gravity, torque_box)
        else:
            candidate = self._solve_paper(q, dq_limited, mass, u_nom, params, tau_ext_hat,
                                          gravity, torque_box)
        if candidate.at is not None and params.contact_points:
            try:
                candidate = self._with_contact_rows(candidate, u_nom, params, tau_ext_hat,
                                                    gravity, human_point)
            except _NUMERICAL_FAILURES:
                candidate = self._failed(dq_limited, mass, params, gravity, torque_box)
        result = self._through_the_gate(candidate, u_nom)
        self.rate_limiter.commit(dq_limited, stamp)
        self.record_command(stamp, result.torque, params)
        return result

    def _failed(self, dq, mass, params, gravity, torque_box) -> Candidate:
        """A numerical failure in the model's terms: braking that needs none of them."""
        return Candidate(hold_result(dq, mass, params, FilterStatus.SOLVER_FAILED, gravity),
                         GateCase((), torque_box), None, None)

    def _through_the_gate(self, candidate: Candidate, u_nom: np.ndarray) -> FilterResult:
        """The gate's check of the candidate; the result's derived fields follow a torque
        the gate replaced."""
        result, case = candidate.result, candidate.case
        if case is None:  # a compiled answer that made the gate's check itself (Candidate)
            return result
        gated = gate(result.torque, result.status, case, candidate.braking)
        if not gated.replaced and gated.status == result.status:  # passed: as it came
            result.condition_value = gated.value
            return result
        u = gated.torque
        changes = {"condition_value": gated.value, "torque": u, "status": gated.status,
                   "active": gated.status.acts}
        main = case.conditions[0] if case.conditions else None
        if main is not None:
            changes["psi"] = -main.value(case.applied(u))
        plain = candidate.plain
        if plain is not None and gated.replaced:  # from the nominal as the robot applies it
            changes["safety_power"] = plain.value(case.applied(u)) - \
                plain.value_in(case.solve_box, u_nom)
        for name, value in changes.items():  # the candidate's result is this step's own
            setattr(result, name, value)
        return result

    def _solve_paper(self, q, dq, mass, u_nom, params, tau_ext_hat, gravity,
                     torque_box) -> Candidate:
        """The paper's filter (continuous.py), boxed."""
        qp = self.qp.workspace(0, EXACT) if params.solver == "osqp" else None
        result, main, checked = solve_with_condition(dq, mass, u_nom, params, tau_ext_hat,
                                                     gravity, qp)
        if checked is not None and not params.contact_points:  # the gate's check made there
            result.condition_value = checked
            return Candidate(result, None, main, None)
        braking = result.torque if result.status == FilterStatus.INFEASIBLE else None
        return Candidate(result, GateCase((main,), torque_box), main,
                         _Imposed(q, dq, mass, None), braking)

    def _check_inputs(self, u_nom, tau_ext_hat, human_point) -> None:
        n = self.model.dof
        if human_point is not None and (np.shape(human_point) != (3,) or
                                        not np.isfinite(human_point).all()):
            raise InvalidInput(f"human_point must be 3 finite numbers [m]; got {human_point!r}")
        if u_nom.shape != (n,) or not all_finite(u_nom):
            raise InvalidInput(f"u_nom must be {n} finite numbers; got {u_nom!r}")
        if tau_ext_hat is not None and (tau_ext_hat.shape != (n,) or
                                        not all_finite(tau_ext_hat)):
            raise InvalidInput(f"tau_ext_hat must be {n} finite numbers")

    def record_command(self, stamp: float, torque: np.ndarray,
                       params: FilterParams | None = None) -> None:
        """A command [Nm] sent for the state at ``stamp`` [s] (by step, with the parameters
        it ran with, or the node's zero torque): the predictor's history and the
        applied-torque estimate."""
        self.history.add(stamp, torque)
        params = params or self.params
        if params.torque_rate_limit > 0.0:
            self.applied.add(stamp, torque, params.torque_rate_limit, params.control_period,
                             params.torque_limit_array)

    def _sampled_state(self, q, dq, mass, stamp, params, tau_ext) -> SampledState:
        """The state the condition is imposed at, with its model terms: the measured one,
        or the one predicted command_delay ahead. Computed once per state (prepare), again
        only if the delay, the external torque or the commands sent since have changed."""
        key = (stamp, params.command_delay, params.control_period, self.history.last_stamp(),
               None if tau_ext is None else tau_ext.tobytes())
        if self._sampled is not None and self._sampled[0] == key:
            return self._sampled[1]
        if params.command_delay > 0.0:
            q_at, dq_at = predict(self.model, q, dq, stamp, params.command_delay, self.history,
                                  params.command_delay, params.control_period,
                                  params.torque_limit_array, tau_ext,
                                  gravity_compensated=params.gravity_compensated)
            state = sampled_state(self.model, q_at, dq_at, params.command_delay)
        else:
            state = sampled_state(self.model, q, dq, 0.0, mass=mass)
        self._sampled = (key, state)
        return state

    def _solve_sampled(self, q, dq, mass, u_nom, stamp, params, tau_ext_hat,
                       gravity) -> Candidate:
        """The hold-interval condition and/or the delay predictor (sampled.py), then the
        rate-limit condition on the rate box (rate_limit.py), or the torque box."""
        start = time.perf_counter()
        torque_box = params.torque_box
        tau_ext = tau_ext_hat if params.interaction_aware and tau_ext_hat is not None else None
        state = self._sampled_state(q, dq, mass, stamp, params, tau_ext)
        if default_step.applies(params, tau_ext, self.model.dof):  # no delay: measured
            result = default_step.solve(state, u_nom, params, self.applied, stamp, start)
            if result is not None:  # the common case, checked there as the gate checks
                return Candidate(result, None, None, None)
        # measured there (no delay): the same product of the same dq and D
        energy = state.kinetic_energy if state.horizon == 0.0 else kinetic_energy(dq, mass)
        hold = params.control_period if params.hold_condition else 0.0
        G = condition(state, params.gamma, params.k_max, hold)
        shift = torque_shift(u_nom, tau_ext, gravity)
        sol = solve_sampled(state, u_nom, params.gamma, params.k_max, hold, tau_ext, gravity,
                            terms=G, shift=shift)
        u, status = sol.torque, sol.status
        condition_at_u, hold_energy = sol.condition, sol.hold_energy
        plain_at_u = condition_at_u  # the plain condition at u (the safety power's)
        plain = G.on_command(shift)
        braking = None
        if params.torque_rate_limit > 0.0:
            rated = solve_rate_limited(state, G, shift, sol, u_nom, params, stamp,
                                       self.applied, self.qp, plain)
            u, status, condition_at_u, hold_energy, plain_at_u = rated[:5]
            case = GateCase((rated.rate,), torque_box, rated.box)
            braking = rated.braking
        else:
            case = GateCase((plain,), torque_box)
            if status == FilterStatus.INFEASIBLE or not torque_box.contains(u):
                u, how = least_change(plain, u_nom, torque_box)  # exact, boxed (boxed.py)
                status = _STATUS_OF[how]
                braking = u if how == "infeasible" else None
                condition_at_u = plain_at_u = plain.value(u)
                hold_energy = G.hold_energy(u + shift)
        safety_power = 0.0
        if status not in (FilterStatus.INACTIVE, FilterStatus.SATURATED):
            # the energy per second the correction changes over the hold (sampled.py),
            # between what the robot would apply of the nominal and of the command: its
            # clip into the rate box where modelled (inside the torque box), else the box,
            # which holds the command already
            box = case.solve_box
            at_u = plain_at_u if case.applied_box is None else \
                _value_applied(plain, box, u, plain_at_u)
            safety_power = at_u - _value_applied(plain, box, u_nom, sol.condition_nominal)
        result = FilterResult(
            torque=u, kinetic_energy=energy, k_max=params.k_max, h=params.k_max - energy,
            psi_nominal=-sol.condition_nominal, safety_power=safety_power,
            external_power=float(dq.dot(tau_ext)) if tau_ext is not None else 0.0,
            active=status.acts, status=status,
            solve_time_us=(time.perf_counter() - start) * 1e6, gamma=params.gamma,
            psi=-condition_at_u, predicted_kinetic_energy=state.kinetic_energy,
            command_delay=params.command_delay, hold_energy=hold_energy,
            torque_rate_limit=params.torque_rate_limit)
        return Candidate(result, case, plain, state, braking)

    def contact_rows(self, q: np.ndarray, dq: np.ndarray, params: FilterParams,
                     mass_inv: np.ndarray | None = None, tau_ext: np.ndarray | None = None,
                     gravity: np.ndarray | None = None,
                     human_point: np.ndarray | None = None):
        """The barrier row of each contact point at (q [rad], dq [rad/s])."""
        if mass_inv is None:
            mass_inv = np.linalg.inv(self.model.mass_matrix(q))
        ids = self._frame_ids(params) if params is not self.params else self._contact_ids
        return rows_at(self.model, ids, q, dq, params, mass_inv, tau_ext, gravity, human_point)

    def _with_contact_rows(self, candidate: Candidate, u_nom, params, tau_ext_hat, gravity,
                           human_point) -> Candidate:
        """The contact rows stacked on the candidate's own (strongest) energy condition, in
        its box (stacking.py); the gate then checks every row too."""
        at, case = candidate.at, candidate.case
        if not case.conditions:
            return candidate
        tau_ext = tau_ext_hat if params.interaction_aware and tau_ext_hat is not None else None
        mass_inv = at.inverse_mass if at.inverse_mass is not None else np.linalg.inv(at.mass)
        rows = self.contact_rows(at.q, at.dq, params, mass_inv, tau_ext, gravity, human_point)
        # the gate's most braking torque stays damping-only, as the stack's answers do
        damping = Damping(candidate.plain if candidate.plain is not None else
                          case.conditions[0], u_nom, case.solve_box)
        if candidate.result.status.braking_fallback:  # the gate brakes on every row too
            live = tuple(row_condition(r.r, r.b, r.frame) for r in rows if r.live)
            return candidate._replace(braking=None, case=case._replace(
                conditions=(case.conditions[0], *live), damping=damping if live else None))
        result, row_conditions = with_contact_rows(
            candidate.result, case.conditions[0], candidate.plain, at, rows, u_nom,
            case.torque_box.clip(u_nom), case.solve_box, case.applied, self.qp)
        return candidate._replace(result=result, braking=None, case=case._replace(
            conditions=(case.conditions[0], *row_conditions),
            damping=damping if row_conditions else None))
