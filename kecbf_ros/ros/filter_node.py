"""Node ``kecbf_filter`` (executable ``safety_filter``): the kinetic-energy CBF safety filter.

Subscribes to the nominal torque, the joint states and the external wrench estimate and
publishes one filtered command per new nominal torque (or per joint state while the
nominal is stale). The math is :mod:`kecbf_ros.core.energy_filter`, the matching of inputs
:mod:`kecbf_ros.ros.input_matching`; this module converts messages, runs what the matcher
returns, and reports.
"""

import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, WrenchStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from kecbf_ros.contract import (
    BASE_FRAME,
    CONTROL_PERIOD,
    DIAGNOSTICS,
    EXTERNAL_JOINT_TORQUES,
    EXTERNAL_WRENCH,
    HUMAN_POINT,
    JOINT_STATES,
    K_MAX_TOPIC,
    NOMINAL_TORQUE,
    PANDA_COMMAND_CUTOFF,
    PANDA_JOINT_FRICTION,
    PANDA_JOINTS,
    PANDA_TORQUE_LIMITS,
    PANDA_TORQUE_RATE_LIMIT,
    PANDA_VELOCITY_RATE_LIMITS,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.core.contact_energy import ISO_TS_15066_REGIONS
from kecbf_ros.core.delay_estimate import CommandDelayEstimator
from kecbf_ros.core.energy_filter import SOLVERS, EnergyFilter, FilterParams
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.errors import InvalidInput, InvalidParameter
from kecbf_ros.ros.input_matching import (
    COMMAND_TRIGGERS,
    EXTERNAL_SOURCES,
    Compute,
    InputMatcher,
)
from kecbf_ros.ros.messages import (
    CONTROL_INPUT_QOS,
    CONTROL_QOS,
    JointOrder,
    JointStateReader,
    SerializedJointStateWriter,
    SerializedLabelledArrayWriter,
    diagnostics,
    float_array,
    inbox_node,
    stamp_to_ns,
    status_values,
    take_all,
    zero_torque_status,
)
from kecbf_ros.ros.parameters import Param, declare, validate_changes
from kecbf_ros.ros.spinning import print_help_if_asked, run_node

MSG_TYPES = ("JointState", "Float64MultiArray")

PARAMETERS = (
    Param("gamma", 10.0, "CBF gain, alpha(h) = gamma h [1/s]", live=True, low=0.0,
          high=1e4, above_low=True),
    Param("k_max", 1.0, "kinetic energy limit [J]", live=True, low=0.0, high=1e3),
    Param("enabled", True, "false = pass-through (status still published)", live=True),
    Param("interaction_aware", False, "use the external load estimate", live=True),
    Param("external_input", "wrench", "aware mode source: `wrench` (J^T F of "
          "franka/external_wrench) or `joint_torques` (franka/external_joint_torques)",
          live=True, choices=EXTERNAL_SOURCES),
    Param("solver", "closed_form", "`osqp` adds the torque box to the QP", live=True,
          choices=SOLVERS),
    Param("torque_limits", list(PANDA_TORQUE_LIMITS), "one per joint: the OSQP box and the "
          "braking fallback [Nm]", live=True, low=0.0, above_low=True),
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
    Param("command_trigger", "nominal", "`nominal`: one command per nominal torque, from "
          "the state it answers (deterministic in lockstep); `state`: one per joint state at "
          "once, with the newest nominal of that state or an earlier one, within "
          "nominal_timeout (the controller leaves the robot's loop; a nominal acts one cycle "
          "later)", choices=COMMAND_TRIGGERS),
    Param("nominal_msg_type", "JointState", "type of kecbf/nominal_torque (a "
          "Float64MultiArray is in joint_names order)", choices=MSG_TYPES),
    Param("command_msg_type", "JointState", "type of franka/torque_command (a "
          "Float64MultiArray is in joint_names order)", choices=MSG_TYPES),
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
)
TIMEOUT_PARAMETERS = ("state_timeout", "nominal_timeout", "human_point_timeout")


class SafetyFilterNode(Node):
    """ROS wrapper of :class:`EnergyFilter`; parameters: ``PARAMETERS`` (INTERFACE.md)."""

    def __init__(self, **kwargs):
        super().__init__("kecbf_filter", **kwargs)
        values = declare(self, PARAMETERS)
        self.joint_names = tuple(values["joint_names"])
        self.order = JointOrder(self.joint_names)
        self.model = ArmModel(values["urdf_path"], self.joint_names,
                              armature=values["armature"])
        self.dof = self.model.dof
        self._gravity_compensated = bool(values["gravity_compensated"])
        self.filter = EnergyFilter(self.model, self._params_from(values))
        # how late the commands act, from the torque the robot reports (diagnostics only)
        self._delay_estimator = CommandDelayEstimator(
            self.filter.params.control_period, self.filter.params.torque_limits,
            cutoff_hz=values["robot_command_cutoff"],
            rate_limit=values["robot_torque_rate_limit"]) \
            if values["estimate_command_delay"] else None
        self._delay_estimate, self._delay_estimated_at = None, -1e9
        state_ns, nominal_ns, human_ns = self._timeouts_ns(values)
        self.inputs = InputMatcher(state_ns, nominal_ns, self.filter.params.interaction_aware,
                                   values["external_input"], human_ns,
                                   command_trigger=values["command_trigger"])
        self._wall_clock = not self.get_parameter("use_sim_time").value
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.stats = dict(commands=0, active=0, infeasible=0, rejected_state=0,
                          rejected_nominal=0, rejected_wrench=0, rejected_k_max=0,
                          rejected_human_point=0, stale_state=0, stale_nominal=0,
                          stale_wrench=0, stale_human_point=0)
        self._binding = ""  # the contact point closest to its limit at the last command
        self._fault = ("OK", "waiting for joint states")
        self._last_log = {}

        nominal_type = JointState if values["nominal_msg_type"] == "JointState" \
            else Float64MultiArray
        self._command_is_joint_state = values["command_msg_type"] == "JointState"
        # CDR bytes, not messages: the cheaper publication (messages.py)
        self._command_writer = SerializedJointStateWriter(self.joint_names, ["effort"])
        self._status_writer = SerializedLabelledArrayWriter(STATUS_FIELDS)
        self.cmd_pub = self.create_publisher(
            JointState if self._command_is_joint_state else Float64MultiArray,
            TORQUE_COMMAND, CONTROL_QOS)
        self.status_pub = self.create_publisher(Float64MultiArray, STATUS, CONTROL_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        # JointStates arrive as CDR bytes (raw), read without building messages
        self._state_reader, self._nominal_reader, self._ext_torque_reader = \
            JointStateReader(), JointStateReader(), JointStateReader()
        self._state_sub = self.create_subscription(JointState, JOINT_STATES, self._on_state,
                                                   CONTROL_INPUT_QOS, raw=True)
        # With the state trigger a nominal is only used when a state comes: it is taken
        # then, from a subscription nobody spins (no thread wake-up a nominal).
        self._nominal_inbox = inbox_node(self, "nominals") \
            if values["command_trigger"] == "state" else None
        self._nominal_sub = (self._nominal_inbox or self).create_subscription(
            nominal_type, NOMINAL_TORQUE, self._on_nominal, CONTROL_INPUT_QOS,
            raw=nominal_type is JointState)
        # The external-load topics cost CPU at 1 kHz: subscribed once aware mode needs them.
        self._external_subscriptions = {}
        self._subscribe_external()
        self.create_subscription(Float64, K_MAX_TOPIC, self._on_k_max, 10)
        self.create_subscription(PointStamped, HUMAN_POINT, self._on_human_point, 10)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.1, self._publish_diagnostics, clock=steady)
        self.create_timer(0.01, self._check_state_timeout, clock=steady)

    def destroy_node(self):
        if self._nominal_inbox is not None:
            self._nominal_inbox.destroy_node()
        return super().destroy_node()

    def _subscribe_external(self) -> None:
        source = self.inputs.external_source
        if not self.filter.params.interaction_aware or source in self._external_subscriptions:
            return
        if source == "wrench":
            self._external_subscriptions[source] = self.create_subscription(
                WrenchStamped, EXTERNAL_WRENCH, self._on_wrench, CONTROL_INPUT_QOS)
        else:
            self._external_subscriptions[source] = self.create_subscription(
                JointState, EXTERNAL_JOINT_TORQUES, self._on_ext_torque, CONTROL_INPUT_QOS,
                raw=True)

    # --- parameters -----------------------------------------------------------------
    def _params_from(self, v: dict) -> FilterParams:
        # gravity compensation is the node's (its model's), not a parameter
        return FilterParams.from_node_parameters(
            {**v, "gravity_compensated": self._gravity_compensated}).validate(self.dof)

    @staticmethod
    def _timeouts_ns(v: dict) -> tuple[int, int, int]:
        return tuple(int(float(v[name]) * 1e9) for name in TIMEOUT_PARAMETERS)

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        # every parameter's value (the read-only ones too: the snapshot is built from all)
        values = {p.name: self.get_parameter(p.name).value for p in PARAMETERS}
        try:
            values.update(validate_changes(PARAMETERS, parameters))
            # All-or-nothing: the next step sees either the old or the whole new snapshot
            # (set_params checks the contact frames against the model before it swaps).
            self.filter.set_params(self._params_from(values))
        except InvalidParameter as err:
            return SetParametersResult(successful=False, reason=str(err))
        params = self.filter.params
        state_ns, nominal_ns, human_ns = self._timeouts_ns(values)
        self.inputs.configure(state_ns, nominal_ns, params.interaction_aware,
                              values["external_input"], human_ns)
        self._subscribe_external()
        return SetParametersResult(successful=True)

    def _on_k_max(self, msg: Float64) -> None:
        result = self.set_parameters([Parameter("k_max", Parameter.Type.DOUBLE, msg.data)])[0]
        if not result.successful:
            self.stats["rejected_k_max"] += 1
            self._warn("k_max", f"kecbf/k_max refused: {result.reason}")

    # --- inputs ---------------------------------------------------------------------
    def _warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_log.get(key, -1e9) > 1.0:  # throttled: at most 1 line/s per kind
            self._last_log[key] = now
            self.get_logger().warning(text)

    def _on_state(self, cdr: bytes) -> None:
        """A JointState's CDR bytes."""
        if self._nominal_inbox is not None:  # the nominals that came before this state
            for nominal, _ in take_all(self._nominal_sub, raw=self._nominal_sub.raw):
                self._on_nominal(nominal, with_state=True)
        try:
            msg = self._state_reader.read(cdr)
            q, dq = self.order.position_velocity(msg)
        except InvalidInput as err:
            self.stats["rejected_state"] += 1
            self._fault = ("ERROR", f"rejected joint state: {err}")
            self._warn("state", f"rejected joint state: {err}")
            return
        stamp = msg.stamp_ns
        if self._from_the_future(stamp):
            self.stats["rejected_state"] += 1
            self._warn("state", "rejected joint state stamped in the future")
            return
        if not self.inputs.accepts_state(stamp):  # a duplicate or out of order: counted
            return
        self._run(self.inputs.flush())  # the old state's nominal, before the new state
        if self._delay_estimator is not None and len(msg.effort):
            try:  # a bad effort only costs the estimate this sample, never the state
                self._delay_estimator.on_reported(stamp * 1e-9, self.order.field(msg, "effort"))
            except InvalidInput:
                pass
        self.filter.prepare(q, dq, stamp * 1e-9)  # now, while the nominal is on its way
        self._run(self.inputs.on_state(stamp, q, dq))

    def _on_nominal(self, msg: bytes | Float64MultiArray, with_state: bool = False) -> None:
        """A JointState's CDR bytes, or a Float64MultiArray (``nominal_msg_type``).
        ``with_state``: taken when a state came, whose command brakes if this one is
        rejected (no command for the state before)."""
        ordered = not isinstance(msg, Float64MultiArray)
        try:
            if ordered:
                msg = self._nominal_reader.read(msg)
                u = self.order.field(msg, "effort")
                stamp = msg.stamp_ns
            else:
                u = self.order.from_array(msg)
                state = self.inputs.state
                stamp = state.stamp_ns if state else self.get_clock().now().nanoseconds
        except InvalidInput as err:
            self.stats["rejected_nominal"] += 1
            self._warn("nominal", f"rejected nominal torque (treated as zero): {err}")
            braking = self.inputs.on_rejected_nominal()
            if not with_state:
                self._run(braking)
            return
        if self._from_the_future(stamp):
            self.stats["rejected_nominal"] += 1
            self._warn("nominal", "rejected nominal torque stamped in the future")
            return
        self._run(self.inputs.on_nominal(stamp, u, ordered=ordered))

    def _on_wrench(self, msg: WrenchStamped) -> None:
        f, t = msg.wrench.force, msg.wrench.torque
        w = np.array([f.x, f.y, f.z, t.x, t.y, t.z])
        if not np.all(np.isfinite(w)):
            self.stats["rejected_wrench"] += 1
            self._warn("wrench", f"rejected external wrench with non-finite values {w.tolist()}")
            return
        self._run(self.inputs.on_external("wrench", stamp_to_ns(msg.header.stamp), w))

    def _on_human_point(self, msg: PointStamped) -> None:
        p = np.array([msg.point.x, msg.point.y, msg.point.z])
        frame = msg.header.frame_id.lstrip("/")
        if not np.all(np.isfinite(p)) or frame not in ("", BASE_FRAME):
            self.stats["rejected_human_point"] += 1
            self._warn("human_point", f"rejected human point {p.tolist()} in frame "
                       f"'{msg.header.frame_id}': needs finite values in '{BASE_FRAME}'")
            return
        self.inputs.on_human_point(stamp_to_ns(msg.header.stamp), p)

    def _on_ext_torque(self, cdr: bytes) -> None:
        """A JointState's CDR bytes."""
        try:
            msg = self._ext_torque_reader.read(cdr)
            tau = self.order.field(msg, "effort")
        except InvalidInput as err:
            self.stats["rejected_wrench"] += 1
            self._warn("ext_torque", f"rejected external joint torques: {err}")
            return
        self._run(self.inputs.on_external("joint_torques", msg.stamp_ns, tau))

    # --- the step -------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The node's clock [ns]; on the wall clock, without building a Time object."""
        if self._wall_clock:
            return time.time_ns()
        return self.get_clock().now().nanoseconds

    def _from_the_future(self, stamp_ns: int) -> bool:
        """Stamped later than state_timeout beyond the node's clock: one such message
        would make every real one after it look out of order. (A clock at 0 has not
        started: nothing is refused.)"""
        now = self._now_ns()
        return now > 0 and stamp_ns - now > self.inputs.state_timeout_ns

    def _run(self, actions: list[Compute]) -> None:
        for action in actions:
            if action.reason == "stale_nominal":
                self.stats["stale_nominal"] += 1
            self._compute_and_publish(action)

    def _external_torque(self, action: Compute) -> tuple[np.ndarray | None, float]:
        """(the external joint torque [Nm] for this state or None, how much older than the
        state its sample is [s], -1 = none)."""
        sample = self.inputs.external_sample_for(action.state)
        if sample is None:
            return None, -1.0
        stamp_ns, value = sample
        age = (action.state.stamp_ns - stamp_ns) * 1e-9
        if self.inputs.external_source == "joint_torques":
            return value, age
        return self.filter.external_torque_from_wrench(action.state.q, value), age

    def _compute_and_publish(self, action: Compute) -> None:
        if self.inputs.state_is_stale(self._now_ns()):
            self._stale_state()
            return
        state = action.state
        params = self.filter.params
        faults = []
        u_nom = action.nominal
        if u_nom is None:
            u_nom = np.zeros(self.dof)
            faults.append("nominal stale or invalid: braking only")
        tau_ext, external_age = None, -1.0
        if params.interaction_aware:
            tau_ext, external_age = self._external_torque(action)
            if tau_ext is None:
                self.stats["stale_wrench"] += 1
                faults.append("external wrench stale: interaction-agnostic")
                params = params.with_changes(interaction_aware=False)
        human_point, human_point_age = None, -1.0
        if params.contact_points:
            sample = self.inputs.human_point_sample_for(state)
            if sample is not None:
                human_point = sample[1]
                human_point_age = (state.stamp_ns - sample[0]) * 1e-9
            elif self.inputs.human_point is not None:
                self.stats["stale_human_point"] += 1
                faults.append("human point stale: contact rows along each point's motion")
        result = self.filter.step(state.q, state.dq, u_nom, state.stamp_ns * 1e-9,
                                  tau_ext_hat=tau_ext, params=params, human_point=human_point)
        self._binding = result.contact_frame
        self.stats["commands"] += 1
        self.stats["active"] += int(result.active)
        if result.infeasible:
            self.stats["infeasible"] += 1
            faults.append(f"{result.status}: most braking torque in the box")
        self._fault = ("WARN", "; ".join(faults)) if faults else ("OK", "filtering")
        self._publish(state.stamp_ns, result.torque)
        self.status_pub.publish(self._status_writer.fill(
            status_values(state.stamp_ns * 1e-9, result, action.nominal_age, external_age,
                          human_point_age)))

    def _publish(self, stamp_ns: int, torque: np.ndarray) -> None:
        if self._delay_estimator is not None:
            self._delay_estimator.on_command(stamp_ns * 1e-9, torque)
        if self._command_is_joint_state:
            self.cmd_pub.publish(self._command_writer.fill(stamp_ns, torque))
        else:
            self.cmd_pub.publish(float_array(torque))

    def _stale_state(self) -> None:
        """The newest joint state is older than state_timeout: zero torque (the robot's
        gravity compensation holds the arm), ERROR, and a status whose energy is that of
        the stale state; nothing is filtered."""
        self.stats["stale_state"] += 1
        self._fault = ("ERROR", "stale joint state: publishing zero torque")
        stamp_ns = self.get_clock().now().nanoseconds
        self._publish(stamp_ns, np.zeros(self.dof))
        self.filter.record_command(stamp_ns * 1e-9, np.zeros(self.dof))  # it acts too
        state = self.inputs.state
        energy = self.model.kinetic_energy(state.q, state.dq)
        self.status_pub.publish(self._status_writer.fill(
            zero_torque_status(stamp_ns * 1e-9, energy, self.filter.params)))

    def _check_state_timeout(self) -> None:
        """Joint states stopped while the clock runs."""
        if self.inputs.state_is_stale(self._now_ns()):
            self._stale_state()

    def _publish_diagnostics(self) -> None:
        level, message = self._fault
        commands = self.stats["commands"]
        values = dict(self.stats)
        values.update(self.inputs.counts)
        values["fraction_active"] = self.stats["active"] / commands if commands else 0.0
        # DDS-matched sources: 0 nominal publishers explains a filter that only brakes
        values.update(state_publishers=self._state_sub.get_publisher_count(),
                      nominal_publishers=self._nominal_sub.get_publisher_count())
        if self._delay_estimator is not None:
            values.update(self._delay_values())
        params = self.filter.params
        values.update(gamma=params.gamma, k_max=params.k_max, enabled=params.enabled,
                      solver=params.solver, interaction_aware=params.interaction_aware)
        if params.contact_points:
            values.update(contact_points=",".join(p.frame for p in params.contact_points),
                          contact_limits_J=",".join(f"{p.limit:g}"
                                                    for p in params.contact_points),
                          binding_contact_point=self._binding or "none")
        self.diag_pub.publish(diagnostics("kecbf_filter: kinetic-energy safety filter",
                                          self.get_clock().now().to_msg(), level, message,
                                          values))

    def _delay_values(self) -> dict:
        """The delay estimate's diagnostics, recomputed at most every 0.5 s (about 1 ms of
        work over a 200-step window)."""
        now = time.monotonic()
        if now - self._delay_estimated_at >= 0.5:
            self._delay_estimated_at = now
            self._delay_estimate = self._delay_estimator.estimate() or self._delay_estimate
        e = self._delay_estimate
        if e is None:
            return {"estimated_command_delay_s": "none yet (needs half the states of 200 "
                                                 "steps, with effort, and commands)"}
        return {"estimated_command_delay_s": e.delay, "command_delay_fit_rms_Nm": e.rms,
                "command_delay_fit_margin": e.margin}


def main(args=None) -> int:
    if print_help_if_asked(args, "safety_filter", "kecbf_filter", __doc__, "filter.yaml"):
        return 0
    return run_node(SafetyFilterNode, "safety_filter", args)


if __name__ == "__main__":
    sys.exit(main())
