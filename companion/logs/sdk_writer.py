"""The service's log written by Foxglove SDK's MCAP writer (``[logging] writer = "foxglove-sdk"``; issue 26), with
the interface of companion.logs.writer.JsonMcapWriter, so the logbook's files keep their layout: the same
channels and schemas, the raw MAVLink frames (encoding ``mavlink2``, schema ``mavlink2.frame``), the
metadata, the ``companion-wind`` profile, zstd chunks, each record's log time, and a flush (chunk closed,
file synced) the logbook asks for every second, so that a SIGKILL loses at most that second
(``bench/bench_log_writer.py`` checks the layout and measures both writers).

Each file has a context of its own: the SDK sends a context's every channel to each of its sinks, and this
one's only sink is the file. The records come encoded (orjson, as ours).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


class SdkMcapWriter:
    def __init__(self, path: str | Path, profile: str = "", chunk_size: int = 256 * 1024):
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self._foxglove = foxglove
        self.path = Path(path)
        self._context = foxglove.Context()
        # compression in this thread (the logbook's): no thread pool of the SDK's beside it
        self._writer = foxglove.open_mcap(str(self.path), context=self._context, writer_options=MCAPWriteOptions(
            profile=profile, chunk_size=chunk_size, compression_threads=0))
        self._channels: dict[str, Any] = {}
        self.closed = False

    def _channel(self, topic: str, message_encoding: str, schema_name: str, encoding: str, data: bytes) -> None:
        schema = self._foxglove.Schema(name=schema_name, encoding=encoding, data=data)
        self._channels[topic] = self._foxglove.Channel(topic, message_encoding=message_encoding, schema=schema,
                                                       context=self._context)

    def add_channel(self, topic: str, schema_name: str, schema: dict[str, Any]) -> None:
        self._channel(topic, "json", schema_name, "jsonschema", json.dumps(schema).encode())

    def add_raw_channel(self, topic: str, message_encoding: str, schema_name: str = "") -> None:
        self._channel(topic, message_encoding, schema_name, "", b"")

    def write(self, topic: str, log_time_ns: int, obj: Any) -> bytes:
        """``obj`` as JSON, encoded as companion.logs.writer encodes it (returned, as written)."""
        from companion.logs.writer import encode_json

        data = encode_json(obj)
        self._channels[topic].log(data, log_time=int(log_time_ns))
        return data

    def write_bytes(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self._channels[topic].log(bytes(data), log_time=int(log_time_ns))

    def flush(self) -> None:
        """Close the open chunk and push it to the disk: a crash after this loses nothing before it."""
        self._writer.flush()
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    @property
    def bytes_written(self) -> int:
        return self.path.stat().st_size

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.write_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if not self.closed:
            self._writer.close()
            for channel in self._channels.values():
                channel.close()
            self.closed = True

