"""Issue 26: the service's channels live over the Foxglove WebSocket, checked with Foxglove's own client
(@foxglove/ws-protocol, run by Node: tests/foxglove_reader/ws_client.mjs) against the log of the same run:
every record of the subscribed window, in order, the same bytes; nothing a client may do but subscribe; a
client that stops reading loses its own messages (counted), never the service's."""

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest
from _peer import free_port, wait_udp_bound
from extras import INSTALL_COMMAND, have_foxglove_client
from test_ws_protocol import masked, request

from companion.config_tables import ConfigError
from companion.logs.live import parse_listen
from companion.logs.reader import read_messages
from companion.service.config import config_from_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CLIENT = os.path.join(ROOT, "tests", "foxglove_reader", "ws_client.mjs")
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}
TOPICS = ("/wind", "/gps", "/health")
needs_node = pytest.mark.skipif(not have_foxglove_client(), reason=f"Node's Foxglove client ({INSTALL_COMMAND})")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_flight(tmp_path, client_s: float, stall=None, flight_s: float = 16.0):
    """The service with --foxglove and the SITL over UDP at 2x, a Node client subscribed from 2 s into it;
    (the client's lines, the log's files, the service's stderr, the SITL's)."""
    port, ws_port = free_port(), free_tcp_port()
    service = subprocess.Popen([sys.executable, "-m", "companion", "run", "--connect", f"udpin:127.0.0.1:{port}",
                                "--log-dir", str(tmp_path / "logs"), "--foxglove", f"127.0.0.1:{ws_port}"],
                               env=ENV, stderr=subprocess.PIPE, text=True)
    wait_udp_bound(port, service)
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}", "--scenario",
                             "case3", "--duration", str(flight_s), "--speed", "2", "--seed", "3"], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    client = subprocess.run(["node", CLIENT, f"ws://127.0.0.1:{ws_port}", ",".join(TOPICS), str(client_s)]
                            + ([str(s) for s in stall] if stall else []), capture_output=True, text=True,
                            timeout=client_s + 60)
    _, sitl_err = sitl.communicate(timeout=120)
    assert sitl.returncode == 0, sitl_err[-2000:]
    service.send_signal(signal.SIGTERM)
    _, err = service.communicate(timeout=30)
    assert service.returncode == 0 and "Traceback" not in err, err[-3000:]
    assert client.returncode == 0, client.stderr[-2000:]
    lines = [json.loads(line) for line in client.stdout.splitlines()]
    return lines, sorted((tmp_path / "logs").glob("*.mcap")), err, sitl_err


def logged_bytes(logs, topic):
    """(log time ns, the record's bytes as text) of every record on ``topic``, in the file's order."""
    from mcap.reader import make_reader

    out = []
    for path in logs:
        with open(path, "rb") as fh:
            for _, _, message in make_reader(fh).iter_messages(topics=[topic], log_time_order=False):
                out.append((message.log_time, message.data.decode()))
    return out


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A live flight with a client subscribed for 5 s: (the client's lines, the log's files)."""
    lines, logs, _, _ = live_flight(tmp_path_factory.mktemp("live"), client_s=5.0)
    return lines, logs


@needs_node
def test_a_foxglove_client_gets_every_record_of_its_window_as_the_log_has_it(live):
    lines, logs = live
    info = next(x["serverInfo"] for x in lines if "serverInfo" in x)
    assert info["capabilities"] == []  # no client publishing, parameters, services or connection graph
    channels = {x["channel"]["topic"]: x["channel"] for x in lines if "channel" in x}
    assert channels["/gps"]["schemaName"] == "foxglove.LocationFix" and channels["/wind"]["encoding"] == "json"
    for topic in TOPICS:
        got = [(int(x["logTimeNs"]), x["data"]) for x in lines if x.get("topic") == topic]
        logged = logged_bytes(logs, topic)
        assert got, topic
        first = next(i for i, (t, _) in enumerate(logged) if t == got[0][0])
        window = logged[first:first + len(got)]
        print(f"\n{topic}: {len(got)} records live, the same {len(window)} in the log")
        assert got == window, topic  # every record from the first the client got, in order, the same bytes
    stamps = [json.loads(x["data"])["timestamp"] for x in lines if x.get("topic") == "/wind"]
    span_s = (stamps[-1]["sec"] + stamps[-1]["nsec"] * 1e-9) - (stamps[0]["sec"] + stamps[0]["nsec"] * 1e-9)
    assert span_s > 2.0 and len(stamps) > 190 * span_s  # every 200 Hz estimate of seconds of flight


@needs_node
def test_a_client_that_stops_reading_costs_the_service_nothing(tmp_path):
    """Stalled 6 s of a 10 s subscription: the log keeps every record (none dropped, every IMU sample the
    vehicle sent read and estimated on, none lost in the kernel)."""
    lines, logs, err, sitl_err = live_flight(tmp_path, client_s=10.0, stall=(2.0, 6.0), flight_s=20.0)
    health = [p for path in logs for _, _, p in read_messages(str(path), ("/health",))]
    assert all(h["log_dropped"] == 0 for h in health)
    assert all(link["kernel_drops"] == 0 for h in health for link in h["link"].values())
    assert "0 dropped" in err.splitlines()[-1]
    sent = int(re.search(r"HIGHRES_IMU (\d+)", sitl_err).group(1))
    imu = sum(1 for path in logs for _ in read_messages(str(path), ("/imu",)))
    rates = [h["streams"]["imu"]["rate_hz"] for h in health[3:-2]]
    print(f"\nIMU at 2x through the stall: {imu} of the {sent} samples sent logged; rate (1 Hz records) {rates}")
    assert imu >= sent - 100  # the vehicle's first frames: before its HEARTBEAT, while its parameters come
    got = [int(x["logTimeNs"]) for x in lines if x.get("topic") == "/wind"]
    logged = [t for t, _ in logged_bytes(logs, "/wind") if got[0] <= t <= got[-1]]
    # 6 s of /wind mostly fit in the loopback's socket buffers: the client's queue fills on longer stalls
    # (`bench/bench_service.py --foxglove --client --stall 60`); what it lost is counted, exactly
    lost = health[-1]["foxglove"]["dropped"].get("/wind", 0)
    print(f"the stalled client: {len(got)} of the {len(logged)} /wind records of its span; {lost} dropped")
    assert len(logged) - len(got) == lost
    wind = sum(1 for path in logs for _ in read_messages(str(path), ("/wind",)))
    assert wind > 0.95 * imu - 2 * 200 * 2  # every IMU step estimated once the estimator ran (2 s to start)
    assert health[-2]["foxglove"]["sent"]["/wind"] > 0


@needs_node
@pytest.mark.parametrize("command", ["review", "replay"])
def test_a_log_streamed_to_foxglove_for_a_debrief(live, tmp_path, command):
    """``companion review --foxglove`` streams the log's records, ``companion replay --foxglove`` the replay's, at
    4x the log's pace once a client subscribes: every record, in order, the bytes of the file."""
    _, logs = live
    ws_port = free_tcp_port()
    out = tmp_path / "replayed.mcap"
    args = [str(logs[0]), "--foxglove", f"127.0.0.1:{ws_port}", "--speed", "4"] + \
        (["--out", str(out)] if command == "replay" else [])
    proc = subprocess.Popen([sys.executable, "-m", "companion", command] + args, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    for _ in range(200):  # its server up
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", ws_port)) == 0:
                break
        time.sleep(0.05)
    # the client reads until the command's server closes (its last record sent), however long a loaded machine
    # takes to stream the log
    client = subprocess.run(["node", CLIENT, f"ws://127.0.0.1:{ws_port}", ",".join(TOPICS), "50"], capture_output=True,
                            text=True, timeout=60)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and client.returncode == 0, (err[-2000:], client.stderr[-2000:])
    lines = [json.loads(line) for line in client.stdout.splitlines()]
    source = [out] if command == "replay" else logs[:1]
    for topic in TOPICS:
        got = [(int(x["logTimeNs"]), x["data"]) for x in lines if x.get("topic") == topic]
        logged = logged_bytes(source, topic)
        if command == "replay" and topic == "/health":
            assert got == logged == []  # /health is the live service's own (1 Hz, wall clock): not replayed
            continue
        print(f"\ncompanion {command} --foxglove, {topic}: {len(got)} records streamed of the {len(logged)} logged")
        assert got == sorted(logged, key=lambda r: r[0]) and got, topic


def test_the_live_view_is_off_by_default_and_on_loopback_unless_told():
    assert config_from_table({}).foxglove.listen == ""
    assert parse_listen("8765") == ("127.0.0.1", 8765)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    for bad in ("host:", "host:70000", "x"):
        with pytest.raises(ValueError):
            parse_listen(bad)
    with pytest.raises(ConfigError):
        config_from_table({"foxglove": {"listen": "nowhere"}})


def test_no_record_is_handed_to_the_view_without_a_subscriber(tmp_path):
    from companion.logs.channels import CHANNELS
    from companion.logs.live import LiveView
    from companion.logs.logbook import Logbook

    view = LiveView("127.0.0.1", 0)
    try:
        book = Logbook(tmp_path, CHANNELS, {}, file_path=tmp_path / "x.mcap", synchronous=True, live=view)
        for k in range(100):
            book.put("/wind", k, {"timestamp": {"sec": 0, "nsec": k}, "valid": True})
        book.close()
        assert view.health()["sent"] == {} and view.health()["clients"] == 0
    finally:
        view.close()


class RawClient:
    """A WebSocket client on a plain socket (no Node): the upgrade, masked frames out, the server's frames in;
    ``rcvbuf`` small, so that a client that stops reading fills the server's queue soon."""

    def __init__(self, port: int, protocols: str = "foxglove.websocket.v1", rcvbuf: int | None = None):
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(10.0)
        self.sock.connect(("127.0.0.1", port))
        self.sock.sendall(request(protocols) + b"\r\n\r\n")
        self.buffer = b""
        while b"\r\n\r\n" not in self.buffer:
            chunk = self.sock.recv(4096)
            if not chunk:
                break
            self.buffer += chunk
        head, _, self.buffer = self.buffer.partition(b"\r\n\r\n")
        self.status_line = head.split(b"\r\n")[0].decode()

    def send(self, opcode: int, payload: bytes) -> None:
        self.sock.sendall(masked(opcode, payload))

    def request(self, obj: dict) -> None:
        from companion.logs.ws_protocol import OP_TEXT

        self.send(OP_TEXT, json.dumps(obj).encode())

    def frames(self, until=None):
        """The server's frames (opcode, payload) as they come, until ``until(opcode, payload)`` or the close."""
        while True:
            while len(self.buffer) >= 2:
                n, at = self.buffer[1] & 0x7F, 2
                if n == 126:
                    n, at = struct.unpack_from("!H", self.buffer, 2)[0], 4
                elif n == 127:
                    n, at = struct.unpack_from("!Q", self.buffer, 2)[0], 10
                if len(self.buffer) < at + n:
                    break
                opcode, payload = self.buffer[0] & 0x0F, self.buffer[at:at + n]
                self.buffer = self.buffer[at + n:]
                yield opcode, payload
                if opcode == 0x8 or (until is not None and until(opcode, payload)):
                    return
            chunk = self.sock.recv(65536)
            if not chunk:
                return
            self.buffer += chunk

    def texts(self, count: int) -> list[dict]:
        got = []
        for opcode, payload in self.frames(until=lambda op, _: op == 0x1 and len(got) >= count):
            if opcode == 0x1:
                got.append(json.loads(payload))
        return got


def _subscribed(view, topic: str, timeout_s: float = 10.0) -> None:
    t0 = time.monotonic()
    while not view.wanted(topic):
        assert time.monotonic() - t0 < timeout_s, f"no subscription to {topic}"
        time.sleep(0.01)


def test_a_client_that_falls_behind_loses_its_oldest_messages_counted_in_health():
    """A client stops reading: its queue holds ``backlog`` whole messages, the oldest beyond go, each counted
    (per topic, per client, and in the view's total); when it reads again it gets every message not counted as
    dropped, in order; the producer never waits."""
    from companion.logs.live import LiveView

    view = LiveView("127.0.0.1", 0, backlog=16)
    try:
        client = RawClient(view.port, rcvbuf=4096)
        info, advert = client.texts(2)
        wind = next(ch["id"] for ch in advert["channels"] if ch["topic"] == "/wind")
        client.request({"op": "subscribe", "subscriptions": [{"id": 9, "channelId": wind}]})
        _subscribed(view, "/wind")
        payload = b"x" * 2000
        n = 5000  # 10 MB: more than the kernel's buffers hold for a socket nobody reads
        t0 = time.monotonic()
        for k in range(n):
            view.send("/wind", k, payload)
        view.flush()
        producer_s = time.monotonic() - t0
        health = view.health()
        me = health["client_list"][0]
        assert health["sent"]["/wind"] == n and health["dropped"]["/wind"] == me["dropped"] > 0
        # every message handed over is written (to the kernel), dropped or waiting; never more than 16 waiting
        assert me["delivered"] + me["dropped"] + me["queued"] == n and me["queued"] <= 16
        got = []
        for opcode, data in client.frames(until=lambda op, d: op == 0x2 and struct.unpack_from("<Q", d, 5)[0] == n - 1):
            if opcode == 0x2:
                op, sid, t = struct.unpack_from("<BIQ", data)
                assert (op, sid, data[13:]) == (1, 9, payload)
                got.append(t)
            if len(got) % 50 == 0:
                view.flush()  # the producer's next batches: the client reads again
        dropped = view.health()["dropped"]["/wind"]
        print(f"\n{n} messages sent, {len(got)} read, {dropped} dropped and counted; producer {producer_s:.2f} s")
        assert got == sorted(got) and len(got) == n - dropped and got[-1] == n - 1  # the newest kept, in order
    finally:
        view.close()


def test_a_client_may_only_subscribe():
    """Nothing is served but subscriptions: a request of anything else, a client's message, a bad subscription
    each get an error status and change nothing; a request without a Foxglove subprotocol is refused."""
    from companion.logs.live import LiveView

    view = LiveView("127.0.0.1", 0)
    try:
        refused = RawClient(view.port, protocols="chat")
        assert refused.status_line.startswith("HTTP/1.1 400") and b"no Foxglove subprotocol" in refused.buffer
        client = RawClient(view.port, protocols="foxglove.sdk.v1, foxglove.websocket.v1")
        assert client.status_line.startswith("HTTP/1.1 101")
        info, advert = client.texts(2)
        assert info["capabilities"] == [] and {ch["topic"] for ch in advert["channels"]} == set(view.channels)
        assert "/mavlink/in" not in view.channels  # raw frames: no panel reads them
        client.request({"op": "getParameters", "parameterNames": []})
        client.request({"op": "advertise", "channels": [{"id": 1, "topic": "/cmd", "encoding": "json"}]})
        client.send(0x2, b"\x01\x01\x00\x00\x00{}")  # client message data
        client.request({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 999}]})
        client.send(0x1, b"not json")
        statuses = client.texts(5)
        assert [s["level"] for s in statuses] == [2] * 5, statuses
        assert "not served" in statuses[0]["message"] and "no such channel" in statuses[3]["message"]
        assert view.wanted_topics == {} and view.health()["clients"] == 1
        client.send(0x9, b"ping")  # a ping is answered with its payload
        assert next(p for op, p in client.frames() if op == 0xA) == b"ping"
        client.send(0x8, b"\x03\xe8")
        assert next(op for op, _ in client.frames()) == 0x8  # the close is answered
        t0 = time.monotonic()
        while view.health()["clients"] and time.monotonic() - t0 < 5:
            time.sleep(0.02)
        assert view.health()["clients"] == 0
    finally:
        view.close()


def test_connections_beyond_the_limit_are_refused_and_counted(monkeypatch):
    from companion.logs import live

    monkeypatch.setattr(live, "MAX_CLIENTS", 2)
    view = live.LiveView("127.0.0.1", 0)
    try:
        first, second = RawClient(view.port), RawClient(view.port)
        third = RawClient(view.port)
        assert first.status_line.startswith("HTTP/1.1 101") and second.status_line.startswith("HTTP/1.1 101")
        assert third.status_line.startswith("HTTP/1.1 503") and view.health()["refused"] == 1
        assert view.health()["clients"] == 2
    finally:
        view.close()
