"""``kecbf recover``: the whole messages of a bag whose writer died, into a closed bag."""

from dataclasses import dataclass
from pathlib import Path

from mcap.stream_reader import StreamReader

from kecbf_ros.bags.bagfile import BagWriter, check_mcap_file
from kecbf_ros.errors import BagError


@dataclass
class Recovered:
    """What ``recover`` saved: messages, and where the input stopped being readable."""

    messages: int
    topics: int
    input_bytes: int
    intact_bytes: int  # the input up to the last complete record read
    damage: str  # why reading stopped ('' = the file ended cleanly)


def recover(path: str | Path, out: str | Path) -> Recovered:
    """Copy every complete message of a bag whose writer died (no summary, truncated last
    chunk) or whose tail is damaged into a new, properly closed bag."""
    from mcap.records import Channel, Message, Metadata, Schema

    path = Path(path)
    if not path.is_file():
        raise BagError(f"bag {path} does not exist")
    check_mcap_file(path)
    schemas, channels, count = {}, {}, 0
    damage, intact = "", 0
    with open(path, "rb") as f, BagWriter(out) as writer:
        stream = StreamReader(f, emit_chunks=False, validate_crcs=True)
        try:
            for record in stream.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    schema = schemas[record.schema_id]
                    writer.add_topic(record.topic, schema.name,
                                     record.metadata.get("offered_qos_profiles"))
                elif isinstance(record, Message):
                    channel = channels[record.channel_id]
                    writer.write(channel.topic, record.data, record.log_time,
                                 record.publish_time)
                    count += 1
                elif isinstance(record, Metadata):
                    writer.add_raw_metadata(record.name, dict(record.metadata))
                intact = f.tell()
        except Exception as err:  # noqa: BLE001 - a truncated or damaged tail ends the stream
            damage = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
    return Recovered(count, len(channels), path.stat().st_size, intact, damage)
