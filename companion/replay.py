"""``companion replay``: a flight log's raw MAVLink frames through the live service's own code.

The frames of ``/mavlink/in`` (read by ``mcap_scan``) are fed, in the order they arrived, to the same ingestion, reorder
window and estimator that ``companion run`` uses. The estimator runs on the vehicle clock, so
replaying a log with the config it was flown with reproduces the live estimates exactly (the same
floats). The new log has the same channels as a live log, with the original log times. A live run
sends WIND_COV on a wall-clock timer; a replay sends it at the configured rate of vehicle time.

``smooth`` adds the fixed-interval smoothed wind (``ukf-smoothed``: RTS over the same filter) on
``/wind/smoothed``, each record at the log time of the realtime estimate of the same vehicle time. The
smoother keeps about 5.5 kB per IMU step (15 s: 16 MB; an hour: 4 GB), so smooth long logs in pieces.
"""

from __future__ import annotations

import struct
import sys
import time

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from companion.config import ServiceConfig
from companion.mcap_scan import TruncatedLog, topic_messages
from companion.service import WindService, wind_payload


def replay(log_path: str, out_path: str, config: ServiceConfig, config_text: str = "", progress=True,
           smooth: bool = False) -> dict:
    """Replay ``log_path`` into ``out_path``. A log its writer never finished (SIGKILL, power loss) is
    replayed up to its last complete record, and ``truncated`` in the result says where it stopped."""
    total = _frame_count(log_path) if progress else 0
    clock = [0]
    service = WindService(config, config_text=config_text, log_file=out_path, clock_ns=lambda: clock[0],
                          record_history=smooth)
    period = 1.0 / config.output.wind_cov_rate_hz
    next_out = None
    n = 0
    truncated = ""
    t0 = time.monotonic()
    last_print = t0
    try:
        for log_time, data in topic_messages(log_path, "/mavlink/in"):
            clock[0] = log_time
            service.on_bytes(data)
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
    except TruncatedLog as exc:
        truncated = str(exc)
    except BaseException:
        service.log.close()  # what was replayed so far stays readable
        raise
    smoothed = _write_smoothed(service) if smooth else 0
    service.log.close()
    elapsed = time.monotonic() - t0
    if progress:
        print(f"\rreplay: {n} frames in {elapsed:.1f} s", file=sys.stderr)
    return {"frames": n, "elapsed_s": elapsed, "out": out_path, "rejections": dict(service.ingest.rejections),
            "smoothed": smoothed, "truncated": truncated}


def _frame_count(log_path: str) -> int:
    """The /mavlink/in count from the summary's statistics, for the progress bar (0 if there is none)."""
    try:
        with open(log_path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except (McapError, struct.error, OSError):  # cut short, or not a log: the bar has no total (and
        return 0  # topic_messages says what is wrong)
    if summary is None or summary.statistics is None:
        return 0
    ids = [cid for cid, ch in summary.channels.items() if ch.topic == "/mavlink/in"]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)


def _write_smoothed(service: WindService) -> int:
    """Smooth every estimator the replay ran, and log the smoothed wind at the realtime records' log times."""
    times = service.wind_log_times
    if not times:
        return 0
    t_s = np.array([t for t, _ in times])
    log_ns = np.array([ns for _, ns in times], dtype=np.int64)
    n = 0
    estimators = service.finished_estimators + ([service.estimator] if service.estimator is not None else [])
    for est in estimators:
        est.flush()
        for t, state, P in est.smooth():
            k = int(np.clip(np.searchsorted(t_s, t - 1e-7), 0, len(t_s) - 1))
            if abs(t_s[k] - t) > 1e-6:
                continue  # a step the realtime run did not log (the first sample, or the flushed tail)
            service._put("/wind/smoothed", int(log_ns[k]), wind_payload(t, state.wind_ned, P[9:12, 9:12], True))
            n += 1
    return n
