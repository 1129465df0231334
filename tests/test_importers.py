"""`companion import`: each format from a small log the test writes itself (tests/logwriters.py), damaged
copies of them, a file that is not a log, and the real flights of ../shared/data/real-flights/ when present."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from logwriters import ACCEL_BIAS, GYRO_BIAS, write_dataflash, write_tlog, write_ulog

from companion.analysis.frames import logged_frames
from companion.importers import NotALog, detect, import_log
from companion.logs.reader import read_messages, read_metadata

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real-flights"


def frames_of(path) -> list:
    return [m for _, m in logged_frames([path])]


def test_ulog_import_builds_the_frames_px4_would_stream(tmp_path):
    src = tmp_path / "flight.ulg"
    known = write_ulog(src)
    out = tmp_path / "flight.mcap"
    res = import_log(src, out)
    assert res.format == "PX4 ULog" and res.autopilot == "PX4" and not res.damage
    msgs = frames_of(out)
    kinds = Counter(m.get_type() for m in msgs)
    t_imu, acc, gyro = known["imu"]
    assert kinds["HIGHRES_IMU"] == len(t_imu) and kinds["GPS_RAW_INT"] == 100 and kinds["SERVO_OUTPUT_RAW"] == 1000
    assert all(m.get_srcSystem() == known["sysid"] for m in msgs)
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    # PX4 subtracts the primary EKF instance's bias for the selected IMU, not another instance's
    got = np.array([[m.xacc, m.yacc, m.zacc] for m in imu])
    assert np.allclose(got, acc - ACCEL_BIAS, atol=1e-5)
    assert np.allclose([[m.xgyro, m.ygyro, m.zgyro] for m in imu], gyro - GYRO_BIAS, atol=1e-6)
    assert [m.time_usec for m in imu] == [int(t) for t in t_imu]
    gps = next(m for m in msgs if m.get_type() == "GPS_RAW_INT")
    assert (gps.lat, gps.lon, gps.alt, gps.fix_type) == (480000000, 110000000, 500000, 3)
    assert (gps.eph, gps.h_acc, gps.v_acc, gps.vel) == (60, 800, 1200, 50)
    assert gps.cog == pytest.approx(math.degrees(2 * math.pi - 0.5) * 100, abs=1)
    servo = next(m for m in msgs if m.get_type() == "SERVO_OUTPUT_RAW")
    assert (servo.servo1_raw, servo.servo4_raw, servo.servo5_raw) == (1500, 1530, 900)
    # armed from vehicle_status, landed state from vehicle_land_detected, each said at once when it changes
    hb = [(m, t) for t, m in logged_frames([out]) if m.get_type() == "HEARTBEAT"]
    armed_at = min(t for m, t in hb if m.base_mode & mavlink_armed())
    assert armed_at == res_log_ns(out, known["armed_us"])
    states = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert states[0] == 1 and 2 in states and states[-1] == 1  # ON_GROUND, IN_AIR, ON_GROUND again
    wind = [p for _, _, p in read_messages(str(out), ("/autopilot/wind",))]
    assert len(wind) == 20 and wind[0]["wind_ned_mps"][:2] == [2.0, -1.0] and wind[0]["sigma_ned_mps"][0] == 0.5
    meta = read_metadata(str(out))
    assert meta["import"]["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert meta["import"]["hardware"] == "TEST_BOARD" and meta["import"]["autopilot"] == "PX4"
    assert meta["parameters"]["MAV_TYPE"] == "2" and float(meta["parameters"]["EKF2_MCOEF"]) == pytest.approx(0.15)
    assert (meta["import"]["motor_port"], meta["import"]["motor_outputs"]) == ("0", "[1, 2, 4, 3]")
    # log times on the UTC clock from the GPS's time_utc_usec
    first_ns = next(iter(read_messages(str(out), ("/mavlink/in",))))[1]
    assert first_ns // 1000 >= 1_700_000_000_000_000


def mavlink_armed() -> int:
    return 128  # MAV_MODE_FLAG_SAFETY_ARMED


def res_log_ns(out, boot_us: int) -> int:
    return (boot_us + int(read_metadata(str(out))["import"]["utc_offset_us"])) * 1000


def test_truncated_and_corrupt_ulogs_import_up_to_the_damage_and_say_where(tmp_path):
    src = tmp_path / "flight.ulg"
    write_ulog(src)
    data = src.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: len(data) // 2 + 7])
    res = import_log(cut, tmp_path / "cut.mcap")
    assert "truncated" in res.damage and f"of {len(data) // 2 + 7}" in res.damage
    assert 0 < res.frames["HIGHRES_IMU"] < 4000
    bad = bytearray(data)
    start = len(data) // 3
    bad[start:start + 200] = bytes(range(200))
    (tmp_path / "bad.ulg").write_bytes(bytes(bad))
    res = import_log(tmp_path / "bad.ulg", tmp_path / "bad.mcap")
    assert "corrupt record at byte" in res.damage
    # what follows the damage is imported too (pyulog resynchronises, losing some records on the way)
    assert res.frames["HIGHRES_IMU"] > 4000 / 3 + 500


def test_dataflash_import(tmp_path):
    src = tmp_path / "flight.bin"
    known = write_dataflash(src)
    out = tmp_path / "flight.mcap"
    res = import_log(src, out)
    assert res.format == "ArduPilot DataFlash" and not res.damage
    msgs = frames_of(out)
    imu = [m for m in msgs if m.get_type() == "HIGHRES_IMU"]
    t_imu, acc, gyro = known["imu"]
    assert len(imu) == len(t_imu)  # instance 0 only
    assert np.allclose([[m.xacc, m.yacc, m.zacc] for m in imu], acc, atol=1e-5)  # not bias-corrected
    assert all(m.get_srcSystem() == 5 for m in msgs)
    gps = next(m for m in msgs if m.get_type() == "GPS_RAW_INT")
    assert (gps.lat, gps.lon, gps.alt, gps.vel, gps.cog, gps.eph) == (480000000, 110000000, 500000, 150, 27000, 70)
    servo = next(m for m in msgs if m.get_type() == "SERVO_OUTPUT_RAW")
    assert (servo.servo1_raw, servo.servo6_raw) == (1500, 1900)
    lp = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    assert len(lp) == 100 and (lp[0].x, lp[0].y, lp[0].vx) == (1.0, 2.0, pytest.approx(0.1))
    att = next(m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION")
    assert (att.q1, att.q4) == (pytest.approx(math.sqrt(0.5)), pytest.approx(math.sqrt(0.5)))  # yaw 90 deg
    armed = [t for t, m in logged_frames([out]) if m.get_type() == "HEARTBEAT" and m.base_mode & 128]
    assert armed and armed[0] == known["armed_us"] * 1000
    assert [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"][-1] == 2
    wind = [p for _, _, p in read_messages(str(out), ("/autopilot/wind",))]
    assert len(wind) == 100 and wind[0]["wind_ned_mps"][:2] == [1.5, -0.5] and wind[0]["source"] == "ArduPilot XKF2"
    meta = read_metadata(str(out))
    assert meta["import"]["firmware"].startswith("ArduCopter V4.5.0") and meta["parameters"]["SYSID_THISMAV"] == "5.0"
    data = src.read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[: len(data) - 5])
    res = import_log(tmp_path / "cut.bin", tmp_path / "cut.mcap")
    assert "truncated" in res.damage and res.frames["HIGHRES_IMU"] > 0


def test_tlog_import_keeps_the_vehicles_frames_byte_for_byte(tmp_path):
    src = tmp_path / "flight.tlog"
    known = write_tlog(src)
    out = tmp_path / "flight.mcap"
    res = import_log(src, out)
    assert res.autopilot == "ArduPilot" and sum(res.frames.values()) == known["vehicle_frames"]
    msgs = frames_of(out)
    # the GCS's heartbeats left out (WIND, an ArduPilot message, is unknown to the service's common dialect)
    assert all(m.get_srcSystem() == 1 for m in msgs if m.get_type() not in ("BAD_DATA", "UNKNOWN_168"))
    assert Counter(m.get_type() for m in msgs)["HEARTBEAT"] == 20
    wind = [p for _, _, p in read_messages(str(out), ("/autopilot/wind",))]
    assert len(wind) == 20 and wind[0]["wind_ned_mps"][0] == pytest.approx(0.0, abs=1e-9)
    assert wind[0]["wind_ned_mps"][1] == pytest.approx(-3.0)  # from the east: the air moves west
    assert read_metadata(str(out))["parameters"]["SYSID_THISMAV"] == "1.0"


def test_not_a_log_is_refused_with_exit_2(tmp_path):
    junk = tmp_path / "notes.txt"
    junk.write_text("these are not the logs you are looking for\n")
    with pytest.raises(NotALog):
        detect(junk)
    empty = tmp_path / "empty.ulg"
    empty.write_bytes(b"")
    for path in (junk, empty, tmp_path / "missing.bin"):
        r = subprocess.run([sys.executable, "-m", "companion", "import", str(path), "--out", str(tmp_path / "o.mcap")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert "companion import:" in r.stderr and "Traceback" not in r.stderr


def test_an_imported_log_replays_and_reviews(tmp_path):
    src = tmp_path / "flight.ulg"
    write_ulog(src)
    out = tmp_path / "flight.mcap"
    r = subprocess.run([sys.executable, "-m", "companion", "import", str(src), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "HIGHRES_IMU 4000" in r.stdout
    cfg = tmp_path / "c.toml"
    cfg.write_text("[link]\nvehicle_sysid = 0\n")
    for cmd in (["replay", str(out), "--config", str(cfg), "--out", str(tmp_path / "r.mcap")],
                ["review", str(tmp_path / "r.mcap"), "--out", str(tmp_path / "review")],
                ["log", "info", str(out)]):
        r = subprocess.run([sys.executable, "-m", "companion", *cmd], capture_output=True, text=True, timeout=600)
        assert r.returncode == 0 and "Traceback" not in r.stderr, (cmd, r.stderr[-2000:])
    assert "/autopilot/wind" in r.stdout
    # the autopilot's wind is carried through the replay, for review to plot beside ours
    from companion.analysis.review import FlightLog

    log = FlightLog.read([str(tmp_path / "r.mcap")])
    assert len(log.autopilot_wind_t) == 20 and log.autopilot_wind_source == "PX4 wind"
    assert np.allclose(log.autopilot_wind[0, :2], [2.0, -1.0])


REAL_LOGS = sorted(REAL.glob("*/*.ulg")) + sorted(REAL.glob("*/*.bin")) if REAL.is_dir() else []


@pytest.mark.skipif(not REAL_LOGS, reason=f"the real flights are not here ({REAL}); they are never copied into "
                                          "the project")
@pytest.mark.parametrize("log", REAL_LOGS, ids=lambda p: p.name)
def test_real_flight_logs_import(log, tmp_path):
    res = import_log(log, tmp_path / "f.mcap")
    assert res.frames["HIGHRES_IMU"] > 1000 and res.frames["GPS_RAW_INT"] > 10 and res.frames["SERVO_OUTPUT_RAW"] > 100
    # px4-recent's v1.17 log has a message header bit-flipped on purpose (its README): said, not hidden
    assert res.frames["HEARTBEAT"] > 10 and bool(res.damage) == ("corrupt" in log.name), res.damage


def test_the_motors_are_read_from_the_configured_port_and_outputs():
    from companion.config_tables import ConfigError
    from companion.link.ingest import FrameParser, Ingest
    from companion.model.measurements import MotorMeasurement
    from companion.model.motors import MotorModel
    from companion.service.config import config_from_table

    cfg = config_from_table({"link": {"motor_port": 1, "motor_outputs": [5, 6, 8, 7]}})
    assert (cfg.link.motor_port, cfg.link.motor_outputs) == (1, (5, 6, 8, 7))
    for bad in ([1, 2, 3], [1, 1, 2, 3], [0, 1, 2, 3], [1, 2, 3, 17], [1.5, 2, 3, 4]):
        with pytest.raises(ConfigError, match="motor_outputs"):
            config_from_table({"link": {"motor_outputs": bad}})
    ingest = Ingest(MotorModel(), 1, 1, cfg.link.motor_port, cfg.link.motor_outputs)
    mav = mavlink_module().MAVLink(None, srcSystem=1, srcComponent=1)
    main = mavlink_module().MAVLink_servo_output_raw_message(1000, 0, *([1900] * 16))
    aux = mavlink_module().MAVLink_servo_output_raw_message(1000, 1, 900, 900, 900, 900, 1400, 1500, 1600, 1700,
                                                            *([0] * 8))
    parser = FrameParser()
    main, aux = (parser.feed(bytes(m.pack(mav)))[0] for m in (main, aux))
    assert ingest.handle(main) == [] and not ingest.rejections  # another port: not the motors, not an error
    out = [m for m in ingest.handle(aux) if isinstance(m, MotorMeasurement)]
    assert out and list(out[0].pwm_us) == [1400, 1500, 1700, 1600]  # motor 3 on output 8, motor 4 on 7


def mavlink_module():
    from pymavlink.dialects.v20 import common

    return common


def test_tlog_import_keeps_frames_pymavlink_does_not_know_from_the_vehicle_only(tmp_path):
    """ESC_STATUS (291) is not in pymavlink's dialects: its MAVLink_unknown has no source, which the
    import read as system 0 and dropped (issue 24: the mast flight's thrust was lost). The source now comes
    from the frame's own header; another system's unknown frames stay out."""
    import struct

    from logwriters import BOOT0_US

    from companion.link.dialect import MAVLink_esc_status_message, mavlink

    src = tmp_path / "flight.tlog"
    write_tlog(src)
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    with src.open("ab") as fh:
        for k in range(30):
            t = 1_700_000_000_000_000 + BOOT0_US + 1000 * k
            esc = MAVLink_esc_status_message(0, BOOT0_US + 1000 * k, [5000 + k, 5100, 5200, 5300], [0.0] * 4, [0.0] * 4)
            fh.write(struct.pack(">Q", t) + bytes(esc.pack(vehicle)))
            fh.write(struct.pack(">Q", t + 1) + bytes(esc.pack(other)))
    res = import_log(src, tmp_path / "flight.mcap")
    assert res.frames["ESC_STATUS"] == 30
    raw = [bytes(d) for _, _, d in read_messages(str(tmp_path / "flight.mcap"), ("/mavlink/in",))]
    esc_frames = [f for f in raw if f[0] == 0xFD and int.from_bytes(f[7:10], "little") == 291]
    assert len(esc_frames) == 30 and all(f[5] == 1 for f in esc_frames)


def test_calibrate_on_an_import_says_to_replay_first(tmp_path):
    """A new user's first try after `companion import` (issue 25, point 18): it said "too little to
    calibrate from (0 IMU samples)" for a whole flight."""
    from companion.analysis.calibrate import calibrate
    from companion.model.airframe import Airframe

    src = tmp_path / "flight.ulg"
    write_ulog(src)
    import_log(src, tmp_path / "flight.mcap")
    with pytest.raises(ValueError, match="run `companion replay"):
        calibrate([str(tmp_path / "flight.mcap")], Airframe())
