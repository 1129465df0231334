"""The JSON MCAP writer: packed chunk indexes change nothing in the file, and NaN is written as null."""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader

from companion.logs import writer as mcap_json
from companion.logs.writer import JsonMcapWriter, PackedChunkIndexes, vector_schema


def _write_flight(path, chunks: int = 40) -> JsonMcapWriter:
    w = JsonMcapWriter(path, profile="companion-wind")
    topics = [f"/topic{i}" for i in range(13)]
    for topic in topics:
        w.add_channel(topic, "Vec", vector_schema("Vec", {"x": "number", "v": "array"}))
    w.add_raw_channel("/mavlink/raw", "mavlink2", "mavlink.v2")
    w.add_metadata("config", {"rate_hz": 200})
    t_ns = 1_700_000_000_000_000_000
    for chunk in range(chunks):
        for k in range(25):
            t_ns += 5_000_000
            for i, topic in enumerate(topics[: 1 + (chunk + k) % len(topics)]):
                w.write(topic, t_ns, {"x": chunk * 0.5 + i, "v": [k, -k]})
            w.write_bytes("/mavlink/raw", t_ns, bytes([0xFD, chunk % 256, k]))
        w._writer.flush()  # a chunk per "second", as the service does
    w.close()
    return w


def test_packed_chunk_indexes_write_the_same_file_as_the_mcap_writer(tmp_path, monkeypatch):
    packed = _write_flight(tmp_path / "packed.mcap")
    assert isinstance(packed.chunk_indexes, PackedChunkIndexes) and len(packed.chunk_indexes) == 40
    monkeypatch.setattr(mcap_json.PackedChunkIndexes, "install", classmethod(lambda cls, writer: None))
    _write_flight(tmp_path / "stock.mcap")
    assert (tmp_path / "packed.mcap").read_bytes() == (tmp_path / "stock.mcap").read_bytes()

    with open(tmp_path / "packed.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) == 40 and summary.statistics.chunk_count == 40
        n = sum(1 for _ in reader.iter_messages())
    assert n == summary.statistics.message_count > 0


def test_the_fast_message_path_writes_the_same_file_as_the_mcap_writer(tmp_path, monkeypatch):
    """Messages out of time order too (a log time before the first, one after a later), small chunks
    (one closes mid-second), every channel: the same bytes as through the library's add_message."""
    def flight(path):
        w = JsonMcapWriter(path, profile="companion-wind", chunk_size=4096)
        for topic in ("/a", "/b"):
            w.add_channel(topic, "Vec", vector_schema("Vec", {"x": "number"}))
        w.add_raw_channel("/raw", "mavlink2", "mavlink.v2")
        for k in range(3000):
            t = 1_000_000_000 + k * 1_000_000 + (-500_000_000 if k % 97 == 5 else 0)
            w.write("/a" if k % 3 else "/b", t, {"x": k * 0.25})
            w.write_bytes("/raw", t + 7, bytes(range(k % 50)), publish_time_ns=t - 3)
            if k % 700 == 0:
                w._writer.flush()
        w.close()
        return w

    fast = flight(tmp_path / "fast.mcap")
    assert fast._add_message.__name__ == "add"  # the fast path was taken
    monkeypatch.setattr(mcap_json, "_fast_add_message", lambda writer: lambda c, t, d, p, s: writer.add_message(
        channel_id=c, log_time=t, data=d, publish_time=p, sequence=s))
    flight(tmp_path / "stock.mcap")
    assert (tmp_path / "fast.mcap").read_bytes() == (tmp_path / "stock.mcap").read_bytes()


def test_a_writer_not_as_expected_gets_the_librarys_add_message():
    class Other:
        def add_message(self, **kw):
            self.kw = kw
    other = Other()
    add = mcap_json._fast_add_message(other)
    add(3, 10, b"x", 9, 1)
    assert other.kw == {"channel_id": 3, "log_time": 10, "data": b"x", "publish_time": 9, "sequence": 1}


def test_packed_chunk_indexes_keep_a_few_hundred_bytes_per_chunk(tmp_path):
    w = _write_flight(tmp_path / "f.mcap", chunks=100)
    # each entry: the record header, 7 fixed fields, the compression name and 10 bytes per channel
    assert w.chunk_indexes.nbytes / len(w.chunk_indexes) <= 9 + 7 * 8 + 4 + 4 + 4 + 14 * 10


def test_a_writer_without_the_list_keeps_its_own_and_says_so(tmp_path, monkeypatch, capsys):
    class Other:
        pass
    monkeypatch.setattr(mcap_json, "_warned_unpacked", False)
    assert PackedChunkIndexes.install(Other()) is None
    assert PackedChunkIndexes.install(Other()) is None
    err = capsys.readouterr().err
    assert err.count("PackedChunkIndexes needs updating") == 1  # said once, not per file


def test_nan_and_infinity_are_written_as_null(tmp_path):
    with JsonMcapWriter(tmp_path / "n.mcap") as w:
        w.add_channel("/v", "Vec", vector_schema("Vec", {"x": "number", "v": "array"}))
        w.write("/v", 1, {"x": float("nan"), "v": [1.0, float("inf")]})
    with open(tmp_path / "n.mcap", "rb") as fh:
        (_, _, message), = make_reader(fh).iter_messages()
    assert json.loads(message.data) == {"x": None, "v": [1.0, None]}


def test_a_timestamp_whose_fraction_rounds_to_a_second_carries_it():
    """Vehicle time to the nearest nanosecond: 1.9999999996 s is 2 s 0 ns (it was written 1 s 0 ns, a second
    early, whenever a record's time fell within half a nanosecond below a whole second)."""
    from companion.logs.channels import timestamp

    assert timestamp(1.9999999996) == {"sec": 2, "nsec": 0}
    assert timestamp(1.9999999994) == {"sec": 1, "nsec": 999_999_999}
    assert timestamp(0.0) == {"sec": 0, "nsec": 0}
    assert timestamp(12.25) == {"sec": 12, "nsec": 250_000_000}
    rng = np.random.default_rng(2)
    for t in np.concatenate([rng.uniform(0.0, 1e5, 2000), np.arange(1, 2000) - rng.uniform(0.0, 5e-10, 1999)]):
        ts = timestamp(float(t))
        assert 0 <= ts["nsec"] < 1_000_000_000 and abs(ts["sec"] + ts["nsec"] * 1e-9 - t) <= 1e-9 + 1e-14 * t
