"""The MAVLink messages a log holds raw, decoded: what the vehicle sent (``/mavlink/in``) or what the
service sent (``/mavlink/out``)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from companion.link.ingest import FrameParser
from companion.logs.reader import read_messages


def logged_frames(paths: Iterable, topic: str = "/mavlink/in",
                  message_ids: frozenset | None = None) -> Iterator[tuple[int, object]]:
    """(log ns, pymavlink message) of every frame logged on ``topic`` in one flight's files, in order,
    through one parser (corrupt frames come as BAD_DATA, as they came to the service). ``message_ids``: those
    messages only, the others' frames left undecoded where they come one to a datagram (FrameParser.feed_only)."""
    parser = FrameParser()
    for path in paths:
        for _, t_ns, raw in read_messages(str(path), (topic,)):
            for m in (parser.feed(raw) if message_ids is None else parser.feed_only(raw, message_ids)):
                yield t_ns, m
