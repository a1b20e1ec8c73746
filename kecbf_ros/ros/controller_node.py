"""Node ``impedance_controller``: Cartesian impedance on the end effector, the nominal input.

One nominal torque per joint state, stamped with that state's stamp. The setpoint is the
home pose plus an optional built-in square wave, or the newest ``impedance/equilibrium_pose``
(which stops the square wave). With ``policy_file`` set the node runs that trained policy
instead (core/policy.py), toward ``policy_goal`` or the newest equilibrium pose's position.
"""

import sys

import numpy as np
import pinocchio as pin
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState

from kecbf_ros.contract import (
    DIAGNOSTICS,
    EQUILIBRIUM_POSE,
    JOINT_STATES,
    NOMINAL_TORQUE,
)
from kecbf_ros.core.impedance import CONTROLLER_PARAMETERS as PARAMETERS
from kecbf_ros.core.impedance import controller_loop
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.errors import InvalidInput
from kecbf_ros.ros.cdr import JointStateReader, SerializedJointStateWriter
from kecbf_ros.ros.diagnostics import diagnostics
from kecbf_ros.ros.joint_order import JointOrder
from kecbf_ros.ros.parameters import declare
from kecbf_ros.ros.qos import CONTROL_INPUT_QOS, CONTROL_QOS
from kecbf_ros.ros.spinning import print_help_if_asked, run_node

# A setpoint farther than this from the base [m] is refused: far outside any arm's reach.
MAX_SETPOINT_DISTANCE = 10.0

class ImpedanceControllerNode(Node):
    """ROS wrapper of :class:`ImpedanceLoop`: one nominal torque per joint state."""

    def __init__(self, **kwargs):
        super().__init__("impedance_controller", **kwargs)
        values = declare(self, PARAMETERS)
        joints = tuple(values["joint_names"])
        self.model = ArmModel(values["urdf_path"], joints, ee_frame=values["ee_frame"])
        self.loop = controller_loop(values, self.model)  # impedance, or a policy file's
        self.order = JointOrder(joints)
        self._writer = SerializedJointStateWriter(joints, ["effort"])  # CDR bytes
        # the live `enabled`, kept by a callback: not a parameter read every state
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self.pub = self.create_publisher(JointState, NOMINAL_TORQUE, CONTROL_QOS)
        self._state_reader = JointStateReader()  # states as CDR bytes (raw)
        self.create_subscription(JointState, JOINT_STATES, self._on_state,
                                 CONTROL_INPUT_QOS, raw=True)
        self.create_subscription(PoseStamped, EQUILIBRIUM_POSE, self._on_pose, 10)
        self.stats = self.loop.stats
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        self.create_timer(0.1, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _on_parameters_set(self, parameters) -> None:
        for parameter in parameters:
            if parameter.name == "enabled":
                self.loop.enabled = bool(parameter.value)

    def _publish_diagnostics(self) -> None:
        level, message, values = self.loop.diagnostic()
        self.diag_pub.publish(diagnostics("impedance_controller: Cartesian impedance",
                                          self.get_clock().now().to_msg(), level, message,
                                          values))

    def _on_pose(self, msg: PoseStamped) -> None:
        p, o = msg.pose.position, msg.pose.orientation
        values = np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w])
        finite = bool(np.all(np.isfinite(values)))
        with np.errstate(over="ignore"):
            norm = float(np.linalg.norm(values[3:])) if finite else 0.0
        if not finite or norm < 1e-6 or np.any(np.abs(values[:3]) > MAX_SETPOINT_DISTANCE):
            self.stats["rejected_pose"] += 1
            self.get_logger().warning(f"refused equilibrium pose {values.tolist()}: needs "
                                      "finite values, a position within "
                                      f"{MAX_SETPOINT_DISTANCE:g} m of the base and a "
                                      "non-zero quaternion", throttle_duration_sec=1.0)
            return
        quat = pin.Quaternion(values[6], values[3], values[4], values[5])
        quat.normalize()
        self.loop.pose = (values[:3], quat.toRotationMatrix())

    def _on_state(self, cdr: bytes) -> None:
        """A JointState's CDR bytes."""
        try:
            msg = self._state_reader.read(cdr)
            q, dq = self.order.position_velocity(msg)
        except InvalidInput as err:
            self.stats["rejected_state"] += 1
            self.get_logger().warning(f"rejected joint state: {err}", throttle_duration_sec=1.0)
            return
        u = self.loop.answer(msg.stamp_ns * 1e-9, q, dq)
        if u is not None:  # None: a duplicate, or out of order
            self.pub.publish(self._writer.fill(msg.stamp_ns, u))


def main(args=None) -> int:
    if print_help_if_asked(args, "impedance_controller", "impedance_controller", __doc__,
                           "controller.yaml"):
        return 0
    return run_node(ImpedanceControllerNode, "impedance_controller", args)

if __name__ == "__main__":
    sys.exit(main())
