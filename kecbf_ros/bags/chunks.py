"""A bag's messages chunk by chunk, in log-time order, without the ``mcap`` library's
per-message heap.

The library orders messages across chunks with a heap of Python objects, whose comparisons
cost more than reading the bag. A bag whose chunks do not overlap in log time (every bag a
single writer makes: the recorder, ``kecbf run``, refilter, rosbag2) needs no heap: its
chunks in time order, each chunk's messages sorted by log time (stable), give the same
order as the library's ``log_time_order=True``. Where chunks overlap, or the file has no
chunk index, ``None`` tells the caller to take the library's path. Memory: one chunk
(about 1 MB uncompressed) at a time.
"""

import struct
import zlib
from collections.abc import Iterator

_MESSAGE = 0x05
_HEADER = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len


class ChunkDamage(Exception):
    """A chunk that cannot be read (a CRC mismatch, a record past its end)."""


def ordered_chunks(summary) -> list | None:
    """The summary's chunk indexes in log-time order, or None where a heap is needed
    (no index, or two chunks whose log-time ranges overlap)."""
    indexes = sorted(summary.chunk_indexes,
                     key=lambda c: (c.message_start_time, c.chunk_start_offset))
    if not indexes:
        return None
    for a, b in zip(indexes, indexes[1:], strict=False):
        # equal boundary times keep the file's order (the library's tie-break)
        if b.message_start_time < a.message_end_time or (
                b.message_start_time == a.message_end_time
                and b.chunk_start_offset < a.chunk_start_offset):
            return None
    return indexes


def _chunk_data(f, index, validate_crc: bool) -> bytes:
    f.seek(index.chunk_start_offset + _HEADER.size)
    head = f.read(_CHUNK_HEAD.size)
    _, _, size, crc, name_length = _CHUNK_HEAD.unpack(head)
    compression = f.read(name_length).decode()
    (length,) = struct.unpack("<Q", f.read(8))
    raw = f.read(length)
    if len(raw) != length:
        raise ChunkDamage(f"chunk at byte {index.chunk_start_offset} is cut off")
    if compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(raw)
    elif compression == "":
        data = raw
    else:
        raise ChunkDamage(f"chunk compression '{compression}' unknown")
    if validate_crc and crc != 0 and zlib.crc32(data) != crc:
        raise ChunkDamage(f"chunk at byte {index.chunk_start_offset}: CRC mismatch")
    return data


def chunk_messages(f, indexes: list, channels: set[int] | None,
                   validate_crc: bool = True) -> Iterator[tuple[int, int, int, bytes]]:
    """(channel id, log time [ns], publish time [ns], data) of every message on
    ``channels`` (None: all), chunk by chunk, each chunk's messages in log-time order."""
    for index in indexes:
        if channels is not None and index.message_index_offsets and \
                not channels.intersection(index.message_index_offsets):
            continue  # no message of the wanted channels in this chunk
        data = _chunk_data(f, index, validate_crc)
        found, pos, end, ordered, last = [], 0, len(data), True, -1
        while pos < end:
            opcode, length = _HEADER.unpack_from(data, pos)
            body = pos + _HEADER.size
            pos = body + length
            if pos > end:
                raise ChunkDamage(f"chunk at byte {index.chunk_start_offset}: a record "
                                  "runs past its end")
            if opcode != _MESSAGE:
                continue
            channel, _, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, body)
            if channels is not None and channel not in channels:
                continue
            ordered = ordered and log_time >= last
            last = log_time
            found.append((channel, log_time, publish_time,
                          data[body + _MESSAGE_HEAD.size:pos]))
        if not ordered:  # stable: equal log times keep the chunk's order
            found.sort(key=lambda m: m[1])
        yield from found
