"""A bag whose writer was killed (no summary, its last chunk cut off), read as the tools
read any bag: in file order, up to its last whole chunk, saying where it stopped. (``kecbf
recover`` copies the same messages into a closed bag.)"""

from collections.abc import Iterator
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader


class CutBag:
    def __init__(self, path: Path):
        self.path = path
        self.cut: str | None = None  # where it stopped, once read
        self._scan: tuple[dict, dict] | None = None

    def records(self, f) -> Iterator:
        """Its schemas, channels, messages and metadata in file order, up to the last
        whole chunk; where reading stopped, and why, is left in ``cut``."""
        stream = StreamReader(f, emit_chunks=False, validate_crcs=True)
        count, intact = 0, 0
        try:
            for record in stream.records:
                if isinstance(record, Schema | Channel | Message | Metadata):
                    yield record
                    count += isinstance(record, Message)
                intact = f.tell()
        except Exception as err:  # noqa: BLE001 - a truncated or damaged tail ends it
            why = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
            self.cut = (f"{self.path} was cut off (its writer did not close it): read up to "
                        f"about byte {intact} of {self.path.stat().st_size}, {count} "
                        f"messages; the rest is not whole ({why}); kecbf recover "
                        f"{self.path} -o OUT.mcap saves the same messages in a closed bag")

    def scanned(self) -> tuple[dict, dict]:
        """(topics {name: type}, metadata records) from one pass over its records."""
        if self._scan is None:
            schemas, topics, metadata = {}, {}, {}
            with open(self.path, "rb") as f:
                for record in self.records(f):
                    if isinstance(record, Schema):
                        schemas[record.id] = record.name
                    elif isinstance(record, Channel):
                        topics[record.topic] = schemas.get(record.schema_id, "")
                    elif isinstance(record, Metadata):
                        metadata[record.name] = dict(record.metadata)
            self._scan = (topics, metadata)
        return self._scan

    def messages(self, wanted: set | None) -> Iterator[tuple[str, str, bytes, int, int]]:
        """(topic, type name, data, log time [ns], publish time [ns]) of the messages on
        the ``wanted`` topics (None: all), in file order."""
        schemas, channels = {}, {}
        with open(self.path, "rb") as f:
            for record in self.records(f):
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                elif isinstance(record, Message) and record.channel_id in channels:
                    topic, type_name = channels[record.channel_id]
                    if wanted is None or topic in wanted:
                        yield (topic, type_name, record.data, record.log_time,
                               record.publish_time)
