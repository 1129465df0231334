"""Autopilot profiles and stream negotiation (issue 15, parts 1, 2, 3, 5, 7), in-process: the requests and
what each answer leads to, the achieved rates and their warnings, the IMU and motor messages of real
autopilots read in SI units, and ArduPilot's WIND for Mission Planner."""

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.ingest import FrameParser, Ingest  # noqa: E402
from companion.link.profiles import ARDUPILOT, PX4, profile_for  # noqa: E402
from companion.model.measurements import ImuMeasurement, MotorMeasurement  # noqa: E402
from companion.model.motors import MotorModel  # noqa: E402
from companion.service.config import LinkConfig, ServiceConfig  # noqa: E402
from companion.service.outputs import Outputs  # noqa: E402
from companion.service.supervision import StreamSupervisor  # noqa: E402

ENC = mavlink.MAVLink(None, 250, 191)
SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def supervisor(profile, events=None, selected=None):
    sent, clock = [], Clock()
    events = [] if events is None else events
    sup = StreamSupervisor(LinkConfig(), sent.append, ENC, lambda text, sev: events.append(text), 0.0, profile,
                           (lambda s, m: selected.__setitem__(s, m)) if selected is not None else (lambda s, m: None),
                           clock)
    return sup, sent, clock, events


def accepting_px4(events):
    """A PX4 supervisor whose every stream request was ACCEPTED: (supervisor, what it sent, its clock)."""
    sup, sent, clock, _ = supervisor(PX4, events)
    sup.request_streams(1)
    for _ in range(8):
        sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED))
    return sup, sent, clock


def ack(result, target=(250, 191)):
    return mavlink.MAVLink_command_ack_message(SET_INTERVAL, result, 0, 0, *target)


def asked(msg):
    return {v: k for k, v in vars(mavlink).items() if k.startswith("MAVLINK_MSG_ID_")}[int(msg.param1)][15:]


def test_the_profile_follows_the_heartbeat_unless_the_config_names_one():
    assert profile_for("auto", mavlink.MAV_AUTOPILOT_PX4) is PX4
    assert profile_for("auto", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) is ARDUPILOT
    assert profile_for("auto", mavlink.MAV_AUTOPILOT_GENERIC).name == "generic"
    assert profile_for("px4", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA) is PX4


def test_requests_go_one_at_a_time_and_a_denied_imu_falls_back_to_raw_imu():
    selected, events = {}, []
    sup, sent, clock, _ = supervisor(ARDUPILOT, events, selected)
    sup.request_streams(1)
    assert len(sent) == 1 and asked(sent[0]) == "HIGHRES_IMU"  # one in flight: an ACK names no message
    sup.on_ack(ack(mavlink.MAV_RESULT_DENIED))  # ArduCopter 4.5: no HIGHRES_IMU
    assert asked(sent[-1]) == "RAW_IMU" and selected["imu"] == "RAW_IMU"
    assert any("HIGHRES_IMU denied" in e and "RAW_IMU" in e for e in events)
    sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED))
    assert sup.health()["imu"] == {"message": "RAW_IMU", "request": "accepted", "rate_hz": 0.0, "state": "missing"}
    for _ in range(10):
        sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED))
    assert [asked(m) for m in sent] == ["HIGHRES_IMU", "RAW_IMU", "GPS_RAW_INT", "SERVO_OUTPUT_RAW",
                                        "ATTITUDE_QUATERNION", "EXTENDED_SYS_STATE", "SYSTEM_TIME"]


def test_an_ack_to_someone_else_is_not_ours():
    sup, sent, clock, _ = supervisor(PX4)
    sup.request_streams(1)
    sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED, target=(255, 190)))  # the ground station's request
    assert len(sent) == 1 and sup.health()["imu"]["request"] == "not sent"


def test_an_unanswered_request_is_sent_again_with_back_off():
    sup, sent, clock, _ = supervisor(PX4)
    sup.request_streams(1)
    times, all_sent = [clock.t], [clock.t]
    for _ in range(160):  # 80 s, never an answer
        clock.t += 0.5
        n = len(sent)
        sup.check(1)
        if len(sent) > n:
            all_sent.append(clock.t)
            if asked(sent[-1]) == "HIGHRES_IMU":
                times.append(clock.t)
    gaps = np.diff(times)
    assert len(times) >= 4 and all(b >= a for a, b in zip(gaps, gaps[1:], strict=False))  # never faster
    # one command at a time, each given its timeout and a grace for a late answer: at most one per 2 s
    assert np.min(np.diff(all_sent)) >= 2.0
    confirmations = [m.confirmation for m in sent if asked(m) == "HIGHRES_IMU"]
    assert confirmations[:3] == [0, 1, 2]  # a retransmission counts up, as the command protocol asks


def test_rates_are_measured_and_a_slow_stream_is_named_with_its_parameter():
    events = []
    sup, sent, clock = accepting_px4(events)  # PX4 accepts whatever rate it can reach
    for step in range(1000):  # 10 s: the IMU at 50 Hz (IMU_INTEG_RATE too low), the rest as asked
        clock.t += 0.01
        if step % 2 == 0:
            sup.frame("HIGHRES_IMU")
        sup.frame("SERVO_OUTPUT_RAW")
        if step % 10 == 0:
            sup.frame("GPS_RAW_INT")  # whatever its fix: the stream arrives
        sup.frame("ATTITUDE_QUATERNION")
        if step % 50 == 0:
            sup.check(1)
    h = sup.health()
    assert h["imu"]["rate_hz"] == pytest.approx(50, abs=3) and h["imu"]["state"] == "low"
    assert h["motors"]["rate_hz"] == pytest.approx(100, abs=5) and h["motors"]["state"] == "ok"
    assert h["gps"]["state"] == "ok"
    low = [e for e in events if e.startswith("stream imu at")]
    assert len(low) == 1 and "IMU_INTEG_RATE" in low[0], events


def _stream_for(sup, clock, seconds, kinds):
    """``seconds`` of 100 Hz frames of ``kinds``, checked every half second, every request accepted."""
    for step in range(int(seconds * 100)):
        clock.t += 0.01
        for kind in kinds:
            sup.frame(kind)
        if step % 50 == 0:
            sup.check(1)
            for _ in range(3):
                sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED))


def test_a_stream_never_heard_is_missing_and_one_gone_quiet_is_lost_and_asked_for_alone():
    events = []
    sup, sent, clock = accepting_px4(events)
    _stream_for(sup, clock, 5.0, ("HIGHRES_IMU", "GPS_RAW_INT", "ATTITUDE_QUATERNION"))  # all but the motors
    assert sup.health()["motors"]["state"] == "missing"
    assert any(e.startswith("stream motors missing") for e in events) and not any("lost" in e for e in events)
    n = len(sent)
    _stream_for(sup, clock, 4.0, ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "SERVO_OUTPUT_RAW"))  # the GPS goes quiet
    assert "stream gps lost" in events
    again = {asked(m) for m in sent[n:]}
    assert "GPS_RAW_INT" in again and "HIGHRES_IMU" not in again and "ATTITUDE_QUATERNION" not in again


def _frames(ingest, msgs, sysid=1):
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    parser, out = FrameParser(), []
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3)
    for m in [hb] + msgs:
        for f in parser.feed(bytes(m.pack(mav))):
            out += ingest.handle(f)
    return out


def test_raw_imu_and_scaled_imu_are_read_in_si_units_and_only_the_selected_one():
    ingest = Ingest(MotorModel())
    ingest.imu_message = "RAW_IMU"
    raw = mavlink.MAVLink_raw_imu_message(5_000_000, 12, -25, -1000, 100, -200, 300, 0, 0, 0)
    scaled = mavlink.MAVLink_scaled_imu2_message(5_010, 0, 0, -1000, 0, 0, 0, 0, 0, 0)
    out = [x for x in _frames(ingest, [raw, scaled]) if isinstance(x, ImuMeasurement)]
    assert ingest.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert len(out) == 1 and out[0].t_s == 5.0  # SCALED_IMU2 is not the IMU stream here
    assert np.allclose(out[0].accel_body_mps2, np.array([12, -25, -1000]) * 9.80665e-3)
    assert np.allclose(out[0].gyro_body_rps, [0.1, -0.2, 0.3])
    ingest.imu_message = "SCALED_IMU2"
    out = [x for x in _frames(ingest, [mavlink.MAVLink_scaled_imu2_message(5_010, 0, 0, -1000, 0, 0, 0, 0, 0, 0)])
           if isinstance(x, ImuMeasurement)]
    assert len(out) == 1 and out[0].t_s == pytest.approx(5.01)  # ms since boot


@pytest.mark.parametrize("encoding, half, stop", [("dshot", 1054, 0),  # 1999 x DSHOT_MIN (0.055) is zero throttle
                                                  ("dronecan", 4096, 0), ("range", 575, 150)])
def test_motor_encodings_are_read_into_the_motor_model(encoding, half, stop):
    mm = MotorModel()
    ingest = Ingest(mm, motor_encoding=encoding, motor_range=(150.0, 1000.0))
    out = _frames(ingest, [mavlink.MAVLink_servo_output_raw_message(1_000_000, 0, half, half, half, half, 0, 0, 0, 0),
                           mavlink.MAVLink_servo_output_raw_message(1_020_000, 0, stop, stop, stop, stop, 0, 0, 0, 0)])
    motors = [x for x in out if isinstance(x, MotorMeasurement)]
    assert len(motors) == 2 and not ingest.rejections
    assert np.allclose(motors[0].pwm_us, 1500.0, atol=1.0)  # about half throttle, as in PWM
    assert motors[0].thrust_n == pytest.approx(float(mm.pwm_to_wrench(np.full(4, 1500.0))[0]), rel=0.01)
    assert motors[1].thrust_n == pytest.approx(0.0, abs=1e-9)
    _frames(ingest, [mavlink.MAVLink_servo_output_raw_message(1_040_000, 0, 9000, 9000, 9000, 9000, 0, 0, 0, 0)])
    assert ingest.rejections["motor_out_of_range"] == 1


def test_dronecan_outputs_of_a_disarmed_vehicle_read_as_stopped_motors_not_errors():
    """Issue 25, point 8: PX4 sends DroneCAN ESCs no command while disarmed and reports UINT16_MAX
    (uavcan/actuators/esc.hpp, DISARMED_OUTPUT_VALUE); it was refused as out of range on every power-up."""
    ingest = Ingest(MotorModel(), motor_encoding="dronecan")
    out = _frames(ingest, [mavlink.MAVLink_servo_output_raw_message(1_000_000, 0, 65535, 65535, 65535, 65535,
                                                                     0, 0, 0, 0)])
    motors = [x for x in out if isinstance(x, MotorMeasurement)]
    assert len(motors) == 1 and motors[0].thrust_n == 0.0 and not ingest.rejections
    _frames(ingest, [mavlink.MAVLink_servo_output_raw_message(1_020_000, 0, 65534, 0, 0, 0, 0, 0, 0, 0)])
    assert ingest.rejections["motor_out_of_range"] == 1  # any other value beyond 8191 is still refused


def test_dshot_read_as_pwm_is_refused_not_taken_for_zero_thrust():
    ingest = Ingest(MotorModel())
    _frames(ingest, [mavlink.MAVLink_servo_output_raw_message(1_000_000, 0, 1000, 1000, 1000, 1000, 0, 0, 0, 0),
                     mavlink.MAVLink_servo_output_raw_message(1_020_000, 0, 400, 400, 400, 400, 0, 0, 0, 0)])
    assert ingest.rejections["motor_out_of_range"] == 1


def test_actuator_output_status_carries_the_motors_when_selected():
    ingest = Ingest(MotorModel(), motor_outputs=(5, 6, 8, 7))
    ingest.motor_message = "ACTUATOR_OUTPUT_STATUS"
    values = [0.0] * 32
    values[4:8] = [1500.0, 1600.0, 1700.0, 1800.0]
    out = _frames(ingest, [mavlink.MAVLink_actuator_output_status_message(7_000_000, 0xFF, values)])
    motors = [x for x in out if isinstance(x, MotorMeasurement)]
    assert len(motors) == 1 and motors[0].t_s == 7.0
    assert motors[0].pwm_us.tolist() == [1500.0, 1600.0, 1800.0, 1700.0]


def test_the_wind_message_is_filled_as_the_ardupilot_definition_says():
    cls = ardupilotmega.MAVLink_wind_message
    assert cls.id == 168 and cls.fieldnames == ["direction", "speed", "speed_z"]
    units = cls.fieldunits_by_name
    assert units["direction"] == "deg" and units["speed"] == "m/s" and units["speed_z"] == "m/s"
    outputs = Outputs(ServiceConfig().output, 1, lambda *a: None, lambda: 0)
    nan = float("nan")
    # a wind blowing toward the east (from the west, 270 degrees) at 3 m/s, and 0.5 m/s down
    cov = mavlink.MAVLink_wind_cov_message(0, 0.0, 3.0, 0.5, 0.1, 0.1, 100.0, 0.5, 0.5)
    wind = outputs.wind_message(cov)
    buf = bytes(wind.pack(mavlink.MAVLink(None, 1, 191)))
    decoded = ardupilotmega.MAVLink(None).parse_buffer(buf)[0]
    assert decoded.get_type() == "WIND"
    assert (decoded.direction % 360.0) == pytest.approx(270.0) and decoded.speed == pytest.approx(3.0)
    assert decoded.speed_z == pytest.approx(0.5)
    north = outputs.wind_message(mavlink.MAVLink_wind_cov_message(0, -2.0, 0.0, 0.0, 0, 0, 0, 0, 0))
    assert north.direction % 360.0 == pytest.approx(0.0)  # blowing south: from the north
    assert outputs.wind_message(mavlink.MAVLink_wind_cov_message(0, nan, nan, nan, nan, nan, 0, 0, 0)) is None
    assert math.isnan(outputs.wind_message(mavlink.MAVLink_wind_cov_message(0, 1.0, 1.0, nan, 0, 0, 0, 0, 0)).speed_z)


def test_the_imu_low_pass_delay_is_taken_out_of_the_sample_time():
    """[link] imu_filter_hz = 20: a second-order Butterworth's low-frequency delay, sqrt(2) / (2 pi 20 Hz)."""
    ingest = Ingest(MotorModel(), imu_filter_hz=20.0)
    ingest.imu_message = "RAW_IMU"
    out = [x for x in _frames(ingest, [mavlink.MAVLink_raw_imu_message(5_000_000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)])
           if isinstance(x, ImuMeasurement)]
    assert out[0].t_s == pytest.approx(5.0 - math.sqrt(2.0) / (2.0 * math.pi * 20.0), abs=1e-12)
    assert Ingest(MotorModel()).imu_lag_s == 0.0


def test_a_stream_whose_message_never_comes_is_read_from_another_candidate_that_does():
    """No answer to the HIGHRES_IMU request (lost, or a replayed log), but RAW_IMU streams: taken after 50."""
    selected, events = {}, []
    sup, sent, clock, _ = supervisor(ARDUPILOT, events, selected)
    sup.request_streams(1)
    for _ in range(49):
        sup.frame("RAW_IMU")
    assert selected["imu"] == "HIGHRES_IMU"
    sup.frame("RAW_IMU")
    assert selected["imu"] == "RAW_IMU" and any("HIGHRES_IMU never came, RAW_IMU does" in e for e in events)
    sup2, _, _, _ = supervisor(ARDUPILOT, [], {})
    sup2.request_streams(1)
    sup2.frame("HIGHRES_IMU")  # the selected one came: another candidate is never taken
    for _ in range(100):
        sup2.frame("RAW_IMU")
    assert sup2.selected("imu") == "HIGHRES_IMU"


def test_a_late_answer_is_not_taken_for_the_next_request_and_in_progress_waits_for_the_final_one():
    events = []
    sup, sent, clock, _ = supervisor(PX4, events)
    sup.request_streams(1)
    clock.t += 1.5
    sup.check(1)  # the HIGHRES_IMU request timed out
    sup.on_ack(ack(mavlink.MAV_RESULT_DENIED))  # its late answer: nothing in flight, ignored
    assert sup.health()["gps"]["request"] == "not sent" and len(sent) == 1
    clock.t += 1.5
    sup.check(1)  # the grace is over: the next request goes
    assert len(sent) == 2
    sup.on_ack(ack(mavlink.MAV_RESULT_IN_PROGRESS))
    sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED))  # the final answer, for the same request
    stream = {"HIGHRES_IMU": "imu", "GPS_RAW_INT": "gps"}[asked(sent[1])]
    assert sup.health()[stream]["request"] == "accepted"
    assert not any("denied" in e for e in events)  # the late DENIED was nobody's


def test_the_motor_rate_counts_the_motor_port_and_the_gps_rate_distinct_fixes(tmp_path):
    from companion.service.app import WindService

    svc = WindService(ServiceConfig(), str(tmp_path))
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0, 3)
    frames = [hb]
    for k in range(100):
        t = 1_000_000 + 20_000 * k
        frames += [mavlink.MAVLink_servo_output_raw_message(t, 0, 1500, 1500, 1500, 1500, 0, 0, 0, 0),
                   mavlink.MAVLink_servo_output_raw_message(t, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0),
                   mavlink.MAVLink_gps_raw_int_message(1_000_000 + 200_000 * (k // 2), 3, 473_977_420, 85_455_940,
                                                       500_000, 100, 100, 0, 0, 10)]
    for f in frames:
        svc.on_bytes(bytes(f.pack(mav)))
    svc.log.close()
    assert svc.supervisor.streams["motors"].frames == 100  # port 1's servos left out
    assert svc.supervisor.streams["gps"].frames == 50  # each fix sent twice, counted once


def test_actuator_output_status_holds_no_motors_of_another_port():
    ingest = Ingest(MotorModel(), motor_port=1)
    ingest.motor_message = "ACTUATOR_OUTPUT_STATUS"
    out = _frames(ingest, [mavlink.MAVLink_actuator_output_status_message(7_000_000, 0xFF, [1500.0] * 32)])
    assert not [x for x in out if isinstance(x, MotorMeasurement)]
    assert ingest.rejections["motor_port_not_in_actuator_output_status"] == 1


def test_estimate_accel_bias_takes_true_false_or_auto_and_nothing_else():
    from companion.config_tables import ConfigError
    from companion.service.config import config_from_table

    for value in (True, False, "auto"):
        assert config_from_table({"estimator": {"estimate_accel_bias": value}}).estimator.estimate_accel_bias == value
    for value in (1, 0, "yes"):
        with pytest.raises(ConfigError, match="estimate_accel_bias"):
            config_from_table({"estimator": {"estimate_accel_bias": value}})


def test_a_stream_back_after_a_dropout_is_said_back_and_its_rate_measured_afresh():
    events = []
    sup, sent, clock = accepting_px4(events)
    kinds = ("HIGHRES_IMU", "GPS_RAW_INT", "SERVO_OUTPUT_RAW", "ATTITUDE_QUATERNION")
    _stream_for(sup, clock, 5.0, kinds)
    clock.t += 3.0  # every stream quiet for 3 s
    sup.check(1)
    _stream_for(sup, clock, 5.0, kinds)
    assert "stream imu lost" in events and "stream imu back" in events
    assert not any(e.startswith("stream imu at") for e in events), events  # no low rate from the gap


def test_a_gyro_filtered_apart_from_the_accelerometer_is_put_at_the_accelerometers_time():
    """Issue 25, point 12: ArduPilot low-passes its gyro by INS_GYRO_FILTER, not INS_ACCEL_FILTER; the sample's
    time was the accelerometer's delay taken out for both, so an 80 Hz gyro led a 20 Hz accelerometer by 8 ms.
    A gyro ramp (1 rad/s^2) as the autopilot sends it, each axis delayed by its own filter: the gyro comes out
    as it was at the accelerometer's time."""
    from companion.link.ingest import _lowpass_lag_s

    ingest = Ingest(MotorModel(), imu_filter_hz=20.0, gyro_filter_hz=80.0)
    lag_a, lag_g = _lowpass_lag_s(20.0), _lowpass_lag_s(80.0)
    assert 0.008 < lag_a - lag_g < 0.0085
    frames = []
    for k in range(40):
        stamp = 1.0 + 0.005 * k
        rate = 0.1 + (stamp - lag_g - 1.0)  # what the gyro measured lag_g before the stamp
        frames.append(mavlink.MAVLink_highres_imu_message(int(round(stamp * 1e6)), 0.0, 0.0, -9.81, rate, 0.0, 0.0,
                                                          0, 0, 0, 0, 0, 0, 0, 0x3F, 0))
    out = [x for x in _frames(ingest, frames) if isinstance(x, ImuMeasurement)]
    assert len(out) == 40
    for m in out[3:]:
        assert m.gyro_body_rps[0] == pytest.approx(0.1 + (m.t_s - 1.0), abs=1e-6)  # the ramp at its time
    same = Ingest(MotorModel(), imu_filter_hz=20.0)  # one filter: the gyro as sent
    plain = [x for x in _frames(same, frames) if isinstance(x, ImuMeasurement)]
    assert plain[10].gyro_body_rps[0] == pytest.approx(0.1 + (plain[10].t_s + lag_a - lag_g - 1.0), abs=1e-6)


def test_an_imu_too_fast_for_ardupilots_loop_is_asked_slower_not_given_up():
    """Issue 25, point 7: ArduPilot DENIES an interval its loop cannot keep ("too fast, increase
    SCHED_LOOP_RATE"); the service walked every IMU message to "missing". Refused at every message at
    200 Hz, it is asked from the first again at 140, then 100 (the floor), and only then missing."""
    selected, events = {}, []
    sup, sent, clock, _ = supervisor(ARDUPILOT, events, selected)
    sup.request_streams(1)
    for _ in range(len(ARDUPILOT.candidates["imu"])):
        sup.on_ack(ack(mavlink.MAV_RESULT_DENIED))
    assert asked(sent[-1]) == "HIGHRES_IMU" and sent[-1].param2 == pytest.approx(1e6 / 140.0)
    assert any("imu asked at 140 Hz" in e and "SCHED_LOOP_RATE" in e for e in events)
    sup.on_ack(ack(mavlink.MAV_RESULT_ACCEPTED))
    assert sup.health()["imu"]["message"] == "HIGHRES_IMU" and sup.streams["imu"].rate_hz == pytest.approx(140.0)


def _answer_all(sup, sent, clock, seconds, answer, frames=()):
    """Every request answered at once by ``answer(message)``, the clock run ``seconds`` in 0.5 s checks, the
    ``frames`` (message, count per check) arriving meanwhile."""
    answered = 0
    for _ in range(int(seconds / 0.5)):
        while answered < len(sent):
            answered += 1
            if sup._in_flight is not None:
                sup.on_ack(ack(answer(asked(sent[answered - 1]))))
        for kind, count in frames:
            for _ in range(count):
                sup.frame(kind)
        clock.t += 0.5
        sup.check(1)


def test_failed_answers_end_as_a_refusal_not_retries_for_ever():
    """PX4 answers FAILED to an id it has no stream for, every time: after three the next message is asked."""
    selected = {}
    sup, sent, clock, _ = supervisor(PX4, [], selected)
    sup.request_streams(1)
    _answer_all(sup, sent, clock, 60.0, lambda m: mavlink.MAV_RESULT_FAILED if m == "SERVO_OUTPUT_RAW"
                else mavlink.MAV_RESULT_ACCEPTED)
    assert selected["motors"] == "ACTUATOR_OUTPUT_STATUS"
    assert sum(asked(m) == "SERVO_OUTPUT_RAW" for m in sent) == 3, [asked(m) for m in sent]


def test_a_stream_under_its_floor_is_asked_for_again():
    """A ground station's REQUEST_DATA_STREAM on ArduPilot overwrites the service's intervals: a stream that
    fell under its floor is asked for again (it was only warned of)."""
    sup, sent, clock, _ = supervisor(ARDUPILOT, [])
    sup.request_streams(1)
    frames = [("HIGHRES_IMU", 25), ("GPS_RAW_INT", 5), ("SERVO_OUTPUT_RAW", 25), ("ATTITUDE_QUATERNION", 25)]
    _answer_all(sup, sent, clock, 10.0, lambda m: mavlink.MAV_RESULT_ACCEPTED, frames)  # the IMU at 50 Hz
    assert sup.streams["imu"].state == "low"
    assert sum(asked(m) == "HIGHRES_IMU" for m in sent) >= 2, [asked(m) for m in sent]


def test_px4_motors_on_aux_that_never_come_are_said_with_the_way_to_start_them():
    """Issue 25, point 3: PX4 ACCEPTS the request and never streams the AUX bank; the service waited in silence."""
    events = []
    sent, clock = [], Clock()
    sup = StreamSupervisor(LinkConfig(motor_port=1), sent.append, ENC, lambda text, sev: events.append(text), 0.0,
                           PX4, lambda s, m: None, clock)
    sup.request_streams(1)
    _answer_all(sup, sent, clock, 10.0, lambda m: mavlink.MAV_RESULT_ACCEPTED,
                [("HIGHRES_IMU", 100), ("GPS_RAW_INT", 5), ("ATTITUDE_QUATERNION", 25)])
    said = [e for e in events if e.startswith("stream motors missing")]
    assert said and "SERVO_OUTPUT_RAW_1" in said[0] and "extras.txt" in said[0], events
