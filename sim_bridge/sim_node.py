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
from geometry_msgs.msg import PointStamped, WrenchStamped
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from visualization_msgs.msg import Marker

from kecbf_ros.contract import (
    APPLIED_WRENCH,
    CLOCK,
    COLLISION_BODY,
    DIAGNOSTICS,
    EXTERNAL_JOINT_TORQUES,
    EXTERNAL_WRENCH,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    HUMAN_POINT,
    JOINT_STATES,
    ROBOT_DESCRIPTION,
    ROBOT_FAULT_EXIT,
    TORQUE_COMMAND,
)
from kecbf_ros.errors import InvalidInput, InvalidParameter
from kecbf_ros.ros.cdr import (
    JointStateReader,
    RowBatch,
    SerializedJointStateWriter,
    SerializedLabelledArrayWriter,
    SerializedWrenchWriter,
)
from kecbf_ros.ros.diagnostics import diagnostics
from kecbf_ros.ros.inbox import inbox_node, take_all
from kecbf_ros.ros.joint_order import JointOrder
from kecbf_ros.ros.messages import body_marker, ns_to_stamp, point_stamped
from kecbf_ros.ros.parameters import declare, ros_descriptor
from kecbf_ros.ros.qos import CONTROL_INPUT_QOS, CONTROL_QOS, LATCHED_QOS
from kecbf_ros.ros.spinning import print_help_if_asked, run_node

from . import compiled
from .collision import BODY_DRAW_PERIOD_STEPS
from .faults import CLOCK_JUMP_NS, LATE_STEPS, REALTIME_STATE_FAULTS, StateFaults
from .parameters import PARAMETERS, PLANT_PARAMETER, preset_defaults
from .robot import OneCommander, build_robot


class FrankaSimNode(Node):
    """Publishes joint states, wrench estimates and ground truth; applies torque commands."""

    def __init__(self, **kwargs):
        super().__init__("franka_sim", **kwargs)
        plant = self.declare_parameter("plant", PLANT_PARAMETER.default,
                                       ros_descriptor(PLANT_PARAMETER)).value
        PLANT_PARAMETER.validate(plant)
        # the plant sets these defaults; a given value overrides it
        rest = [p for p in PARAMETERS if p is not PLANT_PARAMETER]
        values = dict(declare(self, rest, defaults=preset_defaults(plant)), plant=plant)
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
        self.mode = values["mode"]
        self.robot = build_robot(values)
        self.sim, self.watchdog, self.stats = self.robot.sim, self.robot.watchdog, \
            self.robot.stats
        self.commanders = OneCommander()
        self._commanded = False  # a valid command came: the control session runs
        self._nameless: dict[bytes, float] = {}  # endpoints not yet named: when first seen
        self.order = JointOrder(self.sim.joint_names)
        self._command_reader = JointStateReader()  # commands as CDR bytes (raw)
        self._pending = None  # lockstep: the command for the current step
        self._refused_current = False
        self._diag_due = 0.0
        # state stamp [ns] -> (step index, wall clock at publication [ns]), newest states
        self._published: dict[int, tuple[int, float]] = {}
        self._latencies = array("d")  # [s] state publication -> its command's arrival
        self._stamp_ns = 0  # stamp of the newest published state
        self._publish_ext_tau = True  # rechecked with the diagnostics: only when subscribed
        # every 1 kHz publication as CDR bytes (cdr.py says why); an old state (a
        # fault's) has a writer of its own
        self._state_writer = SerializedJointStateWriter(self.sim.joint_names)
        self._old_state_writer = SerializedJointStateWriter(self.sim.joint_names)
        self._ext_tau_writer = SerializedJointStateWriter(self.sim.joint_names, ["effort"])
        self._truth_writer = SerializedLabelledArrayWriter(GROUND_TRUTH_FIELDS)
        self._wrench_writer = SerializedWrenchWriter(values["base_frame"])
        if compiled.loops is None:  # the same numbers (to rounding), about twice the step
            self.get_logger().warning(
                "the sim's compiled arithmetic (sim_bridge/_fci_loops.c) is not built: its "
                "numpy reference runs (make setup builds it; it needs a C compiler)")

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
        # only logged: with several rows a message, fewer messages a step
        self._truth = RowBatch(self._truth_writer, lambda cdr: self.truth_pub.publish(cdr),
                               self._value("ground_truth_rows_per_message"))
        self.diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, 10)
        # the collision scenario's body: the point of it the arm is nearest, for the
        # filter's contact row (its contact_frames' motion toward the person)
        self._base_frame = values["base_frame"]
        self.human_point_pub = self.body_pub = None
        if self.sim.body is not None:
            self.human_point_pub = self.create_publisher(PointStamped, HUMAN_POINT,
                                                         CONTROL_QOS)
            self.body_pub = self.create_publisher(Marker, COLLISION_BODY, 10)
        # the robot it simulates, as robot_state_publisher offers it: viewers and recorders
        # draw the arm from it
        self.description_pub = self.create_publisher(String, ROBOT_DESCRIPTION, LATCHED_QOS)
        self.description_pub.publish(String(data=self.sim.urdf_path.read_text()))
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
        self._commanded = True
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
            self.robot.hold(u, answered[0] if answered is not None else -1)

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
        """The state first (the controller and the filter wait for it), then the rest; the
        person's point of a collision body before it (the filter's contact row takes it for
        that state)."""
        sim = self.sim
        stamp_ns = self._stamp_ns = self._now_ns()
        if self.clock_pub is not None:
            self.clock_pub.publish(Clock(clock=ns_to_stamp(stamp_ns)))
        if self.human_point_pub is not None:  # before the state: the filter's input for it
            self.human_point_pub.publish(point_stamped(stamp_ns, self._base_frame,
                                                       sim.body.nearest_point(sim)))
            if self.step_index % BODY_DRAW_PERIOD_STEPS == 0:
                self.body_pub.publish(body_marker(sim.body, stamp_ns, self._base_frame))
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
        self._truth.add(self.robot.ground_truth(stamp_ns))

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
        level, text, values = self.robot.diagnostic(
            self.mode, "wall" if self.wall_clock else "sim",
            np.frombuffer(self._latencies, dtype=np.float64), self.commanders.fault, final)
        self.diag_pub.publish(diagnostics("franka_sim: MuJoCo Panda (FCI)",
                                          ns_to_stamp(self._now_ns()), level, text, values))
        self._publish_ext_tau = self.ext_tau_pub.get_subscription_count() > 0

    def command_publishers(self) -> set[str]:
        """The nodes publishing franka/torque_command now (fully qualified names). A new
        endpoint's node name comes with its participant's discovery, a little after the
        endpoint: one still nameless counts once it has been seen for half a second."""
        names, now = set(), time.monotonic()
        for info in self.get_publishers_info_by_topic(TORQUE_COMMAND):
            name = f"{info.node_namespace.rstrip('/')}/{info.node_name}"
            if "_UNKNOWN_" not in name:
                names.add(name)
            elif now - self._nameless.setdefault(bytes(info.endpoint_gid), now) > 0.5:
                names.add(f"(an unnamed publisher) {name}")
        return names

    def _say_the_fault(self) -> None:
        """The robot fault in the log: before any command was applied, the control session
        is refused; after, it is stopped (zero torque from here on)."""
        what = "control stopped (zero torque)" if self._commanded else \
            "refusing to start the control session"
        self.get_logger().error(f"{self.commanders.fault}: the robot takes commands from one "
                                f"publisher; {what}")

    # --- the loop -------------------------------------------------------------------
    @property
    def step_index(self) -> int:
        """The steps taken so far (the newest state's index)."""
        return self.robot.step_index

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
        if self.commanders.start(self.command_publishers()):
            self._say_the_fault()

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
        """Step until ``duration`` (sim time), shutdown, ``stop()`` (composed runs) or a
        robot fault (a second commander: the session ends, zero torque)."""
        duration = self._value("duration")
        dt = self.sim.config.timestep
        lockstep_timeout = self._value("lockstep_timeout")
        shared_executor = len(executor.get_nodes()) > 1  # composed with other nodes
        self.wait_for_peers(executor)
        next_tick = time.perf_counter()
        while rclpy.ok(context=self.context) and not stop() and not self.commanders.fault \
                and (duration <= 0 or self.sim.time < duration - 0.5 * dt):
            self._pending, self._refused_current = None, False
            self.publish_state()
            if self.mode == "lockstep":
                deadline = time.perf_counter() + lockstep_timeout
                while self._pending is None and not self._refused_current:
                    remaining = deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    executor.spin_once(timeout_sec=min(remaining, 0.05))
                self.robot.lockstep(self._pending)
            else:
                next_tick += dt
                remaining = self._wait_for_tick(executor, next_tick, shared_executor)
                if -remaining > 0.005:  # more than 5 ms behind: count it, do not catch up
                    self.stats["overruns"] += 1
                    next_tick = time.perf_counter()
                for msg, info in take_all(self._command_sub):
                    self._on_command(msg, info["received_timestamp"])
                self.robot.realtime()
            if time.monotonic() >= self._diag_due:
                self._diag_due = time.monotonic() + 0.1
                if self.commanders.observe(self.command_publishers()):
                    self._say_the_fault()
                self.publish_diagnostics()
        self.publish_state()  # the final state, so recorders see t = duration
        self._truth.flush()
        self.publish_diagnostics(final=True)


def _run_sim(node: "FrankaSimNode", executor) -> int:
    try:
        node.run(executor)
        # give the last messages a moment to leave before the process goes
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        if node.commanders.fault:
            print(f"franka_sim: robot fault: {node.commanders.fault}", flush=True)
            return ROBOT_FAULT_EXIT
        print(f"franka_sim: done, {node.stats}", flush=True)
        return 0
    finally:
        node.sim.close()


def main(args=None) -> int:
    if print_help_if_asked(args, "franka_sim", "franka_sim", __doc__, "sim.yaml"):
        return 0
    return run_node(FrankaSimNode, "franka_sim", args, run=_run_sim)

if __name__ == "__main__":
    sys.exit(main())
