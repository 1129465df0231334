"""The log reader's own pass over the chunk index (companion.logs.reader.iter_records) gives what the mcap
library's ordered iteration gives, record for record, in the same order: chunks whose times overlap, equal
log times across chunks, every compression, a topic filter, both of the project's writers, and a file cut
short (no summary: the library reads it)."""

from __future__ import annotations

import json
import random

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from companion.logs.reader import LogError, decode_json, iter_records, read_messages
from companion.logs.sdk_writer import SdkMcapWriter
from companion.logs.writer import JsonMcapWriter, vector_schema


def library_records(path, topics=None):
    """(channel, log time, data) as the mcap library reads them, in its log-time order."""
    with open(path, "rb") as fh:
        for _, c, m in make_reader(fh).iter_messages(topics=list(topics) if topics else None):
            yield c, m.log_time, bytes(m.data)


def as_rows(records):
    return ((c.topic, t, bytes(d)) for c, t, d in records)


def library_order(path, topics=None):
    return list(as_rows(library_records(path, topics)))


def ours(path, topics=None):
    return list(as_rows(iter_records(str(path), topics)))


def write_shuffled(path, compression, seed=0):
    """Small chunks whose time ranges overlap (records out of log-time order by up to 0.3 s, many of them at
    the same log time as a record in another chunk), three channels and a schemaless one."""
    rng = random.Random(seed)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=2048, compression=compression)
        w.start(profile="test")
        sid = w.register_schema("Vec", "jsonschema", b"{}")
        channels = [w.register_channel(f"/t{i}", "json", sid) for i in range(3)]
        channels.append(w.register_channel("/raw", "mavlink.v2", 0))
        for k in range(3000):
            t = 1_000_000_000 + k * 5_000_000 + rng.choice([0, 0, -300_000_000, 7_000_000, -5_000_000])
            t -= t % 10_000_000 if rng.random() < 0.3 else 0  # equal times across records and chunks
            cid = rng.choice(channels)
            w.add_message(cid, log_time=t, data=b'{"k": %d}' % k, publish_time=t, sequence=k)
        w.finish()


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_overlapping_chunks_come_out_in_the_librarys_order(tmp_path, compression):
    path = tmp_path / "shuffled.mcap"
    write_shuffled(path, compression)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    starts = [(ci.message_start_time, ci.message_end_time) for ci in summary.chunk_indexes]
    assert len(starts) > 20 and any(a[1] > b[0] for a, b in zip(starts, starts[1:], strict=False))  # overlapping
    for topics in (None, (), ("/t1",), ("/t0", "/raw"), ("/absent",)):  # () as None, as the library takes it
        expected = library_order(path, topics)
        assert ours(path, topics) == expected, topics
    assert len(library_order(path)) == 3000


def test_both_writers_logs_and_a_log_cut_short(tmp_path):
    for cls, name in ((JsonMcapWriter, "ours.mcap"), (SdkMcapWriter, "sdk.mcap")):
        w = cls(tmp_path / name, profile="companion-wind")
        w.add_channel("/wind", "Vec", vector_schema("Vec", {"x": "number"}))
        w.add_raw_channel("/mavlink/in", "mavlink2", "mavlink.v2")
        for k in range(2000):
            t = 1_700_000_000_000_000_000 + k * 5_000_000
            w.write("/wind", t - (k % 7) * 5_000_000, {"x": k * 0.25})  # the estimate behind the frames
            w.write_bytes("/mavlink/in", t, bytes([0xFD, k % 256]))
            if k % 200 == 199:
                w.flush()
        w.close()
        path = tmp_path / name
        assert ours(path) == library_order(path) and len(ours(path)) == 4000, name
        decoded = [(c.topic, t, json.loads(d) if c.message_encoding == "json" else d)
                   for c, t, d in library_records(path)]
        assert list(read_messages(str(path))) == decoded, name
    cut = tmp_path / "cut.mcap"
    data = (tmp_path / "ours.mcap").read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # no summary: the library reads it
    # the library reads it as it did before (here: it refuses the torn end)
    assert until_error(as_rows(iter_records(str(cut)))) == until_error(as_rows(library_records(cut)))


def until_error(items):
    """What a reading gives up to its error, and the error's type."""
    got = []
    try:
        for item in items:
            got.append(item)
    except Exception as exc:  # noqa: BLE001 - compared, whatever it is
        return got, type(exc)
    return got, None


def test_a_damaged_chunk_is_a_log_error_naming_its_place(tmp_path):
    path = tmp_path / "damaged.mcap"
    write_shuffled(path, CompressionType.ZSTD)
    with open(path, "rb") as fh:
        index = make_reader(fh).get_summary().chunk_indexes[3]
    data = bytearray(path.read_bytes())
    body = index.chunk_start_offset + index.chunk_length - 40  # inside the compressed records
    data[body:body + 8] = b"\xff" * 8
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match=f"chunk at byte {index.chunk_start_offset}"):
        ours(path)


def test_records_decode_as_the_stdlib_decodes_them():
    """orjson where it takes the record, the stdlib where it does not: the same values either way, floats to the
    bit, and the stdlib's error for what is no JSON."""
    rng = random.Random(7)
    floats = [rng.uniform(-1e3, 1e3) for _ in range(200)] + [1e-320, 5e-324, 1.7976931348623157e308, -0.0,
                                                               0.1 + 0.2, 2.0**53 + 1.0]
    texts = [json.dumps({"v": floats, "timestamp": {"sec": 12, "nsec": 500000000}}).encode(),
             b'{"x": NaN, "y": [Infinity, -Infinity]}',  # the stdlib writer's non-finite floats
             b'{"big": 123456789012345678901234567890}',  # integers beyond 64 bits, and at their edges
             b'[-9223372036854775809, -9223372036854775808, 18446744073709551615, 18446744073709551616]',
             b'{"s": "\\ud800"}', b'{"a": 1, "a": 2}',
             b'[1e400, -1e400]', b'{"t": "caf\xc3\xa9"}']
    for text in texts:
        ours_, std = decode_json(text), json.loads(text)
        assert json.dumps(ours_) == json.dumps(std) and repr(ours_) == repr(std), text
    assert [v.hex() for v in decode_json(texts[0])["v"]] == [v.hex() for v in floats]
    for bad in (b"", b"{", b'{"x": 1,}', b"\xff\xfe"):
        with pytest.raises(json.JSONDecodeError):
            decode_json(bad)
