"""GPS_RAW_INT's time base (issue 15, part 4): fixes stamped in UTC, as current PX4 main sends them, give
the same estimate as fixes stamped in boot time when SYSTEM_TIME is streamed, and start the estimator
without it; a switch from boot time to UTC mid-flight loses no fix."""

import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.service.app import WindService  # noqa: E402
from companion.service.config import ServiceConfig  # noqa: E402
from sitl_stub.mavlink_vehicle import SitlVehicle  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

UTC_AT_BOOT_US = 1_797_000_000_000_000  # December 2026


class Capture:
    def __init__(self):
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.datagrams = []

    def write(self, b):
        self.datagrams.append(bytes(b))

    def recv_match(self, blocking=False):
        return None


@pytest.fixture(scope="module")
def flight():
    cap = Capture()
    SitlVehicle(load_scenario("case3"), 0, cap).run(8.0, speed=1e9)
    return cap.datagrams


def restamped(datagrams, utc_from_s=0.0, system_time=True, system_time_off_s=0.0):
    """The same frames with each fix at or after ``utc_from_s`` stamped in UTC, and SYSTEM_TIME once a
    second (as PX4 streams it) when ``system_time``, its clock ``system_time_off_s`` off the GPS's."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out_mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out, next_system_time_s, boot_ms = [], 0.0, 0
    for d in datagrams:
        for m in parser.parse_buffer(d) or []:
            if m.get_type() == "BAD_DATA":
                continue
            if m.get_type() == "GPS_RAW_INT" and m.time_usec * 1e-6 >= utc_from_s:
                m.time_usec += UTC_AT_BOOT_US
            out_mav.seq = m.get_seq()
            out.append(bytes(m.pack(out_mav)))
            if m.get_type() == "HIGHRES_IMU":
                boot_ms = m.time_usec // 1000
            due = m.get_type() == "HEARTBEAT" and next_system_time_s == 0.0 or \
                m.get_type() == "HIGHRES_IMU" and 0.0 < next_system_time_s <= boot_ms * 1e-3
            if system_time and due:
                off_us = int(system_time_off_s * 1e6)
                out.append(bytes(mavlink.MAVLink_system_time_message(UTC_AT_BOOT_US + boot_ms * 1000 + off_us,
                                                                     boot_ms).pack(out_mav)))
                next_system_time_s = boot_ms * 1e-3 + 1.0
    return out


def run(tmp_path, datagrams):
    svc = WindService(ServiceConfig(), str(tmp_path))
    for d in datagrams:
        svc.on_bytes(d)
    svc.log.close()
    return svc


def test_utc_fixes_with_system_time_give_the_boot_time_estimate(tmp_path, flight):
    boot = run(tmp_path / "boot", restamped(flight, utc_from_s=1e9))
    utc = run(tmp_path / "utc", restamped(flight, utc_from_s=0.0))
    assert boot.estimator is not None and utc.estimator is not None
    assert utc.ingest.gps_time_base == "utc" and utc.ingest.utc_offset_source == "SYSTEM_TIME"
    assert utc.ingest.accepted["GPS_RAW_INT"] == boot.ingest.accepted["GPS_RAW_INT"] > 50
    assert utc.estimator.t_s == boot.estimator.t_s
    assert np.array_equal(utc.estimator.mean.wind_ned, boot.estimator.mean.wind_ned)


def test_utc_fixes_without_system_time_start_the_estimator_within_3_s(tmp_path, flight):
    utc = run(tmp_path, restamped(flight, utc_from_s=0.0, system_time=False))
    assert utc.ingest.utc_offset_source == "arrival"
    offset_error_s = (UTC_AT_BOOT_US - utc.ingest._utc_offset_us) * 1e-6
    # short by the fix's latency; ahead by at most an IMU period (a fix sent before the IMU sample of its instant)
    assert -0.006 <= offset_error_s < 0.3
    assert utc.estimator is not None and utc.estimator.t_s > 7.0
    # only a fix before the first IMU sample cannot be mapped
    assert utc.ingest.rejections["gps_utc_unmapped"] <= 1
    assert not any(k.startswith("gps") and k != "gps_utc_unmapped" for k in utc.ingest.rejections)
    started = [e for e in utc.events if e.startswith("estimator started")]
    assert started and float(started[0].split("t=")[1].split(" ")[0]) < 3.0


def test_a_switch_from_boot_time_to_utc_mid_flight_loses_no_fix(tmp_path, flight):
    boot = run(tmp_path / "boot", restamped(flight, utc_from_s=1e9))
    switched = run(tmp_path / "switch", restamped(flight, utc_from_s=4.0))
    assert switched.ingest.accepted["GPS_RAW_INT"] == boot.ingest.accepted["GPS_RAW_INT"]
    assert not any(k.startswith("gps") for k in switched.ingest.rejections), switched.ingest.rejections
    assert any("UTC" in e for e in switched.events)
    assert np.array_equal(switched.estimator.mean.wind_ned, boot.estimator.mean.wind_ned)


@pytest.mark.parametrize("off_s", [3.0, -2.0])
def test_a_system_clock_off_the_gps_is_not_trusted_to_map_the_fixes(tmp_path, flight, off_s):
    """Issue 25, point 5: SYSTEM_TIME is the autopilot's clock (PX4 steps it only when 5 s off the GPS; a board
    clock that survives power-off starts seconds off). Taken blindly it shifted every UTC fix by its error;
    held against the fixes' own arrival, it is refused, said, and the fixes are mapped by their arrival."""
    utc = run(tmp_path, restamped(flight, utc_from_s=0.0, system_time_off_s=off_s))
    assert utc.ingest.utc_offset_source == "arrival"
    assert utc.ingest.system_time_off_s == pytest.approx(off_s, abs=0.3)
    assert any("SYSTEM_TIME's clock is" in e for e in utc.events)
    offset_error_s = (UTC_AT_BOOT_US - utc.ingest._utc_offset_us) * 1e-6
    assert -0.006 <= offset_error_s < 0.3  # as good as without SYSTEM_TIME
    assert utc.estimator is not None and utc.ingest.accepted["GPS_RAW_INT"] > 50
