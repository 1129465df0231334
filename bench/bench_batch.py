"""Benchmark: `companion batch`'s flights per minute with 1 and 2 workers, and the engine's overhead against
the same flights run one after the other in a plain loop (issue 17: at most 10% on 20 flights).

The flights are SITL service logs: the recorded demo of tests/data/replay-case3.mcap cut to 20 different
lengths (each a flight of its own, 7 to 12 s of flight), each imported, replayed, reviewed and summarised.
The plain loop calls the same per-flight function (companion.fleet.flight.run_flight) in this process;
the batch runs start their LocalCluster inside the time measured (the whole of `run_batch`), into a fresh
output directory each, so nothing is skipped.

With ``--logs DIR`` the flights are the logs under DIR instead (the real flights of
../shared/data/real-flights/, with ``--config``: a minute or more of flight each).

    python bench/bench_batch.py [--flights 20] [--no-review] [--logs DIR --config FILE]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.fleet.engine import run_batch  # noqa: E402
from companion.fleet.flight import BatchSettings, flight_key, run_flight  # noqa: E402
from companion.logs.scan import topic_messages  # noqa: E402
from companion.logs.writer import JsonMcapWriter  # noqa: E402

FIXTURE = ROOT / "tests" / "data" / "replay-case3.mcap"


def make_flights(directory: Path, n: int) -> list[Path]:
    frames = list(topic_messages(str(FIXTURE), "/mavlink/in"))
    span_ns = frames[-1][0] - frames[0][0]
    paths = []
    for i in range(n):
        keep = span_ns * (0.6 + 0.4 * i / max(n - 1, 1))
        path = directory / f"flight-{i:02d}.mcap"
        w = JsonMcapWriter(path, profile="companion-wind")
        w.add_raw_channel("/mavlink/in", "mavlink2", "mavlink.v2")
        for log_ns, data in frames:
            if log_ns - frames[0][0] > keep:
                break
            w.write_bytes("/mavlink/in", log_ns, data)
        w.close()
        paths.append(path)
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--no-review", action="store_true")
    ap.add_argument("--logs", metavar="DIR", help="the flights under DIR instead of SITL ones")
    ap.add_argument("--config", metavar="FILE", help="the config to replay them with")
    args = ap.parse_args(argv)
    settings = BatchSettings(config_text=Path(args.config).read_text() if args.config else "",
                             review=not args.no_review)
    work = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    if args.logs:
        from companion.fleet.engine import find_flights

        source = Path(args.logs)
        flights = find_flights([args.logs])
    else:
        source = work / "in"
        source.mkdir()
        flights = make_flights(source, args.flights)
    t0 = time.perf_counter()
    for path in flights:
        own = settings.for_vehicle(path.parent.name)
        run_flight(str(path), str(work / "loop" / "flights" / flight_key(path, own)), own)
    loop_s = time.perf_counter() - t0
    runs = {}
    for workers in (1, 2):
        res = run_batch([str(source)], str(work / f"batch-{workers}"), settings, workers=workers)
        assert len(res.rows) == len(flights) and not res.failed, res.failed
        runs[workers] = res.seconds
    n = len(flights)
    cmd = " ".join(["python bench/bench_batch.py"] + (argv if argv is not None else sys.argv[1:]))
    print(f"command: {cmd}")
    kind = f"flights of {args.logs}" if args.logs else "SITL flights"
    print(f"{n} {kind} (import, replay, {'summary' if args.no_review else 'review'}); {platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"  plain loop in one process: {loop_s:.1f} s, {60 * n / loop_s:.1f} flights per minute")
    for workers, s in runs.items():
        print(f"  companion batch, {workers} worker(s), cluster start included: {s:.1f} s, "
              f"{60 * n / s:.1f} flights per minute")
    print(f"  the engine's overhead with 1 worker against the loop: {100 * (runs[1] / loop_s - 1):+.1f}% "
          "(target at most 10%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
