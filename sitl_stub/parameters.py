"""The SITL's parameter server: the parameters a PX4 or ArduPilot vehicle with the scenario's airframe
would hold, answered to PARAM_REQUEST_LIST and PARAM_REQUEST_READ (read only: PARAM_SET is not
served). PX4 sends an integer parameter's bytes in PARAM_VALUE's float field, ArduPilot casts it.

``overrides`` (``sitl-stub --param NAME=VALUE``) give a vehicle a setting to find, a starving one say.
"""

from __future__ import annotations

import struct

from pymavlink import mavutil

from companion.model.motors import ardupilot_motor_order

mavlink = mavutil.mavlink
INT32, REAL32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32


def vehicle_parameters(autopilot: str, motors, gps_latency_s: float, motor_encoding: str = "pwm",
                       overrides: dict | None = None, esc_telemetry: bool = False,
                       hover_fraction: float | None = None) -> dict[str, tuple[float, int]]:
    """{name: (value, MAV_PARAM_TYPE)} for this airframe's ``motors`` (companion.model.motors.MotorModel);
    ``gps_latency_s``: how old a fix is at its GPS_RAW_INT stamp (EKF2_GPS_DELAY, GPS_DELAY_MS: 0 where the
    SITL stamps the sample time, the contract); ``esc_telemetry``: the ESCs report their speed (PX4:
    bidirectional DShot, DSHOT_BIDIR_EN; ArduPilot: SERVO_BLH_BDMASK over the motors' outputs);
    ``hover_fraction``: the thrust that hovers over the rotors' full thrust (MPC_THR_HOVER, MOT_THST_HOVER, as
    the autopilots learn it in flight)."""
    p: dict[str, tuple[float, int]] = {}
    if autopilot == "px4":
        pos, km = motors.rotor_positions_body_m, motors.rotor_km_signed_m
        p["CA_ROTOR_COUNT"] = (motors.rotor_count, INT32)
        for i in range(motors.rotor_count):
            p[f"CA_ROTOR{i}_PX"] = (float(pos[i, 0]), REAL32)
            p[f"CA_ROTOR{i}_PY"] = (float(pos[i, 1]), REAL32)
            p[f"CA_ROTOR{i}_KM"] = (float(km[i]), REAL32)
            p[f"CA_ROTOR{i}_CT"] = (float(motors.thrust_max_n), REAL32)
            if motor_encoding == "dronecan":
                p[f"UAVCAN_EC_FUNC{i + 1}"] = (101 + i, INT32)
            else:
                p[f"PWM_MAIN_FUNC{i + 1}"] = (101 + i, INT32)
                p[f"PWM_MAIN_MIN{i + 1}"] = (int(motors.pwm_min_us), INT32)
                p[f"PWM_MAIN_MAX{i + 1}"] = (int(motors.pwm_max_us), INT32)
        if motor_encoding == "dronecan":
            p["UAVCAN_ENABLE"] = (3, INT32)  # sensors and ESCs
        p["PWM_MAIN_TIM0"] = (-3 if motor_encoding == "dshot" else 400, INT32)  # DShot600, or 400 Hz PWM
        p["DSHOT_MIN"] = (0.055, REAL32)
        p["DSHOT_BIDIR_EN"] = (int(esc_telemetry and motor_encoding == "dshot"), INT32)
        p["DSHOT_TEL_CFG"] = (0, INT32)
        p["THR_MDL_FAC"] = (float(motors.thrust_curve_fac), REAL32)
        p["IMU_INTEG_RATE"] = (200, INT32)
        p["EKF2_GPS_DELAY"] = (gps_latency_s * 1e3, REAL32)
        if hover_fraction is not None:
            p["MPC_THR_HOVER"] = (float(hover_fraction), REAL32)
        p["MAV_0_CONFIG"] = (102, INT32)  # TELEM 2
        p["MAV_0_MODE"] = (2, INT32)  # onboard
        p["MAV_0_RATE"] = (0, INT32)
        p["MAV_0_FORWARD"] = (0, INT32)
    else:
        # the ArduPilot frame the layout is (AP_MotorsMatrix), each output carrying the motor number at its
        # rotor's place and spin; a layout ArduPilot has no frame for keeps the SITL's order as motors 1..n
        frame = ardupilot_motor_order(motors)
        (frame_class, frame_type), order = frame or (({4: 1, 6: 2, 8: 3}.get(motors.rotor_count, 0), 1),
                                                     tuple(range(1, motors.rotor_count + 1)))
        p["FRAME_CLASS"] = (frame_class, INT32)
        p["FRAME_TYPE"] = (frame_type, INT32)
        for i, m in enumerate(order):  # motors 1-8 are functions 33-40, 9-12 are 82-85
            p[f"SERVO{i + 1}_FUNCTION"] = (32 + m if m <= 8 else 82 + m - 9, INT32)
        p["SERVO_BLH_BDMASK"] = ((1 << motors.rotor_count) - 1 if esc_telemetry else 0, INT32)
        p["MOT_PWM_MIN"] = (int(motors.pwm_min_us), INT32)
        p["MOT_PWM_MAX"] = (int(motors.pwm_max_us), INT32)
        p["MOT_SPIN_MIN"] = (0.0, REAL32)  # the thrust curve over the whole PWM range, as the SITL's motors
        p["MOT_SPIN_MAX"] = (1.0, REAL32)
        p["MOT_THST_EXPO"] = (float(motors.thrust_curve_fac), REAL32)
        p["SCHED_LOOP_RATE"] = (400, INT32)
        # 0 would say the driver's own lag to ArduPilot (AP_GPS::get_lag: 0.1 s), which a SITL receiver with no
        # latency has not: 1 ms, the least it can say
        p["GPS_DELAY_MS"] = (max(1, round(gps_latency_s * 1e3)), INT32)
        if hover_fraction is not None:
            p["MOT_THST_HOVER"] = (float(hover_fraction), REAL32)
        p["INS_ACCEL_FILTER"] = (20, INT32)
    for name, value in (overrides or {}).items():
        kind = p.get(name, (0, REAL32 if isinstance(value, float) and not value.is_integer() else INT32))[1]
        p[name] = (value, kind)
    return p


def param_value_message(name: str, value: float, param_type: int, index: int, count: int, bytewise: bool):
    field = float(value)
    if param_type != REAL32:
        field = struct.unpack("<f", struct.pack("<i", int(value)))[0] if bytewise else float(int(value))
    return mavlink.MAVLink_param_value_message(name.encode(), field, param_type, count, index)
