"""Types rclpy does not have here (tf2_msgs: no wheel), from the ``rosbags`` Jazzy
typestore: their rosbag2 schema text and their CDR."""

import struct
from functools import cache

from kecbf_ros.core.link_tree import Transform

TF_TYPE = "tf2_msgs/msg/TFMessage"


@cache
def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def typestore_definition(type_name: str) -> str:
    """The ros2msg schema text of a type rclpy does not have (rosbags' Jazzy typestore)."""
    return _typestore().generate_msgdef(type_name, ros_version=2)[0]


def typestore_deserialize(data: bytes, type_name: str):
    """A message of a type rclpy does not have, as rosbags decodes it (a dataclass)."""
    return _typestore().deserialize_cdr(bytes(data), type_name)


def tf_message_cdr(transforms: list[Transform], stamp_ns: int) -> bytes:
    """A tf2_msgs/msg/TFMessage of ``transforms``, each stamped ``stamp_ns`` [ns]."""
    store = _typestore()
    types = store.types
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 1_000_000_000,
                                                  nanosec=stamp_ns % 1_000_000_000)
    message = types[TF_TYPE](transforms=[
        types["geometry_msgs/msg/TransformStamped"](
            header=types["std_msgs/msg/Header"](stamp=stamp, frame_id=t.parent),
            child_frame_id=t.child,
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](*t.translation),
                rotation=types["geometry_msgs/msg/Quaternion"](*t.rotation)))
        for t in transforms])
    return bytes(store.serialize_cdr(message, TF_TYPE))


class TfMessageTemplate:
    """TFMessages of fixed frames as CDR, refilled in place: the bytes rosbags serializes
    for the same transforms (a test holds them equal), without building its dataclasses
    every 10 ms. ``frames``: (parent, child) of each transform, in order."""

    _SEC, _NANOSEC = 0x5EC0FFEE, 987_654_321  # a stamp no real one equals

    def __init__(self, frames):
        import numpy as np

        self.frames = tuple(frames)
        # each transform's 7 values (translation, then rotation x y z w) as distinct markers
        markers = np.arange(len(self.frames) * 7, dtype="<f8").reshape(-1, 7) * 1e-3 + 7e9
        stamp_ns = self._SEC * 1_000_000_000 + self._NANOSEC
        self._buffer = bytearray(tf_message_cdr(
            [Transform(p, c, tuple(m[:3]), tuple(m[3:])) for (p, c), m in
             zip(self.frames, markers, strict=True)], stamp_ns))
        stamp = struct.pack("<iI", self._SEC, self._NANOSEC)
        self._stamps = _offsets(self._buffer, stamp)
        runs = [_offsets(self._buffer, m.tobytes()) for m in markers]
        if len(self._stamps) != len(self.frames) or any(len(r) != 1 for r in runs):
            raise ValueError("TFMessage layout not found in its CDR")
        self._values = [np.frombuffer(self._buffer, dtype="<f8", count=7, offset=r[0])
                        for r in runs]

    def fill(self, transforms: list[Transform], stamp_ns: int) -> bytes:
        """The CDR of ``transforms`` (the template's frames, in order), each stamped
        ``stamp_ns`` [ns]."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        for offset in self._stamps:
            struct.pack_into("<iI", self._buffer, offset, sec, nanosec)
        for values, t in zip(self._values, transforms, strict=True):
            values[:3] = t.translation
            values[3:] = t.rotation
        return bytes(self._buffer)


def _offsets(buffer: bytes, pattern: bytes) -> list[int]:
    out, at = [], buffer.find(pattern)
    while at >= 0:
        out.append(at)
        at = buffer.find(pattern, at + 1)
    return out
