"""The output side of every importer: the service's log layout, written in the order the frames would
have reached the service.

Each importer hands over one iterator per stream, each of (vehicle boot time in us, pymavlink message)
in its own time order; they are merged by time and packed with one sequence counter, as one link would
carry them. The log time of a frame is the vehicle time on the UTC clock where the log gives the offset
(GPS time), else the boot time itself.
"""

from __future__ import annotations

import hashlib
import heapq
import math
import os
import sys
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion import __version__  # noqa: E402
from companion.logs.channels import CHANNELS, timestamp  # noqa: E402
from companion.logs.writer import JsonMcapWriter  # noqa: E402


class ImportError_(Exception):
    """A log that cannot be imported at all (its header or its first records are unreadable)."""


class NotALog(ImportError_):
    """The file is none of the formats ``companion import`` reads."""


@dataclass
class ImportResult:
    source: str
    out: str
    format: str
    autopilot: str
    frames: Counter = field(default_factory=Counter)  # MAVLink message name -> frames written
    autopilot_wind: int = 0
    duration_s: float = 0.0
    damage: str = ""  # where a truncated or corrupt log stopped being readable, "" for a whole one
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        frames = ", ".join(f"{k} {v}" for k, v in sorted(self.frames.items()))
        lines = [f"{self.source}: {self.format} ({self.autopilot}), {self.duration_s:.1f} s -> {self.out}",
                 f"  frames on /mavlink/in: {frames or 'none'}",
                 f"  autopilot wind estimates on /autopilot/wind: {self.autopilot_wind}"]
        lines += [f"  note: {n}" for n in self.notes]
        if self.damage:
            lines.append(f"  DAMAGED: {self.damage}")
        return "\n".join(lines)


U16_MAX = 65535


def u16(x) -> int:
    """A MAVLink uint16 field from a float: clamped to [0, 65535], UINT16_MAX (unknown) for NaN."""
    x = float(x)
    return int(min(max(x, 0.0), U16_MAX)) if math.isfinite(x) else U16_MAX


def vehicle_heartbeat(mav_type: int, autopilot: int, armed: bool):
    """The autopilot's HEARTBEAT: custom mode, SAFETY_ARMED in base_mode and ACTIVE while armed, STANDBY
    while not."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(mav_type, autopilot, base, 0, status, 3)


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class ImportSink:
    """An MCAP in the service's layout, plus the metadata of the import."""

    def __init__(self, out: Path, source: Path, fmt: str, autopilot: str):
        out.parent.mkdir(parents=True, exist_ok=True)
        self.writer = JsonMcapWriter(out, profile="companion-wind")
        for topic, (schema_name, schema) in CHANNELS.items():
            if schema is None:
                self.writer.add_raw_channel(topic, "mavlink2", schema_name)
            else:
                self.writer.add_channel(topic, schema_name, schema)
        self.result = ImportResult(str(source), str(out), fmt, autopilot)
        self.source = source
        self.utc_offset_us = 0
        self._packers: dict[tuple[int, int], mavlink.MAVLink] = {}
        self.first_us: int | None = None
        self.last_us: int | None = None

    def log_ns(self, t_us: int) -> int:
        return (int(t_us) + self.utc_offset_us) * 1000

    def write_streams(self, streams: Iterable[Iterator[tuple[int, int, int, object]]], progress: bool = False) -> None:
        """Merge the streams, each of (t_us, sysid, compid, message), by time and write the frames."""
        n = 0
        for t_us, sysid, compid, msg in heapq.merge(*streams, key=lambda item: item[0]):
            packer = self._packers.get((sysid, compid))
            if packer is None:
                packer = self._packers[(sysid, compid)] = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            self.writer.write_bytes("/mavlink/in", self.log_ns(t_us), bytes(msg.pack(packer)))
            self.result.frames[msg.get_type()] += 1
            self.first_us = t_us if self.first_us is None else self.first_us
            self.last_us = t_us
            n += 1
            if progress and n % 50000 == 0:
                print(f"\rimport: {n} frames", end="", file=sys.stderr, flush=True)
        if progress and n >= 50000:
            print(file=sys.stderr)

    def autopilot_wind(self, t_us: int, wind_ne: tuple[float, float], var_ne: tuple[float, float] | None,
                       source: str) -> None:
        """The autopilot's own horizontal wind (the direction the air moves toward, NED) at vehicle time."""
        self.autopilot_wind_at_ns(self.log_ns(t_us), wind_ne, var_ne, source, t_us * 1e-6)

    def autopilot_wind_at_ns(self, log_ns: int, wind_ne: tuple[float, float], var_ne: tuple[float, float] | None,
                             source: str, vehicle_t_s: float | None = None) -> None:
        sigma = [math.sqrt(v) if v is not None and v >= 0 else math.nan for v in (var_ne or (None, None))]
        self.writer.write("/autopilot/wind", log_ns, {
            "timestamp": timestamp(log_ns * 1e-9 if vehicle_t_s is None else vehicle_t_s),
            "wind_ned_mps": [float(wind_ne[0]), float(wind_ne[1]), math.nan],
            "sigma_ned_mps": sigma + [math.nan], "source": source})
        self.result.autopilot_wind += 1

    def finish(self, info: dict[str, str], parameters: dict[str, float]) -> ImportResult:
        r = self.result
        if self.first_us is not None:
            r.duration_s = (self.last_us - self.first_us) * 1e-6
        meta = {"source": str(self.source), "source_name": self.source.name, "sha256": sha256_of(self.source),
                "format": r.format, "autopilot": r.autopilot, "utc_offset_us": str(self.utc_offset_us),
                "imported_by": f"companion-wind {__version__}", "damage": r.damage or "none",
                "notes": " | ".join(r.notes)}
        meta.update({k: str(v) for k, v in info.items()})
        self.writer.add_metadata("import", meta)
        self.writer.add_metadata("parameters", {k: repr(float(v)) if isinstance(v, float) else str(v)
                                                for k, v in sorted(parameters.items())})
        self.writer.add_metadata("software", {"name": "companion-wind", "version": __version__})
        self.writer.close()
        return r
