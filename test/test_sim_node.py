"""The franka_sim node over DDS: watchdog, refused commands, missed lockstep steps."""

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from kecbf_ros.contract import PANDA_JOINTS
from kecbf_ros.ros.messages import joint_state
from kecbf_ros.ros.qos import CONTROL_QOS
from kecbf_ros.ros.spinning import make_executor
from sim_bridge.sim_node import FrankaSimNode


def make_sim(context, **params):
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    return FrankaSimNode(context=context, parameter_overrides=overrides)


def test_watchdog_over_ros_fires_and_recovers_in_realtime(ros_context):
    sim = make_sim(ros_context, mode="realtime", duration=0.9, wait_for_subscribers=1)
    peer = Node("commander", context=ros_context)
    pub = peer.create_publisher(JointState, "franka/torque_command", CONTROL_QOS)
    levels = []
    peer.create_subscription(
        DiagnosticArray, "/diagnostics",
        lambda m: levels.extend((time.monotonic(), s.level, s.message) for s in m.status
                                if s.name.startswith("franka_sim")), 10)
    start = [None]

    def on_state(_):
        if start[0] is None:  # the sim's loop has begun
            start[0] = time.monotonic()

    peer.create_subscription(JointState, "franka/joint_states", on_state, CONTROL_QOS)

    sent = [0]

    def command():
        if start[0] is None:
            return
        t = time.monotonic() - start[0]
        if t < 0.2 or t > 0.5:  # a gap of 0.3 s: far past the 20 ms timeout
            sent[0] += 1
            u = [np.nan] * 7 if sent[0] % 10 == 0 else [0.0] * 7  # every 10th is bad
            pub.publish(joint_state(PANDA_JOINTS, sim.get_clock().now().to_msg(), effort=u))

    peer.create_timer(0.002, command, clock=Clock(clock_type=ClockType.STEADY_TIME))
    executor = make_executor(ros_context)
    executor.add_node(sim)
    executor.add_node(peer)
    sim.run(executor)
    assert sim.stats["refused"] >= 1
    assert sim.watchdog.violations >= 1
    messages = [m for _, level, m in levels if level == DiagnosticStatus.ERROR]
    assert any("communication constraints violation" in m for m in messages)
    assert levels[-1][1] != DiagnosticStatus.ERROR  # recovered once commands returned
    executor.shutdown()
    sim.destroy_node()
    peer.destroy_node()


def test_lockstep_without_commands_counts_missed_steps(ros_context):
    sim = make_sim(ros_context, mode="lockstep", duration=0.03, lockstep_timeout=0.01)
    executor = make_executor(ros_context)
    executor.add_node(sim)
    sim.run(executor)  # 30 waits of 10 ms, each ended by its timeout: counted
    assert sim.stats["missed"] == 30 and sim.stats["steps"] == 30
    assert sim.watchdog.violated is False  # never had a command: waiting, not violated
    executor.shutdown()
    sim.destroy_node()


def test_without_its_compiled_arithmetic_the_sim_says_so_and_steps_alike(ros_context,
                                                                         monkeypatch, capfd):
    """Where _fci_loops.c is not built, the node warns once at start and runs the numpy
    reference: the same states, to the bit."""
    from sim_bridge import compiled

    def states(steps: int) -> list:
        sim = make_sim(ros_context, mode="lockstep")
        try:
            out = []
            for k in range(steps):
                sim.robot.lockstep(np.full(7, 2.0 * np.sin(0.01 * k)))
                out.append(np.concatenate([sim.sim.q, sim.sim.dq, sim.sim.applied_torque]))
            return out
        finally:
            sim.destroy_node()

    fast = states(200)
    assert "compiled arithmetic" not in capfd.readouterr().err
    monkeypatch.setattr(compiled, "loops", None)
    reference = states(200)
    assert "sim's compiled arithmetic (sim_bridge/_fci_loops.c) is not built" in \
        capfd.readouterr().err
    assert all(a.tobytes() == b.tobytes() for a, b in zip(fast, reference, strict=True))


def test_the_sim_waits_for_the_named_nodes_subscriptions(ros_context):
    """`wait_for_nodes`: another node's joint-state subscription does not start the sim;
    the named node's does (the bringup's gate: its recorder subscribes last)."""
    sim = make_sim(ros_context, mode="lockstep", duration=0.01, wait_for_subscribers=1,
                   wait_for_nodes=["gatekeeper"], start_timeout=30.0, lockstep_timeout=0.01)
    other = Node("bystander", context=ros_context)
    other.create_subscription(JointState, "franka/joint_states", lambda _: None, CONTROL_QOS)
    executor = make_executor(ros_context)
    executor.add_node(sim)
    executor.add_node(other)
    deadline = time.monotonic() + 5.0
    while sim.count_subscribers("franka/joint_states") < 1 and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    assert "no joint_states subscription of gatekeeper" in sim._missing_peers(1, {"gatekeeper"})
    gate = Node("gatekeeper", context=ros_context)
    gate.create_subscription(JointState, "franka/joint_states", lambda _: None, CONTROL_QOS)
    executor.add_node(gate)
    start = time.monotonic()
    sim.wait_for_peers(executor)
    # its subscription ended the wait, not start_timeout: 30 s, ten times the slowest
    # discovery seen here (about 0.1 s idle, under 1 s with two busy loops beside it)
    assert time.monotonic() - start < 20.0
    assert sim._missing_peers(1, {"gatekeeper"}) == ""
    executor.shutdown()
    for node in (sim, other, gate):
        node.destroy_node()
