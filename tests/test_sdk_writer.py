"""Issue 26: the log written by Foxglove SDK's MCAP writer (``[logging] writer = "foxglove-sdk"``) keeps the
service's layout: every record with its log time and bytes, the channels' schemas, the raw MAVLink frames,
the metadata, the profile, rotation, and a file cut short (SIGKILL) recovered up to its last flush."""

import time

import pytest
from mcap.reader import make_reader

from companion.logs.channels import CHANNELS
from companion.logs.logbook import Logbook
from companion.logs.reader import read_messages, read_metadata
from companion.logs.recovery import recover
from companion.logs.writer import encode_json


def records(n: int, t0: int = 0):
    for k in range(n):
        yield "/wind", t0 + k * 5_000_000, {"timestamp": {"sec": k // 200, "nsec": (k % 200) * 5_000_000},
                                            "wind_ned_mps": [1.0, 2.0, float("nan")], "valid": True}
        yield "/mavlink/in", t0 + k * 5_000_000 + 1, bytes([0xFD, 9, 0, 0, k % 256]) + b"\x01" * 20


def test_the_sdk_writer_keeps_the_logs_layout(tmp_path):
    book = Logbook(tmp_path, CHANNELS, {"software": {"name": "companion-wind"}}, file_path=tmp_path / "sdk.mcap",
                   synchronous=True, writer="foxglove-sdk")
    written = list(records(500))
    for topic, t, payload in written:
        book.put(topic, t, payload)
    book.close()
    path = str(tmp_path / "sdk.mcap")
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        got = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
        assert reader.get_header().profile == "companion-wind"
    assert got == [(t, lt, p if isinstance(p, bytes) else encode_json(p)) for t, lt, p in written]
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert by_topic["/mavlink/in"].message_encoding == "mavlink2"
    assert summary.schemas[by_topic["/wind"].schema_id].name == "companion.Wind"
    assert summary.schemas[by_topic["/mavlink/in"].schema_id].name == "mavlink2.frame"
    assert read_metadata(path)["software"] == {"name": "companion-wind"}
    assert [p["wind_ned_mps"] for _, _, p in read_messages(path, ("/wind",))][0] == [1.0, 2.0, None]


def test_the_sdk_writer_rotates_and_a_file_cut_short_is_recovered(tmp_path):
    book = Logbook(tmp_path, CHANNELS, {"software": {"name": "companion-wind"}}, rotate_s=0.5,
                   flush_interval_s=0.2, writer="foxglove-sdk")
    for k, (topic, t, payload) in enumerate(records(400)):
        book.put(topic, t, payload)
        if k % 100 == 0:
            time.sleep(0.3)
    time.sleep(0.5)
    book.close()
    assert len(book.files) >= 2 and book.dropped == 0
    total = sum(1 for path in book.files for _ in read_messages(str(path), ("/wind", "/mavlink/in")))
    assert total == 800
    # the last file cut in the middle, as a SIGKILL leaves it: what was flushed before the cut is recovered
    biggest = max(book.files, key=lambda p: p.stat().st_size)
    data = biggest.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = recover(str(cut), str(tmp_path / "recovered.mcap"))
    assert res["messages"] > 0 and res["channels"] >= 2
    assert sum(1 for _ in read_messages(str(tmp_path / "recovered.mcap"))) == res["messages"]


def test_recover_takes_a_file_cut_anywhere_from_either_writer(tmp_path):
    """A cut inside a record's length field ended `companion log recover` in a struct.error traceback: any cut
    is the torn end of the file, said, with what came before it kept."""
    for writer in ("mcap", "foxglove-sdk"):
        book = Logbook(tmp_path, CHANNELS, {}, file_path=tmp_path / f"{writer}.mcap", synchronous=True,
                       writer=writer)
        for topic, t, payload in records(300):
            book.put(topic, t, payload)
        book.close()
        data = (tmp_path / f"{writer}.mcap").read_bytes()
        for cut in range(9, len(data), max(len(data) // 97, 1)):
            (tmp_path / "cut.mcap").write_bytes(data[:cut])
            res = recover(str(tmp_path / "cut.mcap"), str(tmp_path / "recovered.mcap"))
            assert res["messages"] == sum(1 for _ in read_messages(str(tmp_path / "recovered.mcap")))


def test_the_sdk_writer_without_the_sdk_is_a_config_error_that_says_what_to_install(monkeypatch):
    import importlib.util

    from companion.config_tables import ConfigError
    from companion.service.config import config_from_table

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "foxglove" else real(name, *a))
    with pytest.raises(ConfigError, match=r"pip install 'companion-wind\[foxglove-sdk\]'"):
        config_from_table({"logging": {"writer": "foxglove-sdk"}})
    assert config_from_table({"logging": {"writer": "mcap"}}).logging.writer == "mcap"
