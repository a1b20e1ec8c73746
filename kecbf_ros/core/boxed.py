"""Exact answers inside a box for the conditions of conditions.py: the least change of a
torque that meets one condition, and the most braking torque (the box torque that makes
the conditions' largest value smallest).

**Least change, linear condition** (the paper's, a contact row): ``min ||u - u_nom||^2 s.t.
b . u + e <= 0, lower <= u <= upper``. Its KKT point is ``u(lam) = clip(u_nom - lam b)``
with the multiplier ``lam >= 0`` the root of ``phi(lam) = b . u(lam) + e``, which is
continuous, piecewise linear and non-increasing: the breakpoints (where a joint meets a
bound) are sorted and the root found on its segment in closed form. Exact.

**Least change, convex condition** (the hold and rate-limit conditions): with the
multiplier fixed, ``u(lam) = argmin over the box of 1/2 ||u - u_nom||^2 + lam C(u)`` is a
strictly convex problem on a box, solved exactly by a projected Newton method
(``minimize_on_box``: Bertsekas 1982, its active set identified in a few steps, then one
Newton step on the free joints solves the face); ``C(u(lam))`` is non-increasing in lam,
so a safeguarded Newton search on lam finds its root (to ROOT_TOLERANCE). The tests
check both against independent references (bisection, OSQP, Clarabel).

**Most braking**: ``argmin over the box of C(u)`` (linear: each joint at the bound its
coefficient's sign asks for; convex: ``minimize_on_box``). With several conditions (contact
rows stacked on the energy condition) the smallest largest value, an epigraph problem
(min t s.t. every condition <= t, the box) solved by Clarabel.

**Compiled.** The convex least change and the convex most braking torque run in C
(compiled.py): the same steps as the Python below, which stays the reference and runs
where the loops are not built, or where an input or an iterate is not finite (its IEEE
semantics then decide).
"""

import math
from functools import cache

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.compiled import f64 as _f64
from kecbf_ros.core.conditions import Box, Condition

# [W] a condition is met at the gate when its value is at most this: over one 1 ms hold it
# is 1e-9 J, nine orders below any limit the filter is given.
GATE_TOLERANCE = 1e-6
# Projected Newton: a face is solved by one Newton step once the active set is right; the
# rate reserve's kink (a piecewise quadratic) may cost a few more. 50 is several times what
# the tests' random problems need; a solve that does not converge still returns a point of
# the box that the gate then checks.
NEWTON_STEPS = 50
# Armijo's sufficient-decrease fraction and the smallest step tried (the usual values).
ARMIJO = 1e-4
SMALLEST_STEP = 1e-12
# The multiplier search: a safeguarded Newton iteration (a handful of steps where the
# active set settles; 80 bounds a pathological one, whose feasible end is then returned);
# an unbounded bracket grows 4x a step; the root is taken when the condition is within
# ROOT_TOLERANCE of zero, relative to its value at the clipped nominal, and within a tenth
# of GATE_TOLERANCE.
BRACKET_GROWTH = 4.0
ROOT_STEPS = 80
ROOT_TOLERANCE = 1e-10
# the compiled loops' copy of the constants above, in their order
_KERNEL_CONSTANTS = (float(NEWTON_STEPS), ARMIJO, SMALLEST_STEP, float(ROOT_STEPS),
                     ROOT_TOLERANCE, GATE_TOLERANCE, BRACKET_GROWTH)


def _kernel_answer(rc: int, x: np.ndarray):
    """The kernel's answer x, or None where the Python reference must answer instead
    (a non-finite number met); np.linalg.solve's error for a singular face, as the
    reference would raise it."""
    if rc == compiled.loops.SINGULAR:  # the codes are the loops' (never None here)
        raise np.linalg.LinAlgError("Singular matrix")
    return None if rc == compiled.loops.NOT_FINITE else x


class _Penalised:
    """``1/2 ||u - u_nom||^2 + lam C(u)``: the multiplier problem of the least change."""

    def __init__(self, condition: Condition, u_nom: np.ndarray, lam: float):
        self.c, self.u_nom, self.lam = condition, u_nom, lam
        self._eye = np.eye(len(u_nom))

    def value(self, u):
        d = u - self.u_nom
        return 0.5 * float(d.dot(d)) + self.lam * self.c.value(u)

    def gradient(self, u):
        return (u - self.u_nom) + self.lam * self.c.gradient(u)

    def hessian(self, u):
        H = self.c.hessian(u)
        return self._eye if H is None else self._eye + self.lam * H


def minimize_on_box(objective, box: Box, start: np.ndarray) -> np.ndarray:
    """argmin over ``box`` of a convex, twice piecewise-differentiable ``objective`` (with
    ``value``, ``gradient``, ``hessian``; a positive definite Hessian on the free joints),
    from ``start``: projected Newton with an Armijo search along the projection arc."""
    lower, upper = box
    x = box.clip(start)
    fx = objective.value(x)
    for _ in range(NEWTON_STEPS):
        g = objective.gradient(x)
        projected = x - box.clip(x - g)
        scale = 1.0 + float(np.abs(x).max()) + float(np.abs(g).max())
        if float(np.abs(projected).max()) <= 1e-13 * scale:
            return x
        # the joints at a bound their gradient pushes against stay there (epsilon-active)
        eps = min(1e-9 * scale, float(np.abs(projected).max()))
        held = ((x <= lower + eps) & (g > 0.0)) | ((x >= upper - eps) & (g < 0.0))
        free = ~held
        if not free.any():
            return x
        H = objective.hessian(x)
        step = np.zeros_like(x)
        if H is None:  # linear: a gradient step (only reached for a degenerate objective)
            step[free] = -g[free]
        else:
            index = np.flatnonzero(free)
            step[index] = -np.linalg.solve(H[np.ix_(index, index)], g[index])
        t = 1.0
        while True:
            candidate = box.clip(x + t * step)
            fc = objective.value(candidate)
            if fc <= fx + ARMIJO * float(g.dot(candidate - x)):
                break
            t *= 0.5
            if t < SMALLEST_STEP:
                return x
        if (candidate == x).all():
            return x
        x, fx = candidate, fc
    return x


def _linear_braking(b: np.ndarray, box: Box) -> np.ndarray:
    """The box torque [Nm] that makes ``b . u`` smallest: each joint at the bound its
    coefficient asks for (compiled: a selection, the same numbers at an eighth of the time)."""
    loops = compiled.loops
    if loops is not None and len(b) <= loops.MAX_JOINTS:
        out = np.empty(len(b))
        loops.linear_braking(_f64(b), _f64(box.lower), _f64(box.upper), out)
        return out
    return np.where(b > 0.0, box.lower, np.where(b < 0.0, box.upper, box.clip(np.zeros_like(b))))


def most_braking(condition: Condition, box: Box) -> np.ndarray:
    """The box torque [Nm] that makes ``condition`` smallest."""
    if condition.linear:
        return _linear_braking(condition.b, box)
    start = _linear_braking(condition.b, box)  # the linear part's, where the search starts
    loops = compiled.loops
    if loops is not None:
        x = np.array(start, dtype=float)
        rc = loops.most_braking(*condition.kernel_args(), _f64(box.lower), _f64(box.upper), x,
                                _KERNEL_CONSTANTS)
        if _kernel_answer(rc, x) is not None:
            return x
    return minimize_on_box(condition, box, start)


def most_braking_of(conditions, box: Box, cap: Condition | None = None,
                    reference: np.ndarray | None = None) -> np.ndarray:
    """The box torque [Nm] whose largest condition value is smallest (one condition:
    ``most_braking``; several: the epigraph problem in Clarabel, and, should Clarabel give
    no answer, the energy condition's own most braking torque). ``cap``: a condition the
    torque must meet as well (<= 0), not traded against the others (a stack's damping-only
    bound, gate.py); ``reference``, a box torque that meets it, is the answer where neither
    of the two above does."""
    if len(conditions) == 1 and cap is None:
        return most_braking(conditions[0], box)
    u = _epigraph(conditions, box, () if cap is None else (cap,))
    if u is not None and (cap is None or cap.value(u) <= GATE_TOLERANCE):
        return u
    u = most_braking(conditions[0], box)
    if cap is None or reference is None or cap.value(u) <= GATE_TOLERANCE:
        return u
    return box.clip(reference)


@cache
def warm_up_epigraph(n: int) -> None:
    """One epigraph problem of ``n`` joints solved and thrown away, once a process:
    Clarabel imported and its first solve's set-up done (0.5 ms against 0.13 ms for the
    next), so that a first braking fallback with contact rows costs what the others do."""
    ones = np.ones(n)
    _epigraph((Condition(None, ones, 0.0), Condition(None, -ones, 0.0)), Box(-ones, ones))


def least_change(condition: Condition, u_nom: np.ndarray, box: Box,
                 braking: np.ndarray | None = None):
    """(u [Nm], how): the least change of u_nom that meets ``condition`` inside ``box``.
    how: 'inside' (u is u_nom itself), 'saturated' (u is u_nom clipped to the box, where
    the condition holds), 'active' (the condition binds), 'infeasible' (no box torque
    meets it: u is the most braking one). ``braking``: that torque, if known."""
    x = box.clip(u_nom)
    if condition.value(x) <= 0.0:
        return (u_nom, "inside") if (x == u_nom).all() else (x, "saturated")
    braking = most_braking(condition, box) if braking is None else braking
    if condition.value(braking) > 0.0:
        return braking, "infeasible"
    if condition.linear:
        return _linear_least_change(condition.b, condition.e, u_nom, box), "active"
    return _convex_least_change(condition, u_nom, box, x, braking), "active"


def _linear_least_change(b, e, u_nom, box: Box) -> np.ndarray:
    """The exact KKT point on the breakpoint segment where phi crosses zero (module
    docstring); the caller knows phi(0) > 0 and that the box holds a feasible point.
    Compiled where the loops are (the same operations, numpy's products: its bits)."""
    lower, upper = box
    loops = compiled.loops
    if loops is not None and len(b) <= loops.MAX_JOINTS:
        out = np.empty(len(b))
        loops.linear_least_change(_f64(b), float(e), _f64(u_nom), _f64(lower), _f64(upper),
                                  out)
        return out
    with np.errstate(divide="ignore", invalid="ignore"):
        ends = np.concatenate([(u_nom - upper) / b, (u_nom - lower) / b])
    ends = np.unique(ends[np.isfinite(ends) & (ends > 0.0)])
    if not len(ends):
        return box.clip(u_nom)
    points = np.minimum(np.maximum(u_nom[None, :] - ends[:, None] * b[None, :], lower), upper)
    phi = points.dot(b) + e
    k = int(np.argmax(phi <= 0.0)) if (phi <= 0.0).any() else len(ends) - 1
    start = ends[k - 1] if k > 0 else 0.0
    phi_start = float(phi[k - 1]) if k > 0 else float(box.clip(u_nom).dot(b) + e)
    middle = u_nom - 0.5 * (start + ends[k]) * b
    free = (middle > lower) & (middle < upper)
    slope = float(b[free].dot(b[free]))
    lam = start + phi_start / slope if slope > 0.0 else ends[k]
    lam = min(lam, float(ends[k]))
    return box.clip(u_nom - lam * b)


def _convex_least_change(condition, u_nom, box, clipped, braking) -> np.ndarray:
    """The multiplier search (module docstring): a Newton step on lam from the slope of
    C(u(lam)) on the free joints, ``-g_F^T (I + lam H_FF)^-1 g_F``, kept inside the bracket
    (else bisection); ``braking`` meets the condition, the answer if the search fails."""
    loops = compiled.loops
    if loops is not None:
        out = np.empty(len(u_nom))
        rc = loops.convex_least_change(
            *condition.kernel_args(), _f64(u_nom), _f64(box.lower), _f64(box.upper),
            _f64(clipped), _f64(braking), out, _KERNEL_CONSTANTS)
        if _kernel_answer(rc, out) is not None:
            return out
    lower, upper = box
    v0 = condition.value(clipped)
    grad = condition.gradient(clipped)
    lo, hi, x_hi = 0.0, math.inf, None
    lam = v0 / max(float(grad.dot(grad)), 1e-300)
    x = clipped
    tolerance = min(ROOT_TOLERANCE * max(1.0, abs(v0)), 0.1 * GATE_TOLERANCE)
    for _ in range(ROOT_STEPS):
        x = minimize_on_box(_Penalised(condition, u_nom, lam), box, x)
        v = condition.value(x)
        if v <= 0.0:
            hi, x_hi = lam, x
        else:
            lo = lam
        if abs(v) <= tolerance:  # on the boundary, to well within the gate's tolerance
            return x
        g = condition.gradient(x)
        free = np.flatnonzero((x > lower) & (x < upper))
        slope = 0.0
        if len(free):
            H = condition.hessian(x)
            K = np.eye(len(free)) if H is None else \
                np.eye(len(free)) + lam * H[np.ix_(free, free)]
            slope = -float(g[free].dot(np.linalg.solve(K, g[free])))
        step = lam - v / slope if slope < 0.0 else math.nan
        if not lo < step < hi:
            step = 0.5 * (lo + hi) if math.isfinite(hi) else max(BRACKET_GROWTH * lam,
                                                                  BRACKET_GROWTH * lo)
        if step == lam:
            break
        lam = step
    return braking if x_hi is None else x_hi


def least_change_of(conditions, u_nom: np.ndarray, box: Box) -> np.ndarray | None:
    """min ||u - u_nom||^2 s.t. every condition <= 0, u in the box [Nm]: the exact least
    change under several conditions (the stack's, where its tangent planes find none), in
    Clarabel; None where it gives no answer. To its tolerance: the caller checks."""
    return _epigraph((), box, tuple(conditions), u_nom)


def _epigraph(conditions, box: Box, hard=(), nominal: np.ndarray | None = None) \
        -> np.ndarray | None:
    """min t s.t. every condition <= t, each of ``hard`` <= 0, u in the box, in Clarabel:
    variables (u, t, z), z the reserve's positive power where a condition has one. A
    quadric with reserve, 1/2 u^T P u + b u + e + kappa/2 z^2 <= t, is the rotated cone
    ||(L^T u, sqrt(kappa) z)||^2 <= 2 (t - b u - e), P = L L^T (t's coefficient 0 for a
    hard one). With ``nominal``: min ||u - nominal||^2 instead, t held at 0."""
    import clarabel

    n = len(box.lower)
    # (condition, its coefficient of t): 1 traded in the epigraph, 0 held at <= 0
    entries = [(c, 1.0) for c in conditions] + [(c, 0.0) for c in hard]
    quadrics = [(c, tc) for c, tc in entries if not c.linear]
    size = n + 1 + len(quadrics)  # u, t, one z per quadric (unused without a reserve)
    rows, rhs, cones = [], [], []

    def line(u_part=None, t=0.0, z=None):
        r = np.zeros(size)
        if u_part is not None:
            r[:n] = u_part
        r[n] = t
        if z is not None:
            r[z[0]] = z[1]
        return r

    for sign, bound in ((1.0, box.upper), (-1.0, -box.lower)):  # sign u <= bound
        for i in range(n):
            e = np.zeros(n)
            e[i] = sign
            rows.append(line(e))
            rhs.append(bound[i])
    if nominal is not None:  # t = 0: -t <= 0 and t <= 0
        rows += [line(None, -1.0), line(None, 1.0)]
        rhs += [0.0, 0.0]
    for c, tc in entries:
        if c.linear:  # b u + e <= t
            rows.append(line(c.b, -tc))
            rhs.append(-c.e)
    k = 0
    for c, _ in quadrics:
        z = n + 1 + k
        k += 1
        if c.kappa > 0.0:  # z >= d u, z >= 0
            rows.append(line(c.d, 0.0, (z, -1.0)))
            rhs.append(0.0)
            rows.append(line(None, 0.0, (z, -1.0)))
            rhs.append(0.0)
    cones.append(clarabel.NonnegativeConeT(len(rows)))
    root2 = math.sqrt(2.0)
    k = 0
    for c, tc in quadrics:
        z = n + 1 + k
        k += 1
        P = c.P if c.P is not None else np.zeros((n, n))
        w, V = np.linalg.eigh(P)
        L = V * np.sqrt(np.maximum(w, 0.0))  # P = L L^T
        rows.append(line(c.b / root2, -tc / root2))
        rhs.append((1.0 - c.e) / root2)
        rows.append(line(c.b / root2, -tc / root2))
        rhs.append((-1.0 - c.e) / root2)
        for j in range(n):
            rows.append(line(-L[:, j]))
            rhs.append(0.0)
        rows.append(line(None, 0.0, (z, -math.sqrt(c.kappa))))
        rhs.append(0.0)
        cones.append(clarabel.SecondOrderConeT(n + 3))
    return _solved(rows, rhs, cones, box, size, nominal)


def _solved(rows, rhs, cones, box: Box, size: int, nominal) -> np.ndarray | None:
    """_epigraph's problem solved by Clarabel: its objective (t, or the distance to
    ``nominal``), and u [Nm] of the answer in the box (None: none, or not finite)."""
    import clarabel
    import scipy.sparse as sp

    n = len(box.lower)
    objective = np.zeros(size)
    if nominal is None:
        objective[n] = 1.0
        quadratic = sp.csc_matrix((size, size))
    else:  # 1/2 ||u||^2 - nominal . u: the identity on u, in CSC form (sp.diags' costs 6 x)
        objective[:n] = -np.asarray(nominal, dtype=float)
        quadratic = sp.csc_matrix((np.ones(n), np.arange(n),
                                   np.r_[np.arange(n + 1), np.full(size - n, n)]),
                                  shape=(size, size))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    solver = clarabel.DefaultSolver(quadratic, objective, sp.csc_matrix(np.array(rows)),
                                    np.array(rhs), cones, settings)
    solution = solver.solve()
    if str(solution.status) not in ("Solved", "AlmostSolved"):
        return None
    u = np.array(solution.x[:n], dtype=float)
    return box.clip(u) if np.isfinite(u).all() else None
