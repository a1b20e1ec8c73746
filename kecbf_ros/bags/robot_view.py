"""What a viewer needs to draw the arm: ``/robot_description`` (the URDF, once, transient
local), ``/tf_static`` (the fixed joints, once) and ``/tf`` (the moving joints, from the
joint states, at least every ``TF_PERIOD_NS``), as CDR with the rosbag2 schema texts, so
that Foxglove, RViz, ``ros2 bag`` and rosbags read them. A bag gets them from
:class:`RobotViewWriter`; ``kecbf view`` sends the same bytes live.

tf2_msgs has no Python wheel here: its CDR comes from the ``rosbags`` typestore (Jazzy,
bags/typestore.py).
"""

from kecbf_ros.bags.typestore import TF_TYPE, TfMessageTemplate, tf_message_cdr
from kecbf_ros.contract import ROBOT_DESCRIPTION, TF, TF_STATIC
from kecbf_ros.core.link_tree import LinkTree, urdf_joints
from kecbf_ros.errors import InvalidInput

STRING_TYPE = "std_msgs/msg/String"
VIEW_TOPICS = {ROBOT_DESCRIPTION: STRING_TYPE, TF: TF_TYPE, TF_STATIC: TF_TYPE}
TF_PERIOD_NS = 10_000_000  # 100 Hz: a 1 kHz stream's every tenth state


def string_cdr(text: str) -> bytes:
    from std_msgs.msg import String

    from kecbf_ros.bags.bagfile import serialize

    return serialize(String(data=text))


def moving_joints(urdf_text: str, names) -> list[str]:
    """The joints of a joint state (``names``, in its order) that move in the URDF."""
    movable = {j.name for j in urdf_joints(urdf_text) if j.kind != "fixed"}
    return [n for n in names if n in movable]


class RobotView:
    """The arm of ``urdf_text`` as viewers take it: the description, the static transforms
    and the moving ones from a joint state's names and positions."""

    def __init__(self, urdf_text: str, joint_names):
        self.urdf_text = urdf_text
        self.names = tuple(joint_names)
        self.moving = moving_joints(urdf_text, self.names)
        if not self.moving:
            raise InvalidInput(f"none of the joints {list(self.names)} moves in the "
                               "robot_description")
        self._take = [self.names.index(n) for n in self.moving]
        self.tree = LinkTree(urdf_text, self.moving)
        self._tf = None  # the /tf template, made with the first transforms

    def static_cdr(self, stamp_ns: int) -> bytes:
        return tf_message_cdr(self.tree.static_transforms(), stamp_ns)

    def tf_cdr(self, positions, stamp_ns: int) -> bytes:
        """``positions`` in the order of the joint state's names [rad or m]."""
        q = [positions[i] for i in self._take]
        transforms = self.tree.moving_transforms(q)
        if self._tf is None:
            self._tf = TfMessageTemplate([(t.parent, t.child) for t in transforms])
        return self._tf.fill(transforms, stamp_ns)


class RobotViewWriter:
    """Adds the robot view to a :class:`~kecbf_ros.bags.bagfile.BagWriter` from the joint
    states it is shown (``on_joint_state``); the description and the static transforms go
    in before the first /tf."""

    def __init__(self, writer, urdf_text: str, period_ns: int = TF_PERIOD_NS):
        from kecbf_ros.bags.bagfile import offered_qos_yaml

        self.writer, self.urdf_text, self.period_ns = writer, urdf_text, period_ns
        latched = offered_qos_yaml(depth=1, transient_local=True)
        writer.add_topic(ROBOT_DESCRIPTION, STRING_TYPE, latched)
        writer.add_topic(TF_STATIC, TF_TYPE, latched)
        writer.add_topic(TF, TF_TYPE, offered_qos_yaml(depth=100))
        self.view: RobotView | None = None
        self._last_ns: int | None = None
        self.count = 0

    def due(self, stamp_ns: int) -> bool:
        """Whether a state stamped ``stamp_ns`` [ns] gets a /tf (decimated to the period)."""
        return self._last_ns is None or stamp_ns - self._last_ns >= self.period_ns \
            or stamp_ns < self._last_ns

    def on_joint_state(self, stamp_ns: int, names, positions, log_time_ns: int) -> None:
        if not self.due(stamp_ns):
            return
        if self.view is None or tuple(names) != self.view.names:
            first = self.view is None
            self.view = RobotView(self.urdf_text, names)
            if first:
                self.writer.write(ROBOT_DESCRIPTION, string_cdr(self.urdf_text), log_time_ns)
                self.writer.write(TF_STATIC, self.view.static_cdr(stamp_ns), log_time_ns)
        self.writer.write(TF, self.view.tf_cdr(positions, stamp_ns), log_time_ns, stamp_ns)
        self._last_ns = stamp_ns
        self.count += 1
