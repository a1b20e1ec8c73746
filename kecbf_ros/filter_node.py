"""Node ``kecbf_filter`` (executable ``safety_filter``): the kinetic-energy CBF safety filter.

Subscribes to the nominal torque, the joint states and the external wrench estimate and
publishes one filtered command per new nominal torque (or per joint state while the
nominal is stale). The math is :mod:`kecbf_ros.energy_filter`; this module only converts
messages, keeps the newest inputs, and reports.
"""

import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from .energy_filter import (
    PANDA_TORQUE_LIMITS,
    PANDA_VELOCITY_RATE_LIMITS,
    SOLVERS,
    EnergyFilter,
    FilterParams,
)
from .errors import InvalidInput, InvalidParameter
from .robot_model import PANDA_JOINTS, ArmModel
from .ros_io import (
    CONTROL_INPUT_QOS,
    CONTROL_QOS,
    STATUS_FIELDS,
    JointOrder,
    JointStateWriter,
    LabelledArrayWriter,
    diagnostics,
    float_array,
    ns_to_stamp,
    stamp_to_ns,
    status_values,
)
from .spinning import print_help_if_asked, run_node

MSG_TYPES = ("JointState", "Float64MultiArray")
LIVE = ("gamma", "k_max", "enabled", "interaction_aware", "solver", "torque_limits",
        "velocity_rate_limit", "state_timeout", "nominal_timeout", "command_delay",
        "hold_condition", "control_period")


def _descriptor(description: str, read_only: bool = False, low=None, high=None):
    d = ParameterDescriptor(description=description, read_only=read_only)
    if low is not None:
        d.floating_point_range = [FloatingPointRange(from_value=low, to_value=high, step=0.0)]
    return d


class SafetyFilterNode(Node):
    """ROS wrapper of :class:`EnergyFilter`; parameters as in INTERFACE.md."""

    def __init__(self, **kwargs):
        super().__init__("kecbf_filter", **kwargs)
        P = self.declare_parameter
        P("gamma", 10.0, _descriptor("CBF gain, alpha(h) = gamma h, > 0 [1/s]", low=0.0, high=1e4))
        P("k_max", 1.0, _descriptor("kinetic energy limit, >= 0 [J]", low=0.0, high=1e3))
        P("enabled", True, _descriptor("false = pass-through (status still published)"))
        P("interaction_aware", False, _descriptor("use the external wrench estimate"))
        P("external_input", "wrench", _descriptor(
            "aware mode source: 'wrench' (J^T F of franka/external_wrench) or 'joint_torques' "
            "(franka/external_joint_torques)"))
        P("solver", "closed_form", _descriptor(f"one of {list(SOLVERS)}"))
        P("torque_limits", list(PANDA_TORQUE_LIMITS),
          _descriptor("box of the OSQP solver and of the braking fallback, > 0 [Nm]"))
        P("velocity_rate_limit", list(PANDA_VELOCITY_RATE_LIMITS),
          _descriptor("acceleration bound of the velocity rate limiter, >= 0 [rad/s^2], 0=off"))
        P("state_timeout", 0.01, _descriptor("joint state older than this is stale, > 0 [s]",
                                             low=0.0, high=10.0))
        P("nominal_timeout", 0.01, _descriptor("nominal older than this is stale, > 0 [s]",
                                               low=0.0, high=10.0))
        P("gravity_compensated", True, _descriptor("the robot compensates gravity (FCI)", True))
        P("urdf_path", "", _descriptor("'' = the Panda of example-robot-data", True))
        P("joint_names", list(PANDA_JOINTS), _descriptor("joint order of commands", True))
        P("armature", [0.0] * 7, _descriptor(
            "reflected rotor inertia added to D(q), >= 0 [kg m^2]; 0 = the URDF's links", True))
        P("command_delay", 0.0, _descriptor(
            "how late the command acts after the state it answers, [0, 1] [s]; the filter "
            "imposes the condition at the state predicted then (0 = no delay assumed)",
            low=0.0, high=1.0))
        P("hold_condition", True, _descriptor(
            "the discrete-time condition over the hold of each torque (control_period); "
            "false with command_delay 0 = the paper's filter, bit for bit"))
        P("control_period", 0.001, _descriptor(
            "the robot's control period: each torque is held this long, (0, 0.1] [s]",
            low=1e-5, high=0.1))
        P("nominal_msg_type", "JointState", _descriptor(f"one of {list(MSG_TYPES)}", True))
        P("command_msg_type", "JointState", _descriptor(f"one of {list(MSG_TYPES)}", True))

        for name in ("nominal_msg_type", "command_msg_type"):
            if self._value(name) not in MSG_TYPES:
                raise InvalidParameter(name, self._value(name), f"one of {list(MSG_TYPES)}")
        self.joint_names = tuple(self._value("joint_names"))
        self.order = JointOrder(self.joint_names)
        self.model = ArmModel(self._value("urdf_path"), self.joint_names,
                              armature=self._value("armature"))
        self.dof = self.model.dof
        values = {name: self._value(name) for name in LIVE}
        self._check_extra(values)
        self.filter = EnergyFilter(self.model, self._params_from(values))
        self._timeouts = (values["state_timeout"], values["nominal_timeout"])
        self._wall_clock = not self.get_parameter("use_sim_time").value
        self._external_input = self._value("external_input")
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # newest inputs
        self._state = None  # (stamp_ns, q, dq)
        self._first_state_ns = None
        self._nominal = None  # (stamp_ns, u)
        self._pending_nominal = None  # (stamp_ns, u) waiting for its state (and wrench)
        self._wrench = None  # (stamp_ns, (6,))
        self._ext_torque = None  # (stamp_ns, (n,))
        self.stats = dict(commands=0, active=0, infeasible=0, rejected_state=0,
                          rejected_nominal=0, rejected_wrench=0, rejected_k_max=0,
                          stale_state=0, stale_nominal=0, stale_wrench=0)
        self._fault = ("OK", "waiting for joint states")
        self._last_log = {}

        nominal_type = JointState if self._value("nominal_msg_type") == "JointState" \
            else Float64MultiArray
        self._command_is_joint_state = self._value("command_msg_type") == "JointState"
        self._command_writer = JointStateWriter(self.joint_names)
        self._status_writer = LabelledArrayWriter(STATUS_FIELDS)
        self.cmd_pub = self.create_publisher(
            JointState if self._command_is_joint_state else Float64MultiArray,
            "franka/torque_command", CONTROL_QOS)
        self.status_pub = self.create_publisher(Float64MultiArray, "kecbf/status", CONTROL_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(JointState, "franka/joint_states", self._on_state,
                                 CONTROL_INPUT_QOS)
        self.create_subscription(nominal_type, "kecbf/nominal_torque", self._on_nominal,
                                 CONTROL_INPUT_QOS)
        # The external-load topics cost CPU at 1 kHz: subscribed once aware mode needs them.
        self._external_subscriptions = {}
        self._subscribe_external()
        self.create_subscription(Float64, "kecbf/k_max", self._on_k_max, 10)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.1, self._publish_diagnostics, clock=steady)
        self.create_timer(0.01, self._check_state_timeout, clock=steady)

    def _subscribe_external(self) -> None:
        if not self.filter.params.interaction_aware:
            return
        if self._external_input == "wrench" and "wrench" not in self._external_subscriptions:
            self._external_subscriptions["wrench"] = self.create_subscription(
                WrenchStamped, "franka/external_wrench", self._on_wrench,
                CONTROL_INPUT_QOS)
        if self._external_input == "joint_torques" and \
                "joint_torques" not in self._external_subscriptions:
            self._external_subscriptions["joint_torques"] = self.create_subscription(
                JointState, "franka/external_joint_torques", self._on_ext_torque,
                CONTROL_INPUT_QOS)

    # --- parameters -----------------------------------------------------------------
    def _value(self, name):
        return self.get_parameter(name).value

    def _params_from(self, v: dict) -> FilterParams:
        return FilterParams(
            gamma=float(v["gamma"]), k_max=float(v["k_max"]), enabled=bool(v["enabled"]),
            interaction_aware=bool(v["interaction_aware"]), solver=str(v["solver"]),
            torque_limits=tuple(float(x) for x in v["torque_limits"]),
            velocity_rate_limit=tuple(float(x) for x in v["velocity_rate_limit"]),
            gravity_compensated=bool(self._value("gravity_compensated")),
            command_delay=float(v["command_delay"]), hold_condition=bool(v["hold_condition"]),
            control_period=float(v["control_period"]),
        ).validate(self.dof)

    @staticmethod
    def _check_extra(v: dict) -> None:
        for name in ("state_timeout", "nominal_timeout"):
            if not v[name] > 0:
                raise InvalidParameter(name, v[name], "a number > 0 [s]")

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        values = {name: self._value(name) for name in LIVE}
        external_input = self._external_input
        for p in parameters:
            if p.name in values:
                values[p.name] = p.value
            if p.name == "external_input":
                external_input = p.value
        try:
            if external_input not in ("wrench", "joint_torques"):
                raise InvalidParameter("external_input", external_input,
                                       "one of ['wrench', 'joint_torques']")
            self._check_extra(values)
            params = self._params_from(values)
        except InvalidParameter as err:
            return SetParametersResult(successful=False, reason=str(err))
        # All-or-nothing: the next step sees either the old or the whole new snapshot.
        self.filter.set_params(params)
        self._timeouts = (float(values["state_timeout"]), float(values["nominal_timeout"]))
        self._external_input = external_input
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

    def _on_state(self, msg: JointState) -> None:
        try:
            q = self.order.field(msg, "position")
            dq = self.order.field(msg, "velocity")
        except InvalidInput as err:
            self.stats["rejected_state"] += 1
            self._fault = ("ERROR", f"rejected joint state: {err}")
            self._warn("state", f"rejected joint state: {err}")
            return
        stamp = stamp_to_ns(msg.header.stamp)
        self._try_pending(flush=True)  # a nominal still waiting for the old state's wrench
        self._state = (stamp, q, dq)
        self.filter.prepare(q, dq, stamp * 1e-9)  # now, while the nominal is on its way
        if self._first_state_ns is None:
            self._first_state_ns = stamp
        self._try_pending()
        if self._pending_nominal is None and self._nominal_is_stale(stamp):
            self.stats["stale_nominal"] += 1
            self._compute_and_publish(None)

    def _try_pending(self, flush: bool = False) -> None:
        """Filter the waiting nominal once the joint state it answers is in and, in aware
        mode, the wrench estimate of that state too (DDS does not order topics, and lockstep
        runs must not depend on arrival order). ``flush``: filter it with what is there."""
        if self._pending_nominal is None or self._state is None:
            return
        stamp, u = self._pending_nominal
        if stamp > self._state[0]:
            return  # its state has not come yet
        if not flush and not self._external_ready(self._state[0]):
            return
        self._pending_nominal = None
        self._compute_and_publish(u)

    def _external_ready(self, state_ns: int) -> bool:
        """Aware mode: the estimate of this state is in, or the stream is not live (stale or
        absent: then waiting would only delay the agnostic fallback)."""
        if not self.filter.params.interaction_aware:
            return True
        latest = self._wrench if self._external_input == "wrench" else self._ext_torque
        return latest is None or latest[0] >= state_ns or \
            state_ns - latest[0] > int(self._timeouts[0] * 1e9)

    def _nominal_is_stale(self, state_ns: int) -> bool:
        timeout_ns = int(self._timeouts[1] * 1e9)
        if self._nominal is None:
            return state_ns - self._first_state_ns > timeout_ns
        return state_ns - self._nominal[0] > timeout_ns

    def _on_nominal(self, msg) -> None:
        try:
            if isinstance(msg, JointState):
                u = self.order.field(msg, "effort")
                stamp = stamp_to_ns(msg.header.stamp)
            else:
                u = self.order.from_array(msg)
                stamp = self._state[0] if self._state else self.get_clock().now().nanoseconds
        except InvalidInput as err:
            self.stats["rejected_nominal"] += 1
            self._warn("nominal", f"rejected nominal torque (treated as zero): {err}")
            self._compute_and_publish(None)
            return
        self._nominal = (stamp, u)
        self._pending_nominal = (stamp, u)
        self._try_pending()

    def _on_wrench(self, msg: WrenchStamped) -> None:
        f, t = msg.wrench.force, msg.wrench.torque
        w = np.array([f.x, f.y, f.z, t.x, t.y, t.z])
        if not np.all(np.isfinite(w)):
            self.stats["rejected_wrench"] += 1
            self._warn("wrench", f"rejected external wrench with non-finite values {w.tolist()}")
            return
        self._wrench = (stamp_to_ns(msg.header.stamp), w)
        self._try_pending()

    def _on_ext_torque(self, msg: JointState) -> None:
        try:
            self._ext_torque = (stamp_to_ns(msg.header.stamp), self.order.field(msg, "effort"))
        except InvalidInput as err:
            self.stats["rejected_wrench"] += 1
            self._warn("ext_torque", f"rejected external joint torques: {err}")
            return
        self._try_pending()

    # --- the step -------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The node's clock [ns]; on the wall clock, without building a Time object."""
        if self._wall_clock:
            return time.time_ns()
        return self.get_clock().now().nanoseconds

    def _state_is_stale(self, state_ns: int) -> bool:
        now = self._now_ns()
        return now > 0 and now - state_ns > int(self._timeouts[0] * 1e9)

    def _external_torque(self, q: np.ndarray, state_ns: int) -> np.ndarray | None:
        timeout_ns = int(self._timeouts[0] * 1e9)
        if self._external_input == "joint_torques":
            if self._ext_torque and abs(state_ns - self._ext_torque[0]) <= timeout_ns:
                return self._ext_torque[1]
        elif self._wrench and abs(state_ns - self._wrench[0]) <= timeout_ns:
            return self.filter.external_torque_from_wrench(q, self._wrench[1])
        return None

    def _compute_and_publish(self, u_nom: np.ndarray | None) -> None:
        if self._state is None:
            return
        state_ns, q, dq = self._state
        if self._state_is_stale(state_ns):
            self.stats["stale_state"] += 1
            self._fault = ("ERROR", "stale joint state: publishing zero torque")
            self._publish_zero(self.get_clock().now().nanoseconds)
            return
        params = self.filter.params
        faults = []
        if u_nom is None:
            u_nom = np.zeros(self.dof)
            faults.append("nominal stale or invalid: braking only")
        tau_ext = None
        if params.interaction_aware:
            tau_ext = self._external_torque(q, state_ns)
            if tau_ext is None:
                self.stats["stale_wrench"] += 1
                faults.append("external wrench stale: interaction-agnostic")
                params = params.with_changes(interaction_aware=False)
        result = self.filter.step(q, dq, u_nom, state_ns * 1e-9, tau_ext_hat=tau_ext,
                                  params=params)
        self.stats["commands"] += 1
        self.stats["active"] += int(result.active)
        if result.infeasible:
            self.stats["infeasible"] += 1
            faults.append(f"{result.status}: most braking torque in the box")
        self._fault = ("WARN", "; ".join(faults)) if faults else ("OK", "filtering")
        self._publish(state_ns, result.torque)
        self.status_pub.publish(self._status_writer.fill(status_values(state_ns * 1e-9, result)))

    def _publish(self, stamp_ns: int, torque: np.ndarray) -> None:
        if self._command_is_joint_state:
            self.cmd_pub.publish(self._command_writer.fill(ns_to_stamp(stamp_ns), effort=torque))
        else:
            self.cmd_pub.publish(float_array(torque))

    def _publish_zero(self, stamp_ns: int) -> None:
        """Zero torque (the robot's gravity compensation holds the arm), with a status: the
        energy is that of the last, stale, state; nothing was filtered."""
        self._publish(stamp_ns, np.zeros(self.dof))
        self.filter.history.add(stamp_ns * 1e-9, np.zeros(self.dof))  # it acts too
        params = self.filter.params
        _, q, dq = self._state
        energy = self.model.kinetic_energy(q, dq)
        self.status_pub.publish(self._status_writer.fill((
            stamp_ns * 1e-9, energy, params.k_max, params.k_max - energy, 0.0, 0.0, 0.0, 0.0,
            0.0, params.gamma, energy, params.command_delay, 0.0)))

    def _check_state_timeout(self) -> None:
        """Joint states stopped while the clock runs: zero torque, ERROR."""
        if self._state is not None and self._state_is_stale(self._state[0]):
            self.stats["stale_state"] += 1
            self._fault = ("ERROR", "stale joint state: publishing zero torque")
            self._publish_zero(self.get_clock().now().nanoseconds)

    def _publish_diagnostics(self) -> None:
        level, message = self._fault
        commands = self.stats["commands"]
        values = dict(self.stats)
        values["fraction_active"] = self.stats["active"] / commands if commands else 0.0
        params = self.filter.params
        values.update(gamma=params.gamma, k_max=params.k_max, enabled=params.enabled,
                      solver=params.solver, interaction_aware=params.interaction_aware)
        self.diag_pub.publish(diagnostics("kecbf_filter: kinetic-energy safety filter",
                                          self.get_clock().now().to_msg(), level, message,
                                          values))


def main(args=None) -> int:
    if print_help_if_asked(args, "safety_filter", "kecbf_filter", __doc__, "filter.yaml"):
        return 0
    return run_node(SafetyFilterNode, "safety_filter", args)

if __name__ == "__main__":
    sys.exit(main())
