"""Autopilot profiles: what differs between the autopilots the service talks to, read from their sources
(docs/autopilots.md; ../shared/spec/vehicle-interface.md, "Real autopilots differ").

A profile is chosen from the vehicle's HEARTBEAT ``autopilot`` field, or set in the config
(``[link] autopilot``). It says which message carries each stream, in the order to try them (the next
one is the fallback when a request is DENIED or UNSUPPORTED), whether the IMU it streams is
bias-corrected, which parameter limits each stream's rate (named in the warning when a stream is
slower than the service needs), and whether the ground station wants ArduPilot's WIND message.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link import dialect  # noqa: E402

# The least rate each stream must reach for the wind to be worth anything (issue 15).
RATE_FLOOR_HZ = {"imu": 100.0, "motors": 20.0, "gps": 4.0}


@dataclass(frozen=True)
class AutopilotProfile:
    name: str
    # per stream, the messages that carry it, best first
    candidates: dict[str, tuple[str, ...]]
    imu_bias_corrected: dict[str, bool]  # per IMU message: the autopilot took its bias estimate out
    rate_parameter: dict[str, str]  # per stream: what to change when it is too slow
    wind_message: bool = False  # also send ArduPilot's WIND (168): Mission Planner shows only that
    # the message of the ESCs' telemetry ([link] thrust_source = "esc_rpm"; the outputs are its fallback)
    esc_message: str = "ESC_STATUS"
    # how old a fix is at its boot-time GPS_RAW_INT stamp where the vehicle's parameters are not known: the
    # firmware's default receiver latency ([link] gps_delay_s; issue 25, point 1)
    gps_delay_default_s: float = 0.0


GENERIC = AutopilotProfile(
    name="generic",
    candidates={"imu": ("HIGHRES_IMU",), "gps": ("GPS_RAW_INT",), "motors": ("SERVO_OUTPUT_RAW",),
                "attitude": ("ATTITUDE_QUATERNION",)},
    imu_bias_corrected={"HIGHRES_IMU": True},
    rate_parameter={"imu": "the vehicle's HIGHRES_IMU rate", "motors": "the vehicle's SERVO_OUTPUT_RAW rate",
                    "gps": "the GPS receiver's rate"},
)

# PX4 streams SERVO_OUTPUT_RAW of its second output bank (SERVO_OUTPUT_RAW_1) only in the Config mode of a
# MAVLink instance: SET_MESSAGE_INTERVAL for id 36 starts SERVO_OUTPUT_RAW_0 alone (mavlink_receiver.cpp takes
# the first stream of an id) and is ACCEPTED (issue 25, point 3); what a user does about it
PX4_AUX_STREAM_HINT = ("PX4 streams the AUX outputs (SERVO_OUTPUT_RAW_1) only in a Config-mode MAVLink instance: "
                       "add `mavlink stream -d <the companion's serial port> -s SERVO_OUTPUT_RAW_1 -r 50` to the "
                       "SD card's etc/extras.txt, or give the ESCs telemetry (DSHOT_TEL_CFG, DSHOT_BIDIR_EN: "
                       "ESC_STATUS)")

# PX4 (v1.14 to main): HIGHRES_IMU is vehicle_imu's integral over 1/IMU_INTEG_RATE with EKF2's biases
# taken out (src/modules/mavlink/streams/HIGHRES_IMU.hpp); a MAVLink instance's whole budget is MAV_n_RATE;
# ACTUATOR_OUTPUT_STATUS carries the same outputs as SERVO_OUTPUT_RAW with a uint64 time.
PX4 = AutopilotProfile(
    name="px4",
    candidates={"imu": ("HIGHRES_IMU",), "gps": ("GPS_RAW_INT",),
                "motors": ("SERVO_OUTPUT_RAW", "ACTUATOR_OUTPUT_STATUS"), "attitude": ("ATTITUDE_QUATERNION",)},
    imu_bias_corrected={"HIGHRES_IMU": True},
    rate_parameter={"imu": "IMU_INTEG_RATE and the link's MAV_n_RATE", "motors": "the link's MAV_n_RATE",
                    "gps": "the receiver's rate (GPS_UBX_RATE on u-blox) and MAV_n_RATE"},
    gps_delay_default_s=0.11,  # EKF2_GPS_DELAY's default (110 ms); GPS_RAW_INT carries the publish time
)

# ArduPilot (Copter 4.5 to master): HIGHRES_IMU only from 4.6 on boards with more than 1 MB of flash, low-
# pass filtered and not bias-corrected; otherwise RAW_IMU or SCALED_IMU/2/3 (mG, mrad/s), also not
# bias-corrected (GCS_Common.cpp send_raw_imu, send_scaled_imu). A message interval set over MAVLink
# overrides the SRn_* groups; the loop rate and the port's baud rate still cap it.
ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    candidates={"imu": ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3"),
                "gps": ("GPS_RAW_INT",), "motors": ("SERVO_OUTPUT_RAW",), "attitude": ("ATTITUDE_QUATERNION",)},
    imu_bias_corrected={"HIGHRES_IMU": False, "RAW_IMU": False, "SCALED_IMU": False, "SCALED_IMU2": False,
                        "SCALED_IMU3": False},
    rate_parameter={"imu": "SCHED_LOOP_RATE and the port's SERIALn_BAUD", "motors": "the port's SERIALn_BAUD",
                    "gps": "GPS_RATE_MS (GPS1_RATE_MS from 4.6)"},
    wind_message=True,
    esc_message="ESC_TELEMETRY_1_TO_4",  # asked for, ArduPilot sends every group with ESCs (AP_ESC_Telem)
    gps_delay_default_s=0.1,  # AP_GPS::get_lag with GPS_DELAY_MS = 0 and a driver that knows no better
)

PROFILES = {p.name: p for p in (GENERIC, PX4, ARDUPILOT)}
_BY_AUTOPILOT = {mavlink.MAV_AUTOPILOT_PX4: PX4, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT}


def message_id(name: str) -> int:
    return dialect.message_id(name)


def motor_candidates(profile: AutopilotProfile, thrust_source: str) -> tuple[str, ...]:
    """The messages the motors are read from, best first: with ESC telemetry as the thrust source its
    message, the outputs after it (a vehicle without it still flies the wind, from its outputs)."""
    outputs = profile.candidates["motors"]
    return ((profile.esc_message,) + outputs) if thrust_source == "esc_rpm" else outputs


def profile_for(setting: str, heartbeat_autopilot: int | None) -> AutopilotProfile:
    """The configured profile, or with ``"auto"`` the one the HEARTBEAT's autopilot field names
    (generic for any other autopilot, or before a HEARTBEAT)."""
    if setting != "auto":
        return PROFILES[setting]
    return _BY_AUTOPILOT.get(heartbeat_autopilot, GENERIC)
