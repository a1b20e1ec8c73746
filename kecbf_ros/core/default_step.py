"""The node's default step after its model terms, in one compiled call where it is common.

With the node's defaults (the hold condition, the robot's torque-rate limit modelled,
gravity compensated by the robot, no delay, no contact point) nineteen steps in twenty
take the same path through four modules: the hold condition's projection
(``sampled.solve_sampled``), kept because the rate-limit condition holds at what the robot
applies of it (``rate_limit.solve_rate_limited``'s first return), clipped into the torque
box, its safety power (``EnergyFilter._solve_sampled``) and the output gate's check
(``gate.gate``: finite, boxed, the condition held at the applied torque). ``_loops.c``'s
``hold_rate_step`` makes those same operations, in the same order, in one call, some
forty numpy and Python calls fewer, so the same result to the bit (test_default_step).
Anything else (the rate-limit condition's own solve, an infeasible hold, a number the gate
would not pass) returns None here, and the modules' path answers, the gate's fallback
included: this is a shortcut through the common case, never a second filter.
"""

import time

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.boxed import GATE_TOLERANCE
from kecbf_ros.core.compiled import f64
from kecbf_ros.core.continuous import ZERO_VELOCITY
from kecbf_ros.core.qp import CONSTRAINT_TOLERANCE, QUADRIC_STEPS, QUADRIC_TOLERANCE
from kecbf_ros.core.result import FilterResult, FilterStatus

_STATUSES = (FilterStatus.INACTIVE, FilterStatus.ACTIVE, FilterStatus.SATURATED)


def applies(params, tau_ext: np.ndarray | None, dof: int) -> bool:
    """The compiled path serves this step's configuration (FilterParams): the hold and the
    rate-limit conditions, gravity the robot's, no delay, no external torque used, no
    contact point, the loops built."""
    loops = compiled.loops
    return loops is not None and dof <= loops.MAX_JOINTS and params.hold_condition and \
        params.torque_rate_limit > 0.0 and params.command_delay == 0.0 and \
        params.gravity_compensated and tau_ext is None and not params.contact_points


def solve(state, u_nom: np.ndarray, params, applied, stamp: float,
          start: float) -> FilterResult | None:
    """The step's FilterResult where the common path answers it, else None. ``state``
    (sampled.SampledState, measured: no horizon) as ``EnergyFilter._solve_sampled`` has
    it; ``applied`` (rate_limit.AppliedTorque) the robot's applied torque; stamp [s] of the
    state; start: ``time.perf_counter()`` when the solve began (the result's solve time)."""
    rate, period = params.torque_rate_limit, params.control_period
    lower, upper = applied.box(rate, period, params.torque_limit_array, stamp)
    torque_box = params.torque_box
    energy = state.kinetic_energy
    u = np.array(u_nom, dtype=float)
    code, g0, at_u, hold_energy, safety_power, gate_value = compiled.loops.hold_rate_step(
        f64(state.inverse_mass), float(period), f64(state.coriolis), params.gamma,
        params.k_max, energy, f64(state.dq), f64(applied.torque),
        params.rate_reserve_fraction * rate, period, ZERO_VELOCITY, lower, upper,
        torque_box.lower, torque_box.upper, QUADRIC_TOLERANCE, QUADRIC_STEPS,
        CONSTRAINT_TOLERANCE, GATE_TOLERANCE, u)
    if code < 0:
        return None
    status = _STATUSES[code]
    return FilterResult(
        torque=u, kinetic_energy=energy, k_max=params.k_max, h=params.k_max - energy,
        psi_nominal=-g0, safety_power=safety_power, external_power=0.0,
        active=status.acts, status=status,
        solve_time_us=(time.perf_counter() - start) * 1e6, gamma=params.gamma, psi=-at_u,
        predicted_kinetic_energy=energy, command_delay=params.command_delay,
        hold_energy=hold_energy, torque_rate_limit=rate, condition_value=gate_value)
