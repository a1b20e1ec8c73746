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

from collections import deque
from typing import NamedTuple

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.compiled import all_finite, half_quadratic
from kecbf_ros.core.compiled import f64 as _f64
from kecbf_ros.core.conditions import Condition, quadric
from kecbf_ros.core.qp import QUADRIC_STEPS, QUADRIC_TOLERANCE, project_onto_quadric
from kecbf_ros.core.result import FilterStatus


class SampledState(NamedTuple):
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


def sampled_state(model, q: np.ndarray, dq: np.ndarray, horizon: float = 0.0,
                  mass: np.ndarray | None = None) -> SampledState:
    """The terms at (q, dq): D(q) (or the one given, D at q), its inverse, C dq.
    FloatingPointError where the terms of an absurd state do not come out finite."""
    mass = model.mass_matrix(q) if mass is None else mass
    inverse = model.inverse_mass_matrix(q)
    if not all_finite(inverse):
        raise FloatingPointError(f"D(q)^-1 is not finite at q = {q!r}")
    return SampledState(q=q, dq=dq, mass=mass, inverse_mass=inverse,
                        coriolis=model.coriolis(q, dq),
                        kinetic_energy=half_quadratic(mass, dq), horizon=horizon)


class SampledSolution(NamedTuple):
    """torque [Nm]; status INACTIVE, ACTIVE, INFEASIBLE (no torque meets the condition:
    the one that makes G smallest) or ZERO_VELOCITY (continuous-time at dq = 0: no torque
    adds energy, the nominal passes); condition G at the returned torque and
    condition_nominal at the nominal [W] (<= 0 when it holds); hold_energy: dt/2 w^T D^-1 w
    at the returned torque [W]; safety_power: G(w) - G(w_nom) [W], the energy per second
    the correction removes over the hold (dq^T (u - u_nom) when hold = 0)."""

    torque: np.ndarray
    status: FilterStatus
    condition: float
    condition_nominal: float
    hold_energy: float
    safety_power: float


def torque_shift(u_nom: np.ndarray, tau_ext: np.ndarray | None,
                 gravity: np.ndarray | None) -> np.ndarray:
    """w - u = tau_ext - g [Nm] (None = 0): a new array (the caller's to keep)."""
    if tau_ext is None:
        return np.zeros_like(u_nom) if gravity is None else -gravity
    return tau_ext.astype(float) if gravity is None else tau_ext - gravity


class HoldTerms(NamedTuple):
    """The hold condition's terms at a state (module docstring), on the joint torque
    w = u + tau_ext - g [Nm]: ``G(w) = hold/2 w^T A w + c^T w - offset`` [W] with A = D^-1,
    c = dq - hold/2 D^-1 C dq and offset = gamma (K_max - K); hold [s] the control period,
    0 = the paper's continuous-time condition. What the closed form projects with; the
    condition on the command u, as the gate and the stack take it, is
    ``conditions.quadric`` of these terms and the shift (``on_command``)."""

    A: np.ndarray
    c: np.ndarray
    offset: float
    hold: float

    def __call__(self, w: np.ndarray) -> float:
        loops = compiled.loops  # compiled.py: a tenth of the numpy below
        if loops is not None:
            return loops.value(_f64(self.A), self.hold, _f64(self.c), -self.offset, None,
                                 0.0, _f64(w))
        return 0.5 * self.hold * float(w.dot(self.A).dot(w)) + float(self.c.dot(w)) - self.offset

    def gradient(self, w: np.ndarray) -> np.ndarray:
        return self.hold * self.A.dot(w) + self.c

    def hold_energy(self, w: np.ndarray) -> float:
        """What one held torque adds within a period beyond first order, per second [W]."""
        loops = compiled.loops
        if loops is not None:
            return loops.value(_f64(self.A), self.hold, None, 0.0, None, 0.0, _f64(w))
        return 0.5 * self.hold * float(w.dot(self.A).dot(w))

    def on_command(self, shift: np.ndarray) -> Condition:
        """The condition on the command u = w - shift [Nm], in the one form (conditions.py)."""
        return quadric(self.A, self.c, self.offset, self.hold, shift)


def condition(state: SampledState, gamma: float, k_max: float, hold: float) -> HoldTerms:
    """The condition at ``state``: gamma [1/s], k_max [J], hold [s]."""
    A = state.inverse_mass
    c = state.dq - 0.5 * hold * A.dot(state.coriolis) if hold > 0 else state.dq
    return HoldTerms(A, c, gamma * (k_max - state.kinetic_energy), hold)


def solve_sampled(state: SampledState, u_nom: np.ndarray, gamma: float, k_max: float,
                  hold: float, tau_ext: np.ndarray | None = None,
                  gravity: np.ndarray | None = None, terms: HoldTerms | None = None,
                  shift: np.ndarray | None = None) -> SampledSolution:
    """min ||u - u_nom||^2 s.t. G(u + tau_ext - g) <= 0 at ``state``; ``hold`` [s] the
    control period (0 = the continuous-time condition: the paper's closed form there);
    gamma [1/s]; k_max [J]; tau_ext, gravity [Nm] (None = 0).

    G is convex (D^-1 is positive definite), so the minimiser is the projection of w_nom
    onto {G <= 0} (``project_onto_quadric``). ``terms`` (``condition``'s) and ``shift``
    (``torque_shift``'s) when the caller has them already."""
    shift = torque_shift(u_nom, tau_ext, gravity) if shift is None else shift
    G = condition(state, gamma, k_max, hold) if terms is None else terms

    def result(w, status):
        g = G(w)
        return SampledSolution(w - shift, status, g, g0, G.hold_energy(w),
                               g - g0 if status != FilterStatus.INACTIVE else 0.0)

    w_nom = u_nom + shift
    loops = compiled.loops
    if hold > 0.0 and loops is not None:  # the lines below in one compiled call
        w = np.empty(len(w_nom))
        code, g0, hold_nominal, g, hold_w = loops.hold_projection(
            _f64(G.A), float(hold), _f64(G.c), float(G.offset), _f64(w_nom),
            QUADRIC_TOLERANCE, QUADRIC_STEPS, w)
        if code == 0:
            return SampledSolution(u_nom.copy(),
                                   FilterStatus.INACTIVE, g0, g0, hold_nominal, 0.0)
        if code > 0:
            return SampledSolution(w - shift, FilterStatus.ACTIVE if code == 1 else
                                   FilterStatus.INFEASIBLE, g, g0, hold_w, g - g0)
        # else a number the loops refuse: the reference below
    hold_nominal = G.hold_energy(w_nom)
    g0 = hold_nominal + float(G.c.dot(w_nom)) - G.offset  # G(w_nom), its two terms kept
    if g0 <= 0.0:  # most steps: nothing more to compute
        return SampledSolution(u_nom.copy(),
                               FilterStatus.INACTIVE, g0, g0, hold_nominal, 0.0)
    if hold <= 0.0:  # linear: the paper's closed form along c
        cc = float(G.c.dot(G.c))
        if cc < 1e-18:
            return result(w_nom, FilterStatus.ZERO_VELOCITY)
        return result(w_nom - (g0 / cc) * G.c, FilterStatus.ACTIVE)
    projected = project_onto_quadric(w_nom, hold * G.A, G.c, G.offset, g0)
    if projected is None:  # D^-1 not positive definite to rounding: an absurd state
        raise np.linalg.LinAlgError("D(q)^-1 is not positive definite")
    w, met = projected
    return result(w, FilterStatus.ACTIVE if met else FilterStatus.INFEASIBLE)


class CommandHistory:
    """The torques the filter sent, by the stamp [s] of the state each answered: what acts
    on the robot until a new command does, if each acts ``delay`` after its state."""

    def __init__(self, length: int = 256):
        self._items: deque[tuple[float, np.ndarray]] = deque(maxlen=length)

    def clear(self) -> None:
        self._items.clear()

    def resize(self, length: int) -> None:
        """Hold ``length`` commands (the newest kept): sized from command_delay."""
        if length != self._items.maxlen:
            self._items = deque(self._items, maxlen=length)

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
            applied: np.ndarray | None = None,
            gravity_compensated: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The state ``horizon`` [s] after ``stamp`` [s], integrating the model (semi-implicit
    Euler with substeps of at most ``step`` [s], gravity compensated by the robot, or, with
    ``gravity_compensated`` False as the filter has it, in the commands themselves) under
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
        ddq = model.forward_dynamics(q, dq, u, gravity=not gravity_compensated)
        dq = dq + h * ddq
        q = q + h * dq
        t += h
    return q, dq
