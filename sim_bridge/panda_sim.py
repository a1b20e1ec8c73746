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
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from kecbf_ros.contract import (
    CONTROL_PERIOD,
    PANDA_EE_FRAME,
    PANDA_HOME,
    PANDA_JOINTS,
    PANDA_TORQUE_LIMITS,
    PANDA_TORQUE_RATE_LIMIT,
)
from kecbf_ros.core.compiled import all_finite, f64
from kecbf_ros.errors import InvalidInput, InvalidParameter
from kecbf_ros.paths import resolve_urdf

from . import compiled
from .command_path import CommandPath
from .disturbances import Disturbance
from .mjcf import INTEGRATORS, build_mjcf_from_urdf, decorate, middle_link
from .plants import PLANTS

# An applied wrench beyond these is refused: the arm's own joints bear far less, and an
# absurd value would only make the integration blow up.
MAX_APPLIED_FORCE, MAX_APPLIED_TORQUE = 1e4, 1e3  # [N], [Nm]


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

    def __setattr__(self, name, value) -> None:  # a load replaced: its total again
        object.__setattr__(self, name, value)
        object.__setattr__(self, "_total", None)

    def total(self) -> np.ndarray:
        """Their sum, read only: computed once per change of a load (replaced, never
        changed in place), where every step asks for it three times."""
        if self._total is None:
            object.__setattr__(self, "_total", self.applied + self.scenario + self.unmodelled)
        return self._total


class PandaSim:
    """The MuJoCo Panda at a fixed timestep, commanded in torque without gravity."""

    def __init__(self, config: SimConfig | None = None):
        self.config = (config or SimConfig()).validate()
        cfg = self.config
        self.joint_names = tuple(cfg.joint_names)
        self.dof = len(self.joint_names)
        urdf = resolve_urdf(cfg.urdf_path)
        self.urdf_path = urdf  # the robot it simulates (its robot_description)
        spec = mujoco.MjSpec.from_string(build_mjcf_from_urdf(str(urdf), self.joint_names))
        decorate(spec, self.config.gravity_compensation,
                 middle_link(str(urdf), self.joint_names))
        self.model = spec.compile()
        self.model.opt.timestep = cfg.timestep
        self.model.opt.integrator = INTEGRATORS[cfg.integrator]
        self.data = mujoco.MjData(self.model)
        self._qadr = np.array([self.model.joint(n).qposadr[0] for n in self.joint_names])
        self._vadr = np.array([self.model.joint(n).dofadr[0] for n in self.joint_names])
        self._vadr_identity = bool(np.array_equal(self._vadr, np.arange(len(self._vadr))))
        if self.model.nv != self.dof:
            raise InvalidParameter("joint_names", list(self.joint_names),
                                   f"all {self.model.nv} moving joints of the model")
        self.armature = np.asarray(cfg.armature, dtype=float)
        self.model.dof_armature[self._vadr] = self.armature
        # Friction is applied explicitly (friction_torque), so that its power is exact; the
        # URDF's <dynamics> values are not MuJoCo's to apply.
        self.model.dof_damping[self._vadr] = 0.0
        self.model.dof_frictionloss[self._vadr] = 0.0
        self._damping = np.asarray(cfg.joint_damping)
        self._minus_damping = -self._damping  # the friction's factor, once
        self._coulomb = np.asarray(cfg.joint_friction)
        self._has_friction = bool(np.any(self._damping > 0) or np.any(self._coulomb > 0))
        self._ee_body = self.model.body(cfg.ee_frame).id
        self.command_path = CommandPath(cfg.torque_limits, cfg.torque_rate_limit,
                                        cfg.timestep, cfg.command_cutoff_hz)
        self.loads = ExternalLoads()
        self.disturbances: list[Disturbance] = []
        self._rng = np.random.default_rng(cfg.seed)
        self._wrench_filtered = np.zeros(6)
        # the estimate's constants, once (each step uses them)
        self._wrench_bias = np.asarray(cfg.wrench_bias, dtype=float)
        self._wrench_noise_std = np.asarray(cfg.wrench_noise_std, dtype=float)
        self._wrench_alpha = 1.0 - np.exp(-2 * np.pi * cfg.wrench_cutoff_hz * cfg.timestep) \
            if cfg.wrench_cutoff_hz > 0 else None
        self._renderer = None
        self._jacobian = self._friction_now = None  # of the current state (_state_changed)
        self._mulM_out = np.zeros(self.model.nv)  # ground_truth's M qvel
        self.body = None  # a CollisionBody in the arm's way (set_body), else none
        self.reset()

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
        self._state_changed()
        if self.body is not None:
            self.body.reset(self)
        for disturbance in self.disturbances:
            disturbance.reset(self)
        self.refresh_loads()

    def _state_changed(self) -> None:
        """The terms computed once per state (the Jacobian, the friction) are of the state
        before: gone. reset and step are the only writers of the state."""
        self._jacobian = self._friction_now = None

    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self._qadr].copy()

    @property
    def dq(self) -> np.ndarray:
        qvel = self.data.qvel  # where the orders agree, a copy: cheaper than indexing
        return qvel.copy() if self._vadr_identity else qvel[self._vadr]

    def mass_matrix(self) -> np.ndarray:
        """MuJoCo's mass matrix [kg m^2], shape (n, n), joint order of ``joint_names``: the
        links' D(q) plus ``diag(armature)``."""
        full = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, full)
        return full[np.ix_(self._vadr, self._vadr)]

    def rotor_kinetic_energy(self) -> float:
        """Energy in the reflected rotor inertia, 1/2 sum a_i dq_i^2 [J]."""
        return self._sums(self.dq)[3]

    def kinetic_energy(self) -> float:
        """The links' kinetic energy 1/2 dq^T D(q) dq [J] (the paper's K; rotors excluded)."""
        return self._sums(self.dq)[0]

    def friction_torque(self) -> np.ndarray:
        """Joint friction at the current velocity [Nm]: -d dq - fc tanh(dq / v_s)."""
        if not self._has_friction:
            return np.zeros(self.dof)
        return self._friction_of_state().copy()

    def friction_power(self) -> float:
        """Power of joint friction now [W], never positive."""
        return self._sums(self.dq)[4]

    def powers(self) -> tuple[float, float]:
        """(external, unmodelled) power [W] the world's loads put into the arm now."""
        return self._sums(self.dq)[1:3]

    def ground_truth(self) -> tuple[float, ...]:
        """(kinetic_energy [J], external and unmodelled power [W] (``powers``),
        rotor_kinetic_energy [J], friction_power [W], contact_force [N], body_energy [J])
        now: those methods' numbers from one read of the state (every step publishes
        them); the last two NaN without a body (``set_body``)."""
        dq = self.dq
        links, external, unmodelled, rotor, friction = self._sums(dq)
        if self.body is None:
            return links, external, unmodelled, rotor, friction, math.nan, math.nan
        contact = self.contact_torque()
        if contact is not None:
            external += float(dq.dot(contact))
        return (links, external, unmodelled, rotor, friction, self.body.force(self),
                self.body.energy(self))

    def _sums(self, dq: np.ndarray) -> tuple[float, float, float, float, float]:
        """(the links' kinetic energy [J], the external and the unmodelled power [W] of the
        loads, the rotors' energy [J], the friction's power [W]) now, of the velocity dq
        [rad/s] read once: compiled (compiled.py, a quarter of the time) or in numpy (the
        reference), the same to rounding. The links' energy is 1/2 qvel^T M qvel less the
        rotors' (MuJoCo's M holds the armature); the powers are the end effector's twist J
        dq against each wrench."""
        qvel = self.data.qvel  # read only, by mj_mulM too
        mujoco.mj_mulM(self.model, self.data, self._mulM_out, qvel)
        friction = self._friction_of_state() if self._has_friction else None
        loops = compiled.loops
        if loops is not None and self.dof <= loops.MAX_JOINTS:
            return loops.truth(dq, self.armature, qvel, self._mulM_out, self._ee_jacobian(),
                               f64(self.loads.total()), f64(self.loads.unmodelled), friction)
        rotor = 0.5 * float(self.armature.dot(dq * dq))
        through = dq.dot(self._ee_jacobian().T)
        return (0.5 * float(qvel.dot(self._mulM_out)) - rotor,
                float(through.dot(self.loads.total())), float(through.dot(self.loads.unmodelled)),
                rotor, 0.0 if friction is None else float(dq.dot(friction)))

    def _friction_of_state(self) -> np.ndarray:
        """The friction torque at the current state [Nm], read only: computed once per
        state (the ground truth's power after a step, the next step's force)."""
        if self._friction_now is None:
            dq = self.dq
            slip = np.tanh(dq / self.config.friction_velocity)
            self._friction_now = self._minus_damping * dq - self._coulomb * slip
        return self._friction_now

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
            # rows (v, w) filled in place: the stacked array the two halves would make
            jac = np.zeros((6, self.model.nv))
            mujoco.mj_jac(self.model, self.data, jac[:3], jac[3:],
                          self.data.xpos[self._ee_body], self._ee_body)
            # C order, as a copy of it is: the same products, to the last bit
            self._jacobian = jac if self._vadr_identity else \
                np.ascontiguousarray(jac[:, self._vadr])
        return self._jacobian

    def ee_velocity(self) -> np.ndarray:
        """End-effector linear velocity [m/s] in base."""
        return self.ee_jacobian()[:3].dot(self.dq)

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
        """True J^T F of every external load [Nm], the body's contact included."""
        tau = self.ee_jacobian().T.dot(self.loads.total())
        contact = self.contact_torque() if self.body is not None else None
        return tau if contact is None else tau + contact

    # --- a body in the way ------------------------------------------------------------
    def set_body(self, spec) -> None:
        """Put the body of ``spec`` (collision.BodySpec) in the arm's way; refused
        (InvalidParameter) where the arm is in it at the current state."""
        from .collision import CollisionBody

        self.body = CollisionBody(spec, self)

    def contact_torque(self) -> np.ndarray | None:
        """The joint torque [Nm] the body's pad puts on the arm now (None: no contact)."""
        return self.body.contact_torque(self, self._vadr)

    def wrench_estimate(self) -> np.ndarray:
        """The estimate a real FCI would give: true load + bias + noise, low-passed."""
        return self._wrench_filtered.copy()

    def external_joint_torque_estimate(self) -> np.ndarray:
        return self.ee_jacobian().T.dot(self._wrench_filtered)

    def _update_estimate(self) -> None:
        loops, alpha = compiled.loops, self._wrench_alpha  # compiled.py: the same numbers
        noise = self._rng.normal(0.0, 1.0, 6)
        if loops is not None:  # in place: wrench_estimate hands out copies
            loops.estimate(f64(self.loads.total()), self._wrench_bias, noise,
                           self._wrench_noise_std, -1.0 if alpha is None else alpha,
                           self._wrench_filtered)
            return
        raw = self.loads.total() + self._wrench_bias + noise * self._wrench_noise_std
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
        if not all_finite(u):
            raise InvalidInput(f"torque command has non-finite values: {u.tolist()}")
        return u

    def step(self, command: np.ndarray | None) -> StepInfo:
        """Apply ``command`` [Nm] (None = zero torque) for one timestep, FCI-style: the
        low-pass (libfranka's, against the last applied torque), saturation at
        torque_limits, then the torque-rate limit, plus gravity compensation. Friction is
        evaluated at the step's start and held over it."""
        u = np.zeros(self.dof) if command is None else self.check_command(command)
        applied = self.command_path.apply(u, self.applied_torque)
        limited = self.applied_torque = applied.torque

        forces = limited + self._ee_jacobian().T.dot(self.loads.total())
        if self._has_friction:
            forces += self._friction_of_state()
        if self.body is not None:  # the pad's mean force over the step, the body advanced
            contact = self.body.step_torque(self, self._vadr, self.config.timestep)
            if contact is not None:
                forces += contact
        if self._vadr_identity:  # the same sums as into qfrc_applied, one write
            self.data.qfrc_applied[:] = forces
        else:
            self.data.qfrc_applied[:] = 0.0
            self.data.qfrc_applied[self._vadr] = forces
        info = StepInfo(applied_torque=limited.copy(), saturated=applied.saturated,
                        rate_limited=applied.rate_limited)
        mujoco.mj_step(self.model, self.data)
        self._state_changed()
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
