"""The paper's filter: the kinetic-energy CBF in continuous time, on its own.

Califano, Logmans, Roozing, "Limiting Kinetic Energy through Control Barrier Functions:
Analysis and Experimental Validation". For a torque-controlled arm

    D(q) ddq + C(q, dq) dq + g(q) = u + tau_ext

the kinetic energy is ``K = 1/2 dq^T D(q) dq`` and, by the skew symmetry of ``dD - 2C``,
``dK/dt = dq^T (u + tau_ext - g)``. The barrier ``h = K_max - K`` with ``alpha(h) = gamma h``
asks ``dh/dt + gamma h >= 0``, a condition linear in the torque:

    Psi(u) = dq^T g - dq^T u - dq^T tau_ext_hat + gamma h >= 0

(``tau_ext_hat = 0`` interaction-agnostic, ``J^T F_ext_hat`` interaction-aware; ``g = 0``
when the robot compensates gravity, as the FCI does). The filter is the least change:

    u = argmin ||u - u_nom||^2  s.t.  Psi(u) >= 0,  |u_i| <= limit_i

In closed form ``u = u_nom + dq Psi(u_nom) / ||dq||^2`` when ``Psi(u_nom) < 0``, else
``u = u_nom`` (minimally invasive), where that lies in the torque box; where the box binds
the exact boxed least change (boxed.py) or OSQP (``solver: osqp``). The correction only
removes power, ``P_safe = dq^T (u - sat(u_nom)) <= 0`` (Theorem 1: damping only; sat the
box's clip, what the robot would apply of the nominal), and a constant unmodelled
inflow ``P_ext`` leaves a steady error ``K - K_max = P_ext / gamma`` (Theorem 2).

What a digital robot adds to this (a torque held for a period, applied late, rate-limited)
is in ``sampled.py`` and ``rate_limit.py``; with those off the filter is exactly this.
"""

import time

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.boxed import GATE_TOLERANCE, least_change
from kecbf_ros.core.compiled import f64
from kecbf_ros.core.conditions import Condition, linear
from kecbf_ros.core.params import FilterParams
from kecbf_ros.core.qp import OsqpEnergyQP, max_braking_torque
from kecbf_ros.core.result import FilterResult, FilterStatus

# Below this joint speed [rad/s] the condition no longer depends on u (dq ~ 0), so the
# nominal passes: at zero velocity no torque can add energy.
ZERO_VELOCITY = 1e-9


def kinetic_energy(dq: np.ndarray, mass_matrix: np.ndarray) -> float:
    """K = 1/2 dq^T D dq [J]. In numpy, not compiled.half_quadratic: the power-injection
    experiment (K_max 0, the rate limiter's chatter) turns a last-bit change of K into
    6 % of its steady figures, so the paper's path keeps numpy's rounding."""
    return 0.5 * float(dq.dot(mass_matrix).dot(dq))


def solve_energy_cbf(
    dq: np.ndarray,
    mass_matrix: np.ndarray,
    u_nom: np.ndarray,
    params: FilterParams,
    tau_ext_hat: np.ndarray | None = None,
    gravity: np.ndarray | None = None,
    qp: OsqpEnergyQP | None = None,
) -> FilterResult:
    """One step of the paper's filter.

    dq: joint velocities [rad/s], shape (n,); mass_matrix: D(q) [kg m^2], shape (n, n);
    u_nom: nominal torque [Nm], shape (n,), gravity excluded when the robot compensates it;
    tau_ext_hat: external joint torque estimate [Nm], shape (n,), used when
    ``params.interaction_aware``; gravity: g(q) [Nm], used when not ``gravity_compensated``;
    qp: the OSQP problem to reuse with ``solver`` 'osqp' (built on first use otherwise).
    """
    return solve_with_condition(dq, mass_matrix, u_nom, params, tau_ext_hat, gravity, qp)[0]


def solve_with_condition(dq, mass_matrix, u_nom, params, tau_ext_hat=None, gravity=None,
                         qp=None) -> tuple[FilterResult, Condition, float | None]:
    """``solve_energy_cbf``'s result, the condition it imposed, ``-Psi(u) <= 0`` [W] in
    the one form (conditions.py), its terms computed once, and where the compiled closed
    form answered and its answer passes the output gate's check (in the box by
    construction, so finite; the condition's value at it <= GATE_TOLERANCE, as the gate
    values it), that value [W], else None: the gate need not check it again."""
    start = time.perf_counter()
    n = dq.shape[0]
    limits = params.torque_limit_array
    energy = kinetic_energy(dq, mass_matrix)
    h = params.k_max - energy
    # the powers of what is absent are 0 (no products of zeros computed)
    external_power = float(dq.dot(np.asarray(tau_ext_hat, dtype=float))) \
        if params.interaction_aware and tau_ext_hat is not None else 0.0
    gravity_power = 0.0 if params.gravity_compensated or gravity is None else \
        float(dq.dot(np.asarray(gravity)))
    # Psi(u) = offset - dq^T u; the condition in the one form is -Psi(u) <= 0
    offset = gravity_power - external_power + params.gamma * h
    box = params.torque_box
    condition = linear(dq, offset)

    def answer(u, status, psi_nominal, safety_power, psi, checked=None):
        return FilterResult(
            torque=u, kinetic_energy=energy, k_max=params.k_max, h=h,
            psi_nominal=psi_nominal, safety_power=safety_power, external_power=external_power,
            active=status.acts, status=status,
            solve_time_us=(time.perf_counter() - start) * 1e6, gamma=params.gamma, psi=psi,
        ), condition, checked

    loops = compiled.loops
    if loops is not None and params.enabled and params.solver == "closed_form" and \
            n <= loops.MAX_JOINTS:
        # the inactive and closed-form answers in one call, numpy's bits (test_loops);
        # the rest (at rest, infeasible, the box binding) below
        u = np.empty(n)
        code, psi_nominal, safety_power, psi, value = loops.paper_closed_form(
            f64(dq), f64(u_nom), box.lower, box.upper, offset, ZERO_VELOCITY**2, u)
        if code != loops.PAPER_OTHER:
            return answer(u, FilterStatus.INACTIVE if code == loops.PAPER_INACTIVE
                          else FilterStatus.ACTIVE, psi_nominal, safety_power, psi,
                          value if value <= GATE_TOLERANCE else None)
    psi_nominal = offset - float(dq.dot(u_nom))
    # the safety power is counted from what the robot would apply of the nominal: boxed
    applied_nominal = box.clip(u_nom)

    def result(u, status: FilterStatus):
        u = np.asarray(u, dtype=float)
        return answer(u, status, psi_nominal, float(dq.dot(u - applied_nominal)),
                      offset - float(dq.dot(u)))

    if not params.enabled:
        return result(box.clip(u_nom), FilterStatus.DISABLED)
    speed_sq = float(dq.dot(dq))
    if speed_sq < ZERO_VELOCITY**2:  # no torque adds energy: the nominal, boxed
        u = box.clip(u_nom)
        return result(u, FilterStatus.ZERO_VELOCITY if (u == u_nom).all()
                      else FilterStatus.SATURATED)
    inside = box.contains(u_nom)
    if psi_nominal >= 0.0 and inside:
        return result(u_nom.copy(), FilterStatus.INACTIVE)
    # The largest Psi reachable inside the box: offset + sum(limit |dq|).
    if offset + float(limits.dot(np.abs(dq))) < 0.0:
        return result(max_braking_torque(dq, limits), FilterStatus.INFEASIBLE)
    if params.solver == "closed_form":
        if psi_nominal < 0.0:
            u = u_nom + dq * (psi_nominal / speed_sq)  # the paper's closed form
            if box.contains(u):
                return result(u, FilterStatus.ACTIVE)
        # the box binds: the exact boxed least change (boxed.py)
        u, how = least_change(condition, u_nom, box)
        return result(u, _STATUS_OF[how])
    if psi_nominal >= 0.0:  # inside the condition, outside the box: clipped keeps it
        return result(box.clip(u_nom), FilterStatus.SATURATED)
    u = (qp or OsqpEnergyQP(n)).solve(dq, u_nom, offset, limits)
    if u is None:
        return result(max_braking_torque(dq, limits), FilterStatus.SOLVER_FAILED)
    return result(u, FilterStatus.ACTIVE)


# boxed.least_change's answers as statuses
_STATUS_OF = {"inside": FilterStatus.INACTIVE, "saturated": FilterStatus.SATURATED,
              "active": FilterStatus.ACTIVE, "infeasible": FilterStatus.INFEASIBLE}
