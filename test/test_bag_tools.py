"""Bags: written by kecbf_ros, read back by an independent reader (rosbags); record, play,
recover, refilter and report as a user runs them."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from kecbf_ros.bag import BagReader, BagWriter, message_definition
from kecbf_ros.ros_io import CONTROL_QOS, joint_state, labelled_array, ns_to_stamp

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "step_sample.mcap"
KECBF = [sys.executable, "-m", "kecbf_ros.cli"]


def read_with_rosbags(path):
    """{topic: [(msgtype, message)]} by the rosbags library."""
    out = {}
    with AnyReader([Path(path)]) as reader:
        for connection, _, raw in reader.messages():
            out.setdefault(connection.topic, []).append(
                (connection.msgtype, reader.deserialize(raw, connection.msgtype)))
    return out


def test_schema_holds_every_dependency():
    text = message_definition("diagnostic_msgs/msg/DiagnosticArray")
    for dep in ("MSG: std_msgs/Header", "MSG: builtin_interfaces/Time",
                "MSG: diagnostic_msgs/DiagnosticStatus", "MSG: diagnostic_msgs/KeyValue"):
        assert dep in text


def test_written_bag_is_read_by_rosbags(tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import WrenchStamped

    path = tmp_path / "roundtrip.mcap"
    with BagWriter(path) as writer:
        for k in range(50):
            stamp = ns_to_stamp(k * 1_000_000)
            writer.write_message("franka/joint_states", joint_state(
                ["a", "b"], stamp, [k, 1.0], [2.0, -k], [0.5, 0.25]), k * 1_000_000)
            w = WrenchStamped()
            w.header.stamp, w.header.frame_id = stamp, "panda_link0"
            w.wrench.force.y, w.wrench.torque.z = float(k), -1.5
            writer.write_message("franka/external_wrench", w, k * 1_000_000)
            writer.write_message("kecbf/status", labelled_array(("x", "y"), (k, 2 * k)),
                                 k * 1_000_000)
        d = DiagnosticArray()
        d.status = [DiagnosticStatus(level=DiagnosticStatus.WARN, name="n", message="m",
                                     values=[KeyValue(key="k", value="v")])]
        writer.write_message("/diagnostics", d, 60_000_000)
    got = read_with_rosbags(path)
    assert {t: len(v) for t, v in got.items()} == {
        "franka/joint_states": 50, "franka/external_wrench": 50, "kecbf/status": 50,
        "/diagnostics": 1}
    msgtype, js = got["franka/joint_states"][7]
    assert msgtype == "sensor_msgs/msg/JointState"
    assert list(js.name) == ["a", "b"] and js.position.tolist() == [7.0, 1.0]
    assert js.velocity.tolist() == [2.0, -7.0] and js.header.stamp.nanosec == 7_000_000
    _, w = got["franka/external_wrench"][3]
    assert w.wrench.force.y == 3.0 and w.header.frame_id == "panda_link0"
    _, s = got["kecbf/status"][5]
    assert s.data.tolist() == [5.0, 10.0] and s.layout.dim[0].label == "x,y"
    _, diag = got["/diagnostics"][0]
    assert diag.status[0].values[0].key == "k"


def test_sample_bag_is_read_by_rosbags():
    got = read_with_rosbags(SAMPLE)
    for topic in ("franka/joint_states", "kecbf/nominal_torque", "franka/torque_command",
                  "kecbf/status", "franka/external_wrench", "sim/ground_truth"):
        assert len(got[topic]) == 1501, topic
    _, first = got["franka/joint_states"][0]
    assert len(first.position) == 7 and first.name[0] == "panda_joint1"


class Publisher:
    """A node that publishes JointStates for the recorder/player tests."""

    def __init__(self, context, topic="franka/joint_states"):
        import rclpy
        from rclpy.node import Node
        from sensor_msgs.msg import JointState

        self.rclpy = rclpy
        self.node = Node("test_pub", context=context)
        self.pub = self.node.create_publisher(JointState, topic, CONTROL_QOS)

    def wait_for_subscriber(self, timeout=20.0):
        end = time.monotonic() + timeout
        while self.pub.get_subscription_count() < 1:
            assert time.monotonic() < end, "the recorder never subscribed"
            time.sleep(0.05)
        time.sleep(0.5)

    def publish(self, k):
        self.pub.publish(joint_state(["j"], ns_to_stamp(k * 1_000_000), [float(k)], [0.0],
                                     [0.0]))


def _start_recorder(path, *topics):
    env = dict(os.environ)
    return subprocess.Popen([*KECBF, "record", "-o", str(path), *topics], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_record_closes_the_bag_on_sigint(tmp_path, ros_context):
    path = tmp_path / "rec.mcap"
    proc = _start_recorder(path, "franka/joint_states")
    pub = Publisher(ros_context)
    try:
        pub.wait_for_subscriber()
        for k in range(300):
            pub.publish(k)
            time.sleep(0.002)
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
    assert "closed" in out and "300 messages" in out
    got = read_with_rosbags(path)["franka/joint_states"]
    assert [m.position[0] for _, m in got] == list(range(300))


def test_record_survives_sigkill_and_recovers(tmp_path, ros_context):
    path, recovered = tmp_path / "killed.mcap", tmp_path / "recovered.mcap"
    proc = _start_recorder(path, "franka/joint_states")
    pub = Publisher(ros_context)
    sent = 0
    try:
        pub.wait_for_subscriber()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:  # ~3 s at ~200 Hz
            pub.publish(sent)
            sent += 1
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    rc = subprocess.run([*KECBF, "recover", str(path), "-o", str(recovered)],
                        capture_output=True, text=True)
    assert rc.returncode == 0, rc.stderr
    got = read_with_rosbags(recovered)["franka/joint_states"]
    values = [m.position[0] for _, m in got]
    assert values == list(range(len(values)))  # a prefix, nothing garbled
    rate = sent / 3.0
    # chunks are closed once a second: at most about a second (plus slack) is lost
    assert len(values) >= sent - 1.6 * rate, (len(values), sent)


def test_play_republishes_with_recorded_timing(tmp_path, ros_context):
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from kecbf_ros.spinning import make_executor

    node = Node("listener", context=ros_context)
    received = []
    node.create_subscription(JointState, "replayed/joint_states",
                             lambda m: received.append((time.monotonic(), m)),
                             QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))
    executor = make_executor(ros_context)
    executor.add_node(node)
    proc = subprocess.Popen([*KECBF, "play", str(SAMPLE), "--topics", "franka/joint_states",
                             "--remap", "franka/joint_states:=replayed/joint_states",
                             "--rate", "2.0", "--wait", "2.0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        for _ in range(50):
            executor.spin_once(timeout_sec=0.01)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = proc.stdout.read()
    assert proc.returncode == 0, out
    assert "published 1501 messages" in out
    assert len(received) == 1501  # reliable, deep queues on both sides
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, m in received]
    assert stamps == sorted(stamps)
    elapsed = received[-1][0] - received[0][0]
    assert 0.6 < elapsed < 1.5  # 1.5 s of recording at rate 2


def test_refilter_reproduces_the_recorded_commands(tmp_path):
    from kecbf_ros.refilter import refilter

    out = tmp_path / "same.mcap"
    result = refilter(SAMPLE, out)
    assert result["commands"] == 1501
    assert result["max_abs_diff_to_recorded_Nm"] <= 1e-9
    assert Path(result["plot"]).is_file()
    got = read_with_rosbags(out)
    assert len(got["franka/torque_command"]) == 1501 and len(got["kecbf/status"]) == 1501
    joint_stamps = [m.header.stamp for _, m in read_with_rosbags(SAMPLE)["franka/joint_states"]]
    command_stamps = [m.header.stamp for _, m in got["franka/torque_command"]]
    assert [(s.sec, s.nanosec) for s in command_stamps] == [
        (s.sec, s.nanosec) for s in joint_stamps]


def test_refilter_with_new_parameters_changes_the_commands(tmp_path):
    proc = subprocess.run([*KECBF, "refilter", str(SAMPLE), "--gamma", "50", "--k-max", "0.5",
                           "--solver", "osqp", "-o", str(tmp_path / "tuned.csv")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert '"gamma": 50.0' in proc.stdout and '"k_max": 0.5' in proc.stdout
    rows = (tmp_path / "tuned.csv").read_text().splitlines()
    assert len(rows) == 1502 and rows[0].startswith("stamp_s,kinetic_energy,k_max")
    data = np.loadtxt(tmp_path / "tuned.csv", delimiter=",", skiprows=1)
    assert np.all(data[:, 5] <= 1e-9)  # safety power
    assert np.all(data[:, 2] == 0.5) and np.all(data[:, 9] == 50.0)


def test_report_makes_figures_and_tables(tmp_path):
    proc = subprocess.run([*KECBF, "report", str(SAMPLE), "--out", str(tmp_path), "--csv"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for name in ("kinetic_energy.png", "power.png", "torques.png", "ee_trajectory.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    table = (tmp_path / "franka__joint_states.csv").read_text().splitlines()
    assert len(table) == 1502 and "position.6" in table[0]


def test_bad_bag_paths_are_clear_errors(tmp_path):
    proc = subprocess.run([*KECBF, "report", str(tmp_path / "nope.mcap")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr


@pytest.mark.parametrize("args, text", [
    (["play", str(SAMPLE), "--topics", "nope"], "not in the bag"),
    (["play", str(SAMPLE), "--rate", "0"], "--rate must be > 0"),
])
def test_play_refuses_bad_arguments(args, text):
    proc = subprocess.run([*KECBF, *args], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and text in proc.stderr
    assert BagReader(SAMPLE).topics()  # the bag is untouched


def test_serialize_gives_the_wire_length_for_every_sample_message():
    """rclpy's serialize_message may pad or leave junk; ours matches what DDS sent."""
    from kecbf_ros.bag import serialize

    for m in BagReader(SAMPLE).messages():
        assert len(serialize(m.decode())) == len(m.data), m.topic


def test_bag_topic_names():
    from kecbf_ros.recorder import bag_topic_name

    assert bag_topic_name("/franka/joint_states") == "franka/joint_states"
    assert bag_topic_name("franka/joint_states") == "franka/joint_states"
    assert bag_topic_name("diagnostics") == "/diagnostics"
    assert bag_topic_name("/clock") == "/clock"


def test_record_all_takes_what_play_publishes(tmp_path):
    path = tmp_path / "all.mcap"
    recorder = subprocess.Popen([*KECBF, "record", "-o", str(path), "--all"],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(2.0)
        play = subprocess.run([*KECBF, "play", str(SAMPLE), "--topics", "franka/joint_states",
                               "kecbf/status", "--rate", "2"],
                              capture_output=True, text=True, timeout=60)
        assert play.returncode == 0, play.stderr
        time.sleep(1.0)
    finally:
        recorder.send_signal(signal.SIGINT)
        out, _ = recorder.communicate(timeout=20)
    got = read_with_rosbags(path)
    assert len(got["franka/joint_states"]) == 1501, out
    assert len(got["kecbf/status"]) == 1501
    assert got["kecbf/status"][0][0] == "std_msgs/msg/Float64MultiArray"
