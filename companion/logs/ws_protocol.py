"""The wire of the live view (companion.logs.live): WebSocket framing (RFC 6455) and the messages of the
Foxglove WebSocket protocol v1 (``foxglove.websocket.v1``; github.com/foxglove/ws-protocol, docs/spec.md) that a
server which only publishes needs: serverInfo, advertise, status, and binary message data.

Nothing here touches a socket: the server feeds bytes in and takes bytes out, so each piece is tested alone.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import struct

# the client offers these; the first one the server knows is chosen ("foxglove.sdk.v1" is the same messages, the
# name Foxglove's SDK servers answer with)
SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"  # RFC 6455 section 1.3
MAX_REQUEST_BYTES = 16 * 1024  # an HTTP upgrade request longer than this is not a Foxglove client's
MAX_CLIENT_MESSAGE_BYTES = 1 << 20  # a subscribe for every channel is a few kB; more is refused

OP_CONTINUATION, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
CLOSE_NORMAL, CLOSE_PROTOCOL_ERROR, CLOSE_TOO_BIG = 1000, 1002, 1009
MESSAGE_DATA = 0x01  # Foxglove's binary opcode of a message on a subscription
STATUS_INFO, STATUS_WARNING, STATUS_ERROR = 0, 1, 2

_MESSAGE_DATA_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time ns


class ProtocolError(Exception):
    """What the client sent breaks RFC 6455 or the handshake; ``code``: the close code to answer with."""

    def __init__(self, message: str, code: int = CLOSE_PROTOCOL_ERROR):
        super().__init__(message)
        self.code = code


# ------------------------------------------------------------------ the opening handshake (RFC 6455 4.2)
def parse_upgrade_request(head: bytes) -> tuple[str, str]:
    """The request line and headers up to the blank line; (Sec-WebSocket-Key, the subprotocol chosen).
    Raises ProtocolError on a request that is not a WebSocket upgrade or offers no Foxglove subprotocol."""
    lines = head.decode("latin-1").split("\r\n")  # every byte decodes: a bad request fails below, not here
    method = lines[0].split(" ")
    if len(method) != 3 or method[0] != "GET" or not method[2].startswith("HTTP/1."):
        raise ProtocolError(f"not an HTTP GET: {lines[0][:80]!r}")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            continue
        name, sep, value = line.partition(":")
        if not sep:
            raise ProtocolError(f"a header without a colon: {line[:80]!r}")
        key = name.strip().lower()
        headers[key] = f"{headers[key]}, {value.strip()}" if key in headers else value.strip()
    if "websocket" not in headers.get("upgrade", "").lower():
        raise ProtocolError("not a WebSocket upgrade (no 'Upgrade: websocket')")
    key = headers.get("sec-websocket-key", "")
    try:
        nonce = base64.b64decode(key.encode(), validate=True)
    except (binascii.Error, ValueError):
        nonce = b""
    if len(nonce) != 16:  # RFC 6455 4.1: 16 random bytes, base64
        raise ProtocolError("no valid Sec-WebSocket-Key")
    if headers.get("sec-websocket-version", "") != "13":
        raise ProtocolError("only WebSocket version 13 is served")
    offered = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    chosen = next((p for p in SUBPROTOCOLS if p in offered), "")
    if not chosen:
        raise ProtocolError(f"no Foxglove subprotocol offered ({', '.join(offered) or 'none'}; "
                            f"this server speaks {SUBPROTOCOLS[0]})")
    return key, chosen


def accept_key(key: str) -> str:
    """Sec-WebSocket-Accept: base64(SHA-1(key + the RFC's GUID)) (RFC 6455 section 4.2.2)."""
    return base64.b64encode(hashlib.sha1(key.encode() + _GUID).digest()).decode()


def upgrade_response(key: str, subprotocol: str) -> bytes:
    return (f"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {accept_key(key)}\r\nSec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode()


def refusal(reason: str, status: str = "400 Bad Request") -> bytes:
    body = f"{reason}\n".encode()
    return (f"HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {len(body)}\r\n"
            f"Connection: close\r\n\r\n").encode() + body


# ------------------------------------------------------------------ frames (RFC 6455 5.2)
def frame_header(opcode: int, length: int) -> bytes:
    """A final, unmasked frame's header (a server never masks): FIN and opcode, then the payload length in
    7 bits, or 126 and 16 bits, or 127 and 64 bits, big-endian."""
    first = 0x80 | opcode
    if length < 126:
        return bytes((first, length))
    if length < 65536:
        return struct.pack("!BBH", first, 126, length)
    return struct.pack("!BBQ", first, 127, length)


def frame(opcode: int, payload: bytes) -> bytes:
    return frame_header(opcode, len(payload)) + payload


def close_frame(code: int = CLOSE_NORMAL, reason: str = "") -> bytes:
    return frame(OP_CLOSE, struct.pack("!H", code) + reason.encode()[:120])


class FrameReader:
    """A client's byte stream into whole messages: ``feed(data)`` returns [(opcode, payload)] of every message
    completed, control frames (close, ping, pong) as they come, fragmented text or binary reassembled.
    A client's frames must be masked (RFC 6455 5.1); a message above ``max_bytes`` is refused."""

    def __init__(self, max_bytes: int = MAX_CLIENT_MESSAGE_BYTES):
        self.max_bytes = max_bytes
        self._buffer = bytearray()
        self._fragments = bytearray()
        self._fragment_opcode: int | None = None

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buffer += data
        out = []
        while True:
            parsed = self._next_frame()
            if parsed is None:
                return out
            fin, opcode, payload = parsed
            if opcode >= OP_CLOSE:  # control frames: never fragmented, may come between fragments
                if not fin or len(payload) > 125:
                    raise ProtocolError("a fragmented or long control frame")
                out.append((opcode, payload))
                continue
            if opcode == OP_CONTINUATION:
                if self._fragment_opcode is None:
                    raise ProtocolError("a continuation frame with nothing to continue")
            elif opcode in (OP_TEXT, OP_BINARY):
                if self._fragment_opcode is not None:
                    raise ProtocolError("a new message inside a fragmented one")
                self._fragment_opcode = opcode
            else:
                raise ProtocolError(f"reserved opcode {opcode:#x}")
            self._fragments += payload
            if len(self._fragments) > self.max_bytes:
                raise ProtocolError(f"a message of more than {self.max_bytes} bytes", CLOSE_TOO_BIG)
            if fin:
                out.append((self._fragment_opcode, bytes(self._fragments)))
                self._fragments.clear()
                self._fragment_opcode = None

    def _next_frame(self) -> tuple[bool, int, bytes] | None:
        buf = self._buffer
        if len(buf) < 2:
            return None
        first, second = buf[0], buf[1]
        if first & 0x70:
            raise ProtocolError("reserved bits set (no extension was agreed)")
        if not second & 0x80:
            raise ProtocolError("an unmasked frame from a client")
        length, at = second & 0x7F, 2
        if length == 126:
            if len(buf) < 4:
                return None
            length, at = struct.unpack_from("!H", buf, 2)[0], 4
        elif length == 127:
            if len(buf) < 10:
                return None
            length, at = struct.unpack_from("!Q", buf, 2)[0], 10
        if length > self.max_bytes:
            raise ProtocolError(f"a frame of {length} bytes", CLOSE_TOO_BIG)
        if len(buf) < at + 4 + length:
            return None
        mask = bytes(buf[at:at + 4])
        data = bytes(buf[at + 4:at + 4 + length])
        del buf[:at + 4 + length]
        if length:  # unmask: XOR with the key repeated, as one big integer (no per-byte Python loop)
            key = (mask * (length // 4 + 1))[:length]
            data = (int.from_bytes(data, "little") ^ int.from_bytes(key, "little")).to_bytes(length, "little")
        return bool(first & 0x80), first & 0x0F, data


# ------------------------------------------------------------------ Foxglove's messages (docs/spec.md)
def text(obj: dict) -> bytes:
    """A JSON message as one text frame."""
    return frame(OP_TEXT, json.dumps(obj, separators=(",", ":")).encode())


def server_info(name: str, session_id: str) -> bytes:
    # no capability: a client may subscribe and nothing else (no publishing, parameters, services, graph, assets)
    return text({"op": "serverInfo", "name": name, "capabilities": [], "supportedEncodings": [], "metadata": {},
                 "sessionId": session_id})


def advertise(channels: list[dict]) -> bytes:
    """``channels``: [{"id", "topic", "encoding", "schemaName", "schema", "schemaEncoding"}]."""
    return text({"op": "advertise", "channels": channels})


def status(level: int, message: str) -> bytes:
    return text({"op": "status", "level": level, "message": message})


def message_data(subscription_id: int, log_time_ns: int, payload: bytes) -> bytes:
    """One record on a subscription, as one binary frame: opcode 0x01, the subscription id (uint32), the log
    time (uint64 ns), little-endian, then the record's bytes."""
    return frame_header(OP_BINARY, 13 + len(payload)) + _MESSAGE_DATA_HEADER.pack(
        MESSAGE_DATA, subscription_id, log_time_ns) + payload
