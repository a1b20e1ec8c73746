"""The filter's parameters: the node's table (the one source of every default) and
FilterParams, the snapshot of it the math reads.

``FILTER_PARAMETERS`` is what the ``kecbf_filter`` node declares (names, defaults, units,
rules, live or read-only); ``docs/nodes.md`` is rendered from it and ``config/filter.yaml``
is checked against it. ``FilterParams`` takes its defaults from it (``FilterParams()`` is
the node's filter with its defaults; ``FilterParams.paper()`` the paper's, every
compensation off) and ``FilterParams.from_node_parameters`` is the one mapping from the
node's names to the core's. ``FilterParams.validate`` checks what the math needs (finite,
signs, sizes); the table's ranges are the node's operating rules on top.
"""

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from kecbf_ros.contract import (
    BASE_FRAME,
    CONTROL_PERIOD,
    PANDA_COMMAND_CUTOFF,
    PANDA_EE_FRAME,
    PANDA_JOINT_FRICTION,
    PANDA_JOINTS,
    PANDA_TORQUE_LIMITS,
    PANDA_TORQUE_RATE_LIMIT,
    PANDA_VELOCITY_RATE_LIMITS,
)
from kecbf_ros.core.conditions import Box
from kecbf_ros.core.contact_energy import ISO_TS_15066_REGIONS, ContactPoint, contact_points
from kecbf_ros.errors import InvalidParameter
from kecbf_ros.param_table import Param, defaults

SOLVERS = ("closed_form", "osqp")
EXTERNAL_SOURCES = ("wrench", "joint_torques")  # interaction-aware: where tau_ext comes from
COMMAND_TRIGGERS = ("nominal", "state")  # what makes a command (ros/input_matching.py)
MSG_TYPES = ("JointState", "Float64MultiArray")
LIVE_TUNING = ("bounded", "locked", "open")  # what a live change may do (ros/live_tuning.py)

FILTER_PARAMETERS = (
    Param("gamma", 10.0, "CBF gain, alpha(h) = gamma h; gamma * control_period < 1, as the "
          "discrete-time condition needs [1/s]", live=True, low=0.0, high=1e3,
          above_low=True),
    Param("k_max", 1.0, "kinetic energy limit [J]", live=True, low=0.0, high=1e3),
    Param("enabled", True, "false = pass-through (status still published)", live=True),
    Param("interaction_aware", False, "use the external load estimate", live=True),
    Param("external_input", "wrench", "aware mode source: `wrench` (J^T F of "
          "franka/external_wrench) or `joint_torques` (franka/external_joint_torques)",
          live=True, choices=EXTERNAL_SOURCES),
    Param("solver", "closed_form", "how the paper's condition is solved in the torque box: "
          "`closed_form` (its closed form, exact boxed search where the box binds) or `osqp`; "
          "the output gate checks either", live=True, choices=SOLVERS),
    Param("torque_limits", list(PANDA_TORQUE_LIMITS), "one per joint: the box every command "
          "lies in (the output gate's) [Nm]", live=True, low=0.0, above_low=True),
    Param("velocity_rate_limit", list(PANDA_VELOCITY_RATE_LIMITS), "one per joint: "
          "acceleration bound of the velocity rate limiter, 0 = off [rad/s^2]", live=True,
          low=0.0),
    Param("state_timeout", 0.01, "a joint state older than this is stale [s]", live=True,
          low=0.0, high=10.0, above_low=True),
    Param("nominal_timeout", 0.01, "a nominal older than this is stale: braking only [s]",
          live=True, low=0.0, high=10.0, above_low=True),
    Param("gravity_compensated", True, "the robot compensates gravity (FCI): g = 0 in the "
          "constraint"),
    Param("urdf_path", "", "the arm's URDF; \"\" = the Panda of example-robot-data"),
    Param("joint_names", list(PANDA_JOINTS), "joint order of states and commands"),
    Param("ee_frame", PANDA_EE_FRAME, "the URDF frame the external wrench estimate refers "
          "to (its origin)"),
    Param("base_frame", BASE_FRAME, "the frame of kecbf/human_point (the arm's base link)"),
    Param("armature", [0.0] * 7, "one per joint: reflected rotor inertia added to D(q); "
          "0 = the URDF's links [kg m^2]", low=0.0),
    Param("command_delay", 0.0, "how late the command acts after the state it answers; the "
          "condition is imposed at the state predicted then, 0 = no delay assumed [s]",
          live=True, low=0.0, high=1.0),
    Param("hold_condition", True, "the discrete-time condition over each torque's hold; "
          "false with command_delay 0 and rate_limit_condition false = the paper's filter, "
          "bit for bit", live=True),
    Param("control_period", CONTROL_PERIOD, "the robot's cycle: each torque is held this "
          "long [s]", live=True, low=0.0, high=0.1, above_low=True),
    Param("estimate_command_delay", False, "estimate how late the commands act from the "
          "torque the robot reports (joint-state effort), on /diagnostics"),
    Param("robot_command_cutoff", PANDA_COMMAND_CUTOFF, "the robot's command low-pass, for "
          "the delay estimate (FCI: 100; the sim's ideal plant: 0 = none) [Hz]", low=0.0),
    Param("robot_torque_rate_limit", PANDA_TORQUE_RATE_LIMIT, "the robot's torque-rate "
          "limit, for the delay estimate and rate_limit_condition; 0 = none [Nm/s]",
          low=0.0),
    Param("rate_limit_condition", True, "the condition holds for the torque as the robot "
          "applies it, rate-limited to robot_torque_rate_limit, and counts what a pushing "
          "torque adds while the limit ramps it down (its low-pass is not modelled)",
          live=True),
    Param("rate_reserve_fraction", 0.1, "the fraction beta of the fastest torque ramp the "
          "rate-limit condition's reserve counts on; (0, 1], smaller is more cautious and "
          "slower (docs/method.md: 0.02 holds K_max on a true step at gamma 50, 0.1 is 4 % "
          "over there) [1]",
          live=True, low=0.0, high=1.0, above_low=True),
    Param("max_joint_velocity", 20.0, "a joint state with a speed beyond this is refused as "
          "implausible (the Panda's limits are 2.6 rad/s) [rad/s]", live=False, low=0.0,
          above_low=True),
    Param("max_joint_position", 100.0, "a joint state with a position beyond this is refused "
          "as implausible [rad]", live=False, low=0.0, above_low=True),
    Param("max_nominal_torque", 1e4, "a nominal torque beyond this on any joint is refused "
          "as implausible (treated as zero: braking) [Nm]", live=False, low=0.0,
          above_low=True),
    Param("max_external_force", 1e4, "an external wrench with a force component beyond this "
          "is refused as implausible [N]", live=False, low=0.0, above_low=True),
    Param("max_external_torque", 1e4, "an external wrench torque component or external "
          "joint torque beyond this is refused as implausible [Nm]", live=False, low=0.0,
          above_low=True),
    Param("supervisor_timeout", 0.0, "the supervisor's heartbeat (kecbf/heartbeat) must come "
          "at least this often on the node's clock, else the filter makes a protective "
          "stop; with a supervisor the node starts stopped; 0 = no supervisor [s]", low=0.0,
          high=60.0),
    Param("stop_margin", 0.5, "the protective stop's standstill watch: how long beyond "
          "ln(K0 / 1e-4 J) / gamma the arm may take to come to rest [s]", low=0.0,
          high=60.0),
    Param("stop_handover", True, "a failed standstill (not at rest in time, or moving "
          "during the stop) hands over to the robot's own stop: the filter stops "
          "commanding, and the robot's watchdog stops the arm; false: ERROR only"),
    Param("command_trigger", "nominal", "`nominal`: one command per nominal torque, from "
          "the state it answers (deterministic in lockstep); `state`: one per joint state at "
          "once, with the newest nominal of that state or an earlier one, within "
          "nominal_timeout (the controller leaves the robot's loop; a nominal acts one cycle "
          "later)", choices=COMMAND_TRIGGERS),
    Param("nominal_msg_type", "JointState", "type of kecbf/nominal_torque (a "
          "Float64MultiArray is in joint_names order)", choices=MSG_TYPES),
    Param("command_msg_type", "JointState", "type of franka/torque_command (a "
          "Float64MultiArray is in joint_names order)", choices=MSG_TYPES),
    Param("status_rows_per_message", 1, "kecbf/status rows a message: 1 = one per command; "
          "more travel in fewer messages (every row kept, the rest sent within 20 ms)",
          low=1, high=100),
    Param("contact_frames", [], "URDF frames whose contact energy is limited (their "
          "origins), [] = none", live=True, element="string"),
    Param("contact_energy_limits", [], "one per contact frame, or [] to use "
          "contact_body_regions [J]", live=True, element="double", low=0.0),
    Param("contact_body_regions", [], "one ISO/TS 15066 region per contact frame (its "
          "energy limit), or [] to use contact_energy_limits", live=True, element="string",
          check=lambda v: all(r in ISO_TS_15066_REGIONS for r in v),
          rule=f"each one of {list(ISO_TS_15066_REGIONS)}"),
    Param("contact_reduced_mass", False, "regions only: ISO's reduced mass of arm and body "
          "region instead of the arm's effective mass", live=True),
    Param("contact_torque_uncertainty", list(PANDA_JOINT_FRICTION), "one per joint: a bound "
          "on unmodelled joint torques (friction) the contact rows hold against; default the "
          "Panda's Coulomb friction, 0 = a frictionless arm [Nm]", live=True, low=0.0),
    Param("human_point_timeout", 0.5, "kecbf/human_point older than this (from the state's "
          "stamp) is stale: the rows use each point's motion [s]", live=True, low=0.0,
          high=60.0, above_low=True),
    Param("live_tuning", "bounded", "what a live change may do: `bounded` only within the "
          "start-up envelope (k_max up to k_max_ceiling, gamma within gamma_range, nothing "
          "that weakens the guarantee); `locked` no live change; `open` any valid value "
          "(development)", choices=LIVE_TUNING),
    Param("k_max_ceiling", 0.0, "bounded: the highest k_max a live change (parameter or "
          "kecbf/k_max) may set, 0 = the k_max given at start [J]", low=0.0, high=1e3),
    Param("gamma_range", [0.5, 200.0], "bounded: the gammas a live change may set [1/s]",
          low=0.0, above_low=True, size=2),
    Param("allow_disable", False, "bounded: `enabled` may be set false live"),
)
TIMEOUT_PARAMETERS = ("state_timeout", "nominal_timeout", "human_point_timeout")
# the door's bounds on inputs (ros/filter_cycle.py): beyond them an input is implausible
PLAUSIBILITY_PARAMETERS = ("max_joint_position", "max_joint_velocity", "max_nominal_torque",
                           "max_external_force", "max_external_torque")

_NODE = defaults(FILTER_PARAMETERS)


def _points_of(values: dict) -> tuple[ContactPoint, ...]:
    """The contact points of the node's contact_* parameters (absent: the table's)."""
    get = values.get
    return contact_points(list(get("contact_frames") or []),
                          [float(x) for x in get("contact_energy_limits") or []],
                          list(get("contact_body_regions") or []),
                          bool(get("contact_reduced_mass", _NODE["contact_reduced_mass"])))


def _rate_limit_of(values: dict) -> float:
    """[Nm/s] the torque-rate limit the condition holds for: robot_torque_rate_limit with
    rate_limit_condition, else 0 (not modelled)."""
    if not values.get("rate_limit_condition", _NODE["rate_limit_condition"]):
        return 0.0
    return float(values.get("robot_torque_rate_limit", _NODE["robot_torque_rate_limit"]))


@dataclass(frozen=True)
class FilterParams:
    """One consistent snapshot of the filter's tuning; defaults: the node's.

    gamma [1/s] > 0 with gamma * control_period < 1; k_max [J] >= 0; torque_limits [Nm] > 0,
    shape (n,);
    velocity_rate_limit [rad/s^2] >= 0, shape (n,), 0 = off for that joint;
    command_delay [s] >= 0: how late the command acts (the predictor, sampled.py);
    hold_condition: the discrete-time condition over one control_period [s] (sampled.py);
    contact_points: points whose contact energy is limited too (contact_energy.py);
    contact_torque_uncertainty [Nm] >= 0, shape (n,): unmodelled joint torque (friction)
    the contact rows hold against; torque_rate_limit [Nm/s] >= 0: the robot's (the FCI's
    1000 Nm/s), 0 = not modelled (rate_limit.py); rate_reserve_fraction in (0, 1]: the
    share of the fastest ramp its reserve counts on.
    """

    gamma: float = _NODE["gamma"]
    k_max: float = _NODE["k_max"]
    enabled: bool = _NODE["enabled"]
    interaction_aware: bool = _NODE["interaction_aware"]
    solver: str = _NODE["solver"]
    torque_limits: tuple[float, ...] = tuple(_NODE["torque_limits"])
    velocity_rate_limit: tuple[float, ...] = tuple(_NODE["velocity_rate_limit"])
    gravity_compensated: bool = _NODE["gravity_compensated"]
    command_delay: float = _NODE["command_delay"]
    hold_condition: bool = _NODE["hold_condition"]
    control_period: float = _NODE["control_period"]
    contact_points: tuple[ContactPoint, ...] = _points_of(_NODE)
    contact_torque_uncertainty: tuple[float, ...] = tuple(_NODE["contact_torque_uncertainty"])
    torque_rate_limit: float = _rate_limit_of(_NODE)
    rate_reserve_fraction: float = _NODE["rate_reserve_fraction"]

    @classmethod
    def paper(cls, **changes) -> "FilterParams":
        """The paper's filter: every compensation off (bit for bit its closed form)."""
        return cls(**{"hold_condition": False, "command_delay": 0.0,
                      "torque_rate_limit": 0.0, **changes})

    @cached_property
    def torque_limit_array(self) -> np.ndarray:
        """``torque_limits`` as a read-only float array [Nm], made once per snapshot (a
        tuple turned into an array costs more than the arithmetic done with it)."""
        limits = np.array(self.torque_limits, dtype=float)
        limits.setflags(write=False)
        return limits

    @cached_property
    def torque_box(self) -> Box:
        """The symmetric box of ``torque_limits`` (conditions.Box) [Nm], made once per
        snapshot like the array."""
        lower = -self.torque_limit_array
        lower.setflags(write=False)
        return Box(lower, self.torque_limit_array)

    @property
    def sampled(self) -> bool:
        """Any compensation on; off = the paper's filter, bit for bit."""
        return self.hold_condition or self.command_delay > 0.0 or self.torque_rate_limit > 0.0

    def validate(self, dof: int = 7) -> "FilterParams":
        """Return self, or raise InvalidParameter naming the first broken rule."""
        check_gamma(self.gamma)
        check_k_max(self.k_max)
        if self.solver not in SOLVERS:
            raise InvalidParameter("solver", self.solver, f"one of {list(SOLVERS)}")
        check_vector("torque_limits", self.torque_limits, dof, strictly_positive=True)
        check_vector("velocity_rate_limit", self.velocity_rate_limit, dof, strictly_positive=False)
        check_number("command_delay", self.command_delay, lambda x: 0.0 <= x <= 1.0,
                     "a number in [0, 1] [s], 0 = no delay assumed")
        check_number("control_period", self.control_period, lambda x: 0.0 < x <= 0.1,
                     "a number in (0, 0.1] [s]")
        check_vector("contact_torque_uncertainty", self.contact_torque_uncertainty, dof,
                     strictly_positive=False)
        check_number("torque_rate_limit", self.torque_rate_limit, lambda x: x >= 0.0,
                     "a finite number >= 0 [Nm/s], 0 = not modelled")
        check_number("rate_reserve_fraction", self.rate_reserve_fraction,
                     lambda x: 0.0 < x <= 1.0, "a number in (0, 1]")
        # h(k+1) >= (1 - gamma dt) h(k) contracts only for gamma dt < 1 (docs/method.md)
        if not self.gamma * self.control_period < 1.0:
            raise InvalidParameter("gamma", self.gamma, f"gamma * control_period < 1 "
                                   f"(control_period {self.control_period:g} s: gamma < "
                                   f"{1.0 / self.control_period:g} 1/s)")
        for point in self.contact_points:
            if not isinstance(point, ContactPoint) or not math.isfinite(point.limit) or \
                    point.limit < 0 or (point.human_mass is not None and
                                        not point.human_mass > 0):
                raise InvalidParameter("contact_points", point, "ContactPoints with a "
                                       "limit >= 0 [J] and a human mass > 0 [kg] or None")
        return self

    @classmethod
    def from_node_parameters(cls, values: dict) -> "FilterParams":
        """The filter node's parameters (its names: ``rate_limit_condition`` with
        ``robot_torque_rate_limit`` [Nm/s] give ``torque_rate_limit``; the contact_* ones
        give ``contact_points``) as FilterParams, not yet validated; a name absent takes
        the node's default. The one mapping of the node and of ``kecbf refilter``."""
        base = cls()
        get = values.get
        return cls(
            gamma=float(get("gamma", base.gamma)), k_max=float(get("k_max", base.k_max)),
            enabled=bool(get("enabled", base.enabled)),
            interaction_aware=bool(get("interaction_aware", base.interaction_aware)),
            solver=str(get("solver", base.solver)),
            torque_limits=tuple(float(x) for x in get("torque_limits", base.torque_limits)),
            velocity_rate_limit=tuple(float(x) for x in get("velocity_rate_limit",
                                                             base.velocity_rate_limit)),
            gravity_compensated=bool(get("gravity_compensated", base.gravity_compensated)),
            command_delay=float(get("command_delay", base.command_delay)),
            hold_condition=bool(get("hold_condition", base.hold_condition)),
            control_period=float(get("control_period", base.control_period)),
            torque_rate_limit=_rate_limit_of(values),
            rate_reserve_fraction=float(get("rate_reserve_fraction",
                                            base.rate_reserve_fraction)),
            contact_points=_points_of(values),
            contact_torque_uncertainty=tuple(float(x) for x in get(
                "contact_torque_uncertainty", base.contact_torque_uncertainty)),
        )

    def with_changes(self, **changes) -> "FilterParams":
        return replace(self, **changes)


def check_gamma(value) -> float:
    return check_number("gamma", value, lambda x: x > 0.0, "a finite number > 0 [1/s]")


def check_k_max(value) -> float:
    return check_number("k_max", value, lambda x: x >= 0.0, "a finite number >= 0 [J]")


def check_number(name: str, value, rule, text: str) -> float:
    """``value`` as a float if it is a finite real number meeting ``rule``, else
    InvalidParameter(name, value, text)."""
    if not _is_real(value) or not math.isfinite(value) or not rule(value):
        raise InvalidParameter(name, value, text)
    return float(value)


def check_vector(name: str, values, dof: int, strictly_positive: bool) -> tuple[float, ...]:
    rule = f"{dof} finite numbers {'> 0' if strictly_positive else '>= 0'}"
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise InvalidParameter(name, values, rule) from None
    if arr.shape != (dof,) or not np.all(np.isfinite(arr)):
        raise InvalidParameter(name, list(values), rule)
    if (strictly_positive and np.any(arr <= 0)) or np.any(arr < 0):
        raise InvalidParameter(name, list(values), rule)
    return tuple(float(x) for x in arr)


def _is_real(value) -> bool:
    return isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool)
