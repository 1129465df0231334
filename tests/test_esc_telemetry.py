"""ESC telemetry as the thrust source (issue 15, part 5): PX4's ESC_STATUS and ArduPilot's ESC_TELEMETRY_*
read into rotor thrusts T = k w^2, and k found by ``companion calibrate`` from a flight that logged them."""

import math
import os
import tempfile
from dataclasses import replace

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.analysis import calibrate as cal  # noqa: E402
from companion.config_tables import ConfigError  # noqa: E402
from companion.link.dialect import MAVLink_esc_status_message, crc_extra  # noqa: E402
from companion.link.ingest import FrameParser, Ingest  # noqa: E402
from companion.model.airframe import load_airframe  # noqa: E402
from companion.model.measurements import MotorMeasurement  # noqa: E402
from companion.model.motors import MotorModel, symmetric_frame  # noqa: E402
from companion.service.config import config_from_table  # noqa: E402
from sitl_stub.mavlink_vehicle import EscStatusMessage  # noqa: E402

K = 7.6e-6  # N s^2
VEHICLE = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def frames(*msgs):
    """The messages as the vehicle sends them, through the service's parser."""
    parser = FrameParser()
    return [m for msg in msgs for m in parser.feed(bytes(msg.pack(VEHICLE)))]


def ingest_for(motors=None, outputs=(), message="ESC_STATUS"):
    ing = Ingest(motors or MotorModel(thrust_coeff_n_s2=K), motor_outputs=outputs)
    ing.motor_message = message
    ing.handle(frames(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))[0])
    return ing


def imu(t_us):
    return mavlink.MAVLink_highres_imu_message(t_us, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 1013, 0, 0, 20, 0x3F)


def motors_of(items):
    return [i for i in items if isinstance(i, MotorMeasurement)]


def test_esc_status_is_the_definition_common_xml_gives():
    """CRC_EXTRA 10 and 57 bytes, as the MAVLink C headers have it; the SITL's own packing of ESC_STATUS
    (written apart, for the vehicle side) decodes through the service's definition field by field."""
    assert MAVLink_esc_status_message.crc_extra == 10
    assert crc_extra("ESC_STATUS", (("uint64_t", "time_usec", 0), ("int32_t", "rpm", 4), ("float", "voltage", 4),
                                    ("float", "current", 4), ("uint8_t", "index", 0))) == 10
    assert MAVLink_esc_status_message.unpacker.size == 57
    (m,) = frames(EscStatusMessage(4, 123_456_789, [5000, -6000, 7000, 8000], 15.5))
    assert m.get_type() == "ESC_STATUS"
    assert (m.index, m.time_usec, list(m.rpm)) == (4, 123_456_789, [5000, -6000, 7000, 8000])
    assert m.voltage == pytest.approx([15.5] * 4)


def test_px4_esc_status_gives_the_thrust_of_each_rotor_and_its_wrench():
    ing = ingest_for()
    rpm = [6000, 6100, 5900, 6050]
    (m,) = motors_of(ing.handle(frames(EscStatusMessage(0, 2_000_000, rpm, 15.0))[0]))
    w = np.array(rpm) * 2 * math.pi / 60
    rotor = K * w**2
    f, M = ing.motors.rotor_thrust_to_wrench(rotor)
    assert m.t_s == 2.0 and m.thrust_n == pytest.approx(float(f)) and np.allclose(m.moment_body_nm, M)
    np.testing.assert_array_equal(m.rotor_rpm, rpm)
    assert m.pwm_us.size == 0
    # a rotor in reverse pushes the other way: T = k w |w|
    (m,) = motors_of(ing.handle(frames(EscStatusMessage(0, 2_020_000, [-6000, 6000, 6000, 6000], 15.0))[0]))
    assert m.thrust_n == pytest.approx(2 * K * (6000 * 2 * math.pi / 60) ** 2)


def test_a_hexacopter_set_is_complete_only_with_its_second_message():
    """PX4 sends ESCs 0-3 and 4-7 in two ESC_STATUS (index 0 and 4), in motor order: the thrust is made once
    the second arrives, from both."""
    mm = MotorModel(thrust_coeff_n_s2=K, **symmetric_frame(6, 0.25, 0.0135, 30.0))
    ing = ingest_for(mm)
    assert motors_of(ing.handle(frames(EscStatusMessage(0, 1_000_000, [5000, 5100, 5200, 5300], 15.0))[0])) == []
    (m,) = motors_of(ing.handle(frames(EscStatusMessage(4, 1_000_000, [5400, 5500, 0, 0], 15.0))[0]))
    np.testing.assert_array_equal(m.rotor_rpm, [5000, 5100, 5200, 5300, 5400, 5500])
    # the next report's first half alone is not a set
    assert motors_of(ing.handle(frames(EscStatusMessage(0, 1_020_000, [1, 1, 1, 1], 15.0))[0])) == []


def test_ardupilot_telemetry_is_indexed_by_output_channel_and_timed_by_the_imu():
    """ESC_TELEMETRY has no time: a set is put at the newest IMU sample's time; motor 1 on output 3 reads ESC
    3's speed (AP_ESC_Telem indexes by output channel)."""
    ing = ingest_for(outputs=(3, 4, 1, 2), message="ESC_TELEMETRY_1_TO_4")
    ing.imu_message = "HIGHRES_IMU"
    msg = ardupilotmega.MAVLink_esc_telemetry_1_to_4_message([30] * 4, [1500] * 4, [100] * 4, [0] * 4,
                                                            [5000, 5100, 5200, 5300], [0] * 4)
    assert motors_of(ing.handle(frames(msg)[0])) == [] and ing.rejections["esc_before_imu"] == 1
    ing.handle(frames(imu(3_000_000))[0])
    (m,) = motors_of(ing.handle(frames(msg)[0]))
    assert m.t_s == 3.0
    np.testing.assert_array_equal(m.rotor_rpm, [5200, 5300, 5000, 5100])


def test_bad_esc_telemetry_is_refused_and_counted():
    ing = ingest_for()
    ing.handle(frames(EscStatusMessage(0, 1_000_000, [5000] * 4, 15.0))[0])
    # a speed no rotor turns at; a UTC stamp before anything maps UTC; time going back
    assert motors_of(ing.handle(frames(EscStatusMessage(0, 1_020_000, [5000, 500_000, 5000, 5000], 15.0))[0])) == []
    assert ing.rejections["esc_rpm_out_of_range"] == 1
    assert motors_of(ing.handle(frames(EscStatusMessage(0, 1_797_000_000_000_000, [5000] * 4, 15.0))[0])) == []
    assert ing.rejections["esc_utc_unmapped"] == 1
    assert motors_of(ing.handle(frames(EscStatusMessage(0, 500_000, [5000] * 4, 15.0))[0])) == []
    assert ing.rejections["motors_time_not_increasing"] == 1


def test_the_thrust_source_setting_is_checked():
    cfg = config_from_table({"link": {"thrust_source": "esc_rpm"}})
    assert cfg.link.thrust_source == "esc_rpm"
    with pytest.raises(ConfigError, match="thrust_source"):
        config_from_table({"link": {"thrust_source": "rpm"}})
    with pytest.raises(ConfigError, match="thrust_coeff_n_s2"):
        config_from_table({"airframe": {"motors": {"thrust_coeff_n_s2": -1.0}}})


@pytest.fixture(scope="module")
def calibration_with_esc_telemetry():
    """The real-vehicle quad's calibration flight (battery sag 0.05%/s) from a PX4 whose ESCs report their
    speed, the service set to ``thrust_source = "esc_rpm"`` without a k yet: it flies on the outputs and logs
    the telemetry; calibrate on that log."""
    from companion.experiments.real_vehicle import fly_real_vehicle, px4_config
    from sitl_stub.mavlink_vehicle import SITL_PROFILES
    from sitl_stub.scenario import load_scenario

    sc = load_scenario("real-vehicle-calibration")
    cfg = px4_config()
    cfg = replace(cfg, link=replace(cfg.link, thrust_source="esc_rpm"), airframe=sc.airframe)
    with tempfile.TemporaryDirectory() as tmp:
        log = os.path.join(tmp, "flight.mcap")
        run = fly_real_vehicle(100, sc, cfg, log_path=log,
                               profile=replace(SITL_PROFILES[("px4", "1.14")], esc_telemetry=True))
        result, airframe, data = cal.calibrate([log], cfg.airframe, cfg.estimator.ukf_config().noise,
                                               link=cfg.link)
        text = cal.wind_airframe_toml(airframe, result, "flight.mcap", rpm=True)
        path = os.path.join(tmp, "airframe.toml")
        with open(path, "w") as f:
            f.write(text)
        loaded = load_airframe(path)
    return sc, run, result, airframe, data, loaded, text


def test_calibrate_finds_the_rotors_thrust_coefficient(calibration_with_esc_telemetry):
    """k within 2% of the SITL's rotors (T_max at 12000 rpm); the battery's sag, which the outputs' fit sees
    as a drifting thrust scale, is not in the rotors' speed; the file written carries k and loads."""
    sc, run, result, airframe, data, loaded, text = calibration_with_esc_telemetry
    assert any("ESC telemetry is logged" in e for e in run.events)
    k_true = sc.airframe.motors.thrust_max_n / (12000 * math.pi / 30) ** 2
    print(f"\nk {airframe.motors.thrust_coeff_n_s2:.5g} against {k_true:.5g}; thrust scale drift "
          f"{result.values['thrust_scale_rate_ps']:.2e} /s")
    assert data.rpm_k0_n_s2 > 0
    assert airframe.motors.thrust_coeff_n_s2 == pytest.approx(k_true, rel=0.02)
    assert abs(result.values["thrust_scale_rate_ps"]) < 1e-4  # the sag is 5e-4 /s
    assert loaded.motors.thrust_coeff_n_s2 == pytest.approx(airframe.motors.thrust_coeff_n_s2, rel=1e-5)
    assert loaded.motors.thrust_max_n == sc.airframe.motors.thrust_max_n  # the outputs' model is kept
    assert "thrust_coeff_n_s2" in text and "ESC telemetry" in text


def test_px4_before_v1_16_repeats_escs_1_to_4_as_5_to_8_and_the_set_is_not_read():
    """Issue 25, point 9: streams/ESC_STATUS.hpp before PR #23596 copied ESCs 1-4 into every batch. A set whose
    second message repeats the first (the same report time, the same non-zero speeds) is refused, counted,
    and after ESC_REPEATS_TO_TELL sets said once (the service then reads the outputs)."""
    from companion.link.ingest import ESC_REPEATS_TO_TELL, VehicleEvent

    mm = MotorModel(thrust_coeff_n_s2=K, **symmetric_frame(6, 0.25, 0.0135, 30.0))
    ing = ingest_for(mm)
    said = []
    for k in range(ESC_REPEATS_TO_TELL + 3):
        t_us = 1_000_000 + 20_000 * k
        rpm = [5000 + k, 5100, 5200, 5300]
        assert motors_of(ing.handle(frames(EscStatusMessage(0, t_us, rpm, 15.0))[0])) == []
        out = ing.handle(frames(EscStatusMessage(4, t_us, rpm, 15.0))[0])
        assert motors_of(out) == []
        said += [e for e in out if isinstance(e, VehicleEvent)]
    assert ing.rejections["esc_batch_repeated"] == ESC_REPEATS_TO_TELL + 3
    assert [e.kind for e in said] == ["esc_unusable"] and "PR #23596" in said[0].text
    # disarmed ESCs all read 0 in both messages: not a repeat
    ing = ingest_for(mm)
    ing.handle(frames(EscStatusMessage(0, 5_000_000, [0, 0, 0, 0], 15.0))[0])
    assert len(motors_of(ing.handle(frames(EscStatusMessage(4, 5_000_000, [0, 0, 0, 0], 15.0))[0]))) == 1


def test_px4_before_v1_17_orders_esc_status_by_output_channel():
    """Issue 25, point 9: before PR #25849 ESC_STATUS came in actuator (output) order: with motor 1 on output 3,
    its speed is the third ESC's; from v1.17 the message is in motor order."""
    ing = ingest_for(outputs=(3, 4, 1, 2))
    rpm = [5000, 5100, 5200, 5300]
    (m,) = motors_of(ing.handle(frames(EscStatusMessage(0, 2_000_000, rpm, 15.0))[0]))
    np.testing.assert_array_equal(m.rotor_rpm, rpm)  # motor order (the default, PX4 v1.17 on)
    ing.set_esc_status_order("actuator")
    (m,) = motors_of(ing.handle(frames(EscStatusMessage(0, 2_020_000, rpm, 15.0))[0]))
    np.testing.assert_array_equal(m.rotor_rpm, [5200, 5300, 5000, 5100])
