"""Plain ROS messages built and read: stamps, JointStates, labelled arrays. No math here."""

from array import array
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PointStamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker

from kecbf_ros.contract import ROWS_LABEL, STATUS_FIELDS
from kecbf_ros.ros.status import status_values


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_to_sec(stamp: Time) -> float:
    return stamp_to_ns(stamp) * 1e-9


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def joint_state(names: Sequence[str], stamp: Time, position=None, velocity=None,
                effort=None) -> JointState:
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(names)
    if position is not None:
        msg.position = [float(x) for x in position]
    if velocity is not None:
        msg.velocity = [float(x) for x in velocity]
    if effort is not None:
        msg.effort = [float(x) for x in effort]
    return msg


def _doubles(values) -> array:
    """float64[] field value: generated messages take an ``array('d')`` without checking
    each element (a list of floats is checked one by one)."""
    return array("d", np.asarray(values, dtype=np.float64).tobytes())


class JointStateWriter:
    """One JointState reused for every publication at 1 kHz: the names are set once and the
    arrays assigned as ``array('d')`` (a fresh message with lists costs 4x as much)."""

    def __init__(self, names: Sequence[str]):
        self.msg = JointState()
        self.msg.name = list(names)

    def fill(self, stamp: Time, position=None, velocity=None, effort=None) -> JointState:
        msg = self.msg
        msg.header.stamp = stamp
        msg.position = _doubles(position) if position is not None else array("d")
        msg.velocity = _doubles(velocity) if velocity is not None else array("d")
        msg.effort = _doubles(effort) if effort is not None else array("d")
        return msg


def labelled_array(labels: Sequence[str], values: Sequence[float],
                   rows: int = 1) -> Float64MultiArray:
    """A Float64MultiArray of ``rows`` rows of the fields ``labels`` one after the other;
    the fields named in ``layout.dim[0]`` (the contract's), and ``dim[1]`` "rows" only
    for more than one row (contract.labelled_rows reads both)."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=",".join(labels), size=len(labels),
                                          stride=len(labels))]
    if rows > 1:
        msg.layout.dim.append(MultiArrayDimension(label=ROWS_LABEL, size=rows, stride=rows))
    msg.data = [float(v) for v in values]
    return msg


def status_message(stamp_s: float, result, nominal_age: float = 0.0,
                   external_age: float = -1.0,
                   human_point_age: float = -1.0) -> Float64MultiArray:
    """kecbf/status of one FilterResult; fields STATUS_FIELDS (the ages [s]: see
    status_values)."""
    return labelled_array(STATUS_FIELDS, status_values(stamp_s, result, nominal_age,
                                                       external_age, human_point_age))


def float_array(values) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.data = [float(v) for v in values]
    return msg


def point_stamped(stamp_ns: int, frame: str, point) -> PointStamped:
    """A geometry_msgs/PointStamped of ``point`` [m] in ``frame`` (kecbf/human_point)."""
    msg = PointStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame
    msg.point = Point(x=float(point[0]), y=float(point[1]), z=float(point[2]))
    return msg


# [m] how thick the body's pad is drawn (the model's pad has no thickness of its own)
PAD_DRAWN_THICKNESS = 0.03


def disk_marker(stamp_ns: int, frame: str, centre, normal, radius: float,
                colour=(0.9, 0.45, 0.3, 0.8)) -> Marker:
    """A visualization_msgs/Marker: a disk of ``radius`` [m] at ``centre`` [m] facing
    ``normal`` (unit), for viewers (the collision scenario's body, sim/collision_body)."""
    n = np.asarray(normal, dtype=float)
    # the rotation taking z onto n: about z x n by the angle between them
    axis = np.cross([0.0, 0.0, 1.0], n)
    s, c = float(np.linalg.norm(axis)), float(n[2])
    if s < 1e-12:
        quaternion = (0.0, 0.0, 0.0, 1.0) if c > 0 else (1.0, 0.0, 0.0, 0.0)
    else:
        half = 0.5 * np.arctan2(s, c)
        x, y, z = axis / s * np.sin(half)
        quaternion = (x, y, z, np.cos(half))
    msg = Marker()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame
    msg.ns, msg.id, msg.type, msg.action = "collision_body", 0, Marker.CYLINDER, Marker.ADD
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in centre)
    (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
     msg.pose.orientation.w) = (float(v) for v in quaternion)
    msg.scale.x = msg.scale.y = 2.0 * float(radius)
    msg.scale.z = PAD_DRAWN_THICKNESS
    msg.color.r, msg.color.g, msg.color.b, msg.color.a = (float(v) for v in colour)
    return msg


def body_marker(body, stamp_ns: int, frame: str) -> Marker:
    """sim/collision_body: the pad's face of a sim_bridge.collision.CollisionBody now."""
    return disk_marker(stamp_ns, frame, body.face(), body.spec.normal, body.spec.patch_radius)
