"""The ROS-side helpers over real DDS: batched takes (and the rclpy call they rest on),
reused messages, and the recorder's reception times and loss count."""

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import JointState

from kecbf_ros.bags.recorder import BagRecorder
from kecbf_ros.contract import PANDA_JOINTS, labelled_rows
from kecbf_ros.ros.cdr import clock_stamp_ns
from kecbf_ros.ros.inbox import inbox_node, take_all
from kecbf_ros.ros.messages import JointStateWriter, labelled_array, ns_to_stamp
from kecbf_ros.ros.qos import CONTROL_QOS
from kecbf_ros.ros.spinning import make_executor, shut_down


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


def test_shut_down_lets_the_executor_go_of_the_entities_before_destroying_them(ros_context):
    """The EventsExecutor holds each publisher's QoS event handlers in use until its own
    shutdown. Destroying the node first left that release to the executor's collection,
    after the publisher was gone (the likely cause of a sim's SIGSEGV at exit on the CI):
    shut_down releases, then destroys."""
    from rclpy.event_handler import EventHandler

    events = []

    class Traced(EventHandler):  # the real handler, its release and destruction logged
        def __exit__(self, *exc):
            events.append("released")
            return super().__exit__(*exc)

        def destroy(self):
            events.append("destroyed")
            super().destroy()

    node = Node("shut_down_probe", context=ros_context)
    pub = node.create_publisher(JointState, "shut_down_probe/x", CONTROL_QOS)
    assert pub.event_handlers
    for handler in pub.event_handlers:
        handler.__class__ = Traced
    executor = make_executor(ros_context)
    executor.add_node(node)
    for _ in range(3):  # the executor takes up the node's entities as it spins
        executor.spin_once(timeout_sec=0.01)
    shut_down(executor, [node], ros_context)
    n = len(pub.event_handlers)
    assert events == ["released"] * n + ["destroyed"] * n


def test_the_joint_state_writer_reuses_one_message():
    writer = JointStateWriter(PANDA_JOINTS)
    first = writer.fill(ns_to_stamp(1), position=np.arange(7.0))
    second = writer.fill(ns_to_stamp(2), effort=np.ones(7))
    assert first is second and list(second.position) == [] and list(second.effort) == [1.0] * 7


def test_serialized_writers_publish_what_the_message_writers_would(tmp_path, ros_context):
    """The CDR-bytes writers: read back as the message the message writers would send, by
    rclpy and by rosbags, and over DDS into a bag that rosbags reads back."""
    from geometry_msgs.msg import WrenchStamped
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import Float64MultiArray

    from kecbf_ros.ros.cdr import (
        SerializedJointStateWriter,
        SerializedLabelledArrayWriter,
        SerializedWrenchWriter,
    )
    from kecbf_ros.ros.messages import labelled_array

    typestore = get_typestore(Stores.ROS2_JAZZY)
    stamp = 1_797_000_000_123_456_789  # a wall-clock stamp [ns]
    q, dq, tau = np.linspace(-1, 1, 7), np.linspace(2, 3, 7), np.array([87.0, -3, 0, 1, 2, 3, 4])
    full = SerializedJointStateWriter(PANDA_JOINTS)
    effort = SerializedJointStateWriter(PANDA_JOINTS, ["effort"])
    status = SerializedLabelledArrayWriter(("a", "b", "c"))
    # what rclpy reads from the bytes is what the message writers would have sent (the
    # bytes themselves differ in CDR padding, which holds no data)
    for raw, msg in ((full.fill(stamp, q, dq, tau),
                      JointStateWriter(PANDA_JOINTS).fill(ns_to_stamp(stamp), q, dq, tau)),
                     (effort.fill(7, tau),
                      JointStateWriter(PANDA_JOINTS).fill(ns_to_stamp(7), effort=tau)),
                     (status.fill([1.0, 2.0, -np.inf]),  # an overflow clipped
                      labelled_array(("a", "b", "c"), [1.0, 2.0, -np.finfo(np.float64).max]))):
        assert deserialize_message(raw, type(msg)) == msg
        # and rosbags takes them (it refuses a size that does not fit the fields)
        kind = type(msg)
        read = typestore.deserialize_cdr(raw, f"{kind.__module__.split('.')[0]}/msg/"
                                              f"{kind.__name__}")
        assert list(getattr(read, "effort", getattr(read, "data", None))) == \
            list(getattr(msg, "effort", getattr(msg, "data", None)))
    # a NaN (a field without a value) stays NaN: a reader must not take it for a 0
    nan = deserialize_message(status.fill([1.0, np.nan, 3.0]), type(labelled_array("a", [])))
    assert nan.data[0] == 1.0 and np.isnan(nan.data[1]) and nan.data[2] == 3.0
    with pytest.raises(ValueError, match="2 values for 3 labelled fields"):
        status.fill([1.0, 2.0])
    # several rows a message (realtime runs): dim[0] still names the fields, dim[1] says
    # how many rows; rclpy and rosbags read the rows back
    batch = status.fill([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])
    rows_msg = deserialize_message(batch, Float64MultiArray)
    assert rows_msg == labelled_array(("a", "b", "c"), range(6), rows=2)
    assert rows_msg.layout.dim[0].label == "a,b,c" and rows_msg.layout.dim[1].size == 2
    read = typestore.deserialize_cdr(batch, "std_msgs/msg/Float64MultiArray")
    for m in (rows_msg, read):
        assert labelled_rows(m) == [(0.0, 1.0, 2.0), (3.0, 4.0, 5.0)]
    assert labelled_rows(deserialize_message(status.fill([7.0, 8.0, 9.0]),
                                             Float64MultiArray)) == [(7.0, 8.0, 9.0)]
    for fields in (["torque", "effort"], ["position"]):
        with pytest.raises(ValueError, match="effort and any of position, velocity"):
            SerializedJointStateWriter(PANDA_JOINTS, fields)
    with pytest.raises(ValueError):
        effort.fill(7, tau, tau)  # one array per field
    wrench = SerializedWrenchWriter("panda_link0")

    sender = Node("sender", context=ros_context)
    topics = {"ser/js": JointState, "ser/status": Float64MultiArray, "ser/w": WrenchStamped}
    pubs = {t: sender.create_publisher(kind, t, CONTROL_QOS) for t, kind in topics.items()}
    recorder = BagRecorder(tmp_path / "s.mcap", {
        "ser/js": "sensor_msgs/msg/JointState", "ser/status": "std_msgs/msg/Float64MultiArray",
        "ser/w": "geometry_msgs/msg/WrenchStamped"}, context=ros_context)
    executor = make_executor(ros_context)
    executor.add_node(recorder)
    _wait(lambda: all(p.get_subscription_count() == 1 for p in pubs.values()), executor)
    for k in range(3):
        pubs["ser/js"].publish(full.fill(stamp + k, q + k, dq, tau))
        pubs["ser/status"].publish(status.fill([k, 2.0, 3.0]))
        pubs["ser/w"].publish(wrench.fill(stamp + k, [k, 2, 3, 4, 5, 6]))
    _wait(lambda: sum(recorder.counts.get(t, 0) for t in topics) == 9, executor)
    executor.shutdown()
    recorder.close()
    recorder.destroy_node()
    sender.destroy_node()
    got = {t: [] for t in topics}
    with AnyReader([tmp_path / "s.mcap"]) as reader:
        for connection, _, raw in reader.messages():
            got[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    for k, (js, st, w) in enumerate(zip(*got.values(), strict=True)):
        assert (js.header.stamp.sec, js.header.stamp.nanosec) == divmod(stamp + k, 10**9)
        assert list(js.name) == list(PANDA_JOINTS)
        np.testing.assert_array_equal(js.position, q + k)
        np.testing.assert_array_equal(js.velocity, dq)
        np.testing.assert_array_equal(js.effort, tau)
        assert list(st.data) == [k, 2.0, 3.0] and st.layout.dim[0].label == "a,b,c"
        assert w.header.frame_id == "panda_link0"
        assert [w.wrench.force.x, w.wrench.torque.z] == [k, 6.0]


def test_a_labelled_arrays_cleaning_is_nan_to_nums_to_the_bit():
    """What the labelled writer does to a row with NaN or infinities (every ground truth
    without a body in the way has NaN fields): numpy's nan_to_num with the largest double
    for an overflow, a NaN of any sign or payload numpy's NaN, byte for byte."""
    from kecbf_ros.ros.cdr import FLOAT_MAX, SerializedLabelledArrayWriter, _cleaned

    rng = np.random.default_rng(8)
    writer = SerializedLabelledArrayWriter(tuple(f"f{i}" for i in range(20)))
    for k in range(500):
        v = rng.normal(size=(2, 20)) * 10.0 ** rng.integers(-300, 300, size=(2, 20))
        pick = rng.random(size=v.shape)
        v[pick < 0.1] = np.nan
        v[(pick > 0.1) & (pick < 0.15)] = np.inf
        v[(pick > 0.15) & (pick < 0.2)] = -np.inf
        v[(pick > 0.2) & (pick < 0.25)] = -np.nan
        v[(pick > 0.25) & (pick < 0.3)] = np.frombuffer(b"\x01\x00\x00\x00\x00\x00\xf8\x7f", "<f8")
        v[(pick > 0.3) & (pick < 0.35)] = -0.0
        want = np.nan_to_num(v, nan=np.nan, posinf=FLOAT_MAX, neginf=-FLOAT_MAX)
        assert _cleaned(v).tobytes() == want.tobytes(), k
        assert writer.fill(v[0]) == writer.fill(want[0])


def test_a_row_batch_publishes_full_batches_and_whatever_stopped_filling():
    from std_msgs.msg import Float64MultiArray

    from kecbf_ros.ros.cdr import RowBatch, SerializedLabelledArrayWriter

    sent = []
    writer = SerializedLabelledArrayWriter(("a", "b"))

    def rows():
        return [labelled_rows(deserialize_message(m, Float64MultiArray)) for m in sent]

    single = RowBatch(writer, sent.append)  # one row a message, at once
    single.add((1.0, 2.0))
    assert rows() == [[(1.0, 2.0)]]
    sent.clear()
    batch = RowBatch(writer, sent.append, rows=3)
    for k in range(4):
        batch.add((float(k), 0.0))
    assert rows() == [[(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]]  # the fourth waits
    batch.flush_waiting()  # it came since the last look: it may still fill
    assert len(sent) == 1
    batch.flush_waiting()  # pending a whole period: out
    assert rows()[1] == [(3.0, 0.0)]
    batch.flush_waiting()
    batch.flush()  # nothing pending: nothing sent
    assert len(sent) == 2
    batch.add((5.0, 0.0))
    batch.flush()
    assert rows()[2] == [(5.0, 0.0)]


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
    with open(tmp_path / "r.mcap", "rb") as f:  # the losses are in the bag too
        records = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    assert json.loads(records["kecbf_recorder"]["lost_messages"]) == {"rec/x": 90}
    with AnyReader([tmp_path / "r.mcap"]) as reader:
        rows = [(t, reader.deserialize(raw, c.msgtype).header.stamp.nanosec)
                for c, t, raw in reader.messages()]
    log_times = [t for t, _ in rows]
    assert log_times == sorted(log_times) and len(rows) == 2010
    assert sent[0] <= log_times[0] <= time.time_ns()
    executor.shutdown()
    recorder.destroy_node()
    sender.destroy_node()


def test_the_publication_cost_tool_measures_each_kind():
    """tools/publish_cost.py (the README's figures), short: a line per kind, p50 <= p99."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "publish_cost.py"
    proc = subprocess.run([sys.executable, str(tool), "50"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = dict(line.split(None, 1) for line in proc.stdout.splitlines())
    assert set(lines) == {"message", "bytes", "mass_matrix", "crba+np.triu"}
    for text in lines.values():  # "p50 88.1, p99 168.5 us"
        p50, p99 = (float(part.split()[1]) for part in text.split(","))
        assert 0 < p50 <= p99


def _be_joint_state(msg) -> bytes:
    """Big-endian CDR of a JointState, written by hand (rclpy writes little-endian)."""
    import struct

    out = bytearray(b"\x00\x00\x00\x00")

    def align(n):
        out.extend(b"\x00" * (-(len(out) - 4) % n))

    out += struct.pack(">iI", msg.header.stamp.sec, msg.header.stamp.nanosec)
    for text in [msg.header.frame_id, None, *msg.name]:
        if text is None:
            align(4)
            out += struct.pack(">I", len(msg.name))
            continue
        align(4)
        data = text.encode() + b"\x00"
        out += struct.pack(">I", len(data)) + data
    for values in (msg.position, msg.velocity, msg.effort):
        align(4)
        out += struct.pack(">I", len(values))
        if len(values):
            align(8)
            out += struct.pack(f">{len(values)}d", *values)
    return bytes(out)


def test_the_joint_state_reader_reads_what_rclpy_deserializes():
    """JointStateReader against rclpy's deserialize_message: generated JointStates (names
    of every length, empty arrays, odd frame ids) in rclpy's little-endian CDR, and
    big-endian ones through the fallback; damaged bytes are InvalidInput, never a crash."""
    import random

    from rclpy.serialization import deserialize_message, serialize_message

    from kecbf_ros.errors import InvalidInput
    from kecbf_ros.ros.cdr import JointStateReader
    from kecbf_ros.ros.messages import stamp_to_ns

    reader, rng = JointStateReader(), random.Random(7)
    repeated = list(PANDA_JOINTS)
    for k in range(600):
        msg = JointState()
        msg.header.stamp.sec = rng.randrange(-2**31, 2**31)
        msg.header.stamp.nanosec = rng.randrange(10**9)
        msg.header.frame_id = "f" * rng.randrange(6)
        count = rng.randrange(9)
        msg.name = repeated if k % 3 == 0 else \
            [rng.choice(["", "a", "ab", "abc", "é", "panda_joint1"]) for _ in range(count)]
        for field in ("position", "velocity", "effort"):
            size = rng.choice([0, len(msg.name), rng.randrange(9)])
            setattr(msg, field, [rng.uniform(-1e6, 1e6) for _ in range(size)])
        for cdr in (serialize_message(msg), _be_joint_state(msg)):
            want = deserialize_message(cdr, JointState)
            got = reader.read(cdr)
            assert got.stamp_ns == stamp_to_ns(want.header.stamp)
            assert got.name == tuple(want.name)
            for field in ("position", "velocity", "effort"):
                np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
    good = serialize_message(JointStateWriter(PANDA_JOINTS).fill(
        ns_to_stamp(1), np.zeros(7), np.zeros(7), np.ones(7)))
    assert list(reader.read(good).effort) == [1.0] * 7
    for damaged in (b"", good[:3], good[:20], good[:-8], b"\x00\x01" + b"\xff" * 40):
        with pytest.raises(InvalidInput, match="malformed JointState"):
            reader.read(damaged)


def test_the_labelled_array_reader_reads_what_labelled_rows_gives():
    """LabelledArrayReader (load_run's status and ground truth) against rclpy's
    deserialize_message and labelled_rows: one row or several ("rows" as the second dim),
    labels of every length, a data length no row count divides, NaN and inf kept, a
    layout repeated and then changed; damaged bytes are InvalidInput."""
    import random

    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from kecbf_ros.contract import ROWS_LABEL
    from kecbf_ros.errors import InvalidInput
    from kecbf_ros.ros.cdr import LabelledArrayReader

    reader, rng = LabelledArrayReader(), random.Random(11)
    layouts = [[("fields", 5, 5)], [("fields", 3, 3), (ROWS_LABEL, 4, 12)],
               [("é" * 3, 2, 2), ("other", 3, 6)], []]
    for k in range(400):
        dims = layouts[k % len(layouts)] if k % 5 else \
            [("f" * rng.randrange(5), rng.randrange(4), 1),
             (rng.choice([ROWS_LABEL, "x"]), rng.randrange(5), 1)][:rng.randrange(3)]
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=a, size=b, stride=c) for a, b, c in dims]
        msg.layout.data_offset = rng.randrange(3)
        msg.data = [rng.choice([rng.uniform(-1e9, 1e9), float("nan"), float("inf")])
                    for _ in range(rng.randrange(14))]
        cdr = serialize_message(msg)
        want = labelled_rows(deserialize_message(cdr, Float64MultiArray))
        got = reader.rows(cdr)
        assert got.shape[0] == len(want), (dims, len(msg.data))
        for row, wanted in zip(got, want, strict=True):
            np.testing.assert_array_equal(row, np.array(wanted, dtype=float))
    good = serialize_message(labelled_array("a", [1.0, 2.0]))
    for damaged in (good[:3], good[:10], good[:-8], b"\x00\x01" + b"\xff" * 40):
        with pytest.raises(InvalidInput, match="malformed labelled array"):
            reader.rows(damaged)


def test_the_receive_cost_tool_measures_each_kind():
    """tools/receive_cost.py (the README's reception figure), short: a line per kind."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "receive_cost.py"
    proc = subprocess.run([sys.executable, str(tool), "300", "1"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = dict(line.split(None, 1) for line in proc.stdout.splitlines())
    assert set(lines) == {"message", "bytes"}
    for text in lines.values():  # "233.6 us CPU per message"
        assert text.endswith(" us CPU per message") and float(text.split()[0]) > 0


def test_the_clock_cost_tool_runs_the_floor_with_and_without_a_clock():
    """tools/clock_cost.py (benchmarks.md's /clock figure), short: a line per run and kind,
    the medians and their ratio; both floors answered every state."""
    import subprocess
    import sys
    from pathlib import Path

    tool = Path(__file__).resolve().parents[1] / "tools" / "clock_cost.py"
    proc = subprocess.run([sys.executable, str(tool), "200", "1"], capture_output=True,
                          text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert [line.split()[0] for line in lines[:2]] == ["floor", "floor_with_clock"]
    speeds = [float(line.split()[1]) for line in lines[:2]]
    assert all(speed > 0 and line.endswith(", 0 missed") for speed, line in
               zip(speeds, lines[:2], strict=True)), lines
    ratio = float(lines[-1].rsplit(None, 1)[1])
    assert lines[-1].startswith("with the clock over without:")
    assert ratio == pytest.approx(speeds[1] / speeds[0], abs=1e-3)
