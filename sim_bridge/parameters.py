"""The parameters of node ``franka_sim``: its one table (docs/nodes.md is rendered from it,
config/sim.yaml is checked against it). Every sim parameter is read at start-up, so all
are read-only. Defaults that are SimConfig's come from SimConfig; the plant's from PLANTS.
"""

import math

from kecbf_ros.contract import BASE_FRAME
from kecbf_ros.param_table import Param

from .collision import (
    COLLISION_LINK,
    COLLISION_NORMAL,
    COLLISION_PATCH_RADIUS,
    COLLISION_POSITION,
    COLLISION_RADIUS,
    COLLISION_TRAVEL,
    TRANSIENT_REGIONS,
)
from .faults import STATE_FAULTS
from .mjcf import INTEGRATORS
from .panda_sim import SimConfig
from .plants import PLANTS

SCENARIOS = ("none", "contact_loss", "push", "power_injection", "collision")

_CONFIG = SimConfig()  # its defaults are the parameters'
PANDA_PLANT = PLANTS[_CONFIG.plant]


def _positive_or_nan(value) -> bool:
    return isinstance(value, float) and (math.isnan(value) or value > 0.0)


PLANT_PARAMETER = Param(
    "plant", _CONFIG.plant, "`panda` = rotor inertia, friction and the FCI's low-pass; "
    "`ideal` = the URDF's links alone; sets the defaults of armature, joint_damping, "
    "joint_friction and command_cutoff_hz", choices=tuple(PLANTS))
_PLANTS_NOTE = "plant `panda`; `ideal`: 0"
PARAMETERS = (
    Param("mode", "lockstep", "`lockstep`: each step waits for its command; `realtime`: "
          "1 kHz of wall time, the newest command held", choices=("lockstep", "realtime")),
    Param("clock", "sim", "`sim`: stamps are sim time and /clock is published (nodes use "
          "use_sim_time); `wall` (realtime only): each state stamped with this node's clock "
          "at its step, as a robot does, no /clock", choices=("sim", "wall")),
    Param("timestep", _CONFIG.timestep, "sim step [s]", low=0.0, high=0.01, above_low=True),
    Param("integrator", _CONFIG.integrator, "MuJoCo integrator", choices=INTEGRATORS),
    Param("urdf_path", "", "the arm's URDF; \"\" = the Panda of example-robot-data"),
    Param("joint_names", list(_CONFIG.joint_names), "the arm's moving joints, in the order "
          "of states and commands (the URDF's others are fixed at 0)", element="string"),
    Param("ee_frame", _CONFIG.ee_frame, "the body the external wrench acts at and is "
          "estimated at"),
    Param("base_frame", BASE_FRAME, "the frame of the wrench estimate (the arm's base link)"),
    Param("home", list(_CONFIG.home), "initial joint angles, one per joint [rad]"),
    Param("torque_limits", list(_CONFIG.torque_limits), "saturation of the command, one per "
          "joint [Nm]", low=0.0, above_low=True),
    Param("torque_rate_limit", _CONFIG.torque_rate_limit, "rate limit of the command, 0 = off "
          "[Nm/s]", low=0.0),
    Param("command_timeout", 0.02, "watchdog: no valid command for this long (sim time) = "
          "zero torque [s]", low=0.0, above_low=True),
    Param("lockstep_timeout", 0.5, "wall time to wait for the command of a step before "
          "counting it missed [s]", low=0.0, above_low=True),
    PLANT_PARAMETER,
    Param("armature", list(PANDA_PLANT.armature), "reflected rotor inertia, one per joint "
          "[kg m^2]", low=0.0, default_note=_PLANTS_NOTE),
    Param("joint_damping", list(PANDA_PLANT.joint_damping), "viscous friction, one per joint "
          "[Nm s/rad]", low=0.0, default_note=_PLANTS_NOTE),
    Param("joint_friction", list(PANDA_PLANT.joint_friction), "Coulomb friction, one per "
          "joint [Nm]", low=0.0, default_note=_PLANTS_NOTE),
    Param("friction_velocity", _CONFIG.friction_velocity, "Coulomb friction smoothing, "
          "fc tanh(dq / v) [rad/s]", low=0.0, above_low=True),
    Param("command_cutoff_hz", PANDA_PLANT.command_cutoff_hz, "first-order low-pass of the "
          "commanded torque, 0 = off [Hz]", low=0.0, default_note=_PLANTS_NOTE),
    Param("wrench_noise_std", list(_CONFIG.wrench_noise_std), "external wrench estimate "
          "noise [N, Nm]", low=0.0, size=6),
    Param("wrench_bias", list(_CONFIG.wrench_bias), "external wrench estimate bias [N, Nm]",
          size=6),
    Param("wrench_cutoff_hz", _CONFIG.wrench_cutoff_hz, "estimate low-pass, 0 = off [Hz]",
          low=0.0),
    Param("seed", _CONFIG.seed, "noise and jitter seed"),
    Param("scenario", "none", "built-in disturbance", choices=SCENARIOS),
    Param("release_time", 2.0, "contact_loss: the string is cut at [s]", low=0.0),
    Param("push_start", 0.5, "push: start [s]", low=0.0),
    Param("push_duration", 0.6, "push: half-sine length [s]", low=0.0, above_low=True),
    Param("push_peak", [0.0, 12.0, 0.0], "push: peak force, base frame [N]", size=3),
    Param("power", 0.5, "power_injection: P_ext [W]"),
    Param("collision_region", "chest", "collision: the ISO/TS 15066 body region in the arm's "
          "way (its effective mass, stiffness and limits)",
          check=lambda v: v in TRANSIENT_REGIONS,
          rule="a region ISO/TS 15066 permits transient contact on (not skull_forehead or "
               f"face): one of {list(TRANSIENT_REGIONS)}"),
    Param("collision_link", COLLISION_LINK, "collision: the arm's link that meets the body "
          "(a sphere of collision_radius around its frame's origin)"),
    Param("collision_radius", COLLISION_RADIUS, "collision: the arm's contact sphere [m]",
          low=0.0, above_low=True),
    Param("collision_position", list(COLLISION_POSITION), "collision: the centre of the "
          "body's pad face at rest, base frame [m]", size=3),
    Param("collision_normal", list(COLLISION_NORMAL), "collision: the direction the arm "
          "pushes the body (normalised)", size=3),
    Param("collision_patch_radius", COLLISION_PATCH_RADIUS, "collision: the pad face's "
          "radius [m]", low=0.0, above_low=True),
    Param("collision_travel", COLLISION_TRAVEL, "collision: how far the body yields on its "
          "slide before a wall clamps it [m]", low=0.0, above_low=True),
    Param("collision_mass", math.nan, "collision: the body's effective mass m_H, NaN = the "
          "region's [kg]", check=_positive_or_nan, rule="> 0, or NaN for the region's"),
    Param("collision_stiffness", math.nan, "collision: the pad's stiffness k, NaN = the "
          "region's [N/m]", check=_positive_or_nan, rule="> 0, or NaN for the region's"),
    Param("duration", 0.0, "stop after this much sim time, 0 = never [s]", low=0.0),
    Param("wait_for_subscribers", 0, "lockstep: joint_states subscribers to wait for before "
          "the first step", low=0, high=100),
    Param("wait_for_nodes", [], "lockstep: nodes (names) whose joint_states subscriptions "
          "it waits for too before the first step", element="string"),
    Param("start_timeout", 30.0, "wall time to wait for them [s]", low=0.0, above_low=True),
    Param("ground_truth_rows_per_message", 1, "sim/ground_truth rows a message: 1 = one per "
          "step; more travel in fewer messages (every row kept)", low=1, high=100),
    Param("command_delay_steps", 0, "lockstep: the command answering the state of step k "
          "is applied from step k + d", low=0, high=1000),
    Param("state_faults", [], "faults injected on the published joint states, seeded by "
          "seed; lockstep: `duplicate` (a state sent twice), `reorder` (the previous state "
          "sent again after the new one), `jump` (from then on every stamp 0.5 s later, "
          "once); realtime: `late` (a state held back 15 ms, no state meanwhile, then sent "
          "with its own stamp)", element="string",
          check=lambda v: all(k in STATE_FAULTS for k in v),
          rule=f"each one of {list(STATE_FAULTS)}"),
    Param("state_fault_probability", 0.0, "the chance of a state fault at each step",
          low=0.0, high=1.0),
    Param("command_delay_jitter_steps", 0, "lockstep: each command's delay is "
          "command_delay_steps plus a uniform 0..this many steps (seeded by seed)", low=0,
          high=1000),
)

# the parameters that are SimConfig fields of the same name
SIM_CONFIG_PARAMETERS = (
    "urdf_path", "joint_names", "ee_frame", "timestep", "integrator", "home", "armature",
    "joint_damping", "joint_friction",
    "friction_velocity", "command_cutoff_hz", "torque_limits", "torque_rate_limit",
    "wrench_noise_std", "wrench_bias", "wrench_cutoff_hz", "seed")


def resolved(given: dict) -> dict:
    """Every parameter's value as the node starts with ``given`` (its --params-file and
    -p values): the table's defaults, the plant's presets over them, ``given`` over both;
    each checked against its rule (InvalidParameter). What ``kecbf run --transport
    inprocess`` builds the robot from."""
    from kecbf_ros.param_table import defaults

    plant = given.get("plant", PLANT_PARAMETER.default)
    PLANT_PARAMETER.validate(plant)
    values = defaults(PARAMETERS)
    values.update(preset_defaults(plant), **given)
    for p in PARAMETERS:
        p.validate(values[p.name])
    return values


def preset_defaults(plant: str) -> dict:
    """The defaults a plant sets (a given value overrides them)."""
    preset = PLANTS[plant]
    return dict(armature=list(preset.armature), joint_damping=list(preset.joint_damping),
                joint_friction=list(preset.joint_friction),
                command_cutoff_hz=preset.command_cutoff_hz)
