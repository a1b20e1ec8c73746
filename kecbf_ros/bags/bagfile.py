"""MCAP bags in the rosbag2 ``ros2`` profile, built on the ``mcap`` library.

Messages are CDR bytes from rclpy's own serialization; schemas are ``ros2msg`` texts with
every nested dependency, built from the ``.msg`` files the message packages install;
channels carry ``offered_qos_profiles`` (rosbag2 Jazzy YAML). Readers: ``ros2 bag``,
Foxglove, the ``rosbags`` library, and :class:`BagReader` here.
"""

import importlib
import json
import os
import re
import struct
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from kecbf_ros.bags.chunks import ChunkDamage, chunk_messages, ordered_chunks
from kecbf_ros.errors import BagError

SEPARATOR = "=" * 80
# the metadata record in which a BagRecorder leaves what it saw ("lost_messages": per topic)
RECORDER_METADATA = "kecbf_recorder"
PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring",
}
# rosbag2 (Jazzy) writes RMW_DURATION_INFINITE like this.
_INFINITE = "\n    sec: 9223372036\n    nsec: 854775807"


def offered_qos_yaml(reliable: bool = True, depth: int = 10, transient_local: bool = False) -> str:
    return (
        f"- history: keep_last\n  depth: {depth}\n"
        f"  reliability: {'reliable' if reliable else 'best_effort'}\n"
        f"  durability: {'transient_local' if transient_local else 'volatile'}\n"
        f"  deadline:{_INFINITE}\n  lifespan:{_INFINITE}\n  liveliness: automatic\n"
        f"  liveliness_lease_duration:{_INFINITE}\n  avoid_ros_namespace_conventions: false"
    )


def normalize_type(type_name: str) -> str:
    """'sensor_msgs/JointState' or 'sensor_msgs/msg/JointState' -> 'sensor_msgs/msg/JointState'."""
    parts = type_name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg":
        return type_name
    raise BagError(f"message type '{type_name}' is not of the form pkg/msg/Type")


def message_class(type_name: str):
    """The rclpy message class of 'pkg/msg/Type'."""
    pkg, _, name = normalize_type(type_name).split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        raise BagError(f"message type '{type_name}' is not installed") from None


def type_name_of(msg_class) -> str:
    module = msg_class.__module__.split(".")[0]
    return f"{module}/msg/{msg_class.__name__}"


def _share_roots() -> list[Path]:
    """Install prefixes that may hold share/<pkg>/msg: the sourced workspaces (colcon,
    /opt/ros) and the venv of the PyPI wheels, which sets no AMENT_PREFIX_PATH."""
    roots = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [*roots, Path(sys.prefix)]


def _msg_file(pkg: str, name: str) -> Path:
    for root in _share_roots():
        path = root / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    raise BagError(f"no definition of {pkg}/msg/{name} under "
                   f"{[str(r / 'share') for r in _share_roots()]}")


def _dependencies(pkg: str, text: str) -> list[str]:
    deps = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        field_type = re.sub(r"\[.*\]$", "", line.split()[0])
        field_type = re.sub(r"<=\d+$", "", field_type)
        if field_type in PRIMITIVES:
            continue
        if field_type == "Header":
            deps.append("std_msgs/msg/Header")
        elif "/" in field_type:
            deps.append(normalize_type(field_type))
        else:
            deps.append(f"{pkg}/msg/{field_type}")
    return deps


def serialize(msg) -> bytes:
    """rclpy's CDR bytes of ``msg``, cut to the message's true CDR length.

    rclpy's ``serialize_message`` may return a buffer longer than the message (its size
    estimate pads empty float64 sequences) with junk at the end, which strict readers such
    as rosbags refuse ("CDR message size mismatch"); the length is computed here from the
    message's own fields (4 bytes of encapsulation header + the XCDR1 body, padded to 4
    bytes as the wire does). Its alignment gaps are zeroed (rclpy leaves whatever its
    buffer held there), so that the same message always gives the same bytes.
    """
    from rclpy.serialization import serialize_message

    from kecbf_ros.ros.cdr import cdr_message_end

    data = bytearray(serialize_message(msg))

    def zero(start: int, end: int) -> None:  # rclpy leaves its buffer's old bytes there
        data[4 + start:4 + end] = bytes(end - start)

    end = cdr_message_end(msg, padding=zero)
    length = 4 + end + (-end) % 4  # DDS pads the payload to 4 bytes too
    return bytes(data[:length]).ljust(length, b"\0")


def message_definition(type_name: str) -> str:
    """The ros2msg schema of ``type_name`` with every nested dependency appended, as rosbag2
    writes it (``MSG: pkg/Type`` sections)."""
    root = normalize_type(type_name)
    pkg, _, name = root.split("/")
    try:
        main = _msg_file(pkg, name).read_text()
    except BagError:
        return _typestore_definition(root, err=sys.exc_info()[1])
    sections, seen, queue = [], {root}, _dependencies(pkg, main)
    while queue:
        dep = queue.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        dpkg, _, dname = dep.split("/")
        text = _msg_file(dpkg, dname).read_text()
        sections.append(f"{SEPARATOR}\nMSG: {dpkg}/{dname}\n{text}")
        queue.extend(_dependencies(dpkg, text))
    return "\n".join([main.rstrip("\n"), *[s.rstrip("\n") for s in sections]]) + "\n"


def _typestore_definition(type_name: str, err: BagError) -> str:
    """A type without an installed ``.msg`` (tf2_msgs here: no wheel): rosbags' Jazzy
    typestore's schema text, or the error about the missing definition."""
    from kecbf_ros.bags.typestore import typestore_definition

    try:
        return typestore_definition(type_name)
    except Exception:  # noqa: BLE001 - rosbags raises its own kinds for unknown types
        raise err from None


class BagWriter:
    """Write CDR messages into an MCAP file; chunked and compressed.

    ``flush_chunk()`` closes the current chunk so that a killed process loses at most
    what came after it; the recorder calls it once a second.
    """

    def __init__(self, path: str | Path, compression: str = "zstd",
                 chunk_size: int = 1 << 20):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}
        if compression not in kinds:
            raise BagError(f"compression '{compression}' unknown; use one of {list(kinds)}")
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile="ros2", library="kecbf_ros")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[str, int] = {}
        self.message_count = 0
        self.closed = False

    def add_topic(self, topic: str, type_name: str, qos_yaml: str | None = None) -> None:
        type_name = normalize_type(type_name)
        if topic in self._channels:
            if self._channels[topic][1] != type_name:
                raise BagError(f"topic {topic} already recorded as {self._channels[topic][1]}")
            return
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg",
                data=message_definition(type_name).encode())
        channel = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": qos_yaml or offered_qos_yaml()})
        self._channels[topic] = (channel, type_name)
        self._sequence[topic] = 0

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Serialized CDR ``data`` on a topic added before; times in ns."""
        if topic not in self._channels:
            raise BagError(f"topic {topic} was not added to the bag")
        self._sequence[topic] += 1
        self._writer.add_message(
            channel_id=self._channels[topic][0], log_time=int(log_time_ns), data=bytes(data),
            publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
            sequence=self._sequence[topic])
        self.message_count += 1

    def write_message(self, topic: str, msg, log_time_ns: int) -> None:
        self.add_topic(topic, type_name_of(type(msg)))
        self.write(topic, serialize(msg), log_time_ns)

    def add_metadata(self, name: str, values: dict) -> None:
        """A metadata record; every value is stored as JSON text (read back with
        :meth:`BagReader.metadata_values`)."""
        self._writer.add_metadata(name, {k: json.dumps(v) for k, v in values.items()})

    def add_raw_metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, dict(values))

    def flush_chunk(self) -> None:
        """Write the open chunk to the file now: what the recorder's durability rests on (a
        killed writer loses at most what came after the last flush). mcap keeps this call
        private (``Writer.__finalize_chunk``; version pinned in constraints.txt); a missing
        one is an error, and test_bag_tools checks that a flushed chunk is readable."""
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is None:
            raise BagError("this mcap library has no Writer.__finalize_chunk: the recorder "
                           "cannot flush chunks; install the version pinned in constraints.txt")
        finalize()
        self._file.flush()

    def close(self) -> None:
        if not self.closed:
            self._writer.finish()
            self._file.close()
            self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class BagMessage:
    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int

    def decode(self):
        from rclpy.serialization import deserialize_message

        try:
            kind = message_class(self.type_name)
        except BagError as missing:  # no rclpy type (tf2_msgs): rosbags' typestore decodes it
            from kecbf_ros.bags.typestore import typestore_deserialize

            try:
                return typestore_deserialize(self.data, self.type_name)
            except Exception:  # noqa: BLE001 - unknown to rosbags too, or bad CDR
                raise missing from None
        try:
            return deserialize_message(self.data, kind)
        except Exception as err:  # noqa: BLE001 - rclpy raises several kinds on bad CDR
            raise BagError(f"a {self.type_name} message on {self.topic} (log time "
                           f"{self.log_time_ns} ns) is not valid CDR: {err}") from err


class BagReader:
    """Read a bag written by kecbf_ros or rosbag2 (MCAP storage)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if self.path.is_dir():  # a rosbag2 folder: take its mcap file
            files = sorted(self.path.glob("*.mcap"))
            if not files:
                raise BagError(f"{self.path} holds no .mcap file")
            self.path = files[0]
        if not self.path.is_file():
            raise BagError(f"bag {self.path} does not exist")
        check_mcap_file(self.path)

    def _damaged(self, err: Exception, where: str) -> BagError:
        return BagError(f"{self.path} is damaged ({where}: {type(err).__name__}: {err}); "
                        f"kecbf recover {self.path} -o OUT.mcap saves the intact messages")

    def _summary(self):
        """The file's summary, or None for a bag whose writer did not close it (cut off:
        no closing magic, or no summary before it)."""
        with open(self.path, "rb") as f:
            f.seek(max(0, self.path.stat().st_size - len(MCAP_MAGIC)))
            if f.read() != MCAP_MAGIC:
                return None
            f.seek(0)
            try:
                return make_reader(f).get_summary()
            except Exception as err:  # noqa: BLE001 - any library error: the file is bad
                raise self._damaged(err, "reading its summary") from err

    def topics(self) -> dict[str, str]:
        summary = self._summary()
        if summary is None:  # cut off: the channels written before the cut
            return self._scanned()[0]
        return {c.topic: summary.schemas[c.schema_id].name
                for c in summary.channels.values()}

    def message_count(self) -> int | None:
        """The messages the bag holds, from its summary's statistics (None without)."""
        summary = self._summary()
        stats = summary.statistics if summary is not None else None
        return stats.message_count if stats is not None else None

    def metadata(self) -> dict[str, dict]:
        if self._summary() is None:  # cut off: its records before the cut (usually none)
            return self._scanned()[1]
        with open(self.path, "rb") as f:
            out = {}
            try:
                for record in make_reader(f).iter_metadata():
                    out[record.name] = dict(record.metadata)
            except Exception as err:  # noqa: BLE001 - any library error: the file is bad
                raise self._damaged(err, "reading its metadata") from err
            return out

    def _cut_off(self):
        """The reader of this bag as a cut-off one (bags/cut.py), made once."""
        if getattr(self, "_cut_reader", None) is None:
            from kecbf_ros.bags.cut import CutBag

            self._cut_reader = CutBag(self.path)
        return self._cut_reader

    def _scanned(self) -> tuple[dict, dict]:
        return self._cut_off().scanned()

    @property
    def cut(self) -> str | None:
        """Where a bag cut off stopped being readable, once read (None: it was whole)."""
        reader = getattr(self, "_cut_reader", None)
        return reader.cut if reader is not None else None

    def metadata_values(self, name: str) -> dict:
        """A metadata record written by :meth:`BagWriter.add_metadata`, JSON-decoded."""
        out = {}
        for k, v in self.metadata().get(name, {}).items():
            try:
                out[k] = json.loads(v)
            except json.JSONDecodeError:
                out[k] = v
        return out

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages in log-time order; BagError naming the file and where it breaks if it
        is damaged. A bag cut off (no summary: its writer killed) is read in file order up
        to its last whole chunk, and ``cut`` then says where it stopped."""
        wanted = set(topics) if topics is not None else None
        if self._summary() is None:
            for fields in self._cut_off().messages(wanted):
                yield BagMessage(*fields)
            return
        count = 0
        with open(self.path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)  # damage is an error, not garbage
            summary = reader.get_summary()
            indexes = ordered_chunks(summary)
            if indexes is not None:  # chunks that do not overlap: no heap needed
                channels = {i: (c.topic, summary.schemas[c.schema_id].name)
                            for i, c in summary.channels.items()
                            if wanted is None or c.topic in wanted}
                try:
                    for channel, log_time, publish_time, data in chunk_messages(
                            f, indexes, set(channels)):
                        count += 1
                        topic, type_name = channels[channel]
                        yield BagMessage(topic, type_name, data, log_time, publish_time)
                except (ChunkDamage, struct.error, KeyError, ValueError, OSError,
                        ImportError) as err:
                    raise self._damaged(err, f"after {count} messages") from err
                except Exception as err:  # noqa: BLE001 - the decompressor's own kinds
                    if type(err).__module__.startswith(("zstandard", "lz4")):
                        raise self._damaged(err, f"after {count} messages") from err
                    raise
                return
            try:
                for schema, channel, message in reader.iter_messages(
                        topics=list(wanted) if wanted is not None else None,
                        log_time_order=True):
                    count += 1
                    yield BagMessage(channel.topic, schema.name, message.data,
                                     message.log_time, message.publish_time)
            except Exception as err:  # noqa: BLE001 - any library error: the file is bad
                raise self._damaged(err, f"after {count} messages") from err

    def decoded(self, topic: str) -> list:
        return [(m.log_time_ns, m.decode()) for m in self.messages([topic])]


MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_mcap_file(path: Path) -> None:
    """BagError unless ``path`` starts like an MCAP file (empty and foreign files named)."""
    size = path.stat().st_size
    if size == 0:
        raise BagError(f"{path} is empty (0 bytes): not an MCAP bag")
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise BagError(f"{path} is not an MCAP file: it starts with {head!r}, an MCAP file "
                       f"with {MCAP_MAGIC!r}")
