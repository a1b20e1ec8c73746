"""Node ``kecbf_filter`` (executable ``safety_filter``): the kinetic-energy CBF safety filter.

Subscribes to the nominal torque, the joint states and the external load estimate and
publishes one filtered command per new nominal torque (or per joint state, with
``command_trigger`` 'state', or while the nominal is stale). The math is
:mod:`kecbf_ros.core.energy_filter`, what each input leads to :mod:`kecbf_ros.ros.filter_cycle`;
this module converts messages, publishes, and reports. Parameters: ``FILTER_PARAMETERS``
(kecbf_ros/core/params.py, docs/nodes.md).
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
from std_msgs.msg import Bool, Float64, Float64MultiArray, Header
from std_srvs.srv import SetBool

from kecbf_ros.contract import (
    DIAGNOSTICS,
    EXTERNAL_JOINT_TORQUES,
    EXTERNAL_WRENCH,
    HEARTBEAT,
    HUMAN_POINT,
    JOINT_STATES,
    K_MAX_TOPIC,
    NOMINAL_TORQUE,
    PARAMETER_CHANGE,
    PROTECTIVE_STOP,
    PROTECTIVE_STOP_STATE,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.core import compiled
from kecbf_ros.core.params import FILTER_PARAMETERS
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.errors import InvalidInput, InvalidParameter
from kecbf_ros.param_table import plain
from kecbf_ros.ros.cdr import (
    JointStateReader,
    RowBatch,
    SerializedJointStateWriter,
    SerializedLabelledArrayWriter,
)
from kecbf_ros.ros.diagnostics import diagnostics
from kecbf_ros.ros.filter_cycle import Command, DelayReport, FilterCycle, effort_or_none
from kecbf_ros.ros.inbox import inbox_node, take_all
from kecbf_ros.ros.joint_order import JointOrder
from kecbf_ros.ros.live_tuning import LiveTuning
from kecbf_ros.ros.messages import float_array, stamp_to_ns
from kecbf_ros.ros.parameters import declare, validate_changes
from kecbf_ros.ros.qos import CONTROL_INPUT_QOS, CONTROL_QOS, LATCHED_QOS
from kecbf_ros.ros.spinning import print_help_if_asked, run_node

PARAMETERS = FILTER_PARAMETERS


class SafetyFilterNode(Node):
    """ROS wrapper of :class:`FilterCycle`; parameters: ``PARAMETERS`` (docs/nodes.md)."""

    def __init__(self, **kwargs):
        super().__init__("kecbf_filter", **kwargs)
        values = declare(self, PARAMETERS)
        self.joint_names = tuple(values["joint_names"])
        self.order = JointOrder(self.joint_names)
        self.model = ArmModel(values["urdf_path"], self.joint_names,
                              ee_frame=values["ee_frame"], armature=values["armature"])
        self.base_frame = values["base_frame"]
        self.dof = self.model.dof
        self._wall_clock = not self.get_parameter("use_sim_time").value
        self._last_log = {}
        self.cycle = FilterCycle(self.model, values, self._now_ns, self._warn)
        self.filter, self.inputs, self.stats = \
            self.cycle.filter, self.cycle.inputs, self.cycle.stats
        self._delay_report = DelayReport(self.cycle.delay_estimator) \
            if self.cycle.delay_estimator is not None else None
        self.tuning = LiveTuning(values)
        if self.tuning.mode == "open":
            self.get_logger().warning("live_tuning 'open': any participant of this ROS domain "
                                      "can change the safety configuration to any valid value")
        self.add_on_set_parameters_callback(self._on_set_parameters)

        nominal_type = JointState if values["nominal_msg_type"] == "JointState" \
            else Float64MultiArray
        self._command_is_joint_state = values["command_msg_type"] == "JointState"
        # CDR bytes, not messages: the cheaper publication (cdr.py)
        self._command_writer = SerializedJointStateWriter(self.joint_names, ["effort"])
        self._status_writer = SerializedLabelledArrayWriter(STATUS_FIELDS)
        self.cmd_pub = self.create_publisher(
            JointState if self._command_is_joint_state else Float64MultiArray,
            TORQUE_COMMAND, CONTROL_QOS)
        self.status_pub = self.create_publisher(Float64MultiArray, STATUS, CONTROL_QOS)
        # rows for the log only: with several a message, after the command, fewer messages
        self._status = RowBatch(self._status_writer, lambda cdr: self.status_pub.publish(cdr),
                                values["status_rows_per_message"])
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
        # the protective stop: a service, its state latched (an output only), the heartbeat
        self._stop_pub = self.create_publisher(Bool, PROTECTIVE_STOP_STATE, LATCHED_QOS)
        self._published_stop = None
        self._publish_stop_state()
        self.create_service(SetBool, PROTECTIVE_STOP, self._on_protective_stop)
        self.create_subscription(Header, HEARTBEAT, self._on_heartbeat, 10)
        self.create_subscription(PointStamped, HUMAN_POINT, self._on_human_point, 10)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.1, self._publish_diagnostics, clock=steady)
        self.create_timer(0.01, self._every_10_ms, clock=steady)
        self._auditing = True  # from here on every set is a live change: audited
        if compiled.which() != "c":  # the same numbers, several times the time
            self.get_logger().warning(
                "the solvers' compiled loops (kecbf_ros/core/_loops.c) are not built: their "
                "Python reference runs (make setup builds them; it needs a C compiler)")

    def _every_10_ms(self) -> None:
        stale = self.cycle.check_stale()  # and the supervisor's heartbeat
        self._publish_stop_state()
        self._publish(stale)
        if stale:  # out of the robot's loop: each row at once (a run's last ones too)
            self._status.flush()
        self._status.flush_waiting()  # a batch that stopped filling leaves within 20 ms

    def destroy_node(self):
        self._status.flush()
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
    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        # every parameter's value (the read-only ones too: the snapshot is built from all)
        values = {p.name: self.get_parameter(p.name).value for p in PARAMETERS}
        try:
            changed = {name: value for name, value in validate_changes(
                PARAMETERS, parameters).items() if name in values}
            values.update(changed)
            self.cycle.params_from(values)  # what the math needs, before the envelope's rules
            self.tuning.check(changed, values)  # within what live_tuning allows
            # All-or-nothing: the next step sees either the old or the whole new snapshot
            # (set_params checks the contact frames against the model before it swaps).
            self.cycle.configure(values)
        except InvalidParameter as err:
            return SetParametersResult(successful=False, reason=str(err))
        self._subscribe_external()
        return SetParametersResult(successful=True)

    _auditing = False

    def _set_parameters_atomically(self, parameter_list):
        """Every set (the parameter services', ``set_parameters``, kecbf/k_max) goes through
        here in rclpy (pinned): each change, accepted or refused (by ROS's own checks too:
        read-only, type, range), is told on /diagnostics and in the log."""
        if not self._auditing:  # the start's own sets (declare's empty lists)
            return super()._set_parameters_atomically(parameter_list)
        before = {p.name: self.get_parameter(p.name).value if self.has_parameter(p.name)
                  else None for p in parameter_list}
        result = super()._set_parameters_atomically(parameter_list)
        for p in parameter_list:
            self._audit(p.name, before[p.name], p.value, result)
        return result

    def _audit(self, name: str, old, new, result: SetParametersResult) -> None:
        """One live change on /diagnostics now (OK accepted, WARN refused) and in the log."""
        old, new = plain(old), plain(new)
        self.stats["parameter_changes" if result.successful else "refused_changes"] += 1
        text = f"{name}: {old!r} -> {new!r} " + (
            "accepted" if result.successful else f"refused: {result.reason}")
        if result.successful:  # (rclpy: one severity per call site)
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        stamp = self.get_clock().now()
        self.diag_pub.publish(diagnostics(
            PARAMETER_CHANGE, stamp.to_msg(), "OK" if result.successful else "WARN", text,
            dict(node=self.get_fully_qualified_name(), name=name, old=repr(old),
                 value=repr(new), accepted=bool(result.successful),
                 reason=result.reason or "", stamp_s=stamp.nanoseconds * 1e-9)))

    def _on_protective_stop(self, request: SetBool.Request,
                            response: SetBool.Response) -> SetBool.Response:
        """true: stop (always accepted, whatever live_tuning says); false: release (refused
        without a stop, or while the supervisor is silent)."""
        response.success, response.message = self.cycle.request_stop(bool(request.data))
        self._publish_stop_state()
        self._publish_diagnostics()
        return response

    def _on_heartbeat(self, msg: Header) -> None:
        self.cycle.on_heartbeat(stamp_to_ns(msg.stamp))

    def _publish_stop_state(self) -> None:
        stopped = self.cycle.stop.stopped
        if stopped != self._published_stop:
            self._stop_pub.publish(Bool(data=stopped))
            self._published_stop = stopped

    def _on_k_max(self, msg: Float64) -> None:
        result = self.set_parameters([Parameter("k_max", Parameter.Type.DOUBLE, msg.data)])[0]
        if not result.successful:
            self.cycle.reject("k_max", f"kecbf/k_max refused: {result.reason}")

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
            self.cycle.reject("state", f"rejected joint state: {err}", fault=True)
            return
        effort = effort_or_none(self.order, msg) \
            if self.cycle.delay_estimator is not None else None
        self._publish(self.cycle.on_state(msg.stamp_ns, q, dq, effort))

    def _on_nominal(self, msg: bytes | Float64MultiArray, with_state: bool = False) -> None:
        """A JointState's CDR bytes, or a Float64MultiArray (``nominal_msg_type``).
        ``with_state``: taken when a state came, whose command brakes if this one is
        rejected (no command for the state before)."""
        ordered = not isinstance(msg, Float64MultiArray)
        try:
            if ordered:
                msg = self._nominal_reader.read(msg)
                u, stamp = self.order.field(msg, "effort"), msg.stamp_ns
            else:  # no stamp of its own: the newest state's
                u = self.order.from_array(msg)
                state = self.inputs.state
                stamp = state.stamp_ns if state else self.get_clock().now().nanoseconds
        except InvalidInput as err:
            self._publish(self.cycle.on_rejected_nominal(str(err), with_state))
            return
        self._publish(self.cycle.on_nominal(stamp, u, ordered=ordered))

    def _on_wrench(self, msg: WrenchStamped) -> None:
        f, t = msg.wrench.force, msg.wrench.torque
        w = np.array([f.x, f.y, f.z, t.x, t.y, t.z])  # checked at the cycle's door
        self._publish(self.cycle.on_external("wrench", stamp_to_ns(msg.header.stamp), w))

    def _on_human_point(self, msg: PointStamped) -> None:
        p = np.array([msg.point.x, msg.point.y, msg.point.z])
        frame = msg.header.frame_id.lstrip("/")
        if not np.all(np.isfinite(p)) or frame not in ("", self.base_frame):
            self.cycle.reject("human_point", f"rejected human point {p.tolist()} in frame "
                              f"'{msg.header.frame_id}': needs finite values in "
                              f"'{self.base_frame}'")
            return
        self.inputs.on_human_point(stamp_to_ns(msg.header.stamp), p)

    def _on_ext_torque(self, cdr: bytes) -> None:
        """A JointState's CDR bytes."""
        try:
            msg = self._ext_torque_reader.read(cdr)
            tau = self.order.field(msg, "effort")
        except InvalidInput as err:
            self.cycle.reject("wrench", f"rejected external joint torques: {err}")
            return
        self._publish(self.cycle.on_external("joint_torques", msg.stamp_ns, tau))

    # --- outputs --------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The node's clock [ns]; on the wall clock, without building a Time object."""
        if self._wall_clock:
            return time.time_ns()
        return self.get_clock().now().nanoseconds

    def _publish(self, commands: list[Command]) -> None:
        """Each command, then its status."""
        for command in commands:
            if self._command_is_joint_state:
                self.cmd_pub.publish(self._command_writer.fill(command.stamp_ns,
                                                               command.torque))
            else:
                self.cmd_pub.publish(float_array(command.torque))
            self._status.add(command.status)

    def _publish_diagnostics(self) -> None:
        level, message = self.cycle.fault
        values = self.cycle.diagnostic_values()
        # DDS-matched sources: 0 nominal publishers explains a filter that only brakes
        values.update(state_publishers=self._state_sub.get_publisher_count(),
                      nominal_publishers=self._nominal_sub.get_publisher_count())
        if self._delay_report is not None:
            values.update(self._delay_report.values())
        self.diag_pub.publish(diagnostics("kecbf_filter: kinetic-energy safety filter",
                                          self.get_clock().now().to_msg(), level, message,
                                          values))


def main(args=None) -> int:
    if print_help_if_asked(args, "safety_filter", "kecbf_filter", __doc__, "filter.yaml"):
        return 0
    return run_node(SafetyFilterNode, "safety_filter", args)


if __name__ == "__main__":
    sys.exit(main())
