"""Reading the service's MCAP logs: every message decoded, a record's vehicle time, the metadata, and
the message count of a topic from the summary (without reading the messages).

``LogError`` is what a file that is not a log, or a damaged one, raises here; callers catch it without
knowing the MCAP library.
"""

from __future__ import annotations

import json
import struct
from bisect import bisect_left
from operator import itemgetter

import lz4.frame
import orjson
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader

LogError = McapError


def stamp_s(payload: dict) -> float:
    """Seconds of a JSON record's ``timestamp`` (a foxglove Timestamp of vehicle time: sec, nsec)."""
    stamp = payload["timestamp"]
    return stamp["sec"] + stamp["nsec"] * 1e-9


# every digit as "0", so that a run of 19 digits (an integer that may not fit 64 bits: orjson makes it a float) is
# one substring search (a regular expression costs twice orjson's decoding)
_DIGITS_AS_ZERO = bytes(0x30 if 0x30 <= i <= 0x39 else i for i in range(256))
_LONG_RUN = b"0" * 19


def decode_json(data: bytes):
    """A JSON record as the stdlib decodes it. orjson first: 2.3 against 5.7 us an IMU record, the check below
    included, and records are most of what reading a log costs. The stdlib takes what orjson refuses (NaN and
    Infinity tokens, lone surrogates: logs of other writers) and a record with a run of 19 digits (orjson turns an
    integer beyond 64 bits into a float; the writer's floats have at most 17), and raises for what is no JSON."""
    if _LONG_RUN not in data.translate(_DIGITS_AS_ZERO):
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
    return json.loads(data)


def read_messages(path: str, topics: tuple[str, ...] | None = None):
    """(topic, log_time_ns, payload) for every message in log-time order; JSON decoded, raw bytes left as bytes."""
    for channel, log_time, data in iter_records(path, topics):
        if channel.message_encoding == "json":
            yield channel.topic, log_time, decode_json(data)
        else:
            yield channel.topic, log_time, data


def iter_records(path: str, topics: tuple[str, ...] | None = None):
    """(channel, log_time_ns, data bytes) for every message of ``topics`` (None: all), in the mcap library's
    log-time order: by log time, then by the chunk's place in the file and the record's in its chunk.

    A log with a summary is read through its chunk index here (``_indexed_records``): the library's ordered
    iteration compares every pair of messages in Python and parses each record field by field, which made
    reading a log a quarter of a replay's time. A log without one (cut short) goes through the library."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = _summary(reader)
        if summary is None or not summary.chunk_indexes:
            for _schema, channel, message in reader.iter_messages(topics=list(topics) if topics else None):
                yield channel, message.log_time, message.data
            return
        yield from _indexed_records(fh, summary, topics)


def _summary(reader):
    try:
        return reader.get_summary()
    except (McapError, struct.error):
        return None


_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, record length, message start and end time, uncompressed size, crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_MESSAGE = 0x05
_ORDER = itemgetter(0, 1, 2)  # log time, chunk offset, record offset in the chunk


def _indexed_records(fh, summary, topics):
    """The messages of the chunks that hold a wanted channel, merged in log-time order: a chunk's messages wait
    until no chunk still to be read can hold an earlier one (the next chunk's start time)."""
    wanted = {cid: ch for cid, ch in summary.channels.items() if not topics or ch.topic in topics}  # () as None
    chunks = sorted((ci for ci in summary.chunk_indexes
                     if not ci.message_index_offsets or not wanted.keys().isdisjoint(ci.message_index_offsets)),
                    key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
    pending: list[tuple] = []
    for i, index in enumerate(chunks):
        try:
            pending.extend(_chunk_messages(fh, index, wanted))
        except (struct.error, ValueError, RuntimeError, zstandard.ZstdError) as exc:  # lz4's is a RuntimeError
            raise McapError(f"the chunk at byte {index.chunk_start_offset} cannot be read: {exc}") from exc
        pending.sort(key=_ORDER)  # timsort: the chunk's own messages are nearly in order already
        if i + 1 < len(chunks):
            horizon = chunks[i + 1].message_start_time
            ready = bisect_left(pending, horizon, key=itemgetter(0))
        else:
            ready = len(pending)
        for log_time, _, _, channel, data in pending[:ready]:
            yield channel, log_time, data
        del pending[:ready]


def _chunk_messages(fh, index, wanted) -> list[tuple]:
    """(log time, chunk offset, record offset, channel, data) of the chunk's messages on ``wanted`` channels."""
    fh.seek(index.chunk_start_offset)
    raw = fh.read(index.chunk_length)
    _, _, _, _, uncompressed_size, _ = _CHUNK_HEAD.unpack_from(raw, 0)
    pos = _CHUNK_HEAD.size
    (n,) = _U32.unpack_from(raw, pos)
    compression = raw[pos + 4:pos + 4 + n].decode()
    pos += 4 + n
    (size,) = _U64.unpack_from(raw, pos)
    body = raw[pos + 8:pos + 8 + size]
    if compression == "zstd":
        data = zstandard.decompress(body, uncompressed_size)
    elif compression == "lz4":
        data = lz4.frame.decompress(body)
    elif compression == "":
        data = body
    else:
        raise McapError(f"chunk at {index.chunk_start_offset}: unknown compression {compression!r}")
    out = []
    offset = index.chunk_start_offset
    pos, end = 0, len(data)
    head, message_head = _RECORD_HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    while pos + 9 <= end:
        opcode, length = head(data, pos)
        start = pos + 9
        pos = start + length
        if opcode == _OP_MESSAGE:
            cid, _, log_time, _ = message_head(data, start)
            channel = wanted.get(cid)
            if channel is not None:
                out.append((log_time, offset, start, channel, data[start + 22:pos]))
    return out


def read_metadata(path: str) -> dict[str, dict[str, str]]:
    """The metadata records of a log, by name."""
    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def summary_message_count(path: str, topic: str) -> int:
    """The messages on ``topic`` by the summary's statistics (0 if there is none: a log cut short, or not a
    log; the readers say what is wrong)."""
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except (McapError, struct.error, OSError):
        return 0
    if summary is None or summary.statistics is None:
        return 0
    ids = [cid for cid, ch in summary.channels.items() if ch.topic == topic]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)
