"""`companion setup` (issue 15, part 6): the parameters read over MAVLink from the SITL's PX4 and ArduPilot
parameter servers give a config whose motors, geometry and thrust curve are the SITL airframe's, and the
starving settings the vehicle was given are named; the same parameters from an imported log give the
same file."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _peer import free_port  # noqa: E402

from companion.config_tables import parse_toml  # noqa: E402
from companion.link.parameters import decode_value, encode_value  # noqa: E402
from companion.logs.writer import JsonMcapWriter  # noqa: E402
from companion.service.config import config_from_table  # noqa: E402
from companion.service.setup import setup_from_parameters  # noqa: E402
from sitl_stub.parameters import vehicle_parameters  # noqa: E402
from sitl_stub.scenario import load_scenario  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "PYTHONPATH": ROOT, "MAVLINK20": "1"}


def test_parameter_values_decode_bytewise_and_cast():
    from pymavlink.dialects.v20 import common as mavlink

    for bytewise in (True, False):
        field = encode_value(-3, mavlink.MAV_PARAM_TYPE_INT32, bytewise)
        msg = mavlink.MAVLink_param_value_message(b"PWM_MAIN_TIM0", field, mavlink.MAV_PARAM_TYPE_INT32, 1, 0)
        assert decode_value(msg, bytewise) == -3
    assert encode_value(101, mavlink.MAV_PARAM_TYPE_INT32, True) == struct.unpack("<f", struct.pack("<i", 101))[0]


def _setup_live(tmp_path, autopilot, firmware, params, extra=(), setup_args=()):
    port = free_port()
    out = tmp_path / f"{autopilot}.toml"
    sitl = subprocess.Popen([sys.executable, "-m", "sitl_stub", "--connect", f"udpout:127.0.0.1:{port}",
                             "--duration", "60", "--autopilot", autopilot, "--firmware", firmware,
                             *(extra or ("--scenario", "case3"))] + [a for p in params for a in ("--param", p)],
                            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        res = subprocess.run([sys.executable, "-m", "companion", "setup", "--connect", f"udpin:127.0.0.1:{port}",
                              "--out", str(out), "--timeout", "60", *setup_args], env=ENV, capture_output=True,
                             text=True,
                             timeout=120)
    finally:
        sitl.terminate()
        sitl.wait(timeout=10)
    assert res.returncode == 0, res.stderr + res.stdout
    return out, res.stdout


@pytest.mark.parametrize("autopilot, firmware, params, starving, link", [
    ("px4", "1.14", [], [], {"motor_encoding": "pwm", "motor_port": 0, "motor_outputs": (1, 2, 3, 4),
                             "thrust_source": "outputs"}),
    ("px4", "main", ["IMU_INTEG_RATE=100", "MAV_0_RATE=5000"], ["IMU_INTEG_RATE", "MAV_0_RATE"],
     {"motor_encoding": "dshot", "motor_port": 0, "motor_outputs": (1, 2, 3, 4), "autopilot": "px4",
      "thrust_source": "esc_rpm"}),  # the SITL's PX4 main: bidirectional DShot (DSHOT_BIDIR_EN)
    ("ardupilot", "4.6", [], [], {"motor_encoding": "pwm", "motor_outputs": (1, 2, 3, 4),
                                  "thrust_source": "esc_rpm"}),  # SERVO_BLH_BDMASK
    ("ardupilot", "4.5", ["SCHED_LOOP_RATE=200"], ["SCHED_LOOP_RATE"],
     {"motor_encoding": "pwm", "motor_port": 0, "motor_outputs": (1, 2, 3, 4), "autopilot": "ardupilot",
      "imu_filter_hz": 20.0, "thrust_source": "outputs"}),
])
def test_setup_against_the_sitl_gives_its_airframe_and_names_the_starving_settings(
        tmp_path, autopilot, firmware, params, starving, link):
    airframe = load_scenario("case3").airframe
    out, printed = _setup_live(tmp_path, autopilot, firmware, params, setup_args=("--mass-kg", str(airframe.mass_kg)))
    cfg = config_from_table(parse_toml(out.read_text()), str(out))
    truth = airframe.motors
    got = cfg.airframe.motors
    for name in ("arm_length_m", "yaw_moment_coeff_m", "pwm_min_us", "pwm_max_us", "thrust_curve_fac"):
        if autopilot == "ardupilot" and name in ("arm_length_m", "yaw_moment_coeff_m"):
            continue  # ArduPilot's parameters hold no geometry: FRAME_CLASS/TYPE name the layout
        assert getattr(got, name) == pytest.approx(getattr(truth, name), rel=1e-6), name
    # the rotors' full thrust from the hover the autopilot learnt (MPC_THR_HOVER, MOT_THST_HOVER) and the mass
    assert got.thrust_max_n == pytest.approx(truth.thrust_max_n, rel=1e-3)
    # EKF2_GPS_DELAY, GPS_DELAY_MS: the delay of a fix at its stamp (the SITL's receiver here has none: PX4 0;
    # ArduPilot 1 ms, as 0 would mean the driver's own lag, 0.1 s where it knows none: AP_GPS::get_lag)
    from companion.service.setup import ARDUPILOT_GPS_LAG_S, setup_from_parameters

    assert cfg.link.gps_delay_s == (0.0 if autopilot == "px4" else 0.001)
    assert setup_from_parameters({"GPS_DELAY_MS": 0}, "ardupilot").link["gps_delay_s"] == ARDUPILOT_GPS_LAG_S
    for key, value in link.items():
        assert getattr(cfg.link, key) == value, key
    for name in starving:
        assert f"change on the vehicle: {name}" in printed, printed
        assert name in out.read_text()


def test_the_same_parameters_from_an_imported_log_give_the_same_file(tmp_path):
    motors = load_scenario("case3").airframe.motors
    params = {k: v for k, (v, _) in vehicle_parameters("px4", motors, 0.1, "dshot").items()}
    log = tmp_path / "imported.mcap"
    w = JsonMcapWriter(str(log))
    w.add_metadata("import", {"autopilot": "PX4", "format": "PX4 ULog"})
    w.add_metadata("parameters", {k: repr(float(v)) for k, v in params.items()})
    w.close()
    res = subprocess.run([sys.executable, "-m", "companion", "setup", "--log", str(log), "--out",
                          str(tmp_path / "from-log.toml")], env=ENV, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    from_log = (tmp_path / "from-log.toml").read_text().splitlines()[1:]
    direct = setup_from_parameters(params, "px4").toml("x").splitlines()[1:]
    assert from_log == direct
    assert "motor_encoding = \"dshot\"" in from_log


@pytest.mark.parametrize("rotors, first_deg", [(6, 30.0), (8, 22.5)])
def test_a_hexa_and_an_octo_are_written_rotor_by_rotor(rotors, first_deg):
    from dataclasses import replace

    from companion.model.motors import symmetric_frame

    quad = load_scenario("case3").airframe.motors
    motors = replace(quad, **symmetric_frame(rotors, 0.3, 0.016, first_deg))
    params = {k: v for k, (v, _) in vehicle_parameters("px4", motors, 0.1).items()}
    text = setup_from_parameters(params, "px4").toml("test")
    cfg = config_from_table(parse_toml(text))
    got = cfg.airframe.motors
    assert got.rotor_count == rotors and cfg.link.motor_outputs == tuple(range(1, rotors + 1))
    assert np.allclose(got.rotor_positions_body_m, motors.rotor_positions_body_m, rtol=0, atol=1e-7)
    assert np.allclose(got.rotor_km_signed_m, motors.rotor_km_signed_m, rtol=0, atol=1e-9)
    assert np.allclose(got.allocation, motors.allocation, atol=1e-6)


def _same_rotors_through_outputs(cfg, vehicle_motors):
    """The config's rotor i is on output motor_outputs[i], which carries the vehicle's rotor motor_outputs[i] - 1:
    the same place and spin (ArduPilot numbers its motors its own way)."""
    got, on = cfg.airframe.motors, [c - 1 for c in cfg.link.motor_outputs]
    assert sorted(on) == list(range(vehicle_motors.rotor_count))
    assert np.allclose(got.rotor_positions_body_m, vehicle_motors.rotor_positions_body_m[on], rtol=0, atol=1e-9)
    assert np.allclose(got.rotor_km_signed_m, vehicle_motors.rotor_km_signed_m[on], rtol=0, atol=1e-12)


@pytest.mark.parametrize("rotors, first_deg, frame", [(6, 30.0, (2, 1)), (8, 22.5, (3, 13))])
def test_an_ardupilot_hexa_and_octo_are_written_from_frame_class_and_type(rotors, first_deg, frame):
    """FRAME_CLASS/FRAME_TYPE give the rotors' directions and spins in ArduPilot's motor order
    (AP_MotorsMatrix), SERVOn_FUNCTION each motor's output; the distance is not a parameter, said so."""
    from dataclasses import replace

    from companion.model.motors import MotorModel, symmetric_frame

    base = MotorModel()  # setup writes the motor model's arm and yaw moment: the SITL's frame at those
    motors = replace(base, **symmetric_frame(rotors, base.arm_length_m, base.yaw_moment_coeff_m, first_deg))
    params = {k: v for k, (v, _) in vehicle_parameters("ardupilot", motors, 0.1).items()}
    assert (params["FRAME_CLASS"], params["FRAME_TYPE"]) == frame
    s = setup_from_parameters(params, "ardupilot")
    _same_rotors_through_outputs(config_from_table(parse_toml(s.toml("test"))), motors)
    assert any("are not parameters" in w for w in s.warnings)


def test_an_ardupilot_frame_setup_does_not_know_is_said_and_not_written():
    motors = load_scenario("case3").airframe.motors
    params = {k: v for k, (v, _) in vehicle_parameters("ardupilot", motors, 0.1).items()}
    params["FRAME_CLASS"] = 7  # a tricopter
    s = setup_from_parameters(params, "ardupilot")
    assert "motor_outputs" not in s.link and "rotor_px_m" not in s.motors
    assert any("FRAME_CLASS = 7" in w for w in s.warnings)
    params["FRAME_CLASS"] = 2  # a hexa, with the quad's four SERVOn_FUNCTIONs
    s = setup_from_parameters(params, "ardupilot")
    assert "motor_outputs" not in s.link and any("assigns motors [1, 2, 3, 4]" in w for w in s.warnings)


def test_setup_against_an_ardupilot_octocopter_gives_its_layout(tmp_path):
    """Live over UDP: the SITL's ArduPilot 4.6 octocopter (a clockwise-numbered X, FRAME_TYPE 13)."""
    from dataclasses import replace
    from importlib import resources

    from companion.model.motors import MotorModel, symmetric_frame

    base = MotorModel()
    frame = symmetric_frame(8, base.arm_length_m, base.yaw_moment_coeff_m, 22.5)
    scenario = tmp_path / "octo.toml"
    scenario.write_text((resources.files("sitl_stub") / "scenarios" / "case3.toml").read_text()
                        + "\n[airframe.motors]\n" + "".join(f"{k} = {list(v)}\n" for k, v in frame.items()))
    out, printed = _setup_live(tmp_path, "ardupilot", "4.6", [], ("--scenario", str(scenario)))
    cfg = config_from_table(parse_toml(out.read_text()), str(out))
    _same_rotors_through_outputs(cfg, replace(load_scenario(str(scenario)).airframe.motors))
    assert cfg.link.motor_outputs == (1, 8, 7, 6, 5, 4, 3, 2)


def test_setup_against_a_px4_dronecan_hexacopter_gives_its_layout(tmp_path):
    from dataclasses import replace

    from companion.model.motors import symmetric_frame

    quad = load_scenario("case3").airframe.motors
    frame = symmetric_frame(6, 0.25, quad.yaw_moment_coeff_m, 30.0)
    layout = "[airframe.motors]\n" + "".join(f"{k} = {list(v)}\n" for k, v in frame.items())
    from importlib import resources

    scenario = tmp_path / "hexa.toml"
    scenario.write_text((resources.files("sitl_stub") / "scenarios" / "case3.toml").read_text() + "\n" + layout)
    out, printed = _setup_live(tmp_path, "px4", "1.14", [], ("--scenario", str(scenario), "--outputs", "dronecan"))
    cfg = config_from_table(parse_toml(out.read_text()), str(out))
    truth = replace(quad, **frame)
    got = cfg.airframe.motors
    assert got.rotor_count == 6 and cfg.link.motor_encoding == "dronecan"
    assert cfg.link.motor_outputs == (1, 2, 3, 4, 5, 6)
    assert np.allclose(got.rotor_positions_body_m, truth.rotor_positions_body_m, rtol=0, atol=1e-7)
    assert np.allclose(got.rotor_km_signed_m, truth.rotor_km_signed_m, rtol=0, atol=1e-9)
    assert got.thrust_max_n == truth.thrust_max_n and got.thrust_curve_fac == truth.thrust_curve_fac
    assert "change on the vehicle: motors on DroneCAN ESCs" in printed  # the port is the user's to check


def _quadratic_root(fac, t):
    """u in [0, 1] with fac u^2 + (1 - fac) u = t: how both autopilots map a thrust fraction to a signal."""
    return t if fac == 0 else ((1 - fac) ** 2 + 4 * fac * t) ** 0.5 / (2 * fac) - (1 - fac) / (2 * fac)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_setup_gives_the_hover_thrust_from_the_hover_parameters_not_px4s_untuned_rotor_thrust(autopilot):
    """Issue 25, point 2: PX4's CA_ROTORn_CT is left at its 6.5 N default by its users (a 2 kg quad read 13 N
    at half thrust); MPC_THR_HOVER and MOT_THST_HOVER say what hovering takes. The motor model that setup
    writes, at the command the autopilot sends to hover, carries the weight within 5%."""
    mass = 2.0
    if autopilot == "px4":
        p = {"CA_ROTOR_COUNT": 4, "THR_MDL_FAC": 0.3, "MPC_THR_HOVER": 0.42, "IMU_INTEG_RATE": 250}
        for i, (x, y, km) in enumerate([(0.16, 0.16, 0.05), (-0.16, -0.16, 0.05), (0.16, -0.16, -0.05),
                                        (-0.16, 0.16, -0.05)]):
            p.update({f"CA_ROTOR{i}_PX": x, f"CA_ROTOR{i}_PY": y, f"CA_ROTOR{i}_KM": km, f"CA_ROTOR{i}_CT": 6.5,
                      f"PWM_MAIN_FUNC{i + 1}": 101 + i, f"PWM_MAIN_MIN{i + 1}": 1100, f"PWM_MAIN_MAX{i + 1}": 1900})
        signal = _quadratic_root(0.3, 0.42)
        hover_pwm = 1100 + signal * 800
    else:
        p = {"FRAME_CLASS": 1, "FRAME_TYPE": 1, "MOT_PWM_MIN": 1000, "MOT_PWM_MAX": 2000, "MOT_SPIN_MIN": 0.15,
             "MOT_SPIN_MAX": 0.95, "MOT_THST_EXPO": 0.65, "MOT_THST_HOVER": 0.31, "MOT_HOVER_LEARN": 2}
        p.update({f"SERVO{i}_FUNCTION": 32 + i for i in range(1, 5)})
        actuator = 0.15 + (0.95 - 0.15) * _quadratic_root(0.65, 0.31)  # AP_MotorsMulticopter::thrust_to_actuator
        hover_pwm = 1000 + actuator * 1000
    result = setup_from_parameters(p, autopilot, mass_kg=mass)
    cfg = config_from_table(parse_toml(result.toml("test")), "test")
    motors = cfg.airframe.motors
    hover = float(np.sum(motors.pwm_to_rotor_thrust(np.full(4, hover_pwm))))
    assert abs(hover / (mass * 9.80665) - 1.0) <= 0.05, (hover, result.notes)
    assert cfg.airframe.mass_kg == mass
    # without the mass, no thrust is written from the untuned CA_ROTORn_CT, and setup says what it needs
    bare = setup_from_parameters(p, autopilot)
    assert "thrust_max_n" not in bare.motors and any("--mass-kg" in w for w in bare.warnings)


def test_px4_motors_on_aux_name_the_stream_px4_does_not_start():
    """Issue 25, point 3: SET_MESSAGE_INTERVAL for SERVO_OUTPUT_RAW starts PX4's first bank only (ACCEPTED); the
    AUX bank's SERVO_OUTPUT_RAW_1 runs only in Config mode. setup says how to start it."""
    p = {"CA_ROTOR_COUNT": 4, "MPC_THR_HOVER": 0.5}
    p.update({f"PWM_AUX_FUNC{i + 1}": 101 + i for i in range(4)})
    s = setup_from_parameters(p, "px4", mass_kg=1.5)
    assert s.link["motor_port"] == 1
    assert any("SERVO_OUTPUT_RAW_1" in w and "extras.txt" in w for w in s.warnings), s.warnings
