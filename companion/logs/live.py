"""The service's log channels, live over the Foxglove WebSocket protocol (issue 26): a server of our own,
on the wire of companion.logs.ws_protocol, in a thread of its own.

Every JSON channel of the log (companion.logs.channels) is advertised with the log's schema, so that
``docs/foxglove-layout.json`` shows the same panels live and on the file. A record goes to the WebSocket only
while a client is subscribed to its topic, and with the very bytes the log writes (the logbook encodes it
once: companion.logs.logbook), so a client sees what the file keeps. The raw MAVLink channels are not
served (no Foxglove panel reads them).

What a client may do is nothing but subscribe: the server advertises no capability (no client publishing,
no parameters, no services, no connection graph) and answers anything else with an error status; it listens
on loopback unless told otherwise.

Why not Foxglove SDK's server (foxglove-sdk 0.30, which the first version used): it flushes its socket once
per message, and it drops a slow client's messages without saying how many. Here each client has a queue of
``backlog`` whole messages; the records handed to it are written in one ``send`` per flush (the logbook's
batch, every 20 ms: tens of messages a system call), and when the client reads too slowly for the queue,
its oldest messages are dropped and counted, per client and per topic, in ``/health``. The service never
waits for a client: every socket is non-blocking.
"""

from __future__ import annotations

import json
import selectors
import socket
import threading
import time
from collections import deque

from companion.logs import ws_protocol as wire
from companion.logs.channels import CHANNELS
from companion.os_thread import name_this_thread

DEFAULT_PORT = 8765  # Foxglove's default connection string (ws://localhost:8765)
BACKLOG_MESSAGES = 1024  # per client: whole messages queued while its socket is full; then the oldest go
CLOSE_LINGER_S = 1.0  # at close, for the clients' queues to drain (LiveView.close)
FLUSH_PERIOD_S = 0.02  # a record waits at most about this for its send (where no caller flushes sooner)
CHUNK_BYTES = 256 * 1024  # what one send() is handed at most
CONTROL_BACKLOG = 256  # a client that leaves this many answers (pongs, statuses) unread is disconnected
HANDSHAKE_TIMEOUT_S = 10.0
MAX_CLIENTS = 16  # connections beyond are refused: each costs the service a copy of every record it subscribes to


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


class _Client:
    """One connection: its handshake, its subscriptions, and what waits to be written to it (the control
    answers first, never dropped; then the data messages, whole, the oldest dropped beyond ``backlog``)."""

    def __init__(self, sock: socket.socket, address: str, backlog: int):
        self.sock = sock
        self.address = address
        self.backlog = backlog
        self.lock = threading.Lock()
        self.request = bytearray()  # the HTTP upgrade request, until its blank line
        self.accepted_at = time.monotonic()
        self.open = False  # upgraded: it gets messages
        self.closed = False
        self.reader = wire.FrameReader()
        self.subscriptions: dict[int, str] = {}  # subscription id -> topic
        self.control: deque[bytes] = deque()
        self.outbox: deque[tuple[str, bytes]] = deque()  # (topic, frame)
        self.pending = memoryview(b"")  # the part of the last chunk the socket has not taken yet
        self.dropped: dict[str, int] = {}
        self.delivered = 0  # messages handed to the socket whole

    def enqueue(self, topic: str, frame: bytes) -> None:
        with self.lock:
            if len(self.outbox) >= self.backlog:
                old, _ = self.outbox.popleft()
                self.dropped[old] = self.dropped.get(old, 0) + 1
            self.outbox.append((topic, frame))

    def flush(self) -> bool:
        """Write what the socket takes now; False when the connection is gone."""
        with self.lock:
            if self.closed:
                return False
            try:
                while True:
                    if self.pending:
                        sent = self.sock.send(self.pending)
                        self.pending = self.pending[sent:]
                        if self.pending:
                            return True  # the socket is full: the rest waits for the next flush
                    chunk = self._next_chunk()
                    if not chunk:
                        return True
                    self.pending = memoryview(chunk)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError:
                self.closed = True
                return False

    def _next_chunk(self) -> bytes:
        parts, size = [], 0
        control, outbox = self.control, self.outbox
        while control and size < CHUNK_BYTES:
            part = control.popleft()
            parts.append(part)
            size += len(part)
        if self.open:
            while outbox and size < CHUNK_BYTES:
                part = outbox.popleft()[1]
                parts.append(part)
                size += len(part)
                self.delivered += 1
        return b"".join(parts)

    def say(self, frame: bytes) -> None:
        with self.lock:
            self.control.append(frame)

    def idle(self) -> bool:
        """Nothing left to write: every message handed to it is in the kernel's hands or dropped."""
        return not (self.outbox or self.control or self.pending)


class LiveView:
    """The WebSocket server and its channels. ``wanted(topic)`` is a dict lookup (the logbook asks it for every
    record); ``send`` queues one encoded record for every client subscribed to it; ``flush`` writes the queues
    (the logbook calls it after each batch; ``send`` itself every FLUSH_PERIOD_S)."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, name: str = "companion-wind",
                 backlog: int = BACKLOG_MESSAGES, channels: dict = CHANNELS):
        if backlog < 1:
            raise ValueError(f"foxglove backlog_messages {backlog}: at least 1")
        self.name = name
        self.backlog = backlog
        self.session_id = str(time.time_ns())
        self.channels: dict[str, int] = {}  # topic -> channel id
        adverts = []
        for topic, (schema_name, schema) in channels.items():
            if schema is None:
                continue  # raw MAVLink frames
            self.channels[topic] = len(self.channels) + 1
            adverts.append({"id": self.channels[topic], "topic": topic, "encoding": "json", "schemaName": schema_name,
                            "schema": json.dumps(schema), "schemaEncoding": "jsonschema"})
        self._advertise = wire.advertise(adverts)
        self._topic_of = {cid: topic for topic, cid in self.channels.items()}
        self._lock = threading.Lock()  # the clients and the routes; send() reads the routes without it
        self._clients: dict[socket.socket, _Client] = {}
        self._routes: dict[str, tuple[tuple[_Client, int], ...]] = {}  # topic -> (client, subscription id)
        self.wanted_topics: dict[str, bool] = {}
        self.sent: dict[str, int] = {}  # records handed to the view, per topic
        self._dropped_gone: dict[str, int] = {}  # the drops of clients that have left
        self._flushed_at = time.monotonic()
        self.refused = 0  # connections refused: over MAX_CLIENTS
        try:
            family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                                                 flags=socket.AI_PASSIVE)[0]
            self._listener = socket.socket(family, kind, proto)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind(address)
            self._listener.listen(8)
        except OSError as exc:
            raise OSError(f"foxglove listen {host}:{port}: {exc.strerror or exc}") from None
        self._listener.setblocking(False)
        self.host, self.port = host, self._listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._stopping = False
        self._thread = threading.Thread(target=self._serve, name="foxglove-live", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the producer's side
    def wanted(self, topic: str) -> bool:
        return self.wanted_topics.get(topic, False)

    def send(self, topic: str, log_time_ns: int, data: bytes) -> None:
        for client, subscription in self._routes.get(topic, ()):
            client.enqueue(topic, wire.message_data(subscription, log_time_ns, data))
        self.sent[topic] = self.sent.get(topic, 0) + 1
        now = time.monotonic()
        if now - self._flushed_at >= FLUSH_PERIOD_S:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        self._flushed_at = time.monotonic() if now is None else now
        gone = False
        for client in tuple(self._clients.values()):
            if client.open and not client.flush():
                gone = True
        if gone:
            self._wake()  # the server's thread closes them

    def health(self) -> dict:
        with self._lock:
            dropped = dict(self._dropped_gone)
            listed = []
            for c in self._clients.values():
                with c.lock:  # the producer adds to it
                    mine = dict(c.dropped)
                for topic, n in mine.items():
                    dropped[topic] = dropped.get(topic, 0) + n
                if c.open and not c.closed:
                    listed.append({"address": c.address, "topics": sorted(set(c.subscriptions.values())),
                                   "queued": len(c.outbox), "delivered": c.delivered, "dropped": sum(mine.values())})
            return {"listen": f"{self.host}:{self.port}", "clients": len(listed),
                    "subscribed": sorted(t for t, routes in self._routes.items() if routes),
                    "sent": dict(self.sent), "dropped": dropped, "client_list": listed, "refused": self.refused}

    def close(self) -> None:
        """Stop the server; a client's queue first gets up to CLOSE_LINGER_S to drain (a debrief's last
        records), then every client a close frame."""
        deadline = time.monotonic() + CLOSE_LINGER_S
        while time.monotonic() < deadline:
            self.flush()
            if all(c.closed or not c.open or c.idle() for c in tuple(self._clients.values())):
                break
            time.sleep(0.02)
        self._stopping = True
        self._wake()
        self._thread.join(5.0)

    # ------------------------------------------------------------------ the server's thread
    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def _serve(self) -> None:
        name_this_thread()
        selector = selectors.DefaultSelector()
        selector.register(self._listener, selectors.EVENT_READ)
        selector.register(self._wake_r, selectors.EVENT_READ)
        try:
            while not self._stopping:
                for key, _ in selector.select(timeout=1.0):
                    if key.fileobj is self._listener:
                        self._accept(selector)
                    elif key.fileobj is self._wake_r:
                        self._wake_r.recv(4096)
                    else:
                        self._readable(selector, self._clients.get(key.fileobj))
                now = time.monotonic()
                for client in tuple(self._clients.values()):
                    if client.closed or (not client.open and now - client.accepted_at > HANDSHAKE_TIMEOUT_S):
                        self._drop(selector, client)
        finally:
            for client in tuple(self._clients.values()):
                if client.open and not client.closed:
                    client.say(wire.close_frame(wire.CLOSE_NORMAL, "server stopped"))
                    client.flush()
                self._drop(selector, client)
            selector.close()
            self._listener.close()
            self._wake_r.close()
            self._wake_w.close()

    def _accept(self, selector) -> None:
        try:
            sock, address = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if len(self._clients) >= MAX_CLIENTS:
            self.refused += 1
            try:
                sock.send(wire.refusal(f"{MAX_CLIENTS} clients are connected already",
                                       status="503 Service Unavailable"))
            except OSError:
                pass
            sock.close()
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a flush is whole messages: send it now
        client = _Client(sock, f"{address[0]}:{address[1]}", self.backlog)
        with self._lock:
            self._clients[sock] = client
        selector.register(sock, selectors.EVENT_READ)

    def _readable(self, selector, client: _Client | None) -> None:
        if client is None or client.closed:
            return
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            client.closed = True
            return
        try:
            if not client.open:
                self._handshake(client, data)
            else:
                for opcode, payload in client.reader.feed(data):
                    self._message(client, opcode, payload)
        except wire.ProtocolError as exc:
            if client.open:
                client.say(wire.close_frame(exc.code, str(exc)))
            else:
                client.say(wire.refusal(str(exc)))
            client.flush()
            client.closed = True
            return
        if len(client.control) > CONTROL_BACKLOG:
            client.closed = True  # it asks and never reads the answers
            return
        client.flush()

    def _handshake(self, client: _Client, data: bytes) -> None:
        client.request += data
        end = client.request.find(b"\r\n\r\n")
        if end < 0:
            if len(client.request) > wire.MAX_REQUEST_BYTES:
                raise wire.ProtocolError("the upgrade request is too long")
            return
        key, subprotocol = wire.parse_upgrade_request(bytes(client.request[:end]))
        rest = bytes(client.request[end + 4:])
        client.request = bytearray()
        client.say(wire.upgrade_response(key, subprotocol))
        client.say(wire.server_info(self.name, self.session_id))
        client.say(self._advertise)
        client.open = True
        for opcode, payload in client.reader.feed(rest):
            self._message(client, opcode, payload)

    def _message(self, client: _Client, opcode: int, payload: bytes) -> None:
        if opcode == wire.OP_PING:
            client.say(wire.frame(wire.OP_PONG, payload))
        elif opcode == wire.OP_CLOSE:
            client.say(wire.frame(wire.OP_CLOSE, payload[:2]))
            client.flush()
            client.closed = True
        elif opcode == wire.OP_TEXT:
            self._request(client, payload)
        elif opcode == wire.OP_BINARY:
            client.say(wire.status(wire.STATUS_ERROR, "this server takes no client messages (it only publishes)"))

    def _request(self, client: _Client, payload: bytes) -> None:
        try:
            request = json.loads(payload)
            op = request["op"]
        except (ValueError, TypeError, KeyError):
            client.say(wire.status(wire.STATUS_ERROR, "a text message must be a JSON object with an 'op'"))
            return
        if op == "subscribe":
            problems = []
            with self._lock:
                taken = set(client.subscriptions.values())
                for item in request.get("subscriptions") or ():
                    sid, cid = (item.get("id"), item.get("channelId")) if isinstance(item, dict) else (None, None)
                    topic = self._topic_of.get(cid) if isinstance(cid, int) else None
                    if not isinstance(sid, int) or not 0 <= sid < 2 ** 32 or topic is None:
                        problems.append(f"subscription {item!r}: no such channel or a bad id")
                    elif sid in client.subscriptions or topic in taken:
                        problems.append(f"subscription {sid} to {topic}: the id or the channel is taken")
                    else:
                        client.subscriptions[sid] = topic
                        taken.add(topic)
                self._reroute()
            for text in problems:
                client.say(wire.status(wire.STATUS_ERROR, text))
        elif op == "unsubscribe":
            with self._lock:
                for sid in request.get("subscriptionIds") or ():
                    if isinstance(sid, int):
                        client.subscriptions.pop(sid, None)
                self._reroute()
        else:
            client.say(wire.status(wire.STATUS_ERROR, f"{op!r} is not served: this server only publishes"))

    def _reroute(self) -> None:
        """The routes from the clients' subscriptions, swapped in whole (send() reads them without the lock)."""
        routes: dict[str, list] = {}
        for client in self._clients.values():
            if client.open and not client.closed:
                for sid, topic in client.subscriptions.items():
                    routes.setdefault(topic, []).append((client, sid))
        self._routes = {topic: tuple(r) for topic, r in routes.items()}
        self.wanted_topics = {topic: True for topic in routes}

    def _drop(self, selector, client: _Client) -> None:
        with self._lock:
            self._clients.pop(client.sock, None)
            with client.lock:
                client.closed = True
                for topic, n in client.dropped.items():
                    self._dropped_gone[topic] = self._dropped_gone.get(topic, 0) + n
                client.dropped = {}
            self._reroute()
        try:
            selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()


class Pacer:
    """Holds a stream of log times to the wall clock at ``speed`` x (a replay or a review streamed live): each
    record waits until its time has come; ``speed`` 0 is as fast as it goes. ``before_sleep``: called before
    each wait (the live view's flush: what is queued goes out while the stream waits)."""

    def __init__(self, speed: float, before_sleep=None):
        self.speed = speed
        self.before_sleep = before_sleep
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
            if self.before_sleep is not None:
                self.before_sleep()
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

    pacer, sent = Pacer(speed, view.flush), 0
    for path in paths:
        for channel, log_time, data in iter_records(path):
            if channel.topic not in view.channels:
                continue
            pacer.wait(log_time)
            if view.wanted(channel.topic):
                view.send(channel.topic, log_time, bytes(data))
                sent += 1
    return sent
