"""One flight of a batch, as a worker runs it: imported (a PX4 ULog, an ArduPilot DataFlash log or a
MAVLink tlog; a service log as it is), replayed with the fleet's config, reviewed, and summarised into
one row of the fleet table.

A flight is keyed by the SHA-256 of its file and by the settings (the config's text, the software's
version): its directory under the batch's output is named by that key, and ``summary.json`` there,
written last and whole, marks it done. A re-run finds it and does nothing; a changed config (an
airframe from a new calibration) makes a new key, so the flights it affects are done again.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from companion import __version__
from companion.importers.sink import sha256_of

SERVICE_LOG_MAGIC = b"\x89MCAP0\r\n"
_ORIGIN = re.compile(r"NED origin at ([-0-9.]+), ([-0-9.]+), ([-0-9.]+) m")
UTC_FROM_NS = 946_684_800 * 10**9  # 2000-01-01: an earlier log time is a boot clock's, not UTC
_VEHICLE = re.compile(r"vehicle is system (\d+) \((\w+) profile\)")

# the fleet table's columns, in order (table.py writes them; docs/fleet.md says what each holds)
COLUMNS = ("flight", "vehicle", "file", "format", "autopilot", "system_id", "start_utc", "latitude_deg",
           "longitude_deg", "altitude_m", "airborne_s", "wind_valid_share", "wind_mean_n_mps", "wind_mean_e_mps",
           "wind_mean_d_mps", "wind_mean_speed_mps", "wind_mean_from_deg", "wind_max_speed_mps",
           "gust_std_mps", "nis_accel_mean", "rejections", "estimator_resets", "calib_thrust_scale",
           "calib_drag_5mps_n", "calib_residual_mps2", "calib_note", "damage", "key")


@dataclass(frozen=True)
class BatchSettings:
    """What the flights of a batch are run with: the service config's TOML text ("" for the defaults), a
    vehicle's own where one is given (``vehicle_configs``: (vehicle, TOML text); a flight's vehicle is the
    folder its log is in), whether each flight's own review report is made, and whether each flight is
    calibrated on its own (its thrust scale, drag and residual: the fleet's calibration over time)."""

    config_text: str = ""
    review: bool = True
    vehicle_configs: tuple[tuple[str, str], ...] = ()
    calibrate: bool = True

    def for_vehicle(self, vehicle: str) -> BatchSettings:
        """The settings of one vehicle's flights: its own config where it has one."""
        text = dict(self.vehicle_configs).get(vehicle, self.config_text)
        return BatchSettings(config_text=text, review=self.review, calibrate=self.calibrate)

    def digest(self) -> str:
        text = f"{__version__}\0{int(self.review)}\0{int(self.calibrate)}\0{self.config_text}"
        return hashlib.sha256(text.encode()).hexdigest()


def flight_key(path: str | Path, settings: BatchSettings) -> str:
    """The flight's content hash and the settings': the name of its directory in the batch."""
    return f"{sha256_of(Path(path))[:16]}-{settings.digest()[:8]}"


def done_summary(flight_dir: Path) -> dict | None:
    """The row of a flight done before (its ``summary.json``), or None."""
    try:
        return json.loads((flight_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None


def run_flight(path: str, flight_dir: str, settings: BatchSettings, vehicle: str = "") -> dict:
    """Import, replay, review and summarise one flight into ``flight_dir``; its row of the fleet table.
    Raises (with the file named) where the flight cannot be read: the engine reports it, the batch goes on."""
    from companion.analysis.replay import replay
    from companion.analysis.review import FlightLog, _plain, review_log, summarise

    src = Path(path)
    out = Path(flight_dir)
    out.mkdir(parents=True, exist_ok=True)
    with src.open("rb") as fh:
        head = fh.read(8)
    meta: dict[str, str] = {}
    if head == SERVICE_LOG_MAGIC:
        fmt, frames = "companion", src
    else:
        from companion.importers import import_log

        frames = out / "imported.mcap"
        result = import_log(src, frames)
        fmt = result.format
        meta = {"autopilot": result.autopilot, "damage": result.damage}
    cfg = flight_config(settings.config_text, frames if fmt != "companion" else None)
    replayed = out / "replayed.mcap"
    rep = replay(str(frames), str(replayed), cfg, settings.config_text, progress=False)
    log = FlightLog.read([str(replayed)])
    if settings.review and len(log.wind_t):  # a flight that never left the ground has no wind to review
        summary = review_log(log, str(out / "review"))
    else:
        summary = summarise(log)
    row = _row(src, fmt, meta, summary, rep, vehicle or src.parent.name)
    row["key"] = out.name
    row["profile"] = wind_profile(log)
    if settings.calibrate and len(log.wind_t):
        from companion.analysis.calibrate_fleet import fit_flight

        fit = fit_flight(str(replayed), cfg.airframe, cfg.estimator.ukf_config().noise, link=cfg.link)
        row.update(calib_thrust_scale=_finite(fit.thrust_scale), calib_drag_5mps_n=_finite(fit.drag_n),
                   calib_residual_mps2=_finite(fit.residual_mps2), calib_note=fit.error)
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(_plain(row), indent=1, allow_nan=False))
    os.replace(tmp, out / "summary.json")
    return row


PROFILE_BIN_M = 5.0


def wind_profile(log) -> list[list[float]]:
    """The valid horizontal wind speed against the height above the flight's origin (its first fix), in
    PROFILE_BIN_M bins: [[height of the bin's middle m, mean speed m/s, samples], ...], lowest first (for
    the fleet page's profile, pooled over flights by their samples)."""
    import numpy as np

    if not len(log.wind_t) or not len(log.est_t):
        return []
    speed = np.hypot(log.wind[:, 0], log.wind[:, 1])
    height = np.interp(log.wind_t, log.est_t, -log.pos_ned[:, 2])
    ok = log.wind_valid & np.isfinite(speed) & np.isfinite(height)
    if not ok.any():
        return []
    b = np.floor(height[ok] / PROFILE_BIN_M).astype(int)
    out = []
    for k in np.unique(b):
        sel = speed[ok][b == k]
        out.append([float((k + 0.5) * PROFILE_BIN_M), float(sel.mean()), int(sel.size)])
    return out


def flight_config(config_text: str, imported: Path | None):
    """The service config a flight is replayed with: ``config_text`` (the defaults where empty) and, for a
    log imported from an autopilot's own (``imported``), the motor outputs the import found in its
    parameters (PX4's PWM_MAIN_FUNCn, ArduPilot's SERVOn_FUNCTION) and the vehicle's system id learned
    from its HEARTBEAT, as ``companion import`` prints them for the operator to set by hand."""
    from companion import config_tables as ct
    from companion.logs.reader import read_metadata
    from companion.service.config import config_from_table

    data = ct.parse_toml(config_text, "batch config") if config_text else {}
    if imported is not None:
        meta = read_metadata(str(imported)).get("import", {})
        link = dict(data.get("link", {}))
        link["vehicle_sysid"] = 0
        link.pop("connect", None)
        if meta.get("motor_outputs"):
            link["motor_port"] = int(meta["motor_port"])
            link["motor_outputs"] = [int(c) for c in meta["motor_outputs"].strip("[]").split(",")]
        data["link"] = link
    data.pop("logging", None)
    return config_from_table(data, "batch config" + (f" + {Path(imported).name}'s outputs" if imported else ""))


def _finite(v):
    return v if isinstance(v, (int, float)) and math.isfinite(v) else None


def _row(src: Path, fmt: str, meta: dict, s: dict, rep: dict, vehicle: str) -> dict:
    w = s.get("wind") or {}
    mean = w.get("mean_ned_mps") or [None, None, None]
    events = [e["text"] for e in s.get("events", [])]
    origin = next((m.groups() for m in map(_ORIGIN.search, events) if m), (None, None, None))
    system = next((m.groups() for m in map(_VEHICLE.search, events) if m), (None, meta.get("autopilot")))
    start = s.get("start_log_ns")
    counters = s.get("estimator_counters") or {}
    return {
        "flight": src.stem, "vehicle": vehicle, "file": str(src), "format": fmt,
        "autopilot": meta.get("autopilot") or system[1] or "", "system_id": int(system[0]) if system[0] else None,
        # a log on the vehicle's boot clock (no GPS time in it) has no start time to give
        "start_utc": datetime.fromtimestamp(start / 1e9, timezone.utc).isoformat() if start and start > UTC_FROM_NS
        else None,
        "latitude_deg": float(origin[0]) if origin[0] else None,
        "longitude_deg": float(origin[1]) if origin[1] else None,
        "altitude_m": float(origin[2]) if origin[2] else None,
        "airborne_s": _finite(s.get("duration_s")), "wind_valid_share": _finite(w.get("valid_share")),
        "wind_mean_n_mps": _finite(mean[0]), "wind_mean_e_mps": _finite(mean[1]), "wind_mean_d_mps": _finite(mean[2]),
        "wind_mean_speed_mps": _finite(w.get("mean_speed_horizontal_mps")),
        "wind_mean_from_deg": _finite(w.get("mean_direction_from_deg")),
        "wind_max_speed_mps": _finite(w.get("max_speed_horizontal_mps")),
        "gust_std_mps": _finite(w.get("gust_std_horizontal_mps")),
        "nis_accel_mean": _finite((s.get("nis") or {}).get("accel", {}).get("mean")),
        "rejections": int(sum((s.get("rejections") or {}).values())),
        "estimator_resets": int(sum(v for k, v in counters.items() if k.startswith("reset_"))),
        "calib_thrust_scale": None, "calib_drag_5mps_n": None, "calib_residual_mps2": None, "calib_note": "",
        "damage": meta.get("damage") or rep.get("truncated") or "",
    }
