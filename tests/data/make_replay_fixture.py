"""Make the recorded flight of the replay regression test (tests/test_replay_regression.py).

    python tests/data/make_replay_fixture.py SERVICE_LOG.mcap

SERVICE_LOG is a log of `companion demo` (or `companion run`). Only its raw frames are kept
(``/mavlink/in``, at their log times: all that replay reads), so the file is small and the test replays
what the vehicle sent, not what the service of the day made of it. The digest in
``replay-case3.json`` is then written by ``tests/test_replay_regression.py --record`` (see its docstring).
"""

from __future__ import annotations

import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

OUT = Path(__file__).with_name("replay-case3.mcap")


def main(src: str) -> None:
    with open(src, "rb") as fin, OUT.open("wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="companion-wind", library="companion-wind test fixture")
        cid = writer.register_channel("/mavlink/in", "mavlink2.frame", 0)
        n = 0
        for _, _, msg in make_reader(fin).iter_messages(topics=["/mavlink/in"], log_time_order=False):
            writer.add_message(cid, msg.log_time, msg.data, msg.publish_time, n)
            n += 1
        writer.finish()
    print(f"{OUT}: {n} frames, {OUT.stat().st_size} bytes")


if __name__ == "__main__":
    main(sys.argv[1])
