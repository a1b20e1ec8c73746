"""The ``kecbf/status`` row of a command, by field name (contract.STATUS_FIELDS). No rclpy:
the node, ``kecbf refilter`` and the in-process runner pack the same rows."""

import math

from kecbf_ros.contract import STATUS_FIELDS, labelled_row


def status_values(stamp_s: float, result, nominal_age: float = 0.0,
                  external_age: float = -1.0, human_point_age: float = -1.0,
                  protective_stop: bool = False) -> tuple[float, ...]:
    """The kecbf/status fields (STATUS_FIELDS) of one FilterResult, by name; nominal_age
    [s]: how much older than the state its nominal is, -1 = none (braking only);
    external_age, human_point_age [s]: the same of its external estimate and of the
    person's point, -1 = none."""
    predicted = result.predicted_kinetic_energy
    return labelled_row(STATUS_FIELDS, dict(
        stamp_s=stamp_s, kinetic_energy=result.kinetic_energy, k_max=result.k_max,
        h=result.h, psi_nominal=result.psi_nominal, safety_power=result.safety_power,
        external_power=result.external_power, active=float(result.active),
        solve_time_us=result.solve_time_us, gamma=result.gamma,
        predicted_kinetic_energy=result.kinetic_energy if math.isnan(predicted) else predicted,
        command_delay=result.command_delay, hold_energy=result.hold_energy,
        **contact_fields(result), torque_rate_limit=result.torque_rate_limit,
        nominal_age=nominal_age, stale_state=float(result.status == "stale_state"),
        external_age=external_age, human_point_age=human_point_age,
        status=result.status.code, protective_stop=float(protective_stop)))


def contact_fields(result) -> dict:
    """The status's contact fields of one FilterResult (0, 0, -1 without points)."""
    if result.contact_point < 0:
        return dict(contact_energy=0.0, contact_energy_limit=0.0, contact_point=-1.0)
    return dict(contact_energy=result.contact_energy,
                contact_energy_limit=result.contact_energy_limit,
                contact_point=float(result.contact_point))


def zero_torque_status(stamp_s: float, kinetic_energy: float, params,
                       protective_stop: bool = False) -> tuple[float, ...]:
    """The kecbf/status of the braking command sent without filtering (stale state): the
    energy is that of the last state [J]; no power, no solve."""
    from kecbf_ros.core.result import FilterStatus

    return labelled_row(STATUS_FIELDS, dict(
        stamp_s=stamp_s, kinetic_energy=kinetic_energy, k_max=params.k_max,
        h=params.k_max - kinetic_energy, psi_nominal=0.0, safety_power=0.0,
        external_power=0.0, active=0.0, solve_time_us=0.0, gamma=params.gamma,
        predicted_kinetic_energy=kinetic_energy, command_delay=params.command_delay,
        hold_energy=0.0, contact_energy=0.0, contact_energy_limit=0.0, contact_point=-1.0,
        torque_rate_limit=params.torque_rate_limit, nominal_age=-1.0, stale_state=1.0,
        external_age=-1.0, human_point_age=-1.0, status=FilterStatus.STALE_STATE.code,
        protective_stop=float(protective_stop)))
