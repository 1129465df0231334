"""The live view's wire (companion.logs.ws_protocol): RFC 6455's handshake and framing, Foxglove's messages."""

import json
import struct

import pytest

from companion.logs import ws_protocol as wire


def masked(opcode: int, payload: bytes, fin: bool = True, key: bytes | None = None) -> bytes:
    """A client's frame (RFC 6455 5.2): masked with a 4-byte key, as every client must (the RFC's example key
    unless given: the same bytes in every pytest worker)."""
    key = key or b"\x37\xfa\x21\x3d"
    n = len(payload)
    head = bytes(((0x80 if fin else 0) | opcode,))
    if n < 126:
        head += bytes((0x80 | n,))
    elif n < 65536:
        head += struct.pack("!BH", 0x80 | 126, n)
    else:
        head += struct.pack("!BQ", 0x80 | 127, n)
    return head + key + bytes(b ^ key[i % 4] for i, b in enumerate(payload))


def request(protocols: str = "foxglove.websocket.v1", key: str = "dGhlIHNhbXBsZSBub25jZQ==") -> bytes:
    return (f"GET / HTTP/1.1\r\nHost: localhost:8765\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {protocols}").encode()


def test_the_handshake_answers_as_rfc_6455_says():
    assert wire.accept_key("dGhlIHNhbXBsZSBub25jZQ==") == "s3pPLMBiTxaQ9kYGzzhZRbK+xOo="  # the RFC's example, 1.3
    assert wire.parse_upgrade_request(request()) == ("dGhlIHNhbXBsZSBub25jZQ==", "foxglove.websocket.v1")
    # Foxglove's clients offer the SDK's name first: the protocol of the spec is chosen where it is offered
    assert wire.parse_upgrade_request(request("foxglove.sdk.v1, foxglove.websocket.v1"))[1] == "foxglove.websocket.v1"
    assert wire.parse_upgrade_request(request("foxglove.sdk.v1"))[1] == "foxglove.sdk.v1"
    response = wire.upgrade_response("dGhlIHNhbXBsZSBub25jZQ==", "foxglove.websocket.v1").decode()
    assert response.startswith("HTTP/1.1 101 ") and "Sec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n" in response
    assert response.endswith("Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n")


@pytest.mark.parametrize("bad, said", [
    (request("chat"), "no Foxglove subprotocol"),
    (request(key="short"), "Sec-WebSocket-Key"),
    (request().replace(b"Upgrade: websocket", b"Upgrade: h2c"), "not a WebSocket upgrade"),
    (request().replace(b"GET", b"POST"), "not an HTTP GET"),
    (request().replace(b"Version: 13", b"Version: 8"), "version 13"),
])
def test_a_request_that_is_not_a_foxglove_client_is_refused_with_the_reason(bad, said):
    with pytest.raises(wire.ProtocolError, match=said):
        wire.parse_upgrade_request(bad)
    assert wire.refusal(said).startswith(b"HTTP/1.1 400 Bad Request\r\n")


@pytest.mark.parametrize("n, header_bytes", [(0, 2), (125, 2), (126, 4), (65535, 4), (65536, 10)])
def test_a_server_frame_carries_its_length_in_the_smallest_form(n, header_bytes):
    header = wire.frame_header(wire.OP_BINARY, n)
    assert len(header) == header_bytes and header[0] == 0x82 and not header[1] & 0x80  # FIN, binary, unmasked
    length = header[1] & 0x7F
    if header_bytes == 4:
        assert length == 126 and struct.unpack("!H", header[2:])[0] == n
    elif header_bytes == 10:
        assert length == 127 and struct.unpack("!Q", header[2:])[0] == n
    else:
        assert length == n


def test_message_data_is_foxglove_s_binary_message():
    payload = b'{"wind":1}'
    data = wire.message_data(7, 1_700_000_000_123_456_789, payload)
    assert data[:2] == bytes((0x82, 13 + len(payload)))
    op, sid, t = struct.unpack("<BIQ", data[2:15])
    assert (op, sid, t, data[15:]) == (0x01, 7, 1_700_000_000_123_456_789, payload)
    info = json.loads(wire.server_info("x", "1")[2:])
    assert info["op"] == "serverInfo" and info["capabilities"] == []


def test_the_reader_unmasks_reassembles_and_passes_control_frames_between_fragments():
    reader = wire.FrameReader()
    big = json.dumps({"op": "subscribe", "subscriptions": [{"id": k, "channelId": 1} for k in range(3000)]}).encode()
    stream = (masked(wire.OP_TEXT, b'{"op":"sub', fin=False) + masked(wire.OP_PING, b"hi")
              + masked(wire.OP_CONTINUATION, b'scribe"}') + masked(wire.OP_TEXT, big) + masked(wire.OP_TEXT, b""))
    got = []
    for k in range(0, len(stream), 7):  # a byte stream cut anywhere
        got += reader.feed(stream[k:k + 7])
    assert got == [(wire.OP_PING, b"hi"), (wire.OP_TEXT, b'{"op":"subscribe"}'), (wire.OP_TEXT, big),
                   (wire.OP_TEXT, b"")]
    assert len(big) > 65535  # the 64-bit length form too


@pytest.mark.parametrize("frames, said", [
    (b"\x81\x02hi", "unmasked"),
    (masked(wire.OP_CONTINUATION, b"x"), "nothing to continue"),
    (masked(wire.OP_TEXT, b"a", fin=False) + masked(wire.OP_TEXT, b"b"), "inside a fragmented"),
    (masked(0x3, b"x"), "reserved opcode"),
    (masked(wire.OP_PING, b"x", fin=False), "control frame"),
    (bytes((0xC1,)) + masked(wire.OP_TEXT, b"x")[1:], "reserved bits"),
], ids=["unmasked", "continuation", "interleaved", "opcode", "control", "rsv"])
def test_the_reader_refuses_what_breaks_rfc_6455(frames, said):
    with pytest.raises(wire.ProtocolError, match=said):
        wire.FrameReader().feed(frames)


def test_the_reader_refuses_a_message_above_its_limit_before_reading_it():
    reader = wire.FrameReader(max_bytes=1000)
    with pytest.raises(wire.ProtocolError) as caught:
        reader.feed(masked(wire.OP_BINARY, b"x" * 1001)[:20])  # the header says enough
    assert caught.value.code == wire.CLOSE_TOO_BIG
    reader = wire.FrameReader(max_bytes=1000)
    with pytest.raises(wire.ProtocolError):
        reader.feed(masked(wire.OP_TEXT, b"x" * 600, fin=False) + masked(wire.OP_CONTINUATION, b"x" * 600))
