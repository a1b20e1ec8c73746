"""Record topics into an MCAP bag (``kecbf record``) and play them back (``kecbf play``).

The recorder works like rosbag2's: it takes serialized CDR bytes (no deserialization) and
writes them as they are. It does not wake up for each message: its subscriptions belong to
an inner node that no executor spins, and a timer takes everything queued every
``poll_period`` (on a 2-core machine a thread wake-up costs more than the message; the
readers' queues hold far more than a period). Each message keeps the times DDS gave it:
publish time = the publisher's source timestamp, log time = the reception time (wall
clock), or with ``sim_time`` the sim time of the newest ``/clock`` received before it, as
a recorder on the sim clock stamps it (taken raw like the rest: the node itself keeps the
wall clock, so no callback runs per clock tick). A chunk is closed at least every
``flush_period`` seconds, so a SIGKILL loses at most that much (``kecbf recover`` saves
the rest).

Recording joint states (a topic named ``joint_states``), it also writes the robot view
(bags/robot_view.py): the ``robot_description`` it is given, else the one published on
``/robot_description`` (transient local), else, 2 s after the first state without one, the
package's Panda if the states' joints are its; and ``/tf_static`` and ``/tf`` from the
recorded states.
"""

import os
import time
from collections.abc import Iterable

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock as ClockMsg

from kecbf_ros.bags.bagfile import (
    RECORDER_METADATA,
    BagError,
    BagReader,
    BagWriter,
    message_class,
    normalize_type,
    offered_qos_yaml,
)
from kecbf_ros.bags.robot_view import (
    STRING_TYPE,
    VIEW_TOPICS,
    RobotViewWriter,
    moving_joints,
)
from kecbf_ros.contract import CLOCK, DIAGNOSTICS, ROBOT_DESCRIPTION
from kecbf_ros.errors import InvalidInput
from kecbf_ros.ros.cdr import JointStateReader, clock_stamp_ns
from kecbf_ros.ros.inbox import inbox_node, take_all
from kecbf_ros.ros.messages import ns_to_stamp
from kecbf_ros.ros.qos import CONTROL_QOS, LATCHED_QOS

# Reliable like the stack's publishers (CONTROL_QOS), with a deep queue: a poll period's
# messages, and a burst, wait in it rather than being dropped.
RECORD_QOS = QoSProfile(depth=1000, reliability=CONTROL_QOS.reliability)

GLOBAL_TOPICS = (CLOCK, DIAGNOSTICS, "/rosout", "/parameter_events", "/tf", "/tf_static",
                 ROBOT_DESCRIPTION)
DESCRIPTION_WAIT_NS = 2_000_000_000  # after the first joint state, then the package's Panda


def bag_topic_name(name: str) -> str:
    """Names as the stack uses them: relative (``franka/joint_states``, so a namespace or
    remap moves them on replay), except the global topics, which keep their slash."""
    bare = name.lstrip("/")
    return "/" + bare if "/" + bare in GLOBAL_TOPICS else bare


RECORDER_NODE = "kecbf_recorder"


def _inbox_suffix() -> str:
    """With the process id, so that a sim waiting for a recorder's subscriptions (the
    bringup's gate) never takes another run's recorder for its own."""
    return f"inbox_{os.getpid()}"


def readers_node(recorder_node: str = RECORDER_NODE) -> str:
    """The name of the node that holds the subscriptions of a BagRecorder of this process
    (its inbox, see inbox_node)."""
    return f"{recorder_node}_{_inbox_suffix()}"


class BagRecorder(Node):
    """Subscribes to topics (given, or all that appear with ``all_topics``) into a bag."""

    def __init__(self, path, topics: dict[str, str] | Iterable[str] = (),
                 all_topics: bool = False, compression: str = "zstd",
                 flush_period: float = 1.0, poll_period: float = 0.01,
                 sim_time: bool = False, node_name: str = RECORDER_NODE,
                 robot_view: bool = True, robot_description: str | None = None, **kwargs):
        topics = dict(topics) if isinstance(topics, dict) else list(topics)
        named = set(topics)  # the topics of a dict, or the names given
        if robot_view and (clash := sorted({bag_topic_name(t) for t in named}
                                           & set(VIEW_TOPICS))):
            raise InvalidInput(f"{clash} are written from the joint states here; to record "
                               "them as published, turn the robot view off (--no-robot-view)")
        super().__init__(node_name, **kwargs)
        self.created_at = time.monotonic()  # [s] since when it takes part in discovery
        self.writer = BagWriter(path, compression=compression)
        self.all_topics = all_topics
        self._typed = dict(topics) if isinstance(topics, dict) else {}
        self._wanted = set(self._typed) | (set() if isinstance(topics, dict) else set(topics))
        self.robot_view = robot_view
        self._recorded = {}
        self.counts: dict[str, int] = {}
        # messages a publisher sent that never reached the bag (gaps in its sequence
        # numbers), per topic; and the last sequence number seen per topic
        self.lost: dict[str, int] = {}
        self._last_sequence: dict[str, int] = {}
        # The subscriptions live on a node no executor spins: only poll() takes from them.
        self._inbox = inbox_node(self, _inbox_suffix())  # named readers_node(node_name)
        self.sim_time = sim_time
        self._clock_sub = None
        self._sim_now_ns = 0
        if self.sim_time:  # the sim clock, raw: log times without a callback per tick
            self._clock_sub = self._inbox.create_subscription(
                ClockMsg, CLOCK, lambda _: None, RECORD_QOS, raw=True)
        for topic, type_name in self._typed.items():
            self._subscribe(topic, type_name)
        self._view: RobotViewWriter | None = None
        self._description = robot_description
        self.description_source = "given" if robot_description else None
        self._description_sub = None
        self._states = JointStateReader()
        self.view_errors = 0
        self._first_state_ns: int | None = None
        if robot_view and not robot_description:
            self._description_sub = self._inbox.create_subscription(
                message_class(STRING_TYPE), ROBOT_DESCRIPTION, lambda _: None, LATCHED_QOS,
                raw=True)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(poll_period, self.poll, clock=steady)
        self.create_timer(flush_period, self.writer.flush_chunk, clock=steady)
        if all_topics or len(self._recorded) < len(self._wanted):
            self.create_timer(0.2, self._discover, clock=steady)
            self._discover()

    def _discover(self) -> None:
        for name, types in self.get_topic_names_and_types():
            record_name = bag_topic_name(name)
            if record_name in self._recorded:
                continue
            if self.all_topics and (name in ("/rosout", "/parameter_events")
                                    or (self.robot_view and record_name in VIEW_TOPICS)):
                continue
            if self.all_topics or record_name in self._wanted or name in self._wanted:
                try:
                    self._subscribe(record_name, types[0])
                except BagError as err:  # a type this Python cannot subscribe to
                    self._recorded[record_name] = None
                    self.get_logger().warning(f"not recording {record_name}: {err}")

    def record(self, topic: str, type_name: str) -> None:
        """Record one more topic from now on (nothing if it is recorded already)."""
        if bag_topic_name(topic) not in self._recorded:
            self._subscribe(topic, type_name)

    def _subscribe(self, topic: str, type_name: str) -> None:
        type_name = normalize_type(type_name)
        record_name = bag_topic_name(topic)
        self.writer.add_topic(record_name, type_name, offered_qos_yaml(depth=10))
        self.counts[record_name] = 0
        self.lost[record_name] = 0
        self._recorded[record_name] = self._inbox.create_subscription(
            message_class(type_name), record_name, lambda _: None, RECORD_QOS, raw=True)

    def poll(self) -> int:
        """Write everything received since the last poll, in reception order; returns the
        number of messages written."""
        arrivals = []
        for topic, sub in self._recorded.items():
            if sub is not None:
                arrivals += [(info["received_timestamp"], topic, data, info)
                             for data, info in take_all(sub)]
        if self._clock_sub is not None:
            arrivals += [(info["received_timestamp"], None, data, info)
                         for data, info in take_all(self._clock_sub)]
        arrivals.sort(key=lambda a: a[0])
        written = 0
        for received, topic, data, info in arrivals:
            if topic is None:
                self._sim_now_ns = clock_stamp_ns(data)
                continue
            self.writer.write(topic, data, self._sim_now_ns if self.sim_time else received,
                              info["source_timestamp"])
            self.counts[topic] += 1
            self._count_gap(topic, info)
            written += 1
            if self.robot_view and topic.endswith("joint_states"):
                self._view_joint_state(data, self._sim_now_ns if self.sim_time else received)
        return written

    def _view_joint_state(self, cdr: bytes, log_time_ns: int) -> None:
        """The robot view of one recorded joint state (a /tf when one is due)."""
        stamp_ns = clock_stamp_ns(cdr)  # a header's stamp sits where a Clock's does
        if self._first_state_ns is None:
            self._first_state_ns = log_time_ns
        try:
            if self._view is None and not self._describe(cdr, log_time_ns):
                return
            if self._view.due(stamp_ns):
                state = self._states.read(cdr)
                self._view.on_joint_state(stamp_ns, state.name, state.position, log_time_ns)
        except InvalidInput as err:  # bad states stay in the bag; they get no /tf
            self.view_errors += 1
            self.get_logger().warning(f"no /tf for a joint state: {err}",
                                      throttle_duration_sec=5.0)

    def _describe(self, cdr: bytes, log_time_ns: int) -> bool:
        """Start the robot view once a description is known; False while waiting."""
        if self._description is None and self._description_sub is not None:
            from rclpy.serialization import deserialize_message

            for data, _ in take_all(self._description_sub):
                self._description = deserialize_message(data, message_class(STRING_TYPE)).data
                self.description_source = ROBOT_DESCRIPTION
        if self._description is None:
            if log_time_ns - self._first_state_ns < DESCRIPTION_WAIT_NS:
                return False
            from kecbf_ros.paths import panda_urdf_path

            panda = panda_urdf_path().read_text()
            names = self._states.read(cdr).name
            if not moving_joints(panda, names):
                self.robot_view = False
                self.get_logger().warning(f"no {ROBOT_DESCRIPTION} published and joints "
                                          f"{list(names)} are not the Panda's: no /tf")
                return False
            self._description, self.description_source = panda, "package Panda"
            self.get_logger().info(f"no {ROBOT_DESCRIPTION} published: /tf from the "
                                   "package's Panda URDF")
        self._view = RobotViewWriter(self.writer, self._description)
        return True

    def _count_gap(self, topic: str, info: dict) -> None:
        """A gap in a publisher's sequence numbers is messages that never reached the bag.
        Message info does not name the publisher, so a gap counts only on a topic with a
        single publisher (asked only when a gap shows)."""
        sequence = info.get("publication_sequence_number")
        if not sequence:
            return
        last = self._last_sequence.get(topic)
        self._last_sequence[topic] = sequence
        if last is not None and sequence > last + 1 and \
                self._inbox.count_publishers(topic) == 1:
            self.lost[topic] += sequence - last - 1

    def close(self) -> None:
        """Write what is still queued (when the context still runs), the messages lost per
        topic (metadata record ``kecbf_recorder``, key ``lost_messages``) and close the
        file."""
        if self.context.ok():
            self.poll()
        self.writer.add_metadata(RECORDER_METADATA, {
            "lost_messages": dict(self.lost), "robot_description": self.description_source,
            "tf_messages": self._view.count if self._view else 0})
        self.writer.close()

    def destroy_node(self):
        self._inbox.destroy_node()
        return super().destroy_node()


def _installed(type_name: str) -> bool:
    try:
        message_class(type_name)
        return True
    except BagError:
        return False


class BagPlayer(Node):
    """Publishes a bag's messages with their recorded timing (log times)."""

    def __init__(self, path, rate: float = 1.0, topics: Iterable[str] | None = None,
                 remaps: dict[str, str] | None = None, start_offset: float = 0.0,
                 publish_clock: bool = False, **kwargs):
        super().__init__("kecbf_player", **kwargs)
        if not rate > 0:
            raise ValueError(f"--rate must be > 0; got {rate}")
        self.reader = BagReader(path)
        self.rate, self.start_offset = rate, start_offset
        self.remaps = remaps or {}
        available = self.reader.topics()
        # a type this Python has no message class for (tf2_msgs: no wheel) is not played
        # unless asked for by name (then the error says why)
        self.skipped = [] if topics else [t for t in available
                                          if not _installed(available[t])]
        self.topics = list(topics) if topics else [t for t in available
                                                   if t not in self.skipped]
        unknown = [t for t in self.topics if t not in available]
        if unknown:
            raise ValueError(f"topics {unknown} are not in the bag (it has {sorted(available)})")
        # reliable like the stack, with a deep queue: a replay is a burst for slow readers
        self._pubs = {t: self.create_publisher(message_class(available[t]),
                                               self.remaps.get(t, t), RECORD_QOS)
                      for t in self.topics}
        self._clock_pub = self.create_publisher(ClockMsg, CLOCK, 10) if publish_clock \
            else None
        self.published = 0

    def all_matched(self) -> bool:
        """Every played topic has at least one matched subscription."""
        return not self.unmatched()

    def unmatched(self) -> list[str]:
        """The played topics (as published, remapped) without a matched subscription."""
        return [pub.topic_name for pub in self._pubs.values()
                if pub.get_subscription_count() == 0]

    def play_once(self, executor=None) -> int:
        """Publish the bag once; returns the number of messages published."""
        first = None
        start_wall = time.perf_counter()
        count = 0
        for msg in self.reader.messages(self.topics):
            if first is None:
                first = msg.log_time_ns + int(self.start_offset * 1e9)
            if msg.log_time_ns < first:
                continue
            due = start_wall + (msg.log_time_ns - first) * 1e-9 / self.rate
            while (delay := due - time.perf_counter()) > 0:
                if executor is not None:
                    executor.spin_once(timeout_sec=min(delay, 0.01))
                else:
                    time.sleep(min(delay, 0.01))
            if not rclpy.ok():
                break
            if self._clock_pub is not None:
                self._clock_pub.publish(ClockMsg(clock=ns_to_stamp(msg.log_time_ns)))
            self._pubs[msg.topic].publish(msg.data)
            count += 1
        self.published += count
        # reliable delivery of the tail too: the process may exit right after this
        from rclpy.duration import Duration

        for pub in self._pubs.values():
            pub.wait_for_all_acked(Duration(seconds=2.0))
        return count
