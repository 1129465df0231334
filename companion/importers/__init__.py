"""``companion import``: other autopilots' flight logs into the service's own log layout.

A PX4 ULog, an ArduPilot DataFlash ``.bin`` or a MAVLink ``.tlog`` becomes an MCAP with the raw MAVLink
frames on ``/mavlink/in`` as that autopilot would have streamed them to the service (so that ``replay``,
``review``, ``calibrate`` and ``log info`` work on it unchanged), the autopilot's own wind estimate on
``/autopilot/wind``, and metadata: the source file and its SHA-256, autopilot, firmware, vehicle type and
every parameter. A truncated or corrupt log is imported up to the damage, and the result says where.
"""

from __future__ import annotations

from pathlib import Path

from companion.importers.sink import ImportError_, ImportResult, NotALog

ULOG_MAGIC = b"ULog\x01\x12\x35"
DATAFLASH_MAGIC = b"\xa3\x95"


def detect(path: str | Path) -> str:
    """"ulog", "dataflash" or "tlog" from the file's first bytes; NotALog for anything else."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise NotALog(f"{path}: cannot read: {exc.strerror or exc}") from None
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head.startswith(DATAFLASH_MAGIC) and len(head) > 3:
        return "dataflash"
    # a tlog: each frame is preceded by its 8-byte big-endian unix time in microseconds
    if len(head) > 9 and head[8] in (0xFE, 0xFD):
        t_us = int.from_bytes(head[:8], "big")
        if 946_684_800_000_000 <= t_us <= 4_102_444_800_000_000:  # 2000..2100
            return "tlog"
    raise NotALog(f"{path}: not a PX4 ULog, an ArduPilot DataFlash log or a MAVLink tlog "
                  f"(first bytes {head[:8].hex(' ') or 'none: the file is empty'})")


def import_log(path: str | Path, out: str | Path, progress: bool = False) -> ImportResult:
    kind = detect(path)
    if kind == "ulog":
        from companion.importers.px4_ulog import import_ulog
        return import_ulog(Path(path), Path(out), progress)
    from companion.importers.ardupilot import import_dataflash, import_tlog
    if kind == "dataflash":
        return import_dataflash(Path(path), Path(out), progress)
    return import_tlog(Path(path), Path(out), progress)


__all__ = ["ImportError_", "ImportResult", "NotALog", "detect", "import_log"]
