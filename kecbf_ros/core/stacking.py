"""Several conditions at once: the contact rows (contact_energy.py) stacked on the
total-energy condition, and a convex condition within a torque box, both solved on the
condition's tangent plane.

A condition here is one of conditions.py (``value(u)`` [W], <= 0 holds, and
``gradient(u)``): the paper's, the hold or the rate-limit condition, the strongest in
force; the box is the torque box, or the rate box where the rate limit is modelled.

The stack stays damping-only: the correction may not add energy either, so the total
condition becomes ``G(u) <= min(0, G(u_nom))`` (``Bounded``). The answer is the filter's
own if it meets every row; else one violated row's closed form if that meets the rest;
else the QP of the rows, the box and the total condition's tangent plane
(``solve_on_tangent_planes``: exact in closed form where the box binds nowhere or one row
is live, else OSQP). The hold's curvature can leave G slightly positive at that answer: a
step along the damping direction ``-D dq``, which lowers the total energy and every
contact row's energy rate at once, brings G to 0 (a quadratic along it: the root in
closed form). Where the planes give none (none found there, or the closing step leaves the
box), the exact least change of every condition and row in the box (Clarabel,
boxed.least_change_of), closed the same way. If no torque meets them all, the output gate's
most braking torque (gate.py), flagged, and damping-only as well: it keeps the same bound
on G and brakes the rows as far as that allows.
"""

import math
from typing import NamedTuple

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.boxed import least_change_of
from kecbf_ros.core.compiled import f64, inside
from kecbf_ros.core.conditions import Box, Condition
from kecbf_ros.core.conditions import row as row_condition
from kecbf_ros.core.contact_energy import ContactRow, binding, contact_row, project_onto_row
from kecbf_ros.core.qp import (
    CONSTRAINT_TOLERANCE,
    ROW_SLACK,
    SINGULAR_GRAM,
    Projection,
    QpSolver,
    clip,
)
from kecbf_ros.core.result import FilterResult, FilterStatus

# The closing step's quadratic is a line below this curvature (relative to its slope).
CURVATURE_FLOOR = 1e-12
# A contact row holds at the closing step's answer within this [W].
ROW_TOLERANCE = 1e-6
# The compiled closing step's second piece where there is none (b None says so).
_NO_PIECE = (None, None, 0.0, None, 0.0)
# _loops.plane_step's answers: none on the plane, the closing step's, none from it
_PLANE_STATUS = (FilterStatus.INFEASIBLE, FilterStatus.ACTIVE, FilterStatus.SOLVER_FAILED)


class Bounded(NamedTuple):
    """``condition.value(u) - bound <= 0``: a condition held to a bound [W]."""

    condition: object
    bound: float

    def value(self, u: np.ndarray) -> float:
        return self.condition.value(u) - self.bound

    def gradient(self, u: np.ndarray) -> np.ndarray:
        return self.condition.gradient(u)


class Worst(NamedTuple):
    """The largest of several conditions, ``max_i c_i(u) <= 0``: they all hold. Each
    piece gets its own tangent plane in the QP, and the closing step brings each to 0."""

    pieces: tuple

    def value(self, u: np.ndarray) -> float:
        return max([c.value(u) for c in self.pieces])

    def gradient(self, u: np.ndarray) -> np.ndarray:
        return max(self.pieces, key=lambda c: c.value(u)).gradient(u)


def _tangent_planes(condition, point: np.ndarray) -> list[tuple[np.ndarray, float]]:
    """(gradient, offset) of each piece's tangent plane at ``point``: g . u <= offset."""
    planes = []
    for piece in getattr(condition, "pieces", (condition,)):
        grad = piece.gradient(point)
        planes.append((grad, float(grad.dot(point)) - piece.value(point)))
    return planes


class StackAnswer(NamedTuple):
    """A stacked solve: the torque [Nm] (None: none meets every condition), its status
    (ACTIVE, INFEASIBLE: the QP found none, SOLVER_FAILED: the closing step left the box),
    and the solver that answered ('closed_form' or 'osqp')."""

    torque: np.ndarray | None
    status: FilterStatus
    solver: str


def solve_on_tangent_planes(rows, condition, u_nom: np.ndarray, start: np.ndarray,
                            upper: np.ndarray, damping: np.ndarray, qp: QpSolver,
                            lower: np.ndarray | None = None,
                            closed_form: bool = True) -> StackAnswer:
    """The contact ``rows``, the box ``lower <= u <= upper`` (lower None: -upper) and
    ``condition`` <= 0 by its tangent plane at ``start`` [Nm] (the condition's own answer:
    exact for the linear, continuous-time one), then the closing step along ``-damping``
    (= -D dq [Nm]) where the curvature left it positive. ``closed_form`` False: OSQP
    always (the bench's comparison). Where the closed forms answer (the box binding at
    most one live row), the whole of it in one compiled call where the loops are
    (_loops.plane_step: the same calls, its bits)."""
    lower = -upper if lower is None else lower
    row_r, row_b = (np.array([r.r for r in rows]),
                    np.array([r.b if r.live else np.inf for r in rows])) if rows else (None, None)
    loops, pieces = compiled.loops, _pieces(condition)
    if closed_form and loops is not None and pieces is not None and \
            1 <= len(pieces) <= 2 and len(u_nom) <= loops.MAX_JOINTS:
        first, first_bound = pieces[0]
        second, second_bound = (pieces[1][0].kernel_args(), pieces[1][1]) \
            if len(pieces) == 2 else (_NO_PIECE, 0.0)
        out = np.empty(len(u_nom))
        code = loops.plane_step(
            *first.kernel_args(), first_bound, *second, second_bound,
            f64(row_r), f64(row_b), f64(u_nom), f64(start), f64(lower), f64(upper),
            f64(damping), ROW_SLACK, SINGULAR_GRAM, CONSTRAINT_TOLERANCE, ROW_TOLERANCE,
            CURVATURE_FLOOR, out)
        if code != loops.PLANE_OTHER:
            return StackAnswer(out if code == loops.PLANE_ACTIVE else None,
                               _PLANE_STATUS[code], "closed_form")
    point = clip(start, lower, upper)
    planes = _tangent_planes(condition, point)
    problem = Projection(u_nom, np.array([*(g for g, _ in planes), *(r.r for r in rows)]),
                         np.array([*(b for _, b in planes),
                                   *(r.b if r.live else np.inf for r in rows)]),
                         upper, lower)
    solution = qp.project(problem, closed_form=closed_form)
    if not solution.found:
        return StackAnswer(None, FilterStatus.INFEASIBLE, solution.solver)
    u = _closing_step(rows, condition, solution.x, upper, lower, damping, row_r, row_b)
    status = FilterStatus.ACTIVE if u is not None else FilterStatus.SOLVER_FAILED
    return StackAnswer(u, status, solution.solver)


def _pieces(condition) -> list[tuple[Condition, float]] | None:
    """The condition as (Condition, bound) pieces, max_i c_i(u) - bound_i <= 0, for the
    compiled closing step; None for a form it does not take."""
    pieces = []
    for piece in getattr(condition, "pieces", (condition,)):
        bound = 0.0
        if type(piece) is Bounded:
            piece, bound = piece.condition, float(piece.bound)
        if type(piece) is not Condition:
            return None
        pieces.append((piece, bound))
    return pieces


def _closing_step(rows, condition, u: np.ndarray, upper, lower, damping,
                  R: np.ndarray | None = None,
                  b: np.ndarray | None = None) -> np.ndarray | None:
    """u moved along -damping until the condition holds (each piece's G(u - mu d) is a
    quadratic in mu: excess - mu slope + mu^2 curvature, slope = grad G(u) . d > 0; every
    piece falls along -damping, so a step for one leaves the others lower); None where that
    leaves the box or a row. ``R``, ``b``: the rows stacked (b inf for a void row), where
    the caller has them. Compiled where the loops are (_loops.closing_step: the same steps,
    within rounding); this is the reference."""
    d = np.asarray(damping, dtype=float)
    loops, pieces = compiled.loops, _pieces(condition)
    if loops is not None and pieces is not None and 1 <= len(pieces) <= 2 and \
            len(u) <= loops.MAX_JOINTS:
        first, first_bound = pieces[0]
        second, second_bound = (pieces[1][0].kernel_args(), pieces[1][1]) \
            if len(pieces) == 2 else (_NO_PIECE, 0.0)
        if rows and R is None:
            R, b = np.array([r.r for r in rows]), np.array([r.b if r.live else np.inf
                                                           for r in rows])
        out = np.empty(len(u))
        found = loops.closing_step(
            *first.kernel_args(), first_bound, *second, second_bound,
            f64(u), f64(d), f64(lower), f64(upper), None if R is None else f64(R),
            None if b is None else f64(b), CONSTRAINT_TOLERANCE, ROW_TOLERANCE,
            CURVATURE_FLOOR, out)
        return out if found else None
    excess = condition.value(u)
    for _ in range(len(getattr(condition, "pieces", (condition,))) + 1):
        if excess <= CONSTRAINT_TOLERANCE:
            break
        slope = float(condition.gradient(u).dot(d))
        curvature = condition.value(u - d) - excess + slope
        if slope <= 0.0:
            return None
        if curvature > CURVATURE_FLOOR * slope:
            disc = slope * slope - 4.0 * curvature * excess
            if disc < 0.0:
                return None
            mu = (slope - math.sqrt(disc)) / (2.0 * curvature)
        else:
            mu = excess / slope
        u = u - mu * d
        excess = condition.value(u)
    if excess > CONSTRAINT_TOLERANCE or not inside(u, lower, upper, CONSTRAINT_TOLERANCE) \
            or not all(r.holds(u, ROW_TOLERANCE) for r in rows):
        return None
    return u


def _exact_least_change(rows, condition, u_nom: np.ndarray, box: Box,
                        damping: np.ndarray) -> np.ndarray | None:
    """The least change of u_nom [Nm] meeting every piece of ``condition`` and every live
    row in ``box``, exactly (boxed.least_change_of, Clarabel), then the closing step along
    ``-damping`` for what its tolerance leaves; None where either gives none."""
    pieces = _pieces(condition)
    if pieces is None:
        return None
    conditions = [c._replace(e=c.e - bound) for c, bound in pieces]
    conditions += [row_condition(r.r, r.b, r.frame) for r in rows if r.live]
    u = least_change_of(conditions, u_nom, box)
    if u is None:
        return None
    return _closing_step(rows, condition, u, box.upper, box.lower, damping)


def rows_at(model, frame_ids, q: np.ndarray, dq: np.ndarray, params,
            mass_inv: np.ndarray, tau_ext: np.ndarray | None = None,
            gravity: np.ndarray | None = None,
            human_point: np.ndarray | None = None) -> list[ContactRow]:
    """The barrier row of each of ``params.contact_points`` (at the model's frames
    ``frame_ids``) at (q [rad], dq [rad/s]); mass_inv D^-1; tau_ext, gravity [Nm] or None;
    human_point [m] (None: each point's own motion)."""
    kinematics, C = model.point_kinematics(q, dq, frame_ids)
    drift = -C.dot(dq)
    if tau_ext is not None:
        drift = drift + tau_ext
    if gravity is not None:
        drift = drift - gravity
    uncertainty = np.asarray(params.contact_torque_uncertainty, dtype=float)
    return [contact_row(point, J, dJ, p, mass_inv, C, dq, params.gamma, drift,
                        human_point, uncertainty)
            for point, (p, J, dJ) in zip(params.contact_points, kinematics, strict=True)]


def with_contact_rows(result: FilterResult, main, plain, at, rows: list[ContactRow],
                      u_nom: np.ndarray, boxed_nominal: np.ndarray, box: Box, applied,
                      qp: QpSolver):
    """``result`` with the contact ``rows`` stacked on the energy condition ``main`` (the
    strongest one in force: the rate-limit condition where the rate limit is modelled),
    imposed at ``at`` (with its ``dq`` [rad/s] and ``mass`` D [kg m^2]), inside ``box``
    (the rate box where modelled), damping only (module docstring); ``plain``: the energy
    condition without the rate reserve (the safety power's); ``applied(u)``: the torque
    the robot applies of a command; ``boxed_nominal``: u_nom clipped to the torque box
    (what the robot would apply of it, the safety power's reference). Returns (the
    result, the live rows as conditions for the gate): ``result`` is this step's own,
    completed in place (``dataclasses.replace``'s copy cost four times the assignments)."""
    # damping only: the plain energy condition no higher than at the nominal (the safety
    # power <= 0), and the strongest condition in force (the rate limit's) met
    safety = plain if plain is not None else main
    at_nominal = safety.value(applied(boxed_nominal))
    bounded = Bounded(safety, min(0.0, at_nominal))
    if safety is not main:
        bounded = Worst((bounded, main))
    u, status = result.torque, result.status

    def meets_all(v) -> bool:
        return bounded.value(v) <= CONSTRAINT_TOLERANCE and all(r.holds(v) for r in rows) \
            and box.contains(v, CONSTRAINT_TOLERANCE)

    violated = [r for r in rows if not r.holds(u)]
    if violated:
        candidate = project_onto_row(u_nom, violated[0]) if len(violated) == 1 else None
        if candidate is not None and meets_all(candidate):
            u, status = candidate, FilterStatus.ACTIVE
        else:
            damping = at.mass.dot(at.dq)
            u, status, _ = solve_on_tangent_planes(rows, bounded, u_nom, u, box.upper,
                                                   damping, qp, box.lower)
            if u is None:  # the exact least change, where the planes found none
                u = _exact_least_change(rows, bounded, u_nom, box, damping)
                status = FilterStatus.ACTIVE
                if u is not None and not meets_all(u):
                    u = None
            if u is None:  # none found that meets them all: the gate's most braking
                u = np.full_like(result.torque, np.nan)  # no candidate: the gate's fallback
                status = FilterStatus.SOLVER_FAILED
            else:
                u = box.clip(u)  # within CONSTRAINT_TOLERANCE of it already
    k = binding(rows)
    live = tuple(row_condition(r.r, r.b, r.frame) for r in rows if r.live)
    applied_u, binding_row = applied(u), rows[k]
    result.torque, result.status, result.active = u, status, status.acts
    result.safety_power = safety.value(applied_u) - at_nominal
    result.psi = -main.value(applied_u)
    result.contact_point, result.contact_frame = k, binding_row.frame
    result.contact_energy, result.contact_energy_limit = binding_row.energy, binding_row.limit
    return result, live
