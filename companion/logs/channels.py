"""The channels of the service's log: topic, schema name and JSON schema (None: raw MAVLink bytes).

A live log, a replay and an imported flight all carry these, so that review, replay, calibrate and
Foxglove read any of them alike. Every JSON record has a ``timestamp``: a foxglove Timestamp of the
vehicle's clock (the log time of each record is the service's wall clock, or the original's in a replay).
"""

from __future__ import annotations

import math


def timestamp(t_s: float) -> dict:
    """A foxglove Timestamp (sec, nsec) of vehicle time ``t_s``, to the nearest nanosecond: a fraction that
    rounds up to a whole second carries into ``sec`` (1.9999999996 s is 2 s 0 ns, not 1 s 0 ns)."""
    sec = math.floor(t_s)
    nsec = int(round((t_s - sec) * 1e9))
    if nsec >= 1_000_000_000:
        return {"sec": int(sec) + 1, "nsec": nsec - 1_000_000_000}
    return {"sec": int(sec), "nsec": nsec}


_TS = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_ARR = {"type": "array", "items": {"type": "number"}}


def _schema(title: str, **props) -> dict:
    return {"title": title, "type": "object", "properties": {"timestamp": _TS, **props}}


_WIND = {"wind_ned_mps": _ARR, "covariance": _ARR, "valid": {"type": "boolean"},
         "valid_vertical": {"type": "boolean"}, "sigma_ned_mps": _ARR,
         "speed_horizontal_mps": {"type": "number"}, "direction_from_deg": {"type": "number"},
         "lower_2sigma_ned_mps": _ARR, "upper_2sigma_ned_mps": _ARR}

CHANNELS: dict[str, tuple[str, dict | None]] = {
    "/mavlink/in": ("mavlink2.frame", None),
    "/mavlink/out": ("mavlink2.frame", None),
    "/imu": ("companion.Imu", _schema("companion.Imu", accel_body_mps2=_ARR, gyro_body_rps=_ARR)),
    "/gps": ("foxglove.LocationFix", _schema(
        "foxglove.LocationFix", frame_id={"type": "string"}, latitude={"type": "number"},
        longitude={"type": "number"}, altitude={"type": "number"}, position_covariance=_ARR,
        position_covariance_type={"type": "integer"})),
    "/motors": ("companion.Motors", _schema("companion.Motors", pwm_us=_ARR, thrust_n={"type": "number"},
                                            moment_body_nm=_ARR, rotor_rpm=_ARR)),
    "/wind": ("companion.Wind", _schema("companion.Wind", **_WIND)),
    "/estimator": ("companion.EstimatorState", _schema(
        "companion.EstimatorState", pos_ned_m=_ARR, vel_ned_mps=_ARR, quat_wxyz=_ARR, wind_rate_ned_mps2=_ARR,
        nis_accel={"type": "number"}, nis_gps={"type": "number"}, step_us={"type": "number"},
        innovation_accel_mps2=_ARR, accel_noise_mps2=_ARR)),
    "/innovation/gps": ("companion.GpsInnovation", _schema(
        "companion.GpsInnovation", innovation_ned_m=_ARR, nis={"type": "number"}, fused={"type": "boolean"})),
    "/wind/smoothed": ("companion.Wind", _schema("companion.Wind", **_WIND)),
    "/health": ("companion.Health", _schema(
        "companion.Health", status={"type": "string"}, phase={"type": "string"}, profile={"type": "string"},
        streams={"type": "object"}, gps_time_base={"type": "string"}, repeated={"type": "object"},
        rejections={"type": "object"}, estimator={"type": "object"}, validity={"type": "object"},
        link={"type": "object"},
        log_dropped={"type": "integer"}, foxglove={"type": "object"})),
    # the autopilot's own wind estimate (an imported log's PX4 wind topic or ArduPilot NKF2/XKF2), to compare with
    "/autopilot/wind": ("companion.AutopilotWind", _schema(
        "companion.AutopilotWind", wind_ned_mps=_ARR, sigma_ned_mps=_ARR, source={"type": "string"})),
    # the autopilot's parameters the service read at start, the [link] settings it took from them, or why none
    "/vehicle/parameters": ("companion.VehicleParameters", _schema(
        "companion.VehicleParameters", parameters={"type": "object"}, settings={"type": "object"},
        failure={"type": "string"})),
    "/events": ("companion.Event", _schema("companion.Event", severity={"type": "integer"}, text={"type": "string"})),
}
