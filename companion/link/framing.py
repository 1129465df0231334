"""MAVLink framing: a byte stream into pymavlink messages, with a fast path for the frames a vehicle sends most.

pymavlink's own parser (``MAVLink.parse_buffer``) takes about 15 us a frame here. About 4 us of that is its
byte-at-a-time state machine, which runs twice per datagram, and the rest is a decode that handles every
case generically. A datagram from the vehicle is nearly always whole MAVLink 2 frames from its first byte.
FrameParser decodes those itself: header, CRC with CRC_EXTRA, the payload padded where MAVLink 2 truncated
its trailing zeros, and the fields in the message's order. It builds the same message objects pymavlink
would (the same fields, ``_msgbuf``, ``_payload``, ``_crc``, ``_header``, ``_signed``). Anything else goes
to pymavlink's parser unchanged, and so does everything from the first byte the fast path does not take on:

- bytes left over from an earlier read;
- MAVLink 1;
- an unknown incompat flag;
- a frame cut short, a bad CRC, an unknown message id.

A bad frame therefore becomes pymavlink's BAD_DATA with pymavlink's reason, as before.
``tests/test_framing.py`` checks the two give the same messages on whole flights and on corrupted streams.
"""

from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator import mavcrc  # noqa: E402

import companion.link.dialect  # noqa: E402,F401  (registers the ESC messages before the specs are read)

_MAGIC_V2 = 0xFD
_HEADER_V2 = 10
_MAGIC_V1 = 0xFE
_HEADER_V1 = 6
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
_HEADER = struct.Struct("<BBBBBBBHB")  # pymavlink's mav20_unpacker: magic .. msgid low 16 bits, high 8 bits
_CRC = struct.Struct("<H")
_NOT_SEEN = object()  # a message id not looked up yet (None: looked up, not in the dialect)


def _crc16(buf, crc_extra: int) -> int:
    """CRC-16/MCRF4XX over ``buf`` then the CRC_EXTRA byte (MAVLink's serialization spec)."""
    if mavcrc.mcrf4xx is not None:
        return mavcrc.mcrf4xx(bytes((crc_extra,)), mavcrc.mcrf4xx(bytes(buf), 0xFFFF))
    return mavcrc.x25crc(bytes(buf) + bytes((crc_extra,))).crc


class _Spec:
    """What decoding one message type takes, made once: pymavlink's unpacker, and where each field (in the
    message's field order) sits among the unpacked wire values: one value, or ``length`` of them as a list
    (an array); ``strings``: the fields of type char, whose trailing NULs pymavlink strips."""

    __slots__ = ("msgtype", "unpacker", "size", "order", "fields", "strings", "crc_extra")

    def __init__(self, msgtype):
        self.msgtype = msgtype
        self.unpacker = msgtype.unpacker
        self.size = msgtype.unpacker.size
        self.crc_extra = msgtype.crc_extra
        lengths = msgtype.lengths
        if sum(lengths) == len(lengths):  # no arrays: one wire value a field (pymavlink's first branch)
            self.order = tuple(msgtype.orders)
            self.fields = None
        else:
            self.order = None
            self.fields = tuple((sum(lengths[:k]), lengths[k]) for k in msgtype.orders)
        self.strings = tuple(i for i, kind in enumerate(msgtype.fieldtypes) if kind == "char")


class FrameParser:
    """MAVLink 2 (and 1) framing; one datagram may hold several frames, a frame may span reads."""

    def __init__(self):
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self._specs: dict[int, _Spec | None] = {}

    def feed(self, data: bytes) -> list:
        mav = self.mav
        if not data or data[0] != _MAGIC_V2 or mav.buf_len():
            return self._pymavlink(data)
        out = []
        at, n = 0, len(data)
        while at < n:
            m, end = self._frame(data, at, n)
            if m is None:
                break
            out.append(m)
            at = end
        mav.total_packets_received += len(out)
        mav.total_bytes_received += at
        if at < n:
            out += self._pymavlink(data[at:] if at else data)
        return out

    def feed_only(self, data: bytes, message_ids: frozenset) -> list:
        """``feed`` for a reader that wants some messages only (an analysis pass over a log). A datagram that is
        exactly one frame of another id, with no frame pending from an earlier read, is not decoded (most of a
        log's frames: the IMU's); the rest is fed, and what it gives is kept where its id is wanted. The
        messages are feed's, less the unwanted ones (BAD_DATA among them)."""
        n = len(data)
        if n >= 8 and not self.mav.buf_len():
            magic = data[0]
            if magic == _MAGIC_V2 and n >= _HEADER_V2:
                whole = n == _HEADER_V2 + data[1] + 2 + (_SIGNATURE if data[2] & mavlink.MAVLINK_IFLAG_SIGNED else 0)
                if whole and (data[7] | data[8] << 8 | data[9] << 16) not in message_ids:
                    return []
            elif magic == _MAGIC_V1 and n == _HEADER_V1 + data[1] + 2 and data[5] not in message_ids:
                return []
        return [m for m in self.feed(data) if m.get_msgId() in message_ids]

    def _pymavlink(self, data: bytes) -> list:
        try:
            return self.mav.parse_buffer(data) or []
        except Exception as exc:  # pymavlink raises plain exceptions on some malformed input
            return [mavlink.MAVLink_bad_data(bytearray(data), f"parser: {exc}")]

    def _frame(self, data: bytes, at: int, n: int):
        """(message, end) of the whole, valid MAVLink 2 frame at ``at``; (None, at) for pymavlink to take."""
        if data[at] != _MAGIC_V2 or n - at < _HEADER_V2 + 2:
            return None, at
        length, incompat = data[at + 1], data[at + 2]
        if incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return None, at
        signature = _SIGNATURE if incompat else 0
        crc_at = at + _HEADER_V2 + length
        end = crc_at + 2 + signature
        if end > n:
            return None, at
        _, _, _, compat, seq, src_system, src_component, id_low, id_high = _HEADER.unpack_from(data, at)
        msg_id = id_low | (id_high << 16)
        spec = self._specs.get(msg_id, _NOT_SEEN)
        if spec is _NOT_SEEN:
            msgtype = mavlink.mavlink_map.get(msg_id)
            spec = self._specs[msg_id] = _Spec(msgtype) if msgtype is not None else None
        if spec is None:
            return None, at
        crc = _CRC.unpack_from(data, crc_at)[0]
        if crc != _crc16(memoryview(data)[at + 1:crc_at], spec.crc_extra):
            return None, at
        msgbuf = bytearray(data[at:end])
        payload = data[at + _HEADER_V2:crc_at]
        if len(payload) < spec.size:
            payload += bytes(spec.size - len(payload))  # MAVLink 2 drops a payload's trailing zeros
        elif len(payload) > spec.size:
            payload = payload[:spec.size]
        wire = spec.unpacker.unpack(payload)
        if spec.order is not None:
            values = [wire[k] for k in spec.order]
        else:  # a char array is one wire value (bytes) of length 1 here, as in pymavlink
            values = [wire[tip] if n_values == 1 or isinstance(wire[tip], bytes) else list(wire[tip:tip + n_values])
                      for tip, n_values in spec.fields]
        for i in spec.strings:
            values[i] = values[i].rstrip(b"\x00")
        m = spec.msgtype(*values)
        m._signed = False  # as pymavlink without a key: signatures are the service's to check (link.signing)
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:-(2 + signature)]  # pymavlink's slice, kept as it is
        m._crc = crc
        m._header = mavlink.MAVLink_header(msg_id, incompat, compat, length, seq, src_system, src_component)
        return m, end
