"""The filter's quadratic programs: the least change of a torque that meets linear rows
within a box, and the box torque that makes a convex quadratic smallest.

One call, ``QpSolver.project(Projection, accuracy)``, answers the first kind with an
explicit ``Solution`` (the torque or None, which solver answered, its status): exactly in
closed form where the box binds nowhere (``project_onto_rows``: the KKT point of one active
set) or where one row is live (boxed.py's least change of a linear condition: the
multiplier's breakpoints; a rate-limited robot's tangent plane, whose rate box binds), else
with OSQP. The second kind, and every boxed least change of one condition, is
boxed.py's. The convex quadric's projection (the hold condition's) is exact too:
``project_onto_quadric``, its loop compiled (compiled.py).

OSQP is driven through its compiled solver object (``OSQP._solver``: update_data_vec,
update_data_mat, solve) rather than the Python wrapper's ``update``/``solve``: the
wrapper's checks and result namespaces cost several times the solve of a 7-variable
problem. osqp is pinned (constraints.txt), and test_energy_filter compares these calls
with the public wrapper's answers. Each workspace is built once per problem shape and
accuracy and updated in place (its sparsity pattern never changes), osqp imported with
the first (``QpSolver.warm_up`` builds them before a robot's first step); never trust
``x`` without checking it meets the rows.
"""

import math
from dataclasses import dataclass
from functools import cache
from itertools import combinations
from typing import NamedTuple

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.boxed import least_change
from kecbf_ros.core.compiled import f64 as _f64
from kecbf_ros.core.conditions import Box, linear
from kecbf_ros.core.linalg import eigh
from kecbf_ros.errors import InvalidInput

# Slack [W] allowed on a condition when checking a numerical solver's answer: the gate's
# (boxed.GATE_TOLERANCE), 1e-9 J over a 1 ms hold.
CONSTRAINT_TOLERANCE = 1e-6
# project_onto_quadric: the multiplier's root is taken within this share of the condition's
# value at the nominal (1e-9 of it, or of 1 W: far inside CONSTRAINT_TOLERANCE), in at
# most QUADRIC_STEPS safeguarded Newton steps (a handful converge it; the bracket's
# bisection halves its width each of the rest, so 60 reach float64's resolution).
QUADRIC_TOLERANCE = 1e-9
QUADRIC_STEPS = 60
# A Gram matrix this close to singular (its determinant against the product of its
# diagonal) has dependent rows: the active set is skipped (another one has the minimiser).
SINGULAR_GRAM = 1e-12
# The other rows' slack in project_onto_rows, relative to 1 + |b| [W].
ROW_SLACK = 1e-9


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


class OsqpSettings(NamedTuple):
    """OSQP's tolerance (absolute and relative), iteration cap and how often it checks
    termination; every answer is polished (exact on its active set)."""

    eps: float
    max_iter: int
    check_termination: int


# The paper's QP (one row and the box): tight, it has the time.
EXACT = OsqpSettings(1e-10, 20000, 25)
# The stacked rows: the cap bounds a step's time (a problem OSQP cannot solve within it
# ends in braking); polishing makes the answer exact on its active set anyway
# (docs/benchmarks.md: iterations and answers).
STACKED = OsqpSettings(1e-4, 2000, 10)


@dataclass(frozen=True)
class Projection:
    """min ||x - x_nom||^2 s.t. R x <= b and lower <= x <= upper: R shape (m, n), m >= 1;
    a row with b = inf is void (it never binds); ``lower`` None: -upper."""

    x_nom: np.ndarray
    R: np.ndarray
    b: np.ndarray
    upper: np.ndarray
    lower: np.ndarray | None = None


@dataclass(frozen=True)
class Solution:
    """What a solve found: ``x`` (None: nothing that meets the rows), the solver that
    answered ('closed_form' or 'osqp') and its status text."""

    x: np.ndarray | None
    solver: str
    status: str

    @property
    def found(self) -> bool:
        return self.x is not None


class QpSolver:
    """The OSQP workspaces of one filter, by problem shape and accuracy, behind one call."""

    def __init__(self, dof: int):
        self.dof = dof
        self._projections: dict[tuple[int, OsqpSettings], OsqpEnergyQP] = {}

    def workspace(self, extra_rows: int, accuracy: OsqpSettings) -> "OsqpEnergyQP":
        qp = self._projections.get((extra_rows, accuracy))
        if qp is None:
            qp = self._projections[(extra_rows, accuracy)] = OsqpEnergyQP(
                self.dof, extra_rows, eps=accuracy.eps, max_iter=accuracy.max_iter,
                check_termination=accuracy.check_termination)
        return qp

    def warm_up(self, contact_rows: int = 0, paper_qp: bool = False) -> None:
        """Every workspace a filter with ``contact_rows`` contact points can ask for, built
        now (the first one imports osqp): the paper's QP (EXACT) where ``paper_qp`` (the
        solver 'osqp'), and the plane or two planes (the energy condition and the rate
        limit's) stacked with the rows. A plane alone never needs one (it is answered
        exactly), so a filter without either never imports osqp. A workspace built early
        is the one a first use would build: the answers do not change."""
        if paper_qp:
            self.workspace(0, EXACT)
        if contact_rows:
            self.workspace(contact_rows, STACKED)
            self.workspace(contact_rows + 1, STACKED)

    def project(self, problem: Projection, accuracy: OsqpSettings = STACKED,
                closed_form: bool = True) -> Solution:
        """The projection: in closed form when its answer lies in the box (then it is the
        QP's optimum: the box binds nowhere) or one row is live (exact in the box), else
        OSQP's checked answer. ``closed_form`` False: OSQP always (the bench's
        comparison)."""
        lower = -problem.upper if problem.lower is None else problem.lower
        if closed_form:
            live = problem.b != math.inf  # ~np.isposinf, without its Python wrapper
            count = int(np.count_nonzero(live))
            if 1 <= count <= 3:  # the closed form's sizes
                R, b = (problem.R, problem.b) if count == len(live) else \
                    (problem.R[live], problem.b[live])
                x = project_onto_rows(problem.x_nom, R, b)
                if x is not None and compiled.inside(x, lower, problem.upper):
                    return Solution(x, "closed_form", "solved")
                if count == 1:
                    return _one_row_in_box(problem.x_nom, R[0], float(b[0]),
                                           Box(lower, problem.upper))
        qp = self.workspace(len(problem.b) - 1, accuracy)
        if qp.extra_rows:
            qp.set_extra_constraints(problem.R[1:], problem.b[1:])
        x = qp.solve(problem.R[0], problem.x_nom, float(problem.b[0]), problem.upper,
                     problem.lower)
        return Solution(x, "osqp", qp.last_status)


def _one_row_in_box(x_nom: np.ndarray, r: np.ndarray, b: float, box: Box) -> Solution:
    """min ||x - x_nom||^2 s.t. r x <= b in the box, exactly (boxed.least_change: the
    multiplier's breakpoints); no x where no box torque meets the row."""
    x, how = least_change(linear(r, b), x_nom, box)
    if how == "infeasible" or not compiled.all_finite(x):  # none, or not finite terms
        return Solution(None, "closed_form", "infeasible")
    return Solution(x, "closed_form", "solved")


class OsqpEnergyQP:
    """``min ||u - u_nom||^2`` s.t. ``dq^T u <= offset`` (Psi(u) >= 0), the box
    ``-limit <= u <= limit`` (or ``box_lower <= u <= limit``), and optional further rows
    ``G u <= b``: built once and updated in place. The dq row stays structurally dense so
    the sparsity pattern never changes between updates."""

    def __init__(self, dof: int, extra_rows: int = 0, eps: float = EXACT.eps,
                 max_iter: int = EXACT.max_iter,
                 check_termination: int = EXACT.check_termination):
        # imported here: most runs never build a workspace, and osqp's scipy.sparse is a
        # tenth of a second of a process's start (EnergyFilter.warm_up builds them early)
        import osqp
        import scipy.sparse as sp

        self.dof, self.extra_rows = dof, extra_rows
        rows = 1 + dof + extra_rows
        pattern = np.zeros((rows, dof))
        pattern[0, :] = 1.0
        pattern[1 : 1 + dof, :] = np.eye(dof)
        pattern[1 + dof :, :] = 1.0
        a_pattern = sp.csc_matrix(pattern)
        # where each of A's stored values sits in the dense rows (CSC order)
        self._data_index = a_pattern.indices * dof + \
            np.repeat(np.arange(dof), np.diff(a_pattern.indptr))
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
        self._answered = (int(osqp.SolverStatus.OSQP_SOLVED),
                          int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))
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
                               A_x=self._a_values.take(self._data_index),
                               A_i=None)
        solver.solve()
        info = solver.info
        self.last_status = info.status
        # Trust x only when it satisfies the rows (status alone may say "solved inaccurate");
        # a NaN fails both comparisons. One product checks every row (the box rows are u).
        if info.status_val not in self._answered:
            return None
        u = np.array(solver.solution.x, dtype=float)
        rows = self._a_values.dot(u)
        if not compiled.inside(rows, lower, upper, CONSTRAINT_TOLERANCE):
            return None
        return u.clip(lower[1 : 1 + n], limits)


# --- exact projections --------------------------------------------------------------------
def project_onto_quadric(x_nom: np.ndarray, P: np.ndarray, c: np.ndarray, offset: float,
                         g0: float) -> tuple[np.ndarray, bool] | None:
    """argmin ||x - x_nom||^2 s.t. q(x) = 1/2 x^T P x + c^T x - offset <= 0, given
    q(x_nom) = g0 > 0: (x, True), or (argmin q, False) when even that violates it; None
    where P is not positive definite.

    The minimiser is ``x(lam) = (I + lam P)^-1 (x_nom - lam c)`` with the multiplier
    ``lam >= 0`` the root of the decreasing, convex ``q(x(lam))``, found by a safeguarded
    Newton iteration (a handful of steps): compiled (compiled.py) in Cholesky factors of
    ``I + lam P``, else, and where those fail, ``project_in_eigenbasis`` (the reference)."""
    loops = compiled.loops
    if loops is not None:
        out = np.empty(len(x_nom))
        rc = loops.project_onto_quadric(_f64(x_nom), _f64(P), _f64(c), float(offset),
                                        float(g0), QUADRIC_TOLERANCE, QUADRIC_STEPS, out)
        if rc in (0, 1):
            return out, bool(rc)
    eigenvalues, V = eigh(P)
    if not eigenvalues[0] > 0.0:
        return None
    return project_in_eigenbasis(x_nom, eigenvalues, V, c, offset, g0)


def project_in_eigenbasis(x_nom: np.ndarray, p: np.ndarray, V: np.ndarray, c: np.ndarray,
                          offset: float, g0: float) -> tuple[np.ndarray, bool]:
    """``project_onto_quadric`` for P = V diag(p) V^T positive definite, in its eigenbasis
    (the compiled loop's reference)."""
    n_t, c_t = V.T.dot(x_nom), V.T.dot(c)
    if -0.5 * float(c_t.dot(c_t / p)) - offset > 0.0:  # even argmin q violates it
        return V.dot(-c_t / p), False
    # Newton from lam = 0, where q > 0: on a convex decreasing q(x(lam)) each step lands at
    # or before the root, so it converges from one side; a bracket guards the rest
    tol = QUADRIC_TOLERANCE * max(1.0, abs(g0))
    lo, hi, lam = 0.0, math.inf, 0.0
    kc = c_t + p * n_t
    # in Python floats: a handful of steps over n numbers, where numpy's per-call overhead
    # (about 14 calls a step) cost 4x the arithmetic
    terms = list(zip(p.tolist(), n_t.tolist(), c_t.tolist(), kc.tolist(), strict=True))
    for _ in range(QUADRIC_STEPS):
        g, slope, w = -offset, 0.0, []
        for p_i, n_i, c_i, kc_i in terms:
            d_i = 1.0 + lam * p_i
            w_i = (n_i - lam * c_i) / d_i
            g += 0.5 * p_i * w_i * w_i + c_i * w_i
            slope -= (p_i * w_i + c_i) * kc_i / (d_i * d_i)
            w.append(w_i)
        if abs(g) <= tol:  # on the boundary, to rounding
            return V.dot(np.array(w)), True
        if g > 0.0:
            lo = lam
        else:
            hi = lam
        step = lam - g / slope if slope < 0.0 else math.inf
        if not lo < step < hi:
            step = 0.5 * (lo + hi) if math.isfinite(hi) else max(2.0 * lo, 1.0)
        lam = step
    if not math.isfinite(hi):  # no feasible multiplier seen: argmin q
        return V.dot(-c_t / p), False
    return V.dot((n_t - hi * c_t) / (1.0 + hi * p)), True  # the feasible end


def _solve_small(g: list[list[float]], rhs: list[float]) -> list[float] | None:
    """x with g x = rhs for a symmetric positive semi-definite g of size 1-3 (a Gram
    matrix), by Cramer's rule in Python floats; None when g is singular (dependent rows)."""
    k = len(rhs)
    if k == 1:
        return [rhs[0] / g[0][0]] if g[0][0] > 0.0 else None
    if k == 2:
        (a, b), (c, d) = g
        det = a * d - b * c
        if det <= SINGULAR_GRAM * a * d:
            return None
        return [(d * rhs[0] - b * rhs[1]) / det, (a * rhs[1] - c * rhs[0]) / det]
    (a, b, c), (d, e, f), (h, i, j) = g
    co = (e * j - f * i, f * h - d * j, d * i - e * h)  # cofactors of the first row
    det = a * co[0] + b * co[1] + c * co[2]
    if det <= SINGULAR_GRAM * a * e * j:
        return None
    x, y, z = rhs
    return [(x * co[0] + b * (f * z - y * j) + c * (y * i - e * z)) / det,
            (a * (y * j - f * z) + x * co[1] + c * (d * z - y * h)) / det,
            (a * (e * z - y * i) + b * (y * h - d * z) + x * co[2]) / det]


@cache
def _active_sets(m: int, violated: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """The order project_onto_rows tries: the violated rows, their subsets (largest
    first), then every other set of the m rows."""
    inside = [s for size in range(len(violated), 0, -1) for s in combinations(violated, size)]
    outside = [s for size in range(1, m + 1) for s in combinations(range(m), size)
               if not set(s) <= set(violated)]
    return tuple(inside + outside)


def project_onto_rows(u_nom: np.ndarray, R: np.ndarray, b: np.ndarray,
                      tolerance: float = ROW_SLACK) -> np.ndarray | None:
    """The least-norm change of u_nom [Nm] that meets every row ``R u <= b`` (R (m, n),
    b (m,), m of 1-3), exactly, without a torque box: ``u = u_nom - R_S^T lam`` for the
    active set S whose multipliers ``lam = (R_S R_S^T)^-1 (R_S u_nom - b_S)`` are >= 0 and
    whose u meets the other rows. Those are the KKT conditions of a strictly convex
    problem, so that u is its one minimiser (with dependent rows, some independent active
    set has it too: every set is tried, the rows u_nom violates and their subsets first).
    All from the m x m Gram matrix, in Python floats; None when no set qualifies (rows
    that contradict each other). ``tolerance`` [W], relative to 1 + |b|, on the other
    rows. Compiled where the loops are (_loops.rows_projection: the same sets and steps,
    within rounding); this is the reference."""
    m = len(b)
    if not 1 <= m <= 3:
        raise ValueError(f"project_onto_rows takes 1-3 rows; got {m}")
    loops = compiled.loops
    if loops is not None and len(u_nom) <= loops.MAX_JOINTS:
        out = np.empty(len(u_nom))
        return out if loops.rows_projection(_f64(R), _f64(b), _f64(u_nom), tolerance,
                                            SINGULAR_GRAM, out) else None
    gram = R.dot(R.T).tolist()
    excess = (R.dot(u_nom) - b).tolist()
    if m == 1:  # the tangent plane alone (the rate limit's): the sets below, written out
        if not excess[0] > 0.0:
            return u_nom.copy()
        lam = _solve_small(gram, excess)
        return None if lam is None or lam[0] < 0.0 else u_nom - np.array(lam).dot(R)
    slack = [tolerance * (1.0 + abs(x)) for x in b.tolist()]
    violated = tuple(i for i in range(m) if excess[i] > 0.0)
    if not violated:
        return u_nom.copy()
    for active in _active_sets(m, violated):
        lam = _solve_small([[gram[i][k] for k in active] for i in active],
                           [excess[i] for i in active])
        if lam is None or min(lam) < 0.0:
            continue
        if _meets_the_others(gram, excess, slack, active, lam):
            multipliers = [0.0] * m
            for k, x in zip(active, lam, strict=True):
                multipliers[k] = x
            return u_nom - np.array(multipliers).dot(R)
    return None


def _meets_the_others(gram, excess, slack, active, lam) -> bool:
    """The rows outside ``active`` hold at u_nom - R_S^T lam (within their slack)."""
    for i in range(len(excess)):
        if i not in active:
            rest = excess[i]
            for k, x in zip(active, lam, strict=True):
                rest -= gram[i][k] * x
            if rest > slack[i]:
                return False
    return True
