"""What one filter step returns: a FilterResult, whose status is a FilterStatus."""

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class FilterStatus(StrEnum):
    """What the output gate decided for one command (core/gate.py). A StrEnum:
    ``FilterStatus.ACTIVE == "active"``; ``code`` is the number kecbf/status carries.
    Members are only ever appended: a code never changes meaning."""

    INACTIVE = "inactive"  # the condition holds at u_nom, inside the box: u == u_nom, bit for bit
    ACTIVE = "active"  # the condition shaped u: the least change of u_nom that meets it in the box
    INFEASIBLE = "infeasible"  # no torque of the box meets it: the most braking one
    ZERO_VELOCITY = "zero_velocity"  # dq ~ 0: no torque can add energy, u_nom passes (boxed)
    DISABLED = "disabled"  # the filter is off: u_nom passes, brought inside the box
    SOLVER_FAILED = "solver_failed"  # the candidate failed the gate: the most braking torque
    SATURATED = "saturated"  # u_nom outside the box, its boxed least change meets the condition
    STALE_STATE = "stale_state"  # no fresh joint state: zero torque (gravity held), unfiltered
    FAULT = "fault"  # the step raised: zero torque (gravity held), counted, on /diagnostics

    @property
    def code(self) -> int:
        """The status as a number (kecbf/status's ``status`` field; docs/nodes.md)."""
        return _CODES[self]

    @classmethod
    def from_code(cls, code: float) -> "FilterStatus | None":
        """The member of a recorded code, None for NaN or an unknown code."""
        try:
            return _MEMBERS[int(code)]
        except (ValueError, KeyError, OverflowError):
            return None

    @property
    def acts(self) -> bool:
        """The returned torque is not the nominal one."""
        return self not in (FilterStatus.INACTIVE, FilterStatus.ZERO_VELOCITY,
                            FilterStatus.DISABLED)

    @property
    def braking_fallback(self) -> bool:
        """No candidate met every condition: the returned torque is the gate's most braking
        one (or, for a stale state or a fault, zero torque with gravity held)."""
        return self in (FilterStatus.INFEASIBLE, FilterStatus.SOLVER_FAILED,
                        FilterStatus.STALE_STATE, FilterStatus.FAULT)


_MEMBERS = dict(enumerate(FilterStatus))
# What each status means, for the docs' table of codes (docs/nodes.md)
STATUS_MEANINGS = {
    FilterStatus.INACTIVE: "the condition holds at the nominal, inside the box: the nominal, "
                           "bit for bit",
    FilterStatus.ACTIVE: "the condition bound: the least change of the nominal that meets it "
                         "inside the box",
    FilterStatus.INFEASIBLE: "no torque of the box meets the condition: the most braking one",
    FilterStatus.ZERO_VELOCITY: "at rest (|dq| < 1e-9 rad/s) with the paper's condition: no "
                                "torque adds energy, the nominal passes",
    FilterStatus.DISABLED: "the filter is off (`enabled` false): the nominal, clipped into "
                           "the box",
    FilterStatus.SOLVER_FAILED: "the candidate failed the gate's check (or the model's terms "
                                "failed): the most braking torque, which meets the condition",
    FilterStatus.SATURATED: "the nominal lies outside the box and its clip into the box meets "
                            "the condition: that clip",
    FilterStatus.STALE_STATE: "no joint state within state_timeout: zero torque (gravity held "
                              "without the robot's compensation), not filtered",
    FilterStatus.FAULT: "the step raised: zero torque (the last gravity torque without the "
                        "robot's compensation), counted, ERROR on /diagnostics",
}
_CODES = {member: code for code, member in _MEMBERS.items()}


@dataclass(slots=True)
class FilterResult:
    """One filter step: the torque [Nm] shape (n,), energies [J], powers [W]. Read-only
    by convention once returned (``dataclasses.replace`` makes a changed copy): not
    frozen, because a frozen dataclass's constructor costs five times a plain one's on the
    1 kHz path.

    ``psi_nominal`` and ``psi`` are the condition imposed (Psi >= 0 holds) at the nominal
    and at the returned torque; ``safety_power`` is what the correction changes of the
    energy per second (``dq . (u - u_nom)`` for the paper's filter) between what the robot
    applies of the nominal and of the command, never positive (but a fraction of a watt
    where the rate-limit condition corrects: docs/method.md).
    """

    torque: np.ndarray
    kinetic_energy: float
    k_max: float
    h: float
    psi_nominal: float
    safety_power: float
    external_power: float
    active: bool
    status: FilterStatus
    solve_time_us: float
    gamma: float
    psi: float = 0.0
    # compensations (sampled.py): the energy at the state the condition was imposed at
    # [J] (predicted command_delay ahead), the delay assumed [s], and the energy a held
    # torque adds within a period, per second [W] (0 with the hold condition off)
    predicted_kinetic_energy: float = math.nan
    command_delay: float = 0.0
    hold_energy: float = 0.0
    # contact energy (contact_energy.py): the point closest to its limit among
    # params.contact_points: its index (-1: none), frame, energy [J] and limit [J]
    contact_point: int = -1
    contact_frame: str = ""
    contact_energy: float = math.nan
    contact_energy_limit: float = math.nan
    # [Nm/s] the robot's torque-rate limit the condition held for (0 = not modelled)
    torque_rate_limit: float = 0.0
    # [W] the active condition's value at the torque the robot applies of the command
    # (<= GATE_TOLERANCE: it holds), NaN where no condition applies (disabled, stale, fault)
    condition_value: float = math.nan

    @property
    def infeasible(self) -> bool:
        return self.status.braking_fallback
