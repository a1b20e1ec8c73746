"""Node ``impedance_controller``: Cartesian impedance on the end effector, the nominal input.

One nominal torque per joint state, stamped with that state's stamp. The setpoint is the
home pose plus an optional built-in square wave, or the newest ``impedance/equilibrium_pose``
(which stops the square wave).
"""

import sys

import numpy as np
import pinocchio as pin
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState

from kecbf_ros.contract import (
    EQUILIBRIUM_POSE,
    JOINT_STATES,
    NOMINAL_TORQUE,
    PANDA_HOME,
    PANDA_JOINTS,
)
from kecbf_ros.core.impedance import (
    AXES,
    CartesianImpedance,
    ImpedanceGains,
    SetpointFilter,
    SquareWave,
)
from kecbf_ros.core.robot_model import ArmModel
from kecbf_ros.errors import InvalidInput
from kecbf_ros.ros.messages import (
    CONTROL_INPUT_QOS,
    CONTROL_QOS,
    JointOrder,
    JointStateWriter,
    stamp_to_sec,
)
from kecbf_ros.ros.parameters import Param, declare
from kecbf_ros.ros.spinning import print_help_if_asked, run_node

GAIN_UNITS = {"translational_stiffness": "N/m", "translational_damping": "N s/m",
              "rotational_stiffness": "Nm/rad", "rotational_damping": "Nm s/rad",
              "nullspace_stiffness": "Nm/rad", "nullspace_damping": "Nm s/rad"}

PARAMETERS = (
    *(Param(name, value, f"{name.replace('_', ' ')} [{GAIN_UNITS[name]}]", low=0.0)
      for name, value in vars(ImpedanceGains()).items()),
    Param("enabled", True, "false = publish zero nominal torque", live=True),
    Param("home", list(PANDA_HOME), "null-space target and setpoint pose [rad]", size=7),
    Param("square_axis", "y", "square wave axis (base frame)", choices=AXES),
    Param("square_step", 0.0, "square wave step, 0 = hold the home pose [m]", low=-1.0,
          high=1.0),
    Param("square_period", 0.0, "square wave period, 0 = one step [s]", low=0.0),
    Param("square_start", 0.5, "time of the first step [s]", low=0.0),
    Param("urdf_path", "", "the arm's URDF; \"\" = the Panda of example-robot-data"),
    Param("setpoint_filter", 0.005, "each 1 ms cycle the equilibrium moves this fraction of "
          "the way to its target; 0.005 = franka_ros' example controllers, 1 = a step",
          low=0.0, high=1.0, above_low=True),
)


class ImpedanceControllerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("impedance_controller", **kwargs)
        values = declare(self, PARAMETERS)
        self.model = ArmModel(values["urdf_path"], PANDA_JOINTS)
        gains = ImpedanceGains(**{name: float(values[name]) for name in GAIN_UNITS})
        self.controller = CartesianImpedance(self.model, gains, np.array(values["home"]))
        self.wave = SquareWave(values["square_axis"], values["square_step"],
                               values["square_period"], values["square_start"])
        self.setpoint_filter = SetpointFilter(values["setpoint_filter"])
        self.order = JointOrder(PANDA_JOINTS)
        self._writer = JointStateWriter(PANDA_JOINTS)
        self._t0: float | None = None  # stamp of the first state [s]: the wave's time origin
        self._pose = None  # (position, rotation) from impedance/equilibrium_pose
        self.pub = self.create_publisher(JointState, NOMINAL_TORQUE, CONTROL_QOS)
        self.create_subscription(JointState, JOINT_STATES, self._on_state,
                                 CONTROL_INPUT_QOS)
        self.create_subscription(PoseStamped, EQUILIBRIUM_POSE, self._on_pose, 10)

    def _on_pose(self, msg: PoseStamped) -> None:
        p, o = msg.pose.position, msg.pose.orientation
        values = np.array([p.x, p.y, p.z, o.x, o.y, o.z, o.w])
        norm = float(np.linalg.norm(values[3:]))
        if not np.all(np.isfinite(values)) or norm < 1e-6:
            self.get_logger().warning(f"refused equilibrium pose {values.tolist()}: "
                                      "needs finite values and a non-zero quaternion")
            return
        quat = pin.Quaternion(values[6], values[3], values[4], values[5])
        quat.normalize()
        self._pose = (values[:3], quat.toRotationMatrix())

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the equilibrium is heading at ``t`` [s]: the newest pose, else the wave."""
        if self._pose is not None:
            return self._pose
        c = self.controller
        return c.home_position + self.wave.offset(t), c.home_rotation

    def _on_state(self, msg: JointState) -> None:
        try:
            q = self.order.field(msg, "position")
            dq = self.order.field(msg, "velocity")
        except InvalidInput as err:
            self.get_logger().warning(f"rejected joint state: {err}", throttle_duration_sec=1.0)
            return
        # time since the first state: the robot's stamps may be sim time or its wall clock
        stamp = stamp_to_sec(msg.header.stamp)
        if self._t0 is None:
            self._t0 = stamp
        t = stamp - self._t0
        if not self.setpoint_filter.started:  # the equilibrium starts where the robot is
            self.setpoint_filter.reset(t, *self.model.ee_pose(q))
        position, rotation = self.setpoint_filter.update(t, *self.target(t))
        if self.get_parameter("enabled").value:
            u = self.controller.torque(q, dq, position, rotation)
        else:
            u = np.zeros(self.model.dof)
        self.pub.publish(self._writer.fill(msg.header.stamp, effort=u))


def main(args=None) -> int:
    if print_help_if_asked(args, "impedance_controller", "impedance_controller", __doc__,
                           "controller.yaml"):
        return 0
    return run_node(ImpedanceControllerNode, "impedance_controller", args)

if __name__ == "__main__":
    sys.exit(main())
