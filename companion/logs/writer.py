"""A small MCAP writer for JSON channels (each with a JSON schema), shared by the SITL's truth file
and the service's logs, so that both open in Foxglove and in any MCAP reader.

The service closes a chunk every second (so that a crash loses at most a second), for hours. The mcap
library's writer keeps one ChunkIndex object per chunk until the file is finished, a dataclass with a
dict of one offset per channel: about 1.4 kB each on the Python heap, and several times that in
resident memory once those small, long-lived objects are scattered among the chunks' short-lived
buffers. ``PackedChunkIndexes`` keeps each entry as the bytes the summary will hold instead (about
230 bytes, in one buffer), and the file written is byte for byte the same.

Records are encoded by orjson (a tenth of the stdlib encoder's time, issue 16), compact, with NaN and the
infinities as null.
"""

from __future__ import annotations

import json
import math
import os
import struct
import sys
from pathlib import Path
from typing import Any, BinaryIO

import orjson
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import ChunkIndex, MessageIndex
from mcap.writer import CompressionType, Writer


class JsonMcapWriter:
    def __init__(self, path: str | Path, profile: str = "", compression: str = "zstd",
                 chunk_size: int = 256 * 1024):
        self.path = Path(path)
        self._fh: BinaryIO = self.path.open("wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self.chunk_indexes = PackedChunkIndexes.install(self._writer)  # None: the library's own list
        self._add_message = _fast_add_message(self._writer)
        self._writer.start(profile=profile, library="companion-wind")
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.closed = False

    def add_channel(self, topic: str, schema_name: str, schema: dict[str, Any],
                    metadata: dict[str, str] | None = None) -> int:
        sid = self._writer.register_schema(name=schema_name, encoding="jsonschema",
                                           data=json.dumps(schema).encode())
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                            metadata=metadata or {})
        self._channels[topic] = cid
        self._seq[topic] = 0
        return cid

    def add_raw_channel(self, topic: str, message_encoding: str, schema_name: str = "",
                        metadata: dict[str, str] | None = None) -> int:
        """A channel without a schema (e.g. raw MAVLink bytes)."""
        sid = self._writer.register_schema(name=schema_name, encoding="", data=b"") if schema_name else 0
        cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid,
                                            metadata=metadata or {})
        self._channels[topic] = cid
        self._seq[topic] = 0
        return cid

    def write(self, topic: str, log_time_ns: int, obj: Any, publish_time_ns: int | None = None) -> bytes:
        """``obj`` as JSON (returned, as written). NaN and infinities are written as null: JSON has no NaN, and
        a reader such as Foxglove's (JSON.parse) refuses a message that has one."""
        data = encode_json(obj)
        self.write_bytes(topic, log_time_ns, data, publish_time_ns)
        return data

    def write_bytes(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        self._add_message(self._channels[topic], int(log_time_ns), data,
                          int(log_time_ns if publish_time_ns is None else publish_time_ns), seq & 0xFFFFFFFF)

    def flush(self) -> None:
        """Close the open chunk and push it to the disk: a crash after this loses nothing before it."""
        self._writer.flush()
        self._fh.flush()
        os.fsync(self._fh.fileno())

    @property
    def bytes_written(self) -> int:
        return self._fh.tell()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if not self.closed:
            self._writer.finish()
            self._fh.close()
            self.closed = True

    def __enter__(self) -> JsonMcapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = 2 + 4 + 8 + 8


def _fast_add_message(writer: Writer):
    """``add_message(channel_id, log_time, data, publish_time, sequence)`` for ``writer``: what the mcap
    writer's own does (the file's statistics, the chunk's time range and message index, then the Message
    record), with the record's head packed once instead of field by field through the library's record
    builder (a tenth of its 24 us a message here, at 850 messages a second; issue 16). It reaches the writer's
    private state by name, as PackedChunkIndexes does; where that state is not as expected (another mcap
    release, or a writer without chunks), it is the library's own add_message. tests/test_mcap_json.py
    checks that both write the same bytes."""
    stats = getattr(writer, "_Writer__statistics", None)
    chunk = getattr(writer, "_Writer__chunk_builder", None)
    finalize = getattr(writer, "_Writer__maybe_finalize_chunk", None)
    buffer = getattr(getattr(chunk, "record_writer", None), "_buffer", None)
    if stats is None or chunk is None or finalize is None or buffer is None or \
            not hasattr(chunk, "message_indices") or not hasattr(stats, "channel_message_counts"):
        def library(channel_id, log_time, data, publish_time, sequence):
            writer.add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                               sequence=sequence)
        return library
    pack = _MESSAGE_HEAD.pack
    opcode = int(Opcode.MESSAGE)

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        # the file's time range, then the chunk's: written out twice, as a call per message would cost more
        if stats.message_count == 0:
            stats.message_start_time = log_time
        elif log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        if chunk.num_messages == 0:
            chunk.message_start_time = log_time
        elif log_time < chunk.message_start_time:
            chunk.message_start_time = log_time
        if log_time > chunk.message_end_time:
            chunk.message_end_time = log_time
        buf = chunk.record_writer._buffer  # the builder replaces its buffer at each chunk's end
        index = chunk.message_indices.get(channel_id)
        if not index:
            index = chunk.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        chunk.num_messages += 1
        buf.write(pack(opcode, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        finalize()

    return add


_warned_unpacked = False


class PackedChunkIndexes:
    """Stands in for the mcap writer's list of ChunkIndex records (it appends one per chunk and, when the
    file is finished, writes each into the summary), keeping each as its serialized record."""

    def __init__(self) -> None:
        self._records = bytearray()
        self._count = 0
        self._builder = RecordBuilder()

    @classmethod
    def install(cls, writer: Writer) -> PackedChunkIndexes | None:
        """Put a packed list in ``writer`` in place of its own. The mcap writer has no option for this, so
        it is swapped in by the attribute's (private) name. If a release renames it, the writer keeps its
        own list (a few MB more an hour, freed at each rotation) and this says so on stderr, once: a log
        is worth more than the memory. tests/test_mcap_json.py fails on such a release."""
        current = getattr(writer, "_Writer__chunk_indices", None)
        if not isinstance(current, list) or current:
            global _warned_unpacked
            if not _warned_unpacked:
                _warned_unpacked = True
                print(f"companion: mcap {_mcap_version()}: its writer no longer keeps chunk indexes in a list "
                      "named __chunk_indices; they are kept unpacked (about 1 kB a chunk until the file is "
                      "finished). companion.logs.writer.PackedChunkIndexes needs updating", file=sys.stderr,
                      flush=True)
            return None
        packed = cls()
        writer._Writer__chunk_indices = packed  # type: ignore[attr-defined]
        return packed

    def append(self, index: ChunkIndex) -> None:
        index.write(self._builder)
        self._records += self._builder.end()
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self):
        # The summary writes every entry through ``write(builder)``; all of them at once is the same bytes.
        if self._count:
            yield _RawRecords(bytes(self._records))

    @property
    def nbytes(self) -> int:
        return len(self._records)


class _RawRecords:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


def _mcap_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("mcap")
    except PackageNotFoundError:
        return "(unknown version)"


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False)


def encode_json(obj: Any) -> bytes:
    """A record's JSON: orjson, compact, NaN and infinities as null; the stdlib's for what orjson does not take
    (an integer beyond 64 bits)."""
    try:
        return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY)
    except orjson.JSONEncodeError:
        return _ENCODER.encode(_finite_or_null(obj)).encode()


def _finite_or_null(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_null(v) for v in obj]
    return obj


def vector_schema(title: str, fields: dict[str, str]) -> dict[str, Any]:
    """A JSON schema for an object of named numeric fields or arrays ("number" or "array")."""
    props = {}
    for name, kind in fields.items():
        props[name] = {"type": "number"} if kind == "number" else {"type": "array", "items": {"type": "number"}}
    return {"title": title, "type": "object", "properties": props}
