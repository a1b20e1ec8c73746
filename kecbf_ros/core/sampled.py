"""The energy barrier for a digital robot: a torque held for a control period, applied late.

The paper's condition ``Psi(u) = gamma h - dq^T w >= 0`` (``w = u + tau_ext - g``) is
continuous-time: it holds at the instant the state was measured. A robot holds each torque
for a control period ``dt`` (zero-order hold), and a filter outside its control cycle
sees its torque act ``d`` seconds after the state it answered. Both matter most on light
links, where one held torque changes the velocity a lot within a period.

**Hold interval (discrete-time CBF, Agrawal and Sreenath 2017).** With ``w`` held over
``[t, t + dt]`` and ``D ddq + C dq = w``, the links' energy ``K = 1/2 dq^T D dq`` changes by
(``dK/dt = dq^T w`` by the skew symmetry of ``dD - 2C``; second order in ``dt``)

    Delta K = dt c^T w + dt^2/2 w^T D^-1 w,      c = dq - dt/2 D^-1 C(q, dq) dq.

The discrete-time barrier condition ``h(x_{k+1}) >= (1 - gamma dt) h(x_k)``, i.e.
``Delta K <= gamma dt h``, becomes

    G(w) = dt/2 w^T D^-1 w + c^T w - gamma h <= 0,

which is the paper's condition at ``dt -> 0``. The quadratic term is the energy one held
torque adds within a period; it bounds the torque even at zero velocity.

**Delay (predictor-based CBF, Molnar, Kiss, Ames, Orosz).** A command computed from the
state at ``t`` acts over ``[t + d, t + d + dt]``. Until then the commands already sent act,
so the filter, which knows them, predicts the state at ``t + d`` with the model (forward
dynamics from Pinocchio, the external torque estimate held, the torque box applied) and
imposes the condition there.

**The correction** is the least one, ``min ||u - u_nom||^2 s.t. G <= 0``: a projection onto
a convex set, one multiplier to find. Along the paper's direction ``-dq`` alone it would
not do: a large torque on light links adds ``dt/2 w^T D^-1 w`` whatever the velocity, and
only lowering the torque itself removes that. The filter still only takes energy out: its
safety power, the energy per second the correction changes over the hold,
``G(w) - G(w_nom)``, is negative whenever it acts (``dq^T (u - u_nom)`` at ``dt -> 0``).
Measured on the predicted state, the velocity used is the one the torque will meet: a
delayed brake along the stale velocity pushes the wrong way once a light joint reverses
within the delay (measured: worse than no compensation at all).
"""

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from kecbf_ros.core.linalg import eigh


@dataclass(frozen=True)
class SampledState:
    """The state the condition is imposed at (measured, or predicted ``horizon`` [s]
    ahead) and the model terms there: q [rad], dq [rad/s], mass D(q) [kg m^2],
    inverse_mass D(q)^-1, coriolis C(q, dq) dq [Nm], kinetic_energy [J]."""

    q: np.ndarray
    dq: np.ndarray
    mass: np.ndarray
    inverse_mass: np.ndarray
    coriolis: np.ndarray
    kinetic_energy: float
    horizon: float
    # D^-1 = V diag(inverse_eigenvalues) V^T: the basis the solver works in
    inverse_eigenvalues: np.ndarray
    eigenvectors: np.ndarray


def sampled_state(model, q: np.ndarray, dq: np.ndarray, horizon: float = 0.0,
                  mass: np.ndarray | None = None) -> SampledState:
    """The terms at (q, dq): D(q) (or the one given), its inverse and eigenbasis, C dq."""
    mass = model.mass_matrix(q) if mass is None else mass
    evals, V = eigh(mass)
    inverse_evals = 1.0 / evals
    return SampledState(q=q, dq=dq, mass=mass, inverse_mass=(V * inverse_evals) @ V.T,
                        coriolis=model.coriolis(q, dq),
                        kinetic_energy=0.5 * float(dq @ mass @ dq), horizon=horizon,
                        inverse_eigenvalues=inverse_evals, eigenvectors=V)


@dataclass(frozen=True)
class SampledSolution:
    """torque [Nm]; status 'inactive', 'active', 'infeasible' (no torque meets the
    condition: the one that makes G smallest) or 'zero_velocity' (continuous-time at
    dq = 0: no torque adds energy, the nominal passes); condition G at the returned torque
    and condition_nominal at the nominal [W] (<= 0 when it holds); hold_energy: dt/2 w^T
    D^-1 w at the returned torque [W]; safety_power: G(w) - G(w_nom) [W], the energy per
    second the correction removes over the hold (dq^T (u - u_nom) when hold = 0)."""

    torque: np.ndarray
    status: str
    condition: float
    condition_nominal: float
    hold_energy: float
    safety_power: float


def torque_shift(u_nom: np.ndarray, tau_ext: np.ndarray | None,
                 gravity: np.ndarray | None) -> np.ndarray:
    """w - u = tau_ext - g [Nm] (None = 0)."""
    shift = np.zeros_like(u_nom)
    if tau_ext is not None:
        shift = shift + tau_ext
    if gravity is not None:
        shift = shift - gravity
    return shift


def condition(state: SampledState, gamma: float, k_max: float, hold: float):
    """(G, A, c, offset): G(w) = hold/2 w^T A w + c^T w - offset [W], A = D^-1."""
    A = state.inverse_mass
    c = state.dq - 0.5 * hold * (A @ state.coriolis) if hold > 0 else state.dq
    offset = gamma * (k_max - state.kinetic_energy)

    def G(w):
        return 0.5 * hold * float(w @ A @ w) + float(c @ w) - offset

    return G, A, c, offset


def solve_sampled(state: SampledState, u_nom: np.ndarray, gamma: float, k_max: float,
                  hold: float, tau_ext: np.ndarray | None = None,
                  gravity: np.ndarray | None = None, terms=None,
                  shift: np.ndarray | None = None) -> SampledSolution:
    """min ||u - u_nom||^2 s.t. G(u + tau_ext - g) <= 0 at ``state``; ``hold`` [s] the
    control period (0 = the continuous-time condition: the paper's closed form there);
    gamma [1/s]; k_max [J]; tau_ext, gravity [Nm] (None = 0).

    G is convex (D^-1 is positive definite), so the minimiser is the projection of w_nom
    onto {G <= 0}: ``w(lam) = (I + lam dt D^-1)^-1 (w_nom - lam c)`` with the multiplier
    ``lam >= 0`` the root of the decreasing ``G(w(lam))``, found by a safeguarded Newton
    iteration in the eigenbasis of D^-1 (a handful of steps). ``terms`` (``condition``'s)
    and ``shift`` (``torque_shift``'s) when the caller has them already."""
    shift = torque_shift(u_nom, tau_ext, gravity) if shift is None else shift
    G, A, c, offset = condition(state, gamma, k_max, hold) if terms is None else terms

    def result(w, status):
        g = G(w)
        return SampledSolution(w - shift, status, g, g0, 0.5 * hold * float(w @ A @ w),
                               g - g0 if status != "inactive" else 0.0)

    w_nom = u_nom + shift
    g0 = G(w_nom)
    if g0 <= 0.0:
        return result(w_nom, "inactive")
    if hold <= 0.0:  # linear: the paper's closed form along c
        cc = float(c @ c)
        if cc < 1e-18:
            return result(w_nom, "zero_velocity")
        return result(w_nom - (g0 / cc) * c, "active")
    w, status = project_onto_quadric(w_nom, hold * state.inverse_eigenvalues,
                                     state.eigenvectors, c, offset, g0)
    return result(w, status)


def project_onto_quadric(x_nom: np.ndarray, p: np.ndarray, V: np.ndarray, c: np.ndarray,
                         offset: float, g0: float) -> tuple[np.ndarray, str]:
    """argmin ||x - x_nom||^2 s.t. q(x) = 1/2 x^T P x + c^T x - offset <= 0, P = V diag(p) V^T
    positive definite, given q(x_nom) = g0 > 0: (x, 'active'), or (argmin q, 'infeasible')
    when even that violates it.

    The minimiser is ``x(lam) = (I + lam P)^-1 (x_nom - lam c)`` with the multiplier
    ``lam >= 0`` the root of the decreasing, convex ``q(x(lam))``, found by a safeguarded
    Newton iteration in the eigenbasis of P (a handful of steps)."""
    n_t, c_t = V.T @ x_nom, V.T @ c
    if -0.5 * float(c_t @ (c_t / p)) - offset > 0.0:  # even argmin q violates it
        return V @ (-c_t / p), "infeasible"
    # Newton from lam = 0, where q > 0: on a convex decreasing q(x(lam)) each step lands at
    # or before the root, so it converges from one side; a bracket guards the rest
    tol = 1e-9 * max(1.0, abs(g0))
    lo, hi, lam = 0.0, math.inf, 0.0
    kc = c_t + p * n_t
    # in Python floats: a handful of steps over n numbers, where numpy's per-call overhead
    # (about 14 calls a step) cost 4x the arithmetic
    terms = list(zip(p.tolist(), n_t.tolist(), c_t.tolist(), kc.tolist(), strict=True))
    for _ in range(60):
        g, slope, w = -offset, 0.0, []
        for p_i, n_i, c_i, kc_i in terms:
            d_i = 1.0 + lam * p_i
            w_i = (n_i - lam * c_i) / d_i
            g += 0.5 * p_i * w_i * w_i + c_i * w_i
            slope -= (p_i * w_i + c_i) * kc_i / (d_i * d_i)
            w.append(w_i)
        if abs(g) <= tol:  # on the boundary, to rounding
            return V @ np.array(w), "active"
        if g > 0.0:
            lo = lam
        else:
            hi = lam
        step = lam - g / slope if slope < 0.0 else math.inf
        if not lo < step < hi:
            step = 0.5 * (lo + hi) if math.isfinite(hi) else max(2.0 * lo, 1.0)
        lam = step
    if not math.isfinite(hi):  # no feasible multiplier seen: argmin q
        return V @ (-c_t / p), "infeasible"
    return V @ ((n_t - hi * c_t) / (1.0 + hi * p)), "active"  # the feasible end


class CommandHistory:
    """The torques the filter sent, by the stamp [s] of the state each answered: what acts
    on the robot until a new command does, if each acts ``delay`` after its state."""

    def __init__(self, length: int = 256):
        self._items: deque[tuple[float, np.ndarray]] = deque(maxlen=length)

    def clear(self) -> None:
        self._items.clear()

    def add(self, stamp: float, torque: np.ndarray) -> None:
        if self._items and stamp < self._items[-1][0]:
            self._items.clear()  # time went backwards (a restart, a replay): start again
        self._items.append((stamp, np.asarray(torque, dtype=float).copy()))

    def last_stamp(self) -> float | None:
        return self._items[-1][0] if self._items else None

    def acting_at(self, t: float, delay: float) -> np.ndarray | None:
        """The newest torque whose state stamp is <= t - delay (it acts from then on)."""
        limit = t - delay + 1e-9
        for stamp, torque in reversed(self._items):
            if stamp <= limit:
                return torque
        return None


def predict(model, q: np.ndarray, dq: np.ndarray, stamp: float, horizon: float,
            history: CommandHistory, delay: float, step: float,
            torque_limits: np.ndarray, tau_ext: np.ndarray | None = None,
            applied: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The state ``horizon`` [s] after ``stamp`` [s], integrating the model (semi-implicit
    Euler with substeps of at most ``step`` [s], gravity compensated by the robot) under
    the commands already sent, each acting ``delay`` [s] after its state, saturated at
    ``torque_limits``; before the first known command, ``applied`` (the robot's reported
    torque) or zero. tau_ext [Nm] is held."""
    q, dq = q.astype(float).copy(), dq.astype(float).copy()
    t, end = stamp, stamp + horizon
    fallback = np.zeros_like(dq) if applied is None else np.asarray(applied, dtype=float)
    while t < end - 1e-12:
        h = min(step, end - t)
        u = history.acting_at(t, delay)
        u = fallback if u is None else np.clip(u, -torque_limits, torque_limits)
        if tau_ext is not None:
            u = u + tau_ext
        ddq = model.forward_dynamics(q, dq, u, gravity=False)
        dq = dq + h * ddq
        q = q + h * dq
        t += h
    return q, dq
