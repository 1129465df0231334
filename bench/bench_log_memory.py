"""What an open log file costs in memory as its chunks accumulate: the packed chunk index against the
mcap library's own list of ChunkIndex objects.

The service closes a chunk every second and keeps every chunk's index entry until the file is
finished. This writes ``--chunks`` one-second chunks of the service's record mix at 4x realtime
(about 1244 raw MAVLink frames and 830 JSON records, on 13 channels) through ``JsonMcapWriter``, once
with the packed index and once with the library's list, each in a fresh process, and reads the
process's resident memory (VmRSS) after the first 100 chunks and at the end.

    python bench/bench_log_memory.py [--chunks 3600]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from soak import rss_kb  # noqa: E402  (bench/ is a folder of scripts)


def rss_mb() -> float:
    return rss_kb(os.getpid()) / 1024.0


def write_chunks(path: str, chunks: int, packed: bool) -> dict:
    from companion.logs import writer as mcap_json
    from companion.logs.writer import JsonMcapWriter, vector_schema

    if not packed:
        mcap_json.PackedChunkIndexes.install = classmethod(lambda cls, writer: None)
    w = JsonMcapWriter(path, profile="companion-wind")
    topics = [f"/topic{i}" for i in range(12)]
    for topic in topics:
        w.add_channel(topic, "Vec", vector_schema("Vec", {"x": "number", "v": "array"}))
    w.add_raw_channel("/mavlink/in", "mavlink2", "mavlink.v2")
    rnd = random.Random(1)
    t_ns = 0
    first = 0.0
    for chunk in range(chunks):
        for k in range(1244):
            t_ns += 800_000
            w.write_bytes("/mavlink/in", t_ns, rnd.randbytes(52))
            if k % 3 == 0:
                for j in range(2):
                    w.write(topics[(k + j) % 12], t_ns, {"x": rnd.random(), "v": [rnd.random() for _ in range(6)]})
        w.flush()
        if chunk == 99:
            first = rss_mb()
    end = rss_mb()
    w.close()
    return {"rss_after_100_mb": first, "rss_end_mb": end, "rss_per_chunk_b": (end - first) * 2**20 / (chunks - 100)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=3600)
    ap.add_argument("--child", choices=("packed", "stock"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.chunks <= 100:
        ap.error("--chunks must be over 100 (the first 100 are the warm-up)")
    if args.child:
        with tempfile.TemporaryDirectory() as d:
            print(json.dumps(write_chunks(os.path.join(d, "log.mcap"), args.chunks, args.child == "packed")))
        return 0
    env = {**os.environ, "PYTHONPATH": ROOT}
    print(f"command: python bench/bench_log_memory.py --chunks {args.chunks}")
    print(f"machine: {platform.machine()}, Python {platform.python_version()}")
    for kind in ("stock", "packed"):
        out = subprocess.run([sys.executable, __file__, "--chunks", str(args.chunks), "--child", kind], env=env,
                             capture_output=True, text=True, check=True).stdout
        r = json.loads(out)
        print(f"{kind:>6}: RSS {r['rss_after_100_mb']:.1f} MB after 100 chunks, {r['rss_end_mb']:.1f} MB after "
              f"{args.chunks}: {r['rss_per_chunk_b']:.0f} B a chunk; an hour-long file at one chunk a second: "
              f"{r['rss_per_chunk_b'] * 3600 / 2**20:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
