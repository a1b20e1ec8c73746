"""What a rate-limited robot applies, and the energy condition for it; the paper's velocity
rate limiter.

**The applied torque.** The FCI limits the rate of the torque to 1000 Nm/s, 1 Nm a cycle,
after its torque box: a command acts as the robot applies it, within ``r dt`` of the torque
applied before. ``AppliedTorque`` rebuilds that from the commands sent (it matches the
sim's ideal plant exactly).

**The condition.** A torque that pushes cannot be turned into a braking one at once: while
the limit ramps a torque whose power ``P = dq . u`` is positive down, it keeps adding
energy. At the fastest ramp (each joint's torque against its velocity at r) P falls at
``r ||dq||_1``, and ``P^2 / (2 r ||dq||_1)`` is added; the reserve counts on a fraction
beta of that ramp,

    R(u) = max(0, dq . u)^2 / (2 beta r ||dq||_1)   [J]

(the filter parameter ``rate_reserve_fraction``; dq held over the ramp). The barrier is
``h_r = K_max - K - R(a)`` with a the applied torque, and its discrete-time condition
``h_r(k+1) >= (1 - gamma dt) h_r(k)`` reads

    G_rate(u) = G(u + shift) + gamma R(a_prev) + (R(u) - R(a_prev)) / dt <= 0,

G the hold condition (sampled.py), convex since R is. It is solved on the rate box: in
closed form where the power is positive and the answer lies in the box (a convex quadric
there, ``project_onto_quadric``), else on its tangent plane in the rate box (that plane's
exact boxed least change, stacking.py and qp.py), else exactly on the box (boxed.py);
where no torque of the box meets it, the box torque that makes it smallest. beta is
measured, not derived (docs/method.md, "A rate-limited robot"): a parameter whose range
the node checks.
"""

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from kecbf_ros.core import compiled
from kecbf_ros.core.boxed import least_change
from kecbf_ros.core.compiled import f64
from kecbf_ros.core.conditions import Box, Condition, with_reserve
from kecbf_ros.core.continuous import ZERO_VELOCITY
from kecbf_ros.core.qp import (
    CONSTRAINT_TOLERANCE,
    QUADRIC_STEPS,
    QUADRIC_TOLERANCE,
    QpSolver,
    clip,
    project_onto_quadric,
)
from kecbf_ros.core.result import FilterStatus
from kecbf_ros.core.sampled import HoldTerms, SampledSolution, SampledState
from kecbf_ros.core.stacking import solve_on_tangent_planes


class AppliedTorque:
    """The torque [Nm] the robot applies, rebuilt from the commands sent: each limited to
    ``rate`` [Nm/s] from the one before (the FCI's torque-rate limit, in the robot, after the
    torque box), over the periods between their stamps (a missed cycle lets it move on).
    Starts from zero, as the robot does."""

    def __init__(self) -> None:
        self.torque: np.ndarray | None = None
        self._stamp: float | None = None
        # the last box and what it was asked for: the filter's condition and then add()
        # ask for the same one every step
        self._box = None

    def reset(self) -> None:
        self.torque, self._stamp, self._box = None, None, None

    def box(self, rate: float, period: float, limits: np.ndarray, stamp: float | None = None):
        """(lower, upper) [Nm]: what the robot can apply next (one ``period`` [s] on, or
        until ``stamp`` [s] when given), within the torque box ``limits``."""
        memo = self._box
        if memo is not None and memo[0] == (rate, period, stamp) and memo[1] is limits:
            return memo[2]
        previous = np.zeros(len(limits)) if self.torque is None else self.torque
        periods = 1.0
        if stamp is not None and self._stamp is not None:
            periods = max(1.0, round((stamp - self._stamp) / period))
        step = rate * period * periods
        loops = compiled.loops  # compiled.py: the same numbers in under half the time
        if loops is not None and len(limits) <= loops.MAX_JOINTS:  # made read-only
            box = loops.rate_box(f64(previous), step, f64(limits))
        else:
            box = (clip(previous - step, -limits, limits), clip(previous + step, -limits, limits))
            for bound in box:  # handed out again: nobody may change them in place
                bound.setflags(write=False)
        self._box = ((rate, period, stamp), limits, box)
        return box

    def add(self, stamp: float, command: np.ndarray, rate: float, period: float,
            limits: np.ndarray) -> None:
        """One command [Nm] sent for the state at ``stamp`` [s]."""
        if self._stamp is not None and stamp < self._stamp:
            self.reset()  # time went backwards (a restart, a replay): start again
        lower, upper = self.box(rate, period, limits, stamp)
        loops = compiled.loops  # compiled.py: the same numbers in a third of the time
        self.torque = loops.clip(f64(command), lower, upper) if loops is not None and \
            len(limits) <= loops.MAX_JOINTS else clip(command, lower, upper)
        self._stamp, self._box = stamp, None


class RateTerms(NamedTuple):
    """G_rate's terms (module docstring), what its closed form projects with: ``hold``
    the hold condition's on w = u + ``shift`` [Nm]; ``dq`` [rad/s] where it is imposed;
    ``ramp`` [W/s] the power ramp counted on; ``period`` [s]; ``gamma`` [1/s];
    ``reserve_now`` [J] R of the torque applied now. ``rate_condition`` gives G_rate in the
    one form (conditions.py)."""

    hold: HoldTerms
    shift: np.ndarray
    dq: np.ndarray
    ramp: float
    period: float
    gamma: float
    reserve_now: float

    def reserve(self, u: np.ndarray) -> float:
        """R(u) [J]."""
        return reserve_of(self.dq, u, self.ramp)

    def value(self, u: np.ndarray) -> float:
        return self.hold(u + self.shift) + self.gamma * self.reserve_now + \
            (self.reserve(u) - self.reserve_now) / self.period

    def gradient(self, u: np.ndarray) -> np.ndarray:
        return self.hold.gradient(u + self.shift) + \
            self.dq * (max(0.0, float(self.dq.dot(u))) / (self.ramp * self.period))

    def quadratic(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(P, b, e) of G_rate where the power is positive: 1/2 u^T P u + b^T u + e."""
        G = self.hold
        # np.outer's own product, without its Python wrapper
        P = G.hold * G.A + self.dq[:, None] * self.dq / (self.ramp * self.period)
        b = G.hold * G.A.dot(self.shift) + G.c
        e = G(self.shift) + (self.gamma * self.reserve_now - self.reserve_now / self.period)
        return P, b, e


def reserve_of(dq: np.ndarray, u: np.ndarray, ramp: float) -> float:
    """R(u) = max(0, dq . u)^2 / (2 ramp) [J]: the energy a torque's power could still add
    while the rate limit ramps it down at ``ramp`` [W/s]."""
    power = max(0.0, float(dq.dot(u)))
    return power * power / (2.0 * ramp)


class RateLimited(NamedTuple):
    """The rate-limit condition's answer: the command [Nm], its status, the condition
    imposed at the torque the robot applies of it, the hold energy [W] there, the plain
    hold condition G there (the safety power's) [W]; the condition in the one form, the
    rate box, and the most braking torque where it was computed (None: not)."""

    torque: np.ndarray
    status: FilterStatus
    condition: float
    hold_energy: float
    plain_condition: float
    rate: Condition
    box: Box
    braking: np.ndarray | None


def solve_rate_limited(state: SampledState, G: HoldTerms, shift: np.ndarray,
                       hold_answer: SampledSolution, u_nom: np.ndarray, params,
                       stamp: float, applied: AppliedTorque, qp: QpSolver,
                       plain: Condition | None = None) -> RateLimited:
    """The least correction of u_nom [Nm] under G_rate on the rate box, given the hold
    condition's own answer (``solve_sampled``'s): kept where the torque the robot applies
    of it meets G_rate (clipped into the torque box, which changes nothing the robot
    applies). ``params`` (FilterParams): gamma, the rate limit [Nm/s], the control period
    [s], the torque box [Nm] and beta (module docstring); stamp [s] of the state; ``plain``:
    G on the command in the one form, where the caller has it."""
    u, status = hold_answer.torque, hold_answer.status
    condition_at_u, hold_energy = hold_answer.condition, hold_answer.hold_energy
    gamma, rate, period = params.gamma, params.torque_rate_limit, params.control_period
    limits, reserve_fraction = params.torque_limit_array, params.rate_reserve_fraction
    lower, upper = applied.box(rate, period, limits, stamp)
    rate_box = Box(lower, upper)
    dq = state.dq
    # [W/s] the ramp counted on; dq = 0 leaves no power to ramp (the reserve is then 0)
    ramp = reserve_fraction * rate * max(float(np.abs(dq).sum()), ZERO_VELOCITY)
    reserve_now = 0.0 if applied.torque is None else reserve_of(dq, applied.torque, ramp)
    rc = RateTerms(G, shift, dq, ramp, period, gamma, reserve_now)
    condition = rate_condition(rc, plain)
    if condition.value(rate_box.clip(u)) <= CONSTRAINT_TOLERANCE:
        if not params.torque_box.contains(u):  # outside the box: the robot clips it anyway
            u = clip(u, -limits, limits)
            status = FilterStatus.SATURATED if status == FilterStatus.INACTIVE else status
        return RateLimited(u, status, condition_at_u, hold_energy, condition_at_u, condition,
                           rate_box, None)
    boxed, braking = _rate_closed_form(rc, u_nom, lower, upper), None
    if boxed is not None:
        status = FilterStatus.ACTIVE
    else:  # on its tangent planes in the rate box, closed by a step along -D dq
        boxed, status, _ = solve_on_tangent_planes([], condition, u_nom, u, upper,
                                                   state.mass.dot(state.dq), qp, lower)
    if boxed is None:  # none found there: the exact least change on the rate box
        boxed, how = least_change(condition, u_nom, rate_box)
        status = _STATUS_OF[how]
        braking = boxed if how == "infeasible" else None
    w = boxed + shift
    return RateLimited(boxed, status, condition.value(boxed), G.hold_energy(w), G(w),
                       condition, rate_box, braking)


def rate_condition(rc: RateTerms, base: Condition | None = None) -> Condition:
    """G_rate in the one form (conditions.py): the hold condition on u (``base``, made
    here if not given), plus the reserve ``max(0, dq . u)^2 / (2 ramp period)`` and
    ``gamma R(a_prev) - R(a_prev) / period``."""
    G = rc.hold
    if base is None:
        base = G.on_command(rc.shift)
    return with_reserve(base, rc.dq, 1.0 / (rc.ramp * rc.period),
                        rc.gamma * rc.reserve_now - rc.reserve_now / rc.period)


_STATUS_OF = {"inside": FilterStatus.INACTIVE, "saturated": FilterStatus.SATURATED,
              "active": FilterStatus.ACTIVE, "infeasible": FilterStatus.INFEASIBLE}


def _rate_closed_form(rc: RateTerms, u_nom: np.ndarray, lower: np.ndarray,
                      upper: np.ndarray) -> np.ndarray | None:
    """G_rate's minimiser in closed form, where it is the QP's: where the torque's power is
    positive, G_rate is the convex quadratic of ``rc.quadratic()``; the projection of u_nom
    onto {that <= 0} is the minimiser of G_rate's problem too when its power is positive
    there (the two functions agree around it and both are convex, so it meets the
    optimality conditions) and, when it lies in the rate box, of the boxed problem. Else
    None (its tangent plane then). Compiled where the loops are (_loops.rate_closed_form:
    the same operations, numpy's products, so its bits)."""
    loops = compiled.loops
    if loops is not None and len(u_nom) <= loops.MAX_JOINTS:
        G, out = rc.hold, np.empty(len(u_nom))
        code = loops.rate_closed_form(
            f64(G.A), f64(G.c), float(G.offset), float(G.hold), f64(rc.shift), f64(rc.dq),
            float(rc.ramp), float(rc.period), float(rc.gamma), float(rc.reserve_now),
            f64(u_nom), f64(lower), f64(upper), QUADRIC_TOLERANCE, QUADRIC_STEPS,
            CONSTRAINT_TOLERANCE, out)
        if code >= 0:
            return out if code == 1 else None
    P, b, e = rc.quadratic()
    g0 = 0.5 * float(u_nom.dot(P).dot(u_nom)) + float(b.dot(u_nom)) + e
    if g0 <= 0.0:
        return None  # u_nom meets it here: not the case this path is for
    projected = project_onto_quadric(u_nom, P, b, -e, g0)
    if projected is None:  # not positive definite
        return None
    v, met = projected
    if not met or float(rc.dq.dot(v)) <= 0.0 or \
            not ((v <= upper + CONSTRAINT_TOLERANCE).all() and
                 (v >= lower - CONSTRAINT_TOLERANCE).all()) or \
            rc.value(v) > CONSTRAINT_TOLERANCE:
        return None
    return v


# [s] a gap in the states this long restarts the limiter from the raw velocity: a hundred
# 1 kHz cycles, beyond which the last velocity says nothing about the next (a restart, a
# replay, a stalled robot), while a few missed cycles are still limited across.
LIMITER_RESET_AFTER = 0.1


class VelocityRateLimiter:
    """The paper's velocity rate limiter against measurement noise:

    ``dq_k = dq_{k-1} + clip(dq_k - dq_{k-1}, -dt a_max, dt a_max)``, a_max [rad/s^2] per
    joint (0 = off), dt [s] from the measurement stamps. The first sample, a stamp that
    does not advance, or a gap over ``reset_after`` [s] starts again from the raw value.
    """

    def __init__(self, a_max: Sequence[float], reset_after: float = LIMITER_RESET_AFTER):
        self.a_max = a_max
        self.reset_after = reset_after
        self._last: np.ndarray | None = None
        self._last_stamp: float | None = None

    @property
    def a_max(self) -> np.ndarray:
        """[rad/s^2] per joint, 0 = that joint unlimited."""
        return self._a_max

    @a_max.setter
    def a_max(self, value: Sequence[float]) -> None:
        self._a_max = np.require(value, dtype=float, requirements="CA")
        self._every_joint_limited = bool((self._a_max > 0.0).all())

    def reset(self) -> None:
        self._last, self._last_stamp = None, None

    def limited(self, dq: np.ndarray, stamp: float) -> np.ndarray:
        """dq [rad/s] shape (n,), stamp [s] -> limited dq, from the last committed sample;
        nothing is remembered (``commit`` does that)."""
        if self._last is None or self._last_stamp is None:
            return dq.copy()
        dt = stamp - self._last_stamp
        if dt <= 0.0 or dt > self.reset_after:
            return dq.copy()
        loops = compiled.loops  # compiled.py: the same numbers, a fifth of the time
        if loops is not None and len(dq) <= loops.MAX_JOINTS:
            out = np.empty(len(dq))
            loops.velocity_limited(f64(dq), f64(self._last), self._a_max, dt, out)
            return out
        step = dt * self._a_max
        limited = self._last + clip(dq - self._last, -step, step)
        return limited if self._every_joint_limited else np.where(self._a_max > 0.0, limited, dq)

    def commit(self, dq_limited: np.ndarray, stamp: float) -> None:
        """The limited velocity [rad/s] at ``stamp`` [s] the next sample is limited from."""
        self._last, self._last_stamp = dq_limited.copy(), stamp

    def __call__(self, dq: np.ndarray, stamp: float) -> np.ndarray:
        """``limited`` and ``commit`` at once."""
        out = self.limited(dq, stamp)
        self.commit(out, stamp)
        return out.copy()
