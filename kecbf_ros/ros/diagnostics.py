"""The ``/diagnostics`` message every node publishes at about 10 Hz."""

import math

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN,
          "ERROR": DiagnosticStatus.ERROR}


def diagnostics(node_name: str, stamp: Time, level: str, message: str,
                values: dict) -> DiagnosticArray:
    status = DiagnosticStatus(level=LEVELS[level], name=node_name, message=message,
                              hardware_id="kecbf_ros")
    status.values = [KeyValue(key=k, value=_fmt(v)) for k, v in values.items()]
    array = DiagnosticArray()
    array.header.stamp = stamp
    array.status = [status]
    return array


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else str(value)
    return str(value)
