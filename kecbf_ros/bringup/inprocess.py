"""``kecbf run --transport inprocess``: the sim, the controller and the filter stepped in
this process in lockstep, without DDS. The objects are the ones the nodes run
(``SimulatedRobot``, ``ImpedanceLoop``, ``FilterCycle``, built from the same parameter
values the nodes start with) and the messages the same CDR bytes (the nodes' writers);
only the transport is gone. Each step goes as the lockstep stack's: the state (and the
wrench estimate, the ground truth), the controller's nominal for it, the filter's command
for that pair, the step; the bag gets the topics a DDS run records, log times = stamps.
For the same scenario the joint states are bit-identical to ``--mode lockstep`` over DDS
(test_inprocess.py)."""

import time
from pathlib import Path

import numpy as np

from kecbf_ros.bringup.options import RunError, RunOptions, inprocess_refusal
from kecbf_ros.contract import (
    COLLISION_BODY,
    DIAGNOSTICS,
    EXTERNAL_WRENCH,
    GROUND_TRUTH,
    GROUND_TRUTH_FIELDS,
    HUMAN_POINT,
    JOINT_STATES,
    NOMINAL_TORQUE,
    PARAMETER_EVENTS,
    RECORDED_TOPICS,
    STATUS,
    STATUS_FIELDS,
    TORQUE_COMMAND,
)
from kecbf_ros.ros.cdr import clock_stamp_ns
from sim_bridge.collision import BODY_DRAW_PERIOD_STEPS

DIAGNOSTICS_PERIOD_STEPS = 100  # 10 Hz of sim time, as the nodes' 0.1 s timers
NODE_NAMES = {"franka_sim": "franka_sim", "impedance_controller": "impedance_controller",
              "safety_filter": "kecbf_filter"}


class Stack:
    """The three objects of a run and their CDR writers."""

    def __init__(self, values: dict, loop=None):
        """``values``: every node's parameters (wiring.node_values); ``loop``: the
        controller's loop (ImpedanceLoop's interface), else the one its values make."""
        from kecbf_ros.core.impedance import controller_loop
        from kecbf_ros.core.robot_model import ArmModel
        from kecbf_ros.ros.cdr import (
            SerializedJointStateWriter,
            SerializedLabelledArrayWriter,
            SerializedWrenchWriter,
        )
        from kecbf_ros.ros.filter_cycle import DelayReport, FilterCycle
        from sim_bridge.robot import build_robot

        sim_values = values["franka_sim"]
        if sim_values["state_faults"]:
            raise RunError("sim.state_faults are faults of the publication (duplicated, "
                           "reordered, late states): run them over DDS")
        self.robot = build_robot(sim_values)
        self.sim = self.robot.sim
        self.now_ns = 0
        controller = values["impedance_controller"]
        self.loop = loop or controller_loop(
            controller, ArmModel(controller["urdf_path"], tuple(controller["joint_names"]),
                                 ee_frame=controller["ee_frame"]))
        self.cycle = self.delay_report = None
        if "safety_filter" in values:
            f = values["safety_filter"]
            model = ArmModel(f["urdf_path"], tuple(f["joint_names"]), ee_frame=f["ee_frame"],
                             armature=f["armature"])
            self.cycle = FilterCycle(model, f, lambda: self.now_ns)
            self.aware_source = self.cycle.inputs.external_source \
                if self.cycle.filter.params.interaction_aware else None
            if self.cycle.delay_estimator is not None:
                self.delay_report = DelayReport(self.cycle.delay_estimator)
            self.command_writer = SerializedJointStateWriter(tuple(f["joint_names"]),
                                                             ["effort"])
        self.state_writer = SerializedJointStateWriter(self.sim.joint_names)
        self.nominal_writer = SerializedJointStateWriter(tuple(controller["joint_names"]),
                                                         ["effort"])
        self.truth_writer = SerializedLabelledArrayWriter(GROUND_TRUTH_FIELDS)
        self.status_writer = SerializedLabelledArrayWriter(STATUS_FIELDS)
        self.wrench_writer = SerializedWrenchWriter(sim_values["base_frame"])
        self.base_frame = sim_values["base_frame"]

    def human_point_cdr(self, stamp_ns: int, point: np.ndarray) -> bytes:
        """kecbf/human_point's CDR bytes, as the sim node publishes it."""
        from rclpy.serialization import serialize_message

        from kecbf_ros.ros.messages import point_stamped

        return serialize_message(point_stamped(stamp_ns, self.base_frame, point))

    def body_marker_cdr(self, stamp_ns: int) -> bytes:
        """sim/collision_body's CDR bytes, as the sim node publishes it."""
        from rclpy.serialization import serialize_message

        from kecbf_ros.ros.messages import body_marker

        return serialize_message(body_marker(self.sim.body, stamp_ns, self.base_frame))


def step_messages(stack: Stack, out: list) -> tuple[np.ndarray | None, tuple | None]:
    """One state through the controller and the filter: the messages of this step into
    ``out`` as (topic, CDR), and the command [Nm] answering the state (None: none) with its
    kecbf/status row (None without the filter)."""
    sim = stack.sim
    stamp = stack.now_ns = int(round(sim.time * 1e9))
    q, dq, applied = sim.q, sim.dq, sim.applied_torque
    out.append((JOINT_STATES, stack.state_writer.fill(stamp, q, dq, applied)))
    wrench = sim.wrench_estimate()
    out.append((EXTERNAL_WRENCH, stack.wrench_writer.fill(stamp, wrench)))
    out.append((GROUND_TRUTH, stack.truth_writer.fill(stack.robot.ground_truth(stamp))))
    if sim.body is not None:  # the collision scenario's person, as the sim node sends it
        point = sim.body.nearest_point(sim)
        out.append((HUMAN_POINT, stack.human_point_cdr(stamp, point)))
        if stack.robot.step_index % BODY_DRAW_PERIOD_STEPS == 0:
            out.append((COLLISION_BODY, stack.body_marker_cdr(stamp)))
        if stack.cycle is not None:
            stack.cycle.inputs.on_human_point(stamp, point)
    nominal = stack.loop.answer(stamp * 1e-9, q, dq)
    if stack.cycle is None:  # the controller commands the robot itself
        if nominal is None:
            return None, None
        out.append((TORQUE_COMMAND, stack.nominal_writer.fill(stamp, nominal)))
        return nominal, None
    cycle, commands = stack.cycle, []
    effort = applied if cycle.delay_estimator is not None else None
    commands += cycle.on_state(stamp, q, dq, effort)
    if stack.aware_source == "wrench":
        commands += cycle.on_external("wrench", stamp, wrench)
    elif stack.aware_source == "joint_torques":  # published, not recorded, by the sim
        commands += cycle.on_external("joint_torques", stamp,
                                      sim.external_joint_torque_estimate())
    if nominal is not None:
        out.append((NOMINAL_TORQUE, stack.nominal_writer.fill(stamp, nominal)))
        commands += cycle.on_nominal(stamp, nominal)
    answer = status = None
    for command in commands:
        out.append((TORQUE_COMMAND, stack.command_writer.fill(command.stamp_ns,
                                                              command.torque)))
        out.append((STATUS, stack.status_writer.fill(command.status)))
        if command.stamp_ns == stamp:  # the sim takes the one answering its state
            answer, status = command.torque, command.status
    return answer, status


def _diagnostics(stack: Stack, latencies: list, final: bool = False) -> list[bytes]:
    """Each node's /diagnostics message now, as CDR."""
    from kecbf_ros.bags.bagfile import serialize
    from kecbf_ros.ros.diagnostics import diagnostics
    from kecbf_ros.ros.messages import ns_to_stamp

    stamp = ns_to_stamp(stack.now_ns)
    level, text, values = stack.robot.diagnostic("lockstep", "sim",
                                                 np.array(latencies), None, final)
    out = [diagnostics("franka_sim: MuJoCo Panda (FCI)", stamp, level, text, values)]
    out.append(diagnostics("impedance_controller: Cartesian impedance", stamp,
                           *stack.loop.diagnostic()))
    if stack.cycle is not None:
        values = dict(stack.cycle.diagnostic_values(), state_publishers=1,
                      nominal_publishers=1)
        if stack.delay_report is not None:
            values.update(stack.delay_report.values())
        out.append(diagnostics("kecbf_filter: kinetic-energy safety filter", stamp,
                               *stack.cycle.fault, values))
    return [serialize(m) for m in out]


def _parameter_events(values: dict) -> list[bytes]:
    """The parameters each node starts with, as the /parameter_events rclpy sends when a
    node declares them (one event a node here)."""
    from rcl_interfaces.msg import ParameterEvent
    from rclpy.parameter import Parameter

    from kecbf_ros.bags.bagfile import serialize

    events = []
    for executable, params in values.items():
        new = []
        for name, v in params.items():
            try:
                new.append(Parameter(name, value=list(v) if isinstance(v, tuple) else v)
                           .to_parameter_msg())
            except (TypeError, ValueError):  # an empty or mixed list: no ROS type of its own
                continue
        events.append(serialize(ParameterEvent(node=f"/{NODE_NAMES[executable]}",
                                               new_parameters=new)))
    return events


class InProcessBag:
    """The bag of an in-process run, as a DDS run records it: the topics, /robot_description
    and /tf (RobotViewWriter), the nodes' parameters, each step's messages with the nodes'
    /diagnostics every DIAGNOSTICS_PERIOD_STEPS, and the run's metadata at ``finish``."""

    def __init__(self, path: Path, stack: Stack, values: dict):
        from kecbf_ros.bags.bagfile import BagWriter
        from kecbf_ros.bags.robot_view import RobotViewWriter
        from kecbf_ros.ros.cdr import JointStateReader

        self.stack, self.states = stack, JointStateReader()
        self.writer = BagWriter(path)
        for topic, type_name in RECORDED_TOPICS.items():
            self.writer.add_topic(topic, type_name)
        self.view = RobotViewWriter(self.writer, Path(stack.sim.urdf_path).read_text())
        for event in _parameter_events(values):
            self.writer.write(PARAMETER_EVENTS, event, 0)

    def write(self, out: list, latencies: list, final: bool = False) -> None:
        """One step's messages (step_messages' ``out``), and the diagnostics when due;
        ``latencies`` [s]: each command's computation so far (the sim's diagnostics)."""
        stack = self.stack
        if final or stack.robot.step_index % DIAGNOSTICS_PERIOD_STEPS == 0:
            out += [(DIAGNOSTICS, m) for m in _diagnostics(stack, latencies, final)]
        sent_ns = time.time_ns()  # publish time: the wall clock, as DDS stamps it
        for topic, data in out:
            self.writer.write(topic, data, stack.now_ns, sent_ns)
            # a state is read only when it gets a /tf (one in ten), as the recorder does
            if topic == JOINT_STATES and self.view.due(clock_stamp_ns(data)):
                state = self.states.read(data)
                self.view.on_joint_state(state.stamp_ns, state.name, state.position,
                                         stack.now_ns)

    def finish(self, run: dict, filter_parameters: dict | None) -> None:
        """The run's metadata (``kecbf_run``; ``kecbf_filter``: the filter's parameters,
        None without the filter), and the bag closed."""
        self.writer.add_metadata("kecbf_run", run)
        if filter_parameters is not None:
            self.writer.add_metadata("kecbf_filter", filter_parameters)
        self.writer.add_metadata("kecbf_recorder", {"lost_messages": {}, "robot_description":
                                                    "given", "tf_messages": self.view.count})
        self.writer.close()


def run_inprocess(opts: RunOptions, bag_path: Path, args: dict) -> tuple:
    """The run in this process: (wall time [s], messages lost (0), faults applied ([]))."""
    from dataclasses import asdict

    from kecbf_ros.bringup.wiring import filter_parameters, node_values
    from kecbf_ros.errors import KecbfError

    reason = inprocess_refusal(opts)
    if reason:
        raise RunError(reason)
    try:
        values = node_values(opts)
        stack = Stack(values)
    except KecbfError as err:
        raise RunError(str(err)) from None
    opts.say(f"kecbf run: {opts.scenario} ({opts.description}); filter {opts.filter}, "
             f"gamma {opts.gamma:g} 1/s, K_max {opts.limit:g} J, {opts.length:g} s sim, "
             "lockstep, in process")
    wall_start = time.monotonic()
    dt, latencies = stack.sim.config.timestep, []
    bag = InProcessBag(bag_path, stack, values)
    next_report = time.monotonic() + 2.0
    pending, applied = sorted(opts.scheduled, key=lambda f: f.at), []
    try:
        while True:
            while pending and stack.cycle is not None and \
                    stack.sim.time >= pending[0].at - 0.5 * dt:  # the filter's stop service
                fault = pending.pop(0)
                stack.now_ns = int(round(stack.sim.time * 1e9))
                stack.cycle.request_stop(fault.kind == "stop")
                applied.append({**asdict(fault), "applied_at_s": stack.sim.time})
                opts.say(f"  fault: {fault.describe()} (applied at {stack.sim.time:.3f} s sim)")
            out, start = [], time.perf_counter()
            final = not stack.sim.time < opts.length - 0.5 * dt
            command, _ = step_messages(stack, out)
            if command is not None:
                latencies.append(time.perf_counter() - start)
            bag.write(out, latencies, final)
            if final:  # the last state is published, not stepped (as the sim node does)
                break
            stack.robot.lockstep(command)
            if opts.progress and time.monotonic() > next_report:
                next_report = time.monotonic() + 2.0
                opts.say(f"  ... t = {stack.sim.time:5.2f} / {opts.length:g} s sim")
        bag.finish({**{k: v for k, v in asdict(opts).items() if v is not None},
                    "k_max": opts.limit, "duration": opts.length, "node_arguments": args},
                   filter_parameters(opts) if opts.filter != "none" else None)
    finally:  # a run that raises still leaves a readable bag
        bag.writer.close()
    stack.sim.close()
    return time.monotonic() - wall_start, 0, applied
