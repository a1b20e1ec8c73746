"""docs/benchmarks.md's figure of what receiving a 1 kHz JointState costs a node: a process that
receives one 7-joint JointState a millisecond (published by another process) and reads q
and dq from it in our joint order, as the nodes did (an rclpy message, ``JointOrder``) and
as they do (its CDR bytes, ``JointStateReader``). The figure is the receiving process's
CPU time (every thread: DDS's too) per message, over rounds that alternate the two.

    .venv/bin/python tools/receive_cost.py [MESSAGES] [ROUNDS]

Prints the CPU time per message [us] of each round, per kind (MESSAGES per round, default
3000; ROUNDS per kind, default 2). About 15 s with the defaults. DDS stays on loopback
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set); ROS_DOMAIN_ID 232 unless set.
"""

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("ROS_DOMAIN_ID", "232")

from kecbf_ros.bringup.processes import stop_processes  # noqa: E402
from kecbf_ros.environment import set_defaults  # noqa: E402
from kecbf_ros.ros.spinning import init  # noqa: E402

set_defaults()

TOPIC = "receive_cost/joint_states"
KINDS = ("message", "bytes")
WARM_UP = 100  # messages received before the clock starts


def publish(count: int) -> None:
    """Child: wait for one subscriber, then publish ``count`` JointStates at 1 kHz."""
    import numpy as np
    import rclpy
    from sensor_msgs.msg import JointState

    from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS
    from kecbf_ros.ros.cdr import SerializedJointStateWriter
    from kecbf_ros.ros.qos import CONTROL_QOS

    init()
    node = rclpy.create_node("receive_cost_publisher")
    pub = node.create_publisher(JointState, TOPIC, CONTROL_QOS)
    deadline = time.monotonic() + 10.0
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.5)  # the subscriber's side of the match
    writer, q = SerializedJointStateWriter(PANDA_JOINTS), np.array(PANDA_HOME)
    tick = time.perf_counter()
    for k in range(count):
        pub.publish(writer.fill(k * 1_000_000 + 1, q, q, q))
        tick += 0.001
        time.sleep(max(0.0, tick - time.perf_counter()))
    rclpy.try_shutdown()


def receive(kind: str, count: int) -> float:
    """Child: receive ``count`` JointStates as ``kind``; CPU time per message [us]."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState

    from kecbf_ros.contract import PANDA_JOINTS
    from kecbf_ros.ros.cdr import JointStateReader
    from kecbf_ros.ros.joint_order import JointOrder
    from kecbf_ros.ros.qos import CONTROL_INPUT_QOS
    from kecbf_ros.ros.spinning import shut_down

    init()
    node = rclpy.create_node("receive_cost_subscriber")
    order, reader = JointOrder(PANDA_JOINTS), JointStateReader()
    seen, start = [0], []

    def on_message(msg) -> None:
        order.position_velocity(reader.read(msg) if kind == "bytes" else msg)
        seen[0] += 1
        if seen[0] == WARM_UP:
            usage = resource.getrusage(resource.RUSAGE_SELF)
            start.append(usage.ru_utime + usage.ru_stime)

    node.create_subscription(JointState, TOPIC, on_message, CONTROL_INPUT_QOS,
                             raw=kind == "bytes")
    executor = EventsExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + 10.0 + count * 0.002
    while seen[0] < count and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.1)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    shut_down(executor, [node])
    if seen[0] < count:
        raise SystemExit(f"receive_cost: {seen[0]} of {count} messages in time")
    return (usage.ru_utime + usage.ru_stime - start[0]) / (count - WARM_UP) * 1e6


def main() -> None:
    if sys.argv[1:2] == ["--publish"]:
        publish(int(sys.argv[2]))
        return
    if sys.argv[1:2] == ["--receive"]:
        print(f"{receive(sys.argv[2], int(sys.argv[3])):.1f}")
        return
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 2
    if count <= WARM_UP:
        raise SystemExit(f"receive_cost: MESSAGES must be more than {WARM_UP}")
    figures = {kind: [] for kind in KINDS}
    for _ in range(rounds):
        for kind in KINDS:
            # the publisher sends more than are counted: a few may be lost to the match
            publisher = subprocess.Popen([sys.executable, __file__, "--publish",
                                          str(count + 500)])
            try:
                out = subprocess.run([sys.executable, __file__, "--receive", kind,
                                      str(count)], capture_output=True, text=True,
                                     timeout=60 + count * 0.005, check=True).stdout
            finally:
                try:
                    publisher.wait(timeout=60 + count * 0.005)
                finally:  # one stuck in its DDS teardown would hold our pipes open
                    stop_processes([publisher])
            figures[kind].append(float(out.split()[-1]))
    for kind, values in figures.items():
        print(f"{kind:8s} " + ", ".join(f"{v:.1f}" for v in values) + " us CPU per message")


if __name__ == "__main__":
    main()
