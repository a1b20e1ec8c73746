"""What one filter step returns: a FilterResult, whose status is a FilterStatus."""

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np


class FilterStatus(StrEnum):
    """What a step did. A StrEnum: ``FilterStatus.ACTIVE == "active"``."""

    INACTIVE = "inactive"  # the condition holds at u_nom: u == u_nom, bit for bit
    ACTIVE = "active"  # the condition shaped u: the least change of u_nom that meets it
    INFEASIBLE = "infeasible"  # no torque of the box meets it: the most braking one
    ZERO_VELOCITY = "zero_velocity"  # dq ~ 0: no torque can add energy, u_nom passes
    DISABLED = "disabled"  # the filter is off: u_nom passes, the status is still published
    SOLVER_FAILED = "solver_failed"  # no usable answer: the most braking torque (or zero)

    @property
    def acts(self) -> bool:
        """The returned torque is not the nominal one."""
        return self not in (FilterStatus.INACTIVE, FilterStatus.ZERO_VELOCITY,
                            FilterStatus.DISABLED)

    @property
    def braking_fallback(self) -> bool:
        """No torque met every condition: the returned one brakes as hard as the box lets."""
        return self in (FilterStatus.INFEASIBLE, FilterStatus.SOLVER_FAILED)


@dataclass(frozen=True)
class FilterResult:
    """One filter step: the torque [Nm] shape (n,), energies [J], powers [W].

    ``psi_nominal`` and ``psi`` are the condition imposed (Psi >= 0 holds) at the nominal
    and at the returned torque; ``safety_power`` is what the correction changes of the
    energy per second (``dq . (u - u_nom)`` for the paper's filter), never positive.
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

    @property
    def infeasible(self) -> bool:
        return self.status.braking_fallback
