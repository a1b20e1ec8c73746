"""Many CDR messages of one stream read at once: a bag's JointStates and labelled arrays
as numpy rows, without a Python call per message.

The messages of one stream repeat their layout: the same names, the same counts, so the
same length and the same bytes everywhere but the stamp and the float64 data. A run of
equal-length messages is taken as one (messages, bytes) uint8 array; where every byte
outside the stamp and the data equals the first message's, the data columns are read
from it as float64 in one step. Any message that differs is read alone, by ros/cdr.py's
readers (which also say what is wrong with a malformed one).
"""

import struct
from itertools import groupby

import numpy as np

from kecbf_ros.ros.cdr import JointStateReader, LabelledArrayReader, _aligned, _checked

_CDR_LE = b"\x00\x01"


def _joint_state_runs(cdr: bytes) -> list[tuple[int, int]]:
    """(offset, count) of a little-endian JointState's position, velocity, effort."""
    unpack = struct.unpack_from
    (frame_len,) = unpack("<I", cdr, 12)
    at = _aligned(16 + _checked(cdr, 16, frame_len, 1), 4)
    (names,) = unpack("<I", cdr, at)
    at += 4
    for _ in range(_checked(cdr, at, names, 5)):
        (length,) = unpack("<I", cdr, at)
        at = _aligned(at + 4 + _checked(cdr, at + 4, length, 1), 4)
    runs = []
    for _ in range(3):
        at = _aligned(at, 4)
        (count,) = unpack("<I", cdr, at)
        at += 4
        if count:
            at = _aligned(at, 8)
        _checked(cdr, at, count, 8)
        runs.append((at, count))
        at += 8 * count
    return runs


def _same_layout(block: np.ndarray, varying: list[tuple[int, int]]) -> bool:
    """Every message of ``block`` (messages, bytes) equals the first outside the byte
    ranges ``varying`` ((start, end) pairs)."""
    fixed = np.ones(block.shape[1], dtype=bool)
    for start, end in varying:
        fixed[start:end] = False
    return bool((block[:, fixed] == block[0, fixed]).all())


def _stamps_ns(block: np.ndarray) -> np.ndarray:
    """header.stamp [ns] of each message of ``block`` (int32 sec, uint32 nanosec at 4)."""
    sec = np.ascontiguousarray(block[:, 4:8]).view("<i4")[:, 0].astype(np.int64)
    nanosec = np.ascontiguousarray(block[:, 8:12]).view("<u4")[:, 0]
    return sec * 1_000_000_000 + nanosec


def _floats(block: np.ndarray, offset: int, count: int) -> np.ndarray:
    return np.ascontiguousarray(block[:, offset:offset + 8 * count]).view("<f8")


def read_joint_states(messages: list[bytes], reader: JointStateReader | None = None):
    """(stamps [ns] int64, position, velocity, effort (messages, joints) float64) of
    JointState CDR messages; InvalidInput (ros/cdr.py) for a malformed one."""
    reader = reader or JointStateReader()
    stamps, blocks = [], {"position": [], "velocity": [], "effort": []}
    for length, run in groupby(messages, key=len):
        run = list(run)
        first = run[0]
        if len(run) > 1 and first[:2] == _CDR_LE:
            try:
                runs = _joint_state_runs(first)
            except (struct.error, ValueError):
                runs = None
            block = np.frombuffer(b"".join(run), dtype=np.uint8).reshape(len(run), length)
            if runs is not None and _same_layout(
                    block, [(4, 12), *((at, at + 8 * n) for at, n in runs)]):
                stamps.append(_stamps_ns(block))
                for name, (at, n) in zip(blocks, runs, strict=True):
                    blocks[name].append(_floats(block, at, n))
                continue
        for cdr in run:  # alone: a single message, another encoding, another layout
            js = reader.read(cdr)
            stamps.append(np.array([js.stamp_ns], dtype=np.int64))
            for name in blocks:
                blocks[name].append(np.asarray(getattr(js, name))[None, :])
    if not stamps:
        return (np.zeros(0, dtype=np.int64), *(np.zeros((0, 0)) for _ in range(3)))
    return (np.concatenate(stamps), *(np.vstack(b) for b in blocks.values()))


def _labelled_data(cdr: bytes) -> tuple[int, int, int]:
    """(offset, count, rows) of a little-endian labelled array's data."""
    unpack = struct.unpack_from
    probe = LabelledArrayReader()
    at, rows = probe._read_layout(cdr)
    (count,) = unpack("<I", cdr, at)
    at += 4
    if count:
        at = _aligned(at, 8)
    _checked(cdr, at, count, 8)
    return at, count, rows


def read_labelled_arrays(messages: list[bytes], reader: LabelledArrayReader | None = None
                         ) -> list[np.ndarray]:
    """Each labelled array's rows ((rows, width) float64), as LabelledArrayReader.rows
    gives them; InvalidInput for a malformed one."""
    reader = reader or LabelledArrayReader()
    out: list[np.ndarray] = []
    for length, run in groupby(messages, key=len):
        run = list(run)
        first = run[0]
        if len(run) > 1 and first[:2] == _CDR_LE:
            try:
                at, count, rows = _labelled_data(first)
            except (struct.error, ValueError, UnicodeDecodeError):
                at = None
            block = np.frombuffer(b"".join(run), dtype=np.uint8).reshape(len(run), length)
            if at is not None and _same_layout(block, [(at, at + 8 * count)]):
                data = _floats(block, at, count)
                if rows <= 1:
                    out.extend(data[:, None, :])
                else:  # labelled_rows' rule: a remainder is no row's
                    width = count // rows
                    out.extend(data[:, :rows * width].reshape(len(run), rows, width))
                continue
        out.extend(reader.rows(cdr) for cdr in run)
    return out


def read_wrenches(messages: list[bytes]) -> np.ndarray:
    """(messages, 7) rows of WrenchStamped CDR messages: the stamp [s], force [N], torque
    [Nm]; a message of another layout decoded by rclpy (BagError if it is not valid)."""
    from rclpy.serialization import deserialize_message

    from kecbf_ros.ros.messages import stamp_to_sec

    out = []
    for length, run in groupby(messages, key=len):
        run = list(run)
        first = run[0]
        if len(run) > 1 and first[:2] == _CDR_LE and length >= 16:
            (frame_len,) = struct.unpack_from("<I", first, 12)
            at = _aligned(16 + frame_len, 8)
            block = np.frombuffer(b"".join(run), dtype=np.uint8).reshape(len(run), length)
            if at + 48 <= length and _same_layout(block, [(4, 12), (at, at + 48)]):
                stamps = _stamps_ns(block) * 1e-9  # as stamp_to_sec
                out.append(np.column_stack([stamps, _floats(block, at, 6)]))
                continue
        from geometry_msgs.msg import WrenchStamped

        for cdr in run:
            m = deserialize_message(cdr, WrenchStamped)
            f, tq = m.wrench.force, m.wrench.torque
            out.append(np.array([[stamp_to_sec(m.header.stamp), f.x, f.y, f.z,
                                  tq.x, tq.y, tq.z]]))
    return np.vstack(out) if out else np.zeros((0, 7))
