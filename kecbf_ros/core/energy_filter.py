"""The kinetic-energy control barrier function (CBF) safety filter: pure math, no rclpy.

Califano, Logmans, Roozing, "Limiting Kinetic Energy through Control Barrier Functions:
Analysis and Experimental Validation". For a torque-controlled arm

    D(q) ddq + C(q, dq) dq + g(q) = B u + tau_ext

the barrier ``h = K_max - 1/2 dq^T D(q) dq`` with ``alpha(h) = gamma h`` gives, by the
skew symmetry of ``dD - 2C``, the constraint on the input

    Psi(u) = dq^T g - dq^T B u - dq^T tau_ext_hat + gamma h >= 0

(``tau_ext_hat = 0`` interaction-agnostic, ``J^T F_ext_hat`` interaction-aware; ``g = 0``
when the robot compensates gravity, as the FCI does). The filter solves

    min ||u - u_nom||^2  s.t.  Psi(u) >= 0   [and |u_i| <= limit_i with OSQP]

Here ``B = I`` (every joint actuated). Closed form: ``u = u_nom + dq Psi(u_nom) / ||dq||^2``
when ``Psi(u_nom) < 0``, else ``u_nom``. The safety part only removes power,
``P_safe = dq^T (u - u_nom) <= 0`` (Theorem 1), and an unmodelled power inflow ``P_ext``
leaves a steady error ``K - K_max = P_ext / gamma`` (Theorem 2).
"""

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import osqp
import scipy.sparse as sp

from kecbf_ros.contract import (
    CONTROL_PERIOD,
    PANDA_JOINT_FRICTION,
    PANDA_TORQUE_LIMITS,
    PANDA_TORQUE_RATE_LIMIT,
    PANDA_VELOCITY_RATE_LIMITS,
)
from kecbf_ros.core.contact_energy import (
    ContactPoint,
    ContactRow,
    binding,
    contact_row,
    project_onto_row,
    project_onto_rows,
)
from kecbf_ros.core.contact_energy import contact_points as contact_points_of
from kecbf_ros.core.linalg import eigh
from kecbf_ros.core.sampled import (
    CommandHistory,
    SampledState,
    condition,
    predict,
    project_onto_quadric,
    sampled_state,
    solve_sampled,
    torque_shift,
)
from kecbf_ros.errors import InvalidInput, InvalidParameter

SOLVERS = ("closed_form", "osqp")
# Below this joint speed [rad/s] the constraint no longer depends on u (dq ~ 0), so the
# nominal passes: at zero velocity no torque can add energy.
ZERO_VELOCITY = 1e-9
# OSQP's tolerance and iteration cap for the stacked problem: polishing makes the answer
# exact on its active set; a problem OSQP cannot solve within the cap ends in braking, so
# the cap bounds the time of a step (bench: stacked_qp). With 1e-4, termination checked
# every 10 iterations, the bench's 3000 problems took 30 / 50 / 80 iterations (p50 / p99 /
# max; 35 / 75 / 110 with 1e-6 checked every 5), every one polished, the same answers.
STACK_EPS, STACK_MAX_ITER, STACK_CHECK = 1e-4, 2000, 10
# Slack [W] allowed on Psi(u) >= 0 when checking a numerical solver's answer.
CONSTRAINT_TOLERANCE = 1e-6
# The fraction of the fastest power ramp (every joint's torque against its velocity at the
# robot's rate limit, r ||dq||_1) that the rate-limit reserve counts on: the filter's
# corrections are least ones, not full braking ramps, the velocities change meanwhile, and
# the nominal may keep pushing. Measured (README, "A rate-limited robot"): 0.5 and 0.25
# still overshoot at K_max 0.3 J, gamma 50 (1.127 and 1.055 x K_max), 0.1 holds every case
# of the sweep on both plants, 0.05 starts to slow the arm (0.83 x K_max at gamma 10).
RATE_RESERVE_FRACTION = 0.1


@dataclass(frozen=True)
class FilterParams:
    """One consistent snapshot of the filter's tuning.

    gamma [1/s] > 0; k_max [J] >= 0; torque_limits [Nm] > 0, shape (n,);
    velocity_rate_limit [rad/s^2] >= 0, shape (n,), 0 = off for that joint.
    """

    gamma: float = 10.0
    k_max: float = 1.0
    enabled: bool = True
    interaction_aware: bool = False
    solver: str = "closed_form"
    torque_limits: tuple[float, ...] = PANDA_TORQUE_LIMITS
    velocity_rate_limit: tuple[float, ...] = PANDA_VELOCITY_RATE_LIMITS
    gravity_compensated: bool = True
    # [s] >= 0: how late the command acts after the state it answers (predictor, sampled.py)
    command_delay: float = 0.0
    # the hold-interval (discrete-time) condition over one control period (sampled.py)
    hold_condition: bool = False
    control_period: float = CONTROL_PERIOD  # [s] > 0: the cycle, the hold of each torque
    # points whose contact energy is limited too (contact_energy.py); () = the paper's filter
    contact_points: tuple[ContactPoint, ...] = ()
    # [Nm] >= 0, shape (n,): a bound on unmodelled joint torques (friction) the contact rows
    # hold against in the worst case (the total row needs none: friction only brakes)
    contact_torque_uncertainty: tuple[float, ...] = PANDA_JOINT_FRICTION
    # [Nm/s] >= 0: the robot's torque-rate limit (the FCI's 1000 Nm/s), 0 = not modelled. On,
    # the condition holds for the torque the robot will apply (the command limited to this
    # rate from the one before, AppliedTorque) with the energy a pushing torque adds while
    # the limit ramps it down (EnergyFilter._rate_limited)
    torque_rate_limit: float = 0.0

    @cached_property
    def torque_limit_array(self) -> np.ndarray:
        """``torque_limits`` as a read-only float array [Nm], made once per snapshot (a
        tuple turned into an array costs more than the arithmetic done with it)."""
        limits = np.array(self.torque_limits, dtype=float)
        limits.setflags(write=False)
        return limits

    @property
    def sampled(self) -> bool:
        """Any compensation on; off = the paper's filter, bit for bit."""
        return self.hold_condition or self.command_delay > 0.0 or self.torque_rate_limit > 0.0

    def validate(self, dof: int = 7) -> "FilterParams":
        """Return self, or raise InvalidParameter naming the first broken rule."""
        check_gamma(self.gamma)
        check_k_max(self.k_max)
        if self.solver not in SOLVERS:
            raise InvalidParameter("solver", self.solver, f"one of {list(SOLVERS)}")
        check_vector("torque_limits", self.torque_limits, dof, strictly_positive=True)
        check_vector("velocity_rate_limit", self.velocity_rate_limit, dof, strictly_positive=False)
        if not _is_real(self.command_delay) or not math.isfinite(self.command_delay) or \
                not 0.0 <= self.command_delay <= 1.0:
            raise InvalidParameter("command_delay", self.command_delay,
                                   "a number in [0, 1] [s], 0 = no delay assumed")
        if not _is_real(self.control_period) or not math.isfinite(self.control_period) or \
                not 0.0 < self.control_period <= 0.1:
            raise InvalidParameter("control_period", self.control_period, "a number in "
                                   "(0, 0.1] [s]")
        check_vector("contact_torque_uncertainty", self.contact_torque_uncertainty, dof,
                     strictly_positive=False)
        if not _is_real(self.torque_rate_limit) or not math.isfinite(self.torque_rate_limit) \
                or self.torque_rate_limit < 0.0:
            raise InvalidParameter("torque_rate_limit", self.torque_rate_limit,
                                   "a finite number >= 0 [Nm/s], 0 = not modelled")
        for point in self.contact_points:
            if not isinstance(point, ContactPoint) or not math.isfinite(point.limit) or \
                    point.limit < 0 or (point.human_mass is not None and
                                         not point.human_mass > 0):
                raise InvalidParameter("contact_points", point, "ContactPoints with a "
                                       "limit >= 0 [J] and a human mass > 0 [kg] or None")
        return self

    @classmethod
    def from_node_parameters(cls, values: dict) -> "FilterParams":
        """The filter node's parameters (its names: ``rate_limit_condition`` with
        ``robot_torque_rate_limit`` [Nm/s] give ``torque_rate_limit``; the contact_* ones
        give ``contact_points``) as FilterParams, not yet validated. A name absent takes
        the default here, which for every compensation is off: a bag recorded before one
        existed ran without it. The one mapping of the node and of ``kecbf refilter``."""
        base = cls()
        get = values.get
        rate_limit = float(get("robot_torque_rate_limit", PANDA_TORQUE_RATE_LIMIT)) \
            if get("rate_limit_condition", False) else 0.0
        return cls(
            gamma=float(get("gamma", base.gamma)), k_max=float(get("k_max", base.k_max)),
            enabled=bool(get("enabled", base.enabled)),
            interaction_aware=bool(get("interaction_aware", base.interaction_aware)),
            solver=str(get("solver", base.solver)),
            torque_limits=tuple(float(x) for x in get("torque_limits", base.torque_limits)),
            velocity_rate_limit=tuple(float(x) for x in get("velocity_rate_limit",
                                                             base.velocity_rate_limit)),
            gravity_compensated=bool(get("gravity_compensated", base.gravity_compensated)),
            command_delay=float(get("command_delay", base.command_delay)),
            hold_condition=bool(get("hold_condition", base.hold_condition)),
            control_period=float(get("control_period", base.control_period)),
            torque_rate_limit=rate_limit,
            contact_points=contact_points_of(
                list(get("contact_frames") or []),
                [float(x) for x in get("contact_energy_limits") or []],
                list(get("contact_body_regions") or []),
                bool(get("contact_reduced_mass", False))),
            contact_torque_uncertainty=tuple(float(x) for x in get(
                "contact_torque_uncertainty", base.contact_torque_uncertainty)),
        )

    def with_changes(self, **changes) -> "FilterParams":
        return replace(self, **changes)


def check_gamma(value) -> float:
    if not _is_real(value) or not math.isfinite(value) or value <= 0.0:
        raise InvalidParameter("gamma", value, "a finite number > 0 [1/s]")
    return float(value)


def check_k_max(value) -> float:
    if not _is_real(value) or not math.isfinite(value) or value < 0.0:
        raise InvalidParameter("k_max", value, "a finite number >= 0 [J]")
    return float(value)


def check_vector(name: str, values, dof: int, strictly_positive: bool) -> tuple[float, ...]:
    rule = f"{dof} finite numbers {'> 0' if strictly_positive else '>= 0'}"
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InvalidParameter(name, values, rule) from None
    if arr.shape != (dof,) or not np.all(np.isfinite(arr)):
        raise InvalidParameter(name, list(values), rule)
    if (strictly_positive and np.any(arr <= 0)) or np.any(arr < 0):
        raise InvalidParameter(name, list(values), rule)
    return tuple(float(x) for x in arr)


def _is_real(value) -> bool:
    return isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool)


@dataclass(frozen=True)
class FilterResult:
    """What one filter step returns; energies [J], powers [W], torque [Nm] shape (n,).

    status: ``inactive`` (u == u_nom), ``active`` (constraint shaped u), ``infeasible``
    (no torque in the box satisfies it: the most braking box torque), ``zero_velocity``
    (dq ~ 0: u_nom passes), ``disabled`` (pass-through), ``solver_failed`` (OSQP gave no
    usable answer: the most braking box torque).
    """

    torque: np.ndarray
    kinetic_energy: float
    k_max: float
    h: float
    psi_nominal: float
    safety_power: float
    external_power: float
    active: bool
    status: str
    solve_time_us: float
    gamma: float
    psi: float = 0.0  # Psi at the returned torque [W]
    # compensation (sampled.py): the energy at the state the condition was imposed at [J]
    # (the predicted one with a command delay), the delay assumed [s], and the energy a
    # held torque adds within a period, per second [W] (0 with the hold condition off)
    predicted_kinetic_energy: float = math.nan
    command_delay: float = 0.0
    hold_energy: float = 0.0
    # contact energy (contact_energy.py): the binding point (closest to its limit) among
    # params.contact_points: its index (-1: none), frame, energy [J] and limit [J]
    contact_point: int = -1
    contact_frame: str = ""
    contact_energy: float = math.nan
    contact_energy_limit: float = math.nan
    # [Nm/s] the robot's torque-rate limit the condition held for (0 = not modelled)
    torque_rate_limit: float = 0.0

    @property
    def infeasible(self) -> bool:
        return self.status in ("infeasible", "solver_failed")


def kinetic_energy(dq: np.ndarray, mass_matrix: np.ndarray) -> float:
    """1/2 dq^T D dq [J]."""
    return 0.5 * float(dq @ mass_matrix @ dq)


def zero_torque_result(dq: np.ndarray, mass: np.ndarray, params: FilterParams,
                       status: str) -> FilterResult:
    """Zero torque (the robot's gravity compensation holds the arm), flagged ``status``."""
    with np.errstate(all="ignore"):
        energy = kinetic_energy(dq, mass)
    return FilterResult(
        torque=np.zeros(dq.shape[0]), kinetic_energy=energy, k_max=params.k_max,
        h=params.k_max - energy, psi_nominal=0.0, safety_power=0.0, external_power=0.0,
        active=True, status=status, solve_time_us=0.0, gamma=params.gamma,
        command_delay=params.command_delay, torque_rate_limit=params.torque_rate_limit)


def clip(x, lower, upper) -> np.ndarray:
    """np.clip for lower <= upper, without its Python wrappers (called several times a
    step: a third of the time)."""
    return np.minimum(np.maximum(x, lower), upper)


def max_braking_torque(dq: np.ndarray, torque_limits: np.ndarray,
                       lower: np.ndarray | None = None) -> np.ndarray:
    """The torque of the box that extracts the most power: -limit sign(dq) for the box
    |u_i| <= limit_i; with ``lower``, the box lower_i <= u_i <= limit_i (a rate-limited one):
    its lower bound where dq_i > 0, its upper where dq_i < 0, the value nearest 0 where
    dq_i = 0."""
    upper = np.asarray(torque_limits, dtype=float)
    if lower is None:
        return -upper * np.sign(dq)
    return np.where(dq > 0, lower, np.where(dq < 0, upper, clip(0.0, lower, upper)))


class AppliedTorque:
    """The torque [Nm] the robot applies, rebuilt from the commands sent: each limited to
    ``rate`` [Nm/s] from the one before (the FCI's torque-rate limit, in the robot, after the
    torque box), over the periods between their stamps (a missed cycle lets it move on).
    Starts from zero, as the robot does."""

    def __init__(self) -> None:
        self.torque: np.ndarray | None = None
        self._stamp: float | None = None
        # the last box and what it was asked for: the filter's condition and then add()
        # ask for the same one every step
        self._box = None

    def reset(self) -> None:
        self.torque, self._stamp, self._box = None, None, None

    def box(self, rate: float, period: float, limits: np.ndarray, stamp: float | None = None):
        """(lower, upper) [Nm]: what the robot can apply next (one ``period`` [s] on, or
        until ``stamp`` [s] when given), within the torque box ``limits``."""
        memo = self._box
        if memo is not None and memo[0] == (rate, period, stamp) and memo[1] is limits:
            return memo[2]
        previous = np.zeros(len(limits)) if self.torque is None else self.torque
        periods = 1.0
        if stamp is not None and self._stamp is not None:
            periods = max(1.0, round((stamp - self._stamp) / period))
        step = rate * period * periods
        box = (clip(previous - step, -limits, limits), clip(previous + step, -limits, limits))
        for bound in box:  # handed out again: nobody may change them in place
            bound.setflags(write=False)
        self._box = ((rate, period, stamp), limits, box)
        return box

    def add(self, stamp: float, command: np.ndarray, rate: float, period: float,
            limits: np.ndarray) -> None:
        """One command [Nm] sent for the state at ``stamp`` [s]."""
        if self._stamp is not None and stamp < self._stamp:
            self.reset()  # time went backwards (a restart, a replay): start again
        lower, upper = self.box(rate, period, limits, stamp)
        self.torque = clip(command, lower, upper)
        self._stamp, self._box = stamp, None


def solve_energy_cbf(
    dq: np.ndarray,
    mass_matrix: np.ndarray,
    u_nom: np.ndarray,
    params: FilterParams,
    tau_ext_hat: np.ndarray | None = None,
    gravity: np.ndarray | None = None,
    qp: "OsqpEnergyQP | None" = None,
) -> FilterResult:
    """One step of the filter.

    dq: joint velocities [rad/s], shape (n,); mass_matrix: D(q) [kg m^2], shape (n, n);
    u_nom: nominal torque [Nm], shape (n,), gravity excluded when the robot compensates it;
    tau_ext_hat: external joint torque estimate [Nm], shape (n,), used when
    ``params.interaction_aware``; gravity: g(q) [Nm], used when not ``gravity_compensated``;
    qp: the OSQP problem to reuse (built on first use otherwise).
    """
    start = time.perf_counter()
    n = dq.shape[0]
    limits = params.torque_limit_array
    energy = kinetic_energy(dq, mass_matrix)
    h = params.k_max - energy
    tau_ext = (
        np.asarray(tau_ext_hat, dtype=float)
        if params.interaction_aware and tau_ext_hat is not None
        else np.zeros(n)
    )
    external_power = float(dq @ tau_ext)
    g = np.zeros(n) if params.gravity_compensated or gravity is None else np.asarray(gravity)
    # Psi(u) = offset - dq^T u
    offset = float(dq @ g) - external_power + params.gamma * h
    psi_nominal = offset - float(dq @ u_nom)

    def result(u, status):
        u = np.asarray(u, dtype=float)
        return FilterResult(
            torque=u, kinetic_energy=energy, k_max=params.k_max, h=h,
            psi_nominal=psi_nominal, safety_power=float(dq @ (u - u_nom)),
            external_power=external_power, active=status not in ("inactive", "zero_velocity",
                                                                  "disabled"),
            status=status, solve_time_us=(time.perf_counter() - start) * 1e6,
            gamma=params.gamma, psi=offset - float(dq @ u),
        )

    if not params.enabled:
        return result(u_nom.copy(), "disabled")
    speed_sq = float(dq @ dq)
    if speed_sq < ZERO_VELOCITY**2:
        return result(u_nom.copy(), "zero_velocity")
    if psi_nominal >= 0.0:
        return result(u_nom.copy(), "inactive")
    # Largest Psi reachable inside the box: offset + sum(limit |dq|).
    if offset + float(limits @ np.abs(dq)) < 0.0:
        return result(max_braking_torque(dq, limits), "infeasible")
    if params.solver == "closed_form":
        return result(u_nom + dq * (psi_nominal / speed_sq), "active")
    if qp is None:
        qp = OsqpEnergyQP(n)
    u = qp.solve(dq, u_nom, offset, limits)
    if u is None:
        return result(max_braking_torque(dq, limits), "solver_failed")
    return result(u, "active")


class OsqpEnergyQP:
    """The filter's QP for OSQP, built once and updated in place every step.

    Variables u (n). Rows: ``dq^T u <= offset`` (Psi(u) >= 0), the box ``-limit <= u <= limit``,
    and optional further rows ``G u <= b`` (stacked CBFs). The dq row stays structurally
    dense so the sparsity pattern never changes between updates.

    The 1 kHz path calls OSQP's compiled solver object (``OSQP._solver``: update_data_vec,
    update_data_mat, solve) rather than the Python wrapper's ``update``/``solve``: the
    wrapper's argument checks, constant look-ups and result namespaces cost about 4x the
    solve itself on this 7-variable problem. osqp is pinned (constraints.txt) and
    test_energy_filter pins these calls.
    """

    def __init__(self, dof: int, extra_rows: int = 0, eps: float = 1e-10,
                 max_iter: int = 20000, check_termination: int = 25):
        self.dof, self.extra_rows = dof, extra_rows
        rows = 1 + dof + extra_rows
        pattern = np.zeros((rows, dof))
        pattern[0, :] = 1.0
        pattern[1 : 1 + dof, :] = np.eye(dof)
        pattern[1 + dof :, :] = 1.0
        a_pattern = sp.csc_matrix(pattern)
        self._rows_of_data = a_pattern.indices.copy()
        self._cols_of_data = np.repeat(np.arange(dof), np.diff(a_pattern.indptr))
        self._a_values = pattern.copy()
        wrapper = osqp.OSQP()
        wrapper.setup(
            P=sp.csc_matrix(sp.eye(dof)), q=np.zeros(dof), A=a_pattern,
            l=np.full(rows, -np.inf), u=np.full(rows, np.inf),
            eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=True,
            check_termination=check_termination,
            warm_starting=True, verbose=False,
        )
        self._wrapper = wrapper  # owns the solver's data
        self._solver = wrapper._solver
        infinity = float(wrapper.constant("OSQP_INFTY"))  # OSQP's own "no bound"
        self._lower = np.full(rows, -infinity)
        self._upper = np.full(rows, infinity)
        self._extra_G = np.zeros((extra_rows, dof))
        self._extra_b = np.zeros(extra_rows)
        self._infinity = infinity
        self.last_status = ""

    def set_extra_constraints(self, G: np.ndarray, b: np.ndarray) -> None:
        """Further rows ``G u <= b``: G shape (extra_rows, n), b shape (extra_rows,)."""
        G, b = np.asarray(G, dtype=float), np.asarray(b, dtype=float)
        if G.shape != (self.extra_rows, self.dof) or b.shape != (self.extra_rows,):
            raise InvalidInput(
                f"extra constraints must be G ({self.extra_rows}, {self.dof}) and "
                f"b ({self.extra_rows},); got {G.shape} and {b.shape}"
            )
        self._extra_G, self._extra_b = G, b

    def solve(
        self, dq: np.ndarray, u_nom: np.ndarray, offset: float, limits: np.ndarray,
        box_lower: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """u [Nm] in the box -limits <= u <= limits (box_lower <= u <= limits when given), or
        None when OSQP gives no answer that satisfies the rows."""
        n = self.dof
        self._a_values[0, :] = dq
        self._a_values[1 + n :, :] = self._extra_G
        lower, upper, infinity = self._lower, self._upper, self._infinity
        upper[0] = min(offset, infinity)
        upper[1 : 1 + n] = limits
        lower[1 : 1 + n] = -limits if box_lower is None else box_lower
        np.minimum(self._extra_b, infinity, out=upper[1 + n :])
        solver = self._solver
        solver.update_data_vec(q=-np.asarray(u_nom, dtype=float), l=lower, u=upper)
        solver.update_data_mat(P_x=None, P_i=None,
                               A_x=self._a_values[self._rows_of_data, self._cols_of_data],
                               A_i=None)
        solver.solve()
        info = solver.info
        self.last_status = info.status
        # Trust x only when it satisfies the rows (status alone may say "solved inaccurate");
        # a NaN fails both comparisons. One product checks every row (the box rows are u).
        if info.status_val not in _OSQP_ANSWERED:
            return None
        u = np.array(solver.solution.x, dtype=float)
        rows = self._a_values @ u
        if not ((rows <= upper + CONSTRAINT_TOLERANCE).all()
                and (rows >= lower - CONSTRAINT_TOLERANCE).all()):
            return None
        return u.clip(lower[1 : 1 + n], limits)


class OsqpBoxQP:
    """``min 1/2 u^T P u + q^T u`` over the box ``lower <= u <= upper`` (P dense, symmetric
    positive semi-definite, shape (n, n)): the torque of a box that makes a convex
    quadratic condition smallest. Built once, updated in place (compiled calls, as
    OsqpEnergyQP). No polishing: OSQP prints a line to stdout whenever a polish finds no
    active set (an interior minimiser, common here), and the answer is clipped to the box."""

    def __init__(self, dof: int):
        self.dof = dof
        upper_triangle = sp.csc_matrix(np.triu(np.ones((dof, dof))))
        self._p_rows = upper_triangle.indices.copy()
        self._p_cols = np.repeat(np.arange(dof), np.diff(upper_triangle.indptr))
        wrapper = osqp.OSQP()
        wrapper.setup(P=upper_triangle, q=np.zeros(dof), A=sp.csc_matrix(sp.eye(dof)),
                      l=-np.ones(dof), u=np.ones(dof), eps_abs=1e-9, eps_rel=1e-9,
                      max_iter=4000, polishing=False, verbose=False)
        self._wrapper, self._solver = wrapper, wrapper._solver

    def solve(self, P: np.ndarray, q: np.ndarray, lower: np.ndarray,
              upper: np.ndarray) -> np.ndarray | None:
        """The minimiser [Nm], clipped to the box, or None if OSQP gives none."""
        solver = self._solver
        solver.update_data_mat(P_x=np.asarray(P, dtype=float)[self._p_rows, self._p_cols],
                               P_i=None, A_x=None, A_i=None)
        solver.update_data_vec(q=np.asarray(q, dtype=float), l=lower, u=upper)
        solver.solve()
        if solver.info.status_val not in _OSQP_ANSWERED:
            return None
        u = np.array(solver.solution.x, dtype=float)
        return u.clip(lower, upper) if np.all(np.isfinite(u)) else None


_OSQP_ANSWERED = (int(osqp.SolverStatus.OSQP_SOLVED),
                  int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))


class VelocityRateLimiter:
    """The paper's velocity rate limiter against measurement noise:

    ``dq_k = dq_{k-1} + clip(dq_k - dq_{k-1}, -dt a_max, dt a_max)``, a_max [rad/s^2] per
    joint (0 = off), dt [s] from the measurement stamps. The first sample, a stamp that
    does not advance, or a gap over ``reset_after`` [s] starts again from the raw value.
    """

    def __init__(self, a_max: Sequence[float], reset_after: float = 0.1):
        self.a_max = np.asarray(a_max, dtype=float)
        self.reset_after = reset_after
        self._last: np.ndarray | None = None
        self._last_stamp: float | None = None

    def reset(self) -> None:
        self._last, self._last_stamp = None, None

    def limited(self, dq: np.ndarray, stamp: float) -> np.ndarray:
        """dq [rad/s] shape (n,), stamp [s] -> limited dq, from the last committed sample;
        nothing is remembered (``commit`` does that)."""
        if self._last is None or self._last_stamp is None:
            return dq.copy()
        dt = stamp - self._last_stamp
        if dt <= 0.0 or dt > self.reset_after:
            return dq.copy()
        step = dt * self.a_max
        limited = self._last + clip(dq - self._last, -step, step)
        return np.where(self.a_max > 0.0, limited, dq)

    def commit(self, dq_limited: np.ndarray, stamp: float) -> None:
        """The limited velocity [rad/s] at ``stamp`` [s] the next sample is limited from."""
        self._last, self._last_stamp = dq_limited.copy(), stamp

    def __call__(self, dq: np.ndarray, stamp: float) -> np.ndarray:
        """``limited`` and ``commit`` at once."""
        out = self.limited(dq, stamp)
        self.commit(out, stamp)
        return out.copy()


class EnergyFilter:
    """The filter on an arm model: measurements in, FilterResult out.

    Keeps the OSQP problem, the rate limiter and the newest state's model terms between
    steps; stateless otherwise.
    """

    def __init__(self, model, params: FilterParams | None = None):
        self.model = model
        self.params = (params or FilterParams()).validate(model.dof)
        self._contact_ids = self._frame_ids(self.params)
        self.rate_limiter = VelocityRateLimiter(self.params.velocity_rate_limit)
        self._qp: OsqpEnergyQP | None = None
        self._stack_qps: dict[int, OsqpEnergyQP] = {}  # by number of contact rows
        self.last_stack_solver = ""  # 'closed_form' or 'osqp': see stacked_qp
        self._prepared = None  # (stamp, q, dq, dq rate-limited, D(q), g(q)) of one state
        self._sampled = None  # (key, SampledState) for that state: see _sampled_state
        self.history = CommandHistory()  # what was sent: the predictor's input
        self.applied = AppliedTorque()  # what the robot applies of it (torque_rate_limit)
        self._box_qp: OsqpBoxQP | None = None  # the most braking torque of a box (hold on)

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

    def set_params(self, params: FilterParams) -> None:
        """Swap in a new snapshot atomically (validated first)."""
        params.validate(self.model.dof)
        ids = self._frame_ids(params)
        self.params, self._contact_ids = params, ids
        self.rate_limiter.a_max = np.asarray(params.velocity_rate_limit, dtype=float)

    def external_torque_from_wrench(self, q: np.ndarray, wrench: np.ndarray) -> np.ndarray:
        """J(q)^T F [Nm]: wrench (fx, fy, fz [N], tx, ty, tz [Nm]) in the base frame at the
        end-effector reference point."""
        return self.model.ee_jacobian(q).T @ wrench

    def prepare(self, q: np.ndarray, dq: np.ndarray, stamp: float) -> None:
        """What a state alone determines (rate-limited velocity, D(q), g(q)), computed when
        the state arrives: the nominal answering it comes later, and then only the solve is
        left. ``step`` with the same state reuses it. q [rad], dq [rad/s], stamp [s]."""
        for name, v in (("q", q), ("dq", dq)):
            if v.shape != (self.model.dof,) or not np.isfinite(v).all():
                raise InvalidInput(f"{name} must be {self.model.dof} finite numbers; got {v!r}")
        gravity = None if self.params.gravity_compensated else self.model.gravity(q)
        # limited from the last state a command answered: the limiter's memory is that of
        # the commands (a state the node prepared but never answered, dropped by a stale
        # check, leaves no trace, so that a replay of the commands meets the same numbers)
        dq_limited = self.rate_limiter.limited(dq, stamp)
        mass = self.model.mass_matrix(q)
        self._prepared = (stamp, q.copy(), dq.copy(), dq_limited, mass, gravity)
        self._sampled = None
        if self.params.sampled and self.params.enabled:  # the hold/delay terms too
            try:
                self._sampled_state(q, dq_limited, mass, stamp, self.params, None)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                self._sampled = None  # step tries again, and says so

    def _prepared_for(self, q: np.ndarray, dq: np.ndarray, stamp: float):
        p = self._prepared
        if p is None or p[0] != stamp or p[1].shape != q.shape or p[2].shape != dq.shape \
                or not (p[1] == q).all() or not (p[2] == dq).all():
            self.prepare(q, dq, stamp)
        return self._prepared[3:]

    def step(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        u_nom: np.ndarray,
        stamp: float,
        tau_ext_hat: np.ndarray | None = None,
        params: FilterParams | None = None,
        human_point: np.ndarray | None = None,
    ) -> FilterResult:
        """Filter one command. q [rad], dq [rad/s], u_nom [Nm], stamp [s] of the state;
        ``human_point`` [m], base frame: contact rows aim at it (None: each point's own
        direction of motion)."""
        params = params or self.params
        if human_point is not None and (np.shape(human_point) != (3,) or
                                        not np.isfinite(human_point).all()):
            raise InvalidInput(f"human_point must be 3 finite numbers [m]; got {human_point!r}")
        if u_nom.shape != (self.model.dof,) or not np.isfinite(u_nom).all():
            raise InvalidInput(f"u_nom must be {self.model.dof} finite numbers; got {u_nom!r}")
        if tau_ext_hat is not None and (
            tau_ext_hat.shape != (self.model.dof,) or not np.isfinite(tau_ext_hat).all()
        ):
            raise InvalidInput(f"tau_ext_hat must be {self.model.dof} finite numbers")
        dq_limited, mass, gravity = self._prepared_for(q, dq, stamp)
        if params.gravity_compensated:
            gravity = None
        elif gravity is None:
            gravity = self.model.gravity(q)
        if params.solver == "osqp" and self._qp is None:
            self._qp = OsqpEnergyQP(self.model.dof)
        total = None  # the total-energy condition as (G(u) <= 0, its gradient), for stacking
        if params.sampled and params.enabled:
            try:
                result, total = self._solve_sampled(q, dq_limited, mass, u_nom, stamp, params,
                                                    tau_ext_hat, gravity)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                # the model's terms overflowed (an absurd state): zero torque, flagged
                result = zero_torque_result(dq_limited, mass, params, "solver_failed")
        else:
            result = solve_energy_cbf(
                dq_limited, mass, u_nom, params, tau_ext_hat=tau_ext_hat, gravity=gravity,
                qp=self._qp,
            )
            if params.contact_points and params.enabled:
                offset = result.psi + float(dq_limited @ result.torque)
                total = (lambda u: float(dq_limited @ u) - offset, lambda u: dq_limited,
                         None, (q, dq_limited, None, mass))
        if total is not None and params.contact_points and \
                result.status not in ("infeasible", "solver_failed"):
            try:
                result = self._with_contact_rows(result, total, u_nom, params, tau_ext_hat,
                                                 gravity, human_point)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                result = zero_torque_result(dq_limited, mass, params, "solver_failed")
        if not np.isfinite(result.torque).all():  # never publish a non-finite torque
            result = replace(result, torque=np.zeros(self.model.dof), status="solver_failed")
        self.rate_limiter.commit(dq_limited, stamp)
        self.record_command(stamp, result.torque, params)
        return result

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

    def _sampled_box(self, G, A, c, shift, u_nom, u, hold, limits, dq, damping):
        """OSQP with the torque box on the hold condition G(u + shift) <= 0 (its tangent
        planes, see stacked_qp). Returns (u, status); the most braking box torque when no
        answer meets the condition."""
        boxed, status = self.stacked_qp([], lambda v: G(v + shift),
                                         lambda v: hold * (A @ (v + shift)) + c, u_nom, u,
                                         limits, damping)
        if boxed is None:
            return max_braking_torque(dq, limits), status
        return boxed, status

    def _rate_limited(self, state, u, status, condition_at_u, hold_energy, u_nom, params,
                      hold, limits, stamp, G, A, c, shift):
        """The condition for a torque-rate-limited robot (``torque_rate_limit`` r [Nm/s]):

        the command acts as the robot applies it, within r*dt of the torque applied before
        (AppliedTorque), and braking cannot start at once: while the limit ramps a torque
        whose power P = dq.u is positive down, it keeps adding energy. At the fastest ramp
        (each joint's torque moving against its velocity at r) P falls at r ||dq||_1, and
        P^2 / (2 r ||dq||_1) is added; the reserve counts on a fraction beta of that ramp,
        R(u) = max(0, dq.u)^2 / (2 beta r ||dq||_1) [J] (RATE_RESERVE_FRACTION; dq held
        over the ramp). The barrier is h_r = K_max - K - R(a), a the applied torque, and
        its discrete-time condition h_r(k+1) >= (1 - gamma dt) h_r(k) reads
        G(u + shift) + gamma R(a_prev) + (R(u) - R(a_prev)) / dt <= 0, G the hold
        condition (convex; R is convex), solved on the rate box: in closed form where the
        box does not bind and the power is positive (_rate_closed_form), else by OSQP on
        tangent planes (stacked_qp); where no torque of the box meets it, the box torque
        making it smallest. (A reserve per joint, sum_i |dq_i| max(0, sign(dq_i) u_i)^2 /
        (2 r), held every case too but slowed the arm: 0.758 J instead of 0.998 at K_max
        1 J, gamma 10; README.) Returns (u, status, the condition imposed at the applied torque,
        hold energy, the plain condition G there: the safety power's). G, A, c, shift: the
        hold condition's terms (sampled.condition) and w - u."""
        period, rate = params.control_period, params.torque_rate_limit
        lower, upper = self.applied.box(rate, period, limits, stamp)
        dq = state.dq
        # [W/s] the ramp counted on; dq = 0 leaves no power to ramp (the reserve is then 0)
        ramp = RATE_RESERVE_FRACTION * rate * max(float(np.abs(dq).sum()), ZERO_VELOCITY)
        previous = self.applied.torque if self.applied.torque is not None else \
            np.zeros_like(u)

        def reserve(v):
            power = max(0.0, float(dq @ v))
            return power * power / (2.0 * ramp)

        reserve_now = reserve(previous)

        def G_rate(v):
            return G(v + shift) + params.gamma * reserve_now + \
                (reserve(v) - reserve_now) / period

        def grad_rate(v):
            return hold * (A @ (v + shift)) + c + dq * (max(0.0, float(dq @ v)) /
                                                        (ramp * period))

        if G_rate(clip(u, lower, upper)) <= CONSTRAINT_TOLERANCE:
            return u, status, condition_at_u, hold_energy, condition_at_u
        boxed = self._rate_closed_form(u_nom, G, G_rate, A, c, shift, dq, hold, ramp, period,
                                       params.gamma * reserve_now - reserve_now / period,
                                       lower, upper)
        if boxed is not None:
            status = "active"
        else:
            boxed, status = self.stacked_qp([], G_rate, grad_rate, u_nom, u, upper,
                                            state.mass @ state.dq, lower)
        if boxed is None:  # the box torque that makes the condition smallest
            if self._box_qp is None:
                self._box_qp = OsqpBoxQP(self.model.dof)
            # the reserve's quadratic, where the power of the torque applied now is positive
            P = hold * A + (np.outer(dq, dq) / (ramp * period)
                            if float(dq @ previous) > 0.0 else 0.0)
            boxed = self._box_qp.solve(P, hold * (A @ shift) + c, lower, upper)
            if boxed is None:
                boxed = max_braking_torque(state.dq, upper, lower)
        applied = clip(boxed, lower, upper)
        w = applied + shift
        return boxed, status, G_rate(applied), 0.5 * hold * float(w @ A @ w), G(w)

    @staticmethod
    def _rate_closed_form(u_nom, G, G_rate, A, c, shift, dq, hold, ramp, period, constant,
                          lower, upper) -> np.ndarray | None:
        """The rate-limit condition's minimiser in closed form, where it is the QP's: where
        the torque's power dq.u is positive, G_rate(u) is the convex quadratic
        1/2 u^T P u + b^T u + e with P = hold D^-1 + dq dq^T / (ramp dt), b = hold D^-1 shift
        + c, e = G(shift) + gamma R(a_prev) - R(a_prev) / dt; the projection of u_nom onto
        {that <= 0} (project_onto_quadric) is the minimiser of the rate condition too when
        its power is positive there (the two functions agree around it and both are convex,
        so it meets the optimality conditions) and, when it lies in the rate box, of the
        boxed problem. Else None (OSQP then solves it on the box)."""
        P = hold * A + np.outer(dq, dq) / (ramp * period)
        b = hold * (A @ shift) + c
        e = G(shift) + constant
        g0 = 0.5 * float(u_nom @ P @ u_nom) + float(b @ u_nom) + e
        if g0 <= 0.0:
            return None  # u_nom meets it here: not the case this path is for
        eigenvalues, V = eigh(P)
        if eigenvalues[0] <= 0.0:
            return None
        v, status = project_onto_quadric(u_nom, eigenvalues, V, b, -e, g0)
        if status != "active" or float(dq @ v) <= 0.0 or \
                not ((v <= upper + CONSTRAINT_TOLERANCE).all() and
                     (v >= lower - CONSTRAINT_TOLERANCE).all()) or \
                G_rate(v) > CONSTRAINT_TOLERANCE:
            return None
        return v

    def _sampled_state(self, q, dq, mass, stamp, params, tau_ext) -> SampledState:
        """The state the condition is imposed at, with its model terms: the measured one,
        or the one predicted command_delay ahead. Computed once per state (prepare), again
        only if the delay, the external torque or the commands sent since have changed."""
        last = self.history.last_stamp()
        key = (stamp, params.command_delay, params.control_period, last,
               None if tau_ext is None else tau_ext.tobytes())
        if self._sampled is not None and self._sampled[0] == key:
            return self._sampled[1]
        if params.command_delay > 0.0:
            limits = params.torque_limit_array
            q_at, dq_at = predict(self.model, q, dq, stamp, params.command_delay, self.history,
                                  params.command_delay, params.control_period, limits, tau_ext)
            state = sampled_state(self.model, q_at, dq_at, params.command_delay)
        else:
            state = sampled_state(self.model, q, dq, 0.0, mass=mass)
        self._sampled = (key, state)
        return state

    def _solve_sampled(self, q, dq, mass, u_nom, stamp, params, tau_ext_hat, gravity):
        """The hold-interval condition and/or the delay predictor (sampled.py)."""
        start = time.perf_counter()
        limits = params.torque_limit_array
        tau_ext = tau_ext_hat if params.interaction_aware and tau_ext_hat is not None else None
        energy = kinetic_energy(dq, mass)
        state = self._sampled_state(q, dq, mass, stamp, params, tau_ext)
        hold = params.control_period if params.hold_condition else 0.0
        # the condition's terms, once, for the solve and whichever of the three below
        terms = condition(state, params.gamma, params.k_max, hold)
        shift = torque_shift(u_nom, tau_ext, gravity)
        sol = solve_sampled(state, u_nom, params.gamma, params.k_max, hold, tau_ext, gravity,
                            terms=terms, shift=shift)
        u, status = sol.torque, sol.status
        condition_at_u, hold_energy = sol.condition, sol.hold_energy
        # the plain condition at u (the safety power's), and the one imposed (psi's)
        plain_at_u = condition_at_u
        boxed = status == "active" and params.solver == "osqp" and np.any(np.abs(u) > limits)
        G, A, c, _ = terms
        if params.torque_rate_limit > 0.0:
            u, status, condition_at_u, hold_energy, plain_at_u = self._rate_limited(
                state, u, status, condition_at_u, hold_energy, u_nom, params, hold, limits,
                stamp, G, A, c, shift)
        elif boxed:
            u, status = self._sampled_box(G, A, c, shift, u_nom, u, hold, limits, state.dq,
                                          state.mass @ state.dq)
            w = u + shift
            condition_at_u, hold_energy = G(w), 0.5 * hold * float(w @ A @ w)
        total = None
        if params.contact_points:
            total = (lambda v: G(v + shift), lambda v: hold * (A @ (v + shift)) + c,
                     lambda v: 0.5 * hold * float((v + shift) @ A @ (v + shift)),
                     (state.q, state.dq, state.inverse_mass, state.mass))
        return FilterResult(
            torque=u, kinetic_energy=energy, k_max=params.k_max, h=params.k_max - energy,
            psi_nominal=-sol.condition_nominal,
            # the energy per second the correction changes over the hold (sampled.py)
            safety_power=plain_at_u - sol.condition_nominal if status != "inactive"
            else 0.0,
            external_power=float(dq @ tau_ext) if tau_ext is not None else 0.0,
            active=status not in ("inactive", "zero_velocity"), status=status,
            solve_time_us=(time.perf_counter() - start) * 1e6, gamma=params.gamma,
            psi=-condition_at_u, predicted_kinetic_energy=state.kinetic_energy,
            command_delay=params.command_delay, hold_energy=hold_energy,
            torque_rate_limit=params.torque_rate_limit), total

    def contact_rows(self, q: np.ndarray, dq: np.ndarray, params: FilterParams,
                     mass_inv: np.ndarray | None = None, tau_ext: np.ndarray | None = None,
                     gravity: np.ndarray | None = None,
                     human_point: np.ndarray | None = None) -> list[ContactRow]:
        """The barrier row of each contact point at (q [rad], dq [rad/s])."""
        if mass_inv is None:
            mass_inv = np.linalg.inv(self.model.mass_matrix(q))
        kinematics, C = self.model.point_kinematics(q, dq, self._frame_ids(params)
                                                    if params is not self.params
                                                    else self._contact_ids)
        drift = -(C @ dq)
        if tau_ext is not None:
            drift = drift + tau_ext
        if gravity is not None:
            drift = drift - gravity
        uncertainty = np.asarray(params.contact_torque_uncertainty, dtype=float)
        return [contact_row(point, J, dJ, p, mass_inv, C, dq, params.gamma, drift,
                            human_point, uncertainty)
                for point, (p, J, dJ) in zip(params.contact_points, kinematics, strict=True)]

    def _with_contact_rows(self, result: FilterResult, total, u_nom, params, tau_ext_hat,
                           gravity, human_point) -> FilterResult:
        """Stack the contact rows on the total-energy condition ``total`` = (G, grad G,
        hold energy or None, (q, dq, D^-1 or None, D) of the state it was imposed at),
        damping only (G(u) <= G(u_nom): the correction adds no energy): the filter's
        answer if it meets every row; else one violated row's closed form if that meets the
        rest; else OSQP with the box and the total condition's tangent planes; if no
        torque meets them all, the most braking torque of the box, flagged."""
        G_energy, grad_total, hold_energy_of, (q_c, dq_c, mass_inv, mass) = total
        # damping only: the correction may not add energy either (G(u) <= G(u_nom) is the
        # safety power <= 0), so the total condition becomes G(u) <= min(0, G(u_nom))
        bound = min(0.0, G_energy(u_nom))

        def G_total(v):
            return G_energy(v) - bound

        tau_ext = tau_ext_hat if params.interaction_aware and tau_ext_hat is not None else None
        if mass_inv is None:
            mass_inv = np.linalg.inv(mass)
        rows = self.contact_rows(q_c, dq_c, params, mass_inv, tau_ext, gravity, human_point)
        limits = params.torque_limit_array
        boxed = params.solver == "osqp"
        u, status = result.torque, result.status

        def meets_all(v) -> bool:
            return G_total(v) <= CONSTRAINT_TOLERANCE and all(r.holds(v) for r in rows) and \
                (not boxed or bool(np.all(np.abs(v) <= limits + CONSTRAINT_TOLERANCE)))

        violated = [r for r in rows if not r.holds(u)]
        if violated:
            candidate = project_onto_row(u_nom, violated[0]) if len(violated) == 1 else None
            if candidate is not None and meets_all(candidate):
                u, status = candidate, "active"
            else:
                u, status = self.stacked_qp(rows, G_total, grad_total, u_nom, u, limits,
                                            mass @ dq_c)
                if u is None:  # no torque found that meets them all: brake
                    u = max_braking_torque(dq_c, limits)
        k = binding(rows)
        w_energy = hold_energy_of(u) if hold_energy_of is not None else result.hold_energy
        return replace(
            result, torque=u, status=status,
            active=status not in ("inactive", "zero_velocity", "disabled"),
            safety_power=G_energy(u) - G_energy(u_nom), psi=-G_energy(u), hold_energy=w_energy,
            contact_point=k, contact_frame=rows[k].frame, contact_energy=rows[k].energy,
            contact_energy_limit=rows[k].limit)

    def stacked_qp(self, rows, G_total, grad_total, u_nom, start, limits, damping,
                   lower=None, closed_form: bool = True):
        """The contact rows, the box, and the total condition G <= 0 by its tangent plane at
        ``start`` (the total condition's own answer: exact for the linear, continuous-time
        G). Where the least change meeting those rows lies in the box it is the answer
        (``project_onto_rows``, exact: the box then binds nowhere, so it is the QP's
        optimum too); else OSQP with the box (``closed_form`` False: OSQP always;
        ``last_stack_solver`` says which answered). The hold's curvature can leave G
        slightly positive at that answer; then a step along the damping direction
        ``-damping`` (= -D dq [Nm]), which lowers the total energy and every contact row's
        energy rate at once, to G = 0 (G is a quadratic along it: the root in closed form).
        Returns (u, 'active'), or (None, status) when OSQP finds no answer ('infeasible') or
        the step leaves the box ('solver_failed'). The box is -limits <= u <= limits, or
        lower <= u <= limits."""
        lower = -limits if lower is None else lower
        point = clip(start, lower, limits)
        grad = grad_total(point)
        offset = float(grad @ point) - G_total(point)
        u = None
        if closed_form:
            live = [r for r in rows if r.live]
            u = project_onto_rows(u_nom, np.array([grad, *(r.r for r in live)]),
                                  np.array([offset, *(r.b for r in live)]))
            if u is not None and not ((u <= limits).all() and (u >= lower).all()):
                u = None  # the box binds: OSQP's
        self.last_stack_solver = "closed_form" if u is not None else "osqp"
        if u is None:
            m = len(rows)
            qp = self._stack_qps.get(m)
            if qp is None:
                qp = self._stack_qps[m] = OsqpEnergyQP(self.model.dof, m, eps=STACK_EPS,
                                                       max_iter=STACK_MAX_ITER,
                                                       check_termination=STACK_CHECK)
            if m:
                qp.set_extra_constraints(np.array([r.r for r in rows]),
                                         np.array([r.b if r.live else np.inf for r in rows]))
            u = qp.solve(grad, u_nom, offset, limits, lower)
        if u is None:
            return None, "infeasible"
        excess = G_total(u)
        if excess <= CONSTRAINT_TOLERANCE:
            return u, "active"
        # G(u - mu d) = excess - mu slope + mu^2 curvature, slope = grad G(u) . d > 0
        d = np.asarray(damping, dtype=float)
        slope = float(grad_total(u) @ d)
        curvature = G_total(u - d) - excess + slope
        if slope <= 0.0:
            return None, "solver_failed"
        if curvature > 1e-12 * slope:
            disc = slope * slope - 4.0 * curvature * excess
            if disc < 0.0:
                return None, "solver_failed"
            mu = (slope - math.sqrt(disc)) / (2.0 * curvature)
        else:
            mu = excess / slope
        u = u - mu * d
        # ndarray.all, not np.any: the module functions' wrappers cost 3 us each here
        if not ((u <= limits + CONSTRAINT_TOLERANCE).all() and
                (u >= lower - CONSTRAINT_TOLERANCE).all()) or \
                G_total(u) > CONSTRAINT_TOLERANCE or not all(r.holds(u) for r in rows):
            return None, "solver_failed"
        return u, "active"


