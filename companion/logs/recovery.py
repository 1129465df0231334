"""``companion log recover``: a log its writer never finished, copied into a valid one."""

from __future__ import annotations

import struct
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer


def recover(path: str, out: str | None = None) -> dict:
    """Copy every complete record of a file cut short (a crash, SIGKILL, power loss) into a valid one.

    A file whose writer died has no summary or footer, and perhaps a torn last chunk. The stream reader
    walks it from the start; every message of every complete chunk is kept, and the rest is reported.
    """
    src = Path(path)
    dst = Path(out) if out else src.with_suffix(".recovered.mcap")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    stopped = ""
    n = 0
    with src.open("rb") as fin, dst.open("wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="companion-wind", library="companion-wind recover")
        schema_map: dict[int, int] = {}
        channel_map: dict[int, int] = {}
        try:
            for record in StreamReader(fin, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                    schema_map[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    channel_map[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_map.get(record.schema_id, 0), record.metadata)
                elif isinstance(record, Message) and record.channel_id in channel_map:
                    writer.add_message(channel_map[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    n += 1
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:  # the torn end of the file
            stopped = f"{type(exc).__name__}: {exc}"[:200]
        writer.finish()
    return {"path": str(dst), "messages": n, "channels": len(channels), "stopped": stopped}
