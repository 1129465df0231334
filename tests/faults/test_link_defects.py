"""The link defects of issue 15, each checked in-process: a late motor frame at the uint32 wrap, a reorder
window that grew without bound, reordering within one stream, repeated GPS fixes, writes that a serial
port or a TCP client cannot take at once, and a WIND_COV burst after a stall."""

import asyncio
import os
import socket
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.ingest import FrameParser, Ingest  # noqa: E402
from companion.link.transport import Link  # noqa: E402
from companion.model.measurements import GpsMeasurement, ImuMeasurement, MotorMeasurement  # noqa: E402
from companion.model.motors import MotorModel  # noqa: E402
from companion.service import reorder as reorder_module  # noqa: E402
from companion.service.reorder import ReorderWindow  # noqa: E402

U32 = 2**32
MAV = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
HEARTBEAT = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def imu(t_us):
    return mavlink.MAVLink_highres_imu_message(t_us, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0)


def servo(t_us):
    return mavlink.MAVLink_servo_output_raw_message(t_us % U32, 0, 1500, 1500, 1500, 1500, 0, 0, 0, 0)


def gps(t_us):
    return mavlink.MAVLink_gps_raw_int_message(t_us, 3, 473_977_420, 85_455_940, 500_000, 100, 100, 0, 0, 10)


def through(msgs, window_s=0.02):
    """The items of these frames after ingest and the reorder window, in the order the estimator gets them,
    and the ingest (its counters)."""
    parser, ingest = FrameParser(), Ingest(MotorModel(), reorder_window_s=window_s)
    window = ReorderWindow(window_s, ingest.reject)
    out = []
    for msg in [HEARTBEAT] + msgs:
        for m in parser.feed(bytes(msg.pack(MAV))):
            for item in ingest.handle(m):
                if hasattr(item, "t_s") and not hasattr(item, "armed"):
                    window.push(item)
        out.extend(window.pop_due())
    return out, ingest, window


def test_a_late_motor_frame_at_the_uint32_wrap_does_not_move_the_motor_clock():
    msgs = []
    base = U32 - 50 * 20_000  # 50 frames before the wrap, 20 ms apart
    for k in range(120):
        t_us = base + k * 20_000
        msgs += [imu(t_us), servo(t_us)]
        if k == 52:  # just after the wrap, a frame from 30 ms before it arrives late
            msgs.append(servo(U32 - 30_000))
    out, ingest, window = through(msgs)
    motor_t = [x.t_s for x in out if isinstance(x, MotorMeasurement)]
    imu_t = [x.t_s for x in out if isinstance(x, ImuMeasurement)]
    assert len(motor_t) >= 118
    assert all(0 < b - a < 0.05 for a, b in zip(motor_t, motor_t[1:], strict=False)), "the motor clock jumped"
    assert abs(motor_t[-1] - imu_t[-1]) < 0.05
    assert len(window) < 10  # nothing stuck in the window


def test_the_reorder_window_refuses_items_ahead_of_the_imu_clock_and_is_bounded_without_one():
    counts = {}
    window = ReorderWindow(0.02, lambda reason: counts.__setitem__(reason, counts.get(reason, 0) + 1))
    window.push(ImuMeasurement(10.0, None, None))
    assert not window.push(MotorMeasurement(10.0 + 3600.0, None, 0.0, None))
    assert counts == {"ahead_of_imu_clock": 1}
    empty = ReorderWindow(0.02, lambda reason: counts.__setitem__(reason, counts.get(reason, 0) + 1))
    for k in range(reorder_module.MAX_ITEMS + 500):  # fixes with no IMU at all: nothing is ever released
        empty.push(GpsMeasurement(k * 0.1, None))
    assert len(empty) == reorder_module.MAX_ITEMS and counts["reorder_window_full"] == 500


def test_samples_reordered_within_one_stream_reach_the_estimator_in_order():
    t = [1_000_000 + 5_000 * k for k in range(200)]
    swapped = []
    for k in range(0, 200, 2):  # every pair of IMU samples arrives the wrong way round
        swapped += [imu(t[k + 1]), imu(t[k])]
    out, ingest, _ = through(swapped)
    got = [x.t_s for x in out]
    assert got == sorted(got) and len(got) >= 195, ingest.rejections  # the newest 4 still held
    assert not ingest.rejections


def test_a_duplicated_sample_is_still_refused_and_a_repeated_fix_is_not_an_error():
    out, ingest, _ = through([imu(1_000_000), imu(1_005_000), imu(1_005_000), gps(1_000_000), gps(1_000_000),
                              imu(1_200_000)])
    assert ingest.rejections["imu_time_not_increasing"] == 1
    assert ingest.repeated["gps"] == 1 and "gps_time_not_increasing" not in ingest.rejections
    assert sum(isinstance(x, GpsMeasurement) for x in out) == 1


def test_a_serial_write_the_port_takes_in_part_is_finished_later():
    """A pipe stands in for the serial port: its buffer (64 KiB) takes a 200 KiB write only in part."""
    async def main():
        r, w = os.pipe()
        os.set_blocking(w, False)
        os.set_blocking(r, False)
        link = Link("/dev/null:57600", lambda data: None)

        class Port:
            def fileno(self):
                return w

        link._serial = Port()
        payload = bytes(range(256)) * 800  # 200 KiB
        link.send(payload)
        got = bytearray()
        deadline = time.monotonic() + 10
        while len(got) < len(payload) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
            try:
                got += os.read(r, 1 << 16)
            except BlockingIOError:
                pass
        link._close_serial()
        os.close(r)
        os.close(w)
        return bytes(got), payload, link.stats

    got, payload, stats = asyncio.run(main())
    assert got == payload
    assert stats.bytes_out == len(payload) and stats.send_errors == 0


def test_a_tcp_client_that_stops_reading_does_not_grow_the_send_buffer():
    async def main():
        server = Link(f"tcpin:127.0.0.1:{_free_port()}", lambda data: None)
        await server.start()
        client = socket.create_connection(("127.0.0.1", server.port))
        client.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        for _ in range(200):
            if server._tcp_transports:
                break
            await asyncio.sleep(0.01)
        for _ in range(20_000):  # 20 MB, never read
            server.send(b"x" * 1000)
            if _ % 500 == 0:
                await asyncio.sleep(0)
        buffered = max(tr.get_write_buffer_size() for tr in server._tcp_transports)
        stats = server.stats
        client.close()
        await server.close()
        return buffered, stats

    buffered, stats = asyncio.run(main())
    assert buffered <= 1 << 20
    assert stats.send_dropped > 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_wind_cov_timer_does_not_burst_after_a_stall(tmp_path, monkeypatch):
    """The timer's clock stalls for 1 s (ten periods at 10 Hz): it sends once and keeps its pace, not ten at
    once to catch up."""
    from companion.service import app as app_module
    from companion.service.config import ServiceConfig

    svc = app_module.WindService(ServiceConfig(), log_dir=str(tmp_path))
    svc.ingest.sysid = 1
    clock = {"t": 100.0}
    sent = []
    monkeypatch.setattr(app_module.time, "monotonic", lambda: clock["t"])
    svc.outputs.send = lambda msg: sent.append(clock["t"])
    svc.wind_cov_message = lambda: None

    class Done(Exception):
        pass

    sleeps = []

    async def fake_sleep(seconds):
        sleeps.append(seconds)
        if len(sleeps) == 5:
            clock["t"] += 1.0  # the stall
        clock["t"] += seconds
        if len(sleeps) > 30:
            raise Done

    monkeypatch.setattr(app_module.asyncio, "sleep", fake_sleep)
    with pytest.raises(Done):
        asyncio.run(svc._wind_cov_loop())
    svc.log.close()
    gaps = [b - a for a, b in zip(sent, sent[1:], strict=False)]
    assert min(gaps) > 0.05, gaps  # never two sends at once


def test_a_motor_clock_quiet_for_half_an_hour_unwraps_against_the_imu():
    """Motors quiet from 3000 s to 5400 s while the IMU runs on: the wrap count follows the newer clock."""
    msgs = [imu(3_000_000_000), servo(3_000_000_000)]
    msgs += [imu(t) for t in range(3_000_005_000, 5_400_000_000, 50_000_000)]  # the IMU, sparse here
    msgs += [imu(5_400_000_000 + 5_000 * k) for k in range(1, 10)] + [servo(5_400_020_000), servo(5_400_040_000)]
    out, ingest, _ = through(msgs)
    assert not ingest.rejections.get("motors_time_not_increasing"), ingest.rejections
    assert ingest._last_t["motors"] == pytest.approx(5400.04)  # the jump confirmed by the next report


def test_a_utc_fix_that_came_while_the_imu_stalled_ages_out_of_the_arrival_offset():
    from companion.link import ingest as ingest_module

    utc0 = 1_797_000_000_000_000
    msgs = []
    for k in range(200):  # 10 Hz fixes, 0.1 s latency; the IMU stalls for 0.5 s at k = 50
        t_us = 1_000_000 + 100_000 * k
        if not 50 <= k < 55:
            msgs += [imu(t_us + 5_000 * j) for j in range(1, 21)]  # up to the fix's arrival, 0.1 s after it
        msgs.append(gps(utc0 + t_us))
    out, ingest, _ = through(msgs, window_s=0.02)
    assert ingest.utc_offset_source == "arrival"
    error_s = (utc0 - ingest._utc_offset_us) * 1e-6  # short of the truth by the least latency seen lately
    assert 0.09 <= error_s <= 0.11, error_s
    assert ingest_module.UTC_ARRIVAL_FIXES < 145  # the stalled fixes are long out of the window
