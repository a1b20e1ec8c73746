"""Types rclpy does not have here (tf2_msgs: no wheel), from the ``rosbags`` Jazzy
typestore: their rosbag2 schema text and their CDR."""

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
