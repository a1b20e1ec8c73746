"""Message <-> numpy conversion shared by the nodes. Thin on purpose: no math here."""

import math
import struct
from array import array
from collections.abc import Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from kecbf_ros.contract import STATUS_FIELDS, labelled_row
from kecbf_ros.errors import InvalidInput

# 1 kHz control topics: reliable (lockstep must not lose a command). Publishers keep ten
# samples for their reliable readers (the recorder); the control loop's own readers keep
# only the newest: a late reader computes from the newest state, not from a backlog of
# states that are already stale (in realtime, a backlog feeds on itself: every stale state
# answered costs the CPU the next one needed).
CONTROL_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
CONTROL_INPUT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                               history=HistoryPolicy.KEEP_LAST)

def take_all(subscription, raw: bool = True) -> list[tuple[object, dict]]:
    """Every message queued on a subscription nobody spins: (message, or its CDR bytes when
    ``raw``; message info with ``source_timestamp`` and ``received_timestamp`` [ns, wall
    clock]). Taking in batches is how a process avoids a thread wake-up per message.
    rclpy has no public call for it: this is what its executors do
    (``Executor._take_subscription``); test_ros_io checks the call and its fields, so a
    change in rclpy fails there first."""
    taken = []
    with subscription.handle:
        while (item := subscription.handle.take_message(subscription.msg_type, raw)) \
                is not None:
            taken.append(item)
    return taken


def inbox_node(node, name: str):
    """A node for subscriptions that only ``take_all`` reads: no executor spins it."""
    from rclpy.node import Node

    return Node(f"{node.get_name()}_{name}", namespace=node.get_namespace(),
                context=node.context, start_parameter_services=False)


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def stamp_to_sec(stamp: Time) -> float:
    return stamp_to_ns(stamp) * 1e-9


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


# --- JointStates read from their CDR bytes ---------------------------------------------
# A subscription with raw=True hands over the CDR bytes; rclpy would otherwise build a
# Python JointState (a Header, seven name strings, three arrays) for every message at 1 kHz.
# Measured here (tools/receive_cost.py: a process receiving one JointState a millisecond):
# the bytes read by JointStateReader cost 40-80 us of CPU less per message. Little-endian
# plain CDR (XCDR1, what Fast DDS writes here) is read directly; any other encapsulation
# goes through rclpy's deserialize_message.
_CDR_LE = b"\x00\x01"


class JointStateData:
    """A JointState as JointStateReader reads it: ``stamp_ns`` [ns], ``name`` (tuple of
    str), ``position`` [rad], ``velocity`` [rad/s], ``effort`` [Nm] (float64 arrays, read
    only). JointOrder takes it as it takes a JointState."""

    __slots__ = ("stamp_ns", "name", "position", "velocity", "effort")

    def __init__(self, stamp_ns: int, name: tuple, position, velocity, effort):
        self.stamp_ns, self.name = stamp_ns, name
        self.position, self.velocity, self.effort = position, velocity, effort


class JointStateReader:
    """JointStateData from a JointState's CDR bytes, or InvalidInput saying what is wrong
    with them. The names of the last message are kept: a stream repeats them."""

    def __init__(self):
        self._names_bytes, self._names = b"", ()

    def read(self, cdr: bytes) -> JointStateData:
        try:
            if cdr[:2] != _CDR_LE:  # big-endian, XCDR2, or not CDR at all (rclpy says so)
                return self._deserialized(cdr)
            return self._read_le(cdr)
        except (struct.error, ValueError, UnicodeDecodeError, RuntimeError) as err:
            raise InvalidInput(f"malformed JointState ({len(cdr)} bytes of CDR): {err}") \
                from None

    def _read_le(self, cdr: bytes) -> JointStateData:
        unpack = struct.unpack_from
        sec, nanosec, frame_len = unpack("<iII", cdr, 4)
        at = _aligned(16 + _checked(cdr, 16, frame_len, 1), 4)
        known = self._names_bytes
        if known and cdr[at:at + len(known)] == known:  # the same names as before
            at += len(known)
        else:
            at = self._read_names(cdr, at)
        arrays = []
        for _ in range(3):
            at = _aligned(at, 4)
            (count,) = unpack("<I", cdr, at)
            at += 4
            if count:  # an empty sequence is not padded to its items' alignment
                at = _aligned(at, 8)
            _checked(cdr, at, count, 8)
            arrays.append(np.frombuffer(cdr, dtype="<f8", count=count, offset=at))
            at += 8 * count
        return JointStateData(sec * 1_000_000_000 + nanosec, self._names, *arrays)

    def _read_names(self, cdr: bytes, at: int) -> int:
        """Decode the names (a count, then NUL-terminated strings) at ``at``; returns the
        offset after them."""
        start = at
        (count,) = struct.unpack_from("<I", cdr, at)
        at += 4
        names = []
        for _ in range(_checked(cdr, at, count, 5)):
            (length,) = struct.unpack_from("<I", cdr, at)
            end = at + 4 + _checked(cdr, at + 4, length, 1)
            if length == 0 or cdr[end - 1] != 0:
                raise ValueError("a joint name is not NUL-terminated")
            names.append(bytes(cdr[at + 4:end - 1]).decode("utf-8"))
            at = _aligned(end, 4)
        self._names_bytes, self._names = bytes(cdr[start:at]), tuple(names)
        return at

    @staticmethod
    def _deserialized(cdr: bytes) -> JointStateData:
        from rclpy.serialization import deserialize_message

        msg = deserialize_message(bytes(cdr), JointState)
        return JointStateData(stamp_to_ns(msg.header.stamp), tuple(msg.name),
                              *(np.asarray(getattr(msg, f), dtype=np.float64)
                                for f in ("position", "velocity", "effort")))


def _aligned(offset: int, alignment: int) -> int:
    """``offset`` rounded up to ``alignment``, counted from the CDR payload (byte 4)."""
    return offset + (-(offset - 4) % alignment)


def _checked(cdr: bytes, at: int, count: int, item_size: int) -> int:
    """``count``, if ``count`` items of ``item_size`` bytes fit after ``at``."""
    if at + count * item_size > len(cdr):
        raise ValueError(f"a sequence of {count} items runs past the end")
    return count


class JointOrder:
    """Maps JointState messages onto a fixed joint order, by name."""

    def __init__(self, joint_names: Sequence[str]):
        self.names = tuple(joint_names)
        self._index = {name: i for i, name in enumerate(self.names)}

    def _permutation(self, names: Sequence[str]) -> np.ndarray | None:
        """Index of each expected joint in the message; None when the order already fits."""
        if not names or tuple(names) == self.names:
            return None
        names = list(names)
        unknown = [n for n in names if n not in self._index]
        missing = [n for n in self.names if n not in names]
        if unknown or missing or len(names) != len(set(names)):
            raise InvalidInput(
                f"joint names {names} do not match {list(self.names)} "
                f"(unknown: {unknown}, missing: {missing})"
            )
        return np.array([names.index(n) for n in self.names])

    def field(self, msg: JointState | JointStateData, field_name: str) -> np.ndarray:
        """One field of a JointState (or the JointStateData of its bytes) in our order,
        finite, or InvalidInput saying why (from bytes in our order: a read-only view)."""
        values = np.asarray(getattr(msg, field_name), dtype=float)
        n = len(self.names)
        if msg.name and len(msg.name) != values.size:
            raise InvalidInput(
                f"{field_name} has {values.size} values for {len(msg.name)} names"
            )
        if values.size != n:
            raise InvalidInput(f"{field_name} has {values.size} values; expected {n}")
        perm = self._permutation(msg.name)
        if perm is not None:
            values = values[perm]
        if not np.isfinite(values).all():
            raise InvalidInput(f"{field_name} has non-finite values: {values.tolist()}")
        return values

    def position_velocity(self, msg: JointState | JointStateData) -> tuple[np.ndarray, np.ndarray]:
        """q [rad] and dq [rad/s] of a JointState in our order, or InvalidInput."""
        return self.field(msg, "position"), self.field(msg, "velocity")

    def from_array(self, msg: Float64MultiArray) -> np.ndarray:
        values = np.asarray(msg.data, dtype=float)
        if values.size != len(self.names):
            raise InvalidInput(f"data has {values.size} values; expected {len(self.names)}")
        if not np.all(np.isfinite(values)):
            raise InvalidInput(f"data has non-finite values: {values.tolist()}")
        return values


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


FLOAT_MAX = float(np.finfo(np.float64).max)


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


# --- serialized publications -------------------------------------------------------------
# Publisher.publish also takes a message's CDR bytes, and then skips rclpy's conversion of
# the Python message into a C one (every name string, every array) at each publication. The
# bytes come from a template that rclpy's serialize_message made once, with marker values
# that locate the stamp and the float64 runs, which are then overwritten in place. Measured
# here (a JointState of 7 joints, a thread just woken from 1 ms of sleep, a subscriber in
# another process: tools/publish_cost.py): fill + publish p50 88-128 us as a message, 60-95
# us as bytes (test_ros_io reads them back with rclpy and rosbags).
# serialize_message can leave a few junk bytes after the last field (rosbags then refuses
# the message): each template's message ends with its last float64 run, and is cut there.
_MARK_SEC, _MARK_NANOSEC = 2023406814, 123456789


def _marker(size: int, field: int) -> np.ndarray:
    """Distinct doubles no real value is likely to be, one run per field."""
    return 1.0e5 + 1.0e3 * field + np.arange(size) * 0.1234567891


def _unique_offset(buffer: bytes, run: bytes, what: str) -> int:
    at = buffer.find(run)
    if at < 0 or buffer.find(run, at + 1) >= 0:
        raise RuntimeError(f"cannot locate {what} in the serialized template")
    return at


class _SerializedTemplate:
    """CDR bytes of one message type and shape, refilled in place: an optional
    header.stamp and float64 runs (each of fixed length), the last of which is the
    message's last field."""

    def __init__(self, msg, runs: dict[str, np.ndarray], stamped: bool):
        from rclpy.serialization import serialize_message

        if stamped:
            msg.header.stamp = Time(sec=_MARK_SEC, nanosec=_MARK_NANOSEC)
        frozen = serialize_message(msg)
        offsets = {name: _unique_offset(frozen, marker.astype("<f8").tobytes(), name)
                   for name, marker in runs.items()}
        end = max(offsets[name] + 8 * len(marker) for name, marker in runs.items())
        self._buffer = bytearray(frozen[:end])
        self._stamp_at = _unique_offset(
            frozen, struct.pack("<iI", _MARK_SEC, _MARK_NANOSEC), "the stamp") \
            if stamped else None
        self.runs = {name: np.frombuffer(self._buffer, dtype="<f8", count=len(marker),
                                         offset=offsets[name])
                     for name, marker in runs.items()}

    def bytes(self, stamp_ns: int | None = None) -> bytes:
        if stamp_ns is not None:
            struct.pack_into("<iI", self._buffer, self._stamp_at,
                             stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
        return bytes(self._buffer)


class SerializedJointStateWriter:
    """JointStates of fixed names and fields (``fields``: which of position, velocity,
    effort are filled, the others empty; effort, the last field, always) as CDR bytes for
    ``Publisher.publish``."""

    FIELDS = ("position", "velocity", "effort")

    def __init__(self, names: Sequence[str], fields: Sequence[str] = FIELDS):
        unknown = [f for f in fields if f not in self.FIELDS]
        if unknown or "effort" not in fields:
            raise ValueError(f"fields {list(fields)}: effort and any of position, velocity")
        self.fields = tuple(f for f in self.FIELDS if f in fields)
        msg = JointState()
        msg.name = list(names)
        markers = {f: _marker(len(names), i) for i, f in enumerate(self.fields)}
        for f, marker in markers.items():
            setattr(msg, f, array("d", marker.tobytes()))
        self._template = _SerializedTemplate(msg, markers, stamped=True)

    def fill(self, stamp_ns: int, *values) -> bytes:
        """CDR bytes of the JointState stamped ``stamp_ns`` [ns] with ``values``, one array
        per field in ``fields`` (position [rad], velocity [rad/s], effort [Nm])."""
        for run, v in zip(self._template.runs.values(), values, strict=True):
            run[:] = v
        return self._template.bytes(stamp_ns)


class SerializedLabelledArrayWriter:
    """A Float64MultiArray with a fixed labelled layout (``labelled_array``) as CDR bytes for
    ``Publisher.publish``. Values are published finite: an overflowed one (an absurd input
    state) is clipped to the largest double, a NaN is 0, so no reader gets a non-finite
    number."""

    def __init__(self, labels: Sequence[str]):
        self.size = len(labels)
        marker = _marker(self.size, 0)
        self._template = _SerializedTemplate(labelled_array(labels, marker),
                                             {"data": marker}, stamped=False)
        self._data = self._template.runs["data"]

    def fill(self, values) -> bytes:
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (self.size,):
            raise ValueError(f"{values.size} values for {self.size} labelled fields")
        if not np.isfinite(values).all():  # rare: checked first, cleaned only then
            values = np.nan_to_num(values, nan=0.0, posinf=FLOAT_MAX, neginf=-FLOAT_MAX)
        self._data[:] = values
        return self._template.bytes()


class SerializedWrenchWriter:
    """WrenchStamped in ``frame_id`` as CDR bytes for ``Publisher.publish``."""

    def __init__(self, frame_id: str):
        from geometry_msgs.msg import WrenchStamped

        msg = WrenchStamped()
        msg.header.frame_id = frame_id
        marker = _marker(6, 0)
        (msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z,
         msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z) = marker.tolist()
        self._template = _SerializedTemplate(msg, {"wrench": marker}, stamped=True)
        self._wrench = self._template.runs["wrench"]

    def fill(self, stamp_ns: int, wrench) -> bytes:
        """force [N] then torque [Nm], 6 values."""
        self._wrench[:] = wrench
        return self._template.bytes(stamp_ns)


def labelled_array(labels: Sequence[str], values: Sequence[float]) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=",".join(labels), size=len(labels),
                                          stride=len(labels))]
    msg.data = [float(v) for v in values]
    return msg


def status_values(stamp_s: float, result, nominal_age: float = 0.0,
                  external_age: float = -1.0,
                  human_point_age: float = -1.0) -> tuple[float, ...]:
    """The kecbf/status fields (STATUS_FIELDS) of one FilterResult, by name; nominal_age
    [s]: how much older than the state its nominal is, -1 = none (braking only);
    external_age, human_point_age [s]: the same of its external estimate and of the
    person's point, -1 = none."""
    predicted = result.predicted_kinetic_energy
    return labelled_row(STATUS_FIELDS, dict(
        stamp_s=stamp_s, kinetic_energy=result.kinetic_energy, k_max=result.k_max,
        h=result.h, psi_nominal=result.psi_nominal, safety_power=result.safety_power,
        external_power=result.external_power, active=float(result.active),
        solve_time_us=result.solve_time_us, gamma=result.gamma,
        predicted_kinetic_energy=result.kinetic_energy if math.isnan(predicted) else predicted,
        command_delay=result.command_delay, hold_energy=result.hold_energy,
        **contact_fields(result), torque_rate_limit=result.torque_rate_limit,
        nominal_age=nominal_age, stale_state=0.0, external_age=external_age,
        human_point_age=human_point_age))


def contact_fields(result) -> dict:
    """The status's contact fields of one FilterResult (0, 0, -1 without points)."""
    if result.contact_point < 0:
        return dict(contact_energy=0.0, contact_energy_limit=0.0, contact_point=-1.0)
    return dict(contact_energy=result.contact_energy,
                contact_energy_limit=result.contact_energy_limit,
                contact_point=float(result.contact_point))


def zero_torque_status(stamp_s: float, kinetic_energy: float, params) -> tuple[float, ...]:
    """The kecbf/status of a zero torque sent without filtering (stale state): the energy
    is that of the last state [J]; no power, no solve."""
    return labelled_row(STATUS_FIELDS, dict(
        stamp_s=stamp_s, kinetic_energy=kinetic_energy, k_max=params.k_max,
        h=params.k_max - kinetic_energy, psi_nominal=0.0, safety_power=0.0,
        external_power=0.0, active=0.0, solve_time_us=0.0, gamma=params.gamma,
        predicted_kinetic_energy=kinetic_energy, command_delay=params.command_delay,
        hold_energy=0.0, contact_energy=0.0, contact_energy_limit=0.0, contact_point=-1.0,
        torque_rate_limit=params.torque_rate_limit, nominal_age=-1.0, stale_state=1.0,
        external_age=-1.0, human_point_age=-1.0))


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


LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN,
          "ERROR": DiagnosticStatus.ERROR}


def diagnostics(node_name: str, stamp: Time, level: str, message: str,
                values: dict) -> DiagnosticArray:
    status = DiagnosticStatus(level=LEVELS[level], name=node_name, message=message,
                              hardware_id="kecbf_ros")
    status.values = [KeyValue(key=k, value=_fmt(v)) for k, v in values.items()]
    array = DiagnosticArray()
    array.header.stamp = stamp
    array.status = [status]
    return array


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else str(value)
    return str(value)
