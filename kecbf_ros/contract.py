"""The outside contract, defined once: topic names and types, the labelled fields of
``kecbf/status`` and ``sim/ground_truth``, and the Panda's constants (docs/nodes.md).

Plain data, no rclpy: the math, the nodes, the bag tools and the tests all read it here.
Labelled fields are only ever appended, never reordered: readers of older bags take the
fields they find.
"""

from collections.abc import Mapping

# --- topics (relative names are resolved in the node's namespace) ----------------------
JOINT_STATES = "franka/joint_states"
NOMINAL_TORQUE = "kecbf/nominal_torque"
TORQUE_COMMAND = "franka/torque_command"
EXTERNAL_WRENCH = "franka/external_wrench"
EXTERNAL_JOINT_TORQUES = "franka/external_joint_torques"
K_MAX_TOPIC = "kecbf/k_max"
HUMAN_POINT = "kecbf/human_point"
PROTECTIVE_STOP = "kecbf/protective_stop"  # std_srvs/srv/SetBool: true = stop
PROTECTIVE_STOP_STATE = "kecbf/protective_stop_state"  # std_msgs/msg/Bool, latched
HEARTBEAT = "kecbf/heartbeat"  # std_msgs/msg/Header: the supervisor's
STATUS = "kecbf/status"
GROUND_TRUTH = "sim/ground_truth"
# the collision scenario's body for viewers: its pad as a visualization_msgs/Marker disk
COLLISION_BODY = "sim/collision_body"
APPLIED_WRENCH = "sim/applied_wrench"
EQUILIBRIUM_POSE = "impedance/equilibrium_pose"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"
PARAMETER_EVENTS = "/parameter_events"
# The robot view (bags, kecbf view): the URDF, and the links' transforms.
ROBOT_DESCRIPTION = "/robot_description"
TF = "/tf"
TF_STATIC = "/tf_static"

# The /diagnostics status the filter sends for each live parameter change (summary.json's
# parameter_changes are read back from these).
PARAMETER_CHANGE = "kecbf_filter: parameter change"
# The simulated robot's exit code, and kecbf run's, after a robot fault (a second commander).
ROBOT_FAULT_EXIT = 3

# What `kecbf run` records, with the rosbag2 type names.
RECORDED_TOPICS = {
    JOINT_STATES: "sensor_msgs/msg/JointState",
    NOMINAL_TORQUE: "sensor_msgs/msg/JointState",
    TORQUE_COMMAND: "sensor_msgs/msg/JointState",
    STATUS: "std_msgs/msg/Float64MultiArray",
    EXTERNAL_WRENCH: "geometry_msgs/msg/WrenchStamped",
    GROUND_TRUTH: "std_msgs/msg/Float64MultiArray",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    HUMAN_POINT: "geometry_msgs/msg/PointStamped",
    COLLISION_BODY: "visualization_msgs/msg/Marker",
    PARAMETER_EVENTS: "rcl_interfaces/msg/ParameterEvent",
}

# --- labelled arrays -------------------------------------------------------------------
STATUS_FIELDS = (
    "stamp_s", "kinetic_energy", "k_max", "h", "psi_nominal", "safety_power",
    "external_power", "active", "solve_time_us", "gamma",
    # delay compensation and the hold condition: the energy at the state the condition was
    # imposed at (predicted command_delay ahead) [J], the delay assumed [s], and the energy
    # one held torque adds within a period beyond first order, per second [W]
    "predicted_kinetic_energy", "command_delay", "hold_energy",
    # contact energy: the point closest to its limit (its index in contact_frames, -1 =
    # none configured), its energy [J] and its limit [J] (0 and 0 without points)
    "contact_energy", "contact_energy_limit", "contact_point",
    # the robot's torque-rate limit the condition held for [Nm/s] (rate_limit_condition;
    # 0 = not modelled)
    "torque_rate_limit",
    # how much older than the state the nominal it filtered is [s] (command_trigger 'state':
    # the newest of that state or an earlier one; 'nominal': 0 unless its state was
    # overtaken), -1 = none (braking only)
    "nominal_age",
    # 1: the zero torque sent for a stale joint state (stamped with the node's clock, not
    # filtered), 0: a filtered command
    "stale_state",
    # how much older than the state the external estimate it used is [s] (negative: newer;
    # within state_timeout), -1 = none (interaction-agnostic)
    "external_age",
    # the same of the kecbf/human_point the contact rows aimed at [s] (negative: newer;
    # within human_point_timeout), -1 = none (each point's own motion, or no contact rows)
    "human_point_age",
    # what the output gate decided for this command: the FilterStatus as its code
    # (core/result.py, docs/nodes.md: 0 inactive, 1 active, 2 infeasible, ...)
    "status",
    # 1: the protective stop is in force (the limit 0, the hold condition), 0: it is not
    "protective_stop",
)
GROUND_TRUTH_FIELDS = ("stamp_s", "kinetic_energy", "external_power", "disturbance_power",
                       "rotor_kinetic_energy", "friction_power",
                       # a body in the arm's way (sim scenario collision): the pad's force
                       # on it [N] and the energy it holds [J]; NaN without a body
                       "contact_force", "body_energy")

# What each field means, with its unit: the docs' tables (docs/nodes.md) come from these.
STATUS_FIELD_DOCS = {
    "stamp_s": ("s", "stamp of the joint state the command answers (a stale state's zero "
                     "torque: the node's clock)"),
    "kinetic_energy": ("J", "the measured state's K = 1/2 dq^T D dq (the filter's model)"),
    "k_max": ("J", "the limit this command was computed with"),
    "h": ("J", "the barrier K_max - K"),
    "psi_nominal": ("W", "the condition imposed, at the nominal torque (>= 0: it holds)"),
    "safety_power": ("W", "what the correction changes of the energy per second, "
                          "dq . (u - u_nom) for the paper's filter, both as the robot "
                          "applies them (boxed, rate-limited where modelled); never "
                          "positive (under a watt where the rate-limit condition "
                          "corrects: docs/method.md)"),
    "external_power": ("W", "dq . tau_ext of the external estimate used, 0 when agnostic"),
    "active": ("0/1", "the condition shaped the torque"),
    "solve_time_us": ("us", "the filter step's time"),
    "gamma": ("1/s", "the gain this command was computed with"),
    "predicted_kinetic_energy": ("J", "K at the state the condition was imposed at (the "
                                      "measured one, or predicted command_delay ahead)"),
    "command_delay": ("s", "the delay assumed"),
    "hold_energy": ("W", "dt/2 w^T D^-1 w: what one held torque adds within a period "
                         "beyond first order (0 with the hold condition off)"),
    "contact_energy": ("J", "the energy of the contact point closest to its limit"),
    "contact_energy_limit": ("J", "that point's limit"),
    "contact_point": ("", "that point's index in contact_frames, -1 none"),
    "torque_rate_limit": ("Nm/s", "the robot's torque-rate limit the condition held for, "
                                  "0 = not modelled"),
    "nominal_age": ("s", "how much older than the state the nominal filtered is; -1 "
                         "braking only"),
    "stale_state": ("0/1", "1: the zero torque sent for a stale joint state, not filtered"),
    "external_age": ("s", "how much older than the state the external estimate used is "
                          "(negative: newer); -1 none"),
    "human_point_age": ("s", "the same of the kecbf/human_point the contact rows aimed at; "
                             "-1 none"),
    "status": ("code", "what the output gate decided for this command: the FilterStatus "
                       "code (the table of codes below)"),
    "protective_stop": ("0/1", "1: the protective stop is in force (k_max 0 here, the hold "
                                "condition on)"),
}
GROUND_TRUTH_FIELD_DOCS = {
    "stamp_s": ("s", "stamp of the state"),
    "kinetic_energy": ("J", "the links' true energy 1/2 dq^T D(q) dq (the paper's K)"),
    "external_power": ("W", "the power of every external load (applied wrenches, the "
                            "scenario's)"),
    "disturbance_power": ("W", "the power of the scenario's unmodelled input"),
    "rotor_kinetic_energy": ("J", "the reflected rotor inertia's energy 1/2 sum a_i dq_i^2"),
    "friction_power": ("W", "the power of joint friction, never positive"),
    "contact_force": ("N", "the force of the body's pad on the body, k delta (scenario "
                           "collision; NaN without a body)"),
    "body_energy": ("J", "the energy the body holds: its kinetic energy and the pad's, "
                         "1/2 m_H v^2 + 1/2 k delta^2 (NaN without a body)"),
}


ROWS_LABEL = "rows"  # layout.dim[1] of a labelled array holding several rows


def labelled_rows(msg) -> list[tuple[float, ...]]:
    """The rows of a kecbf/status or sim/ground_truth message: one, or as many as its
    ``layout.dim[1]`` "rows" says (realtime runs batch them), each a tuple of fields."""
    dims, data = msg.layout.dim, msg.data
    rows = dims[1].size if len(dims) > 1 and dims[1].label == ROWS_LABEL else 1
    if rows <= 1:
        return [tuple(data)]
    width = len(data) // rows
    return [tuple(data[i * width:(i + 1) * width]) for i in range(rows)]


def labelled_row(fields: tuple[str, ...], values: Mapping[str, float]) -> tuple[float, ...]:
    """The values of a labelled array in its field order, by name: every field given, no
    other (a KeyError or ValueError names the difference). Cheap on the valid path: it
    runs for every status at 1 kHz."""
    try:
        row = tuple([float(values[f]) for f in fields])
    except KeyError:
        raise KeyError(f"missing fields {[f for f in fields if f not in values]}") from None
    if len(values) != len(fields):
        unknown = sorted(set(values) - set(fields))
        raise ValueError(f"unknown fields {unknown}; the fields are {list(fields)}")
    return row


# --- the Panda ---------------------------------------------------------------------------
PANDA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
PANDA_HOME = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)  # [rad]
PANDA_EE_FRAME = "panda_hand_tcp"  # the point the external wrench estimate refers to
BASE_FRAME = "panda_link0"
# Franka's datasheet (libfranka's limits): joint torques [Nm], torque rate [Nm/s], and the
# joint acceleration limits the velocity rate limiter uses [rad/s^2].
PANDA_TORQUE_LIMITS = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
PANDA_TORQUE_RATE_LIMIT = 1000.0
PANDA_COMMAND_CUTOFF = 100.0  # [Hz] libfranka's default low-pass of the commanded torque
PANDA_VELOCITY_RATE_LIMITS = (18.0, 9.0, 12.0, 15.0, 18.0, 24.0, 24.0)
CONTROL_PERIOD = 0.001  # the FCI's cycle [s]
# The joint dynamics left under the FCI's torque control (MuJoCo Menagerie franka_fr3,
# "identified in torque control"; sim_bridge.panda_sim explains the choice): reflected
# rotor inertia [kg m^2], viscous [Nm s/rad] and Coulomb [Nm] friction per joint.
PANDA_ARMATURE = (0.195,) * 4 + (0.074,) * 3
PANDA_JOINT_DAMPING = (0.21,) * 7
PANDA_JOINT_FRICTION = (1.137, 1.137, 1.137, 1.137, 0.763, 0.44, 0.248)
