"""The service's flight log: MCAP files written by a thread behind a bounded queue.

Writing never blocks the estimator. The queue is a deque the event loop appends to and the writer thread
drains every WRITER_PERIOD_S: no lock and no wake-up per record (a ``queue.Queue`` costs a lock and a
condition's notify on each put, a tenth of the service's busy time at 850 records a second, issue 16).
If the disk cannot keep up, the queue fills. Every record that
then cannot be queued is counted (``dropped``) and reported loudly on stderr, at most once a
second, never silently. Chunks are flushed to the disk at least once a second, so a crash loses at
most the last second. Files are rotated by size and time and named by their start time
(``wind-YYYYmmdd-HHMMSS.mcap``). Each file repeats the channels and carries the config and the
software version as metadata.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from pathlib import Path

from companion.logs.writer import JsonMcapWriter
from companion.os_thread import name_this_thread

WRITER_PERIOD_S = 0.02  # the writer thread drains the queue this often: a record waits at most about this


class Logbook:
    def __init__(self, directory: str | Path, channels: dict[str, tuple[str, dict | None]],
                 metadata: dict[str, dict[str, str]], rotate_bytes: float = 512e6, rotate_s: float = 3600.0,
                 queue_size: int = 20000, flush_interval_s: float = 1.0, file_path: str | Path | None = None,
                 synchronous: bool = False, live=None, writer: str = "mcap"):
        """``file_path``: write exactly this file (replay), with no rotation. ``synchronous``: write in the
        caller's thread, with no queue (replay: nothing is live, every record is kept, and handing records
        to a thread costs more than writing them). ``live``: a companion.logs.live.LiveView that gets each
        JSON record its clients subscribe to, with the bytes written to the file. ``writer``: "mcap" (ours,
        companion.logs.writer) or "foxglove-sdk" (companion.logs.sdk_writer)."""
        self.live = live
        self.writer_kind = writer
        self.file_path = Path(file_path) if file_path else None
        if self.file_path:
            directory = self.file_path.parent
            rotate_bytes, rotate_s = float("inf"), float("inf")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.channels = channels  # topic -> (schema name, JSON schema, or None for raw MAVLink bytes)
        self.metadata = metadata
        self.rotate_bytes, self.rotate_s = rotate_bytes, rotate_s
        self.flush_interval_s = flush_interval_s
        self.queue: deque = deque()  # appended by the event loop, popped by the writer thread (both atomic)
        self.queue_size = queue_size
        self._stop = threading.Event()
        self.dropped = 0
        self.written = 0
        self.queue_peak = 0  # the most records ever waiting: how close the disk came to dropping them
        self.files: list[Path] = []
        self.error: str | None = None
        self._last_warning = 0.0
        self._writer: JsonMcapWriter | None = None
        self._opened_at = 0.0
        self.synchronous = synchronous
        if synchronous:
            self._open()
            return
        self._thread = threading.Thread(target=self._run, name="logbook", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------- producer side (event loop)
    def put(self, topic: str, log_time_ns: int, payload, block: bool = False) -> None:
        """Queue a JSON object (dict) or raw bytes for ``topic``; never blocks unless ``block`` (replay, where
        nothing is live and every record must be kept)."""
        if self.synchronous:
            if self.error is not None:
                self.dropped += 1
                return
            try:
                self._write(topic, log_time_ns, payload)
            except OSError as exc:  # disk full: say so once, count what is not written, carry on
                self.error = f"{type(exc).__name__}: {exc}"
                self.dropped += 1
                print(f"companion: LOG WRITE FAILED ({self.error}); logging stopped", file=sys.stderr, flush=True)
            return
        q = self.queue
        if len(q) < self.queue_size:
            q.append((topic, log_time_ns, payload))
            return
        if block:
            while len(q) >= self.queue_size and self._thread.is_alive():
                time.sleep(0.001)
            q.append((topic, log_time_ns, payload))
            return
        self.dropped += 1
        now = time.monotonic()
        if now - self._last_warning > 1.0:
            self._last_warning = now
            print(f"companion: LOG QUEUE FULL: the disk is not keeping up; {self.dropped} records not logged",
                  file=sys.stderr, flush=True)

    def close(self, timeout_s: float = 10.0) -> None:
        if self.synchronous:
            if self._writer is not None:
                try:
                    self._writer.close()
                except OSError as exc:
                    self.error = self.error or f"{type(exc).__name__}: {exc}"
                    print(f"companion: LOG WRITE FAILED ({self.error}); the log is incomplete", file=sys.stderr,
                          flush=True)
                self._writer = None
            return
        self._stop.set()
        self._thread.join(timeout_s)

    def _write(self, topic: str, t_ns: int, payload) -> None:
        if isinstance(payload, (bytes, bytearray)):
            self._writer.write_bytes(topic, t_ns, bytes(payload))
        else:
            data = self._writer.write(topic, t_ns, payload)
            live = self.live
            if live is not None and live.wanted(topic):
                live.send(topic, t_ns, data)
        self.written += 1

    # -------------------------------------------------------------- writer thread
    def _open(self) -> None:
        name = time.strftime("wind-%Y%m%d-%H%M%S", time.localtime())
        path = self.file_path or self.dir / f"{name}.mcap"
        n = 1
        while path.exists() and not self.file_path:
            path = self.dir / f"{name}-{n}.mcap"
            n += 1
        if self.writer_kind == "foxglove-sdk":
            from companion.logs.sdk_writer import SdkMcapWriter

            w = SdkMcapWriter(path, profile="companion-wind")
        else:
            w = JsonMcapWriter(path, profile="companion-wind")
        for topic, (schema_name, schema) in self.channels.items():
            if schema is None:
                w.add_raw_channel(topic, "mavlink2", schema_name)
            else:
                w.add_channel(topic, schema_name, schema)
        for name_, data in self.metadata.items():
            w.add_metadata(name_, data)
        self._writer = w
        self._opened_at = time.monotonic()
        self.files.append(path)

    def _run(self) -> None:
        name_this_thread()
        last_flush = time.monotonic()
        q = self.queue
        try:
            self._open()
            while True:
                stopping = self._stop.wait(WRITER_PERIOD_S)
                waiting = len(q)
                if waiting > self.queue_peak:
                    self.queue_peak = waiting
                for _ in range(len(q) if not stopping else 0):  # what is there now: the flush below still comes
                    self._write(*q.popleft())
                while stopping and q:
                    self._write(*q.popleft())
                if self.live is not None:
                    self.live.flush()  # the batch's live records in one send per client
                w = self._writer
                now = time.monotonic()
                if now - last_flush >= self.flush_interval_s:
                    w.flush()
                    last_flush = now
                    if w.bytes_written >= self.rotate_bytes or now - self._opened_at >= self.rotate_s:
                        w.close()
                        self._open()
                if stopping:
                    break
        except OSError as exc:  # disk full, removed directory: say so, keep the service alive
            self.error = f"{type(exc).__name__}: {exc}"
            print(f"companion: LOG WRITE FAILED ({self.error}); logging stopped", file=sys.stderr, flush=True)
            while not self._stop.is_set() or q:
                if q:
                    q.popleft()
                    self.dropped += 1
                else:
                    self._stop.wait(WRITER_PERIOD_S)
        finally:
            if self._writer is not None:
                try:
                    self._writer.close()
                except OSError as exc:
                    self.error = self.error or f"{type(exc).__name__}: {exc}"
