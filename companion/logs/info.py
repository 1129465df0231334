"""``companion log info``: a log's channels, counts, rates, gaps and metadata; the interval statistics
that review shares."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
from mcap.reader import make_reader

GAP_FACTOR = 2.5  # an interval this many times a channel's median interval is a gap


def interval_stats(t_s: np.ndarray) -> dict:
    """Of increasing sample times (s): the count, the rate, the median interval, the gaps (intervals over
    GAP_FACTOR times the median) and the longest interval."""
    if len(t_s) < 2:
        return {"samples": int(len(t_s)), "rate_hz": 0.0, "median_interval_ms": math.nan, "gaps": 0,
                "max_interval_ms": math.nan}
    dt = np.diff(t_s)
    med = float(np.median(dt))
    span = float(t_s[-1] - t_s[0])
    return {"samples": int(len(t_s)), "rate_hz": (len(t_s) - 1) / span if span > 0 else 0.0,
            "median_interval_ms": med * 1e3, "gaps": int(np.sum(dt > GAP_FACTOR * med)) if med > 0 else 0,
            "max_interval_ms": float(dt.max()) * 1e3}


def log_info(path: str) -> dict:
    """Channels, counts, rates, duration and gaps of one log, on its log (arrival) clock."""
    times: dict[str, list[int]] = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for _, channel, message in reader.iter_messages(log_time_order=False):
            times[channel.topic].append(message.log_time)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    firsts = [min(v) for v in times.values()]
    lasts = [max(v) for v in times.values()]
    out = {"path": path, "messages": sum(len(v) for v in times.values()),
           "duration_s": (max(lasts) - min(firsts)) / 1e9 if times else 0.0, "channels": {}, "metadata": meta}
    for topic, ts in sorted(times.items()):
        st = interval_stats(np.sort(np.array(ts, dtype=np.int64)) / 1e9)
        out["channels"][topic] = {"messages": st["samples"], "rate_hz": st["rate_hz"], "gaps": st["gaps"],
                                  "longest_interval_s": st["max_interval_ms"] / 1e3 if st["samples"] > 1 else 0.0}
    return out


def print_info(path: str) -> None:
    info = log_info(path)
    print(f"{path}: {info['messages']} messages over {info['duration_s']:.1f} s of log time")
    print(f"  {'channel':20s} {'messages':>8s} {'rate, Hz':>9s} {'gaps':>5s} {'longest interval':>17s}")
    for topic, c in info["channels"].items():
        print(f"  {topic:20s} {c['messages']:8d} {c['rate_hz']:9.1f} {c['gaps']:5d} {c['longest_interval_s']:15.3f} s")
    print(f"  (a gap: an interval over {GAP_FACTOR:g} times the channel's median; rates on the log clock, which "
          f"for a replay or a --speed SITL run is not the vehicle's)")
    for name, data in info["metadata"].items():
        keys = list(data)
        shown = ", ".join(keys[:12]) + (f", ... ({len(keys)} entries)" if len(keys) > 12 else "")
        print(f"  metadata {name}: {shown}")
