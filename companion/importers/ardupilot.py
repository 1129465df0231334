"""ArduPilot DataFlash ``.bin`` and MAVLink ``.tlog`` -> the service's log layout.

DataFlash (read with pymavlink's DFReader): the frames are built as ArduPilot's GCS_MAVLink sends them,
from the log's messages (field names and units from ArduPilot's LogStructure.h; logs before 3.4 carry
``TimeMS`` where later ones carry ``TimeUS``, and their GPS has the boot time in ``T``):
- HIGHRES_IMU from IMU instance 0 (AccX/Y/Z m/s^2, GyrX/Y/Z rad/s, body FRD), as 4.6 streams it: not
  bias-corrected (ArduPilot's EKF keeps the bias to itself) and at the logged rate;
- GPS_RAW_INT from GPS instance 0 (Status is the GPS_FIX_TYPE; HDop; Lat/Lng deg; Alt m MSL; Spd m/s;
  GCrs deg; accuracies from GPA where logged). ArduPilot stamps the live GPS_RAW_INT with its UTC
  estimate (AP_GPS::time_epoch_usec); the import stamps it with the boot time of the fix, the time base
  the service reads today (vehicle-interface.md; issue 15 handles the UTC stamp live);
- SERVO_OUTPUT_RAW from RCOU (C1..C14 or Ch1..Ch14, us), port 0;
- ATTITUDE_QUATERNION from ATT (Roll, Pitch, Yaw in degrees, ZYX);
- BATTERY_STATUS from BAT (Volt, Curr, CurrTot) or, before 3.4, CURR (Volt in cV, Curr in cA);
- LOCAL_POSITION_NED from the EKF's first core (XKF1, NKF1, or EKF1 before 3.4: PN, PE, PD m, VN, VE,
  VD m/s): the autopilot's own position and velocity, for comparison;
- HEARTBEAT (1 Hz and on change) with SAFETY_ARMED from EV 10/11/15 (armed, disarmed, auto-armed) or
  ARM; EXTENDED_SYS_STATE from EV 18 (LAND_COMPLETE: on ground) and 28 (NOT_LANDED: in air).
The EKF's wind (NKF2/XKF2 VWN, VWE; EKF2 before 3.4) goes to ``/autopilot/wind``.

tlog: the frames the ground station received, with its receive times; the vehicle's frames are copied
byte for byte, WIND (ArduPilot) or WIND_COV (PX4) also go to ``/autopilot/wind``, PARAM_VALUE to the
parameters.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from companion.importers.sink import U16_MAX, ImportError_, ImportResult, ImportSink, mavlink, u16, vehicle_heartbeat

EV_ARMED, EV_DISARMED, EV_AUTO_ARMED, EV_LAND_COMPLETE, EV_NOT_LANDED = 10, 11, 15, 18, 28  # AP_Logger LogEvent


def _columns(m):
    """The record's field names (its format's): asking DFReader for an absent field raises AttributeError inside
    it, which costs more than reading a present one, on every record."""
    return m.fmt.colhash


def _boot_us(m) -> int | None:
    """The record's boot time in us: TimeUS, else a GPS's T (ms), else TimeMS (ms; a GPS's TimeMS is
    its week milliseconds, not the boot clock)."""
    columns = _columns(m)
    for name, scale in (("TimeUS", 1), ("T", 1000), ("TimeMS", 1000)):
        v = getattr(m, name) if name in columns else None
        if v is not None and not (name == "TimeMS" and m.get_type() == "GPS"):
            return int(v) * scale
    return None


def _quat_from_euler_deg(roll: float, pitch: float, yaw: float) -> list[float]:
    """q (w, x, y, z) of the ZYX Euler angles (yaw, then pitch, then roll), body FRD to NED."""
    r, p, y = (math.radians(a) * 0.5 for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def _field(m, *names, default=None):
    """The first of ``names`` the record has, else ``default``."""
    columns = _columns(m)
    for n in names:
        v = getattr(m, n) if n in columns else None
        if v is not None:
            return v
    return default


class _DataflashState:
    """What the log has said so far of the vehicle's state, for the HEARTBEAT and EXTENDED_SYS_STATE."""

    def __init__(self):
        self.armed = False
        self.landed_state = mavlink.MAV_LANDED_STATE_UNDEFINED
        self.next_tick_us = 0


def import_dataflash(path: Path, out: Path, progress: bool = False) -> ImportResult:
    from pymavlink import DFReader

    size = path.stat().st_size
    try:
        reader = DFReader.DFReader_binary(str(path), zero_time_base=True)
    except Exception as exc:  # DFReader raises plain exceptions on a file it cannot index
        raise ImportError_(f"{path}: unreadable DataFlash log: {type(exc).__name__}: {exc}") from None
    sink = ImportSink(out, path, "ArduPilot DataFlash", "ArduPilot")
    params: dict[str, float] = {}
    info = {"firmware": "", "vehicle_type": ""}
    frames: list[tuple[int, object]] = []
    state = _DataflashState()
    last_us = 0
    while True:
        try:
            m = reader.recv_msg()
        except Exception as exc:  # a record DFReader cannot decode: import up to it
            sink.result.damage = (f"unreadable record at byte {reader.offset} of {size}: {type(exc).__name__}: {exc}; "
                                  "imported up to it")
            break
        if m is None:
            break
        kind = m.get_type()
        if kind == "PARM":
            params[str(m.Name)] = float(m.Value)
            continue
        if kind == "MSG":
            text = str(m.Message)
            if not info["firmware"] and any(s in text for s in ("Copter", "Plane", "Rover", "Sub", "APM:")):
                info["firmware"] = text
                info["vehicle_type"] = text.split()[0].replace("APM:", "Ardu")
            continue
        t_us = _boot_us(m)
        if t_us is None and kind == "EV":
            t_us = last_us  # events carry no time before 3.4: the time of the record before
        if t_us is None or t_us <= 0:
            continue
        last_us = max(last_us, t_us)
        built = _dataflash_frame(kind, m, t_us, sink, state)
        if built is not None:
            frames.append((t_us, built))
        while state.next_tick_us <= last_us:
            frames.extend(_state_frames(state.next_tick_us, state))
            state.next_tick_us += 1_000_000
    if not sink.result.damage and reader.offset < size:
        sink.result.damage = (f"truncated: {size - reader.offset} bytes at the end (from byte {reader.offset} of "
                              f"{size}) are not a whole record; imported up to them")
    if not frames:
        sink.writer.close()
        raise ImportError_(f"{path}: no IMU, GPS or motor records could be read")
    sysid = int(params.get("SYSID_THISMAV", 1))
    frames.sort(key=lambda f: f[0])  # DataFlash writes each message when its subsystem runs: nearly in order
    sink.write_streams([((t, sysid, 1, msg) for t, msg in frames)], progress)
    sink.result.notes.append("HIGHRES_IMU from the DataFlash IMU records, not bias-corrected, at the logged rate; "
                             "GPS_RAW_INT stamped with boot time (ArduPilot streams it stamped UTC)")
    info["sysid"] = str(sysid)
    return sink.finish(info, params)


def _dataflash_frame(kind: str, m, t_us: int, sink: ImportSink, state: _DataflashState):
    instance = _field(m, "I", "Instance", default=0)
    if kind == "IMU" and int(instance) == 0:
        return mavlink.MAVLink_highres_imu_message(
            t_us, float(m.AccX), float(m.AccY), float(m.AccZ), float(m.GyrX), float(m.GyrY), float(m.GyrZ),
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(_field(m, "T", "Temp", default=0.0)), 0x3F, 0)
    if kind == "GPS" and int(instance) == 0:
        status = int(m.Status)
        alt_m = float(m.Alt)
        return mavlink.MAVLink_gps_raw_int_message(
            t_us, status, int(round(float(m.Lat) * 1e7)), int(round(float(m.Lng) * 1e7)), int(round(alt_m * 1e3)),
            u16(round(float(m.HDop) * 100.0)), U16_MAX, u16(float(m.Spd) * 100.0),
            u16((float(m.GCrs) % 360.0) * 100.0), int(m.NSats))
    if kind == "RCOU":
        raw = [int(_field(m, f"C{i}", f"Ch{i}", default=0) or 0) for i in range(1, 17)]
        return mavlink.MAVLink_servo_output_raw_message(t_us & 0xFFFFFFFF, 0, *raw)
    if kind == "ATT":
        q = _quat_from_euler_deg(float(m.Roll), float(m.Pitch), float(m.Yaw))
        return mavlink.MAVLink_attitude_quaternion_message(t_us // 1000, *q, 0.0, 0.0, 0.0, [0.0] * 4)
    if kind in ("BAT", "CURR") and int(instance) == 0:
        volt, curr = float(m.Volt), float(_field(m, "Curr", default=-1.0))
        if kind == "CURR":  # before 3.4: centivolts and centiamps
            volt, curr = volt * 0.01, curr * 0.01
        volts = [u16(volt * 1000.0)] + [U16_MAX] * 9
        return mavlink.MAVLink_battery_status_message(
            0, 0, 0, 32767, volts, int(curr * 100) if curr >= 0 else -1,
            int(float(_field(m, "CurrTot", default=-1))), -1, -1)
    if kind in ("NKF1", "XKF1", "EKF1") and int(_field(m, "C", "Core", default=0)) == 0 and "PN" in _columns(m):
        return mavlink.MAVLink_local_position_ned_message(t_us // 1000, float(m.PN), float(m.PE), float(m.PD),
                                                          float(m.VN), float(m.VE), float(m.VD))
    if kind in ("NKF2", "XKF2", "EKF2") and int(_field(m, "C", "Core", default=0)) == 0:
        if "VWN" in _columns(m):
            sink.autopilot_wind(t_us, (float(m.VWN), float(m.VWE)), None, f"ArduPilot {kind}")
        return None
    if kind == "EV":
        ev = int(m.Id)
        if ev in (EV_ARMED, EV_AUTO_ARMED):
            state.armed = True
        elif ev == EV_DISARMED:
            state.armed = False
        elif ev == EV_LAND_COMPLETE:
            state.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif ev == EV_NOT_LANDED:
            state.landed_state = mavlink.MAV_LANDED_STATE_IN_AIR
        else:
            return None
        state.next_tick_us = min(state.next_tick_us, t_us)  # say it at once
        return None
    if kind == "ARM":
        state.armed = bool(_field(m, "ArmState", default=state.armed))
        state.next_tick_us = min(state.next_tick_us, t_us)
    return None


def _state_frames(t_us: int, state: _DataflashState):
    yield t_us, vehicle_heartbeat(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, state.armed)
    yield t_us, mavlink.MAVLink_extended_sys_state_message(0, state.landed_state)


def _tlog_vehicle(path: Path):
    """(sysid, compid, autopilot name) of the first autopilot HEARTBEAT in the tlog, or None."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    while True:
        try:
            m = conn.recv_match(type="HEARTBEAT")
        except Exception:  # damaged frames: the copy pass reports them
            continue
        if m is None:
            return None
        if m.autopilot != mavlink.MAV_AUTOPILOT_INVALID and \
                m.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
            name = {mavlink.MAV_AUTOPILOT_PX4: "PX4", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot"}
            return m.get_srcSystem(), m.get_srcComponent(), name.get(m.autopilot, f"MAV_AUTOPILOT {m.autopilot}")


def _frame_source(m, frame: bytes) -> tuple[int, int]:
    """(sysid, compid) of a frame. pymavlink leaves them 0 on a message its dialect does not know
    (MAVLink_unknown: ESC_STATUS 291 is not in its ardupilotmega), so they are read from the frame's
    own header then: MAVLink 2 (0xFD) has them at bytes 5 and 6, MAVLink 1 (0xFE) at 3 and 4."""
    if not m.get_type().startswith("UNKNOWN_") or len(frame) < 7:
        return m.get_srcSystem(), m.get_srcComponent()
    if frame[0] == 0xFD:
        return frame[5], frame[6]
    return frame[3], frame[4]


# messages of common.xml that pymavlink's dialects lack, by the name its MAVLink_unknown gives them
_UNKNOWN_NAMES = {"UNKNOWN_291": "ESC_STATUS"}


def import_tlog(path: Path, out: Path, progress: bool = False) -> ImportResult:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    size = path.stat().st_size
    found = _tlog_vehicle(path)
    if found is None:
        raise ImportError_(f"{path}: no vehicle HEARTBEAT in the tlog: nothing to import")
    vehicle = found[:2]
    sink = ImportSink(out, path, "MAVLink tlog", found[2])
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    params: dict[str, float] = {}
    first_ns = last_ns = None
    bad = 0
    while True:
        try:
            m = conn.recv_msg()
        except Exception as exc:  # pymavlink raises plain exceptions on some damaged frames
            sink.result.damage = f"unreadable frame near byte {conn.f.tell()} of {size}: {exc}; imported up to it"
            break
        if m is None:
            break
        kind = m.get_type()
        if kind == "BAD_DATA":
            bad += 1
            continue
        frame = bytes(m.get_msgbuf())
        if _frame_source(m, frame) != vehicle:
            continue  # the ground station's own frames, or another system's
        t_ns = int(round(m._timestamp * 1e6)) * 1000
        first_ns = t_ns if first_ns is None else first_ns
        last_ns = t_ns
        sink.writer.write_bytes("/mavlink/in", t_ns, frame)
        sink.result.frames[_UNKNOWN_NAMES.get(kind, kind)] += 1
        if kind == "PARAM_VALUE":
            params[str(m.param_id)] = float(m.param_value)
        elif kind == "WIND":  # ArduPilot: the direction the wind comes from, degrees; speed m/s
            d = math.radians(float(m.direction))
            sink.autopilot_wind_at_ns(t_ns, (-m.speed * math.cos(d), -m.speed * math.sin(d)), None, "ArduPilot WIND")
        elif kind == "WIND_COV":
            sink.autopilot_wind_at_ns(t_ns, (float(m.wind_x), float(m.wind_y)), None, "PX4 WIND_COV")
    if bad:
        sink.result.notes.append(f"{bad} corrupt frames skipped")
    if first_ns is not None:
        sink.result.duration_s = (last_ns - first_ns) * 1e-9
    return sink.finish({"sysid": str(vehicle[0]), "compid": str(vehicle[1])}, params)
