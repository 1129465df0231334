"""``companion log info`` and ``companion log recover`` for the service's MCAP files."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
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
        except (McapError, EOFError, ValueError, OSError) as exc:  # the torn end of the file
            stopped = f"{type(exc).__name__}: {exc}"[:200]
        writer.finish()
    return {"path": str(dst), "messages": n, "channels": len(channels), "stopped": stopped}


def read_messages(path: str, topics: tuple[str, ...] | None = None):
    """(topic, log_time_ns, payload) for every message; JSON decoded, raw bytes left as bytes."""
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(topics=list(topics) if topics else None):
            if channel.message_encoding == "json":
                yield channel.topic, message.log_time, json.loads(message.data)
            else:
                yield channel.topic, message.log_time, message.data


def print_info(path: str) -> None:
    counts: dict[str, int] = defaultdict(int)
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _, channel, message in reader.iter_messages():
            t = channel.topic
            counts[t] += 1
            first.setdefault(t, message.log_time)
            last[t] = message.log_time
        meta = list(reader.iter_metadata())
    t0, t1 = min(first.values(), default=0), max(last.values(), default=0)
    print(f"{path}: {sum(counts.values())} messages, {(t1 - t0) / 1e9:.1f} s")
    for t in sorted(counts):
        span = (last[t] - first[t]) / 1e9
        rate = (counts[t] - 1) / span if span > 0 else 0.0
        print(f"  {t:20s} {counts[t]:8d} messages  {rate:8.1f} Hz")
    for m in meta:
        print(f"  metadata {m.name}: {', '.join(k for k in m.metadata)}")
