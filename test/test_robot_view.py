"""The arm seen: /robot_description, /tf and /tf_static in the bags of kecbf run, kecbf
record and kecbf refilter (checked against the model's forward kinematics, read by rosbags
and by Foxglove's own decoders); kecbf view as a WebSocket client sees it; kecbf render."""

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from rosbags.highlevel import AnyReader

from kecbf_ros.contract import JOINT_STATES, PANDA_EE_FRAME, PANDA_JOINTS

KECBF = [sys.executable, "-m", "kecbf_ros.cli"]
DECODER = Path(__file__).parent / "foxglove_decode"


def _pose(transform) -> pin.SE3:
    t, r = transform.translation, transform.rotation
    return pin.SE3(pin.Quaternion(r.w, r.x, r.y, r.z).toRotationMatrix(),
                   np.array([t.x, t.y, t.z]))


def _chain(tree: dict, root: str, link: str) -> pin.SE3:
    """The pose of ``link`` in ``root`` composed from child -> (parent, transform)."""
    pose = pin.SE3.Identity()
    while link != root:
        parent, transform = tree[link]
        pose = transform * pose
        link = parent
    return pose


def read_view(bag: Path) -> dict:
    """The bag as rosbags reads it with its Jazzy typestore: description, static tree,
    every /tf with its stamp, and the joint positions per stamp."""
    out = {"description": [], "static": {}, "tf": [], "q": {}, "qos": {}}
    with AnyReader([bag]) as reader:
        for c in reader.connections:
            out["qos"][c.topic] = c.ext.offered_qos_profiles
        for connection, _, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            if connection.topic == "/robot_description":
                out["description"].append(msg.data)
            elif connection.topic == "/tf_static":
                out["static"].update({t.child_frame_id: (t.header.frame_id, _pose(t.transform))
                                      for t in msg.transforms})
            elif connection.topic == "/tf":
                stamps = {(t.header.stamp.sec, t.header.stamp.nanosec) for t in msg.transforms}
                assert len(stamps) == 1
                out["tf"].append((stamps.pop(), {t.child_frame_id: (t.header.frame_id,
                                                                    _pose(t.transform))
                                                 for t in msg.transforms}))
            elif connection.topic == JOINT_STATES:
                stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
                index = {n: i for i, n in enumerate(msg.name)}
                out["q"][stamp] = np.array([msg.position[index[n]] for n in PANDA_JOINTS])
    return out


def assert_tf_matches_the_model(view: dict, arm_model, samples: int = 6) -> None:
    """At several stamps, root -> hand TCP composed from /tf and /tf_static equals the
    arm model's forward kinematics at the recorded joint positions of that stamp."""
    assert len(view["description"]) == 1 and "<robot" in view["description"][0]
    assert view["tf"], "no /tf"
    for k in np.linspace(0, len(view["tf"]) - 1, samples).astype(int):
        stamp, moving = view["tf"][k]
        q = view["q"][stamp]  # stamped like the joint state it was computed from
        tree = {**view["static"], **moving}
        pose = _chain(tree, "panda_link0", PANDA_EE_FRAME)
        data = arm_model.model.createData()
        pin.framesForwardKinematics(arm_model.model, data, q)
        expected = data.oMf[arm_model.model.getFrameId(PANDA_EE_FRAME)]
        np.testing.assert_allclose(pose.translation, expected.translation, atol=1e-9)
        np.testing.assert_allclose(pose.rotation, expected.rotation, atol=1e-9)


def test_the_link_tree_composes_to_the_models_forward_kinematics(arm_model):
    from kecbf_ros.core.link_tree import LinkTree
    from kecbf_ros.paths import panda_urdf_path

    tree = LinkTree(panda_urdf_path().read_text())
    static = {t.child: t for t in tree.static_transforms()}
    assert set(static) == {"panda_link8", "panda_hand", "panda_hand_tcp", "panda_leftfinger",
                           "panda_rightfinger"}
    rng = np.random.default_rng(3)
    for q in rng.uniform(-2.0, 2.0, (5, 7)):
        moving = {t.child: t for t in tree.moving_transforms(q)}
        assert set(moving) == {f"panda_link{i}" for i in range(1, 8)}
        links = {c: (t.parent, pin.XYZQUATToSE3(np.array([*t.translation, *t.rotation])))
                 for c, t in {**static, **moving}.items()}
        data = arm_model.model.createData()
        pin.framesForwardKinematics(arm_model.model, data, q)
        expected = data.oMf[arm_model.model.getFrameId(PANDA_EE_FRAME)]
        pose = _chain(links, "panda_link0", PANDA_EE_FRAME)
        np.testing.assert_allclose(pose.homogeneous, expected.homogeneous, atol=1e-12)


@pytest.fixture(scope="module")
def run_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("view") / "run"
    proc = subprocess.run([*KECBF, "run", "--scenario", "step", "--duration", "1.0", "--out",
                           str(out), "--no-plots"], capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return Path(json.loads((out / "summary.json").read_text())["bag"])


def test_the_tf_template_writes_the_bytes_rosbags_serializes():
    """/tf is refilled in place every 10 ms: the same bytes as rosbags' own serialization
    of the same transforms, for any pose and stamp (on the Panda and a UR5)."""
    from kecbf_ros.bags.robot_view import RobotView
    from kecbf_ros.bags.typestore import tf_message_cdr
    from kecbf_ros.robots import robot

    rng = np.random.default_rng(3)
    for name in ("panda", "ur5"):
        arm = robot(name)
        view = RobotView(arm.urdf.read_text(), arm.joint_names)
        for _ in range(50):
            q = np.array(arm.home) + rng.normal(size=arm.dof)
            stamp = int(rng.integers(0, 2**31 * 10**9))
            assert view.tf_cdr(q, stamp) == \
                tf_message_cdr(view.tree.moving_transforms(q), stamp), name


def test_a_runs_bag_holds_the_robot_view_as_rosbags_reads_it(run_bag, arm_model):
    view = read_view(run_bag)
    assert_tf_matches_the_model(view, arm_model)
    # at least 100 Hz over the run's 1001 states; the fixed joints once
    assert len(view["tf"]) >= 100 and len(view["static"]) == 5
    for latched in ("/robot_description", "/tf_static"):
        assert view["qos"][latched][0].durability.name == "TRANSIENT_LOCAL"


def _foxglove_decode(records: list[tuple[str, bytes]]) -> list[dict]:
    """Decoded by Foxglove's @foxglove/rosmsg + @foxglove/rosmsg2-serialization (npm)."""
    if shutil.which("node") is None or not (DECODER / "node_modules").is_dir():
        pytest.skip("node or the decoder's npm packages are missing (make setup installs "
                    "them when npm is there)")
    lines = "".join(json.dumps({"schema": s, "data": base64.b64encode(d).decode()}) + "\n"
                    for s, d in records)
    out = subprocess.run(["node", str(DECODER / "decode.js")], input=lines,
                         capture_output=True, text=True, timeout=60, check=True)
    return [json.loads(line) for line in out.stdout.splitlines()]


def test_foxglove_s_own_decoders_read_the_bag(run_bag):
    """The schema texts and the CDR as the Foxglove app decodes them: every robot-view
    message and a joint state, the values equal to rosbags'."""
    from kecbf_ros.bags.bagfile import BagReader

    reader = BagReader(run_bag)
    from mcap.reader import make_reader

    with open(reader.path, "rb") as f:
        mcap = make_reader(f)
        schemas = {c.topic: mcap.get_summary().schemas[c.schema_id].data.decode()
                   for c in mcap.get_summary().channels.values()}
    picked = [m for m in reader.messages(["/robot_description", "/tf_static", "/tf"])][:20]
    picked += [next(iter(reader.messages([JOINT_STATES])))]
    decoded = _foxglove_decode([(schemas[m.topic], m.data) for m in picked])
    assert len(decoded) == len(picked)
    with AnyReader([run_bag]) as ros:
        types = {c.topic: c.msgtype for c in ros.connections}
        for m, fox in zip(picked, decoded, strict=True):
            ref = ros.deserialize(m.data, types[m.topic])
            if m.topic == "/robot_description":
                assert fox["data"] == ref.data
            elif m.topic == JOINT_STATES:
                np.testing.assert_array_equal(fox["position"], ref.position)
                assert fox["name"] == list(ref.name)
            else:
                assert [t["child_frame_id"] for t in fox["transforms"]] == \
                       [t.child_frame_id for t in ref.transforms]
                for a, b in zip(fox["transforms"], ref.transforms, strict=True):
                    r = a["transform"]["rotation"]
                    assert [r["x"], r["y"], r["z"], r["w"]] == \
                           [b.transform.rotation.x, b.transform.rotation.y,
                            b.transform.rotation.z, b.transform.rotation.w]
                    assert a["header"]["stamp"] == {"sec": b.header.stamp.sec,
                                                    "nanosec": b.header.stamp.nanosec}


def test_refilter_writes_the_robot_view_of_the_recording(run_bag, tmp_path, arm_model):
    from kecbf_ros.offline.refilter import refilter

    summary = refilter(run_bag, tmp_path / "replay.mcap", plot=False)
    assert summary["robot_view"] == "ok"
    view = read_view(tmp_path / "replay.mcap")
    view["q"] = read_view(run_bag)["q"]  # the replay has no joint states; the source does
    assert_tf_matches_the_model(view, arm_model)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _sim():
    return subprocess.Popen([sys.executable, "-m", "sim_bridge.sim_node", "--ros-args",
                             "-p", "mode:=realtime", "-p", "clock:=wall"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


RECORDED = 600  # joint states the recorder's test waits for: 60 /tf to check


def _wait_for_states(bag: Path, count: int, timeout: float) -> None:
    """Until the bag being written holds ``count`` joint states, read up to its last whole
    chunk (a count, not a time: the pace a loaded machine keeps does not matter)."""
    from kecbf_ros.bags.bagfile import BagReader
    from kecbf_ros.errors import BagError

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        time.sleep(0.5)
        try:
            if sum(1 for _ in BagReader(bag).messages([JOINT_STATES])) >= count:
                return
        except (BagError, OSError):  # not yet created, or no whole chunk yet
            continue
    raise AssertionError(f"{bag}: fewer than {count} joint states after {timeout:g} s")


def test_kecbf_record_takes_the_published_description(tmp_path, arm_model):
    from kecbf_ros.bags.bagfile import RECORDER_METADATA, BagReader
    from kecbf_ros.bringup.processes import stop_processes

    sim = _sim()
    rec = subprocess.Popen([*KECBF, "record", JOINT_STATES, "-o", str(tmp_path / "r.mcap")],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:  # until the bag holds RECORDED states (its chunks are flushed once a second)
        _wait_for_states(tmp_path / "r.mcap", RECORDED, timeout=120)
    finally:
        stop_processes([rec, sim])
    view = read_view(tmp_path / "r.mcap")
    assert len(view["q"]) >= RECORDED, rec.stdout.read()
    assert_tf_matches_the_model(view, arm_model)
    meta = BagReader(tmp_path / "r.mcap").metadata_values(RECORDER_METADATA)
    assert meta["robot_description"] == "/robot_description"  # the sim's, as published
    # 100 Hz of the states recorded: from the first state drawn (the recorder draws once
    # it has the description, which may come after the first states), a /tf for each
    # state 10 ms of stamps after the last one drawn (each tenth of a 1 kHz stream,
    # whatever pace the sim kept: counted from the recorded stamps, not the wall clock)
    from kecbf_ros.bags.robot_view import TF_PERIOD_NS

    states = list(view["q"])  # the states in the order the bag holds them
    first = states.index(view["tf"][0][0])
    drawn, last = [], None
    for sec, nanosec in states[first:]:
        stamp = sec * 1_000_000_000 + nanosec
        if last is None or stamp - last >= TF_PERIOD_NS or stamp < last:
            drawn.append((sec, nanosec))
            last = stamp
    tf = [stamp for stamp, _ in view["tf"]]
    # (the recorder stopped by its signal may have written the last state, not its /tf)
    assert tf == drawn[:len(tf)] and len(drawn) - len(tf) <= 1, (len(tf), len(drawn))
    assert meta["tf_messages"] == len(tf)


def test_kecbf_record_refuses_to_write_the_view_and_record_it_too(tmp_path):
    out = subprocess.run([*KECBF, "record", "/tf", JOINT_STATES, "-o", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--no-robot-view" in out.stderr, out.stderr


def _connect(url: str):
    """A WebSocket to the Foxglove server at ``url`` (protocol foxglove.sdk.v1, the SDK's),
    once it listens; no size limit (a mesh is megabytes)."""
    from websockets.sync.client import connect

    deadline = time.monotonic() + 30
    while True:
        try:
            return connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=5,
                           max_size=None)
        except OSError:
            assert time.monotonic() < deadline, f"no server at {url}"
            time.sleep(0.2)


class _Client:
    """The Foxglove WebSocket protocol's client side, on a connection."""

    def __init__(self, ws):
        self.ws, self.channels, self.info = ws, {}, None

    def advertised(self, count: int, timeout: float = 10) -> dict:
        deadline = time.monotonic() + timeout
        while len(self.channels) < count and time.monotonic() < deadline:
            message = self.ws.recv(timeout=timeout)
            if isinstance(message, str):
                op = json.loads(message)
                if op["op"] == "serverInfo":
                    self.info = op
                elif op["op"] == "advertise":
                    self.channels.update({c["topic"]: c for c in op["channels"]})
        return self.channels

    def subscribe(self, topics) -> dict[int, str]:
        ids = {i: topic for i, topic in enumerate(topics, 1)}
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": self.channels[t]["id"]} for i, t in ids.items()]}))
        return ids

    def messages(self, seconds: float) -> list[tuple[int, bytes]]:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                message = self.ws.recv(timeout=max(0.01, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(message, bytes) and message[0] == 0x01:  # message data
                (subscription,) = struct.unpack_from("<I", message, 1)
                out.append((subscription, message[1 + 4 + 8:]))
        return out

    def fetch(self, uri: str, request: int = 1) -> tuple[int, bytes]:
        self.ws.send(json.dumps({"op": "fetchAsset", "uri": uri, "requestId": request}))
        while True:
            message = self.ws.recv(timeout=10)
            if isinstance(message, bytes) and message[0] == 0x04:  # fetch asset response
                rid, status, length = struct.unpack_from("<IBI", message, 1)
                assert rid == request
                return status, message[10 + length:]


def test_kecbf_view_serves_the_running_arm_to_a_foxglove_client(tmp_path):
    from kecbf_ros.bringup.processes import stop_processes

    port = _free_port()
    sim = _sim()
    view = subprocess.Popen([*KECBF, "view", "--port", str(port)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        assert f"ws://127.0.0.1:{port}" in view.stdout.readline()
        with _connect(f"ws://127.0.0.1:{port}") as ws:
            _check_the_view(_Client(ws))
        # a second server on the same port: one clear line, exit code 2
        again = subprocess.run([*KECBF, "view", "--port", str(port)], capture_output=True,
                               text=True, timeout=60)
        assert again.returncode == 2 and again.stderr.count("\n") == 1, again.stderr
        assert f"127.0.0.1:{port}" in again.stderr and "--port" in again.stderr
    finally:
        stop_processes([view, sim])


def _check_the_view(client: _Client) -> None:
    """Advertised with ros2msg schemas, the assets capability, the arm's streams at about
    the relay rate, the latched ones to a late subscriber, the meshes and nothing else."""
    channels = client.advertised(9)
    assert {"/tf", "/tf_static", "/robot_description", JOINT_STATES, "kecbf/status",
            "franka/torque_command", "kecbf/nominal_torque", "sim/ground_truth",
            "/diagnostics"} <= set(channels)
    assert channels["/tf"]["schemaName"] == "tf2_msgs/msg/TFMessage"
    assert {c["encoding"] for c in channels.values()} == {"cdr"}
    assert {c["schemaEncoding"] for c in channels.values()} == {"ros2msg"}
    assert "assets" in client.info["capabilities"]
    time.sleep(3.0)  # the description and the first states have reached the view
    ids = client.subscribe(["/tf", JOINT_STATES, "/robot_description", "/tf_static"])
    got = {}
    for sub, payload in client.messages(2.0):
        got.setdefault(ids[sub], []).append(payload)
    # latched ones sent to the late subscriber; the streams at about --rate (100/s)
    assert len(got.get("/robot_description", [])) >= 1
    assert len(got.get("/tf_static", [])) >= 1
    assert 100 <= len(got.get("/tf", [])) <= 260 and len(got.get(JOINT_STATES, [])) >= 100
    decoded = _foxglove_decode([(channels["/tf"]["schema"], got["/tf"][-1]),
                                (channels["/robot_description"]["schema"],
                                 got["/robot_description"][0])])
    assert len(decoded[0]["transforms"]) == 7 and "<robot" in decoded[1]["data"]
    # the meshes the URDF names, and nothing else
    status, mesh = client.fetch(
        "package://example-robot-data/robots/panda_description/meshes/visual/link0.dae")
    assert status == 0 and b"COLLADA" in mesh[:2000]
    status, _ = client.fetch("file:///etc/passwd", request=2)
    assert status != 0


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_render_makes_a_playable_video_of_the_run(run_bag, tmp_path, suffix):
    out = tmp_path / f"run{suffix}"
    proc = subprocess.run([*KECBF, "render", str(run_bag), "-o", str(out), "--fps", "20",
                           "--size", "320x240"], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert "frames" in proc.stderr  # the progress bar
    with AnyReader([run_bag]) as reader:
        times = [t for _, t, _ in reader.messages()]
    expected = int((max(times) - min(times)) * 1e-9 * 20) + 1  # the bag's length at 20 fps
    if suffix == ".mp4":
        import imageio_ffmpeg

        frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(out))
        reader = imageio_ffmpeg.read_frames(str(out))
        meta = next(reader)
        assert meta["size"] == (320, 240 + 128)
        first = next(reader)
        assert len(first) == 320 * (240 + 128) * 3 and len(set(first)) > 10  # a picture
    else:
        from PIL import Image

        with Image.open(out) as gif:
            frames = gif.n_frames
            assert gif.size == (320, 240 + 128)
    assert frames == expected, (frames, expected)


def test_render_of_a_bag_without_joint_states_says_what_is_missing(run_bag, tmp_path):
    from kecbf_ros.bags.bagfile import BagReader, BagWriter

    partial = tmp_path / "status_only.mcap"
    with BagWriter(partial) as writer:
        for m in BagReader(run_bag).messages(["kecbf/status"]):
            writer.add_topic(m.topic, m.type_name)
            writer.write(m.topic, m.data, m.log_time_ns)
    proc = subprocess.run([*KECBF, "render", str(partial), "-o", str(tmp_path / "x.gif"),
                           "--fps", "5", "--size", "128x96"], capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert f"no {JOINT_STATES}" in proc.stderr and "home pose" in proc.stderr
    assert (tmp_path / "x.gif").stat().st_size > 0


def test_render_refuses_an_unknown_format_with_one_line(run_bag, tmp_path):
    proc = subprocess.run([*KECBF, "render", str(run_bag), "-o", str(tmp_path / "x.avi")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and ".mp4 or .gif" in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert not os.path.exists(tmp_path / "x.avi")


def test_the_foxglove_layout_is_current_and_names_what_the_stack_sends():
    """config/foxglove_layout.json is what viz/layout.py writes (tools/update_docs.py),
    in the app's import format, and every plotted path is a field of a relayed topic."""
    import re

    from kecbf_ros.contract import GROUND_TRUTH_FIELDS, RECORDED_TOPICS, STATUS_FIELDS
    from kecbf_ros.viz.layout import layout_json, layout_path
    from kecbf_ros.viz.view import RELAYED

    text = layout_path().read_text()
    assert text == layout_json(), "run .venv/bin/python tools/update_docs.py"
    layout = json.loads(text)
    assert set(layout) >= {"configById", "layout"}
    panels = layout["configById"]
    leaves = re.findall(r'"(\w+![\w-]+)"', json.dumps(layout["layout"]))
    assert sorted(leaves) == sorted(panels)  # every panel placed, none missing
    arm = panels["3D!arm"]["layers"]["arm"]
    assert (arm["layerId"], arm["sourceType"], arm["topic"]) == \
           ("foxglove.Urdf", "topic", "/robot_description")
    sizes = {"kecbf/status": len(STATUS_FIELDS), "sim/ground_truth": len(GROUND_TRUTH_FIELDS),
             "franka/torque_command": 7, "kecbf/nominal_torque": 7}
    plotted = [p["value"] for k, v in panels.items() if k.startswith("Plot!")
               for p in v["paths"]]
    assert len(plotted) >= 6
    for path in plotted:
        topic, field, index = re.fullmatch(r'"([\w/]+)"\.(\w+)\[(\d+)\]', path).groups()
        assert topic in RELAYED and topic in RECORDED_TOPICS
        assert int(index) < sizes[topic], path
