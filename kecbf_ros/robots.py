"""The arms the stack runs: one description each in ``config/robots/NAME.yaml`` (the URDF in
example-robot-data, joint names, frames, home pose, limits, the step scenario's move, and
which FCI-like behaviours the robot has). ``kecbf run --robot NAME`` builds the sim, the
controller and the filter from it; the Panda is the default. Plain data, no rclpy."""

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from kecbf_ros.errors import KecbfError

AXES = ("x", "y", "z")
REQUIRED = ("urdf", "joint_names", "ee_frame", "base_frame", "home", "step",
            "command_cutoff_hz", "torque_rate_limit", "plants")
OPTIONAL = ("torque_limits", "velocity_limits", "gains")
GAINS = ("translational_stiffness", "translational_damping", "rotational_stiffness",
         "rotational_damping", "nullspace_stiffness", "nullspace_damping")
PLANT_NAMES = ("panda", "ideal")


class RobotError(KecbfError):
    """A robot description that cannot be used: names the file and the field."""


@dataclass(frozen=True)
class Robot:
    """One arm: ``urdf`` (absolute path), joints in the order of states and commands,
    ``home`` [rad], ``torque_limits`` [Nm] and ``velocity_limits`` [rad/s] (the URDF's
    unless the file says), the step's ``step_axis`` and ``step_size`` [m], the robot's
    command low-pass [Hz] and torque-rate limit [Nm/s] (0: it has none), its plants."""

    name: str
    urdf: Path
    joint_names: tuple[str, ...]
    ee_frame: str
    base_frame: str
    home: tuple[float, ...]
    torque_limits: tuple[float, ...]
    velocity_limits: tuple[float, ...]
    step_axis: str
    step_size: float
    command_cutoff_hz: float
    torque_rate_limit: float
    plants: tuple[str, ...]
    gains: tuple[tuple[str, float], ...] = ()  # the controller's, where not its defaults

    @property
    def dof(self) -> int:
        return len(self.joint_names)


def robots_dir() -> Path:
    from kecbf_ros.paths import config_dir

    return config_dir() / "robots"


def robot_names() -> list[str]:
    return sorted(p.stem for p in robots_dir().glob("*.yaml"))


def robot(name: str = "panda") -> Robot:
    """The description of ``name`` (RobotError naming the file and the field)."""
    path = robots_dir() / f"{name}.yaml"
    if not path.is_file():
        raise RobotError(f"--robot {name!r}: no {path} (robots: {robot_names()})")
    return load(path)


def load(path: Path) -> Robot:
    import yaml

    from kecbf_ros.paths import read_yaml

    def bad(field: str, why: str) -> RobotError:
        return RobotError(f"{path}: {field}: {why}")

    try:
        raw = read_yaml(path)
    except yaml.YAMLError as err:
        raise RobotError(f"{path}: not YAML: {err}") from None
    if not isinstance(raw, dict):
        raise RobotError(f"{path}: a mapping of {list(REQUIRED)}")
    for field in REQUIRED:
        if field not in raw:
            raise bad(field, "missing")
    unknown = sorted(set(raw) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        raise bad(unknown[0], f"unknown; the fields are {list(REQUIRED + OPTIONAL)}")
    urdf = _urdf_path(raw["urdf"])
    if urdf is None:
        raise bad("urdf", f"{raw['urdf']!r} is not a file under example-robot-data's robots")
    joints = _movable_joints(urdf, bad)
    names = raw["joint_names"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise bad("joint_names", "a list of the URDF's joint names")
    missing = [n for n in names if n not in joints]
    if missing:
        raise bad("joint_names", f"{missing} are not movable joints of {urdf.name} (its "
                                 f"joints: {list(joints)})")
    links = _links(urdf)
    for field in ("ee_frame", "base_frame"):
        if raw[field] not in links:
            raise bad(field, f"{raw[field]!r} is not a link of {urdf.name}")
    dof = len(names)
    home = _numbers(raw["home"], dof, "home", bad)
    torque = _numbers(raw["torque_limits"], dof, "torque_limits", bad) \
        if "torque_limits" in raw else tuple(joints[n][0] for n in names)
    velocity = _numbers(raw["velocity_limits"], dof, "velocity_limits", bad) \
        if "velocity_limits" in raw else tuple(joints[n][1] for n in names)
    if not all(x > 0 for x in torque):
        raise bad("torque_limits", f"{list(torque)}: each > 0 [Nm] (give them where the "
                                   "URDF has none)")
    step = raw["step"]
    if not (isinstance(step, dict) and step.get("axis") in AXES and
            isinstance(step.get("size"), int | float) and abs(step["size"]) <= 1.0):
        raise bad("step", f"{step!r}: {{axis: one of {list(AXES)}, size: -1..1 [m]}}")
    plants = tuple(raw["plants"]) if isinstance(raw["plants"], list) else ()
    if not plants or any(p not in PLANT_NAMES for p in plants) or \
            ("panda" in plants and path.stem != "panda"):
        raise bad("plants", f"{raw['plants']!r}: from {list(PLANT_NAMES)} (`panda` is the "
                            "Panda's identified plant only)")
    for field in ("command_cutoff_hz", "torque_rate_limit"):
        if not (isinstance(raw[field], int | float) and math.isfinite(raw[field])
                and raw[field] >= 0):
            raise bad(field, f"{raw[field]!r}: a number >= 0 (0: none)")
    gains = raw.get("gains") or {}
    if not isinstance(gains, dict) or set(gains) - set(GAINS) or not all(
            isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in gains.values()):
        raise bad("gains", f"{gains!r}: numbers >= 0 for any of {list(GAINS)}")
    return Robot(path.stem, urdf, tuple(names), raw["ee_frame"], raw["base_frame"], home,
                 torque, velocity, step["axis"], float(step["size"]),
                 float(raw["command_cutoff_hz"]), float(raw["torque_rate_limit"]), plants,
                 tuple((k, float(v)) for k, v in gains.items()))


def _urdf_path(relative) -> Path | None:
    from kecbf_ros.paths import cmeel_share_dir

    if not isinstance(relative, str):
        return None
    path = Path(relative) if Path(relative).is_absolute() else \
        cmeel_share_dir() / "example-robot-data" / "robots" / relative
    return path if path.is_file() else None


def _movable_joints(urdf: Path, bad) -> dict[str, tuple[float, float]]:
    """Each movable joint's (effort, velocity) limits (0 where the URDF has none); a link
    without inertia on a moving chain is refused: the filter needs the URDF's inertias."""
    root = ET.parse(urdf).getroot()
    massless = {link.get("name") for link in root.findall("link")
                if link.find("inertial") is None}
    joints = {}
    for joint in root.findall("joint"):
        if joint.get("type") in ("revolute", "continuous", "prismatic"):
            child = joint.find("child").get("link")
            if child in massless:
                raise bad("urdf", f"{urdf.name}: link {child!r} of joint {joint.get('name')!r} "
                                  "has no <inertial>: the filter's energy needs every "
                                  "moving link's inertia")
            limit = joint.find("limit")
            joints[joint.get("name")] = (
                float(limit.get("effort", 0.0)) if limit is not None else 0.0,
                float(limit.get("velocity", 0.0)) if limit is not None else 0.0)
    return joints


def _links(urdf: Path) -> set[str]:
    return {link.get("name") for link in ET.parse(urdf).getroot().findall("link")}


def _numbers(value, size: int, field: str, bad) -> tuple[float, ...]:
    if not (isinstance(value, list) and len(value) == size and
            all(isinstance(x, int | float) and math.isfinite(x) for x in value)):
        raise bad(field, f"{value!r}: {size} numbers, one per joint")
    return tuple(float(x) for x in value)
