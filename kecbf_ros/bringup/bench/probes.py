"""Probes of the loop over DDS: a filter process against a bare relay on the same states,
and the relay floor (the stack's loop with no work in it), timed by this process."""

import os
import subprocess
import sys
import time

import numpy as np

from kecbf_ros.bringup.processes import stop_processes
from kecbf_ros.contract import (
    JOINT_STATES,
    NOMINAL_TORQUE,
    PANDA_HOME,
    PANDA_JOINTS,
    TORQUE_COMMAND,
)
from kecbf_ros.environment import set_defaults


def _percentile_ms(latencies_ms: np.ndarray, q: float) -> float | None:
    """The ``q``-th percentile of latencies [ms], to the microsecond; None without any."""
    return round(float(np.percentile(latencies_ms, q)), 3) if len(latencies_ms) else None


def _spin_for(executor, seconds: float) -> None:
    """Spin ``executor`` for ``seconds`` [s] of wall time."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


def _spin_until(executor, tick: float) -> None:
    """Spin ``executor`` until ``time.perf_counter()`` reaches ``tick`` [s]."""
    while (left := tick - time.perf_counter()) > 0:
        executor.spin_once(timeout_sec=left)


def _start_probe(argvs, node_name: str, namespace: str = ""):
    """A probe's start: its peer processes (``argvs``, on loopback by default, output
    dropped), a context of its own and its node on an executor: (processes, context,
    node, executor)."""
    import rclpy
    from rclpy.node import Node

    from kecbf_ros.ros.spinning import init, make_executor

    env = dict(os.environ)
    set_defaults(env)  # also when called from Python, not kecbf
    procs = [subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for argv in argvs]
    context = rclpy.Context()
    init(context=context)
    node = Node(node_name, namespace=namespace, context=context)
    executor = make_executor(context)
    executor.add_node(node)
    return procs, context, node, executor


def _stop_probe(executor, node, context, procs) -> None:
    """A probe's end: its node and context shut down, its peer processes stopped (killed if
    one is still there after a few seconds)."""
    from kecbf_ros.ros.spinning import shut_down

    shut_down(executor, [node], context)
    stop_processes(procs)


# The reference of filter_vs_relay: a relay written as a user would, with none of this
# project's code (rclpy's own executor, messages and QoS written out): the filter node's
# cost beyond DDS is measured against rclpy alone, not against the project's machinery.
PLAIN_RELAY = """
import sys, rclpy
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
rclpy.init()
node = Node('plain_relay', namespace=sys.argv[1])
out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     history=HistoryPolicy.KEEP_LAST)
in_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                    history=HistoryPolicy.KEEP_LAST)
pub = node.create_publisher(JointState, 'franka/torque_command', out_qos)
def relay(m):
    out = JointState()
    out.header.stamp = m.header.stamp
    out.name = m.name
    out.effort = m.effort
    pub.publish(out)
node.create_subscription(JointState, 'franka/joint_states', lambda m: None, in_qos)
node.create_subscription(JointState, 'kecbf/nominal_torque', relay, in_qos)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
    pass
"""


def relay_main() -> None:
    """``python -m kecbf_ros.bringup.bench relay``: the bare relay of ``filter_vs_relay``; it
    subscribes like the filter (joint states and nominal) and copies nominal to command."""
    relay_process("filter", "bare_relay")


def filter_vs_relay(steps: int) -> dict:
    """State -> command latency [ms] of a safety_filter process and of a bare relay, timed
    by one probe in the same run (the same states, the same schedule). The filter runs as
    in realtime (``command_trigger`` state: it answers the state, the relay the nominal
    sent right after it)."""
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.messages import JointStateWriter, ns_to_stamp, stamp_to_ns
    from kecbf_ros.ros.qos import CONTROL_INPUT_QOS, CONTROL_QOS

    targets = {
        # a state timeout of 1 s: the probe's schedule slips on a loaded machine, and this
        # measures the filtering path, not the stale-state one
        "filter": [sys.executable, "-m", "kecbf_ros.ros.filter_node", "--ros-args", "-r",
                   "__ns:=/bench_filter", "-p", "state_timeout:=1.0",
                   "-p", "nominal_timeout:=1.0", "-p", "command_trigger:=state"],
        # the project's bare relay (its node machinery, no math) and a plain rclpy one
        "relay": [sys.executable, "-m", "kecbf_ros.bringup.bench", "relay", "--ros-args", "-r",
                  "__ns:=/bench_relay"],
        "plain_relay": [sys.executable, "-c", PLAIN_RELAY, "/bench_plain_relay"],
    }
    procs, context, node, executor = _start_probe(targets.values(), "bench_probe")
    sent: dict[int, float] = {}
    got = {name: {} for name in targets}
    pubs = {}
    writer = JointStateWriter(PANDA_JOINTS)
    for name in targets:
        ns = f"/bench_{name}"
        pubs[name] = (node.create_publisher(JointState, f"{ns}/franka/joint_states",
                                            CONTROL_QOS),
                      node.create_publisher(JointState, f"{ns}/kecbf/nominal_torque",
                                            CONTROL_QOS))
        node.create_subscription(
            JointState, f"{ns}/franka/torque_command",
            lambda m, name=name: got[name].setdefault(stamp_to_ns(m.header.stamp),
                                                      time.perf_counter()),
            CONTROL_INPUT_QOS)
    try:
        deadline = time.monotonic() + 60.0
        while any(p.get_subscription_count() < 1 for pair in pubs.values() for p in pair) \
                or any(node.count_publishers(f"/bench_{n}/franka/torque_command") < 1
                       for n in targets):
            if time.monotonic() > deadline:
                raise RuntimeError("bench: the filter or the relay did not come up in 60 s")
            executor.spin_once(timeout_sec=0.05)
        _spin_for(executor, 1.0)
        q, dq = np.array(PANDA_HOME), np.full(7, 0.01)
        tick = time.perf_counter()
        start_ns = time.time_ns()
        for k in range(steps):
            stamp_ns = start_ns + k * 1_000_000
            stamp = ns_to_stamp(stamp_ns)
            sent[stamp_ns] = time.perf_counter()
            for state_pub, nominal_pub in pubs.values():
                state_pub.publish(writer.fill(stamp, q, dq, np.zeros(7)))
                nominal_pub.publish(writer.fill(stamp, effort=np.zeros(7)))
            tick += 1e-3
            _spin_until(executor, tick)
        _spin_for(executor, 0.5)
    finally:
        _stop_probe(executor, node, context, procs)
    out = {}
    for name in targets:
        lat = np.array([got[name][s] - sent[s] for s in sent if s in got[name]]) * 1e3
        out[name] = {"answered": round(len(lat) / steps, 4),
                     "p50_ms": _percentile_ms(lat, 50), "p99_ms": _percentile_ms(lat, 99)}
    for relay, key in (("relay", "p50_ratio_filter_to_relay"),
                       ("plain_relay", "p50_ratio_filter_to_plain_relay")):
        if out["filter"]["p50_ms"] and out[relay]["p50_ms"]:
            out[key] = round(out["filter"]["p50_ms"] / out[relay]["p50_ms"], 3)
    return out


# --- the relay floor: the stack's loop with no work in it -----------------------------
FLOOR_NS = "/bench_floor"
FLOOR_CLOCK = "clock"  # in FLOOR_NS: the stack's own /clock stays untouched
FLOOR_ROLES = ("controller", "filter", "recorder")


def floor_role_main(role: str, clock: bool = False) -> None:
    """``python -m kecbf_ros.bringup.bench floor ROLE [--clock]``: one process of
    ``relay_floor``."""
    if role not in FLOOR_ROLES:
        raise SystemExit(f"bench floor: role '{role}', expected one of {list(FLOOR_ROLES)}")
    relay_process(role, f"floor_{role}", FLOOR_NS, clock)


def relay_process(role: str, name: str, namespace: str | None = None,
                  clock: bool = False) -> None:
    """A process of bare rclpy relays on the stack's topics and QoS, rclpy messages, no
    math, until shutdown: the controller answers each joint state with a nominal, the
    filter (subscribed to the state too, as the filter is) each nominal with a command,
    the recorder takes all three as CDR bytes (rosbag2's way). ``namespace`` None: the
    command line's (``--ros-args -r __ns:=...``). ``clock``: the filter and the recorder
    also take a clock message (the lockstep stack's ``/clock``, which they keep time by),
    doing nothing with it."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.messages import JointStateWriter
    from kecbf_ros.ros.qos import CONTROL_INPUT_QOS, CONTROL_QOS
    from kecbf_ros.ros.spinning import run_node

    def make_node():
        node = Node(name, **({} if namespace is None else {"namespace": namespace}))
        writer = JointStateWriter(PANDA_JOINTS)

        def relay(source: str, target: str, field: str) -> None:
            pub = node.create_publisher(JointState, target, CONTROL_QOS)
            node.create_subscription(JointState, source, lambda m: pub.publish(
                writer.fill(m.header.stamp, effort=getattr(m, field))), CONTROL_INPUT_QOS)

        if role == "controller":
            relay(JOINT_STATES, NOMINAL_TORQUE, "position")
        elif role == "filter":
            node.create_subscription(JointState, JOINT_STATES, lambda m: None,
                                     CONTROL_INPUT_QOS)
            relay(NOMINAL_TORQUE, TORQUE_COMMAND, "effort")
        else:
            for topic in (JOINT_STATES, NOMINAL_TORQUE, TORQUE_COMMAND):
                node.create_subscription(JointState, topic, lambda m: None, CONTROL_QOS,
                                         raw=True)
        if clock and role != "controller":
            node.create_subscription(Clock, FLOOR_CLOCK, lambda m: None, 10)
        return node

    run_node(make_node, name)


def floor_fresh_fraction(sent: dict[int, float], got: dict[int, float]) -> float:
    """The sim's fresh_command_fraction for a stand-in that publishes state k at
    ``sent[k]`` and takes the commands just before it publishes the next one: the share of
    states k >= 2 at whose publication the newest command received answers state k - 1
    or k - 2 (the two newest then) [0-1]. ``got[k]``: when the command answering state k
    came [s]."""
    stamps = sorted(sent)
    arrivals = sorted((t, k) for k, t in got.items())
    fresh, newest, i = 0, -1, 0
    for k in stamps[2:]:
        while i < len(arrivals) and arrivals[i][0] <= sent[k]:
            newest = max(newest, arrivals[i][1])
            i += 1
        fresh += newest >= k - 2
    return fresh / max(len(stamps) - 2, 1)


def relay_floor(steps: int, clock: bool = False) -> dict:
    """What the stack's loop costs with no work in it, on this machine, now: three
    processes of bare rclpy relays (controller, filter, recorder: ``floor_role_main``) and
    this process as the sim, which publishes a JointState per step and (lockstep) waits
    for its command, or (realtime) keeps a 1 kHz wall-clock schedule without waiting.
    A floor of bare relays with the stack's QoS. Lockstep: x real time at
    1 kHz and the commands missed (0.5 s each); realtime: the schedule kept (x wall
    time), the share of states answered, state -> command latency p50 / p99 [ms] and the
    fresh share as the sim counts it (``floor_fresh_fraction``). The latency runs from
    before the state's publication to the command's callback (as the shared script's);
    the sim's runs from after it to the command's reception by DDS, so the floor's holds
    a publication and a callback more. ``clock``: the sim also publishes a clock message
    before each state, which the filter and the recorder take (``relay_process``): what
    the lockstep stack's ``/clock`` costs the loop (tools/clock_cost.py)."""
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.messages import JointStateWriter, ns_to_stamp, stamp_to_ns
    from kecbf_ros.ros.qos import CONTROL_INPUT_QOS, CONTROL_QOS

    procs, context, node, executor = _start_probe(
        [[sys.executable, "-m", "kecbf_ros.bringup.bench", "floor", role,
          *(["--clock"] if clock else [])] for role in FLOOR_ROLES], "floor_sim", FLOOR_NS)
    got: dict[int, float] = {}
    pub = node.create_publisher(JointState, JOINT_STATES, CONTROL_QOS)
    node.create_subscription(JointState, TORQUE_COMMAND, lambda m: got.setdefault(
        stamp_to_ns(m.header.stamp), time.perf_counter()), CONTROL_INPUT_QOS)
    clock_pub = node.create_publisher(Clock, FLOOR_CLOCK, 10) if clock else None
    writer = JointStateWriter(PANDA_JOINTS)
    q, dq, zero = np.array(PANDA_HOME), np.zeros(7), np.zeros(7)

    def publish(k: int) -> float:
        start = time.perf_counter()
        if clock_pub is not None:  # before the state, as the stack's sim sends it
            clock_pub.publish(Clock(clock=ns_to_stamp(k)))
        pub.publish(writer.fill(ns_to_stamp(k), q, dq, zero))
        return start

    try:
        deadline = time.monotonic() + 60.0
        while pub.get_subscription_count() < len(FLOOR_ROLES) \
                or node.count_publishers(f"{FLOOR_NS}/{TORQUE_COMMAND}") < 1:
            if time.monotonic() > deadline:
                raise RuntimeError("bench: the relay floor's processes did not come up "
                                   "in 60 s")
            executor.spin_once(timeout_sec=0.05)
        _spin_for(executor, 1.0)
        missed, start = 0, time.perf_counter()
        for k in range(1, steps + 1):
            publish(k)
            wait = time.perf_counter() + 0.5
            while k not in got and time.perf_counter() < wait:
                executor.spin_once(timeout_sec=0.01)
            missed += k not in got
        lockstep_x = steps * 1e-3 / (time.perf_counter() - start)
        got.clear()
        sent, offset = {}, steps + 1  # realtime stamps after the lockstep ones
        tick = time.perf_counter()
        for k in range(offset, offset + steps):
            sent[k] = publish(k)
            tick += 1e-3
            _spin_until(executor, tick)
        _spin_for(executor, 0.3)
    finally:
        _stop_probe(executor, node, context, procs)
    answered = {k: t for k, t in got.items() if k in sent}
    lat = np.array([t - sent[k] for k, t in answered.items()]) * 1e3
    return {
        "lockstep": {"realtime_factor": round(lockstep_x, 4), "missed_commands": missed},
        "realtime": {
            "realtime_factor": round((steps - 1) * 1e-3 / (sent[offset + steps - 1]
                                                          - sent[offset]), 4),
            "answered": round(len(lat) / steps, 4),
            "command_latency_ms_p50": _percentile_ms(lat, 50),
            "command_latency_ms_p99": _percentile_ms(lat, 99),
            "fresh_command_fraction": round(floor_fresh_fraction(sent, answered), 4)},
    }
