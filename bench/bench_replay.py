"""How fast ``companion replay`` re-runs a flight log: vehicle seconds replayed per wall-clock second.

A 15 s case-3 flight is flown with ``companion demo`` (sitl-stub and the service on loopback) to get a
real service log, then replayed ``--repeats`` times into a scratch file. The speed of each replay is the
log's vehicle-time span (first to last IMU sample) over the replay's wall time, start-up excluded. The
target of issue 7 is at least 20 x realtime.

    python bench/bench_replay.py [--log LOG.mcap] [--repeats 5] [--smooth]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.analysis.replay import replay
from companion.logs.reader import read_messages, stamp_s
from companion.service.config import ServiceConfig


def vehicle_span_s(log: str) -> float:
    t = [stamp_s(p) for _, _, p in read_messages(log, ("/imu",))]
    return t[-1] - t[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", help="replay this log instead of flying a new one")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--smooth", action="store_true")
    args = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="bench-replay-"))
    log = args.log
    if log is None:
        subprocess.run([sys.executable, "-m", "companion", "demo", "--scenario", "case3", "--speed", "2", "--out",
                        str(work / "demo")], check=True, capture_output=True, env={**os.environ, "MAVLINK20": "1"})
        log = str(sorted((work / "demo" / "logs").glob("*.mcap"))[0])
    span = vehicle_span_s(log)
    speeds, walls = [], []
    for i in range(args.repeats):
        t0 = time.perf_counter()
        res = replay(log, str(work / f"replayed-{i}.mcap"), ServiceConfig(), progress=False, smooth=args.smooth)
        wall = time.perf_counter() - t0
        walls.append(wall)
        speeds.append(span / wall)
    cmd = "python bench/bench_replay.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"replay of {log}: {res['frames']} frames, {span:.2f} s of vehicle time"
          + (", with smoothing" if args.smooth else ""))
    print(f"  wall time per replay: median {np.median(walls):.2f} s, best {min(walls):.2f} s")
    print(f"  speed: median {np.median(speeds):.1f} x realtime, best {max(speeds):.1f} x "
          "(targets: issue 7 at least 20 x, issue 16 at least 100 x)")
    print(f"  {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"Command: {cmd.strip()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
