"""``companion replay``: a flight log's raw MAVLink frames through the live service's own code.

The frames of ``/mavlink/in`` are fed, in the order they arrived, to the same ingestion, reorder
window and estimator that ``companion run`` uses. The estimator runs on the vehicle clock, so
replaying a log with the config it was flown with reproduces the live estimates exactly (the same
floats). The new log has the same channels as a live log, with the original log times. A live run
sends WIND_COV on a wall-clock timer; a replay sends it at the configured rate of vehicle time.
"""

from __future__ import annotations

import sys
import time

from mcap.reader import make_reader

from companion.config import ServiceConfig
from companion.service import WindService


def replay(log_path: str, out_path: str, config: ServiceConfig, config_text: str = "", progress=True) -> dict:
    with open(log_path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        total = 0
        if summary is not None and summary.statistics is not None:
            ids = [cid for cid, ch in summary.channels.items() if ch.topic == "/mavlink/in"]
            total = sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)
        clock = [0]
        service = WindService(config, config_text=config_text, log_file=out_path, clock_ns=lambda: clock[0])
        period = 1.0 / config.output.wind_cov_rate_hz
        next_out = None
        n = 0
        t0 = time.monotonic()
        last_print = t0
        for _, _, message in reader.iter_messages(topics=["/mavlink/in"], log_time_order=False):
            clock[0] = message.log_time
            service.on_bytes(message.data)
            n += 1
            est = service.estimator
            if est is not None:
                if next_out is None:
                    next_out = est.t_s
                while est.t_s >= next_out:
                    service.send(service.wind_cov_message())
                    next_out += period
            if progress and time.monotonic() - last_print > 0.5:
                last_print = time.monotonic()
                frac = n / max(total, 1)
                bar = "#" * int(30 * min(frac, 1.0))
                print(f"\rreplay [{bar:30s}] {n} frames", end="", file=sys.stderr, flush=True)
    service.log.close()
    elapsed = time.monotonic() - t0
    if progress:
        print(f"\rreplay: {n} frames in {elapsed:.1f} s", file=sys.stderr)
    return {"frames": n, "elapsed_s": elapsed, "out": out_path, "rejections": dict(service.ingest.rejections)}
