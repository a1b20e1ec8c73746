"""``kecbf view``: the running stack in Foxglove, live. A Foxglove WebSocket server
(foxglove-sdk) relays the stack's topics as their CDR bytes with rosbag2's schema texts,
the arm's ``/tf`` computed from the joint states, the ``robot_description``, and serves
the URDF's meshes to the app (a browser cannot resolve ``package://``).

Each stream is relayed at up to ``rate`` messages a second (the newest of each period):
a viewer does not need 1 kHz, and on a small machine the robot's loop keeps the CPU.
"""

import threading
import time

from kecbf_ros.bags.bagfile import message_class, message_definition
from kecbf_ros.bags.robot_view import STRING_TYPE, TF_TYPE, RobotView, string_cdr
from kecbf_ros.contract import (
    COLLISION_BODY,
    DIAGNOSTICS,
    GROUND_TRUTH,
    HUMAN_POINT,
    JOINT_STATES,
    NOMINAL_TORQUE,
    RECORDED_TOPICS,
    ROBOT_DESCRIPTION,
    STATUS,
    TF,
    TF_STATIC,
    TORQUE_COMMAND,
)
from kecbf_ros.errors import InvalidInput, KecbfError
from kecbf_ros.paths import resolve_mesh_uri

RELAYED = (JOINT_STATES, STATUS, TORQUE_COMMAND, NOMINAL_TORQUE, GROUND_TRUTH, DIAGNOSTICS,
           HUMAN_POINT, COLLISION_BODY)
MESH_SUFFIXES = (".dae", ".stl", ".obj", ".glb", ".gltf", ".png", ".jpg", ".jpeg")
DESCRIPTION_WAIT_S = 2.0  # then the package's Panda, if the joint states are its


def mesh_asset(uri: str) -> bytes | None:
    """The asset handler: a mesh (or texture) file the URDF names, nothing else."""
    path = resolve_mesh_uri(uri)
    if path is None or path.suffix.lower() not in MESH_SUFFIXES:
        return None
    return path.read_bytes()


def _listener(view):
    """The server's listener: the protocol's no-op defaults, and on a subscription the
    latched messages again (the description and the static transforms)."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            view.resend_latched(channel.topic)

    return Listener()


def _channel(context, topic: str, type_name: str):
    import foxglove

    schema = foxglove.Schema(name=type_name, encoding="ros2msg",
                             data=message_definition(type_name).encode())
    return foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=context)


class LiveView:
    """A Foxglove WebSocket server fed from a ROS node's subscriptions (nobody spins
    them: ``relay`` takes what came, on the node's timer)."""

    def __init__(self, node, host: str = "127.0.0.1", port: int = 8765, rate: float = 100.0):
        import foxglove

        from kecbf_ros.ros.inbox import inbox_node
        from kecbf_ros.ros.qos import CONTROL_QOS, LATCHED_QOS

        if not rate >= 0:
            raise KecbfError(f"--rate {rate}: messages a second per topic, >= 0 (0 = all)")
        self.node, self.rate = node, rate
        self.context = foxglove.Context()
        self.channels = {t: _channel(self.context, t, RECORDED_TOPICS[t]) for t in RELAYED}
        self.channels[ROBOT_DESCRIPTION] = _channel(self.context, ROBOT_DESCRIPTION, STRING_TYPE)
        self.channels[TF] = _channel(self.context, TF, TF_TYPE)
        self.channels[TF_STATIC] = _channel(self.context, TF_STATIC, TF_TYPE)
        self.inbox = inbox_node(node, "inbox")
        self.subs = {t: self.inbox.create_subscription(message_class(RECORDED_TOPICS[t]), t,
                                                       lambda _: None, CONTROL_QOS, raw=True)
                     for t in RELAYED}
        self.description_sub = self.inbox.create_subscription(
            message_class(STRING_TYPE), ROBOT_DESCRIPTION, lambda _: None, LATCHED_QOS,
            raw=True)
        self.description: str | None = None
        self.description_source = ""
        self.robot: RobotView | None = None
        self.counts = dict.fromkeys(self.channels, 0)
        self._latched: dict[str, bytes] = {}  # sent again to each new subscriber
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._first_state: float | None = None
        self.notes: list[str] = []
        try:
            self.server = foxglove.start_server(
                name="kecbf view", host=host, port=port, context=self.context,
                asset_handler=mesh_asset, server_listener=_listener(self))
        except RuntimeError as err:
            self.inbox.destroy_node()
            raise KecbfError(f"cannot serve on {host}:{port}: {err} (another kecbf view or "
                             "foxglove_bridge? give --port)") from None
        self.url = f"ws://{host}:{self.server.port}"
        period = 1.0 / rate if rate > 0 else 0.005
        node.create_timer(period, self.relay)

    def resend_latched(self, topic: str) -> None:
        """A client subscribed (the server's thread): what is published once, again."""
        with self._lock:
            data = self._latched.get(topic)
        if data is not None:
            self.channels[topic].log(data, log_time=time.time_ns())

    # --- relaying ------------------------------------------------------------------------
    def _log(self, topic: str, data: bytes, log_time_ns: int, latched: bool = False) -> None:
        data = bytes(data)  # foxglove wants bytes, not the memoryview rclpy hands over
        if latched:
            with self._lock:
                self._latched[topic] = data
        self.channels[topic].log(data, log_time=log_time_ns)
        self.counts[topic] += 1

    def relay(self) -> None:
        """Take what came on every topic; send the newest of each (all with rate 0), and
        the transforms of the newest joint state."""
        from kecbf_ros.ros.inbox import take_all

        self._take_description()
        for topic, sub in self.subs.items():
            taken = take_all(sub)
            if not taken:
                continue
            for data, info in (taken if self.rate == 0 else taken[-1:]):
                self._log(topic, data, info["source_timestamp"])
            if topic == JOINT_STATES:
                self._relay_transforms(*taken[-1])

    def _take_description(self) -> None:
        from rclpy.serialization import deserialize_message

        from kecbf_ros.ros.inbox import take_all

        for data, info in take_all(self.description_sub):
            text = deserialize_message(data, message_class(STRING_TYPE)).data
            if text != self.description:
                self._describe(text, ROBOT_DESCRIPTION, info["source_timestamp"])

    def _describe(self, text: str, source: str, stamp_ns: int) -> None:
        self.description, self.description_source, self.robot = text, source, None
        self._log(ROBOT_DESCRIPTION, string_cdr(text), stamp_ns, latched=True)

    def _relay_transforms(self, cdr: bytes, info: dict) -> None:
        from kecbf_ros.ros.cdr import JointStateReader

        now = time.monotonic()
        self._first_state = self._first_state or now
        if self.description is None:
            if now - self._first_state < DESCRIPTION_WAIT_S:
                return
            from kecbf_ros.paths import panda_urdf_path

            self._describe(panda_urdf_path().read_text(), "package Panda", time.time_ns())
            self._note(f"no {ROBOT_DESCRIPTION} published: the arm drawn from the package's "
                       "Panda URDF")
        try:
            state = JointStateReader().read(cdr)
            if self.robot is None or self.robot.names != tuple(state.name):
                self.robot = RobotView(self.description, state.name)
                self._log(TF_STATIC, self.robot.static_cdr(state.stamp_ns),
                          info["source_timestamp"], latched=True)
            self._log(TF, self.robot.tf_cdr(state.position, state.stamp_ns),
                      info["source_timestamp"])
        except InvalidInput as err:
            self._note(f"no /tf: {err}")

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)
            self.node.get_logger().warning(text)

    def missing(self) -> list[str]:
        """The relayed topics nothing came on yet."""
        return [t for t in RELAYED if not self.counts[t]]

    def close(self) -> None:
        self.server.stop()
        self.inbox.destroy_node()
