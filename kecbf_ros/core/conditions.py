"""One form for every energy condition the filter imposes, and the box a command lives in.

Every condition on the command u [Nm] is a convex function, safe where it is <= 0 [W]:

    value(u) = 1/2 u^T P u + b^T u + e + kappa/2 max(0, d . u)^2

- the paper's condition (continuous.py): P = 0, kappa = 0, b = dq, e = dq . (tau_ext - g)
  - gamma h (that is -Psi(u));
- the hold condition (sampled.py): P = dt D^-1, b and e from the shift w - u = tau_ext - g;
- the rate-limit condition (rate_limit.py): the hold condition plus the reserve of the
  torque the rate limit ramps down, kappa = 1 / (beta r ||dq||_1 dt), d = dq;
- each contact row (contact_energy.py) is linear: P = 0, b = r, e = -b_row.

The solvers (boxed.py) and the output gate (gate.py) take any of them, and the stack takes
several, without knowing which made which. Psi keeps its name only where the docs show
the paper's equations.
"""

from typing import NamedTuple

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.compiled import f64 as _f64
from kecbf_ros.core.compiled import inside


class Box(NamedTuple):
    """lower <= u <= upper [Nm], shape (n,) each: the torque box, or the part of it the
    robot's rate limit reaches next (the rate box)."""

    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def symmetric(cls, limits: np.ndarray) -> "Box":
        return cls(-limits, limits)

    def clip(self, u: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(u, self.lower), self.upper)

    def contains(self, u: np.ndarray, slack: float = 0.0) -> bool:
        return inside(u, self.lower, self.upper, slack)  # compiled.py: a third of numpy's


class Condition(NamedTuple):
    """``value(u) <= 0`` holds [W] (module docstring). P (n, n) positive semi-definite or
    None (linear); b (n,) [rad/s]; e [W]; d (n,) [rad/s] and kappa [1/W] the
    rate reserve's direction and gain (kappa 0: none); ``name`` says which condition it is
    (diagnostics, tests)."""

    P: np.ndarray | None
    b: np.ndarray
    e: float
    d: np.ndarray | None = None
    kappa: float = 0.0
    name: str = "energy"

    @property
    def linear(self) -> bool:
        return self.P is None and self.kappa == 0.0

    def kernel_args(self) -> tuple:
        """(P, b, e, d, kappa) as the compiled loops take a condition (_loops.c)."""
        return _f64(self.P), _f64(self.b), float(self.e), _f64(self.d), float(self.kappa)

    def power(self, u: np.ndarray) -> float:
        """d . u [W]: the power the rate reserve counts (0 without one)."""
        return float(self.d.dot(u)) if self.kappa > 0.0 else 0.0

    def value(self, u: np.ndarray) -> float:
        loops = compiled.loops  # compiled.py: a tenth of the numpy below
        if loops is not None:
            return loops.value(_f64(self.P), 1.0, _f64(self.b), self.e, _f64(self.d),
                                 self.kappa, _f64(u))
        v = float(self.b.dot(u)) + self.e
        if self.P is not None:
            v += 0.5 * float(u.dot(self.P).dot(u))
        if self.kappa > 0.0:
            p = max(0.0, float(self.d.dot(u)))
            v += 0.5 * self.kappa * p * p
        return v

    def value_in(self, box: "Box", u: np.ndarray) -> float:
        """The value at u clipped into ``box`` [W], ``value(box.clip(u))`` to the bit
        (compiled: the clip without its two arrays)."""
        loops = compiled.loops
        if loops is not None and len(u) <= loops.MAX_JOINTS:
            return loops.value(_f64(self.P), 1.0, _f64(self.b), self.e, _f64(self.d),
                               self.kappa, _f64(u), _f64(box.lower), _f64(box.upper))
        return self.value(box.clip(u))

    def gradient(self, u: np.ndarray) -> np.ndarray:
        g = self.b if self.P is None else self.P.dot(u) + self.b
        if self.kappa > 0.0:
            p = float(self.d.dot(u))
            if p > 0.0:
                g = g + (self.kappa * p) * self.d
        return g

    def hessian(self, u: np.ndarray) -> np.ndarray | None:
        """The Hessian at u (None: zero); the reserve's where its power is positive."""
        H = self.P
        if self.kappa > 0.0 and float(self.d.dot(u)) > 0.0:
            extra = self.kappa * (self.d[:, None] * self.d)  # np.outer's own product
            H = extra if H is None else H + extra
        return H


def linear(c: np.ndarray, offset: float, name: str = "energy") -> Condition:
    """``c . u - offset <= 0`` [W]."""
    return Condition(None, c, -float(offset), name=name)


def quadric(A: np.ndarray, c: np.ndarray, offset: float, hold: float, shift: np.ndarray,
            name: str = "hold") -> Condition:
    """``hold/2 w^T A w + c^T w - offset <= 0`` at w = u + shift [Nm]: the hold condition
    (sampled.py); hold [s], A = D^-1, c [rad/s], offset [W]."""
    if not shift.any():  # the usual case (the robot compensates gravity, agnostic)
        return Condition(hold * A, c, -float(offset), name=name) if hold > 0.0 else \
            linear(c, offset, name)
    if hold <= 0.0:
        return linear(c, offset - float(c.dot(shift)), name)
    As = A.dot(shift)
    return Condition(hold * A, hold * As + c,
                     0.5 * hold * float(shift.dot(As)) + float(c.dot(shift)) - offset, name=name)


def with_reserve(base: Condition, d: np.ndarray, kappa: float, constant: float,
                 name: str = "rate_limit") -> Condition:
    """``base`` plus kappa/2 max(0, d . u)^2 + constant [W]: the rate-limit condition."""
    return Condition(base.P, base.b, base.e + constant, d, float(kappa), name)


def row(r: np.ndarray, b: float, name: str) -> Condition:
    """A contact row ``r . u <= b`` [W]."""
    return Condition(None, r, -float(b), name=name)


def worst(conditions, u: np.ndarray) -> float:
    """The largest value of ``conditions`` at u [W] (-inf without any)."""
    if len(conditions) == 1:  # the usual case: no generator for it
        return conditions[0].value(u)
    return max((c.value(u) for c in conditions), default=-np.inf)
