"""One topic's messages out of an MCAP file, fast: what ``companion replay`` reads (the raw frames).

The mcap library's reader parses every record of every chunk into objects, whatever topic was asked for;
a service log holds about three records for each raw frame. This walks the file as the MCAP format
lays it out (https://mcap.dev/spec): records of ``opcode: u8, length: u64, content``; a Channel (0x04)
names a topic; a Chunk (0x06) holds records, compressed; a Message (0x05) is ``channel_id: u16,
sequence: u32, log_time: u64, publish_time: u64, data``. Records of other channels are stepped over by
their length. Messages come in file order, as the service wrote them.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator

from mcap.exceptions import McapError

MAGIC = b"\x89MCAP0\r\n"
_RECORD = struct.Struct("<BQ")
_CHANNEL = struct.Struct("<HHI")  # id, schema id, topic length
_MESSAGE = struct.Struct("<HIQ")  # channel id, sequence, log time
_CHUNK = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U64 = struct.Struct("<Q")
OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_DATA_END = 0x04, 0x05, 0x06, 0x0F
MESSAGE_HEADER_BYTES = 22


class TruncatedLog(McapError):
    """The file ends inside a record: its writer never finished it (``companion log recover``)."""


def _decompressor(name: str):
    if name == "":
        return lambda data, size: data
    if name == "zstd":
        import zstandard

        d = zstandard.ZstdDecompressor()
        return lambda data, size: d.decompress(data, max_output_size=size)
    if name == "lz4":
        import lz4.frame

        return lambda data, size: lz4.frame.decompress(data)
    raise McapError(f"unsupported chunk compression {name!r}")


def topic_messages(path: str, topic: str) -> Iterator[tuple[int, bytes]]:
    """(log_time_ns, data) of every message on ``topic``, in file order."""
    with open(path, "rb") as fh:
        buf = fh.read()
    if buf[:8] != MAGIC:
        raise McapError(f"{path}: not an MCAP file (no magic bytes)")
    wanted: set[int] = set()
    decompressors: dict[str, object] = {}
    name = topic.encode()

    def records(b: bytes, pos: int, end: int, where: str) -> Iterator[tuple[int, bytes]]:
        while pos < end:
            if pos + 9 > end:
                raise TruncatedLog(f"{path}: ends inside a record header at byte {pos} ({where})")
            op, length = _RECORD.unpack_from(b, pos)
            pos += 9
            if pos + length > end:
                raise TruncatedLog(f"{path}: a record of {length} bytes runs past the end at byte {pos} ({where})")
            if op == OP_MESSAGE:
                cid, _, log_time = _MESSAGE.unpack_from(b, pos)
                if cid in wanted:
                    yield log_time, b[pos + MESSAGE_HEADER_BYTES : pos + length]
            elif op == OP_CHANNEL:
                cid, _, n = _CHANNEL.unpack_from(b, pos)
                if b[pos + 8 : pos + 8 + n] == name:
                    wanted.add(cid)
            elif op == OP_CHUNK:
                _, _, size, _, n = _CHUNK.unpack_from(b, pos)
                compression = b[pos + 32 : pos + 32 + n].decode()
                at = pos + 32 + n
                (data_len,) = _U64.unpack_from(b, at)
                data = b[at + 8 : at + 8 + data_len]
                if compression not in decompressors:
                    decompressors[compression] = _decompressor(compression)
                inner = decompressors[compression](data, size)
                yield from records(inner, 0, len(inner), f"in the chunk at byte {pos - 9}")
            elif op == OP_DATA_END:
                return  # the summary follows: no messages in it
            pos += length

    yield from records(buf, len(MAGIC), len(buf), "top level")
