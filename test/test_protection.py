"""The protected configuration over real DDS: another node's parameter requests and
kecbf/k_max messages meet live_tuning, and every change, accepted or refused, is on
/diagnostics."""

import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from std_msgs.msg import Float64

from kecbf_ros.contract import PARAMETER_CHANGE
from kecbf_ros.ros.filter_node import SafetyFilterNode
from kecbf_ros.ros.spinning import make_executor


class Outsider:
    """A filter node, and another node of the domain that tries to change it."""

    def __init__(self, context, overrides):
        self.filter = SafetyFilterNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        self.node = Node("outsider", context=context)
        self.client = AsyncParameterClient(self.node, "/kecbf_filter")
        self.k_max_pub = self.node.create_publisher(Float64, "kecbf/k_max", 10)
        self.changes = []
        self.node.create_subscription(
            DiagnosticArray, "/diagnostics",
            lambda m: self.changes.extend(s for s in m.status if s.name == PARAMETER_CHANGE), 50)
        self.executor = make_executor(context)
        for node in (self.filter, self.node):
            self.executor.add_node(node)
        assert self.client.wait_for_services(timeout_sec=20)
        self.spin_until(lambda: self.k_max_pub.get_subscription_count() > 0)

    def spin_until(self, condition, timeout=20.0):
        end = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < end, "timed out"
            self.executor.spin_once(timeout_sec=0.05)

    def set(self, name, value):
        """The outsider's request, as `kecbf param set` (or `ros2 param set`) sends it."""
        future = self.client.set_parameters([Parameter(name, value=value)])
        self.spin_until(future.done)
        return future.result().results[0]

    def value(self, name):
        return self.filter.get_parameter(name).value

    def close(self):
        self.executor.shutdown()
        self.filter.destroy_node()
        self.node.destroy_node()


@pytest.fixture
def outsider(ros_context):
    o = Outsider(ros_context, {"k_max": 1.0})
    yield o
    o.close()


def test_bounded_refuses_what_weakens_the_limit_and_reports_every_attempt(outsider):
    o = outsider
    attempts = [("k_max", 1000.0, "k_max_ceiling"), ("gamma", 500.0, "gamma_range"),
                ("enabled", False, "allow_disable"), ("hold_condition", False, "bounded"),
                ("command_delay", 0.002, "bounded")]
    for name, value, why in attempts:
        before = o.value(name)
        result = o.set(name, value)
        assert not result.successful and why in result.reason, (name, result.reason)
        assert f"'{name}' = {value!r}" in result.reason  # the parameter and the value
        assert o.value(name) == before  # the running value stays
    assert o.set("k_max", 0.4).successful  # lowering
    assert o.set("k_max", 1.0).successful  # and back up to the ceiling
    assert o.set("gamma", 25.0).successful
    # the topic meets the same rules
    o.k_max_pub.publish(Float64(data=50.0))
    o.spin_until(lambda: o.filter.stats["rejected_k_max"] == 1)
    assert o.value("k_max") == 1.0
    # every attempt, accepted or refused, on /diagnostics (OK / WARN) with its fields
    o.spin_until(lambda: len(o.changes) >= len(attempts) + 4)
    by_value = {(kv["name"], kv["value"]): (s.level, kv) for s, kv in (
        (s, {v.key: v.value for v in s.values}) for s in o.changes)}
    level, kv = by_value[("k_max", "1000.0")]
    assert level == DiagnosticStatus.WARN and kv["accepted"] == "False"
    assert "k_max_ceiling" in kv["reason"] and kv["old"] == "1.0"
    assert kv["node"] == "/kecbf_filter"
    assert by_value[("k_max", "0.4")][0] == DiagnosticStatus.OK
    assert by_value[("k_max", "50.0")][0] == DiagnosticStatus.WARN  # the topic's
    assert o.filter.stats["refused_changes"] >= len(attempts) + 1


def test_locked_takes_no_live_change_and_open_any_valid_one(ros_context):
    locked = Outsider(ros_context, {"k_max": 1.0, "live_tuning": "locked"})
    try:
        for name, value in (("k_max", 0.5), ("gamma", 11.0), ("solver", "osqp")):
            result = locked.set(name, value)
            assert not result.successful and "locked" in result.reason
        assert locked.value("k_max") == 1.0
    finally:
        locked.close()
    opened = Outsider(ros_context, {"k_max": 1.0, "live_tuning": "open"})
    try:
        assert opened.set("k_max", 1000.0).successful
        assert opened.set("enabled", False).successful
        assert not opened.set("k_max", -1.0).successful  # still only valid values
    finally:
        opened.close()
