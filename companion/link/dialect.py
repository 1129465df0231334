"""The MAVLink messages the service reads beyond pymavlink's common dialect, registered with it.

- ESC_STATUS (291) is in MAVLink's common.xml (PX4 streams it), but not in the common.xml pymavlink
  2.4.50 ships: without it, PX4's ESC telemetry would arrive as an unknown message, its CRC unchecked.
- ESC_TELEMETRY_1_TO_4 ... (11030-11032) are ArduPilot's (ardupilotmega.xml), which the service's common
  parser does not know otherwise.

Importing the module registers them in ``pymavlink.dialects.v20.common``'s map of message ids (the
parser's), which changes nothing for the ids the dialect already has.
"""

from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

MSG_ID_ESC_STATUS = 291
# ArduPilot's ESC telemetry, four ESCs a message: ESCs 1-4, 5-8, 9-12
ESC_TELEMETRY_MESSAGES = ("ESC_TELEMETRY_1_TO_4", "ESC_TELEMETRY_5_TO_8", "ESC_TELEMETRY_9_TO_12")

# ESC_STATUS as common.xml defines it, in wire order (largest type first): (type, name, array length)
_ESC_STATUS_WIRE = (("uint64_t", "time_usec", 0), ("int32_t", "rpm", 4), ("float", "voltage", 4),
                    ("float", "current", 4), ("uint8_t", "index", 0))


def crc_extra(name: str, wire_fields) -> int:
    """The CRC_EXTRA byte of a message: MCRF4XX over its name and its fields' types, names and array
    lengths in wire order, folded to a byte (MAVLink's serialization spec; pymavlink's mavparse)."""
    crc = x25crc()
    crc.accumulate_str(name + " ")
    for kind, field, length in wire_fields:
        crc.accumulate_str(kind + " ")
        crc.accumulate_str(field + " ")
        if length:
            crc.accumulate([length])
    return (crc.crc & 0xFF) ^ (crc.crc >> 8)


class MAVLink_esc_status_message(mavlink.MAVLink_message):
    """ESC_STATUS (291): four ESCs from ``index``: rpm (negative in reverse), voltage (V), current (A);
    ``time_usec`` since boot or UTC, told by magnitude."""

    id = MSG_ID_ESC_STATUS
    msgname = "ESC_STATUS"
    fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: dict = {}
    fieldenums_by_name: dict = {}
    fieldunits_by_name = {"time_usec": "us", "rpm": "rpm", "voltage": "V", "current": "A"}
    native_format = bytearray(b"<Qiff" + b"B")
    orders = [4, 0, 1, 2, 3]
    lengths = [1, 4, 4, 4, 1]
    array_lengths = [0, 4, 4, 4, 0]
    crc_extra = crc_extra("ESC_STATUS", _ESC_STATUS_WIRE)
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = None
    instance_offset = -1

    def __init__(self, index, time_usec, rpm, voltage, current):
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.index, self.time_usec, self.rpm, self.voltage, self.current = index, time_usec, rpm, voltage, current

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(
            self.time_usec, *self.rpm, *self.voltage, *self.current, self.index), force_mavlink1=force_mavlink1)


def _register() -> None:
    mavlink.mavlink_map.setdefault(MSG_ID_ESC_STATUS, MAVLink_esc_status_message)
    for name in ESC_TELEMETRY_MESSAGES:
        mid = getattr(ardupilotmega, f"MAVLINK_MSG_ID_{name}")
        mavlink.mavlink_map.setdefault(mid, ardupilotmega.mavlink_map[mid])


_register()


def message_id(name: str) -> int:
    """The id of a message the service knows: common's, or one registered here."""
    if name == "ESC_STATUS":
        return MSG_ID_ESC_STATUS
    return getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None) or getattr(ardupilotmega, f"MAVLINK_MSG_ID_{name}")
