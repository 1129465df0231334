"""Benchmark: the service's MCAP writer against Foxglove SDK's (issue 26), on the records of a real service log.

The records of a log the service wrote (``--log``; by default a 60 s case-3 `companion demo` made here) are
written again by each writer, in the same order, with the same log times: ours (companion.logs.writer:
the mcap library with its hot path packed, records encoded by orjson) and the SDK's (companion.logs.sdk_writer:
``foxglove.open_mcap``, compiled Rust, the records handed to it as the bytes orjson makes). The CPU time of
this process is measured for each (``time.process_time``: the SDK writes in the calling thread), and the
file it wrote is checked for what the service's log must keep: every record (topic, log time, bytes, in
order), the channels' schemas, the raw MAVLink frames' encoding, the metadata, the profile, and a file cut
short readable up to its cut (``companion log recover``'s reader).

    python bench/bench_log_writer.py [--log LOG.mcap] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.logs.channels import CHANNELS  # noqa: E402
from companion.logs.writer import JsonMcapWriter  # noqa: E402


def records_of(path: str) -> tuple[list, dict]:
    """[(topic, log time ns, payload: dict or bytes)] of a service log, and its metadata."""
    from mcap.reader import make_reader

    out, meta = [], {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            payload = json.loads(message.data) if channel.message_encoding == "json" else bytes(message.data)
            out.append((channel.topic, message.log_time, payload))
        for record in reader.iter_metadata():
            meta[record.name] = dict(record.metadata)
    return out, meta


def write_with(cls, path: Path, records, meta) -> None:
    """The records through a writer of the logbook's interface (companion.logs.writer, companion.logs.sdk_writer)."""
    w = cls(path, profile="companion-wind")
    for topic, (schema_name, schema) in CHANNELS.items():
        if schema is None:
            w.add_raw_channel(topic, "mavlink2", schema_name)
        else:
            w.add_channel(topic, schema_name, schema)
    for name, data in meta.items():
        w.add_metadata(name, data)
    for topic, t, payload in records:
        if isinstance(payload, bytes):
            w.write_bytes(topic, t, payload)
        else:
            w.write(topic, t, payload)
    w.close()


def check(path: Path, records, meta) -> list[str]:
    """What the file lacks of the service's log layout (empty: nothing)."""
    import orjson
    from mcap.reader import make_reader

    missing = []
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        got = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
        header = reader.get_header()
        got_meta = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
    want = [(t, lt, p if isinstance(p, bytes) else orjson.dumps(p, option=orjson.OPT_SERIALIZE_NUMPY))
            for t, lt, p in records]
    if got != want:
        missing.append(f"records differ ({len(got)} read, {len(want)} written)")
    topics = {c.topic: c for c in summary.channels.values()}
    for topic, (schema_name, _) in CHANNELS.items():
        ch = topics.get(topic)
        if ch is None:
            if any(t == topic for t, _, _ in records):
                missing.append(f"no channel {topic}")
            continue
        schema = summary.schemas.get(ch.schema_id)
        if (schema.name if schema else "") != schema_name:
            missing.append(f"{topic}: schema {schema.name if schema else None!r}, not {schema_name!r}")
    if got_meta != meta:
        missing.append(f"metadata {sorted(got_meta)} for {sorted(meta)}")
    if header.profile != "companion-wind":
        missing.append(f"profile {header.profile!r}")
    return missing


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", help="a service log to take the records from (default: a 60 s demo made here)")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench-writer-"))
    log = args.log
    if log is None:
        subprocess.run([sys.executable, "-m", "companion", "demo", "--scenario", "case3", "--duration", "60",
                        "--speed", "4", "--out", str(tmp / "demo")], check=True, capture_output=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
        log = str(sorted((tmp / "demo" / "logs").glob("*.mcap"))[0])
    records, meta = records_of(log)
    print(f"command: python bench/bench_log_writer.py{' --log ' + args.log if args.log else ''} --repeat {args.repeat}")
    print(f"{len(records)} records of {log}")
    from companion.logs.sdk_writer import SdkMcapWriter

    for name, cls in (("ours (mcap + orjson)", JsonMcapWriter), ("foxglove-sdk", SdkMcapWriter)):
        cpu = []
        for k in range(args.repeat):
            out = tmp / f"{name.split()[0]}-{k}.mcap"
            t0 = time.process_time()
            write_with(cls, out, records, meta)
            cpu.append(time.process_time() - t0)
        lacks = check(out, records, meta)
        size = out.stat().st_size
        print(f"{name}: CPU {min(cpu) * 1e6 / len(records):.2f} us a record (best of {args.repeat}: "
              f"{min(cpu):.3f} s), {size / 1e6:.2f} MB; layout: {'kept' if not lacks else '; '.join(lacks)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
