"""docs/benchmarks.md's micro figures of a 1 kHz publication and of D(q): fill + publish of a
7-joint JointState by a thread just woken from 1 ms of sleep, as a message object
(``JointStateWriter``) and as CDR bytes (``SerializedJointStateWriter``), alternating, with
a subscriber in another process so that DDS delivers each; and ``ArmModel.mass_matrix``
against Pinocchio's crba symmetrised with ``np.triu`` (what it replaced).

    .venv/bin/python tools/publish_cost.py [SAMPLES]

Prints p50 / p99 [us] of each (SAMPLES each, default 3000). About 10 s. DDS stays on
loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set); ROS_DOMAIN_ID 231 unless set.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("ROS_DOMAIN_ID", "231")

from kecbf_ros.environment import set_defaults  # noqa: E402

set_defaults()

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import rclpy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from kecbf_ros.bringup.processes import stop_processes  # noqa: E402
from kecbf_ros.contract import PANDA_HOME, PANDA_JOINTS  # noqa: E402
from kecbf_ros.core.robot_model import ArmModel  # noqa: E402
from kecbf_ros.ros.cdr import SerializedJointStateWriter  # noqa: E402
from kecbf_ros.ros.messages import JointStateWriter, ns_to_stamp  # noqa: E402
from kecbf_ros.ros.qos import CONTROL_QOS  # noqa: E402
from kecbf_ros.ros.spinning import init  # noqa: E402

SUBSCRIBER = """
import rclpy, sys
from sensor_msgs.msg import JointState
from kecbf_ros.ros.qos import CONTROL_QOS
from kecbf_ros.ros.spinning import init
init()
node = rclpy.create_node("publish_cost_subscriber")
node.create_subscription(JointState, "publish_cost/joint_states", lambda _: None, CONTROL_QOS)
print("ready", flush=True)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, Exception):
    pass
"""


def figures(times_us) -> str:
    t = np.array(times_us)
    return f"p50 {np.percentile(t, 50):.1f}, p99 {np.percentile(t, 99):.1f} us"


def publish_cost(samples: int) -> dict:
    child = subprocess.Popen([sys.executable, "-c", SUBSCRIBER], stdout=subprocess.PIPE,
                             text=True)
    init()
    try:
        child.stdout.readline()
        node = rclpy.create_node("publish_cost")
        pub = node.create_publisher(JointState, "publish_cost/joint_states", CONTROL_QOS)
        deadline = time.monotonic() + 10.0
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        if pub.get_subscription_count() == 0:
            raise SystemExit("publish_cost: the subscriber was not discovered in 10 s")
        as_message, as_bytes = JointStateWriter(PANDA_JOINTS), \
            SerializedJointStateWriter(PANDA_JOINTS)
        q = np.array(PANDA_HOME)
        times = {"message": [], "bytes": []}
        for k in range(2 * samples):
            time.sleep(0.001)
            kind = "message" if k % 2 else "bytes"
            start = time.perf_counter()
            if kind == "message":
                pub.publish(as_message.fill(ns_to_stamp(k * 1_000_000), q, q, q))
            else:
                pub.publish(as_bytes.fill(k * 1_000_000, q, q, q))
            times[kind].append((time.perf_counter() - start) * 1e6)
        node.destroy_node()
        return times
    finally:
        rclpy.try_shutdown()
        stop_processes([child])


def mass_matrix_cost(samples: int) -> dict:
    model = ArmModel()
    rng = np.random.default_rng(0)
    times = {"mass_matrix": [], "crba+np.triu": []}
    for _ in range(samples):
        q = np.array(PANDA_HOME) + rng.normal(size=7) * 0.1
        start = time.perf_counter()
        model.mass_matrix(q)
        times["mass_matrix"].append((time.perf_counter() - start) * 1e6)
        start = time.perf_counter()
        upper = pin.crba(model.model, model.data, q)  # the Panda: model order = user order
        np.triu(upper) + np.triu(upper, 1).T
        times["crba+np.triu"].append((time.perf_counter() - start) * 1e6)
    return times


def main() -> None:
    samples = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
    for name, t in {**publish_cost(samples), **mass_matrix_cost(samples)}.items():
        print(f"{name:16s} {figures(t)}")


if __name__ == "__main__":
    main()
