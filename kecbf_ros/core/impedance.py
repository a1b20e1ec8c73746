"""Cartesian impedance control of the end effector: the nominal input. Pure numpy + Pinocchio.

    u_nom = J^T (K e - D J dq) + (I - J^T J^T#) (k_ns (q_home - q) - d_ns dq)

with e the position and orientation error in the base frame; gravity is left to the robot
(FCI convention), as in franka_ros2's cartesian_impedance_example_controller.
"""

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from kecbf_ros.contract import PANDA_EE_FRAME, PANDA_HOME, PANDA_JOINTS
from kecbf_ros.core.compiled import all_finite
from kecbf_ros.core.linalg import solve
from kecbf_ros.errors import InvalidParameter
from kecbf_ros.param_table import Param

AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class ImpedanceGains:
    """Stiffness and damping; defaults from the paper (underdamped translation)."""

    translational_stiffness: float = 200.0  # [N/m]
    translational_damping: float = 6.0  # [N s/m]
    rotational_stiffness: float = 10.0  # [Nm/rad]
    rotational_damping: float = 1.0  # [Nm s/rad]
    nullspace_stiffness: float = 2.0  # [Nm/rad]
    nullspace_damping: float = 0.5  # [Nm s/rad]

    def validate(self) -> "ImpedanceGains":
        for name, value in vars(self).items():
            if not np.isfinite(value) or value < 0:
                raise InvalidParameter(name, value, "a finite number >= 0")
        return self


@dataclass(frozen=True)
class SquareWave:
    """Setpoint offset: ``step`` [m] along ``axis`` from ``start`` [s], back to 0 after half a
    ``period`` [s], and so on; ``period`` 0 = one step that stays."""

    axis: str = "y"
    step: float = 0.0
    period: float = 0.0
    start: float = 0.5

    def offset(self, t: float) -> np.ndarray:
        out = np.zeros(3)
        if self.step == 0.0 or t < self.start:
            return out
        if self.period > 0 and ((t - self.start) % self.period) >= 0.5 * self.period:
            return out
        out[AXES[self.axis]] = self.step
        return out


class SetpointFilter:
    """The equilibrium moves ``alpha`` of the way to its target every ``cycle`` [s] (the
    franka_ros example impedance controllers: alpha 0.005 at 1 ms; orientation by slerp).
    Cycles are counted from the state stamps, so a missed state does not slow it down.
    alpha 1 = a true step: the equilibrium is the target."""

    def __init__(self, alpha: float, cycle: float = 0.001):
        if not (np.isfinite(alpha) and 0.0 < alpha <= 1.0):
            raise InvalidParameter("setpoint_filter", alpha, "a number in (0, 1]")
        self.alpha, self.cycle = float(alpha), cycle
        self._t: float | None = None
        self._position: np.ndarray | None = None
        self._rotation: np.ndarray | None = None

    @property
    def started(self) -> bool:
        return self._t is not None

    def reset(self, t: float, position: np.ndarray, rotation: np.ndarray) -> None:
        """Start the equilibrium at a pose (the robot's, at start-up)."""
        self._t = t
        self._position = np.asarray(position, dtype=float).copy()
        self._rotation = np.asarray(rotation, dtype=float).copy()

    def update(self, t: float, position: np.ndarray,
               rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The equilibrium at ``t`` [s] for the target pose (position [m], rotation)."""
        if self.alpha == 1.0 or not self.started:
            self.reset(t, position, rotation)
            return self._position.copy(), np.asarray(rotation).copy()
        cycles = max(0, int(round((t - self._t) / self.cycle)))
        self._t = t
        if cycles:
            a = 1.0 - (1.0 - self.alpha) ** cycles
            self._position = a * np.asarray(position) + (1.0 - a) * self._position
            # slerp as the geodesic on SO(3): R exp(a log(R^T R_target)). (Not via
            # pin.Quaternion: building one from a matrix leaks ~80 B in this Pinocchio,
            # 40 MB in a 10-minute soak.)
            step = pin.log3(self._rotation.T.dot(np.asarray(rotation, dtype=float)))
            self._rotation = self._rotation.dot(pin.exp3(a * step))
        return self._position.copy(), self._rotation.copy()


class CartesianImpedance:
    """u_nom [Nm] from q [rad], dq [rad/s] and a pose setpoint (position [m], rotation)."""

    def __init__(self, model, gains: ImpedanceGains, q_home: np.ndarray):
        self.model = model
        self.gains = gains.validate()
        self.q_home = np.asarray(q_home, dtype=float)
        self.home_position, self.home_rotation = model.ee_pose(self.q_home)
        g = self.gains  # per row of the twist (v, w): the same products as per gain
        self._stiffness = np.repeat([g.translational_stiffness, g.rotational_stiffness], 3)
        self._damping = np.repeat([g.translational_damping, g.rotational_damping], 3)

    def torque(self, q: np.ndarray, dq: np.ndarray, position: np.ndarray,
               rotation: np.ndarray) -> np.ndarray:
        g = self.gains
        J, p, R = self.model.ee_jacobian_and_pose(q)
        error = np.empty(6)
        error[:3] = position - p
        error[3:] = pin.log3(rotation.dot(R.T))
        wrench = self._stiffness * error - self._damping * J.dot(dq)
        tau_task = J.T.dot(wrench)
        # null-space projector I - J^T J^T#, with J^T# = (J J^T)^-1 J for a full-rank J:
        # a 6x6 solve instead of an SVD of J^T (the same matrix away from singularities)
        tau_ns = g.nullspace_stiffness * (self.q_home - q) - g.nullspace_damping * dq
        try:
            tau_null = tau_ns - J.T.dot(solve(J.dot(J.T), J.dot(tau_ns)))
        except np.linalg.LinAlgError:
            tau_null = tau_ns - J.T.dot(np.linalg.pinv(J.T).dot(tau_ns))
        return tau_task + tau_null


class ImpedanceLoop:
    """The controller's work per joint state, without rclpy: the equilibrium starts at the
    robot's pose and follows the target (the newest pose set, else the home pose plus the
    square wave) through the setpoint filter; time is counted from the first state's stamp
    (a robot's stamps may be sim time or its wall clock). ``enabled`` False: zero torque."""

    def __init__(self, controller: CartesianImpedance, wave: SquareWave,
                 setpoint_filter: SetpointFilter):
        self.controller, self.wave, self.setpoint_filter = controller, wave, setpoint_filter
        self.enabled = True
        self.pose: tuple[np.ndarray, np.ndarray] | None = None  # (position [m], rotation)
        self._t0: float | None = None  # stamp of the first state [s]
        self.newest: float | None = None  # stamp of the newest state answered [s]
        self.stats = dict(nominals=0, rejected_state=0, rejected_pose=0, nonfinite_nominal=0,
                          out_of_order_state=0)

    @classmethod
    def from_parameters(cls, values: dict, model) -> "ImpedanceLoop":
        """The loop of the controller node's parameter ``values`` (CONTROLLER_PARAMETERS)
        on the arm ``model``: the node and the in-process runner both build it here."""
        gains = ImpedanceGains(**{name: float(values[name]) for name in GAIN_UNITS})
        loop = cls(CartesianImpedance(model, gains, np.array(values["home"])),
                   SquareWave(values["square_axis"], values["square_step"],
                              values["square_period"], values["square_start"]),
                   SetpointFilter(values["setpoint_filter"]))
        loop.enabled = bool(values["enabled"])
        return loop

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the equilibrium is heading at ``t`` [s]: the newest pose, else the wave."""
        if self.pose is not None:
            return self.pose
        c = self.controller
        return c.home_position + self.wave.offset(t), c.home_rotation

    def answer(self, stamp: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray | None:
        """The nominal [Nm] for the state at ``stamp`` [s], counted; None for a state not
        newer than the newest answered (a duplicate, or out of order)."""
        if not self.accepts(stamp):
            self.stats["out_of_order_state"] += 1
            return None
        u, finite = self.torque(stamp, q, dq)
        self.stats["nonfinite_nominal"] += int(not finite)
        self.stats["nominals"] += 1
        return u

    def diagnostic(self) -> tuple[str, str, dict]:
        """The controller's /diagnostics status: (level, message, the counts)."""
        rejected = self.stats["rejected_state"] + self.stats["rejected_pose"]
        level, message = ("WARN", f"{rejected} inputs rejected") if rejected else \
            ("OK", "waiting for joint states" if not self.stats["nominals"] else "running")
        return level, message, dict(self.stats)

    def accepts(self, stamp: float) -> bool:
        """False for a state not newer than the newest answered (a duplicate, or one out of
        order): nothing is computed from it."""
        return self.newest is None or stamp > self.newest

    def torque(self, stamp: float, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, bool]:
        """(u_nom [Nm], finite) for the state at ``stamp`` [s] (the caller asked
        ``accepts``): zero torque rather than a non-finite one (an absurd state)."""
        self.newest = stamp
        if self._t0 is None:
            self._t0 = stamp
        t = stamp - self._t0
        if not self.setpoint_filter.started:  # the equilibrium starts where the robot is
            self.setpoint_filter.reset(t, *self.controller.model.ee_pose(q))
        position, rotation = self.setpoint_filter.update(t, *self.target(t))
        dof = self.controller.model.dof
        if not self.enabled:
            return np.zeros(dof), True
        with np.errstate(all="ignore"):
            u = self.controller.torque(q, dq, position, rotation)
        if not all_finite(u):
            return np.zeros(dof), False
        return u, True


# --- the controller node's parameters (its one table; docs/nodes.md is rendered from it)
GAIN_UNITS = {"translational_stiffness": "N/m", "translational_damping": "N s/m",
              "rotational_stiffness": "Nm/rad", "rotational_damping": "Nm s/rad",
              "nullspace_stiffness": "Nm/rad", "nullspace_damping": "Nm s/rad"}

_WAVE = SquareWave()  # its defaults are the parameters'
CONTROLLER_PARAMETERS = (
    *(Param(name, value, f"{name.replace('_', ' ')} [{GAIN_UNITS[name]}]", low=0.0)
      for name, value in vars(ImpedanceGains()).items()),
    Param("enabled", True, "false = publish zero nominal torque", live=True),
    Param("joint_names", list(PANDA_JOINTS), "the arm's joints, in the order of its states "
          "and nominals", element="string"),
    Param("ee_frame", PANDA_EE_FRAME, "the URDF frame the impedance acts at"),
    Param("home", list(PANDA_HOME), "null-space target and setpoint pose, one per joint "
          "[rad]"),
    Param("square_axis", _WAVE.axis, "square wave axis (base frame)", choices=AXES),
    Param("square_step", _WAVE.step, "square wave step, 0 = hold the home pose [m]",
          low=-1.0, high=1.0),
    Param("square_period", _WAVE.period, "square wave period, 0 = one step [s]", low=0.0),
    Param("square_start", _WAVE.start, "time of the first step [s]", low=0.0),
    Param("urdf_path", "", "the arm's URDF; \"\" = the Panda of example-robot-data"),
    Param("setpoint_filter", 0.005, "each 1 ms cycle the equilibrium moves this fraction of "
          "the way to its target; 0.005 = franka_ros' example controllers, 1 = a step",
          low=0.0, high=1.0, above_low=True),
    Param("policy_file", "", "a policy of kecbf train (JSON) to run instead of the impedance "
          "law; \"\" = the impedance law (docs/learning.md)"),
    Param("policy_goal", [], "the policy's goal [m] in the base frame until an "
          "equilibrium pose arrives; [] = the end effector's position at home",
          element="double", check=lambda v: len(v) in (0, 3) and all(map(math.isfinite, v)),
          rule="3 finite values or none"),
)


def controller_loop(values: dict, model):
    """The controller's loop of its parameter ``values`` on the arm ``model``: a policy's
    (PolicyLoop) when ``policy_file`` is set, else the impedance law's. The node and the
    in-process runner both build it here."""
    if not values["policy_file"]:
        return ImpedanceLoop.from_parameters(values, model)
    from kecbf_ros.core.policy import PolicyLoop, ReachPolicy

    policy = ReachPolicy.load(values["policy_file"])
    goal = np.asarray(values["policy_goal"], dtype=float) if len(values["policy_goal"]) \
        else model.ee_pose(np.asarray(values["home"], dtype=float))[0]
    loop = PolicyLoop(policy, model, goal)
    loop.enabled = bool(values["enabled"])
    return loop
