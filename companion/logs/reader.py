"""Reading the service's MCAP logs: every message decoded, a record's vehicle time, the metadata, and
the message count of a topic from the summary (without reading the messages).

``LogError`` is what a file that is not a log, or a damaged one, raises here; callers catch it without
knowing the MCAP library.
"""

from __future__ import annotations

import json
import struct

from mcap.exceptions import McapError
from mcap.reader import make_reader

LogError = McapError


def stamp_s(payload: dict) -> float:
    """Seconds of a JSON record's ``timestamp`` (a foxglove Timestamp of vehicle time: sec, nsec)."""
    stamp = payload["timestamp"]
    return stamp["sec"] + stamp["nsec"] * 1e-9


def read_messages(path: str, topics: tuple[str, ...] | None = None):
    """(topic, log_time_ns, payload) for every message; JSON decoded, raw bytes left as bytes."""
    with open(path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(topics=list(topics) if topics else None):
            if channel.message_encoding == "json":
                yield channel.topic, message.log_time, json.loads(message.data)
            else:
                yield channel.topic, message.log_time, message.data


def read_metadata(path: str) -> dict[str, dict[str, str]]:
    """The metadata records of a log, by name."""
    with open(path, "rb") as fh:
        return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}


def summary_message_count(path: str, topic: str) -> int:
    """The messages on ``topic`` by the summary's statistics (0 if there is none: a log cut short, or not a
    log; the readers say what is wrong)."""
    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except (McapError, struct.error, OSError):
        return 0
    if summary is None or summary.statistics is None:
        return 0
    ids = [cid for cid, ch in summary.channels.items() if ch.topic == topic]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)
