"""Parameter tables: one per node; the docs' tables and config files are checked against them,
and the rules hold at start-up as they do for live changes."""

import subprocess
import sys
from pathlib import Path

import pytest

from kecbf_ros.errors import InvalidParameter
from kecbf_ros.param_table import Param
from kecbf_ros.ros import controller_node, filter_node
from sim_bridge import sim_node

TABLES = {"kecbf_filter": filter_node.PARAMETERS, "franka_sim": sim_node.PARAMETERS,
          "impedance_controller": controller_node.PARAMETERS}


def test_the_docs_tables_are_the_code_tables():
    """docs/nodes.md's parameter tables and field tables are rendered from the code's."""
    from kecbf_ros.docs import NODES_DOC, part_names, updated

    text = NODES_DOC.read_text()
    assert set(part_names(text)) == {*TABLES, "status_fields", "ground_truth_fields"}
    assert updated(text) == text, "docs/nodes.md differs from the code's tables: run " \
                                  "tools/update_docs.py"


@pytest.mark.parametrize("node", list(TABLES))
def test_a_config_file_sets_only_what_it_changes_and_says_why(node):
    """config/*.yaml: every value a parameter of its node, each one different from the
    node's default (a copy of a default could only drift) and with a comment above it."""
    import yaml

    from kecbf_ros.param_table import defaults

    name = {"kecbf_filter": "filter", "franka_sim": "sim",
            "impedance_controller": "controller"}[node]
    path = Path(__file__).resolve().parents[1] / "config" / f"{name}.yaml"
    text = path.read_text()
    values = yaml.safe_load(text)[node]["ros__parameters"] or {}
    table = defaults(TABLES[node])
    lines = text.splitlines()
    for key, value in values.items():
        assert key in table, f"{path.name}: {key} is no parameter of {node}"
        assert value != table[key], f"{path.name}: {key} = {value!r} is the default"
        at = next(i for i, line in enumerate(lines) if line.strip().startswith(f"{key}:"))
        assert "#" in lines[at] or lines[at - 1].strip().startswith("#"), \
            f"{path.name}: {key} overrides the default without saying why"


def test_the_cores_defaults_are_the_nodes():
    """One source of defaults: the core's dataclasses take theirs from the node tables, or
    the tables from them."""
    from kecbf_ros.core.impedance import ImpedanceGains, SquareWave
    from kecbf_ros.core.params import FilterParams
    from kecbf_ros.param_table import defaults
    from sim_bridge.panda_sim import SimConfig
    from sim_bridge.plants import PLANTS

    filter_defaults = defaults(filter_node.PARAMETERS)
    assert FilterParams() == FilterParams.from_node_parameters(filter_defaults)
    controller = defaults(controller_node.PARAMETERS)
    assert all(controller[k] == v for k, v in vars(ImpedanceGains()).items())
    wave = SquareWave()
    assert (wave.axis, wave.step, wave.period, wave.start) == tuple(
        controller[f"square_{k}"] for k in ("axis", "step", "period", "start"))
    sim, config = defaults(sim_node.PARAMETERS), SimConfig()
    for key in ("timestep", "integrator", "friction_velocity", "torque_rate_limit",
                "wrench_cutoff_hz", "seed", "plant"):
        assert sim[key] == getattr(config, key), key
    for key in ("home", "torque_limits", "wrench_noise_std", "wrench_bias", "joint_names"):
        assert sim[key] == list(getattr(config, key)), key
    assert (sim["urdf_path"], sim["ee_frame"]) == (config.urdf_path, config.ee_frame)
    plant = PLANTS[sim["plant"]]
    assert sim["armature"] == list(plant.armature)
    assert sim["command_cutoff_hz"] == plant.command_cutoff_hz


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
    from kecbf_ros.ros.parameters import ros_descriptor

    assert ros_descriptor(Param("n", 3, "count", low=0, high=9)).integer_range[0].to_value == 9
    assert ros_descriptor(Param("x", 1.0, "x [m]", low=0.0, high=2.0)).floating_point_range


@pytest.mark.parametrize("module, args, message", [
    ("kecbf_ros.ros.filter_node", ["-p", "external_input:=force"],
     "parameter 'external_input' = 'force' rejected: must be one of ['wrench', 'joint_torques']"),
    ("kecbf_ros.ros.filter_node", ["-p", "state_timeout:=0.0"],
     "parameter 'state_timeout' = 0.0 rejected: must be in (0, 10] [s]"),
    ("sim_bridge.sim_node", ["-p", "torque_limits:=[1.0]"],
     "parameter 'torque_limits' = [1.0] rejected: must be 7 numbers > 0 [Nm]"),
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
