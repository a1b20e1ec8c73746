"""The output gate: the one checkpoint every command of the filter passes (the node's, the
in-process runner's and kecbf refilter's, through ``EnergyFilter.step`` and the node's
cycle), whatever produced it: a filtered torque, the nominal passed through, braking for a
stale input, or a fallback.

What leaves it is finite and inside the torque box, component by component, and either
meets every active condition (conditions.py: the energy condition as configured, the
contact rows) at the torque the robot will apply of it (the rate box's clip, where the
robot's rate limit is modelled), to ``GATE_TOLERANCE``, or it is the most braking torque
(boxed.py: the box torque, inside the rate box where modelled, that makes the largest
condition value smallest), flagged ``infeasible`` when even that violates them and
``solver_failed`` when the candidate failed the check but the box holds a torque that
meets them. With contact rows stacked, that torque stays damping-only as the stack's own
answers do (stacking.py): it adds no energy that the nominal, as the robot would apply
it, would not (``Damping``), and brakes the rows as far as that allows. Where a point
could be braked only by speeding up the rest of the arm, the filter does not. The check
is made here, on the candidate, and not trusted to the solver that produced it; the one
shortcut, the node's default step in one compiled call (default_step.py), makes the same
check on its own answer in the same call and leaves any answer that fails it to this path.

Without a condition (the filter disabled, a stale state, a fault) the gate only boxes:
a disabled filter's nominal is clipped into the box; braking for a stale state or after a
fault is ``hold_torque``: zero where the robot compensates gravity, else the gravity
torque (the last known one), inside the box.
"""

from typing import NamedTuple

import numpy as np

from kecbf_ros.core.boxed import GATE_TOLERANCE, most_braking_of
from kecbf_ros.core.compiled import all_finite
from kecbf_ros.core.conditions import Box, Condition, worst
from kecbf_ros.core.result import FilterStatus


class Damping(NamedTuple):
    """The damping-only bound of a stack: the energy ``condition`` without the rate
    reserve (the safety power's) no higher than at the ``nominal`` [Nm] as the robot would
    apply it, clipped into ``box`` (the rate box where modelled, else the torque box)."""

    condition: Condition
    nominal: np.ndarray
    box: Box

    @property
    def reference(self) -> np.ndarray:
        """The nominal as the robot would apply it [Nm]."""
        return self.box.clip(self.nominal)

    def cap(self) -> Condition:
        """The bound as a condition, <= 0 where it holds [W]."""
        c = self.condition
        return c._replace(e=c.e - c.value(self.reference), name="damping_only")


class GateCase(NamedTuple):
    """What one command is checked against: the active ``conditions`` (empty: none
    applies), the ``torque_box`` [Nm] and, where the robot's rate limit is modelled, the
    ``applied_box`` [Nm] it clips the command to (None: it applies the command);
    ``damping``: the bound the most braking torque keeps as well (contact rows stacked),
    None: none."""

    conditions: tuple[Condition, ...]
    torque_box: Box
    applied_box: Box | None = None
    damping: Damping | None = None

    @property
    def solve_box(self) -> Box:
        """Where the answers live: the rate box where modelled, else the torque box."""
        return self.applied_box if self.applied_box is not None else self.torque_box

    def applied(self, u: np.ndarray) -> np.ndarray:
        """The torque the robot applies of the command u [Nm]."""
        return u if self.applied_box is None else self.applied_box.clip(u)

    def value(self, u: np.ndarray) -> float:
        """The largest condition value at the torque applied of u [W]."""
        return worst(self.conditions, self.applied(u))


class Gated(NamedTuple):
    """The gate's answer: the command [Nm], its status, and the largest condition value
    at the torque applied of it [W] (NaN without conditions)."""

    torque: np.ndarray
    status: FilterStatus
    value: float
    replaced: bool  # the candidate failed the check: the torque is the gate's own


def gate(u: np.ndarray, status: FilterStatus, case: GateCase,
         braking: np.ndarray | None = None) -> Gated:
    """``u`` with its ``status`` if it passes, else the most braking torque, flagged.
    ``braking``: that torque, where the caller computed it with ``most_braking_of`` for
    the same case (it is not computed twice)."""
    if not case.conditions:  # nothing to meet: boxed, finite
        if np.isfinite(u).all() and case.torque_box.contains(u):
            return Gated(u, status, float("nan"), False)
        safe = case.torque_box.clip(np.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0))
        return Gated(safe, status if np.isfinite(u).all() else FilterStatus.SOLVER_FAILED,
                     float("nan"), True)
    if all_finite(u) and case.torque_box.contains(u):  # finite, boxed: valued once
        value = case.value(u)
        if value <= GATE_TOLERANCE:
            return Gated(u, status, value, False)
    if braking is None:
        damping = case.damping
        braking = most_braking_of(case.conditions, case.solve_box) if damping is None else \
            most_braking_of(case.conditions, case.solve_box, damping.cap(), damping.reference)
    value = case.value(braking)
    flagged = FilterStatus.INFEASIBLE if value > GATE_TOLERANCE else FilterStatus.SOLVER_FAILED
    if status == FilterStatus.INFEASIBLE and flagged == FilterStatus.INFEASIBLE:
        replaced = not np.array_equal(u, braking)
    else:
        replaced = True
    return Gated(braking, flagged, value, replaced)


def hold_torque(torque_box: Box, gravity: np.ndarray | None) -> np.ndarray:
    """The braking command where no condition can be evaluated [Nm]: zero torque (the
    robot's gravity compensation holds the arm), or ``gravity`` g(q) where the robot does
    not compensate it, inside the box."""
    zero = np.zeros(len(torque_box.lower))
    return torque_box.clip(zero if gravity is None else np.asarray(gravity, dtype=float))
