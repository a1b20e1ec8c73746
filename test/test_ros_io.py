"""The ROS-side helpers over real DDS: batched takes (and the rclpy call they rest on),
reused messages, and the recorder's reception times and loss count."""

import time

import numpy as np
import pytest
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState

from kecbf_ros.bags.recorder import BagRecorder, clock_stamp_ns
from kecbf_ros.contract import PANDA_JOINTS
from kecbf_ros.ros.messages import (
    CONTROL_QOS,
    JointStateWriter,
    LabelledArrayWriter,
    inbox_node,
    ns_to_stamp,
    take_all,
)
from kecbf_ros.ros.spinning import make_executor


def _wait(predicate, executor=None, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        if executor is not None:
            executor.spin_once(timeout_sec=0.02)
        else:
            time.sleep(0.02)


def test_take_all_returns_every_queued_message_with_dds_times(ros_context):
    """The private rclpy call behind take_all: if rclpy changes it, this fails first."""
    sender = Node("sender", context=ros_context)
    owner = Node("owner", context=ros_context)
    inbox = inbox_node(owner, "inbox")
    sub = inbox.create_subscription(JointState, "io/x", lambda _: None, 100, raw=True)
    typed = inbox.create_subscription(JointState, "io/y", lambda _: None, 100)
    pub = sender.create_publisher(JointState, "io/x", CONTROL_QOS)
    pub_y = sender.create_publisher(JointState, "io/y", CONTROL_QOS)
    _wait(lambda: pub.get_subscription_count() == 1 and pub_y.get_subscription_count() == 1)
    writer = JointStateWriter(PANDA_JOINTS)
    before = time.time_ns()
    for k in range(5):
        pub.publish(writer.fill(ns_to_stamp(k), position=np.full(7, k)))
    pub_y.publish(writer.fill(ns_to_stamp(9), effort=np.ones(7)))
    taken = []
    _wait(lambda: taken.extend(take_all(sub)) or len(taken) == 5)
    assert all(isinstance(data, bytes) for data, _ in taken)
    sequences = [info["publication_sequence_number"] for _, info in taken]
    assert sequences == sorted(sequences) and len(set(sequences)) == 5
    for _, info in taken:
        assert before <= info["source_timestamp"] <= info["received_timestamp"] <= time.time_ns()
    assert take_all(sub) == []
    typed_msgs = []
    _wait(lambda: typed_msgs.extend(take_all(typed, raw=False)) or len(typed_msgs) == 1)
    msg, _ = typed_msgs[0]
    assert list(msg.effort) == [1.0] * 7 and list(msg.name) == list(PANDA_JOINTS)
    for node in (inbox, owner, sender):
        node.destroy_node()


def test_writers_reuse_one_message_and_check_the_field_count():
    writer = JointStateWriter(PANDA_JOINTS)
    first = writer.fill(ns_to_stamp(1), position=np.arange(7.0))
    second = writer.fill(ns_to_stamp(2), effort=np.ones(7))
    assert first is second and list(second.position) == [] and list(second.effort) == [1.0] * 7
    status = LabelledArrayWriter(("a", "b"))
    assert list(status.fill([1.0, 2.0]).data) == [1.0, 2.0]
    assert status.msg.layout.dim[0].label == "a,b"
    with pytest.raises(ValueError, match="3 values for 2 labelled fields"):
        status.fill([1.0, 2.0, 3.0])


def test_clock_stamp_from_cdr():
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    assert clock_stamp_ns(serialize_message(Clock(clock=ns_to_stamp(12_345_678_901)))) \
        == 12_345_678_901


def test_recorder_keeps_reception_times_and_counts_lost_messages(tmp_path, ros_context):
    """Batched recording keeps each message's DDS reception time as log time and its
    source time as publish time; a publisher whose messages overflow the recorder's queue
    shows up as lost (rosbags reads the bag)."""
    sender = Node("sender", context=ros_context)
    # a history as deep as a burst: every sample reaches the recorder's queue, acked
    pub = sender.create_publisher(JointState, "rec/x", QoSProfile(
        depth=3000, reliability=CONTROL_QOS.reliability))
    recorder = BagRecorder(tmp_path / "r.mcap", {"rec/x": "sensor_msgs/msg/JointState"},
                           context=ros_context, poll_period=3600.0)  # polled by hand
    executor = make_executor(ros_context)
    executor.add_node(recorder)
    _wait(lambda: pub.get_subscription_count() == 1, executor)
    writer = JointStateWriter(PANDA_JOINTS)
    sent = []
    for k in range(1500):  # more than the 1000 the recorder's queue holds
        sent.append(time.time_ns())
        pub.publish(writer.fill(ns_to_stamp(k), position=np.full(7, float(k))))
    assert pub.wait_for_all_acked(Duration(seconds=30))  # all in the recorder's queue
    written = recorder.poll()
    assert written == 1000  # the newest thousand; the rest were overwritten in the queue
    for k in range(1500, 1510):
        pub.publish(writer.fill(ns_to_stamp(k), position=np.full(7, float(k))))
    assert pub.wait_for_all_acked(Duration(seconds=30))
    assert recorder.poll() == 10
    assert recorder.lost["rec/x"] == 0  # the gap is older than what it saw first
    for k in range(1510, 2600):
        pub.publish(writer.fill(ns_to_stamp(k), position=np.full(7, float(k))))
    assert pub.wait_for_all_acked(Duration(seconds=30))
    assert recorder.poll() == 1000
    assert recorder.lost["rec/x"] == 90
    recorder.close()
    with AnyReader([tmp_path / "r.mcap"]) as reader:
        rows = [(t, reader.deserialize(raw, c.msgtype).header.stamp.nanosec)
                for c, t, raw in reader.messages()]
    log_times = [t for t, _ in rows]
    assert log_times == sorted(log_times) and len(rows) == 2010
    assert sent[0] <= log_times[0] <= time.time_ns()
    executor.shutdown()
    recorder.destroy_node()
    sender.destroy_node()
