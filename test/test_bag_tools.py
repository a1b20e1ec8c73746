"""Bags: written by kecbf_ros, read back by an independent reader (rosbags); record, play,
recover, refilter and report as a user runs them."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rclpy.duration import Duration
from rclpy.qos import QoSProfile
from rosbags.highlevel import AnyReader

from kecbf_ros.bags.bagfile import BagReader, BagWriter, message_definition
from kecbf_ros.contract import PANDA_JOINTS
from kecbf_ros.ros.messages import joint_state, labelled_array, ns_to_stamp
from kecbf_ros.ros.qos import CONTROL_QOS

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
        # a history deeper than what a test sends: reliable delivery of every sample
        self.pub = self.node.create_publisher(JointState, topic, QoSProfile(
            depth=5000, reliability=CONTROL_QOS.reliability))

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
        assert pub.pub.wait_for_all_acked(Duration(seconds=30))  # all in the recorder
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
    """Every message, in order, paced by the recording: the player's own publication times
    (DDS source timestamps) span the recording's 1.5 s divided by the rate. A player
    cannot be early, but its first publications can be late (seen under two busy loops:
    the whole span 56 ms short), so the span is measured from the first message of the
    first tenth that went out on schedule; the upper bound is loose for a loaded
    machine."""
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from kecbf_ros.ros.inbox import inbox_node, take_all

    node = Node("listener", context=ros_context)
    inbox = inbox_node(node, "inbox")
    sub = inbox.create_subscription(
        JointState, "replayed/joint_states", lambda _: None,
        QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
    proc = subprocess.Popen([*KECBF, "play", str(SAMPLE), "--topics", "franka/joint_states",
                             "--remap", "franka/joint_states:=replayed/joint_states",
                             "--rate", "0.5", "--wait", "30"],  # it starts once matched
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    received = []
    try:
        out, _ = proc.communicate(timeout=60)
        deadline = time.monotonic() + 10
        while len(received) < 1501 and time.monotonic() < deadline:
            received += take_all(sub, raw=False)
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        inbox.destroy_node()
        node.destroy_node()
    assert proc.returncode == 0, out
    assert "published 1501 messages" in out and "no subscriber matched" not in out
    assert len(received) == 1501  # reliable, deep queues on both sides
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m, _ in received]
    assert stamps == sorted(stamps)
    sent = [info["source_timestamp"] * 1e-9 for _, info in received]
    span = stamps[-1] - stamps[0]  # 1.5 s of recording, played at rate 0.5
    # its schedule, within a few ms, from some message of the first tenth on: a player
    # that ignored the rate (or ran ahead of it) fails for all of them
    assert any(sent[-1] - sent[i] >= (stamps[-1] - stamps[i]) / 0.5 - 0.05
               for i in range(len(sent) // 10))
    assert sent[-1] - sent[0] < 4 * span / 0.5  # loose: a loaded machine plays late


def test_refilter_reproduces_the_recorded_commands(tmp_path):
    from kecbf_ros.offline.refilter import refilter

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


def test_refilter_with_the_rate_limit_condition_records_it(tmp_path):
    """--torque-rate-limit replays the condition for a rate-limited robot: it is in the
    summary and in the output's filter metadata, and the commands differ from a replay
    that does not model it (--torque-rate-limit 0) while staying finite."""
    from kecbf_ros.offline.refilter import recorded_parameters, refilter

    proc = subprocess.run([*KECBF, "refilter", str(SAMPLE), "--torque-rate-limit", "1000",
                           "--gamma", "50", "--k-max", "0.3", "-o", str(tmp_path / "rate")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["torque_rate_limit"] == 1000.0
    recorded = recorded_parameters(BagReader(tmp_path / "rate.mcap"))
    assert recorded["rate_limit_condition"] is True
    assert recorded["robot_torque_rate_limit"] == 1000.0
    plain = refilter(SAMPLE, tmp_path / "plain.mcap", gamma=50, k_max=0.3, plot=False,
                     torque_rate_limit=0.0)
    assert plain["torque_rate_limit"] == 0.0
    with_limit, without = (np.array([m.effort for _, m in read_with_rosbags(
        tmp_path / name)["franka/torque_command"]]) for name in ("rate.mcap", "plain.mcap"))
    assert np.isfinite(with_limit).all() and np.abs(with_limit - without).max() > 1e-3


def test_report_makes_figures_and_tables(tmp_path):
    proc = subprocess.run([*KECBF, "report", str(SAMPLE), "--out", str(tmp_path), "--csv"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for name in ("kinetic_energy.png", "power.png", "torques.png", "ee_trajectory.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    table = (tmp_path / "franka__joint_states.csv").read_text().splitlines()
    assert len(table) == 1502 and "position.6" in table[0]
    # every command's status, counted by name, against the bag's own status column read
    # by an independent reader (rosbags)
    from kecbf_ros.contract import STATUS_FIELDS
    from kecbf_ros.core.result import FilterStatus

    codes = [m.data[STATUS_FIELDS.index("status")]
             for _, m in read_with_rosbags(SAMPLE)["kecbf/status"]]
    expected = {}
    for code in codes:
        name = FilterStatus.from_code(code).value
        expected[name] = expected.get(name, 0) + 1
    counts = json.loads((tmp_path / "status_counts.json").read_text())
    assert counts == expected and sum(counts.values()) == 1501
    assert set(counts) <= {"inactive", "active", "saturated"} and counts["active"] > 0
    for name, n in counts.items():
        assert f"  {name}" in proc.stdout and f" {n} " in proc.stdout


def test_bad_bag_paths_are_clear_errors(tmp_path):
    proc = subprocess.run([*KECBF, "report", str(tmp_path / "nope.mcap")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr


def test_play_says_when_nobody_matched_before_it_started():
    proc = subprocess.run([*KECBF, "play", str(SAMPLE), "--topics", "franka/joint_states",
                           "--remap", "franka/joint_states:=nobody/listens", "--rate", "20",
                           "--wait", "0.2"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "no subscriber matched on ['/nobody/listens'] within --wait 0.2 s" in proc.stderr


@pytest.mark.parametrize("args, text", [
    (["play", str(SAMPLE), "--topics", "nope"], "not in the bag"),
    (["play", str(SAMPLE), "--rate", "0"], "--rate must be > 0"),
])
def test_play_refuses_bad_arguments(args, text):
    proc = subprocess.run([*KECBF, *args], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and text in proc.stderr
    assert BagReader(SAMPLE).topics()  # the bag is untouched


def test_serialize_gives_the_wire_length_for_every_sample_message():
    """rclpy's serialize_message may pad or leave junk; ours matches what DDS sent (every
    topic with an rclpy type: /tf's tf2_msgs come from the rosbags typestore)."""
    from kecbf_ros.bags.bagfile import serialize
    from kecbf_ros.contract import RECORDED_TOPICS

    for m in BagReader(SAMPLE).messages(list(RECORDED_TOPICS)):
        assert len(serialize(m.decode())) == len(m.data), m.topic


def test_bag_topic_names():
    from kecbf_ros.bags.recorder import bag_topic_name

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


def _damaged_bags(folder: Path) -> dict[str, Path]:
    """An empty file, random bytes, the sample cut at 60 %, the sample with 4 kB in the
    middle of its largest chunk overwritten."""
    data = SAMPLE.read_bytes()
    rng = np.random.default_rng(7)
    bags = {"empty": b"", "random": rng.bytes(5000), "truncated": data[: len(data) * 6 // 10]}
    with open(SAMPLE, "rb") as f:  # the middle of its largest chunk (compressed messages)
        chunk = max(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_length)
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    bags["corrupted"] = data[:middle] + rng.bytes(4096) + data[middle + 4096:]
    out = {}
    for name, content in bags.items():
        out[name] = folder / f"{name}.mcap"
        out[name].write_bytes(content)
    return out


def _tool_args(tool: str, bag: Path, folder: Path) -> list[str]:
    return {"report": ["report", str(bag), "--out", str(folder / "r")],
            "refilter": ["refilter", str(bag), "-o", str(folder / "x.mcap")],
            "play": ["play", str(bag), "--rate", "100", "--wait", "0"]}[tool]


@pytest.mark.parametrize("kind", ["empty", "random", "corrupted"])
@pytest.mark.parametrize("tool", ["report", "refilter", "play"])
def test_damaged_bags_are_clear_errors_in_every_tool(tmp_path, tool, kind):
    bag = _damaged_bags(tmp_path)[kind]
    proc = subprocess.run([*KECBF, *_tool_args(tool, bag, tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert str(bag) in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    reason = {"empty": "is empty (0 bytes)", "random": "is not an MCAP file",
              "corrupted": "is damaged"}[kind]
    assert reason in proc.stderr, proc.stderr


@pytest.mark.parametrize("tool", ["report", "refilter", "play"])
def test_a_bag_cut_off_is_read_up_to_its_last_whole_chunk_and_the_cut_said(tmp_path, tool):
    """The sample cut at 60 % (a recorder killed mid-chunk): every tool reads it up to its
    last whole chunk, finishes (exit 0), and says on stderr where it stopped and that kecbf
    recover saves the same messages in a closed bag."""
    bag = _damaged_bags(tmp_path)["truncated"]
    proc = subprocess.run([*KECBF, *_tool_args(tool, bag, tmp_path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, (proc.stdout, proc.stderr)
    assert f"{bag} was cut off" in proc.stderr and "kecbf recover" in proc.stderr, \
        proc.stderr
    assert "Traceback" not in proc.stderr
    if tool == "refilter":
        replay = json.loads(proc.stdout)
        assert replay["bag_cut"] and 0 < replay["commands"] < 1501
        assert replay["max_abs_diff_to_recorded_Nm"] <= 1e-9


@pytest.mark.parametrize("kind", ["empty", "random"])
def test_recover_refuses_what_is_not_a_bag(tmp_path, kind):
    bag = _damaged_bags(tmp_path)[kind]
    proc = subprocess.run([*KECBF, "recover", str(bag), "-o", str(tmp_path / "out.mcap")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and str(bag) in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("kind", ["truncated", "corrupted"])
def test_recover_saves_the_intact_messages_and_says_where_the_damage_is(tmp_path, kind):
    bag, out = _damaged_bags(tmp_path)[kind], tmp_path / "out.mcap"
    proc = subprocess.run([*KECBF, "recover", str(bag), "-o", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "readable up to about byte" in proc.stdout
    got = read_with_rosbags(out)
    states = [m.header.stamp for _, m in got["franka/joint_states"]]
    original = [m.header.stamp for _, m in read_with_rosbags(SAMPLE)["franka/joint_states"]]
    assert 0 < len(states) < len(original)
    assert states == original[: len(states)]  # a prefix, nothing garbled


def test_a_flushed_chunk_is_readable_while_the_writer_is_open(tmp_path):
    """The recorder's durability rests on mcap's private chunk flush: if a new mcap drops
    or changes it, this fails."""
    import shutil

    from kecbf_ros.bags.recovery import recover

    path = tmp_path / "open.mcap"
    writer = BagWriter(path)
    for k in range(20):
        writer.write_message("franka/joint_states", joint_state(
            ["a"], ns_to_stamp(k), [float(k)], [0.0], [0.0]), k)
    writer.flush_chunk()
    shutil.copy(path, tmp_path / "copy.mcap")  # what a SIGKILL now would leave
    result = recover(tmp_path / "copy.mcap", tmp_path / "saved.mcap")
    writer.close()
    assert result.messages == 20
    assert [m.position[0] for _, m in read_with_rosbags(tmp_path / "saved.mcap")[
        "franka/joint_states"]] == list(range(20))


def _without_metadata(out, *sources):
    """A bag of the given (bag, topics) pairs' messages, without any metadata."""
    with BagWriter(out) as writer:
        for source, topics in sources:
            for message in BagReader(source).messages(topics):
                writer.add_topic(message.topic, message.type_name)
                writer.write(message.topic, message.data, message.log_time_ns)
    return out


def test_refilter_of_a_bag_without_metadata_takes_the_compensation_from_the_status(tmp_path):
    """A bag recorded without the bringup (no kecbf_filter metadata): kecbf/status tells
    command_delay, the hold condition and the rate limit's condition, so a replay gives the
    recorded commands back (the other parameters are the defaults on both sides)."""
    from kecbf_ros.offline.refilter import recorded_parameters, refilter

    inputs = (SAMPLE, ("franka/joint_states", "kecbf/nominal_torque"))
    plain = _without_metadata(tmp_path / "plain.mcap", inputs,
                              (SAMPLE, ("franka/torque_command", "kecbf/status")))
    filtered = tmp_path / "filtered.mcap"
    refilter(plain, filtered, plot=False, hold_condition=True, command_delay=0.001,
             torque_rate_limit=1000.0)
    bare = _without_metadata(tmp_path / "bare.mcap", inputs,
                             (filtered, ("franka/torque_command", "kecbf/status")))
    found = recorded_parameters(BagReader(bare))
    assert found["command_delay"] == 0.001 and found["hold_condition"] is True
    assert found["rate_limit_condition"] is True and found["robot_torque_rate_limit"] == 1000.0
    again = refilter(bare, tmp_path / "again.mcap", plot=False)
    assert again["commands"] == 1501
    assert again["max_abs_diff_to_recorded_Nm"] <= 1e-9



def _sample_inputs():
    """The sample bag's joint states [(stamp ns, q, dq)] and nominals {stamp ns: u}."""
    states, nominals = [], {}
    for m in BagReader(SAMPLE).messages(["franka/joint_states", "kecbf/nominal_torque"]):
        msg = m.decode()
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        if m.topic == "franka/joint_states":
            states.append((stamp, np.array(msg.position), np.array(msg.velocity)))
        else:
            nominals[stamp] = np.array(msg.effort)
    return states, nominals

@pytest.mark.parametrize("clock_offset_ns", [0, 3_000])
def test_refilter_reproduces_a_run_with_stale_states(tmp_path, clock_offset_ns):
    """The filter node's calls on a recording in which some states went stale before the
    node answered them (a loaded machine): it prepared each state as it came, and for a
    stale one sent zero torque stamped with its clock (11 ms on: the stamp of a later
    state, or 3 us from it) instead of a command. The robot applied that zero, so the
    rate-limit condition's applied torque moved; the state never answered leaves the
    velocity limiter as it was. A replay meets every command."""
    from kecbf_ros.contract import STATUS_FIELDS
    from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
    from kecbf_ros.core.robot_model import ArmModel
    from kecbf_ros.offline.refilter import refilter
    from kecbf_ros.ros.messages import status_message
    from kecbf_ros.ros.status import zero_torque_status

    states, nominals = _sample_inputs()
    node_parameters = {"gamma": 50.0, "k_max": 0.3, "hold_condition": False,
                       "rate_limit_condition": True, "robot_torque_rate_limit": 1000.0}
    params = FilterParams.from_node_parameters(node_parameters)
    model = ArmModel()
    core = EnergyFilter(model, params)
    names = PANDA_JOINTS
    path = tmp_path / "stale.mcap"
    stale = 0
    with BagWriter(path) as writer:
        writer.add_metadata("kecbf_filter", node_parameters)
        for k, (stamp, q, dq) in enumerate(states):
            if k % 40 == 39:  # a spike the limiter would clip, on a state that goes stale
                dq = dq + 3.0
            writer.write_message("franka/joint_states",
                                 joint_state(names, ns_to_stamp(stamp), q, dq), stamp)
            writer.write_message("kecbf/nominal_torque",
                                 joint_state(names, ns_to_stamp(stamp), effort=nominals[stamp]),
                                 stamp)
            core.prepare(q, dq, stamp * 1e-9)
            if k % 40 == 39:
                now = stamp + 11_000_000 + clock_offset_ns
                core.record_command(now * 1e-9, np.zeros(7))
                torque = np.zeros(7)
                energy = model.kinetic_energy(q, dq)
                status = labelled_array(STATUS_FIELDS,
                                        zero_torque_status(now * 1e-9, energy, params))
                stale += 1
            else:
                now = stamp
                result = core.step(q, dq, nominals[stamp], stamp * 1e-9)
                torque, status = result.torque, status_message(stamp * 1e-9, result)
            writer.write_message("franka/torque_command",
                                 joint_state(names, ns_to_stamp(now), effort=torque), stamp)
            writer.write_message("kecbf/status", status, stamp)
    replay = refilter(path, tmp_path / "replay.mcap", plot=False)
    assert replay["commands"] == len(states) - stale and stale >= 30
    assert replay["max_abs_diff_to_recorded_Nm"] <= 1e-9


def test_refilter_aims_at_the_persons_point_the_node_had(tmp_path):
    """A person tracker whose points come 30 ms after their stamps (a camera): at each state
    the node aims the contact rows at the newest point it has received, not the newest
    stamped before the state; the status's human_point_age says which, and a replay aims
    at that one and gives every command back."""
    from geometry_msgs.msg import PointStamped

    from kecbf_ros.core.energy_filter import EnergyFilter, FilterParams
    from kecbf_ros.core.robot_model import ArmModel
    from kecbf_ros.offline.refilter import refilter
    from kecbf_ros.ros.messages import status_message

    node_parameters = {"k_max": 1000.0, "contact_frames": ["panda_hand_tcp"],
                       "contact_energy_limits": [0.002], "contact_body_regions": [],
                       "hold_condition": False, "rate_limit_condition": False}
    core = EnergyFilter(ArmModel(), FilterParams.from_node_parameters(node_parameters))
    names = PANDA_JOINTS
    states, nominals = _sample_inputs()
    ms, latency = 1_000_000, 30_000_000
    path = tmp_path / "person.mcap"
    held, aimed_older = None, 0
    with BagWriter(path) as writer:
        writer.add_metadata("kecbf_filter", node_parameters)
        for stamp, q, dq in states:
            if stamp % (10 * ms) == 0:  # a point stamped now, received 30 ms later
                point = PointStamped()
                point.header.stamp = ns_to_stamp(stamp)
                point.header.frame_id = "panda_link0"
                point.point.x, point.point.y, point.point.z = 0.5, 0.2 + stamp * 1e-9, 0.4
                writer.write_message("kecbf/human_point", point, stamp + latency)
            received = stamp - latency  # the newest point the node has now
            if received >= 0:
                held = (received - received % (10 * ms),
                        np.array([0.5, 0.2 + (received - received % (10 * ms)) * 1e-9, 0.4]))
            writer.write_message("franka/joint_states",
                                 joint_state(names, ns_to_stamp(stamp), q, dq), stamp)
            writer.write_message("kecbf/nominal_torque",
                                 joint_state(names, ns_to_stamp(stamp), effort=nominals[stamp]),
                                 stamp)
            result = core.step(q, dq, nominals[stamp], stamp * 1e-9,
                               human_point=None if held is None else held[1])
            age = -1.0 if held is None else (stamp - held[0]) * 1e-9
            aimed_older += int(age >= 0.03)
            writer.write_message("franka/torque_command",
                                 joint_state(names, ns_to_stamp(stamp), effort=result.torque),
                                 stamp)
            writer.write_message("kecbf/status",
                                 status_message(stamp * 1e-9, result, human_point_age=age),
                                 stamp)
    assert aimed_older > 1000  # the node mostly aimed at a point 30-40 ms old
    replay = refilter(path, tmp_path / "replay.mcap", plot=False)
    assert replay["commands"] == len(states)
    assert replay["max_abs_diff_to_recorded_Nm"] <= 1e-9

    def human_ages(bag):
        from kecbf_ros.contract import STATUS_FIELDS

        i = STATUS_FIELDS.index("human_point_age")
        return [m.decode().data[i] for m in BagReader(bag).messages(["kecbf/status"])]

    # the replay's own status says the same (so it can be replayed in turn)
    np.testing.assert_allclose(human_ages(tmp_path / "replay.mcap"), human_ages(path),
                               atol=1e-9)


def test_commands_without_nominal_counts_the_filtered_ones_only():
    """summary.json's commands_without_nominal: the commands filtered with no usable nominal
    (nominal_age -1) while the sim stepped; a stale state's zero torques (stale_state 1)
    are not filtered and not counted, nor what comes after the last step; an older bag
    without stale_state counts every nominal_age -1; a bag without nominal_age: None."""
    from kecbf_ros.contract import GROUND_TRUTH_FIELDS, STATUS_FIELDS, labelled_row
    from kecbf_ros.offline.analysis import RunData, commands_without_nominal

    def status(stamp, nominal_age, stale_state):
        return labelled_row(STATUS_FIELDS, {**dict.fromkeys(STATUS_FIELDS, 0.0),
                                            "stamp_s": stamp, "nominal_age": nominal_age,
                                            "stale_state": stale_state})

    truth = np.zeros((3, len(GROUND_TRUTH_FIELDS)))
    truth[:, GROUND_TRUTH_FIELDS.index("stamp_s")] = [0.0, 0.001, 0.002]
    rows = [status(0.0, 0.0005, 0.0), status(0.001, -1.0, 0.0), status(0.001, -1.0, 1.0),
            status(0.002, -1.0, 0.0), status(0.003, -1.0, 0.0)]  # the last: the sim stopped
    run = RunData(status=np.array(rows, dtype=float), truth=truth)
    assert commands_without_nominal(run) == 2
    run.status[:, STATUS_FIELDS.index("stale_state")] = np.nan  # a bag before the field
    assert commands_without_nominal(run) == 3
    run.status[:, STATUS_FIELDS.index("nominal_age")] = np.nan
    assert commands_without_nominal(run) is None


def test_realtime_factor_counts_the_steps_the_recorder_lost():
    """The loop's realtime_factor is sim seconds per wall second between the first and the
    last ground truth in the bag: the steps the recorder lost between them (its
    kecbf_recorder metadata) count, so a starved recorder does not make a loop that kept
    its schedule look slow; a bag without that record counts what it holds."""
    import json

    from kecbf_ros.contract import GROUND_TRUTH, GROUND_TRUTH_FIELDS
    from kecbf_ros.offline.analysis import RunData, summarize

    def loop_figures(run):
        return summarize(run, 1.0)

    wall = np.arange(1001) * 1e-3  # a loop that kept its 1 kHz schedule
    kept = np.r_[0:300, 700:1001]  # the recorder lost 400 ground truths in between
    truth = np.zeros((len(kept), len(GROUND_TRUTH_FIELDS)))
    run = RunData(truth=truth, truth_wall_t=wall[kept], metadata={
        "kecbf_recorder": {"lost_messages": json.dumps({GROUND_TRUTH: 400, "other": 7})}})
    assert loop_figures(run)["realtime_factor"] == pytest.approx(1.0)
    run.metadata = {}  # an older bag: only what it holds
    assert loop_figures(run)["realtime_factor"] == pytest.approx(0.6)


def test_the_cycle_breakdown_tool_splits_each_cycle_into_its_hops():
    """tools/cycle_breakdown.py on the sample bag (lockstep): per stamp, state -> command is
    state -> nominal + nominal -> command, and the cycle is state -> command + command ->
    next state, all from the publishers' own times; a missing bag is one line, exit 2."""
    import importlib.util

    tool = REPO / "tools" / "cycle_breakdown.py"
    spec = importlib.util.spec_from_file_location("cycle_breakdown", tool)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    hops = {k: np.array(v) for k, v in module.breakdown(SAMPLE).items()}
    assert len(hops["state -> nominal"]) == len(hops["state -> command"]) == 1501
    assert len(hops["cycle"]) == len(hops["command -> next state"]) == 1500
    assert (hops["state -> nominal"] > 0).all() and (hops["nominal -> command"] > 0).all()
    np.testing.assert_allclose(hops["state -> nominal"] + hops["nominal -> command"],
                               hops["state -> command"], atol=1e-6)
    np.testing.assert_allclose(hops["state -> command"][:-1] + hops["command -> next state"],
                               hops["cycle"], atol=1e-6)
    proc = subprocess.run([sys.executable, str(tool), str(SAMPLE)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert [line.split(":")[0] for line in proc.stdout.splitlines()] == list(module.HOPS)
    proc = subprocess.run([sys.executable, str(tool), "/nonexistent/run.mcap"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "does not exist" in proc.stderr
