"""The fault-injection suite: `companion run` flown through `sitl-stub`'s faults and direct frame injection.

For each fault: the service keeps running (SIGTERM at the end exits 0, no traceback), the wind is
streamed as NaN with HEARTBEAT CRITICAL while it cannot be vouched for, and it is back within its
normal error (flights.NORMAL_ERROR_MPS, held 2 s) within the stated time after the fault ends. The
measured figures are printed (pytest -s) and tabled in docs/reliability.md.
"""

import math
import os
import socket
import sys
import threading
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from flights import fly  # noqa: E402

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

CRITICAL = mavlink.MAV_STATE_CRITICAL
# Stated recovery times, vehicle seconds after the fault ends: a fault the filter rides through must not
# cost more than 5 s; one that restarts the estimator (a gap, a reboot, a new SITL) gets 10 s, its 2 s
# settling time and the convergence of a wind that starts unknown.
RIDE_THROUGH_S = 5.0
RESTART_S = 10.0


def survived(f) -> None:
    assert f.returncode == 0, f.stderr[-3000:]
    assert "Traceback" not in f.stderr, f.stderr[-3000:]


def report(name: str, f, start: float, end: float, during: str = "") -> float:
    rec = f.recovery_s(end)
    share = f.invalid_share(start, end)
    print(f"\nFAULT {name}: recovery {rec:.2f} s after the fault; invalid share during {share:.2f}"
          + (f"; {during}" if during else ""))
    return rec


@pytest.fixture(scope="module")
def link_faults(tmp_path_factory):
    """64 s of case 3 at 2x: byte corruption, duplicates, reordering, GPS fix loss, IMU and motor dropouts.
    The flight goes on 10 s after the last fault ends: room for its stated 5 s and the 2 s hold."""
    faults = ["corrupt:start_s=5,duration_s=5,rate=0.002", "duplicate:start_s=13,duration_s=5,rate=0.3",
              "reorder:start_s=21,duration_s=5,rate=0.3", "gps_fix_loss:start_s=29,duration_s=10",
              "drop_stream:start_s=44,duration_s=1,message=HIGHRES_IMU",
              "drop_stream:start_s=49,duration_s=5,message=SERVO_OUTPUT_RAW"]
    f = fly(tmp_path_factory.mktemp("link"), faults, duration_s=64.0, speed=2.0)
    survived(f)
    return f


def test_corrupted_bytes_are_counted_and_ridden_through(link_faults):
    f = link_faults
    assert f.rejections.get("crc_error", 0) + f.rejections.get("corrupt_frame", 0) > 0
    assert report("corrupt bytes (CRC errors, truncated frames)", f, 5, 10) <= RIDE_THROUGH_S


def test_duplicated_and_reordered_datagrams_are_ridden_through(link_faults):
    f = link_faults
    assert sum(v for k, v in f.rejections.items() if k.endswith("time_not_increasing")) > 0  # the duplicates
    assert report("duplicated datagrams", f, 13, 18) <= RIDE_THROUGH_S
    assert report("reordered datagrams", f, 21, 26) <= RIDE_THROUGH_S


def test_gps_fix_loss_flags_the_wind_invalid_and_recovers(link_faults):
    f = link_faults
    # after the 2 s GPS timeout the wind is not vouched for
    assert f.invalid_share(32, 39) == 1.0
    assert np.all(f.heartbeat_status[(f.heartbeat_t > 32) & (f.heartbeat_t < 39)] == CRITICAL)
    assert report("GPS fix lost for 10 s", f, 29, 39) <= RIDE_THROUGH_S


def test_imu_stream_gone_for_1_s_restarts_the_estimator(link_faults):
    f = link_faults
    assert any("IMU gap" in e for e in f.events)
    # no IMU sample for 0.25 s of wall time: not fresh. Timed on the log's wall clock, where the rule is
    (last, first), = f.imu_gaps(0.4)  # the 1 s of vehicle time is 0.5 s of wall time at 2x
    sent = (f.wind_ns > last + 0.28e9) & (f.wind_ns < first)
    assert sent.sum() >= 1 and np.all(np.isnan(f.wind[sent, 0])), f.wind[sent, 0]
    assert report("IMU stream gone for 1 s", f, 44, 45, "estimator restarted") <= RESTART_S


def test_motor_stream_gone_flags_the_wind_invalid(link_faults):
    f = link_faults
    assert f.invalid_share(50.0, 54) == 1.0  # the thrust is unknown beyond 0.5 s (and the 0.12 s horizon)
    assert report("motor outputs gone for 5 s", f, 49, 54) <= RIDE_THROUGH_S


@pytest.fixture(scope="module")
def outages(tmp_path_factory):
    """70 s at 4x: the whole link gone for 30 s, then a vehicle reboot (its clock restarts)."""
    f = fly(tmp_path_factory.mktemp("outage"), ["drop_stream:start_s=10,duration_s=30,message=ALL",
                                                "reboot:start_s=50"], duration_s=70.0, speed=4.0)
    survived(f)
    return f


def test_link_gone_for_30_s_and_back(outages):
    f = outages
    assert f.invalid_share(11.5, 40) == 1.0  # after 0.25 s of wall time (1 s at 4x)
    assert np.all(f.heartbeat_status[(f.heartbeat_t > 11.5) & (f.heartbeat_t < 40)] == CRITICAL)
    assert report("the whole link gone for 30 s", f, 10, 40, "estimator restarted") <= RESTART_S


def test_vehicle_reboot(outages):
    f = outages
    assert any("reboot" in e for e in f.events)
    assert report("vehicle reboot (clock restarts at 0)", f, 50, 50) <= RESTART_S


def test_sitl_restarted_mid_flight(tmp_path):
    f = fly(tmp_path, [], duration_s=35.0, speed=4.0, restart_sitl_at_s=15.0)
    survived(f)
    assert any("reboot" in e for e in f.events)
    assert report("SITL restarted mid-flight (a new process, a new boot)", f, 15, 15) <= RESTART_S


def _injector(port: int, stop: threading.Event, log: dict) -> None:
    """Direct injection into the service's port while the SITL flies, one kind per wall-clock second."""
    rng = np.random.default_rng(7)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    stranger = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    t0 = time.monotonic()

    def imu(mav, t_us, a=(0.0, 0.0, -9.81), g=(0.0, 0.0, 0.0)):
        return bytes(mavlink.MAVLink_highres_imu_message(t_us, *a, *g, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0).pack(mav))

    while not stop.is_set():
        phase = int(time.monotonic() - t0)
        if phase in (3, 5, 7, 9, 11, 12):
            window = log.setdefault("windows", {}).setdefault(min(phase, 11), [time.time_ns(), 0])
            window[1] = time.time_ns()
        if phase == 3:  # random bytes and truncated frames
            junk = rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
            sock.sendto(junk, ("127.0.0.1", port))
            sock.sendto(imu(vehicle, 1)[: int(rng.integers(1, 20))], ("127.0.0.1", port))
            log["junk"] = log.get("junk", 0) + 2
        elif phase == 5:  # another system's frames, with wild values
            sock.sendto(imu(stranger, 10**12, a=(1e9, 0.0, 0.0)), ("127.0.0.1", port))
            log["stranger"] = log.get("stranger", 0) + 1
        elif phase == 7:  # NaN, Inf and absurd values from the vehicle's own sysid
            bad = [(math.nan, 0, 0), (math.inf, 0, 0), (0, 0, 1e6)]
            sock.sendto(imu(vehicle, 2**60, a=bad[int(rng.integers(0, 3))]), ("127.0.0.1", port))
            sock.sendto(bytes(mavlink.MAVLink_gps_raw_int_message(2**60, 3, 10**9, 10**9, 0, 1, 1, 0, 0, 5).pack(
                vehicle)), ("127.0.0.1", port))
            log["absurd"] = log.get("absurd", 0) + 2
        elif phase == 9:  # timestamps: one far ahead, one far back, one repeated
            for t_us in (10**13, 1, 0):
                sock.sendto(imu(vehicle, t_us), ("127.0.0.1", port))
            log["time"] = log.get("time", 0) + 3
        elif phase in (11, 12):  # a flood: 10 x the IMU rate of stale samples
            for _ in range(20):
                sock.sendto(imu(vehicle, 1000), ("127.0.0.1", port))
            log["flood"] = log.get("flood", 0) + 20
        time.sleep(0.01)


def test_injected_garbage_strangers_absurd_values_time_glitches_and_a_flood(tmp_path, monkeypatch):
    import flights

    port_holder = {}
    real_free = flights.free_udp_port

    def grab_port():
        port_holder["port"] = real_free()
        return port_holder["port"]

    monkeypatch.setattr(flights, "free_udp_port", grab_port)
    stop, log = threading.Event(), {}
    # the phases are timed from the SITL's start (its truth file appears), not from the service's: on a
    # loaded machine the two start-ups take seconds, and a fault before the first IMU sample is not one
    thread = threading.Thread(target=lambda: (_wait_port(port_holder), _wait_file(tmp_path / "truth-0.mcap", stop),
                                              _injector(port_holder["port"], stop, log)))
    thread.start()
    try:
        f = flights.fly(tmp_path, [], duration_s=36.0, speed=2.0)
    finally:
        stop.set()
        thread.join()
    survived(f)
    assert log.get("flood", 0) >= 1000 and log.get("time", 0) >= 3
    r = f.rejections
    assert r.get("wrong_source", 0) > 0 and r.get("imu_nonfinite", 0) + r.get("imu_out_of_range", 0) > 0
    assert r.get("imu_time_jump", 0) > 1000  # the flood of stale samples, and the lone glitches
    assert not any("reboot" in e for e in f.events)  # a lone backward timestamp is not a reboot
    names = {3: "random bytes and truncated frames", 5: "frames from another sysid",
             7: "NaN, Inf and absurd values", 9: "timestamps far ahead, far back, repeated",
             11: "a flood at 10x the IMU rate"}
    for phase, (start_ns, end_ns) in sorted(log["windows"].items()):
        start, end = f.sim_time_of(start_ns), f.sim_time_of(end_ns)
        assert report(f"injected: {names[phase]}", f, start, end) <= RIDE_THROUGH_S
        if start > 5.0:  # once the estimator has settled, none of it may cost the estimate
            assert f.invalid_share(start, end + 1.0) < 0.05


def _wait_port(holder):
    while "port" not in holder:
        time.sleep(0.01)


def _wait_file(path, stop):
    while not path.exists() and not stop.is_set():
        time.sleep(0.01)
    time.sleep(0.5)  # its first frames on their way
