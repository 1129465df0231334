"""PX4 ULog -> the service's log layout, the frames built as PX4's MAVLink module builds them.

Read with pyulog (PX4's own reader). What each frame holds, from PX4's ``src/modules/mavlink/streams``:
- HIGHRES_IMU (HIGHRES_IMU.hpp): the selected IMU's integrated accelerometer and gyro (``sensor_combined``
  carries the same integrals at the IMU_INTEG_RATE, about 200-250 Hz) minus the primary EKF2 instance's
  ``estimator_sensor_bias`` when its device id matches; ``time_usec`` = the sample's timestamp.
- GPS_RAW_INT (GPS_RAW_INT.hpp, v1.14: ``vehicle_gps_position``, later ``sensor_gps``): time_usec =
  timestamp (boot time in v1.14), eph/epv = hdop/vdop x 100, h_acc/v_acc = eph/epv in mm, vel in cm/s,
  cog in cdeg.
- SERVO_OUTPUT_RAW (SERVO_OUTPUT_RAW.hpp): ``actuator_outputs`` in output-channel order, time_usec the
  uint32 of its timestamp. Which channel drives which motor is the PWM_MAIN_FUNCn parameters (101 = motor
  1); they and the rotor geometry (CA_ROTORn_*) are in the metadata.
- ATTITUDE_QUATERNION: ``vehicle_attitude`` q (w, x, y, z), the rates from ``vehicle_angular_velocity``.
- LOCAL_POSITION_NED: ``vehicle_local_position`` (the autopilot's own velocity, for comparison).
- HEARTBEAT at 1 Hz: MAV_TYPE, PX4, base_mode SAFETY_ARMED from ``vehicle_status.arming_state`` (2: armed).
- EXTENDED_SYS_STATE at 1 Hz and on change: landed_state from ``vehicle_land_detected`` (landed: ON_GROUND;
  maybe_landed: UNDEFINED; else IN_AIR).
- BATTERY_STATUS from ``battery_status``; ESC_STATUS rpm from ``esc_status`` where logged.
The autopilot's wind (``wind`` in v1.14, ``estimator_wind`` later) goes to ``/autopilot/wind``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from companion.importers.sink import U16_MAX, ImportError_, ImportResult, ImportSink, mavlink, u16, vehicle_heartbeat
from companion.link.dialect import MAVLink_esc_status_message  # ESC_STATUS: not in pymavlink's common

ARMING_STATE_ARMED = 2  # vehicle_status.msg


def _topic(ulog, name: str, multi_id: int = 0):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == multi_id:
            return d.data
    return None


def _step_lookup(t_us: np.ndarray, times: np.ndarray, values: np.ndarray, before=None):
    """The last value at or before each of ``t_us`` (a zero-order hold); ``before`` ahead of the first
    (default: the first value)."""
    idx = np.searchsorted(times, t_us, side="right") - 1
    out = values[np.clip(idx, 0, len(values) - 1)]
    if before is not None:
        out = np.where((idx < 0)[(...,) + (None,) * (out.ndim - 1)], before, out)
    return out


def _imu_frames(ulog, sysid: int, notes: list[str]):
    sc = _topic(ulog, "sensor_combined")
    if sc is None:
        raise ImportError_("the log has no sensor_combined: no IMU to import")
    t = sc["timestamp"].astype(np.int64)
    acc = np.stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)], axis=1).astype(float)
    gyro = np.stack([sc[f"gyro_rad[{i}]"] for i in range(3)], axis=1).astype(float)
    acc_bias, gyro_bias = _sensor_bias(ulog, t, notes)
    acc, gyro = acc - acc_bias, gyro - gyro_bias
    for k in range(len(t)):
        a, g = acc[k], gyro[k]
        yield int(t[k]), sysid, 1, mavlink.MAVLink_highres_imu_message(
            int(t[k]), a[0], a[1], a[2], g[0], g[1], g[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0)


def _sensor_bias(ulog, t_us: np.ndarray, notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The bias PX4 subtracts at each sample: the primary EKF2 instance's (estimator_selector_status), if it
    estimates the selected IMU (sensor_selection's device ids), held between its updates."""
    zeros = np.zeros((len(t_us), 3))
    sel = _topic(ulog, "sensor_selection")
    instances = {d.multi_id: d.data for d in ulog.data_list if d.name == "estimator_sensor_bias"}
    if sel is None or not instances:
        notes.append("no estimator_sensor_bias or sensor_selection: the IMU is not bias-corrected")
        return zeros, zeros.copy()
    accel_id = _step_lookup(t_us, sel["timestamp"], sel["accel_device_id"])
    gyro_id = _step_lookup(t_us, sel["timestamp"], sel["gyro_device_id"])
    status = _topic(ulog, "estimator_selector_status")
    primary = (_step_lookup(t_us, status["timestamp"], status["primary_instance"]) if status is not None
               else np.zeros(len(t_us), dtype=int))
    acc_bias, gyro_bias = zeros.copy(), zeros.copy()
    for inst, b in instances.items():
        bt = b["timestamp"]
        rows = _step_lookup(t_us, bt, np.arange(len(bt)))
        started = t_us >= bt[0]
        ab = np.stack([b[f"accel_bias[{i}]"] for i in range(3)], axis=1)[rows]
        gb = np.stack([b[f"gyro_bias[{i}]"] for i in range(3)], axis=1)[rows]
        mine = (primary == inst) & started
        a_ok = mine & (b["accel_device_id"][rows] == accel_id) & (accel_id != 0)
        g_ok = mine & (b["gyro_device_id"][rows] == gyro_id) & (gyro_id != 0)
        acc_bias[a_ok] = ab[a_ok]
        gyro_bias[g_ok] = gb[g_ok]
    return acc_bias, gyro_bias


def _gps_frames(ulog, sysid: int):
    g = _topic(ulog, "vehicle_gps_position")
    if g is None:
        g = _topic(ulog, "sensor_gps")
    if g is None:
        return
    if "lat" in g:  # PX4 v1.14 and before: int32 1e-7 degrees, mm
        lat, lon, alt, alt_e = g["lat"], g["lon"], g["alt"], g["alt_ellipsoid"]
    elif "latitude_deg" in g:  # v1.15 on (msg/SensorGps.msg): float64 degrees and metres
        lat, lon = np.rint(g["latitude_deg"] * 1e7), np.rint(g["longitude_deg"] * 1e7)
        alt, alt_e = np.rint(g["altitude_msl_m"] * 1e3), np.rint(g["altitude_ellipsoid_m"] * 1e3)
    else:
        raise ImportError_(f"the GPS topic has neither lat/lon/alt (PX4 v1.14) nor latitude_deg/longitude_deg/"
                           f"altitude_msl_m (v1.15 on): its fields are {', '.join(sorted(g))}")
    for k in range(len(g["timestamp"])):
        vel = float(g["vel_m_s"][k])
        cog = math.degrees(float(g["cog_rad"][k]) % (2 * math.pi)) * 100.0
        yield int(g["timestamp"][k]), sysid, 1, mavlink.MAVLink_gps_raw_int_message(
            int(g["timestamp"][k]), int(g["fix_type"][k]), int(lat[k]), int(lon[k]), int(alt[k]),
            u16(g["hdop"][k] * 100), u16(g["vdop"][k] * 100), u16(vel * 100.0) if math.isfinite(vel) else U16_MAX,
            u16(cog), int(g["satellites_used"][k]), int(alt_e[k]), _u32(g["eph"][k] * 1e3),
            _u32(g["epv"][k] * 1e3), _u32(g["s_variance_m_s"][k] * 1e3),
            _u32(math.degrees(g["c_variance_rad"][k]) * 1e5))


def _u32(x) -> int:
    x = float(x)
    return int(min(max(x, 0.0), 2**32 - 1)) if math.isfinite(x) else 0


def _servo_frames(ulog, sysid: int):
    """SERVO_OUTPUT_RAW per actuator_outputs instance, its port the instance (PX4 streams instance 0 as
    SERVO_OUTPUT_RAW_0 on port 0, instance 1 on port 1: on a board with an IO processor, MAIN and AUX)."""
    for d in ulog.data_list:
        if d.name != "actuator_outputs":
            continue
        a, port = d.data, d.multi_id
        for k in range(len(a["timestamp"])):
            raw = [u16(a[f"output[{i}]"][k]) if f"output[{i}]" in a else 0 for i in range(16)]
            t = int(a["timestamp"][k])
            yield t, sysid, 1, mavlink.MAVLink_servo_output_raw_message(t & 0xFFFFFFFF, port, *raw)


def motor_outputs(ulog) -> tuple[int, list[int]] | None:
    """(port, the 1-based output channel of motor 1, 2, ...) from the PWM_MAIN_FUNCn / PWM_AUX_FUNCn
    parameters (function 101 is motor 1) and which actuator_outputs instance is logged: on a board with
    an IO processor, MAIN is instance 0 and AUX instance 1; without one, the FMU's outputs are instance 0."""
    params = ulog.initial_parameters
    instances = sorted({d.multi_id for d in ulog.data_list if d.name == "actuator_outputs"})
    for group in ("PWM_MAIN_FUNC", "PWM_AUX_FUNC"):
        motors = {int(v) - 100: int(k[len(group):]) for k, v in params.items()
                  if k.startswith(group) and k[len(group):].isdigit() and 101 <= int(v) <= 112}
        if not motors:
            continue
        port = 0 if group == "PWM_MAIN_FUNC" or len(instances) < 2 else 1
        if group == "PWM_AUX_FUNC" and instances == [1]:
            port = 1
        return port, [motors[m] for m in sorted(motors)]
    return None


def _attitude_frames(ulog, sysid: int):
    att = _topic(ulog, "vehicle_attitude")
    if att is None:
        return
    rates = _topic(ulog, "vehicle_angular_velocity")
    t = att["timestamp"].astype(np.int64)
    w = (np.stack([_step_lookup(t, rates["timestamp"], rates[f"xyz[{i}]"]) for i in range(3)], axis=1)
         if rates is not None else np.zeros((len(t), 3)))
    for k in range(len(t)):
        q = [float(att[f"q[{i}]"][k]) for i in range(4)]
        yield int(t[k]), sysid, 1, mavlink.MAVLink_attitude_quaternion_message(
            int(t[k] // 1000), q[0], q[1], q[2], q[3], float(w[k, 0]), float(w[k, 1]), float(w[k, 2]), [0.0] * 4)


def _local_position_frames(ulog, sysid: int):
    lp = _topic(ulog, "vehicle_local_position")
    if lp is None:
        return
    for k in range(len(lp["timestamp"])):
        t = int(lp["timestamp"][k])
        yield t, sysid, 1, mavlink.MAVLink_local_position_ned_message(
            t // 1000, float(lp["x"][k]), float(lp["y"][k]), float(lp["z"][k]),
            float(lp["vx"][k]), float(lp["vy"][k]), float(lp["vz"][k]))


def _state_frames(ulog, sysid: int, mav_type: int, t_end_us: int):
    """HEARTBEAT and EXTENDED_SYS_STATE at 1 Hz, and at once on every change of the armed or landed state."""
    vs = _topic(ulog, "vehicle_status")
    ld = _topic(ulog, "vehicle_land_detected")
    # from the log's own start: a topic published with a zero timestamp (PX4 SITL logs have several) would
    # otherwise start the 1 Hz ticks at boot zero, 1.7e9 of them before a wall-clock SITL's first sample
    firsts = [int(d.data["timestamp"][0]) for d in ulog.data_list if len(d.data["timestamp"])]
    t0 = max(min(firsts), int(ulog.start_timestamp)) if firsts else int(ulog.start_timestamp)
    ticks = set(range(t0, t_end_us + 1, 1_000_000))
    if vs is not None:
        ticks.update(int(x) for x in vs["timestamp"])
    if ld is not None:
        ticks.update(int(x) for x in ld["timestamp"])
    ticks_arr = np.array(sorted(ticks), dtype=np.int64)
    armed = (_step_lookup(ticks_arr, vs["timestamp"], vs["arming_state"] == ARMING_STATE_ARMED, before=False)
             if vs is not None else np.zeros(len(ticks_arr), bool))
    if ld is not None:
        landed = _step_lookup(ticks_arr, ld["timestamp"], ld["landed"].astype(bool), before=True)
        maybe = _step_lookup(ticks_arr, ld["timestamp"], ld["maybe_landed"].astype(bool), before=False)
        state = np.where(landed, mavlink.MAV_LANDED_STATE_ON_GROUND,
                         np.where(maybe, mavlink.MAV_LANDED_STATE_UNDEFINED, mavlink.MAV_LANDED_STATE_IN_AIR))
    else:
        state = None
    for k, t in enumerate(ticks_arr):
        yield int(t), sysid, 1, vehicle_heartbeat(mav_type, mavlink.MAV_AUTOPILOT_PX4, bool(armed[k]))
        if state is not None:
            yield int(t), sysid, 1, mavlink.MAVLink_extended_sys_state_message(0, int(state[k]))


def _battery_frames(ulog, sysid: int):
    b = _topic(ulog, "battery_status")
    if b is None:
        return
    for k in range(len(b["timestamp"])):
        cells = [float(b.get(f"voltage_cell_v[{i}]", [0.0] * (k + 1))[k]) for i in range(10)]
        volts = [u16(v * 1000.0) if v > 0 else U16_MAX for v in cells]
        if volts[0] == U16_MAX:
            volts[0] = u16(float(b["voltage_v"][k]) * 1000.0)
        current = float(b["current_a"][k])
        yield int(b["timestamp"][k]), sysid, 1, mavlink.MAVLink_battery_status_message(
            0, 0, 0, 32767, volts, int(current * 100) if math.isfinite(current) and current >= 0 else -1,
            int(b["discharged_mah"][k]) if math.isfinite(b["discharged_mah"][k]) else -1, -1,
            int(round(float(b["remaining"][k]) * 100)) if math.isfinite(b["remaining"][k]) else -1)


def _esc_frames(ulog, sysid: int):
    e = _topic(ulog, "esc_status")
    if e is None or "esc[0].esc_rpm" not in e:
        return
    for k in range(len(e["timestamp"])):
        rpm = [int(e.get(f"esc[{i}].esc_rpm", [0] * (k + 1))[k]) for i in range(4)]
        yield int(e["timestamp"][k]), sysid, 1, MAVLink_esc_status_message(
            0, int(e["timestamp"][k]), rpm, [0.0] * 4, [0.0] * 4)


def _write_wind(ulog, sink: ImportSink) -> None:
    for name in ("estimator_wind", "wind"):
        w = _topic(ulog, name)
        if w is None:
            continue
        for k in range(len(w["timestamp"])):
            sink.autopilot_wind(int(w["timestamp"][k]), (w["windspeed_north"][k], w["windspeed_east"][k]),
                                (w["variance_north"][k], w["variance_east"][k]), f"PX4 {name}")
        return


ULOG_TYPES = frozenset(b"BFIMPQAORDLCS")  # the ULog message types of PX4's file-format spec


def ulog_damage(path: Path) -> str:
    """Where a ULog stops being whole, "" if it is: every record is (uint16 size, uint8 type, payload),
    so a walk over the headers finds a record cut short at the end, or the first byte where no record of a
    known type starts (corruption; pyulog resynchronises after it and imports what follows)."""
    data = path.read_bytes()
    pos, end = 16, len(data)
    while pos + 3 <= end:
        size = int.from_bytes(data[pos:pos + 2], "little")
        if data[pos + 2] not in ULOG_TYPES:
            return f"corrupt record at byte {pos} of {end} (pyulog skipped to the next readable one)"
        if pos + 3 + size > end:
            return f"truncated: the last record (at byte {pos} of {end}) is cut short; imported up to it"
        pos += 3 + size
    if pos != end:
        return f"truncated: {end - pos} stray bytes at the end (byte {pos} of {end}); imported up to them"
    return ""


def _rebase_wall_clock(ulog) -> int:
    """A ULog whose clock is the wall clock (PX4 SITL: microseconds since 1970) does not fit the 32-bit
    boot milliseconds of ATTITUDE_QUATERNION and the others: every topic's ``timestamp`` and
    ``timestamp_sample`` are moved so that the log starts at 1 s of boot (a zero, a topic never stamped,
    stays zero). Returns the offset taken out (us), 0 where the clock is a boot clock."""
    if int(ulog.last_timestamp) // 1000 <= 0xFFFFFFFF:
        return 0
    offset = int(ulog.start_timestamp) - 1_000_000
    for d in ulog.data_list:
        for name in ("timestamp", "timestamp_sample"):
            if name in d.data:
                t = d.data[name].astype(np.int64)
                d.data[name] = np.where(t > offset, t - offset, 0).astype(np.uint64)
    ulog._start_timestamp = int(ulog.start_timestamp) - offset
    ulog._last_timestamp = int(ulog.last_timestamp) - offset
    return offset


def import_ulog(path: Path, out: Path, progress: bool = False) -> ImportResult:
    from pyulog import ULog

    try:
        ulog = ULog(str(path))
    except Exception as exc:  # pyulog raises plain exceptions on a header it cannot read
        raise ImportError_(f"{path}: unreadable ULog: {type(exc).__name__}: {exc}") from None
    rebased_us = _rebase_wall_clock(ulog)
    info = ulog.msg_info_dict
    params = dict(ulog.initial_parameters)
    sink = ImportSink(out, path, "PX4 ULog", "PX4")
    notes = sink.result.notes
    if rebased_us:
        notes.append(f"the log's clock is the wall clock (a SITL: {rebased_us * 1e-6:.0f} s at its start), beyond "
                     "MAVLink's 32-bit boot milliseconds: rebased to a boot clock that starts at 1 s")
    vs = _topic(ulog, "vehicle_status")
    sysid = int(vs["system_id"][0]) if vs is not None and int(vs["system_id"][0]) > 0 else 1
    mav_type = int(params.get("MAV_TYPE", mavlink.MAV_TYPE_QUADROTOR))
    gps = _topic(ulog, "vehicle_gps_position")
    if gps is None:
        gps = _topic(ulog, "sensor_gps")
    if gps is not None and "time_utc_usec" in gps:
        ok = gps["time_utc_usec"] > 0
        if ok.any():
            k = int(np.flatnonzero(ok)[0])
            sink.utc_offset_us = int(gps["time_utc_usec"][k]) - int(gps["timestamp"][k])
    else:
        notes.append("no GPS time: log times are boot times")
    damage = ulog_damage(path)
    if damage or ulog.file_corruption:
        sink.result.damage = damage or "pyulog found corrupt records and skipped them"
    if ulog.dropouts:
        lost = sum(d.duration for d in ulog.dropouts)
        notes.append(f"{len(ulog.dropouts)} logging dropouts, {lost} ms in all (the logger fell behind)")
    for name, rate in (("actuator_outputs", 20.0), ("vehicle_gps_position", 4.0)):
        d = _topic(ulog, name)
        if d is not None and len(d["timestamp"]) > 2:
            hz = (len(d["timestamp"]) - 1) / max((d["timestamp"][-1] - d["timestamp"][0]) * 1e-6, 1e-9)
            if hz < rate:
                notes.append(f"{name} logged at {hz:.1f} Hz (a live stream gives more): "
                             "the import carries what the log holds")
    streams = [_imu_frames(ulog, sysid, notes), _gps_frames(ulog, sysid), _servo_frames(ulog, sysid),
               _attitude_frames(ulog, sysid), _local_position_frames(ulog, sysid),
               _state_frames(ulog, sysid, mav_type, int(ulog.last_timestamp)), _battery_frames(ulog, sysid),
               _esc_frames(ulog, sysid)]
    sink.write_streams(streams, progress)
    _write_wind(ulog, sink)
    mapping = motor_outputs(ulog)
    if mapping:
        port, channels = mapping
        notes.append(f"motors 1..{len(channels)} on SERVO_OUTPUT_RAW port {port}, outputs {channels} "
                     f"(PWM_*_FUNCn); a service config for this vehicle: [link] motor_port = {port}, "
                     f"motor_outputs = {channels}")
    return sink.finish({
        "firmware": str(info.get("ver_sw", "")), "firmware_release": hex(int(info.get("ver_sw_release", 0) or 0)),
        "hardware": str(info.get("ver_hw", "")), "vehicle_type": f"MAV_TYPE {mav_type}",
        "airframe": str(params.get("SYS_AUTOSTART", "")), "sysid": str(sysid),
        "motor_port": str(mapping[0]) if mapping else "", "motor_outputs": str(mapping[1]) if mapping else "",
        "boot_start_us": str(ulog.start_timestamp), "boot_end_us": str(ulog.last_timestamp),
    }, params)
