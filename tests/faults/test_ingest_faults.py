"""Faults checked in-process, without a flight: the SERVO_OUTPUT_RAW uint32 wrap and a full log disk."""

import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.ingest import FrameParser, Ingest  # noqa: E402
from companion.logs.channels import CHANNELS  # noqa: E402
from companion.logs.logbook import Logbook  # noqa: E402
from companion.model.measurements import MotorMeasurement  # noqa: E402
from companion.model.motors import MotorModel  # noqa: E402

U32 = 2**32


def test_servo_output_raw_uint32_wrap_keeps_the_motor_clock_continuous():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser, ingest = FrameParser(), Ingest(MotorModel())
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    frames = [hb]
    motor_t = []
    for k in range(200):  # 71.58 min after boot, 20 ms apart: the uint32 microseconds wrap at k = 100
        t_us = U32 - 100 * 20_000 + k * 20_000
        frames.append(mavlink.MAVLink_highres_imu_message(t_us, 0, 0, -9.81, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F, 0))
        frames.append(mavlink.MAVLink_servo_output_raw_message(t_us % U32, 0, 1500, 1500, 1500, 1500, 0, 0, 0, 0))
    for msg in frames:
        for m in parser.feed(bytes(msg.pack(mav))):
            motor_t += [x.t_s for x in ingest.handle(m) if isinstance(x, MotorMeasurement)]
    assert len(motor_t) == 200 and not ingest.rejections
    assert all(b - a == pytest.approx(0.02, abs=1e-6) for a, b in zip(motor_t, motor_t[1:], strict=False))


@pytest.mark.parametrize("synchronous", [False, True])
def test_a_full_log_disk_stops_logging_loudly_and_nothing_else(capsys, synchronous):
    log = Logbook("/tmp", CHANNELS, {}, file_path="/dev/full", synchronous=synchronous, flush_interval_s=0.0)
    for k in range(2000):
        log.put("/mavlink/in", k, b"\xfd" * 40, block=True)
    log.close()
    assert log.error is not None and "No space left" in log.error
    assert "LOG WRITE FAILED" in capsys.readouterr().err
