"""Small flight logs written by the tests themselves, in each format ``companion import`` reads: a PX4 ULog
(PX4's file-format spec: header, flag bits, formats, info, parameters, subscriptions, data), an ArduPilot
DataFlash log (FMT records, then records by their format) and a MAVLink tlog (8-byte big-endian unix
microseconds before each frame). Each holds a 20 s hover-like flight: 200 Hz IMU, 5 Hz GPS, 50 Hz motors.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

LAT0, LON0, ALT0 = 48.0, 11.0, 500.0
BOOT0_US = 5_000_000
DURATION_S = 20.0
ARM_AT_S, TAKEOFF_AT_S, LAND_AT_S, DISARM_AT_S = 2.0, 4.0, 16.0, 17.0
CLIMB_MPS, TOP_M = 1.0, 4.0  # after take-off the GPS altitude rises to TOP_M, and falls again before landing


def height_m(t_us: int) -> float:
    t = (t_us - BOOT0_US) * 1e-6
    return max(0.0, min(TOP_M, CLIMB_MPS * (t - TAKEOFF_AT_S), CLIMB_MPS * (LAND_AT_S - t)))
ACCEL_BIAS = np.array([0.05, -0.3, 0.1])  # what the autopilot's EKF estimates and PX4 subtracts
GYRO_BIAS = np.array([0.001, -0.002, 0.003])


def flight_samples(rate_hz: float, seed: int = 0):
    """(boot us, accel FRD m/s^2 as the raw sensor reads it, gyro rad/s) of a level hover."""
    rng = np.random.default_rng(seed)
    t = BOOT0_US + (np.arange(int(DURATION_S * rate_hz)) * 1e6 / rate_hz).astype(np.int64)
    acc = np.array([0.0, 0.0, -9.81]) + ACCEL_BIAS + rng.normal(0, 0.1, (len(t), 3))
    gyro = GYRO_BIAS + rng.normal(0, 0.01, (len(t), 3))
    return t, acc, gyro


# ---------------------------------------------------------------------------------------------- ULog
_ULOG_TYPES = {"uint64_t": "Q", "int32_t": "i", "uint32_t": "I", "float": "f", "uint8_t": "B", "bool": "?",
               "int8_t": "b", "uint16_t": "H"}


class ULogWriter:
    def __init__(self, path: Path):
        self.fh = path.open("wb")
        self.fh.write(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", BOOT0_US))
        self._msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
        self.formats: dict[str, list[tuple[str, str, int]]] = {}
        self.ids: dict[tuple[str, int], int] = {}

    def _msg(self, kind: bytes, payload: bytes) -> None:
        self.fh.write(struct.pack("<HB", len(payload), kind[0]) + payload)

    def format(self, name: str, fields: list[tuple[str, str]]) -> None:
        """fields: (type, name) with type like "float" or "float[3]"."""
        text = name + ":" + "".join(f"{t} {n};" for t, n in fields)
        self._msg(b"F", text.encode())
        parsed = []
        for t, n in fields:
            base, _, count = t.partition("[")
            parsed.append((base, n, int(count.rstrip("]")) if count else 1))
        self.formats[name] = parsed

    def info(self, key: str, value: str) -> None:
        k = f"char[{len(value)}] {key}".encode()
        self._msg(b"I", bytes([len(k)]) + k + value.encode())

    def param(self, name: str, value) -> None:
        kind, fmt = ("int32_t", "<i") if isinstance(value, int) else ("float", "<f")
        k = f"{kind} {name}".encode()
        self._msg(b"P", bytes([len(k)]) + k + struct.pack(fmt, value))

    def subscribe(self, name: str, multi_id: int = 0) -> None:
        msg_id = len(self.ids)
        self.ids[(name, multi_id)] = msg_id
        self._msg(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode())

    def data(self, name: str, values: dict, multi_id: int = 0) -> None:
        payload = struct.pack("<H", self.ids[(name, multi_id)])
        for base, n, count in self.formats[name]:
            v = values.get(n, [0] * count if count > 1 else 0)
            vals = list(v) if count > 1 else [v]
            payload += struct.pack("<" + _ULOG_TYPES[base] * count, *vals)
        self._msg(b"D", payload)

    def close(self) -> None:
        self.fh.close()


def write_ulog(path: Path) -> dict:
    """A PX4 ULog of the test flight; returns what a check needs to know of it."""
    w = ULogWriter(path)
    w.format("sensor_combined", [("uint64_t", "timestamp"), ("float[3]", "gyro_rad"), ("uint32_t", "gyro_integral_dt"),
                                 ("int32_t", "accelerometer_timestamp_relative"), ("float[3]", "accelerometer_m_s2"),
                                 ("uint32_t", "accelerometer_integral_dt")])
    w.format("estimator_sensor_bias", [("uint64_t", "timestamp"), ("uint32_t", "gyro_device_id"),
                                       ("float[3]", "gyro_bias"), ("uint32_t", "accel_device_id"),
                                       ("float[3]", "accel_bias")])
    w.format("sensor_selection", [("uint64_t", "timestamp"), ("uint32_t", "accel_device_id"),
                                  ("uint32_t", "gyro_device_id")])
    w.format("estimator_selector_status", [("uint64_t", "timestamp"), ("uint8_t", "primary_instance")])
    w.format("vehicle_gps_position", [
        ("uint64_t", "timestamp"), ("uint64_t", "time_utc_usec"), ("int32_t", "lat"), ("int32_t", "lon"),
        ("int32_t", "alt"), ("int32_t", "alt_ellipsoid"), ("float", "s_variance_m_s"), ("float", "c_variance_rad"),
        ("float", "eph"), ("float", "epv"), ("float", "hdop"), ("float", "vdop"), ("float", "vel_m_s"),
        ("float", "cog_rad"), ("uint8_t", "fix_type"), ("uint8_t", "satellites_used")])
    w.format("actuator_outputs", [("uint64_t", "timestamp"), ("uint32_t", "noutputs"), ("float[16]", "output")])
    w.format("vehicle_attitude", [("uint64_t", "timestamp"), ("float[4]", "q")])
    w.format("vehicle_status", [("uint64_t", "timestamp"), ("uint8_t", "arming_state"), ("uint8_t", "system_id")])
    w.format("vehicle_land_detected", [("uint64_t", "timestamp"), ("bool", "landed"), ("bool", "maybe_landed")])
    w.format("wind", [("uint64_t", "timestamp"), ("float", "windspeed_north"), ("float", "windspeed_east"),
                      ("float", "variance_north"), ("float", "variance_east")])
    w.info("ver_hw", "TEST_BOARD")
    w.info("ver_sw", "0123456789abcdef")
    w.param("MAV_TYPE", 2)
    w.param("SYS_AUTOSTART", 4001)
    w.param("EKF2_MCOEF", 0.15)
    for k, f in enumerate((101, 102, 104, 103)):
        w.param(f"PWM_MAIN_FUNC{k + 1}", f)
    for name in ("sensor_combined", "sensor_selection", "estimator_selector_status", "vehicle_gps_position",
                 "actuator_outputs", "vehicle_attitude", "vehicle_status", "vehicle_land_detected", "wind"):
        w.subscribe(name)
    w.subscribe("estimator_sensor_bias", 0)
    w.subscribe("estimator_sensor_bias", 1)
    t_imu, acc, gyro = flight_samples(200.0)
    events = []
    for k in range(len(t_imu)):
        events.append((int(t_imu[k]), "sensor_combined", 0, {
            "timestamp": int(t_imu[k]), "gyro_rad": gyro[k], "accelerometer_m_s2": acc[k],
            "gyro_integral_dt": 5000, "accelerometer_integral_dt": 5000}))
    events.append((BOOT0_US, "sensor_selection", 0, {"timestamp": BOOT0_US, "accel_device_id": 7, "gyro_device_id": 8}))
    events.append((BOOT0_US, "estimator_selector_status", 0, {"timestamp": BOOT0_US, "primary_instance": 1}))
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 500_000):
        # instance 1 (the primary) estimates this IMU; instance 0 another's, which PX4 would not subtract
        events.append((t, "estimator_sensor_bias", 1, {"timestamp": t, "gyro_device_id": 8, "gyro_bias": GYRO_BIAS,
                                                       "accel_device_id": 7, "accel_bias": ACCEL_BIAS}))
        events.append((t, "estimator_sensor_bias", 0, {"timestamp": t, "gyro_device_id": 99, "gyro_bias": [1, 1, 1],
                                                       "accel_device_id": 98, "accel_bias": [5, 5, 5]}))
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 200_000):
        events.append((t, "vehicle_gps_position", 0, {
            "timestamp": t, "time_utc_usec": 1_700_000_000_000_000 + t, "lat": int(LAT0 * 1e7), "lon": int(LON0 * 1e7),
            "alt": int((ALT0 + height_m(t)) * 1e3), "alt_ellipsoid": int((ALT0 + 47) * 1e3), "s_variance_m_s": 0.2,
            "c_variance_rad": 0.1, "eph": 0.8, "epv": 1.2, "hdop": 0.6, "vdop": 0.9, "vel_m_s": 0.5,
            "cog_rad": -0.5, "fix_type": 3, "satellites_used": 14}))
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 20_000):
        events.append((t, "actuator_outputs", 0, {"timestamp": t, "noutputs": 8,
                                                  "output": [1500, 1510, 1520, 1530, 900, 1000, 900, 900] + [0] * 8}))
        events.append((t, "vehicle_attitude", 0, {"timestamp": t, "q": [1.0, 0.0, 0.0, 0.0]}))
    events.append((BOOT0_US, "vehicle_status", 0, {"timestamp": BOOT0_US, "arming_state": 1, "system_id": 3}))
    armed_us = BOOT0_US + int(ARM_AT_S * 1e6)
    takeoff_us = BOOT0_US + int(TAKEOFF_AT_S * 1e6)
    events.append((armed_us, "vehicle_status", 0, {"timestamp": armed_us, "arming_state": 2, "system_id": 3}))
    events.append((BOOT0_US, "vehicle_land_detected", 0, {"timestamp": BOOT0_US, "landed": True, "maybe_landed": True}))
    events.append((takeoff_us, "vehicle_land_detected", 0, {"timestamp": takeoff_us, "landed": False,
                                                           "maybe_landed": False}))
    land_us, disarm_us = BOOT0_US + int(LAND_AT_S * 1e6), BOOT0_US + int(DISARM_AT_S * 1e6)
    events.append((land_us, "vehicle_land_detected", 0, {"timestamp": land_us, "landed": True, "maybe_landed": True}))
    events.append((disarm_us, "vehicle_status", 0, {"timestamp": disarm_us, "arming_state": 1, "system_id": 3}))
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 1_000_000):
        events.append((t, "wind", 0, {"timestamp": t, "windspeed_north": 2.0, "windspeed_east": -1.0,
                                      "variance_north": 0.25, "variance_east": 0.25}))
    events.sort(key=lambda e: e[0])
    for _, name, multi, values in events:
        w.data(name, values, multi)
    w.close()
    return {"imu": (t_imu, acc, gyro), "sysid": 3, "armed_us": armed_us, "takeoff_us": takeoff_us,
            "land_us": land_us, "disarm_us": disarm_us}


# ---------------------------------------------------------------------------------------------- DataFlash
class DataflashWriter:
    HEAD = b"\xa3\x95"

    def __init__(self, path: Path):
        self.fh = path.open("wb")
        self.types: dict[str, tuple[int, str]] = {}
        self._fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")

    def _fmt(self, type_id: int, name: str, fmt: str, columns: str) -> None:
        from pymavlink.DFReader import FORMAT_TO_STRUCT

        length = 3 + struct.calcsize("<" + "".join(FORMAT_TO_STRUCT[c][0] for c in fmt))
        self.types[name] = (type_id, fmt)
        payload = struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode())
        self.fh.write(self.HEAD + bytes([128]) + payload)

    def format(self, name: str, fmt: str, columns: str) -> None:
        self._fmt(129 + len(self.types) - 1, name, fmt, columns)

    def write(self, name: str, *values) -> None:
        from pymavlink.DFReader import FORMAT_TO_STRUCT

        type_id, fmt = self.types[name]
        packed = []
        for c, v in zip(fmt, values, strict=True):
            code, mult, _ = FORMAT_TO_STRUCT[c]
            if isinstance(v, str):
                v = v.encode()
            elif mult is not None:
                v = int(round(v / mult))
            packed.append(v)
        self.fh.write(self.HEAD + bytes([type_id]) + struct.pack("<" + "".join(FORMAT_TO_STRUCT[c][0] for c in fmt),
                                                                  *packed))

    def close(self) -> None:
        self.fh.close()


def write_dataflash(path: Path) -> dict:
    w = DataflashWriter(path)
    w.format("PARM", "QNf", "TimeUS,Name,Value")
    w.format("MSG", "QZ", "TimeUS,Message")
    w.format("IMU", "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ")
    w.format("GPS", "QBBBfLLfff", "TimeUS,I,Status,NSats,HDop,Lat,Lng,Alt,Spd,GCrs")
    w.format("RCOU", "QHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6")
    w.format("ATT", "Qfff", "TimeUS,Roll,Pitch,Yaw")
    w.format("EV", "QB", "TimeUS,Id")
    w.format("XKF2", "QBff", "TimeUS,C,VWN,VWE")
    w.format("XKF1", "QBffffff", "TimeUS,C,VN,VE,VD,PN,PE,PD")
    w.write("MSG", 1000, "ArduCopter V4.5.0 (test)")
    w.write("PARM", 1000, "SYSID_THISMAV", 5.0)
    w.write("PARM", 1000, "MOT_THST_EXPO", 0.65)
    t_imu, acc, gyro = flight_samples(100.0, seed=1)
    rows = []
    for k in range(len(t_imu)):
        rows.append((int(t_imu[k]), "IMU", (int(t_imu[k]), 0, *gyro[k], *acc[k])))
        rows.append((int(t_imu[k]) + 1, "IMU", (int(t_imu[k]) + 1, 1, 9.0, 9.0, 9.0, 0.0, 0.0, 0.0)))  # a second IMU
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 200_000):
        rows.append((t, "GPS", (t, 0, 3, 12, 0.7, LAT0, LON0, ALT0 + height_m(t), 1.5, 270.0)))
        rows.append((t, "XKF2", (t, 0, 1.5, -0.5)))
        rows.append((t, "XKF1", (t, 0, 0.1, 0.2, 0.0, 1.0, 2.0, -height_m(t))))
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 20_000):
        rows.append((t, "RCOU", (t, 1500, 1500, 1500, 1500, 1100, 1900)))
        rows.append((t, "ATT", (t, 0.0, 0.0, 90.0)))
    armed_us = BOOT0_US + int(ARM_AT_S * 1e6)
    takeoff_us = BOOT0_US + int(TAKEOFF_AT_S * 1e6)
    rows.append((armed_us, "EV", (armed_us, 10)))
    rows.append((takeoff_us, "EV", (takeoff_us, 28)))
    rows.sort(key=lambda r: r[0])
    for _, name, values in rows:
        w.write(name, *values)
    w.close()
    return {"imu": (t_imu, acc, gyro), "sysid": 5, "armed_us": armed_us, "takeoff_us": takeoff_us}


# ---------------------------------------------------------------------------------------------- tlog
def write_tlog(path: Path) -> dict:
    """A ground station's tlog: the vehicle's frames (system 1) and the GCS's own heartbeats (system 255)."""
    from pymavlink.dialects.v20 import ardupilotmega as apm  # WIND is ArduPilot's own message

    vehicle = apm.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = apm.MAVLink(None, srcSystem=255, srcComponent=190)
    unix0_us = 1_700_000_000_000_000
    t_imu, acc, gyro = flight_samples(50.0, seed=2)
    frames = []
    for k in range(len(t_imu)):
        m = mavlink.MAVLink_highres_imu_message(int(t_imu[k]), *acc[k], *gyro[k], 0, 0, 0, 0, 0, 0, 0, 0x3F, 0)
        frames.append((int(t_imu[k]), vehicle, m))
    for t in range(BOOT0_US, BOOT0_US + int(DURATION_S * 1e6), 1_000_000):
        frames.append((t, vehicle, mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mavlink.MAV_STATE_STANDBY, 3)))
        frames.append((t + 10, gcs, mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)))
        frames.append((t + 20, vehicle, apm.MAVLink_wind_message(90.0, 3.0, 0.0)))  # from the east, 3 m/s
    frames.append((BOOT0_US + 30, vehicle, mavlink.MAVLink_param_value_message(b"SYSID_THISMAV", 1.0, 9, 100, 0)))
    frames.sort(key=lambda f: f[0])
    with path.open("wb") as fh:
        for t, mav, m in frames:
            fh.write(struct.pack(">Q", unix0_us + t) + bytes(m.pack(mav)))
    return {"imu": (t_imu, acc, gyro), "vehicle_frames": sum(1 for _, mav, _ in frames if mav is vehicle)}
