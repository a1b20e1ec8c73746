"""Any arm from a URDF (config/robots/): the step on each robot exceeds K_max without the
filter and stays within it with the filter (the energy recomputed from the bag's own
/robot_description), the filter's mass matrix is the sim's, joint states carry the URDF's
joint names, and a description that cannot be used is refused naming the file and field."""

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from kecbf_ros.robots import RobotError, load, robot, robot_names

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]
K_MAX = 1.0  # [J] the step scenario's
ROBOTS = Path(__file__).parents[1] / "config" / "robots"


def _run(out: Path, *args, transport: str = "inprocess", duration: str = "1.5",
         plots: bool = False) -> dict:
    proc = subprocess.run([*KECBF, "run", "--out", str(out), "--scenario", "step",
                           "--duration", duration, "--transport", transport, *args,
                           *([] if plots else ["--no-plots"])],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return json.loads((out / "summary.json").read_text())


def _energy_from_bag(bag) -> tuple[np.ndarray, list[str]]:
    """K(t) [J] of the bag's joint states through the bag's own URDF (Pinocchio, the
    joints it does not name locked): independent of the stack's ArmModel."""
    from kecbf_ros.bags.bagfile import BagReader

    description, states = None, []
    for m in BagReader(bag).messages(topics=["/robot_description", "franka/joint_states"]):
        if m.topic == "/robot_description":
            description = m.decode().data
        else:
            states.append(m.decode())
    assert description and states
    full = pin.buildModelFromXML(description)
    names = list(states[0].name)
    locked = [full.getJointId(n) for n in list(full.names)[1:] if n not in names]
    model = pin.buildReducedModel(full, locked, pin.neutral(full))
    data = model.createData()
    order = [model.joints[model.getJointId(n)].idx_q for n in names]
    energy = []
    for s in states:
        q, dq = np.zeros(model.nq), np.zeros(model.nv)
        q[order], dq[order] = s.position, s.velocity
        energy.append(pin.computeKineticEnergy(model, data, q, dq))
    return np.array(energy), names


@pytest.mark.parametrize("name", ["ur5", "xarm7"])
def test_the_step_exceeds_k_max_without_the_filter_and_stays_within_it_with(tmp_path, name):
    arm = robot(name)
    free = _run(tmp_path / "free", "--robot", name, "--filter", "none")
    filtered = _run(tmp_path / "filtered", "--robot", name, plots=True)
    assert len(filtered["plots"]) == 4  # the standard figures, one torque panel a joint
    for summary in (free, filtered):
        energy, joints = _energy_from_bag(summary["bag"])
        assert joints == list(arm.joint_names)  # the URDF's names, in the robot's order
        # the recomputed energy is the one the run reports
        assert energy.max() == pytest.approx(summary["max_kinetic_energy"], rel=0.02)
        summary["peak"] = energy.max()
    assert free["peak"] > 1.5 * K_MAX, free["peak"]
    assert filtered["peak"] <= 1.02 * K_MAX, filtered["peak"]
    assert filtered["peak"] > 0.5 * K_MAX  # the filter let the arm move
    assert filtered["missed_commands"] == 0


def test_the_nodes_over_dds_run_the_arm_as_the_inprocess_stack_does(tmp_path):
    """The three node processes take the robot's parameters (sim, controller, filter) as
    the in-process objects do: the same joint states to the bit, on the same topics."""
    from kecbf_ros.bags.bagfile import BagReader

    runs = [_run(tmp_path / t, "--robot", "ur5", transport=t)
            for t in ("dds", "inprocess")]
    states = [[m.data for m in BagReader(r["bag"]).messages(topics=["franka/joint_states"])]
              for r in runs]
    assert len(states[0]) > 1000 and states[0] == states[1]
    first = next(BagReader(runs[0]["bag"]).messages(topics=["franka/joint_states"]))
    assert list(first.decode().name) == list(robot("ur5").joint_names)


@pytest.mark.parametrize("name", robot_names())
def test_the_filters_mass_matrix_is_the_sims(name):
    from kecbf_ros.bringup.options import RunOptions
    from kecbf_ros.bringup.wiring import node_values
    from kecbf_ros.core.robot_model import ArmModel
    from sim_bridge.robot import build_robot

    # on the plant `ideal` (the Panda's plant `panda` adds rotor inertia the filter's
    # default model leaves out: docs/method.md)
    values = node_values(RunOptions(robot=name, scenario="step",
                                    overrides={"sim": {"plant": "ideal"}}))
    sim = build_robot(values["franka_sim"]).sim
    f = values["safety_filter"]
    arm = ArmModel(f["urdf_path"], f["joint_names"], f["ee_frame"], f["armature"])
    assert arm.joint_names == robot(name).joint_names == tuple(sim.joint_names)
    rng = np.random.default_rng(7)
    home = np.array(robot(name).home)
    for _ in range(5):
        q = home + rng.uniform(-0.5, 0.5, size=arm.dof)
        sim.reset(q)
        np.testing.assert_allclose(arm.mass_matrix(q), sim.mass_matrix(), rtol=0,
                                   atol=1e-9)
    sim.close()


def test_panda_yaml_is_the_nodes_defaults():
    """The Panda runs on the nodes' own defaults (wiring adds nothing for it): its
    description must say what those defaults are."""
    from kecbf_ros.bringup.scenarios import SCENARIOS
    from kecbf_ros.core.impedance import CONTROLLER_PARAMETERS
    from kecbf_ros.core.params import FILTER_PARAMETERS
    from kecbf_ros.param_table import defaults
    from sim_bridge.parameters import PARAMETERS as SIM_PARAMETERS

    arm = robot("panda")
    sim, controller, filt = (defaults(t) for t in (SIM_PARAMETERS, CONTROLLER_PARAMETERS,
                                                  FILTER_PARAMETERS))
    for table in (sim, controller, filt):
        assert tuple(table["joint_names"]) == arm.joint_names
        assert table["ee_frame"] == arm.ee_frame
    assert sim["base_frame"] == filt["base_frame"] == arm.base_frame
    assert tuple(sim["home"]) == tuple(controller["home"]) == arm.home
    assert tuple(sim["torque_limits"]) == tuple(filt["torque_limits"]) == arm.torque_limits
    assert sim["command_cutoff_hz"] == filt["robot_command_cutoff"] == arm.command_cutoff_hz
    assert sim["torque_rate_limit"] == filt["robot_torque_rate_limit"] == \
        arm.torque_rate_limit
    step = SCENARIOS["step"].controller  # the step scenario's move, on the Panda
    assert (step["square_axis"], step["square_step"]) == (arm.step_axis, arm.step_size)
    for table in (sim, controller, filt):
        assert Path(table["urdf_path"] or arm.urdf).name == arm.urdf.name


def test_every_robot_loads_with_limits_from_its_urdf():
    for name in robot_names():
        arm = robot(name)
        assert arm.dof == len(arm.home) == len(arm.torque_limits) == len(arm.velocity_limits)
        assert all(t > 0 for t in arm.torque_limits)
    ur5 = robot("ur5")  # no torque_limits in its file: the URDF's efforts
    assert ur5.torque_limits == (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
    assert {"ur5", "xarm7", "panda"} <= set(robot_names())


def _description(tmp_path: Path, name: str = "ur5", **change) -> Path:
    """A copy of config/robots/NAME.yaml with ``change`` (None: the field removed)."""
    raw = yaml.safe_load((ROBOTS / f"{name}.yaml").read_text())
    raw["urdf"] = str(robot(name).urdf)
    for key, value in change.items():
        if value is None:
            raw.pop(key)
        else:
            raw[key] = value
    path = tmp_path / f"my_{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def test_a_missing_field_is_refused_naming_the_file_and_the_field(tmp_path):
    path = _description(tmp_path, ee_frame=None)
    with pytest.raises(RobotError, match=rf"{re.escape(str(path))}: ee_frame: missing"):
        load(path)


def test_an_unknown_joint_name_is_refused_naming_the_joint(tmp_path):
    joints = list(robot("ur5").joint_names)
    joints[2] = "elbow"
    path = _description(tmp_path, joint_names=joints)
    with pytest.raises(RobotError) as err:
        load(path)
    assert str(path) in str(err.value) and "joint_names" in str(err.value)
    assert "'elbow'" in str(err.value) and "elbow_joint" in str(err.value)


def test_a_urdf_without_inertias_is_refused_naming_the_link(tmp_path):
    text = robot("ur5").urdf.read_text()
    stripped = re.sub(r"<inertial>.*?</inertial>", "", text, flags=re.S)
    assert stripped != text
    urdf = tmp_path / "ur5_no_inertia.urdf"
    urdf.write_text(stripped)
    path = _description(tmp_path, urdf=str(urdf))
    with pytest.raises(RobotError) as err:
        load(path)
    assert f"{path}: urdf:" in str(err.value) and "<inertial>" in str(err.value)


def test_a_bad_value_is_refused_with_what_is_allowed(tmp_path):
    cases = {"home": ([0.0, 1.0], "6 numbers, one per joint"),
             "ee_frame": ("hand", "not a link of ur5_robot.urdf"),
             "plants": (["panda"], "Panda's identified plant only"),
             "step": ({"axis": "w", "size": 0.3}, "axis: one of"),
             "torque_rate_limit": (-1, "a number >= 0")}
    for field, (value, why) in cases.items():
        path = _description(tmp_path, **{field: value})
        with pytest.raises(RobotError, match=rf"{re.escape(str(path))}: {field}: .*"
                                             rf"{re.escape(why)}"):
            load(path)
    path = _description(tmp_path, colour="red")
    with pytest.raises(RobotError, match="colour: unknown"):
        load(path)


def test_kecbf_run_refuses_an_unknown_robot_and_a_plant_it_lacks(tmp_path):
    for args, why in ((["--robot", "kuka"], "robots: ["),
                      (["--robot", "ur5", "--set", "sim.plant=panda"], "ideal")):
        proc = subprocess.run([*KECBF, "run", "--out", str(tmp_path), "--no-plots", *args],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0
        assert why in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.mcap"))


def test_the_robot_files_cite_their_plant_data():
    for name in robot_names():
        text = (ROBOTS / f"{name}.yaml").read_text()
        first = text.splitlines()[0]
        assert first.startswith("#") and "example-robot-data" in text.split("urdf:")[0]
        if name != "panda":
            assert "No rotor inertia or joint friction" in " ".join(text.replace("#", " ").split())


def test_a_sweep_over_robots(tmp_path):
    spec = tmp_path / "robots.yaml"
    spec.write_text("base: {scenario: step, filter: agnostic, duration: 1.2}\n"
                    "grid: {robot: [ur5, xarm7]}\n")
    proc = subprocess.run([*KECBF, "sweep", str(spec), "--out", str(tmp_path / "out"),
                           "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = list(csv.DictReader((tmp_path / "out" / "results.csv").open()))
    assert sorted(r["robot"] for r in rows) == ["ur5", "xarm7"]
    for r in rows:
        assert not r["error"] and 0.5 < float(r["peak_over_k_max"]) <= 1.02, r


def test_experiments_robots_writes_the_figure_and_the_table(tmp_path):
    proc = subprocess.run([*KECBF, "experiments", "--robots", "--duration", "1.2", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "robot_steps.png").stat().st_size > 10_000
    table = (tmp_path / "robots.md").read_text().splitlines()
    assert [line.split("|")[1].strip() for line in table[2:]] == robot_names()
    for line in table[2:]:
        free, filtered = (float(x) for x in line.split("|")[5:7])
        assert filtered <= 1.02 * K_MAX < free, line


def test_a_yaml_file_is_read_again_when_its_text_changes_and_each_reader_has_a_copy(tmp_path):
    """read_yaml parses each text once (a sweep reads the same config files for every
    case): a file rewritten at once, to the same size, reads as its new text, and what a
    caller changes in its copy is not what the next caller gets."""
    from kecbf_ros.paths import read_yaml

    path = tmp_path / "a.yaml"
    path.write_text("k: {x: 1}\n")
    first = read_yaml(path)
    first["k"]["x"] = 99
    assert read_yaml(path) == {"k": {"x": 1}}
    path.write_text("k: {x: 2}\n")  # the same size, within the filesystem's time tick
    assert read_yaml(path) == {"k": {"x": 2}}
    path.write_text("k: [\n")
    with pytest.raises(yaml.YAMLError):
        read_yaml(path)
