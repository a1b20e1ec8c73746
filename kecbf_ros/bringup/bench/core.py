"""What one filter step costs, without ROS: the core per configuration, and the stacked QP
alone (the rows' closed form against OSQP on the same problems)."""

import time

import numpy as np

from kecbf_ros.contract import PANDA_HOME
from kecbf_ros.core.contact_energy import ContactPoint
from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
from kecbf_ros.core.robot_model import ArmModel

FILTER_VARIANTS = {
    "closed_form": dict(solver="closed_form"),  # the paper's
    "osqp": dict(solver="osqp"),
    "closed_form_hold": dict(solver="closed_form", hold_condition=True),
    # the node's default: the hold condition and the rate limit's condition (random states
    # one after the other: the applied torque is a random walk's, the reserve often binds)
    "closed_form_hold_rate_limit": dict(solver="closed_form", hold_condition=True,
                                        torque_rate_limit=1000.0),
    "closed_form_hold_delay_2ms": dict(solver="closed_form", hold_condition=True,
                                       command_delay=0.002),
    # total + two contact rows (TCP, elbow) + the box: the stacked QP of contact_energy.py
    "osqp_hold_2_contacts": dict(solver="osqp", hold_condition=True, contact_points=(
        ContactPoint("panda_hand_tcp", 0.01), ContactPoint("panda_link4", 0.005))),
}


def compute_all_terms_us(model: ArmModel, samples: int) -> float:
    """Pinocchio's computeAllTerms (D, C dq, g, the Jacobians) on the Panda [us], the
    median of ``samples`` calls at random states: the reference the filter's step is
    measured against, in the same process."""
    import pinocchio as pin

    rng = np.random.default_rng(2)
    times = []
    for _ in range(samples):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
        dq = rng.normal(size=7)
        start = time.perf_counter()
        pin.computeAllTerms(model.model, model.data, q, dq)
        times.append((time.perf_counter() - start) * 1e6)
    return float(np.median(times))


def _node_defaults(k_max: float) -> FilterParams:
    from kecbf_ros.bringup.bench.cycle_math import default_params

    return default_params().with_changes(k_max=k_max)


def filter_latency(samples: int) -> dict:
    """Wall time of EnergyFilter.step (mass matrix + solve) [us], active constraint; each
    p50 also over Pinocchio's computeAllTerms timed in the same process
    (``over_compute_all_terms``). Returns (figures per variant, computeAllTerms [us])."""
    model = ArmModel()
    rng = np.random.default_rng(0)
    out = {}
    variants = {"node_defaults": None, **FILTER_VARIANTS}
    for name, variant in variants.items():
        params = _node_defaults(0.05) if variant is None else \
            FilterParams.paper(k_max=0.05, **variant)
        core = EnergyFilter(model, params)
        core.warm_up()  # as the filter cycle does at start: no step builds a QP workspace
        times, active = [], 0
        for k in range(samples):
            q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
            dq = rng.normal(size=7)
            u_nom = 5.0 * dq + rng.normal(size=7)  # pushes energy in: the constraint acts
            start = time.perf_counter()
            result = core.step(q, dq, u_nom, k * 1e-3)
            times.append((time.perf_counter() - start) * 1e6)
            active += int(result.active)
        t = np.array(times)
        out[name] = {"fraction_active": active / samples,
                       "p50_us": float(np.percentile(t, 50)),
                       "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}
    # the node's default on a smooth motion, where the rate box seldom binds and the
    # rate-limit condition's closed form answers (random states take OSQP's path)
    core = EnergyFilter(model, FilterParams.paper(**FILTER_VARIANTS["closed_form_hold_rate_limit"]))
    core.warm_up()
    times, active = [], 0
    for k in range(samples):
        q = np.array(PANDA_HOME) + 0.1 * np.sin(k * 1e-3)
        dq = np.full(7, 0.5) * np.cos(k * 1e-3)
        start = time.perf_counter()
        result = core.step(q, dq, 5.0 * dq, k * 1e-3)
        times.append((time.perf_counter() - start) * 1e6)
        active += int(result.active)
    t = np.array(times)
    out["closed_form_hold_rate_limit_smooth"] = {
        "fraction_active": active / samples, "p50_us": float(np.percentile(t, 50)),
        "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}
    reference = compute_all_terms_us(model, max(samples, 1000))
    for figures in out.values():
        figures["over_compute_all_terms"] = round(figures["p50_us"] / reference, 2)
    return out, reference


def stacked_qp_latency(samples: int) -> dict:
    """The stacked QP alone [us]: the total condition with the hold (K_max binding), two
    contact rows (TCP, elbow) whose limits are 80 % of their energies now (binding), the
    box. The model terms (Jacobians, D^-1, the rows) are outside the timing. Each problem
    is solved as the filter does (the rows' closed form where the box does not bind, else
    OSQP: ``solvers`` counts which answered) and with OSQP alone (``osqp_only``), in
    alternating order; ``max_diff_to_osqp_Nm`` is the largest difference of the answers."""
    from kecbf_ros.core.qp import QpSolver
    from kecbf_ros.core.sampled import condition, sampled_state, solve_sampled
    from kecbf_ros.core.stacking import Bounded, solve_on_tangent_planes

    model = ArmModel()
    base = FilterParams.paper(
        solver="osqp", hold_condition=True,
        contact_points=FILTER_VARIANTS["osqp_hold_2_contacts"]["contact_points"])
    core, qp = EnergyFilter(model, base), QpSolver(model.dof)
    limits = np.asarray(base.torque_limits)
    rng = np.random.default_rng(1)
    times = {True: [], False: []}
    statuses, solvers, diffs = [], [], []
    while len(statuses) < samples:
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
        dq = rng.normal(size=7) * 0.5
        u_nom = 5.0 * dq + rng.normal(size=7)
        state = sampled_state(model, q, dq)
        energies = [r.energy for r in core.contact_rows(q, dq, base, state.inverse_mass)]
        if min(energies) <= 0.0:
            continue
        params = base.with_changes(
            k_max=0.9 * state.kinetic_energy,
            contact_points=tuple(ContactPoint(p.frame, 0.8 * e)
                                 for p, e in zip(base.contact_points, energies, strict=True)))
        total = condition(state, params.gamma, params.k_max,
                          params.control_period).on_command(np.zeros(7))
        rows = core.contact_rows(q, dq, params, state.inverse_mass)
        bounded = Bounded(total, min(0.0, total.value(u_nom)))
        # from the total condition's own answer, as the filter does
        first = solve_sampled(state, u_nom, params.gamma, params.k_max,
                              params.control_period).torque
        answers = {}
        for closed_form in (True, False) if len(statuses) % 2 else (False, True):
            start = time.perf_counter()
            u, status, solver = solve_on_tangent_planes(rows, bounded, u_nom, first, limits,
                                                        state.mass @ dq, qp,
                                                        closed_form=closed_form)
            times[closed_form].append((time.perf_counter() - start) * 1e6)
            answers[closed_form] = u
            if closed_form:
                statuses.append(str(status))
                solvers.append(solver)
        if answers[True] is not None and answers[False] is not None:
            diffs.append(float(np.max(np.abs(answers[True] - answers[False]))))

    def figures(t):
        t = np.array(t)
        return {"p50_us": float(np.percentile(t, 50)), "p99_us": float(np.percentile(t, 99)),
                "max_us": float(t.max())}

    return {"samples": samples, **figures(times[True]),
            "statuses": {s: statuses.count(s) for s in sorted(set(statuses))},
            "solvers": {s: solvers.count(s) for s in sorted(set(solvers))},
            "osqp_only": figures(times[False]),
            "max_diff_to_osqp_Nm": max(diffs, default=None)}
