"""MuJoCo Panda that behaves like the Franka Control Interface (FCI): pure MuJoCo, no rclpy.

The links are built from the same example-robot-data URDF the filter's Pinocchio model
reads, with the two finger joints fixed at 0 m. Two plants (``PLANTS``):

- ``panda`` (default): the arm as it behaves under the FCI. Each joint carries its motor's
  reflected rotor inertia (MuJoCo ``armature``) and the residual friction the joint torque
  controller leaves (viscous plus Coulomb, smoothed near zero velocity); the command path
  is libfranka's: a first-order low-pass of the commanded torque at 100 Hz and the
  1000 Nm/s rate limit. MuJoCo's mass matrix is then Pinocchio's plus ``diag(armature)``.
- ``ideal``: the URDF's links alone, no friction, no low-pass: MuJoCo's mass matrix is
  Pinocchio's, and the plant's energy is exactly the filter's K.

In both, the robot compensates gravity itself (MuJoCo ``gravcomp``), saturates and
rate-limits the commanded torque, and estimates the external wrench. ``kinetic_energy`` is
always the links' energy ``1/2 dq^T D(q) dq`` (the paper's K); the rotors' energy is
reported apart.
"""

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from kecbf_ros.contract import (
    CONTROL_PERIOD,
    PANDA_ARMATURE,
    PANDA_COMMAND_CUTOFF,
    PANDA_EE_FRAME,
    PANDA_HOME,
    PANDA_JOINT_DAMPING,
    PANDA_JOINT_FRICTION,
    PANDA_JOINTS,
    PANDA_TORQUE_LIMITS,
    PANDA_TORQUE_RATE_LIMIT,
)
from kecbf_ros.errors import InvalidInput, InvalidParameter
from kecbf_ros.paths import cmeel_share_dir, resolve_urdf

from .disturbances import Disturbance

INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}


@dataclass(frozen=True)
class Plant:
    """Joint-side dynamics and command path of one plant; per joint, units in brackets."""

    armature: tuple[float, ...]  # [kg m^2] reflected rotor inertia
    joint_damping: tuple[float, ...]  # [Nm s/rad] viscous friction
    joint_friction: tuple[float, ...]  # [Nm] Coulomb friction
    command_cutoff_hz: float  # [Hz] low-pass of the commanded torque, 0 = off
    source: str


# An applied wrench beyond these is refused: the arm's own joints bear far less, and an
# absurd value would only make the integration blow up.
MAX_APPLIED_FORCE, MAX_APPLIED_TORQUE = 1e4, 1e3  # [N], [Nm]

PLANTS = {
    # MuJoCo Menagerie franka_fr3/fr3.xml (google-deepmind/mujoco_menagerie): armature,
    # damping and frictionloss "identified in torque control", i.e. what is left of the
    # joint dynamics under the FCI's joint torque controller. Chosen over Menagerie's
    # franka_emika_panda/panda.xml (armature 0.1, hand-set, no friction) because these were
    # identified, and over Gaz et al. 2019 (RA-L, "Dynamic Identification of the Franka
    # Emika Panda Robot With Retrieval of Feasible Parameters Using Penalty-Based
    # Optimization"), whose friction is fitted to the sensed joint torques of a robot that
    # was not under torque control and has no rotor inertia (its model folds them into the
    # links). FR3 and Panda share the drive units (87 Nm / 12 Nm joints). The 100 Hz
    # cutoff is libfranka's kDefaultCutoffFrequency (franka_ros2 cutoff_frequency).
    "panda": Plant(armature=PANDA_ARMATURE, joint_damping=PANDA_JOINT_DAMPING,
                   joint_friction=PANDA_JOINT_FRICTION,
                   command_cutoff_hz=PANDA_COMMAND_CUTOFF,
                   source="MuJoCo Menagerie franka_fr3 (identified in torque control); "
                          "libfranka's 100 Hz torque low-pass"),
    "ideal": Plant(armature=(0.0,) * 7, joint_damping=(0.0,) * 7, joint_friction=(0.0,) * 7,
                   command_cutoff_hz=0.0, source="the URDF's links alone"),
}


@dataclass
class SimConfig:
    """Plant and FCI settings; units in brackets. ``None`` = the plant's value."""

    plant: str = "panda"  # a key of PLANTS
    timestep: float = CONTROL_PERIOD  # [s]
    integrator: str = "rk4"
    home: Sequence[float] = PANDA_HOME  # [rad]
    armature: Sequence[float] | float | None = None  # [kg m^2] reflected rotor inertia
    joint_damping: Sequence[float] | float | None = None  # [Nm s/rad] viscous friction
    joint_friction: Sequence[float] | float | None = None  # [Nm] Coulomb friction
    # [rad/s] Coulomb friction is fc tanh(dq / friction_velocity): smooth through zero, so
    # the explicit friction torque held over a step never reverses the motion it brakes.
    friction_velocity: float = 0.02
    command_cutoff_hz: float | None = None  # [Hz] low-pass of the command, 0 = off
    gravity_compensation: bool = True  # the FCI adds g(q) to the command
    torque_limits: Sequence[float] = PANDA_TORQUE_LIMITS  # [Nm]
    torque_rate_limit: float = PANDA_TORQUE_RATE_LIMIT  # [Nm/s], 0 = off (kMaxTorqueRate)
    wrench_noise_std: Sequence[float] = (0.0,) * 6  # [N, N, N, Nm, Nm, Nm]
    wrench_bias: Sequence[float] = (0.0,) * 6  # [N, Nm]
    wrench_cutoff_hz: float = 0.0  # first-order low-pass of the estimate, 0 = off
    seed: int = 0
    urdf_path: str = ""
    joint_names: Sequence[str] = PANDA_JOINTS
    ee_frame: str = PANDA_EE_FRAME

    def validate(self) -> "SimConfig":
        if self.plant not in PLANTS:
            raise InvalidParameter("plant", self.plant, f"one of {list(PLANTS)}")
        preset = PLANTS[self.plant]
        dof = len(self.joint_names)
        for name in ("armature", "joint_damping", "joint_friction"):
            value = getattr(self, name)
            unit = {"armature": "kg m^2", "joint_damping": "Nm s/rad",
                    "joint_friction": "Nm"}[name]
            try:
                arr = _per_joint(getattr(preset, name) if value is None else value, dof)
            except ValueError:
                raise InvalidParameter(name, value, f"{dof} numbers >= 0 [{unit}]") from None
            if not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise InvalidParameter(name, list(arr), f"{dof} numbers >= 0 [{unit}]")
            setattr(self, name, tuple(float(x) for x in arr))
        if self.command_cutoff_hz is None:
            self.command_cutoff_hz = preset.command_cutoff_hz
        if not (math.isfinite(self.command_cutoff_hz) and self.command_cutoff_hz >= 0):
            raise InvalidParameter("command_cutoff_hz", self.command_cutoff_hz,
                                   ">= 0 [Hz], 0 = off")
        if not self.friction_velocity > 0:
            raise InvalidParameter("friction_velocity", self.friction_velocity, "> 0 [rad/s]")
        if not self.timestep > 0:
            raise InvalidParameter("timestep", self.timestep, "> 0 [s]")
        if self.integrator not in INTEGRATORS:
            raise InvalidParameter("integrator", self.integrator, f"one of {list(INTEGRATORS)}")
        if len(self.home) != len(self.joint_names):
            raise InvalidParameter("home", list(self.home), f"{len(self.joint_names)} angles")
        limits = np.asarray(self.torque_limits, dtype=float)
        if limits.shape != (len(self.joint_names),) or np.any(limits <= 0):
            raise InvalidParameter("torque_limits", list(self.torque_limits),
                                   f"{len(self.joint_names)} numbers > 0 [Nm]")
        if self.torque_rate_limit < 0:
            raise InvalidParameter("torque_rate_limit", self.torque_rate_limit, ">= 0 [Nm/s]")
        if self.wrench_cutoff_hz < 0:
            raise InvalidParameter("wrench_cutoff_hz", self.wrench_cutoff_hz, ">= 0 [Hz]")
        return self


def build_mjcf_from_urdf(urdf_path: str, joint_names: Sequence[str]) -> str:
    """URDF text MuJoCo can compile: visuals dropped (.dae meshes), ``package://`` resolved,
    joints not in ``joint_names`` fixed at 0."""
    share = str(cmeel_share_dir())
    root = ET.parse(urdf_path).getroot()
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for joint in root.findall("joint"):
        if joint.get("type") != "fixed" and joint.get("name") not in joint_names:
            joint.set("type", "fixed")
            for tag in ("limit", "mimic", "dynamics"):
                for element in joint.findall(tag):
                    joint.remove(element)
    for mesh in root.iter("mesh"):
        mesh.set("filename", mesh.get("filename").replace("package://", share + os.sep))
    extension = ET.SubElement(root, "mujoco")
    compiler = ET.SubElement(extension, "compiler")
    compiler.set("discardvisual", "false")
    compiler.set("fusestatic", "false")
    compiler.set("strippath", "false")
    return ET.tostring(root, encoding="unicode")


@dataclass
class StepInfo:
    """What one step did: the torque actually applied [Nm] after the FCI's limits."""

    applied_torque: np.ndarray
    saturated: bool
    rate_limited: bool


@dataclass
class ExternalLoads:
    """Wrenches the world applies at the end-effector point, base frame (f [N], t [Nm])."""

    applied: np.ndarray = field(default_factory=lambda: np.zeros(6))  # sim/applied_wrench
    scenario: np.ndarray = field(default_factory=lambda: np.zeros(6))  # string, push
    unmodelled: np.ndarray = field(default_factory=lambda: np.zeros(6))  # power injection

    def total(self) -> np.ndarray:
        return self.applied + self.scenario + self.unmodelled


class PandaSim:
    """The MuJoCo Panda at a fixed timestep, commanded in torque without gravity."""

    def __init__(self, config: SimConfig | None = None):
        self.config = (config or SimConfig()).validate()
        cfg = self.config
        self.joint_names = tuple(cfg.joint_names)
        self.dof = len(self.joint_names)
        urdf = resolve_urdf(cfg.urdf_path)
        spec = mujoco.MjSpec.from_string(build_mjcf_from_urdf(str(urdf), self.joint_names))
        self._decorate(spec)
        self.model = spec.compile()
        self.model.opt.timestep = cfg.timestep
        self.model.opt.integrator = INTEGRATORS[cfg.integrator]
        self.data = mujoco.MjData(self.model)
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in self.joint_names])
        self._vadr = np.array([self.model.joint(n).dofadr[0] for n in self.joint_names])
        if self.model.nv != self.dof:
            raise InvalidParameter("joint_names", list(self.joint_names),
                                   f"all {self.model.nv} moving joints of the model")
        self.armature = np.asarray(cfg.armature)
        self.model.dof_armature[self._vadr] = self.armature
        # Friction is applied explicitly (friction_torque), so that its power is exact; the
        # URDF's <dynamics> values are not MuJoCo's to apply.
        self.model.dof_damping[self._vadr] = 0.0
        self.model.dof_frictionloss[self._vadr] = 0.0
        self._damping = np.asarray(cfg.joint_damping)
        self._coulomb = np.asarray(cfg.joint_friction)
        self._has_friction = bool(np.any(self._damping > 0) or np.any(self._coulomb > 0))
        if cfg.command_cutoff_hz > 0:
            # libfranka's lowpassFilter: y = a x + (1 - a) y_last, a = dt / (dt + 1/(2 pi f))
            tau = 1.0 / (2.0 * math.pi * cfg.command_cutoff_hz)
            self._lowpass_gain = cfg.timestep / (cfg.timestep + tau)
        else:
            self._lowpass_gain = 1.0
        self._ee_body = self.model.body(cfg.ee_frame).id
        self.torque_limits = np.asarray(cfg.torque_limits, dtype=float)
        self.loads = ExternalLoads()
        self.disturbances: list[Disturbance] = []
        self._rng = np.random.default_rng(cfg.seed)
        self._wrench_filtered = np.zeros(6)
        # the estimate's constants, once (each step uses them)
        self._wrench_bias = np.asarray(cfg.wrench_bias)
        self._wrench_noise_std = np.asarray(cfg.wrench_noise_std)
        self._wrench_alpha = 1.0 - np.exp(-2 * np.pi * cfg.wrench_cutoff_hz * cfg.timestep) \
            if cfg.wrench_cutoff_hz > 0 else None
        self._renderer = None
        self._jacobian = None
        self._mulM_out = np.zeros(self.model.nv)  # ground_truth's M qvel
        self.reset()

    def _decorate(self, spec: "mujoco.MjSpec") -> None:
        """Actuators are not used (torque goes to qfrc_applied); gravity compensation, no
        contacts, and a floor, light and camera for offscreen snapshots."""
        for body in spec.bodies:
            if body.name != "world":
                body.gravcomp = 1.0 if self.config.gravity_compensation else 0.0
        for geom in spec.geoms:
            geom.contype, geom.conaffinity = 0, 0
            geom.rgba = [0.85, 0.85, 0.9, 1.0]
        world = spec.worldbody
        floor = world.add_geom()
        floor.type = mujoco.mjtGeom.mjGEOM_PLANE
        floor.size = [2, 2, 0.01]
        floor.rgba = [0.3, 0.35, 0.4, 1]
        floor.contype, floor.conaffinity = 0, 0
        light = world.add_light()
        light.pos = [0, 0, 3]
        light.dir = [0, 0, -1]
        camera = world.add_camera()
        camera.name = "side"
        camera.pos = [1.8, 1.2, 1.0]
        camera.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
        camera.targetbody = "panda_link4"

    # --- state ----------------------------------------------------------------------
    def reset(self, q: Sequence[float] | None = None, dq: Sequence[float] | None = None) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qadr] = np.asarray(q if q is not None else self.config.home)
        if dq is not None:
            self.data.qvel[self._vadr] = np.asarray(dq)
        self.applied_torque = np.zeros(self.dof)
        self.loads = ExternalLoads()
        self._wrench_filtered = np.zeros(6)
        mujoco.mj_forward(self.model, self.data)
        self._jacobian = None
        for disturbance in self.disturbances:
            disturbance.reset(self)
        self.refresh_loads()

    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    @property
    def dq(self) -> np.ndarray:
        return self.data.qvel[self._vadr].copy()

    def mass_matrix(self) -> np.ndarray:
        """MuJoCo's mass matrix [kg m^2], shape (n, n), joint order of ``joint_names``: the
        links' D(q) plus ``diag(armature)``."""
        full = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, full)
        return full[np.ix_(self._vadr, self._vadr)]

    def rotor_kinetic_energy(self) -> float:
        """Energy in the reflected rotor inertia, 1/2 sum a_i dq_i^2 [J]."""
        return self._rotor_energy(self.dq)

    def kinetic_energy(self) -> float:
        """The links' kinetic energy 1/2 dq^T D(q) dq [J] (the paper's K; rotors excluded)."""
        return self._links_energy(self._rotor_energy(self.dq))

    def friction_torque(self) -> np.ndarray:
        """Joint friction at the current velocity [Nm]: -d dq - fc tanh(dq / v_s)."""
        if not self._has_friction:
            return np.zeros(self.dof)
        return self._friction(self.dq)

    def friction_power(self) -> float:
        """Power of joint friction now [W], never positive."""
        return self._friction_power(self.dq)

    def powers(self) -> tuple[float, float]:
        """(external, unmodelled) power [W] the world's loads put into the arm now."""
        return self._powers(self.dq)

    def ground_truth(self) -> tuple[float, float, float, float, float]:
        """(kinetic_energy [J], external and unmodelled power [W] (``powers``),
        rotor_kinetic_energy [J], friction_power [W]) now: those methods' numbers from one
        read of the state (every step publishes them)."""
        dq = self.dq
        rotor = self._rotor_energy(dq)
        return (self._links_energy(rotor), *self._powers(dq), rotor, self._friction_power(dq))

    # the terms above, of a velocity dq [rad/s] read once
    def _rotor_energy(self, dq: np.ndarray) -> float:
        return 0.5 * float(self.armature @ (dq * dq))

    def _links_energy(self, rotor_energy: float) -> float:
        """1/2 qvel^T M qvel less the rotors' energy [J] (M holds the armature)."""
        qvel = self.data.qvel.copy()
        mujoco.mj_mulM(self.model, self.data, self._mulM_out, qvel)
        return 0.5 * float(qvel @ self._mulM_out) - rotor_energy

    def _friction(self, dq: np.ndarray) -> np.ndarray:
        return -self._damping * dq - self._coulomb * np.tanh(dq / self.config.friction_velocity)

    def _friction_power(self, dq: np.ndarray) -> float:
        return float(dq @ self._friction(dq)) if self._has_friction else 0.0

    def _powers(self, dq: np.ndarray) -> tuple[float, float]:
        through = dq @ self._ee_jacobian().T
        return float(through @ self.loads.total()), float(through @ self.loads.unmodelled)

    def ee_position(self) -> np.ndarray:
        """End-effector reference point in base [m]."""
        return self.data.xpos[self._ee_body].copy()

    def ee_jacobian(self) -> np.ndarray:
        """(6, n) Jacobian at the end-effector point, base axes (rows v then w); computed once
        per state (every step needs it three times)."""
        return self._ee_jacobian().copy()

    def _ee_jacobian(self) -> np.ndarray:
        """``ee_jacobian()`` itself, not a copy: read only."""
        if self._jacobian is None:
            jacp = np.zeros((3, self.model.nv))
            jacr = np.zeros((3, self.model.nv))
            mujoco.mj_jac(self.model, self.data, jacp, jacr, self.ee_position(), self._ee_body)
            # C order, as a copy of it is: the same products, to the last bit
            self._jacobian = np.ascontiguousarray(np.vstack((jacp, jacr))[:, self._vadr])
        return self._jacobian

    def ee_velocity(self) -> np.ndarray:
        """End-effector linear velocity [m/s] in base."""
        return self.ee_jacobian()[:3] @ self.dq

    # --- loads and estimates --------------------------------------------------------
    def set_applied_wrench(self, wrench: Sequence[float]) -> None:
        """Hold a wrench (f [N], t [Nm]) on the end effector, base frame, until replaced."""
        w = np.asarray(wrench, dtype=float)
        if w.shape != (6,) or not np.all(np.isfinite(w)) or \
                np.any(np.abs(w[:3]) > MAX_APPLIED_FORCE) or \
                np.any(np.abs(w[3:]) > MAX_APPLIED_TORQUE):
            raise InvalidInput(f"applied wrench must be 6 finite numbers, forces within "
                               f"{MAX_APPLIED_FORCE:g} N and torques within "
                               f"{MAX_APPLIED_TORQUE:g} Nm; got {list(w)}")
        self.loads.applied = w

    def external_joint_torque(self) -> np.ndarray:
        """True J^T F of every external load [Nm]."""
        return self.ee_jacobian().T @ self.loads.total()

    def wrench_estimate(self) -> np.ndarray:
        """The estimate a real FCI would give: true load + bias + noise, low-passed."""
        return self._wrench_filtered.copy()

    def external_joint_torque_estimate(self) -> np.ndarray:
        return self.ee_jacobian().T @ self._wrench_filtered

    def _update_estimate(self) -> None:
        raw = (self.loads.total() + self._wrench_bias
               + self._rng.normal(0.0, 1.0, 6) * self._wrench_noise_std)
        alpha = self._wrench_alpha
        if alpha is not None:
            self._wrench_filtered = self._wrench_filtered + alpha * (raw - self._wrench_filtered)
        else:
            self._wrench_filtered = raw

    # --- stepping -------------------------------------------------------------------
    def check_command(self, torque) -> np.ndarray:
        """A usable command, or InvalidInput saying why (never applied then)."""
        u = np.asarray(torque, dtype=float)
        if u.shape != (self.dof,):
            raise InvalidInput(f"torque command must have {self.dof} values; got {u.size}")
        if not np.isfinite(u).all():
            raise InvalidInput(f"torque command has non-finite values: {u.tolist()}")
        return u

    def step(self, command: np.ndarray | None) -> StepInfo:
        """Apply ``command`` [Nm] (None = zero torque) for one timestep, FCI-style: the
        low-pass (libfranka's, against the last applied torque), saturation at
        torque_limits, then the torque-rate limit, plus gravity compensation. Friction is
        evaluated at the step's start and held over it."""
        cfg = self.config
        u = np.zeros(self.dof) if command is None else self.check_command(command)
        if self._lowpass_gain < 1.0:
            u = self._lowpass_gain * u + (1.0 - self._lowpass_gain) * self.applied_torque
        # np.minimum / np.maximum: np.clip's values, without its Python wrapper (finite u)
        limits = self.torque_limits
        saturated_u = np.minimum(np.maximum(u, -limits), limits)
        saturated = bool((saturated_u != u).any())
        limited = saturated_u
        rate_limited = False
        if cfg.torque_rate_limit > 0:
            max_delta = cfg.torque_rate_limit * cfg.timestep
            limited = self.applied_torque + np.minimum(np.maximum(
                saturated_u - self.applied_torque, -max_delta), max_delta)
            rate_limited = bool((np.abs(limited - saturated_u) > 1e-12).any())
        self.applied_torque = limited

        self.data.qfrc_applied[:] = 0.0
        self.data.qfrc_applied[self._vadr] = limited + self._ee_jacobian().T @ self.loads.total()
        if self._has_friction:
            self.data.qfrc_applied[self._vadr] += self.friction_torque()
        info = StepInfo(applied_torque=limited.copy(), saturated=saturated,
                        rate_limited=rate_limited)
        mujoco.mj_step(self.model, self.data)
        self._jacobian = None
        self.refresh_loads()
        return info

    def refresh_loads(self) -> None:
        """Evaluate the disturbance models and the estimate at the current time and state
        (so what is published at t_k is what acts during step k)."""
        for disturbance in self.disturbances:
            disturbance.apply(self)
        self._update_estimate()

    def add_disturbance(self, disturbance: Disturbance) -> None:
        disturbance.reset(self)
        self.disturbances.append(disturbance)
        self.refresh_loads()

    # --- pictures -------------------------------------------------------------------
    def render(self, width: int = 480, height: int = 360, camera: str = "side") -> np.ndarray:
        """An RGB snapshot (height, width, 3) uint8; needs MUJOCO_GL=egl (or osmesa) headless."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height, width)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _per_joint(value, dof: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (dof,))
    return arr.copy()


class CommandWatchdog:
    """libfranka's communication watchdog: a command older than ``timeout`` [s] of sim
    time is not used; zero torque is applied and the violation is flagged until valid
    commands return."""

    def __init__(self, dof: int, timeout: float = 0.02):
        if not timeout > 0:
            raise InvalidParameter("command_timeout", timeout, "> 0 [s]")
        self.dof, self.timeout = dof, timeout
        self._command: np.ndarray | None = None
        self._stamp = -np.inf
        self.violated = False
        self.violations = 0

    def accept(self, command: np.ndarray, now: float) -> None:
        self._command, self._stamp = command, now

    def command_for(self, now: float) -> np.ndarray | None:
        """The command to hold at ``now`` [s], or None (zero torque) after the timeout."""
        if self._command is None or now - self._stamp > self.timeout + 1e-12:
            if not self.violated and self._command is not None:
                self.violations += 1
            self.violated = self._command is not None
            return None
        self.violated = False
        return self._command
