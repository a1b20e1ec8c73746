"""Named problem factories for the filter tests (qpsolvers' tests/problems.py style)."""

import numpy as np


def random_spd(rng: np.random.Generator, n: int = 7, low: float = 0.01,
               high: float = 5.0) -> np.ndarray:
    """A random symmetric positive definite 'mass matrix' with eigenvalues in [low, high]."""
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return q @ np.diag(rng.uniform(low, high, n)) @ q.T


def exact_box_projection(dq, u_nom, offset, limits, iters: int = 200) -> np.ndarray:
    """Independent reference for min ||u - u_nom||^2 s.t. dq.u <= offset, |u| <= limits.

    KKT: u(lam) = clip(u_nom - lam dq, -limits, limits) with lam >= 0 and dq.u(lam) = offset
    when the halfspace is active; dq.u(lam) falls monotonically in lam, so bisection finds it.
    """
    def u_of(lam):
        return np.clip(u_nom - lam * dq, -limits, limits)

    if dq @ u_of(0.0) <= offset:
        return u_of(0.0)
    lo, hi = 0.0, 1.0
    while dq @ u_of(hi) > offset:
        hi *= 2.0
        if hi > 1e12:
            return u_of(hi)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if dq @ u_of(mid) > offset:
            lo = mid
        else:
            hi = mid
    return u_of(hi)
