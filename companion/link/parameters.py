"""Reading an autopilot's parameters over MAVLink, read only (the parameter protocol's PARAM_REQUEST_LIST,
PARAM_VALUE and PARAM_REQUEST_READ; nothing is ever set).

PARAM_VALUE carries every value in a float field. PX4 puts an integer parameter's bytes there as they
are (the protocol's "bytewise" encoding); ArduPilot casts it to float. Both are read back to the number
the autopilot holds.
"""

from __future__ import annotations

import asyncio
import os
import struct
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.ingest import FrameParser  # noqa: E402
from companion.link.transport import Link  # noqa: E402

_INT_TYPES = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
              mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
              mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}


class ParameterError(Exception):
    pass


def decode_value(msg, bytewise: bool) -> float | int:
    """The parameter's value: an integer type's bytes reinterpreted (``bytewise``, PX4) or cast back."""
    fmt = _INT_TYPES.get(int(msg.param_type))
    if fmt is None:
        return float(msg.param_value)
    if not bytewise:
        return int(round(msg.param_value))
    # the wire's own bytes (param_value is the payload's first field): a float round trip would quieten a
    # signalling-NaN pattern and change the integer
    buf = bytes(msg.get_msgbuf() or b"")
    start = {0xFD: 10, 0xFE: 6}.get(buf[0]) if buf else None  # MAVLink 2 or 1 header length
    if start is None:
        raw = struct.pack("<f", msg.param_value)
    else:
        raw = buf[start:start + buf[1]][:4].ljust(4, b"\0")  # MAVLink 2 drops trailing zero bytes
    return struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0]


def encode_value(value: float | int, param_type: int, bytewise: bool) -> float:
    """The float field a PARAM_VALUE carries for ``value`` (the inverse of decode_value; for the SITL)."""
    fmt = _INT_TYPES.get(param_type)
    if fmt is None:
        return float(value)
    if not bytewise:
        return float(int(value))
    raw = struct.pack(fmt, int(value)).ljust(4, b"\0")
    return struct.unpack("<f", raw)[0]


class ParameterSet:
    """The PARAM_VALUE answers of one component, with what is still missing."""

    def __init__(self, bytewise: bool):
        self.bytewise = bytewise
        self.count: int | None = None
        self.values: dict[str, float | int] = {}
        self._indices: set[int] = set()

    def add(self, msg) -> None:
        name = msg.param_id.rstrip("\0") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\0")
        self.values[name] = decode_value(msg, self.bytewise)
        self.count = int(msg.param_count)
        if msg.param_index != 0xFFFF:
            self._indices.add(int(msg.param_index))

    def missing(self) -> list[int]:
        if self.count is None:
            return []
        return sorted(set(range(self.count)) - self._indices)

    @property
    def complete(self) -> bool:
        return self.count is not None and not self.missing()


async def fetch_parameters(url: str, timeout_s: float = 30.0, sysid: int = 0, compid: int = 1,
                           own=(255, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)) -> tuple[int, int, dict]:
    """(vehicle system id, HEARTBEAT autopilot, {name: value}) of the vehicle on ``url``: waits for its
    HEARTBEAT, asks for the whole list, then asks by index for what did not come, until complete or
    ``timeout_s``. Raises ParameterError with what is missing."""
    parser = FrameParser()
    heard: asyncio.Queue = asyncio.Queue()
    link = Link(url, lambda data: [heard.put_nowait(m) for m in parser.feed(data)])
    enc = mavlink.MAVLink(None, srcSystem=own[0], srcComponent=own[1])
    await link.start()
    deadline = time.monotonic() + timeout_s
    autopilot, params = None, None
    last_ask = 0.0
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            if autopilot is not None and time.monotonic() - last_ask > 1.0:
                _ask(link, enc, sysid, compid, params)
                last_ask = time.monotonic()
            try:
                msg = await asyncio.wait_for(heard.get(), timeout=min(left, 0.5))
            except asyncio.TimeoutError:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT" and autopilot is None and msg.get_srcComponent() == compid and \
                    msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and (sysid in (0, msg.get_srcSystem())):
                sysid, autopilot = msg.get_srcSystem(), int(msg.autopilot)
                params = ParameterSet(bytewise=autopilot == mavlink.MAV_AUTOPILOT_PX4)
                _ask(link, enc, sysid, compid, None)
                last_ask = time.monotonic()
            elif kind == "PARAM_VALUE" and params is not None and msg.get_srcSystem() == sysid and \
                    msg.get_srcComponent() == compid:
                params.add(msg)
                if params.complete:
                    return sysid, autopilot, params.values
    finally:
        await link.close()
    if autopilot is None:
        raise ParameterError(f"no vehicle HEARTBEAT on {url} in {timeout_s:g} s")
    got = len(params.values)
    raise ParameterError(f"{got} of {params.count if params.count is not None else '?'} parameters in "
                         f"{timeout_s:g} s (missing indices {params.missing()[:10]}...)")


def _ask(link: Link, enc, sysid: int, compid: int, params: ParameterSet | None) -> None:
    """The whole list first; then the missing ones by index (a few at a time, as ground stations do)."""
    if params is None or params.count is None:
        msgs = [enc.param_request_list_encode(sysid, compid)]
    else:
        msgs = [enc.param_request_read_encode(sysid, compid, b"", index) for index in params.missing()[:20]]
    for m in msgs:
        link.send(bytes(m.pack(enc)))
        enc.seq = (enc.seq + 1) % 256
