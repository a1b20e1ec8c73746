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

**The correction.** As in the paper, the filter only damps: ``u = u_nom - mu dq`` with
``mu >= 0`` along the *measured* velocity, so the safety power ``dq^T (u - u_nom) =
-mu |dq|^2`` is never positive. ``G(w_nom - mu dq)`` is a quadratic in ``mu``; the smallest
root is the least intervention. When no ``mu >= 0`` satisfies it, the ``mu`` that makes
``G`` smallest is taken and flagged ``infeasible``.
"""

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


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


def sampled_state(model, q: np.ndarray, dq: np.ndarray, horizon: float = 0.0) -> SampledState:
    mass = model.mass_matrix(q)
    return SampledState(q=q, dq=dq, mass=mass, inverse_mass=np.linalg.inv(mass),
                        coriolis=model.coriolis(q, dq),
                        kinetic_energy=0.5 * float(dq @ mass @ dq), horizon=horizon)


@dataclass(frozen=True)
class SampledSolution:
    """torque [Nm]; mu [Nm s/rad] the damping gain used; status 'inactive', 'active' or
    'infeasible'; condition G at the returned torque [W] (<= 0 when it holds) and
    condition_nominal at the nominal;
    hold_energy: dt/2 w^T D^-1 w at the returned torque, the energy one held torque adds
    within a period beyond the first-order term, divided by dt [W]."""

    torque: np.ndarray
    mu: float
    status: str
    condition: float
    hold_energy: float
    condition_nominal: float = 0.0


def solve_sampled(state: SampledState, direction: np.ndarray, u_nom: np.ndarray,
                  gamma: float, k_max: float, hold: float,
                  tau_ext: np.ndarray | None = None,
                  gravity: np.ndarray | None = None) -> SampledSolution:
    """The least damping ``mu >= 0`` along ``direction`` (the measured dq [rad/s]) for which
    ``G(w) <= 0`` at ``state``; ``hold`` [s] the control period (0 = the continuous-time
    condition at ``state``); gamma [1/s]; k_max [J]; tau_ext, gravity [Nm] (None = 0)."""
    shift = np.zeros_like(u_nom)
    if tau_ext is not None:
        shift = shift + tau_ext
    if gravity is not None:
        shift = shift - gravity
    A = state.inverse_mass
    c = state.dq - 0.5 * hold * (A @ state.coriolis) if hold > 0 else state.dq
    offset = gamma * (k_max - state.kinetic_energy)

    def G(w):
        return 0.5 * hold * float(w @ A @ w) + float(c @ w) - offset

    w_nom = u_nom + shift
    g0 = G(w_nom)
    if g0 <= 0.0:
        return SampledSolution(u_nom.copy(), 0.0, "inactive", g0,
                               0.5 * hold * float(w_nom @ A @ w_nom), g0)
    v = direction
    # G(w_nom - mu v) = a mu^2 + b mu + g0
    a = 0.5 * hold * float(v @ A @ v)
    b = -(hold * float(v @ A @ w_nom) + float(c @ v))
    status = "active"
    if a <= 0.0:  # continuous-time: linear in mu
        mu = g0 / -b if b < 0.0 else 0.0
        if b >= 0.0:
            status = "infeasible"
    else:
        disc = b * b - 4.0 * a * g0
        if disc >= 0.0 and b < 0.0:
            mu = 2.0 * g0 / (-b + math.sqrt(disc))  # the smaller root, stable form
        else:  # no mu >= 0 satisfies G <= 0: the mu >= 0 that makes G smallest
            mu, status = max(0.0, -b / (2.0 * a)), "infeasible"
    u = u_nom - mu * v
    w = u + shift
    return SampledSolution(u, mu, status, G(w), 0.5 * hold * float(w @ A @ w), g0)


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
