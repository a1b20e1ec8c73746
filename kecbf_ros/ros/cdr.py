"""Messages as CDR bytes, without building Python messages at 1 kHz: JointStates read from
their bytes, and the 1 kHz publications written as bytes from a template.

rclpy builds a Python JointState (a Header, seven name strings, three arrays) for every
message a subscription takes, and converts a Python message into a C one at every
publication; a raw subscription hands over the bytes, and ``Publisher.publish`` takes
bytes too. The cost saved per message is in docs/benchmarks.md.
"""

import re
import struct
from array import array
from collections.abc import Sequence
from functools import cache

import numpy as np
from builtin_interfaces.msg import Time
from sensor_msgs.msg import JointState

from kecbf_ros.contract import ROWS_LABEL, labelled_rows
from kecbf_ros.core.compiled import all_finite
from kecbf_ros.errors import InvalidInput
from kecbf_ros.ros.messages import labelled_array, stamp_to_ns

FLOAT_MAX = float(np.finfo(np.float64).max)

# --- JointStates read from their CDR bytes ---------------------------------------------
# Little-endian plain CDR (XCDR1, what Fast DDS writes) is read directly; any other
# encapsulation goes through rclpy's deserialize_message.
_CDR_LE = b"\x00\x01"


def clock_stamp_ns(cdr: bytes) -> int:
    """rosgraph_msgs/Clock in CDR: a 4-byte encapsulation header, then int32 sec and
    uint32 nanosec (little endian, the only encoding rclpy publishes here). A Header's
    stamp sits at the same place: a JointState's stamp, without reading the rest."""
    sec, nanosec = struct.unpack_from("<iI", cdr, 4)
    return sec * 1_000_000_000 + nanosec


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


class LabelledArrayReader:
    """The rows of a labelled array (kecbf/status, sim/ground_truth: a Float64MultiArray,
    ``contract.labelled_rows``) from its CDR bytes, as a (rows, width) float64 array, or
    InvalidInput saying what is wrong with them. A stream repeats its layout (the labels):
    the last one's bytes are kept, and a message with the same ones is read by an offset."""

    def __init__(self):
        self._layout, self._rows = b"", 1

    def rows(self, cdr: bytes) -> np.ndarray:
        try:
            if cdr[:2] != _CDR_LE:
                return self._deserialized(cdr)
            return self._read_le(cdr)
        except (struct.error, ValueError, UnicodeDecodeError, RuntimeError) as err:
            raise InvalidInput(f"malformed labelled array ({len(cdr)} bytes of CDR): "
                               f"{err}") from None

    def _read_le(self, cdr: bytes) -> np.ndarray:
        layout = self._layout
        if layout and cdr[4:4 + len(layout)] == layout:
            at, rows = 4 + len(layout), self._rows
        else:
            at, rows = self._read_layout(cdr)
        (count,) = struct.unpack_from("<I", cdr, at)
        at += 4
        if count:
            at = _aligned(at, 8)
        _checked(cdr, at, count, 8)
        data = np.frombuffer(cdr, dtype="<f8", count=count, offset=at)
        if rows <= 1:
            return data.reshape(1, count)
        width = count // rows  # labelled_rows' rule: a remainder is no row's
        return data[:rows * width].reshape(rows, width)

    def _read_layout(self, cdr: bytes) -> tuple[int, int]:
        """The layout's dims (label, size, stride) and data_offset: the offset of the data's
        count after them, and the rows the second dim says (labelled_rows' rule)."""
        unpack = struct.unpack_from
        (dims,) = unpack("<I", cdr, 4)
        at, labels, sizes = 8, [], []
        for _ in range(_checked(cdr, at, dims, 12)):
            (length,) = unpack("<I", cdr, at)
            end = at + 4 + _checked(cdr, at + 4, length, 1)
            if length == 0 or cdr[end - 1] != 0:
                raise ValueError("a dimension's label is not NUL-terminated")
            labels.append(bytes(cdr[at + 4:end - 1]).decode("utf-8"))
            at = _aligned(end, 4)
            size, _stride = unpack("<II", cdr, at)
            sizes.append(size)
            at += 8
        at += 4  # data_offset
        rows = sizes[1] if len(labels) > 1 and labels[1] == ROWS_LABEL else 1
        self._layout, self._rows = bytes(cdr[4:at]), rows
        return at, rows

    @staticmethod
    def _deserialized(cdr: bytes) -> np.ndarray:
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import Float64MultiArray

        rows = labelled_rows(deserialize_message(bytes(cdr), Float64MultiArray))
        return np.array(rows, dtype=np.float64).reshape(len(rows), -1)


def _aligned(offset: int, alignment: int) -> int:
    """``offset`` rounded up to ``alignment``, counted from the CDR payload (byte 4)."""
    return offset + (-(offset - 4) % alignment)


def _checked(cdr: bytes, at: int, count: int, item_size: int) -> int:
    """``count``, if ``count`` items of ``item_size`` bytes fit after ``at``."""
    if at + count * item_size > len(cdr):
        raise ValueError(f"a sequence of {count} items runs past the end")
    return count


# --- serialized publications -------------------------------------------------------------
# Publisher.publish also takes a message's CDR bytes, and then skips rclpy's conversion of
# the Python message into a C one (every name string, every array) at each publication. The
# bytes come from a template that rclpy's serialize_message made once, with marker values
# that locate the stamp and the float64 runs, which are then overwritten in place
# (test_ros_io reads them back with rclpy and rosbags).
# serialize_message can leave a few junk bytes after the last field (rosbags then refuses
# the message): each template's message ends with its last float64 run, and is cut there.
_MARK_SEC, _MARK_NANOSEC = 2023406814, 123456789


def _marker(size: int, field: int) -> np.ndarray:
    """Distinct doubles no real value is likely to be, one run per field."""
    return 1.0e5 + 1.0e3 * field + np.arange(size) * 0.1234567891


_PRIMITIVE_SIZES = {
    "boolean": 1, "bool": 1, "octet": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1,
    "int16": 2, "uint16": 2, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "int64": 8, "uint64": 8, "double": 8, "float64": 8, "long double": 16,
}


def cdr_message_end(msg, pos: int = 0, padding=None) -> int:
    """Where ``msg``'s plain XCDR1 body ends, from its own fields (alignment counted from
    the end of the 4-byte encapsulation); ``padding(start, end)``, if given, is called with
    every alignment gap of the body."""

    def align(pos: int, size: int) -> int:
        end = pos + (-pos) % size
        if padding is not None and end > pos:
            padding(pos, end)
        return end

    def field(kind: str, value, pos: int) -> int:
        layout = _layout(kind)
        what = layout[0]
        if what in ("sequence", "array"):
            if what == "sequence":
                pos = align(pos, 4) + 4
            inner = _layout(layout[1])
            if inner[0] == "primitive":  # aligned once: every item's size is its alignment
                return align(pos, min(inner[1], 8)) + inner[1] * len(value) if len(value) \
                    else pos
            for item in value:
                pos = field(layout[1], item, pos)
            return pos
        if what == "string":
            return align(pos, 4) + 4 + len(value.encode()) + 1
        if what == "wstring":
            return align(pos, 4) + 4 + 4 * len(value)
        if what == "primitive":
            return align(pos, min(layout[1], 8)) + layout[1]
        return message(value, pos)

    def message(m, pos: int) -> int:
        for name, kind in _fields_of(type(m)):
            pos = field(kind, getattr(m, name), pos)
        return pos

    return message(msg, pos)


@cache
def _layout(kind: str) -> tuple:
    """How a field of this IDL type lies in CDR: ("sequence", inner kind), ("array", inner
    kind), ("string",), ("wstring",), ("primitive", size) or ("message",); parsed once a
    type (a diagnostics message has a hundred fields)."""
    if kind.startswith("sequence<"):
        return ("sequence", kind[len("sequence<"):-1].split(",")[0].strip())
    array = re.match(r"^(.+)\[(\d+)\]$", kind)
    if array:
        return ("array", array.group(1))
    if kind.startswith("string"):
        return ("string",)
    if kind.startswith("wstring"):
        return ("wstring",)
    if kind in _PRIMITIVE_SIZES:
        return ("primitive", _PRIMITIVE_SIZES[kind])
    return ("message",)


@cache
def _fields_of(message_type) -> tuple:
    """(name, kind) of a message type's fields, in order (rclpy copies its dict each call)."""
    return tuple(message_type.get_fields_and_field_types().items())


def _zero_padding(msg, data: bytearray) -> bytes:
    """``data`` (rclpy's CDR of ``msg``) with every alignment gap zeroed: rclpy leaves
    whatever its buffer held there, so two processes' bytes of the same message would
    differ."""

    def zero(start: int, end: int) -> None:
        data[4 + start:4 + end] = bytes(end - start)

    cdr_message_end(msg, padding=zero)
    return bytes(data)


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
        frozen = _zero_padding(msg, bytearray(serialize_message(msg)))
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
    ``Publisher.publish``: one row of the fields, or several (a template for each count).
    An overflowed value (an absurd input state) is clipped to the largest double; a NaN
    stays NaN (a field with no value: a reader must not take it for a measured 0)."""

    def __init__(self, labels: Sequence[str]):
        self.labels, self.size = tuple(labels), len(labels)
        self._templates: dict[int, tuple[_SerializedTemplate, np.ndarray]] = {}

    def _template(self, rows: int) -> tuple["_SerializedTemplate", np.ndarray]:
        if rows not in self._templates:
            marker = _marker(self.size * rows, 0)
            template = _SerializedTemplate(labelled_array(self.labels, marker, rows),
                                           {"data": marker}, stamped=False)
            self._templates[rows] = template, template.runs["data"]
        return self._templates[rows]

    def fill(self, values) -> bytes:
        """One row (``size`` values) or rows (``(n, size)``)."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape[-1:] != (self.size,) or values.ndim > 2 or not values.size:
            raise ValueError(f"{values.size if values.ndim < 2 else values.shape} values for "
                             f"{self.size} labelled fields (a row, or rows of them)")
        if not all_finite(values):  # checked first, cleaned only then
            values = _cleaned(values)
        template, data = self._template(1 if values.ndim == 1 else len(values))
        data[:] = values.ravel()
        return template.bytes()


def _cleaned(values: np.ndarray) -> np.ndarray:
    """``np.nan_to_num(values, nan=np.nan, posinf=FLOAT_MAX, neginf=-FLOAT_MAX)``, the same
    bits (every NaN numpy's own), at a third of its time: a ground truth without a body in
    the way has NaN fields every step."""
    boxed = np.minimum(np.maximum(values, -FLOAT_MAX), FLOAT_MAX)
    return np.where(np.isnan(values), np.nan, boxed)


class RowBatch:
    """Rows published ``rows`` to a message (``publish(cdr bytes)``), the rest on
    ``flush``: what is only logged travels in fewer messages. One row a message with
    ``rows`` 1, at once."""

    def __init__(self, writer: SerializedLabelledArrayWriter, publish, rows: int = 1):
        self.writer, self.publish, self.rows = writer, publish, rows
        self._pending: list = []
        self._waiting = None  # the first pending row when flush_waiting last looked

    def add(self, row) -> None:
        if self.rows == 1:
            self.publish(self.writer.fill(row))
            return
        self._pending.append(row)
        if len(self._pending) >= self.rows:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            rows, self._pending = self._pending, []
            self.publish(self.writer.fill(rows))

    def flush_waiting(self) -> None:
        """Called every period: flushes rows that were pending at the previous call too
        (the batch stopped filling), so no row waits more than two periods."""
        if self._pending and self._pending[0] is self._waiting:
            self.flush()
        self._waiting = self._pending[0] if self._pending else None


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
