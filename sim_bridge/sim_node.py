"""Node ``franka_sim``: the MuJoCo Panda behind the topics of the Franka Control Interface.

``mode: lockstep`` publishes the state of step k, waits for the command stamped k (at most
``lockstep_timeout`` seconds of wall time; then the step is counted as missed and zero
torque applied), and steps: the same scenario gives the same bag. ``mode: realtime``
steps at 1 kHz of wall time, holding the newest command (zero-order hold) like the robot.
The sim drives its own loop and the executor, so it also runs composed in one process.
"""

import sys
import time
from array import array

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from kecbf_ros.contract import (
    APPLIED_WRENCH,
    BASE_FRAME,
    CLOCK,
    CONTROL_PERIOD,
    DIAGNOSTICS,
    EXTERNAL_JOINT_TORQUES,
    EXTERNAL_WRENCH,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    JOINT_STATES,
    PANDA_HOME,
    PANDA_JOINTS,
    PANDA_TORQUE_LIMITS,
    PANDA_TORQUE_RATE_LIMIT,
    TORQUE_COMMAND,
)
from kecbf_ros.errors import InvalidInput, InvalidParameter
from kecbf_ros.ros.messages import (
    CONTROL_INPUT_QOS,
    CONTROL_QOS,
    JointOrder,
    JointStateReader,
    SerializedJointStateWriter,
    SerializedLabelledArrayWriter,
    SerializedWrenchWriter,
    diagnostics,
    inbox_node,
    ns_to_stamp,
    take_all,
)
from kecbf_ros.ros.parameters import Param, declare
from kecbf_ros.ros.spinning import print_help_if_asked, run_node

from .disturbances import PowerInjection, PushProfile, StringHold
from .panda_sim import INTEGRATORS, PLANTS, CommandWatchdog, PandaSim, SimConfig

SCENARIOS = ("none", "contact_loss", "push", "power_injection")
STATE_FAULTS = ("duplicate", "reorder", "jump", "late")
REALTIME_STATE_FAULTS = ("late",)  # the others need the lockstep clock; 'late' the wall's
CLOCK_JUMP_NS = 500_000_000  # the 'jump' state fault [ns]
LATE_STEPS = 15  # the 'late' state fault: held back 15 steps (state_timeout < 15 ms < 20 ms)


class StateFaults:
    """Seeded faults on the published joint states (lockstep): at each step, with the
    given probability, one of the kinds; a clock jump happens at most once."""

    def __init__(self, kinds, probability: float, seed: int):
        self.kinds = [k for k in kinds if k in STATE_FAULTS]
        self.probability = float(probability)
        self._rng = np.random.default_rng(seed + 104729)
        self.jumped = False

    def draw(self) -> str | None:
        if not self.kinds or self._rng.random() >= self.probability:
            return None
        kind = self.kinds[int(self._rng.integers(len(self.kinds)))]
        if kind == "jump":
            if self.jumped:
                return None
            self.jumped = True
        return kind

PANDA_PLANT = PLANTS["panda"]
PLANT_PARAMETER = Param(
    "plant", "panda", "`panda` = rotor inertia, friction and the FCI's low-pass; `ideal` = "
    "the URDF's links alone; sets the defaults of armature, joint_damping, joint_friction "
    "and command_cutoff_hz", choices=tuple(PLANTS))
_PLANTS_NOTE = "plant `panda`; `ideal`: 0"
PARAMETERS = (
    Param("mode", "lockstep", "`lockstep`: each step waits for its command; `realtime`: "
          "1 kHz of wall time, the newest command held", choices=("lockstep", "realtime")),
    Param("clock", "sim", "`sim`: stamps are sim time and /clock is published (nodes use "
          "use_sim_time); `wall` (realtime only): each state stamped with this node's clock "
          "at its step, as a robot does, no /clock", choices=("sim", "wall")),
    Param("timestep", CONTROL_PERIOD, "sim step [s]", low=0.0, high=0.01, above_low=True),
    Param("integrator", "rk4", "MuJoCo integrator", choices=INTEGRATORS),
    Param("home", list(PANDA_HOME), "initial joint angles [rad]", size=7),
    Param("torque_limits", list(PANDA_TORQUE_LIMITS), "saturation of the command [Nm]",
          low=0.0, above_low=True, size=7),
    Param("torque_rate_limit", PANDA_TORQUE_RATE_LIMIT, "rate limit of the command, 0 = off "
          "[Nm/s]", low=0.0),
    Param("command_timeout", 0.02, "watchdog: no valid command for this long (sim time) = "
          "zero torque [s]", low=0.0, above_low=True),
    Param("lockstep_timeout", 0.5, "wall time to wait for the command of a step before "
          "counting it missed [s]", low=0.0, above_low=True),
    PLANT_PARAMETER,
    Param("armature", list(PANDA_PLANT.armature), "reflected rotor inertia [kg m^2]",
          low=0.0, size=7, default_note=_PLANTS_NOTE),
    Param("joint_damping", list(PANDA_PLANT.joint_damping), "viscous friction [Nm s/rad]",
          low=0.0, size=7, default_note=_PLANTS_NOTE),
    Param("joint_friction", list(PANDA_PLANT.joint_friction), "Coulomb friction [Nm]",
          low=0.0, size=7, default_note=_PLANTS_NOTE),
    Param("friction_velocity", 0.02, "Coulomb friction smoothing, fc tanh(dq / v) [rad/s]",
          low=0.0, above_low=True),
    Param("command_cutoff_hz", PANDA_PLANT.command_cutoff_hz, "first-order low-pass of the "
          "commanded torque, 0 = off [Hz]", low=0.0, default_note=_PLANTS_NOTE),
    Param("wrench_noise_std", [0.0] * 6, "external wrench estimate noise [N, Nm]", low=0.0,
          size=6),
    Param("wrench_bias", [0.0] * 6, "external wrench estimate bias [N, Nm]", size=6),
    Param("wrench_cutoff_hz", 0.0, "estimate low-pass, 0 = off [Hz]", low=0.0),
    Param("seed", 0, "noise and jitter seed"),
    Param("scenario", "none", "built-in disturbance", choices=SCENARIOS),
    Param("release_time", 2.0, "contact_loss: the string is cut at [s]", low=0.0),
    Param("push_start", 0.5, "push: start [s]", low=0.0),
    Param("push_duration", 0.6, "push: half-sine length [s]", low=0.0, above_low=True),
    Param("push_peak", [0.0, 12.0, 0.0], "push: peak force, base frame [N]", size=3),
    Param("power", 0.5, "power_injection: P_ext [W]"),
    Param("duration", 0.0, "stop after this much sim time, 0 = never [s]", low=0.0),
    Param("wait_for_subscribers", 0, "lockstep: joint_states subscribers to wait for before "
          "the first step", low=0, high=100),
    Param("wait_for_nodes", [], "lockstep: nodes (names) whose joint_states subscriptions "
          "it waits for too before the first step", element="string"),
    Param("start_timeout", 30.0, "wall time to wait for them [s]", low=0.0, above_low=True),
    Param("command_delay_steps", 0, "lockstep: the command answering the state of step k "
          "is applied from step k + d", low=0, high=1000),
    Param("state_faults", [], "faults injected on the published joint states, seeded by "
          "seed; lockstep: `duplicate` (a state sent twice), `reorder` (the previous state "
          "sent again after the new one), `jump` (from then on every stamp 0.5 s later, "
          "once); realtime: `late` (a state held back 15 ms, no state meanwhile, then sent "
          "with its own stamp)", element="string",
          check=lambda v: all(k in STATE_FAULTS for k in v),
          rule=f"each one of {list(STATE_FAULTS)}"),
    Param("state_fault_probability", 0.0, "the chance of a state fault at each step",
          low=0.0, high=1.0),
    Param("command_delay_jitter_steps", 0, "lockstep: each command's delay is "
          "command_delay_steps plus a uniform 0..this many steps (seeded by seed)", low=0,
          high=1000),
)

# the parameters that are SimConfig fields of the same name
SIM_CONFIG_PARAMETERS = (
    "timestep", "integrator", "home", "armature", "joint_damping", "joint_friction",
    "friction_velocity", "command_cutoff_hz", "torque_limits", "torque_rate_limit",
    "wrench_noise_std", "wrench_bias", "wrench_cutoff_hz", "seed")


class CommandDelay:
    """Lockstep command delay: the command answering the state of step k acts from step
    k + d (+ a seeded uniform jitter of 0..jitter steps); until the first one acts, zero
    torque. Each step applies the newest command that is due."""

    def __init__(self, steps: int, jitter: int = 0, seed: int = 0):
        if steps < 0 or jitter < 0:
            raise InvalidParameter("command_delay_steps", (steps, jitter), ">= 0 steps")
        self.steps, self.jitter = steps, jitter
        self._rng = np.random.default_rng(seed + 7919)
        self._waiting: list[tuple[int, int, np.ndarray]] = []  # (due step, answered step, u)
        self._acting: tuple[int, np.ndarray | None] = (-1, None)

    def apply(self, step: int, command: np.ndarray) -> tuple[np.ndarray | None, int]:
        """The torque to apply at ``step`` given the command answering it; returns it (None
        = zero torque) and the step whose state it answers (-1: none yet)."""
        if self.steps == 0 and self.jitter == 0:
            return command, step
        delay = self.steps + (int(self._rng.integers(0, self.jitter + 1)) if self.jitter else 0)
        self._waiting.append((step + delay, step, command))
        due = [w for w in self._waiting if w[0] <= step]
        if due:
            newest = max(due, key=lambda w: w[1])
            if newest[1] > self._acting[0]:
                self._acting = (newest[1], newest[2])
            self._waiting = [w for w in self._waiting if w[0] > step]
        return self._acting[1], self._acting[0]


class FrankaSimNode(Node):
    """Publishes joint states, wrench estimates and ground truth; applies torque commands."""

    def __init__(self, **kwargs):
        super().__init__("franka_sim", **kwargs)
        plant = self.declare_parameter("plant", PLANT_PARAMETER.default,
                                       PLANT_PARAMETER.descriptor()).value
        PLANT_PARAMETER.validate(plant)
        preset = PLANTS[plant]
        # the plant sets these defaults; a given value overrides it
        rest = [p for p in PARAMETERS if p is not PLANT_PARAMETER]
        values = declare(self, rest, defaults=dict(
            armature=list(preset.armature), joint_damping=list(preset.joint_damping),
            joint_friction=list(preset.joint_friction),
            command_cutoff_hz=preset.command_cutoff_hz))
        if values["clock"] == "wall" and values["mode"] != "realtime":
            raise InvalidParameter("clock", "wall", "'sim' in lockstep (wall stamps need a "
                                                    "sim that keeps the wall clock's pace)")
        self.wall_clock = values["clock"] == "wall"
        # the node's clock is the system clock then: read without building a Time object
        self._system_clock = self.wall_clock and not self.get_parameter("use_sim_time").value
        if (values["command_delay_steps"] or values["command_delay_jitter_steps"]) and \
                values["mode"] != "lockstep":
            raise InvalidParameter("command_delay_steps", values["command_delay_steps"],
                                   "0 in realtime (the delay there is the stack's own)")
        realtime_only = set(values["state_faults"]) <= set(REALTIME_STATE_FAULTS)
        lockstep_only = not set(values["state_faults"]) & set(REALTIME_STATE_FAULTS)
        if values["state_faults"] and not (realtime_only if values["mode"] == "realtime"
                                           else lockstep_only):
            raise InvalidParameter("state_faults", list(values["state_faults"]),
                                   f"in realtime only {list(REALTIME_STATE_FAULTS)}, in "
                                   "lockstep the others")
        self.state_faults = StateFaults(values["state_faults"],
                                        values["state_fault_probability"], values["seed"])
        self._clock_offset_ns = 0
        self._previous_state = None  # (stamp, q, dq, tau) for the 'reorder' fault
        self._late = None  # (release step, stamp, q, dq, tau) of a state held back
        self.delay = CommandDelay(values["command_delay_steps"],
                                  values["command_delay_jitter_steps"], values["seed"])
        self.mode = values["mode"]
        self.sim = PandaSim(SimConfig(plant=plant, **{name: values[name]
                                                      for name in SIM_CONFIG_PARAMETERS}))
        scenario = values["scenario"]
        if scenario == "contact_loss":
            self.sim.add_disturbance(StringHold(release_time=values["release_time"]))
        elif scenario == "push":
            self.sim.add_disturbance(PushProfile(values["push_start"], values["push_duration"],
                                                 values["push_peak"]))
        elif scenario == "power_injection":
            self.sim.add_disturbance(PowerInjection(power=values["power"]))
        self.watchdog = CommandWatchdog(self.sim.dof, values["command_timeout"])
        self.order = JointOrder(PANDA_JOINTS)
        self._command_reader = JointStateReader()  # commands as CDR bytes (raw)
        self.step_index = 0
        self.stats = dict(steps=0, missed=0, refused=0, refused_wrench=0, stale_commands=0,
                          overruns=0, watchdog_violations=0, saturated=0, rate_limited=0,
                          fresh_commands=0, injected_duplicate=0, injected_reorder=0,
                          injected_jump=0, injected_late=0)
        self._pending = None  # lockstep: the command for the current step
        self._refused_current = False
        self._diag_due = 0.0
        # state stamp [ns] -> (step index, wall clock at publication [ns]), newest states
        self._published: dict[int, tuple[int, float]] = {}
        self._latencies = array("d")  # [s] state publication -> its command's arrival
        self._command_step = -1  # step index of the state the held command answers
        self._stamp_ns = 0  # stamp of the newest published state
        self._publish_ext_tau = True  # rechecked with the diagnostics: only when subscribed
        # every 1 kHz publication as CDR bytes (messages.py says why); an old state (a
        # fault's) has a writer of its own
        self._state_writer = SerializedJointStateWriter(self.sim.joint_names)
        self._old_state_writer = SerializedJointStateWriter(self.sim.joint_names)
        self._ext_tau_writer = SerializedJointStateWriter(self.sim.joint_names, ["effort"])
        self._truth_writer = SerializedLabelledArrayWriter(GROUND_TRUTH_FIELDS)
        self._wrench_writer = SerializedWrenchWriter(BASE_FRAME)

        self.clock_pub = None if self.wall_clock else self.create_publisher(Clock, CLOCK, 10)
        # Created when the start's wait ends (wait_for_peers): a sim still waiting for its
        # peers shows no joint-states publisher, so a stack already running on the domain
        # does not take it for a second robot.
        self.state_pub = None
        self.wrench_pub = self.create_publisher(WrenchStamped, EXTERNAL_WRENCH,
                                                CONTROL_QOS)
        self.ext_tau_pub = self.create_publisher(JointState, EXTERNAL_JOINT_TORQUES,
                                                 CONTROL_QOS)
        self.truth_pub = self.create_publisher(Float64MultiArray, GROUND_TRUTH,
                                               CONTROL_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        if self.mode == "lockstep":  # wake up for the command: time waits for it
            self._command_inbox = None
            self.create_subscription(JointState, TORQUE_COMMAND, self._on_command,
                                     CONTROL_INPUT_QOS, raw=True)
        else:  # taken at each tick: the robot applies the newest command at its own pace
            self._command_inbox = inbox_node(self, "commands")
            self._command_sub = self._command_inbox.create_subscription(
                JointState, TORQUE_COMMAND, lambda _: None, CONTROL_INPUT_QOS, raw=True)
        self.create_subscription(WrenchStamped, APPLIED_WRENCH, self._on_applied_wrench,
                                 10)

    def _value(self, name):
        return self.get_parameter(name).value

    def destroy_node(self):
        if self._command_inbox is not None:
            self._command_inbox.destroy_node()
        return super().destroy_node()

    # --- inputs ---------------------------------------------------------------------
    def _on_command(self, cdr: bytes, received_ns: int | None = None) -> None:
        """A torque command, a JointState's CDR bytes; ``received_ns``: when DDS received
        it [ns, wall clock]."""
        stamp = None  # unknown while the bytes are unread: then it answers no state
        try:
            msg = self._command_reader.read(cdr)
            stamp = msg.stamp_ns
            u = self.sim.check_command(self.order.field(msg, "effort"))
        except InvalidInput as err:
            self.stats["refused"] += 1
            self.get_logger().warning(f"refused torque command: {err}",
                                      throttle_duration_sec=1.0)
            if stamp is not None and stamp == self._stamp_ns:
                self._refused_current = True
            return
        answered = self._published.pop(stamp, None)
        if answered is not None:  # the first command answering one of our states
            received_ns = time.time_ns() if received_ns is None else received_ns
            self._latencies.append((received_ns - answered[1]) * 1e-9)
        if self.mode == "lockstep":
            if stamp == self._stamp_ns:
                self._pending = u
            else:
                self.stats["stale_commands"] += 1
        else:
            self.watchdog.accept(u, self.sim.time)
            self._command_step = answered[0] if answered is not None else -1

    def _on_applied_wrench(self, msg: WrenchStamped) -> None:
        f, t = msg.wrench.force, msg.wrench.torque
        try:
            self.sim.set_applied_wrench([f.x, f.y, f.z, t.x, t.y, t.z])
        except InvalidInput as err:
            self.stats["refused_wrench"] += 1
            self.get_logger().warning(f"refused applied wrench: {err}", throttle_duration_sec=1.0)

    # --- outputs --------------------------------------------------------------------
    def _now_ns(self) -> int:
        """The stamp of the state now: sim time, or (clock 'wall') this node's clock."""
        if self._system_clock:
            return time.time_ns()
        if self.wall_clock:
            return self.get_clock().now().nanoseconds
        return int(round(self.sim.time * 1e9)) + self._clock_offset_ns

    def publish_state(self) -> None:
        """The state first (the controller and the filter wait for it), then the rest."""
        sim = self.sim
        stamp_ns = self._stamp_ns = self._now_ns()
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=ns_to_stamp(stamp_ns)))
        if self._late is None or self.step_index >= self._late[0]:
            if self._late is not None:  # the held-back state, late, with its own stamp
                self.state_pub.publish(self._old_state_writer.fill(*self._late[1:]))
                self._late = None
            state = self._state_writer.fill(stamp_ns, sim.q, sim.dq, sim.applied_torque)
            if self.state_faults.kinds:
                self._publish_with_fault(state)
            else:
                self.state_pub.publish(state)
                self._published[stamp_ns] = (self.step_index, time.time_ns())
        if len(self._published) > 64:  # states nobody answered
            del self._published[next(iter(self._published))]
        self.wrench_pub.publish(self._wrench_writer.fill(stamp_ns, sim.wrench_estimate()))
        if self._publish_ext_tau:
            self.ext_tau_pub.publish(self._ext_tau_writer.fill(
                stamp_ns, sim.external_joint_torque_estimate()))
        self.truth_pub.publish(self._truth_writer.fill((stamp_ns * 1e-9, *sim.ground_truth())))

    def _publish_with_fault(self, state: bytes) -> None:
        """Publish this state (its CDR bytes) with a seeded fault, or none: held back ('late', sent
        LATE_STEPS later with its own stamp, no state meanwhile), sent twice, followed by
        the previous one, or a clock jump from the next step on."""
        kind = self.state_faults.draw()
        held = kind == "late"
        if held:
            sim = self.sim
            self._late = (self.step_index + LATE_STEPS, self._stamp_ns, sim.q.copy(),
                          sim.dq.copy(), sim.applied_torque.copy())
        else:
            self.state_pub.publish(state)
            self._published[self._stamp_ns] = (self.step_index, time.time_ns())
        if kind == "duplicate":
            self.state_pub.publish(state)
        elif kind == "reorder" and self._previous_state is not None:
            old = self._previous_state
            self.state_pub.publish(self._old_state_writer.fill(*old))
        elif kind == "jump":
            self._clock_offset_ns += CLOCK_JUMP_NS
        if kind and (kind != "reorder" or self._previous_state is not None):
            self.stats[f"injected_{kind}"] += 1
        self._previous_state = (self._stamp_ns, self.sim.q.copy(), self.sim.dq.copy(),
                                self.sim.applied_torque.copy())

    def publish_diagnostics(self, final: bool = False) -> None:
        """~10 Hz; the latency percentiles of the last 1000 commands (a cheap window for the
        1 kHz loop), and of the whole run in the ``final`` one."""
        if self.watchdog.violated:
            level, text = "ERROR", "communication constraints violation: no valid command " \
                                   f"for {self.watchdog.timeout * 1e3:.0f} ms, zero torque"
        elif self.stats["missed"] or self.stats["refused"]:
            level, text = "WARN", f"{self.stats['missed']} missed, {self.stats['refused']} " \
                                  "refused commands"
        else:
            level, text = "OK", f"{self.mode} at t = {self.sim.time:.3f} s"
        latency = np.frombuffer(self._latencies, dtype=np.float64)
        latency = (latency if final else latency[-1000:]) * 1e3
        values = dict(self.stats, sim_time=self.sim.time, mode=self.mode,
                      plant=self.sim.config.plant, clock="wall" if self.wall_clock else "sim",
                      kinetic_energy=self.sim.kinetic_energy(),
                      command_latency_ms_p50=float(np.percentile(latency, 50))
                      if len(latency) else float("nan"),
                      command_latency_ms_p99=float(np.percentile(latency, 99))
                      if len(latency) else float("nan"))
        self.diag_pub.publish(diagnostics("franka_sim: MuJoCo Panda (FCI)",
                                          ns_to_stamp(self._now_ns()), level, text, values))
        self._publish_ext_tau = self.ext_tau_pub.get_subscription_count() > 0

    # --- the loop -------------------------------------------------------------------
    def _step(self, command) -> None:
        info = self.sim.step(command)
        self.step_index += 1
        self.stats["steps"] = self.step_index
        self.stats["saturated"] += int(info.saturated)
        self.stats["rate_limited"] += int(info.rate_limited)
        self.stats["watchdog_violations"] = self.watchdog.violations

    def _missing_peers(self, wanted: int, nodes: set[str]) -> str:
        """What the start still waits for ('' when nothing)."""
        count = self.count_subscribers(JOINT_STATES)
        missing = nodes - {i.node_name for i in
                           self.get_subscriptions_info_by_topic(JOINT_STATES)} \
            if nodes else set()
        return ", ".join(([f"{count} of {wanted} joint_states subscribers"]
                          if count < wanted else [])
                         + [f"no joint_states subscription of {n}" for n in sorted(missing)])

    def wait_for_peers(self, executor) -> None:
        wanted = self._value("wait_for_subscribers")
        nodes = set(self._value("wait_for_nodes"))
        deadline = time.monotonic() + self._value("start_timeout")
        while (wanted or nodes) and (missing := self._missing_peers(wanted, nodes)):
            if time.monotonic() > deadline:
                self.get_logger().warning(
                    f"start: {missing} after start_timeout; starting anyway")
                break
            executor.spin_once(timeout_sec=0.05)
        if self.state_pub is None:
            self.state_pub = self.create_publisher(JointState, JOINT_STATES, CONTROL_QOS)
        if wanted or nodes:  # let the other side finish matching our publishers too
            settle = time.monotonic() + 0.5
            while time.monotonic() < settle:
                executor.spin_once(timeout_sec=0.05)

    def _wait_for_tick(self, executor, tick: float, shared_executor: bool) -> float:
        """Realtime: wait until ``tick`` (perf_counter [s]); returns the time left then [s]
        (negative: late). Alone in its process the sim sleeps and takes the commands at the
        tick (no wake-up per command; its other callbacks, rare, run every 10 ticks);
        composed, it spins the executor meanwhile, for the other nodes."""
        if shared_executor:  # at least one callback a tick, even when late
            executor.spin_once(timeout_sec=0.0)
            while (remaining := tick - time.perf_counter()) > 0:
                executor.spin_once(timeout_sec=remaining)
            return remaining
        if self.step_index % 10 == 0:
            executor.spin_once(timeout_sec=0.0)
        remaining = tick - time.perf_counter()
        if remaining > 0:
            time.sleep(remaining)
        return remaining

    def run(self, executor, stop=lambda: False) -> None:
        """Step until ``duration`` (sim time), shutdown or ``stop()`` (composed runs)."""
        duration = self._value("duration")
        dt = self.sim.config.timestep
        lockstep_timeout = self._value("lockstep_timeout")
        shared_executor = len(executor.get_nodes()) > 1  # composed with other nodes
        self.wait_for_peers(executor)
        next_tick = time.perf_counter()
        while rclpy.ok(context=self.context) and not stop() and (
                duration <= 0 or self.sim.time < duration - 0.5 * dt):
            self._pending, self._refused_current = None, False
            self.publish_state()
            if self.mode == "lockstep":
                deadline = time.perf_counter() + lockstep_timeout
                while self._pending is None and not self._refused_current:
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    executor.spin_once(timeout_sec=min(remaining, 0.05))
                command = self._pending
                if command is None:
                    self.stats["missed"] += 1
                    self.watchdog.command_for(self.sim.time)  # keeps the violation count
                else:
                    self.watchdog.accept(command, self.sim.time)
                    self.watchdog.command_for(self.sim.time)
                    command, answered = self.delay.apply(self.step_index, command)
                    if answered >= self.step_index - 1:
                        self.stats["fresh_commands"] += 1
            else:
                next_tick += dt
                remaining = self._wait_for_tick(executor, next_tick, shared_executor)
                if -remaining > 0.005:  # more than 5 ms behind: count it, do not catch up
                    self.stats["overruns"] += 1
                    next_tick = time.perf_counter()
                for msg, info in take_all(self._command_sub):
                    self._on_command(msg, info["received_timestamp"])
                command = self.watchdog.command_for(self.sim.time)
                # fresh: it answers the newest state or the one before
                if command is not None and self._command_step >= self.step_index - 1:
                    self.stats["fresh_commands"] += 1
            self._step(command)
            if time.monotonic() >= self._diag_due:
                self._diag_due = time.monotonic() + 0.1
                self.publish_diagnostics()
        self.publish_state()  # the final state, so recorders see t = duration
        self.publish_diagnostics(final=True)


def _run_sim(node: "FrankaSimNode", executor) -> None:
    try:
        node.run(executor)
        # give the last messages a moment to leave before the process goes
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        print(f"franka_sim: done, {node.stats}", flush=True)
    finally:
        node.sim.close()


def main(args=None) -> int:
    if print_help_if_asked(args, "franka_sim", "franka_sim", __doc__, "sim.yaml"):
        return 0
    return run_node(FrankaSimNode, "franka_sim", args, run=_run_sim)

if __name__ == "__main__":
    sys.exit(main())
