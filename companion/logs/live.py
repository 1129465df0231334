"""The service's log channels, live over the Foxglove WebSocket protocol (issue 26), served by Foxglove's own
SDK (``foxglove-sdk``: its server is compiled Rust, in threads of its own).

Every JSON channel of the log (companion.logs.channels) is advertised with the log's schema, so that
``docs/foxglove-layout.json`` shows the same panels live and on the file. A record goes to the WebSocket only
while a client is subscribed to its topic, and with the very bytes the log writes (the logbook encodes it
once: companion.logs.logbook), so a client sees what the file keeps. The raw MAVLink channels are not
served (no Foxglove panel reads them).

What a client may do is nothing but subscribe: the server advertises no capability (no client publishing,
no parameters, no services, no connection graph), and listens on loopback unless told otherwise. A client
that falls behind loses its oldest messages in the SDK's queue of ``backlog`` messages per client; the
service never waits for one. The SDK does not count what it drops for a client: ``/health`` counts the
records handed to it per topic, and the subscribed clients.
"""

from __future__ import annotations

import json
import threading
import time

from companion.logs.channels import CHANNELS

DEFAULT_PORT = 8765  # Foxglove's default connection string (ws://localhost:8765)
BACKLOG_MESSAGES = 1024  # per client: the SDK's queue; the oldest message is dropped when it is full
CLOSE_LINGER_S = 1.0  # at close, for the clients' queues to drain (LiveView.close)


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``, on loopback) of ``[foxglove] listen`` / ``--foxglove``; raises ValueError."""
    host, sep, port = text.rpartition(":")
    host = host if sep else "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"foxglove listen {text!r}: HOST:PORT, e.g. 127.0.0.1:{DEFAULT_PORT}") from None
    if not 0 <= number <= 65535 or not host:
        raise ValueError(f"foxglove listen {text!r}: HOST:PORT with a port 0..65535")
    return host.strip("[]"), number


class LiveView:
    """The WebSocket server and its channels. ``wanted(topic)`` is a dict lookup (the logbook asks it for every
    record); ``send`` hands one encoded record to the SDK."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, name: str = "companion-wind",
                 backlog: int = BACKLOG_MESSAGES, channels: dict = CHANNELS):
        import foxglove

        self._lock = threading.Lock()
        self._subscribers: dict[str, set[int]] = {}  # topic -> client ids
        self.wanted_topics: dict[str, bool] = {}
        self.sent: dict[str, int] = {}  # records handed to the SDK, per topic
        self.context = foxglove.Context()
        self.channels = {}
        for topic, (schema_name, schema) in channels.items():
            if schema is None:
                continue  # raw MAVLink frames
            self.channels[topic] = foxglove.Channel(
                topic, message_encoding="json", context=self.context,
                schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()))
        self.server = foxglove.start_server(name=name, host=host, port=port, capabilities=[],
                                            server_listener=_Listener(self), context=self.context,
                                            message_backlog_size=backlog)
        self.host, self.port = host, int(self.server.port)

    def wanted(self, topic: str) -> bool:
        return self.wanted_topics.get(topic, False)

    def send(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self.channels[topic].log(data, log_time=log_time_ns)
        self.sent[topic] = self.sent.get(topic, 0) + 1

    def health(self) -> dict:
        with self._lock:
            clients = set().union(*self._subscribers.values()) if self._subscribers else set()
            return {"listen": f"{self.host}:{self.port}", "clients": len(clients),
                    "subscribed": sorted(t for t, ids in self._subscribers.items() if ids), "sent": dict(self.sent)}

    def _subscribe(self, client_id: int, topic: str, on: bool) -> None:
        with self._lock:
            ids = self._subscribers.setdefault(topic, set())
            (ids.add if on else ids.discard)(client_id)
            # a new dict, swapped in whole: the logbook's thread reads it without the lock
            self.wanted_topics = {t: bool(i) for t, i in self._subscribers.items()}

    def close(self) -> None:
        """Stop the server; where a client still subscribes, CLOSE_LINGER_S first: the SDK's stop() drops what
        its queues have not sent yet (a debrief's last records, seen lost on a loaded machine)."""
        if any(self.wanted_topics.values()):
            time.sleep(CLOSE_LINGER_S)
        self.server.stop()


class _Listener:
    """The SDK's ServerListener: which topics have subscribers (nothing else a client asks is served)."""

    def __init__(self, view: LiveView):
        self._view = view

    def on_subscribe(self, client, channel) -> None:
        self._view._subscribe(client.id, channel.topic, True)

    def on_unsubscribe(self, client, channel) -> None:
        self._view._subscribe(client.id, channel.topic, False)


class Pacer:
    """Holds a stream of log times to the wall clock at ``speed`` x (a replay or a review streamed live): each
    record waits until its time has come; ``speed`` 0 is as fast as it goes."""

    def __init__(self, speed: float):
        self.speed = speed
        self._origin: tuple[int, float] | None = None  # (first log time ns, wall time then)

    def wait(self, log_time_ns: int) -> None:
        if self.speed <= 0.0:
            return
        now = time.monotonic()
        if self._origin is None:
            self._origin = (log_time_ns, now)
            return
        due = self._origin[1] + (log_time_ns - self._origin[0]) * 1e-9 / self.speed
        if due > now:
            time.sleep(due - now)


def wait_for_client(view: LiveView, timeout_s: float | None = None, say=print) -> bool:
    """Until a client subscribes to something (a debrief streamed before anyone looks is lost), or
    ``timeout_s``; True when one did."""
    say(f"waiting for a Foxglove client on ws://{view.host}:{view.port} (Foxglove: Open connection)")
    t0 = time.monotonic()
    while not any(view.wanted_topics.values()):
        if timeout_s is not None and time.monotonic() - t0 > timeout_s:
            return False
        time.sleep(0.05)
    time.sleep(0.5)  # the client's other subscriptions, sent with its first
    return True


def stream_log(paths: list[str], view: LiveView, speed: float = 1.0) -> int:
    """A service log's JSON records to the live view at their own pace (``speed`` x; 0: as fast as it goes),
    the bytes the file holds; the records sent."""
    from companion.logs.reader import iter_records

    pacer, sent = Pacer(speed), 0
    for path in paths:
        for channel, log_time, data in iter_records(path):
            if channel.topic not in view.channels:
                continue
            pacer.wait(log_time)
            if view.wanted(channel.topic):
                view.send(channel.topic, log_time, bytes(data))
                sent += 1
    return sent
