"""Parameter tables: one per node, the README's tables are rendered from them, and the
rules hold at start-up as they do for live changes."""

import subprocess
import sys
from pathlib import Path

import pytest

from kecbf_ros.errors import InvalidParameter
from kecbf_ros.ros import controller_node, filter_node
from kecbf_ros.ros.parameters import Param, markdown_table
from sim_bridge import sim_node

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
TABLES = {"kecbf_filter": filter_node.PARAMETERS, "franka_sim": sim_node.PARAMETERS,
          "impedance_controller": controller_node.PARAMETERS}


@pytest.mark.parametrize("node", list(TABLES))
def test_the_readme_table_is_the_code_table(node):
    expected = markdown_table(TABLES[node])
    assert expected in README, (
        f"README's parameter table of {node} differs from the code's (run tools/"
        f"update_readme_tables.py); the code's is:\n"
        f"{expected}")


@pytest.mark.parametrize("node", list(TABLES))
def test_names_are_unique_and_defaults_follow_their_own_rules(node):
    names = [p.name for p in TABLES[node]]
    assert len(names) == len(set(names))
    for p in TABLES[node]:
        p.validate(p.default)


def test_rules_of_a_row():
    gamma = Param("gamma", 10.0, "gain [1/s]", low=0.0, high=1e4, above_low=True)
    for bad in (0.0, -1.0, 2e4, float("nan"), float("inf")):
        with pytest.raises(InvalidParameter, match=r"'gamma' = .* must be in \(0, 10000\] \[1/s\]"):
            gamma.validate(bad)
    gamma.validate(1e-9)
    limits = Param("limits", [1.0, 2.0], "box [Nm]", low=0.0, above_low=True, size=2)
    assert limits.ros_type == "double[2]"
    for bad in ([1.0], [1.0, 0.0], [1.0, float("nan")]):
        with pytest.raises(InvalidParameter, match="> 0 each, 2 values"):
            limits.validate(bad)
    choice = Param("mode", "a", "what", choices=("a", "b"))
    with pytest.raises(InvalidParameter, match=r"one of \['a', 'b'\]"):
        choice.validate("c")
    assert Param("n", 3, "count", low=0, high=9).descriptor().integer_range[0].to_value == 9
    assert Param("x", 1.0, "x [m]", low=0.0, high=2.0).descriptor().floating_point_range


@pytest.mark.parametrize("module, args, message", [
    ("kecbf_ros.ros.filter_node", ["-p", "external_input:=force"],
     "parameter 'external_input' = 'force' rejected: must be one of ['wrench', 'joint_torques']"),
    ("kecbf_ros.ros.filter_node", ["-p", "state_timeout:=0.0"],
     "parameter 'state_timeout' = 0.0 rejected: must be in (0, 10] [s]"),
    ("sim_bridge.sim_node", ["-p", "torque_limits:=[1.0]"],
     "parameter 'torque_limits' = [1.0] rejected: must be > 0 each, 7 values [Nm]"),
    ("kecbf_ros.ros.controller_node", ["-p", "setpoint_filter:=0.0"],
     "parameter 'setpoint_filter' = 0.0 rejected: must be in (0, 1]"),
])
def test_a_node_refuses_to_start_with_a_value_that_breaks_its_rule(module, args, message):
    proc = subprocess.run([sys.executable, "-m", module, "--ros-args", *args],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_parameters_read_only_at_start_refuse_a_change_with_the_reason(ros_context):
    """`kecbf param /franka_sim torque_limits ...` must not say "set" and change nothing:
    every sim parameter is read at start, so all are read-only; the filter's live ones
    take changes."""
    from rclpy.parameter import Parameter as RosParameter

    node = sim_node.FrankaSimNode(context=ros_context)
    try:
        result = node.set_parameters([RosParameter("torque_limits", value=[1.0] * 7)])[0]
        assert not result.successful and "read-only" in result.reason
        assert list(node.get_parameter("torque_limits").value) == [87.0] * 4 + [12.0] * 3
        assert all(not p.live for p in sim_node.PARAMETERS)
    finally:
        node.destroy_node()
